"""Environment map <-> directional (and small disc) lights.

A light set is ``Lights(directions (N, 3), intensities (N, C), angular_radius (N,))``.
``intensities`` are *powers* in the seed's sense: radiance times solid angle, i.e. the
irradiance the light gives a surface facing it, so a set extracted from a map keeps
``sum_j i_j = sum_t L_t Omega_t`` exactly (energy preserving).

Shading (the seed's ``B = c sum_j max(0, d_j . n) i_j`` with ``c = 1``):

    E(n) = sum_j i_j max(0, d_j . n)                       (angular_radius = 0)

and for a light of angular radius ``a > 0`` (a uniform spherical cap seen from the
surface) the exact cap irradiance (Snyder 1996; the form of Lagarde & de Rousiers 2014,
"Moving Frostbite to PBR", eq. 13), divided by the cap's solid angle so that ``i`` keeps
meaning radiance x solid angle:

    E(n) = i / Omega * F(n . d, sin^2 a),   Omega = 4 pi sin^2(a / 2),
    F = pi sin^2 a cos(theta)                                 if cos^2(theta) > sin^2 a, cos > 0
    F = (cos(theta) acos(y) - x sin(theta) sqrt(1 - y^2)) sin^2 a
        + atan(sin(theta) sqrt(1 - y^2) / x),  x = sqrt(1/sin^2 a - 1), y = -x cot(theta)
                                                              (cap straddling the horizon)

This tends to ``i max(0, n . d)`` as ``a -> 0``. Irradiance here is *not* divided by pi:
a Lambertian surface of albedo rho has radiance ``rho E / pi``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps.sphere import safe_normalize
from .quadrature import env_texels, map_blocks as _map_blocks

__all__ = [
    "Lights",
    "shade_lights",
    "lights_power",
    "extract_lights",
    "brightest_texel_lights",
    "median_cut_regions",
    "lights_from_regions",
    "luminance",
    "LUMINANCE_WEIGHTS",
]

LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights, used to rank texels (any channel count is handled)."""


class Lights(eqx.Module):
    """A set of distant lights: unit ``directions`` (N, 3) *toward* the lights, ``intensities``
    (N, C) = radiance x solid angle, ``angular_radius`` (N,) in radians (0 = directional)."""

    directions: Float[Array, "N 3"]
    intensities: Float[Array, "N C"]
    angular_radius: Float[Array, "N"]

    def __init__(self, directions, intensities, angular_radius=None):
        self.directions = jnp.asarray(directions)
        self.intensities = jnp.asarray(intensities)
        n = self.directions.shape[0]
        if angular_radius is None:
            angular_radius = jnp.zeros((n,), self.intensities.dtype)
        self.angular_radius = jnp.asarray(angular_radius, self.intensities.dtype)

    @property
    def num_lights(self) -> int:
        return int(self.directions.shape[0])


def luminance(values: Float[Array, "... C"]) -> Float[Array, "..."]:
    """Rec. 709 luminance of RGB values; the channel mean for other channel counts."""
    c = values.shape[-1]
    if c == 3:
        return values @ jnp.asarray(LUMINANCE_WEIGHTS, values.dtype)
    return jnp.mean(values, axis=-1)


def lights_power(lights: Lights) -> Float[Array, "C"]:
    """Total power ``sum_j i_j`` (per channel)."""
    return jnp.sum(lights.intensities, axis=0)


