"""Glossy (GGX) shading with the lights + residual split (:mod:`.split`).

    L_o(v) = sum_j int_{disc j} f(v, l) (n . l) L_j dl  +  split_sum(residual)

- **Lights**: the exact GGX BRDF of Mitsuba's ``roughconductor``,
  ``f (n.l) = F(v.h) D(h) G1(v) G1(l) / (4 n.v)`` (separable Smith, ``D`` GGX with
  ``alpha = roughness^2``), integrated over each disc by ``K`` stratified points: equal
  solid-angle cells of the cap (``cos theta_k = 1 - (k + 1/2)/K (1 - cos a)``, golden-angle
  azimuths), each carrying ``i_j / K``. ``n . l <= 0`` gives nothing (``G1(l) = 0``): a
  sun below the surface's horizon, such as one behind a ball seen at its silhouette, is
  not reflected. ``K`` follows the ratio of the disc's radius to the lobe's width
  (:func:`disc_point_count`).
- **Residual**: smooth, so prefiltered at low resolution with few samples
  (:func:`envmap_jax.lighting.specular.prefilter_ggx_rotated`, points rotated per texel)
  and shaded with the Fresnel-aware split-sum table.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps.convert import to_cube
from ..maps.cubemap import CubeMap, CubeMip, PaddedMip, mipmap, pad_mip
from ..maps.latlong import LatLong
from ..maps.sphere import dot, frame, safe_normalize
from .lights import Lights
from .specular import PrefilteredCube, lobe_width, prefilter_ggx_rotated
from .split import (
    DEFAULT_CONTRAST,
    DEFAULT_MAX_LIGHTS,
    LightClusters,
    LightSplit,
    core_clusters,
    find_light_clusters,
    footprint_lights,
    footprint_per_axis,
    pad_clusters,
    select_clusters,
    split_lights,
)

WIDE_DEG = 5.0
FOOTPRINT_RATIO = 1.0
# Texels of a footprint-shaded light below this fraction of its peak excess go back to the
# residual (split.core_clusters).
CORE_FRACTION = 1e-3
# Lights shaded at once: the work arrays are (pixels, LIGHT_CHUNK), whatever the count.
LIGHT_CHUNK = 16

__all__ = [
    "SplitSpecular",
    "cap_points",
    "disc_point_count",
    "fis_first_level",
    "shade_lights_ggx",
    "prefilter_split",
    "residual_face_size",
    "residual_sample_count",
]


def cap_points(num: int) -> np.ndarray:
    """``num`` stratified points of a unit cap as ``(u, phi)``: ``u`` in (0, 1) the fraction of
    the cap's ``1 - cos a`` (equal solid angle per point), ``phi`` golden-angle azimuths."""
    k = np.arange(num, dtype=np.float64)
    return np.stack([(k + 0.5) / num, np.mod(k * np.pi * (3.0 - np.sqrt(5.0)), 2.0 * np.pi)], -1)


def disc_point_count(radius: float, roughness: float, max_points: int = 64) -> int:
    """Points per disc, a power of two in [1, max_points]: ``(8 a / w)^2`` for a disc of radius ``a``
    and a lobe of half width ``w`` (:func:`lobe_width`), at least 4 for a disc wider than
    ``w / 100`` (one point suffices for a directional light)."""
    w = max(lobe_width(max(float(roughness), 1e-3)), 1e-6)
    need = (8.0 * float(radius) / w) ** 2
    if float(radius) > 0.01 * w:
        need = max(need, 4.0)
    k = 1
    while k < need and k < max_points:
        k *= 2
    return k


def _ggx_lobe(n, v, l, alpha):
    """``D(h) G1(v) G1(l) / (4 n.v)`` for unit n, v, l (..., 3); 0 where n.l <= 0 or n.v <= 0."""
    a2 = alpha * alpha
    h = safe_normalize(v + l)
    c = dot(n, h)
    s2 = jnp.sum(jnp.cross(n, h) ** 2, axis=-1)  # sin^2 without 1 - c^2 cancellation
    den = s2 + a2 * c * c
    d = a2 / (jnp.pi * jnp.maximum(den * den, 1e-30))
    nv, nl = dot(n, v), dot(n, l)

    def g1(mu):
        m = jnp.clip(mu, 1e-6, 1.0)
        return 2.0 * m / (m + jnp.sqrt(a2 + (1.0 - a2) * m * m))

    ok = (nl > 0.0) & (nv > 0.0) & (c > 0.0)
    val = d * g1(nv) * g1(nl) / (4.0 * jnp.maximum(nv, 1e-6))
    return jnp.where(ok, val, 0.0), dot(v, h)


