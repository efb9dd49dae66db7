"""Lights + the rest: a map split into a few clustered bright sources and a smooth residual.

A sun is a source half a degree across and 1e5 times brighter than the sky. Every shading
path (diffuse irradiance, glossy prefiltering, rendering) treats it the same way: as one
*disc light* with its power, direction and angular extent, shaded exactly, plus a
residual map that is smooth enough for low resolution, few samples and low SH orders.

The split, for a luminance threshold ``T`` (``lum`` = Rec. 709 luminance):

    excess_t   = L_t max(0, 1 - T / lum_t)          (per channel; zero below the threshold)
    residual_t = L_t - excess_t = L_t min(1, T / lum_t)

so both parts are non-negative, keep the texel's colour, and add up to the map exactly.
Texels with ``lum_t > T`` are grouped into clusters (texels closer than 1.5 texel widths
are connected); the ``max_lights`` clusters of highest power become lights, the others
stay in the residual. Cluster ``k`` gives the disc light

    power      i_k = sum_t excess_t Omega_t                     (radiance x solid angle)
    direction  d_k = normalize(sum_t lum(excess_t) Omega_t w_t)
    radius     a_k = sqrt(2 <theta^2>_k),  <theta^2> = (sum_t p_t (|w_t - d_k|^2 + (dx_t^2 + dy_t^2) / 6)) / sum_t p_t

(``p_t = lum(excess_t) Omega_t``): a uniform disc of radius ``a`` has ``<theta^2> = a^2 / 2``;
``dx, dy`` are the texel's angular extents and ``/ 6`` the variance of the bilinear (tent)
reconstruction that the lookups and Mitsuba's envmap both use. Energy is preserved:
``sum_k i_k + sum_t residual_t Omega_t = sum_t L_t Omega_t``.

The threshold is chosen from the data: ``T = contrast * mean(residual)`` (the residual's
mean radiance over the sphere), found by fixed-point iteration from the map's maximum
(each step lowers ``T``; the mean of the residual is not dominated by the sun, whereas
the map's own mean is). The clusters are a discrete choice made outside jit
(:func:`find_light_clusters`); :func:`split_lights` applies them under jit and is
differentiable in the map (lights and residual both).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from ..maps.cubemap import CubeMap
from ..maps.latlong import LatLong, uv_to_dir
from ..maps.sphere import safe_normalize
from .lights import Lights, luminance
from .quadrature import env_texels, map_layout, texel_angular_size, texel_geometry

__all__ = ["LightClusters", "LightSplit", "find_light_clusters", "split_lights", "split_env", "select_clusters",
           "core_clusters", "pad_clusters", "footprint_lights", "footprint_per_axis"]

DEFAULT_CONTRAST = 8.0
DEFAULT_MAX_LIGHTS = 8


class LightClusters(eqx.Module):
    """The discrete part of a split: which texels form which light, and the threshold.

    ``texels`` (M,) flat texel indices of the map (its ``env_texels`` order), ``labels``
    (M,) the light (0..num_lights-1) each belongs to, ``threshold`` the luminance ``T``.
    ``report`` (static) records the criterion and what it found.
    """

    texels: Int[Array, "M"]
    labels: Int[Array, "M"]
    threshold: float = eqx.field(static=True)
    num_lights: int = eqx.field(static=True)
    report: tuple = eqx.field(static=True, default=())

    def describe(self) -> dict:
        out = {"num_lights": self.num_lights, "threshold": self.threshold, "num_texels": int(self.texels.shape[0])}
        out.update(dict(self.report))
        return out


class LightSplit(eqx.Module):
    """A map as ``lights`` (disc :class:`Lights`) plus a ``residual`` map of the same layout.

    The two add up to the original map (module doc). A pytree: differentiable in both.
    """

    lights: Lights
    residual: CubeMap | LatLong
    clusters: LightClusters

    @property
    def num_lights(self) -> int:
        return self.lights.num_lights


def _residual_threshold(lum: np.ndarray, omega: np.ndarray, contrast: float, iters: int = 60) -> float:
    """Fixed point of ``T = contrast * mean(min(lum, T))`` below the map's maximum (module doc)."""
    total = float(omega.sum())
    t = float(lum.max())
    for _ in range(iters):
        t_new = contrast * float((np.minimum(lum, t) * omega).sum()) / total
        if t_new >= t * (1.0 - 1e-6):
            break
        t = t_new
    return t