def _cap_factor(cos_t: Float[Array, "..."], radius: Float[Array, "..."]) -> Float[Array, "..."]:
    """Irradiance of a unit-power cap of angular radius ``radius`` at ``cos(theta)`` (see module doc).

    Returns ``F / Omega``; equals ``max(0, cos_t)`` for radius 0. Double-where guards keep
    values and gradients finite at radius 0, cos_t = +-1 and the horizon.
    """
    dtype = cos_t.dtype
    cos_t = jnp.clip(cos_t, -1.0, 1.0)
    is_disc = radius > 1e-6
    r = jnp.where(is_disc, radius, 0.5)
    s2 = jnp.sin(r) ** 2
    omega = 4.0 * jnp.pi * jnp.sin(0.5 * r) ** 2
    full_scale = jnp.cos(0.5 * r) ** 2  # pi sin^2 a / Omega = cos^2(a/2)
    full = full_scale * jnp.maximum(cos_t, 0.0)
    partial_band = (cos_t * cos_t <= s2) & is_disc
    # Partial visibility: only evaluated where the cap straddles the horizon.
    ct = jnp.where(partial_band, cos_t, 0.0)
    st = jnp.sqrt(jnp.maximum(1.0 - ct * ct, 1e-12))
    x = jnp.sqrt(jnp.maximum(1.0 / s2 - 1.0, 1e-12))
    y = jnp.clip(-x * ct / st, -1.0, 1.0)
    sy = st * jnp.sqrt(jnp.maximum(1.0 - y * y, 0.0))
    f_part = (ct * jnp.arccos(y) - x * sy) * s2 + jnp.arctan(sy / x)
    part = jnp.maximum(f_part, 0.0) / omega
    disc_val = jnp.where(partial_band, part, full)
    return jnp.where(is_disc, disc_val, jnp.maximum(cos_t, 0.0)).astype(dtype)


def shade_lights(
    lights: Lights, normals: Float[Array, "... 3"], block: int = 4096, directional: bool = False
) -> Float[Array, "... C"]:
    """Irradiance ``E(n) = sum_j i_j f_j(n . d_j)`` (module doc) at unit ``normals`` (..., 3).

    ``f_j = max(0, .)`` for directional lights, the exact cap formula for disc lights.
    Normals are processed in blocks of ``block`` so memory stays ``block x N``.
    ``directional=True`` skips the disc formula (treats every light as directional).
    """
    normals = jnp.asarray(normals)
    batch = normals.shape[:-1]
    flat = normals.reshape(-1, 3).astype(lights.intensities.dtype)
    any_disc = not directional

    def one_block(nb):
        cos_t = nb @ lights.directions.T
        if any_disc:
            w = _cap_factor(cos_t, lights.angular_radius[None, :])
        else:
            w = jnp.maximum(cos_t, 0.0)
        return jnp.matmul(w, lights.intensities, precision=jax.lax.Precision.HIGHEST)

    out = _map_blocks(one_block, flat, block)
    return out.reshape(batch + (lights.intensities.shape[-1],))


# --------------------------------------------------------------------------------------
# Extraction


def brightest_texel_lights(env, num_lights: int) -> tuple[Lights, Float[Array, "K"]]:
    """The ``num_lights`` texels of highest luminance as directional lights, and their indices.

    Each light sits at its texel centre with intensity ``L_t Omega_t`` (its exact power),
    so ``shade_lights`` of them is exactly the brute-force irradiance of those texels.
    Works under jit (``lax.top_k``); intensities are differentiable in the map.
    """
    dirs_np, omega_np, values = env_texels(env)
    k = int(min(num_lights, values.shape[0]))
    # Rank by radiance: compact bright sources are what low-order SH cannot represent.
    score = jax.lax.stop_gradient(luminance(values))
    _, idx = jax.lax.top_k(score, k)
    dirs = jnp.asarray(dirs_np, values.dtype)[idx]
    inten = values[idx] * jnp.asarray(omega_np, values.dtype)[idx][:, None]
    return Lights(dirs, inten), idx


def _median_cut_labels(dirs: np.ndarray, energy: np.ndarray, n: int) -> np.ndarray:
    """Region label per texel from median cut (Debevec 2005) in (latitude, longitude).

    The region of highest energy is split in two of equal energy across its longer
    side (longitude extents weighted by cos(latitude)), until there are ``n`` regions.
    """
    lat = np.arcsin(np.clip(dirs[:, 1], -1.0, 1.0))
    lon = np.arctan2(dirs[:, 0], -dirs[:, 2])
    regions = [np.arange(dirs.shape[0])]
    region_energy = [float(energy.sum())]
    while len(regions) < n:
        order = np.argsort(region_energy)[::-1]
        pick = next((int(i) for i in order if regions[i].size > 1), None)
        if pick is None:
            break
        idx = regions[pick]
        la, lo = lat[idx], lon[idx]
        ext_lat = la.max() - la.min()
        ext_lon = (lo.max() - lo.min()) * np.cos(np.clip(np.mean(la), -np.pi / 2, np.pi / 2))
        key = la if ext_lat >= ext_lon else lo
        srt = idx[np.argsort(key, kind="stable")]
        cum = np.cumsum(energy[srt])
        half = 0.5 * cum[-1]
        cut = int(np.searchsorted(cum, half, side="left")) + 1
        cut = min(max(cut, 1), srt.size - 1)
        a, b = srt[:cut], srt[cut:]
        regions[pick] = a
        region_energy[pick] = float(energy[a].sum())
        regions.append(b)
        region_energy.append(float(energy[b].sum()))
    labels = np.empty(dirs.shape[0], np.int32)
    for r, idx in enumerate(regions):
        labels[idx] = r
    return labels