def shade_lights_ggx(
    lights: Lights,
    normals: Float[Array, "... 3"],
    views: Float[Array, "... 3"],
    roughness,
    fresnel,
    num_points: int | tuple[int, ...] = 16,
) -> Float[Array, "... C"]:
    """Radiance reflected from disc ``lights`` by a GGX surface (module doc).

    Arguments:
        lights: :class:`Lights` (``intensities`` = radiance x solid angle, ``angular_radius``).
        normals, views: unit normals and directions toward the eye (..., 3).
        roughness: perceptual roughness (alpha = r^2), scalar or (...).
        fresnel: ``F(cos)`` -> (..., C) for ``cos = v . h`` (the material's Fresnel and tint).
        num_points: stratified points per disc (:func:`cap_points`), static: one count for
            all lights or one per light (lights sharing a count are shaded together).

    Returns (..., C). Differentiable in the lights, the roughness and the Fresnel.
    """
    n = jnp.asarray(normals)
    v = jnp.asarray(views)
    dtype = lights.intensities.dtype
    j = lights.num_lights
    chans = lights.intensities.shape[-1]
    out = jnp.zeros(n.shape[:-1] + (chans,), dtype)
    if j == 0:
        return out
    counts = (int(num_points),) * j if isinstance(num_points, (int, np.integer)) else tuple(int(k) for k in num_points)
    if len(counts) != j:
        raise ValueError(f"num_points has {len(counts)} entries for {j} lights")
    for k in sorted(set(counts)):
        sel = np.asarray([i for i, c in enumerate(counts) if c == k])
        group = Lights(lights.directions[sel], lights.intensities[sel], lights.angular_radius[sel])
        out = out + _shade_group(group, n, v, roughness, fresnel, k)
    return out


def _shade_group(lights, n, v, roughness, fresnel, num_points):
    j = lights.num_lights
    if j <= LIGHT_CHUNK:
        return _shade_chunk(lights, n, v, roughness, fresnel, num_points)
    # Many lights (texel footprints): a scan over chunks bounds memory at
    # pixels x LIGHT_CHUNK; padding lights have zero power.
    pad = (-j) % LIGHT_CHUNK
    dtype = lights.intensities.dtype
    dirs = jnp.concatenate([lights.directions, jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]], dtype), (pad, 1))])
    ints = jnp.concatenate([lights.intensities, jnp.zeros((pad, lights.intensities.shape[-1]), dtype)])
    rad = jnp.concatenate([lights.angular_radius, jnp.zeros((pad,), dtype)])
    k = (j + pad) // LIGHT_CHUNK
    chunks = (dirs.reshape(k, LIGHT_CHUNK, 3), ints.reshape(k, LIGHT_CHUNK, -1), rad.reshape(k, LIGHT_CHUNK))

    def body(acc, chunk):
        return acc + _shade_chunk(Lights(*chunk), n, v, roughness, fresnel, num_points), None

    acc, _ = jax.lax.scan(body, jnp.zeros(n.shape[:-1] + (ints.shape[-1],), dtype), chunks)
    return acc


def _shade_chunk(lights, n, v, roughness, fresnel, num_points):
    dtype = lights.intensities.dtype
    alpha = (jnp.asarray(roughness, dtype) ** 2)[..., None]
    t, b = frame(lights.directions)  # (J, 3)
    one_minus_cos = 1.0 - jnp.cos(lights.angular_radius)  # (J,)
    pts = jnp.asarray(cap_points(int(num_points)), dtype)
    nb, vb = n[..., None, :], v[..., None, :]

    def body(acc, pt):
        cos_t = 1.0 - pt[0] * one_minus_cos
        sin_t = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_t * cos_t))
        l = (cos_t[:, None] * lights.directions + (sin_t * jnp.cos(pt[1]))[:, None] * t
             + (sin_t * jnp.sin(pt[1]))[:, None] * b)  # (J, 3)
        lobe, vdoth = _ggx_lobe(nb, vb, l, alpha)  # (..., J)
        f = fresnel(jnp.clip(vdoth, 0.0, 1.0))  # (..., J, C)
        return acc + jnp.einsum("...j,...jc,jc->...c", lobe, f, lights.intensities), None

    acc, _ = jax.lax.scan(body, jnp.zeros(n.shape[:-1] + (lights.intensities.shape[-1],), dtype), pts)
    return acc / num_points