def _connected(dirs: np.ndarray, radius: float) -> np.ndarray:
    """Connected-component labels of points closer than the chord ``radius``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = dirs.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(dirs).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, labels = connected_components(graph, directed=False)
    return labels


def find_light_clusters(
    env,
    contrast: float | None = DEFAULT_CONTRAST,
    max_lights: int = DEFAULT_MAX_LIGHTS,
    threshold: float | None = None,
) -> LightClusters:
    """The clusters of bright texels that become lights (module doc); needs a concrete map.

    Arguments:
        env: a ``CubeMap`` or ``LatLong``.
        contrast: the criterion ``T = contrast * mean(residual)``; ``None`` means no lights.
        max_lights: at most this many clusters (highest power first) become lights.
        threshold: a luminance threshold to use instead of the criterion.

    Returns a :class:`LightClusters` (texel indices, labels, threshold, report with the
    number of clusters found, the fraction of the map's power the lights carry, and
    whether ``max_lights`` cut clusters off).
    """
    dirs_np, omega_np, values = env_texels(env)
    if isinstance(values, jax.core.Tracer):
        raise ValueError("finding lights needs concrete map values (a discrete choice); call it outside jit/grad "
                         "and pass the clusters to split_lights")
    kind, shape, _ = map_layout(env)
    vals = np.asarray(values, np.float64)
    lum = np.asarray(luminance(jnp.asarray(vals)), np.float64)
    total_power = float((np.maximum(lum, 0.0) * omega_np).sum())
    empty = LightClusters(jnp.zeros((0,), jnp.int32), jnp.zeros((0,), jnp.int32), float("inf"), 0,
                          (("contrast", contrast), ("clusters_found", 0), ("light_power_fraction", 0.0)))
    if (contrast is None and threshold is None) or max_lights <= 0 or total_power <= 0.0:
        return empty
    t = float(threshold) if threshold is not None else _residual_threshold(lum, omega_np, float(contrast))
    idx = np.nonzero(lum > t)[0]
    if idx.size == 0:
        return empty
    dx, dy = texel_angular_size(kind, shape)
    radius = 1.5 * float(np.max(np.maximum(dx[idx], dy[idx])))
    lab = _connected(dirs_np[idx], radius)
    excess = (lum[idx] - t) * omega_np[idx]
    power = np.bincount(lab, weights=excess)
    order = np.argsort(-power, kind="stable")
    found = int(order.size)
    keep = order[: int(max_lights)]
    remap = -np.ones(found, np.int64)
    remap[keep] = np.arange(keep.size)
    new = remap[lab]
    sel = new >= 0
    kept_power = float(power[keep].sum())
    report = (
        ("contrast", None if contrast is None else float(contrast)),
        ("criterion", "T = contrast * mean(residual radiance); texels above T, clustered within 1.5 texels"),
        ("clusters_found", found),
        ("clusters_kept", int(keep.size)),
        ("max_lights", int(max_lights)),
        ("max_lights_reached", bool(found > max_lights)),
        ("light_power_fraction", kept_power / total_power),
    )
    return LightClusters(jnp.asarray(idx[sel], jnp.int32), jnp.asarray(new[sel], jnp.int32), t, int(keep.size),
                         report)


def split_lights(env, clusters: LightClusters) -> LightSplit:
    """Apply ``clusters`` to ``env``: disc lights + residual (module doc). jit/grad-able."""
    kind, shape, values = map_layout(env)
    dirs_np, omega_np = texel_geometry(kind, shape)
    dtype = values.dtype
    chans = values.shape[-1]
    k = clusters.num_lights
    if k == 0:
        lights = Lights(jnp.zeros((0, 3), dtype), jnp.zeros((0, chans), dtype), jnp.zeros((0,), dtype))
        return LightSplit(lights, env, clusters)
    idx = clusters.texels
    lab = clusters.labels
    v = values[idx]
    lum = luminance(v)
    t = jnp.asarray(clusters.threshold, dtype)
    # Entries labelled k or above are padding (pad_clusters): no excess, and the segment
    # sums drop them.
    bright = (lum > t) & (lab < k)
    safe_lum = jnp.where(bright, lum, 1.0)
    frac = jnp.where(bright, 1.0 - t / safe_lum, 0.0)
    excess = v * frac[:, None]
    omega = jnp.asarray(omega_np, dtype)[idx]
    w = jnp.asarray(dirs_np, dtype)[idx]
    power = jax.ops.segment_sum(excess * omega[:, None], lab, num_segments=k)
    p = jnp.maximum(luminance(excess), 0.0) * omega
    moment = jax.ops.segment_sum(p[:, None] * w, lab, num_segments=k)
    d = safe_normalize(moment)
    psum = jax.ops.segment_sum(p, lab, num_segments=k)
    dx, dy = texel_angular_size(kind, shape)
    spread = jnp.asarray((dx**2 + dy**2) / 6.0, dtype)[idx]
    chord2 = jnp.sum((w - d[lab]) ** 2, axis=-1)
    theta2 = jax.ops.segment_sum(p * (chord2 + spread), lab, num_segments=k) / jnp.maximum(psum, 1e-30)
    radius = jnp.sqrt(2.0 * theta2)
    lights = Lights(d, power, radius)
    residual_flat = values.at[idx].add(-excess)
    if isinstance(env, CubeMap):
        residual = CubeMap(residual_flat.reshape(env.faces.shape))
    else:
        residual = LatLong(residual_flat.reshape(env.image.shape))
    return LightSplit(lights, residual, clusters)


def split_env(env, contrast: float | None = DEFAULT_CONTRAST, max_lights: int = DEFAULT_MAX_LIGHTS) -> LightSplit:
    """:func:`find_light_clusters` then :func:`split_lights` (needs a concrete map)."""
    return split_lights(env, find_light_clusters(env, contrast, max_lights))


def select_clusters(clusters: LightClusters, keep) -> LightClusters:
    """The clusters with ``keep[k]`` true (the others' texels go back to the residual)."""
    keep = np.asarray(keep, bool)
    if keep.shape != (clusters.num_lights,):
        raise ValueError(f"keep must have one entry per light ({clusters.num_lights}); got shape {keep.shape}")
    remap = -np.ones(clusters.num_lights, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    lab = remap[np.asarray(clusters.labels)]
    sel = lab >= 0
    report = tuple(clusters.report) + (("clusters_returned_to_residual", int((~keep).sum())),)
    return LightClusters(jnp.asarray(np.asarray(clusters.texels)[sel], jnp.int32), jnp.asarray(lab[sel], jnp.int32),
                         clusters.threshold, int(keep.sum()), report)


def pad_clusters(clusters: LightClusters, length: int) -> LightClusters:
    """``clusters`` with its texel list padded to ``length`` entries (texel 0, label
    ``num_lights``: :func:`split_lights` gives them no excess). Clusters of one map that
    differ only in their texels then share one compiled split."""
    idx, lab = np.asarray(clusters.texels), np.asarray(clusters.labels)
    extra = int(length) - idx.size
    if extra < 0:
        raise ValueError(f"cannot pad {idx.size} cluster texels to {length}")
    return LightClusters(jnp.asarray(np.concatenate([idx, np.zeros(extra, idx.dtype)]), jnp.int32),
                         jnp.asarray(np.concatenate([lab, np.full(extra, clusters.num_lights, lab.dtype)]), jnp.int32),
                         clusters.threshold, clusters.num_lights, clusters.report)


def core_clusters(env, clusters: LightClusters, fraction: float) -> LightClusters:
    """Each light's core: its texels whose excess luminance ``lum_t - T`` is at least
    ``fraction`` of the light's largest (the rest go back to the residual). Needs a concrete map.

    A sun in a real panorama sits in a glow: thousands of texels just above ``T`` that
    carry little of the light's power. Where a light is shaded texel by texel
    (:func:`footprint_lights`), the glow would cost one point each for almost nothing;
    in the residual it is smooth and sampled with the rest.
    """
    if clusters.num_lights == 0:
        return clusters
    _, _, values = env_texels(env)
    idx = np.asarray(clusters.texels)
    lab = np.asarray(clusters.labels)
    excess = np.asarray(luminance(jnp.asarray(np.asarray(values)[idx])), np.float64) - clusters.threshold
    peak = np.zeros(clusters.num_lights)
    np.maximum.at(peak, lab, excess)
    keep = excess >= float(fraction) * peak[lab]
    report = tuple(clusters.report) + (("core_fraction", float(fraction)), ("core_texels", int(keep.sum())))
    return LightClusters(jnp.asarray(idx[keep], jnp.int32), jnp.asarray(lab[keep], jnp.int32), clusters.threshold,
                         clusters.num_lights, report)


def footprint_per_axis(height: int, lobe_half_width: float, most: int = 4) -> int:
    """Tent points per axis for a lat-long of ``height`` rows shaded by a lobe of half width
    ``lobe_half_width`` (radians): enough that the points are at most half the lobe apart,
    ``ceil(2 (pi / height) / w)``, within [1, most]. A lobe wider than two texels cannot
    see the bilinear shape inside one."""
    w = max(float(lobe_half_width), 1e-9)
    return int(np.clip(np.ceil(2.0 * (np.pi / int(height)) / w), 1, int(most)))


def _tent_offsets(per_axis: int) -> np.ndarray:
    """Stratified samples of the tent density on [-1, 1] (inverse CDF at (k + 1/2) / n)."""
    s = (np.arange(per_axis) + 0.5) / per_axis
    return np.where(s < 0.5, -1.0 + np.sqrt(2.0 * s), 1.0 - np.sqrt(2.0 * (1.0 - s)))


def footprint_lights(env: LatLong, clusters: LightClusters, per_axis: int = 4) -> Lights:
    """The lights of ``clusters`` as directional point lights over their texels' footprints.

    Each light texel's excess power (module doc) is spread over ``per_axis^2`` points at
    stratified tent offsets in (u, v) around its centre: the footprint of the bilinear
    reconstruction that lookups (and Mitsuba's envmap) give that texel. Where a glossy
    lobe is narrower than a light, this keeps the light's true shape, which its disc does
    not. Lat-long maps only; differentiable in the map (jit-able).
    """
    if not isinstance(env, LatLong):
        raise TypeError("footprint lights need a LatLong map (the tent is in its (u, v))")
    h, w, chans = env.image.shape
    values = env.image.reshape(-1, chans)
    dtype = values.dtype
    idx = np.asarray(clusters.texels)
    if idx.size == 0:
        return Lights(jnp.zeros((0, 3), dtype), jnp.zeros((0, chans), dtype), jnp.zeros((0,), dtype))
    _, omega_np = texel_geometry("latlong", (h, w))
    rows, cols = idx // w, idx % w
    off = _tent_offsets(int(per_axis))
    oy, ox = np.meshgrid(off, off, indexing="ij")
    u = (cols[:, None] + 0.5 + ox.reshape(1, -1)) / w
    v = np.clip((rows[:, None] + 0.5 + oy.reshape(1, -1)) / h, 1e-6, 1.0 - 1e-6)
    dirs = _ll_uv_to_dir(np.mod(u, 1.0), v)  # (M, S^2, 3)
    n = dirs.shape[0] * dirs.shape[1]
    power = _footprint_power(values, jnp.asarray(idx, jnp.int32), jnp.asarray(omega_np[idx], dtype),
                             jnp.asarray(clusters.threshold, dtype), int(off.size**2))
    return Lights(jnp.asarray(dirs.reshape(n, 3), dtype), power, jnp.zeros((n,), dtype))


@functools.partial(jax.jit, static_argnums=(4,))
def _footprint_power(values, idx, omega, threshold, points: int):
    # One program (run eagerly, these few operations would each compile on their own).
    v_t = values[idx]
    lum = luminance(v_t)
    frac = jnp.where(lum > threshold, 1.0 - threshold / jnp.where(lum > threshold, lum, 1.0), 0.0)
    power = v_t * frac[:, None] * omega[:, None] / points
    chans = values.shape[-1]
    return jnp.broadcast_to(power[:, None, :], (idx.shape[0], points, chans)).reshape(-1, chans)


def _ll_uv_to_dir(u, v):
    return uv_to_dir(u, v, xp=np)