def extract_lights(env, n: int = 16, method: str = "median_cut", as_discs: bool = False) -> Lights:
    """``n`` lights that carry all of the map's power (energy preserving).

    ``method="median_cut"`` (Debevec 2005, "A median cut algorithm for light probe
    sampling"): regions of equal energy (luminance x solid angle); each region becomes
    one light at its energy centroid ``normalize(sum_t p_t w_t)`` with intensity
    ``sum_t L_t Omega_t`` over the region (per channel), so the total power is exact.
    ``method="brightest"``: the ``n`` brightest texels (see
    :func:`brightest_texel_lights`), which carry only their own power.
    ``as_discs``: give each light the angular radius of a cap of its region's solid angle.

    The region assignment needs concrete map values (it is a discrete choice); the
    intensities are differentiable in the map.
    """
    if method == "brightest":
        return brightest_texel_lights(env, n)[0]
    if method != "median_cut":
        raise ValueError(f"unknown light extraction method {method!r}; use 'median_cut' or 'brightest'")
    return lights_from_regions(env, median_cut_regions(env, n), as_discs)


def median_cut_regions(env, n: int) -> np.ndarray:
    """Median-cut region label (0..n-1) of every texel (flat texel order of ``env``).

    Needs concrete map values (the regions are a discrete choice; call outside jit).
    """
    dirs_np, omega_np, values = env_texels(env)
    if isinstance(values, jax.core.Tracer):
        raise ValueError(
            "median cut needs concrete map values (the regions are a discrete choice); call it outside "
            "jit/grad and pass the labels to lights_from_regions"
        )
    vals_np = np.asarray(values, np.float64)
    lum_np = np.asarray(luminance(jnp.asarray(vals_np)), np.float64)
    energy = np.maximum(lum_np, 0.0) * omega_np
    return _median_cut_labels(dirs_np, energy, int(n))


def lights_from_regions(env, labels, as_discs: bool = False) -> Lights:
    """One light per region: direction = normalised energy centroid, intensity = the region's
    power ``sum_t L_t Omega_t`` (energy preserving). Differentiable in the map (jit-able)."""
    dirs_np, omega_np, values = env_texels(env)
    labels = np.asarray(labels, np.int32)
    nreg = int(labels.max()) + 1
    dirs = jnp.asarray(dirs_np, values.dtype)
    omega = jnp.asarray(omega_np, values.dtype)
    seg = jnp.asarray(labels)
    energy = jnp.maximum(luminance(values), 0.0) * omega
    centroid = jax.ops.segment_sum(energy[:, None] * dirs, seg, num_segments=nreg)
    # A region without energy (all black) falls back to its solid-angle centroid.
    geo = jax.ops.segment_sum(omega[:, None] * dirs, seg, num_segments=nreg)
    has = jnp.sum(centroid * centroid, axis=-1, keepdims=True) > 1e-30
    directions = safe_normalize(jnp.where(has, centroid, geo))
    intensities = jax.ops.segment_sum(values * omega[:, None], seg, num_segments=nreg)
    radius = None
    if as_discs:
        omega_reg = np.bincount(labels, weights=omega_np, minlength=nreg)
        radius = 2.0 * np.arcsin(np.sqrt(np.clip(omega_reg / (4.0 * np.pi), 0.0, 1.0)))
    return Lights(directions, intensities, radius)
