"""Glossy (GGX) prefiltering and the split-sum table (Karis 2013, "Real Shading in Unreal
Engine 4"), computed in the library and differentiable with respect to the base map.

Roughness convention (the same as Karis 2013 and Filament): a material's ``roughness``
``r`` in [0, 1] is the *perceptual* roughness; the GGX parameter is ``alpha = r^2``:

    D(h) = alpha^2 / (pi ((n . h)^2 (alpha^2 - 1) + 1)^2).

So the renderer's ``ggx:0.2`` means ``r = 0.2``, ``alpha = 0.04``.

Split sum: the specular radiance ``int L(l) f(l, v) (n . l) dl`` is approximated by

    prefiltered(R, r) * (f0 * A(n.v, r) + B(n.v, r)),     R = reflect(-v, n) = 2 (n.v) n - v,

with the usual ``n = v = R`` assumption for the prefiltered map:

    prefiltered(R, r) = int L(l) D(h) max(n.l, 0) dl / int D(h) max(n.l, 0) dl,
    n = v = R, h = normalize(R + l),

estimated by GGX importance sampling of ``h`` (Hammersley points, the same for every
texel) with filtered lookups (Krivanek & Colbert 2008: each sample reads the source mip
whose texel solid angle matches the sample's, ``lod = 0.5 log2(Omega_s / Omega_p) + 1``).
``A`` and ``B`` (scale and bias on f0) integrate the GGX BRDF with Schlick's Fresnel
``F = f0 + (1 - f0)(1 - v.h)^5`` split into its f0 and constant parts:

    A = int (1 - Fc) D G (n.l) / (4 (n.l)(n.v)) dl,  B = int Fc D G ... dl,  Fc = (1 - v.h)^5,

with the height-correlated Smith G of GGX (Heitz 2014) by default (``geometry="smith"``),
or Karis' Schlick-Smith ``k = alpha / 2`` (``geometry="schlick"``), which is what UE4's
published LUT uses.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps import cubemap as _cube
from ..maps.cubemap import CubeMap, CubeMip, PaddedMip, lookup_lod, mipmap, pad_mip
from ..maps.sphere import dot, frame, safe_normalize

__all__ = [
    "PrefilteredCube",
    "prefilter_ggx",
    "roughness_to_lod",
    "split_sum_table",
    "split_sum_lookup",
    "ggx_split_sum",
    "ggx_split_sum_fresnel",
    "split_sum_fresnel_table",
    "split_sum_levels",
    "fresnel_nodes",
    "lobe_width",
    "ggx_d",
    "hammersley",
    "prefilter_ggx_rotated",
    "mip_sampler",
]


class PrefilteredCube(CubeMip):
    """A ``CubeMip`` whose level ``k`` is the GGX-prefiltered map for ``roughness[k]``
    (perceptual roughness, alpha = r^2). ``lookup_lod`` works on it directly."""

    roughness: tuple[float, ...] = eqx.field(static=True)


def ggx_d(cos_h: Float[Array, "..."], alpha: Float[Array, "..."] | float) -> Float[Array, "..."]:
    """GGX / Trowbridge-Reitz normal distribution ``D(h)`` at ``cos_h = n . h``."""
    a2 = jnp.asarray(alpha) ** 2
    den = cos_h * cos_h * (a2 - 1.0) + 1.0
    return a2 / (jnp.pi * den * den)


@functools.lru_cache(maxsize=32)
def hammersley(n: int) -> np.ndarray:
    """``n`` Hammersley points ``(i / n + 1/(2n), radical_inverse_2(i))`` in [0, 1)^2, float64."""
    i = np.arange(n, dtype=np.uint64)
    bits = i.copy()
    bits = ((bits << np.uint64(16)) | (bits >> np.uint64(16))) & np.uint64(0xFFFFFFFF)
    bits = ((bits & np.uint64(0x55555555)) << np.uint64(1)) | ((bits & np.uint64(0xAAAAAAAA)) >> np.uint64(1))
    bits = ((bits & np.uint64(0x33333333)) << np.uint64(2)) | ((bits & np.uint64(0xCCCCCCCC)) >> np.uint64(2))
    bits = ((bits & np.uint64(0x0F0F0F0F)) << np.uint64(4)) | ((bits & np.uint64(0xF0F0F0F0)) >> np.uint64(4))
    bits = ((bits & np.uint64(0x00FF00FF)) << np.uint64(8)) | ((bits & np.uint64(0xFF00FF00)) >> np.uint64(8))
    u2 = bits.astype(np.float64) / 4294967296.0
    u1 = (np.arange(n) + 0.5) / n
    return np.stack([u1, u2], axis=-1)


def _ggx_half_vectors(n: int, alpha: float) -> np.ndarray:
    """Local-frame GGX-distributed half vectors (n, 3) (z = normal) from Hammersley points."""
    u = hammersley(n)
    a2 = alpha * alpha
    cos_t = np.sqrt((1.0 - u[:, 0]) / (1.0 + (a2 - 1.0) * u[:, 0]))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)


def _lobe_weight(n_dot_l: np.ndarray, alpha: float, weight: str) -> np.ndarray:
    """Per-sample weight of the prefilter's lobe, for ``l`` drawn with density ``D(h) / 4`` (n = v).

    ``"smith"``: the BRDF lobe itself at ``n = v``, ``f (n.l) = D G1(v) G1(l) / (4 n.v)``,
    i.e. ``G1(l)`` per sample (separable Smith, as Mitsuba's ``roughconductor``);
    ``"cosine"``: Karis' ``n.l`` (narrower than the true lobe: measured 11 % low on a
    sphere at r = 0.6 against Mitsuba, 7 % with ``"smith"``).
    """
    if weight == "cosine":
        return n_dot_l
    if weight == "smith":
        a2 = alpha * alpha
        c = np.clip(n_dot_l, 1e-12, 1.0)
        return 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))
    raise ValueError(f"unknown prefilter weight {weight!r}; use 'smith' or 'cosine'")


def _mip_sampler(mip: CubeMip | PaddedMip):
    """A trilinear sampler ``f(dirs, lod)`` over a mip chain, its padded table built once."""
    table = mip if isinstance(mip, PaddedMip) else pad_mip(mip)
    return functools.partial(lookup_lod, table)


def _level_samples(roughness: float, samples: int, base_size: int, lod_bias: float, weight: str):
    """GGX-sampled local half vectors (m, 3), lobe weights (m,) and source lods (m,) of one level."""
    alpha = float(roughness) ** 2
    h_local = _ggx_half_vectors(samples, alpha)
    n_dot_h = h_local[:, 2]
    n_dot_l = 2.0 * n_dot_h * n_dot_h - 1.0
    keep = n_dot_l > 0.0
    h_local, n_dot_h, n_dot_l = h_local[keep], n_dot_h[keep], n_dot_l[keep]
    # pdf of l with n = v: D(h) (n.h) / (4 v.h) = D(h) / 4.
    a2 = alpha * alpha
    d = a2 / (np.pi * (n_dot_h**2 * (a2 - 1.0) + 1.0) ** 2)
    omega_s = 4.0 / (samples * d)
    omega_p = 4.0 * np.pi / (6.0 * base_size * base_size)
    lod = np.maximum(0.5 * np.log2(omega_s / omega_p) + lod_bias, 0.0)
    return h_local, _lobe_weight(n_dot_l, alpha, weight), lod


def _prefilter_group(source: CubeMip, size: int, roughness, samples: int, chunk: int, lod_bias: float,
                     weight: str) -> list[CubeMap]:
    """Prefiltered levels of one face ``size`` for several roughness values (> 0), in one scan
    (one compilation per size rather than per level)."""
    dtype = source.levels[0].faces.dtype
    per = [_level_samples(r, samples, source.levels[0].size, lod_bias, weight) for r in roughness]
    m = max(hl.shape[0] for hl, _, _ in per)
    mc = -(-m // chunk) * chunk

    def pad(x, fill):
        # Padded samples get zero weight.
        extra = np.broadcast_to(np.asarray(fill, np.float64), (mc - x.shape[0],) + x.shape[1:])
        return np.concatenate([x, extra])

    hs = np.stack([pad(hl, [0.0, 0.0, 1.0]) for hl, _, _ in per])  # (L, mc, 3)
    ws = np.stack([pad(w, 0.0) for _, w, _ in per])
    lods = np.stack([pad(ld, 0.0) for _, _, ld in per])
    norm = ws.sum(axis=1)
    nlev = len(per)
    hs = jnp.asarray(hs.reshape(nlev, -1, chunk, 3).transpose(1, 0, 2, 3), dtype)
    ws = jnp.asarray(ws.reshape(nlev, -1, chunk).transpose(1, 0, 2), dtype)
    lods = jnp.asarray(lods.reshape(nlev, -1, chunk).transpose(1, 0, 2), dtype)
    sample = _mip_sampler(source)
    nrm = _cube.texel_directions(size, dtype).reshape(-1, 3)
    t, b = frame(nrm)
    tt, bb, nn = t[:, None, None, :], b[:, None, None, :], nrm[:, None, None, :]

    def body(acc, xs):
        hc, wc, lc = xs  # (L, chunk, 3), (L, chunk), (L, chunk)
        h = tt * hc[None, ..., 0:1] + bb * hc[None, ..., 1:2] + nn * hc[None, ..., 2:3]
        l = 2.0 * dot(nn, h)[..., None] * h - nn
        vals = sample(l, jnp.broadcast_to(lc[None], l.shape[:-1]))
        return acc + jnp.einsum("nlkc,lk->nlc", vals, wc), None

    init = jnp.zeros((nrm.shape[0], nlev, source.levels[0].channels), dtype)
    acc, _ = jax.lax.scan(body, init, (hs, ws, lods))
    out = acc / jnp.asarray(norm, dtype)[None, :, None]
    return [CubeMap(out[:, k].reshape(6, size, size, -1)) for k in range(nlev)]


def _prefilter_level(source: CubeMip, size: int, roughness: float, samples: int, chunk: int, lod_bias: float = 1.0,
                     weight: str = "smith") -> CubeMap:
    """One prefiltered level of face ``size`` for perceptual ``roughness`` (> 0)."""
    return _prefilter_group(source, size, [roughness], samples, chunk, lod_bias, weight)[0]


def lobe_width(roughness: float) -> float:
    """Half width at half maximum (radians, in ``l``) of the GGX lobe at ``n = v``:
    ``2 atan(alpha sqrt(sqrt(2) - 1))``, alpha = r^2 (D falls to half at that ``n.h``)."""
    return 2.0 * float(np.arctan(float(roughness) ** 2 * np.sqrt(np.sqrt(2.0) - 1.0)))


def split_sum_levels(base_size: int, step: float = 1.0 / 16.0, texels_per_lobe: float = 4.0,
                     min_size: int = 8) -> tuple[tuple[float, ...], tuple[int, ...]]:
    """Roughness levels and face sizes for :func:`prefilter_ggx` used by the split sum.

    Levels every ``step`` in perceptual roughness from 0 to 1 (linear interpolation
    between neighbours then costs < 1 % on real maps; four levels, 0, 1/3, 2/3, 1, cost
    11 % at r = 0.1). Level ``k`` keeps the face size ``S_k``, a power of two, with at
    least ``texels_per_lobe`` texels (of angle ``pi / (2 S_k)``) across the lobe's half
    width (:func:`lobe_width`), clipped to ``[min_size, base_size]``: low roughness keeps
    the full resolution rather than halving per level, whose texels show as blocks when
    a sphere magnifies the reflection.
    """
    num = int(round(1.0 / step)) + 1
    rough = tuple(float(r) for r in np.linspace(0.0, 1.0, num))
    sizes = []
    for r in rough:
        if r <= 0.0:
            sizes.append(int(base_size))
            continue
        need = texels_per_lobe * (np.pi / 2.0) / max(lobe_width(r), 1e-9)
        sz = 1 << int(np.ceil(np.log2(max(need, 1.0))))
        sizes.append(int(min(base_size, max(min_size, sz))))
    return rough, tuple(sizes)


def prefilter_ggx(
    cube: CubeMap,
    num_levels: int | None = None,
    roughness=None,
    samples: int = 512,
    min_size: int = 4,
    chunk: int = 32,
    lod_bias: float = 0.0,
    sizes=None,
    weight: str = "smith",
) -> PrefilteredCube:
    """GGX-prefiltered chain: level ``k`` has roughness ``roughness[k]`` and face ``sizes[k]``.

    ``roughness``: perceptual roughness per level (alpha = r^2), non-decreasing; default
    ``linspace(0, 1, num_levels)``. ``sizes``: face size per level, non-increasing
    (default ``S / 2^k``, a classic mip chain; :func:`split_sum_levels` gives the
    split-sum's choice); ``num_levels`` defaults to the levels down to face ``min_size``.
    A level of roughness 0 is the (area-correctly reduced) map itself. ``samples`` GGX
    importance samples per texel with filtered lookups (module doc); ``lod_bias`` is
    added to the sample's source level (Karis and Filament use +1 for smoother, blurrier
    results; 0 is closer to the true lobe integral). ``weight``: the lobe,
    ``"smith"`` (the BRDF at n = v, ``D G1(l)``, what a renderer integrates) or
    ``"cosine"`` (Karis' ``D (n.l)``). Linear in ``cube``, so differentiable with respect to it.
    """
    size = cube.size
    avail = {size >> k for k in range(size.bit_length()) if size % (1 << k) == 0}
    if sizes is None:
        max_levels = 1
        while size >> max_levels >= min_size and (size >> (max_levels - 1)) % 2 == 0:
            max_levels += 1
        if num_levels is None:
            num_levels = len(roughness) if roughness is not None else max_levels
        num_levels = int(num_levels)
        if num_levels > max_levels:
            raise ValueError(f"a face of {size} texels gives at most {max_levels} levels down to {min_size}, not {num_levels}")
        sizes = tuple(size >> k for k in range(num_levels))
    else:
        sizes = tuple(int(v) for v in sizes)
        num_levels = len(sizes) if num_levels is None else int(num_levels)
        if any(v not in avail for v in sizes) or any(b > a for a, b in zip(sizes, sizes[1:])):
            raise ValueError(f"sizes must be non-increasing mip sizes of a face of {size} texels; got {sizes}")
    if roughness is None:
        roughness = np.linspace(0.0, 1.0, num_levels) if num_levels > 1 else np.zeros(1)
    roughness = tuple(float(r) for r in np.asarray(roughness, np.float64).reshape(-1))
    if len(roughness) != num_levels or len(sizes) != num_levels or any(b < a for a, b in zip(roughness, roughness[1:])):
        raise ValueError("roughness and sizes must give one value per level, roughness non-decreasing")
    faces = _prefilter_faces(cube.faces, roughness, sizes, int(samples), int(chunk), float(lod_bias), weight)
    return PrefilteredCube(tuple(CubeMap(f) for f in faces), roughness)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _prefilter_faces(faces, roughness, sizes, samples, chunk, lod_bias, weight):
    # One compiled program per level layout: eager execution of the scans is ~100x slower.
    source = mipmap(CubeMap(faces))
    avail = {lv.size: lv for lv in source.levels}
    levels: list = [avail[sk].faces if r <= 0.0 else None for r, sk in zip(roughness, sizes)]
    for sk in sorted(set(sizes)):
        group = [k for k, (r, s2) in enumerate(zip(roughness, sizes)) if s2 == sk and r > 0.0]
        if group:
            for k, lv in zip(group, _prefilter_group(source, sk, [roughness[k] for k in group], samples, chunk,
                                                      lod_bias, weight)):
                levels[k] = lv.faces
    return tuple(levels)


def roughness_to_lod(mip: PrefilteredCube, roughness: Float[Array, "..."] | float) -> Float[Array, "..."]:
    """Fractional level of detail at which ``mip`` holds ``roughness`` (piecewise linear in r)."""
    r_levels = jnp.asarray(mip.roughness)
    return jnp.interp(jnp.asarray(roughness, r_levels.dtype), r_levels, jnp.arange(len(mip.roughness), dtype=r_levels.dtype))


# --------------------------------------------------------------------------------------
# Split-sum table


def _smith_g2(n_dot_v, n_dot_l, alpha, geometry: str):
    if geometry == "smith":
        a2 = alpha * alpha

        def lam(mu):
            mu2 = mu * mu
            return 0.5 * (-1.0 + jnp.sqrt(1.0 + a2 * (1.0 - mu2) / mu2))

        return 1.0 / (1.0 + lam(n_dot_v) + lam(n_dot_l))
    if geometry == "separable":
        a2 = alpha * alpha

        def g1(mu):
            return 2.0 * mu / (mu + jnp.sqrt(a2 + (1.0 - a2) * mu * mu))

        return g1(n_dot_v) * g1(n_dot_l)
    if geometry == "schlick":
        k = alpha / 2.0
        return (n_dot_v / (n_dot_v * (1.0 - k) + k)) * (n_dot_l / (n_dot_l * (1.0 - k) + k))
    raise ValueError(f"unknown geometry term {geometry!r}; use 'smith', 'separable' or 'schlick'")


def _split_sum_values(n_dot_v, roughness, samples: int, geometry: str, dtype, nodes: int | None = None):
    """(A, B) at arrays of n.v and perceptual roughness (same shape), GGX importance sampled;
    with ``nodes``, the (..., nodes) Fresnel-node weights instead (:func:`split_sum_fresnel_table`)."""
    u = jnp.asarray(hammersley(samples), dtype)
    alpha = (roughness * roughness)[..., None]
    a2 = alpha * alpha
    cos_h = jnp.sqrt((1.0 - u[:, 0]) / (1.0 + (a2 - 1.0) * u[:, 0]))
    sin_h = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_h * cos_h))
    phi = 2.0 * jnp.pi * u[:, 1]
    nv = n_dot_v[..., None]
    v = (jnp.sqrt(jnp.maximum(0.0, 1.0 - nv * nv)), jnp.zeros_like(nv), nv)
    h = (sin_h * jnp.cos(phi), sin_h * jnp.sin(phi), cos_h)
    v_dot_h = v[0] * h[0] + v[1] * h[1] + v[2] * h[2]
    n_dot_l = 2.0 * v_dot_h * h[2] - nv
    ok = n_dot_l > 0.0
    nl = jnp.where(ok, n_dot_l, 1.0)
    vh = jnp.maximum(v_dot_h, 0.0)
    g = _smith_g2(nv, nl, alpha, geometry)
    # Sample weight for h ~ D (n.h): f (n.l) / pdf_l = G (v.h) / ((n.h)(n.v)).
    g_vis = jnp.where(ok, g * vh / (cos_h * nv), 0.0)
    if nodes is not None:
        # Hat-function (linear interpolation) weights of v.h on the Fresnel nodes.
        pos = vh * (nodes - 1)
        j0 = jnp.clip(jnp.floor(pos), 0, nodes - 2)
        fr = pos - j0
        grid = jnp.arange(nodes, dtype=dtype)
        hat = (jnp.where(grid == j0[..., None], 1.0 - fr[..., None], 0.0)
               + jnp.where(grid == j0[..., None] + 1, fr[..., None], 0.0))
        return jnp.mean(g_vis[..., None] * hat, axis=-2)
    fc = (1.0 - vh) ** 5
    a = jnp.mean((1.0 - fc) * g_vis, axis=-1)
    b = jnp.mean(fc * g_vis, axis=-1)
    return a, b


def split_sum_table(n: int = 32, samples: int = 8192, geometry: str = "smith", dtype=jnp.float32) -> Float[Array, "n n 2"]:
    """The (n, n, 2) split-sum table ``[i, j] = (A, B)`` at ``n.v = (i + 0.5) / n`` and
    perceptual roughness ``r = (j + 0.5) / n`` (texel centres; alpha = r^2).

    ``samples`` Hammersley GGX samples per entry (grazing n.v needs thousands: 8192 give
    ~1e-3 against a brute-force integral). Rows are computed one at a time (lax.map).
    """
    c = (jnp.arange(n, dtype=dtype) + 0.5) / n

    def row(nv):
        a, b = _split_sum_values(jnp.full((n,), nv, dtype), c, samples, geometry, dtype)
        return jnp.stack([a, b], axis=-1)

    return jax.lax.map(row, c)


def split_sum_fresnel_table(n: int = 32, nodes: int = 33, samples: int = 8192, geometry: str = "separable",
                            dtype=jnp.float32) -> Float[Array, "n n nodes"]:
    """Fresnel-aware split-sum table: ``[i, j, m]`` weights ``W_m`` such that, for any
    Fresnel curve ``F(c)`` of ``c = v.h`` (conductor with complex IOR per channel,
    dielectric, Schlick),

        int F(v.h) D G / (4 (n.l)(n.v)) (n.l) dl  ~=  sum_m W_m(n.v, r) F(m / (nodes - 1)),

    i.e. ``F`` replaced by its piecewise-linear interpolant on ``nodes`` equispaced ``c``
    (error O(h^2 F''), below 1e-3 for the presets with 33 nodes). Rows and columns as
    :func:`split_sum_table`; ``sum_m W_m = A + B``, and Schlick's F gives back ``f0 A + B``
    up to the interpolation. ``geometry`` as :func:`split_sum_table`, default the separable
    Smith G1(v) G1(l) of Mitsuba's ``roughconductor``.
    """
    c = (jnp.arange(n, dtype=dtype) + 0.5) / n
    return jax.lax.map(lambda nv: _split_sum_values(jnp.full((n,), nv, dtype), c, samples, geometry, dtype, nodes), c)


@functools.lru_cache(maxsize=8)
def cached_split_sum_fresnel_table(n: int, nodes: int, samples: int, geometry: str) -> np.ndarray:
    """:func:`split_sum_fresnel_table` as a host array, built once per process and cached
    (read-only use): a constant of the shading, independent of map and material."""
    with jax.ensure_compile_time_eval():
        return np.asarray(split_sum_fresnel_table(n, nodes, samples, geometry))


def fresnel_nodes(nodes: int, dtype=jnp.float32) -> Float[Array, "nodes"]:
    """The ``c = v.h`` values at which :func:`ggx_split_sum_fresnel` evaluates ``F``."""
    return jnp.linspace(0.0, 1.0, nodes, dtype=dtype)


def split_sum_lookup(table: Float[Array, "n n 2"], n_dot_v, roughness) -> Float[Array, "... 2"]:
    """Bilinear lookup of the split-sum table (clamped to the texel centres at the borders)."""
    n = table.shape[0]
    x = jnp.clip(jnp.asarray(n_dot_v) * n - 0.5, 0.0, n - 1.0)
    y = jnp.clip(jnp.asarray(roughness) * n - 0.5, 0.0, n - 1.0)
    x, y = jnp.broadcast_arrays(x, y)
    x0 = jnp.clip(jnp.floor(x), 0, n - 2).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, n - 2).astype(jnp.int32)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    v00, v01 = table[x0, y0], table[x0, y0 + 1]
    v10, v11 = table[x0 + 1, y0], table[x0 + 1, y0 + 1]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


def ggx_split_sum(
    mip: PrefilteredCube,
    table: Float[Array, "n n 2"],
    normals: Float[Array, "... 3"],
    view_dirs: Float[Array, "... 3"],
    roughness,
    f0,
) -> Float[Array, "... C"]:
    """Specular radiance ``prefiltered(R, r) * (f0 A + B)`` (module doc).

    ``view_dirs`` point from the surface toward the eye; ``roughness`` is perceptual
    (alpha = r^2), scalar or per point; ``f0`` scalar, (C,) or (..., C).
    """
    n = safe_normalize(jnp.asarray(normals))
    v = safe_normalize(jnp.asarray(view_dirs))
    n_dot_v = jnp.clip(dot(n, v), 1e-4, 1.0)
    r_dir = 2.0 * dot(n, v)[..., None] * n - v
    rough = jnp.broadcast_to(jnp.asarray(roughness, n.dtype), n_dot_v.shape)
    lod = roughness_to_lod(mip, rough)
    pref = _mip_sampler(mip)(r_dir, lod)
    ab = split_sum_lookup(table, n_dot_v, rough)
    return pref * (jnp.asarray(f0, pref.dtype) * ab[..., 0:1] + ab[..., 1:2])


def ggx_split_sum_fresnel(
    mip: PrefilteredCube,
    fresnel_table: Float[Array, "n n M"],
    normals: Float[Array, "... 3"],
    view_dirs: Float[Array, "... 3"],
    roughness,
    fresnel_at_nodes: Float[Array, "M C"],
) -> Float[Array, "... C"]:
    """Split sum with the exact Fresnel curve: ``prefiltered(R, r) * sum_m W_m(n.v, r) F_m``.

    ``fresnel_table``: :func:`split_sum_fresnel_table`; ``fresnel_at_nodes``: the
    material's ``F`` (per channel) at :func:`fresnel_nodes` (e.g. the conductor Fresnel
    of its complex IOR), so no Schlick scale/bias is involved. Differentiable in the map,
    ``F`` (hence eta, k) and roughness.
    """
    n = safe_normalize(jnp.asarray(normals))
    v = safe_normalize(jnp.asarray(view_dirs))
    n_dot_v = jnp.clip(dot(n, v), 1e-4, 1.0)
    r_dir = 2.0 * dot(n, v)[..., None] * n - v
    rough = jnp.broadcast_to(jnp.asarray(roughness, n.dtype), n_dot_v.shape)
    pref = _mip_sampler(mip)(r_dir, roughness_to_lod(mip, rough))
    w = split_sum_lookup(jnp.asarray(fresnel_table, n.dtype), n_dot_v, rough)
    return pref * (w @ jnp.asarray(fresnel_at_nodes, n.dtype))


# --------------------------------------------------------------------------------------
# Prefiltering with points rotated per texel (for smooth residual maps)


@functools.lru_cache(maxsize=16)
def _texel_shifts_np(size: int) -> np.ndarray:
    """Per-texel Cranley-Patterson shifts (6 S^2, 2) from the R2 sequence (Roberts 2018):
    neighbouring texels get well-spread shifts, so no two see the same sample pattern."""
    g = 1.32471795724474602596
    t = np.arange(6 * size * size, dtype=np.float64)
    return np.mod(0.5 + t[:, None] * np.array([1.0 / g, 1.0 / (g * g)]), 1.0)


def prefilter_ggx_rotated(cube: CubeMap, roughness: float, size: int, samples: int = 32, chunk: int = 8,
                          lod_bias: float = 0.5) -> PrefilteredCube:
    """One GGX-prefiltered level (face ``size``, perceptual ``roughness`` > 0) of ``cube``.

    The same lobe as :func:`prefilter_ggx` (``n = v = R``, Smith weight ``G1(l)``):
    ``samples`` GGX half vectors per texel with filtered importance sampling (each sample
    reads the source mip whose texel solid angle matches ``4 / (samples D(h))``), but the
    Hammersley points are Cranley-Patterson shifted *per texel* (:func:`_texel_shifts_np`),
    so the error is noise at texel scale rather than the same pattern (a "star" of copies
    of a bright source) everywhere. ``size`` must be a mip size of ``cube``. Linear in
    ``cube``; returns a one-level :class:`PrefilteredCube`.
    """
    if not roughness > 0.0:
        raise ValueError(f"roughness must be > 0 for prefiltering; got {roughness}")
    sizes = {cube.size >> k for k in range(cube.size.bit_length()) if cube.size % (1 << k) == 0}
    if size not in sizes:
        raise ValueError(f"size {size} is not a mip size of a face of {cube.size}")
    faces = _prefilter_rotated_faces(cube.faces, float(roughness), int(size), int(samples), int(chunk),
                                     float(lod_bias))
    return PrefilteredCube((CubeMap(faces),), (float(roughness),))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def _prefilter_rotated_faces(faces, roughness, size, samples, chunk, lod_bias):
    dtype = faces.dtype
    source = mipmap(CubeMap(faces))
    base = source.levels[0].size
    alpha = roughness * roughness
    a2 = alpha * alpha
    chunk = max(1, min(chunk, samples))
    nchunks = -(-samples // chunk)
    u = np.zeros((nchunks * chunk, 2))
    u[:samples] = hammersley(samples)
    valid = np.zeros(nchunks * chunk)
    valid[:samples] = 1.0
    pts = jnp.asarray(u.reshape(nchunks, chunk, 2), dtype)
    val = jnp.asarray(valid.reshape(nchunks, chunk), dtype)
    shift = jnp.asarray(_texel_shifts_np(size), dtype)[:, None, :]
    sample = _mip_sampler(source)
    nrm = _cube.texel_directions(size, dtype).reshape(-1, 3)
    t, b = frame(nrm)
    omega_p = 4.0 * np.pi / (6.0 * base * base)

    def body(carry, xs):
        acc, wsum = carry
        p, ok = xs
        uu = jnp.mod(p[None] + shift, 1.0)  # (T, chunk, 2)
        cos_h = jnp.sqrt((1.0 - uu[..., 0]) / (1.0 + (a2 - 1.0) * uu[..., 0]))
        sin_h = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_h * cos_h))
        phi = 2.0 * jnp.pi * uu[..., 1]
        hx, hy = sin_h * jnp.cos(phi), sin_h * jnp.sin(phi)
        n_dot_l = 2.0 * cos_h * cos_h - 1.0
        # l = 2 (n.h) h - n in world space.
        l = (2.0 * cos_h[..., None]) * (hx[..., None] * t[:, None] + hy[..., None] * b[:, None]
                                        + cos_h[..., None] * nrm[:, None]) - nrm[:, None]
        c = jnp.clip(n_dot_l, 1e-6, 1.0)
        g1 = 2.0 * c / (c + jnp.sqrt(a2 + (1.0 - a2) * c * c))
        w = jnp.where(n_dot_l > 0.0, g1, 0.0) * ok[None]
        den = sin_h * sin_h + a2 * cos_h * cos_h
        d = a2 / (jnp.pi * den * den)
        lod = jnp.maximum(0.5 * jnp.log2(4.0 / (samples * d * omega_p)) + lod_bias, 0.0)
        vals = sample(l, lod)
        return (acc + jnp.einsum("tkc,tk->tc", vals, w), wsum + w.sum(-1)), None

    chans = faces.shape[-1]
    init = (jnp.zeros((nrm.shape[0], chans), dtype), jnp.zeros((nrm.shape[0],), dtype))
    (acc, wsum), _ = jax.lax.scan(body, init, (pts, val))
    return (acc / jnp.maximum(wsum, 1e-30)[:, None]).reshape(6, size, size, chans)


def mip_sampler(mip: CubeMip | PaddedMip):
    """A trilinear sampler ``f(dirs (..., 3), lod (...)) -> (..., C)`` over ``mip``, with its
    padded table built once (use it inside loops rather than ``maps.lookup_lod``; pass a
    :class:`~envmap_jax.maps.cubemap.PaddedMip` to build it outside the program)."""
    return _mip_sampler(mip)