def residual_face_size(base: int, roughness: float, texels_per_lobe: float = 3.0, min_size: int = 8) -> int:
    """Face size of the residual's prefiltered level: a power of two with ``texels_per_lobe``
    texels (of angle ``pi / (2 S)``) across the lobe's half width, within [min_size, base]."""
    need = texels_per_lobe * (math.pi / 2.0) / max(lobe_width(roughness), 1e-9)
    size = 1 << int(math.ceil(math.log2(max(need, 1.0))))
    size = int(min(base, max(min_size, size)))
    while base % size:
        size //= 2
    return max(size, 1)


class SplitSpecular(eqx.Module):
    """What glossy shading of one roughness needs: the :class:`LightSplit`, the residual as a
    padded mip chain (``residual``, a :class:`~envmap_jax.maps.cubemap.PaddedMip` for
    filtered importance sampling at shading time, from the finest level it reads:
    :func:`fis_first_level`) and,
    optionally, the residual prefiltered at that roughness (``prefiltered``, a one-level
    :class:`PrefilteredCube` for the split sum). A pytree, differentiable in both parts."""

    split: LightSplit
    residual: PaddedMip
    prefiltered: PrefilteredCube | None
    roughness: float = eqx.field(static=True)
    num_points: tuple = eqx.field(static=True)
    num_samples: int = eqx.field(static=True)
    shading_lights: Lights | None = None

    @property
    def lights(self) -> Lights:
        """The lights as shaded: the split's discs, or their texel footprints where the
        lobe resolves them (:func:`prefilter_split`)."""
        return self.split.lights if self.shading_lights is None else self.shading_lights

    def describe(self) -> dict:
        out = {"roughness": self.roughness, "points_per_light": self.num_points,
               "residual": "split_sum" if self.prefiltered is not None else "filtered_importance_sampling",
               "residual_face_size": self.residual.size, "residual_samples": self.num_samples}
        out.update(self.split.clusters.describe())
        return out


def _cube_base_size(env) -> int:
    if isinstance(env, CubeMap):
        return env.size
    # A face of H texels has about the lat-long's texel angle at its centre, finer ones
    # toward its corners: the residual keeps the map's detail for low roughness.
    h = int(env.image.shape[0])
    return int(min(512, max(32, 1 << int(math.ceil(math.log2(max(h, 1)))))))


def residual_sample_count(roughness: float) -> int:
    """Filtered importance samples ``N`` for the residual: 256 below perceptual roughness
    0.2, 128 below 0.5, 64 above. A pixel shaded at one point takes ``N``; at ``spp``
    sub-pixel points each takes ``N / 2^floor(log2(spp) / 2)`` of one Sobol point set
    (:func:`envmap_jax.render.shading.shade_ggx_fis`): ``N / 2`` at 4 spp.

    The error falls about as 1 / samples, and a narrow lobe needs more of them where the
    residual keeps a sun's glow: these are the fewest of (64, 128, 256) that keep a 64^2
    sphere at 4 spp within 2 % mean and 10 % 99th-percentile error of Mitsuba 3 under a
    real sun (tests/test_render_sun.py; measured at r = 0.1, 0.3, 0.45 and 0.6, the bounds
    between). The shading cost is proportional: pass ``samples=`` to trade error for time."""
    r = float(roughness)
    return 256 if r < 0.2 else (128 if r < 0.5 else 64)


def _split_program(env, clusters: LightClusters) -> LightSplit:
    # One compiled program for the split: run eagerly, its ~30 array operations would each
    # compile on their own (most of a first render's set-up time). The clusters' report
    # stays out of the program's key, so clusters that differ only in it share the program.
    s = _split_arrays(env, clusters.texels, clusters.labels, clusters.threshold, clusters.num_lights)
    return LightSplit(s.lights, s.residual, clusters)


@eqx.filter_jit
def _split_arrays(env, texels, labels, threshold: float, num_lights: int) -> LightSplit:
    return split_lights(env, LightClusters(texels, labels, threshold, num_lights))


def fis_first_level(roughness: float, samples: int, base: int) -> int:
    """The finest mip level of a face-``base`` chain that filtered importance sampling
    (:func:`envmap_jax.render.shading.shade_ggx_fis`) reads at ``roughness`` with ``samples``.

    A sample reads ``lod = 0.5 log2(Omega_s / Omega_0)``, ``Omega_s = 1 / (N pdf)``, with
    ``pdf = G1(v) D(h) / (4 n.v) <= (2 / alpha) / (4 pi alpha^2)`` (``D <= 1 / (pi alpha^2)``,
    ``G1(v) / n.v -> 2 / alpha`` at grazing view, its largest). Below the level of that
    bound no sample of any shading point reads, so those levels need not be kept."""
    alpha = max(float(roughness), 1e-3) ** 2
    omega_min = 2.0 * math.pi * alpha**3 / max(int(samples), 1)
    omega0 = 4.0 * math.pi / (6.0 * base * base)
    lod = 0.5 * math.log2(omega_min / omega0)
    first = 0
    while first + 1 <= lod and base % (2 << first) == 0:
        first += 1
    return first


@eqx.filter_jit
def _residual_chain(residual, base: int, first: int):
    # The residual as a cube, and its mip chain from level ``first`` padded into one table:
    # one program (the chain's levels would otherwise compile operation by operation), and
    # the borders built here once rather than in every render.
    res = residual if isinstance(residual, CubeMap) else to_cube(residual, base)
    chain = mipmap(res)
    return res, pad_mip(CubeMip(chain.levels[first:]))


def prefilter_split(
    env,
    roughness: float,
    contrast: float | None = DEFAULT_CONTRAST,
    max_lights: int = DEFAULT_MAX_LIGHTS,
    residual: str = "fis",
    samples: int | None = None,
    clusters=None,
    base_size: int | None = None,
) -> SplitSpecular:
    """Split ``env`` into lights + residual and prepare the residual for ``roughness``.

    Arguments:
        env: a ``CubeMap`` or ``LatLong``.
        roughness: perceptual roughness (> 0) of the material to shade.
        contrast, max_lights: the light criterion (:func:`~envmap_jax.lighting.split.find_light_clusters`).
        residual: ``"fis"`` (filtered importance sampling of the residual's mip chain at
            shading time: no ``n = v = R`` assumption) or ``"split_sum"`` (the residual
            prefiltered at low resolution with points rotated per texel, then the
            split-sum table).
        samples: ``N`` of :func:`residual_sample_count` (``"fis"``, its default)
            or per texel (``"split_sum"``, default 32).
        clusters: found outside jit, makes this jit/grad-able in ``env`` (used as given:
            no wide sources returned, no core taken).
        base_size: face of the residual cube (default: the power of two >= H/2 of a
            lat-long, at most 512; a CubeMap keeps its size).
    """
    roughness = float(roughness)
    if residual not in ("fis", "split_sum"):
        raise ValueError(f"residual must be 'fis' or 'split_sum'; got {residual!r}")
    found_here = clusters is None
    if found_here:
        clusters = find_light_clusters(env, contrast, max_lights)
        split = _split_program(env, clusters)
        # A source wider than a quarter of the lobe (and than 5 degrees) is smooth at this
        # roughness: it goes back to the residual (sampled with it) rather than costing
        # many disc points. A sun always stays a light.
        wide = np.asarray(split.lights.angular_radius) > max(0.25 * lobe_width(roughness), np.radians(WIDE_DEG))
        if wide.any():
            clusters = select_clusters(clusters, ~wide)
    split = _split_program(env, clusters)
    radii = split.lights.angular_radius
    radii = np.full(split.num_lights, 0.01) if isinstance(radii, jax.core.Tracer) else np.asarray(radii)
    points = tuple(disc_point_count(float(a), roughness) for a in radii)
    shading = None
    if isinstance(env, LatLong) and split.num_lights and np.max(radii) > FOOTPRINT_RATIO * lobe_width(roughness):
        # The lobe is narrower than a light: shade the light's texel footprints (its true,
        # bilinear shape), one directional point each, instead of a uniform disc. Of
        # clusters found here only the light's core is shaded so; its faint glow rejoins
        # the residual (clusters given are used as they are).
        if found_here:
            full = int(clusters.texels.shape[0])
            clusters = core_clusters(env, clusters, CORE_FRACTION)
            # Padded to the whole clusters' length: the split compiled above serves again.
            core = _split_program(env, pad_clusters(clusters, full))
            split = LightSplit(core.lights, core.residual, clusters)  # the unpadded texel list
        shading = footprint_lights(env, clusters, footprint_per_axis(env.image.shape[0], lobe_width(roughness)))
        points = (1,) * shading.num_lights
    base = _cube_base_size(env) if base_size is None else int(base_size)
    pref = None
    if residual == "split_sum":
        res, chain = _residual_chain(split.residual, base, 0)
        pref = prefilter_ggx_rotated(res, roughness, residual_face_size(res.size, roughness), samples or 32)
        nsamp = 0
    else:
        nsamp = int(samples or residual_sample_count(roughness))
        # A pixel's sub-samples together read as many as 4 N samples' lods (16 per pixel:
        # shade_ggx_fis): keep the levels those read.
        _, chain = _residual_chain(split.residual, base, fis_first_level(roughness, 4 * nsamp, base))
    return SplitSpecular(split, chain, pref, roughness, points, nsamp, shading)
