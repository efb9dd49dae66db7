"""Shading: Fresnel terms (Schlick, exact dielectric, exact conductor with complex IOR per channel)
and the shading of a G-buffer under an environment map (mirror, diffuse, GGX glossy, plastic).

All functions take the cosine between the viewing direction and the (micro)surface normal,
``cos = n . v``, with leading batch dimensions, and broadcast it against per-channel
material parameters: ``cos`` of shape (...) is given a trailing channel axis, so that
``fresnel_conductor(cos (...), eta (3,), k (3,)) -> (..., 3)``. Values and gradients are
finite for every input (grazing ``cos = 0``, ``k = 0``, total internal reflection): square
roots go through :func:`safe_sqrt` and denominators are bounded away from zero.

Conductor presets (``CONDUCTOR_PRESETS``) are Mitsuba 3's built-in conductor materials
``"Cr"``, ``"Ag"``, ``"Al"``, ``"Au"`` as Mitsuba 3.9.1's ``scalar_rgb`` variant uses them
(its spectral ``data/ior/*.eta.spd / *.k.spd`` tables, from PBRT-v3 / Palik's Handbook of
Optical Constants, reduced to linear sRGB by Mitsuba; read back with
``mi.traverse(mi.load_dict({"type": "conductor", "material": "Cr"}))``), so that renders
compared against Mitsuba use the very same constants.
"""

from __future__ import annotations

import math as _math
from typing import NamedTuple

import jax as _jax
import jax.numpy as jnp
import numpy as _np
from jaxtyping import Array, Float

from ..lighting import specular as _spec
from ..lighting.irradiance import irradiance as _irradiance  # ``irradiance`` is shade_diffuse's argument
from ..lighting.quadrature import map_blocks
from ..lighting.split_specular import SplitSpecular, shade_lights_ggx
from ..maps import cubemap as _cm
from ..maps import latlong as _ll
from ..maps.convert import to_cube
from ..maps.lookup import lookup as _lookup
from ..maps.sphere import dot as _dot, frame as _frame, reflect as _reflect, safe_normalize as _safe_normalize
from ..maps.sphere import safe_sqrt
from .camera import radical_inverse_base2

_DEN_MIN = 1e-12

# eta (real part) and k (extinction) of the complex index of refraction, linear sRGB channels.
CONDUCTOR_PRESETS: dict[str, dict[str, tuple[float, float, float]]] = {
    "chrome": {
        "eta": (4.3696675300598145, 2.9165053367614746, 1.6549046039581299),
        "k": (5.206546783447266, 4.231306076049805, 3.7546987533569336),
    },
    "silver": {
        "eta": (0.15527619421482086, 0.11672795563936234, 0.13838763535022736),
        "k": (4.828354358673096, 3.122222423553467, 2.1469011306762695),
    },
    "aluminium": {
        "eta": (1.6575008630752563, 0.8804047107696533, 0.521244466304779),
        "k": (9.223811149597168, 6.26950216293335, 4.8370041847229),
    },
    "gold": {
        "eta": (0.14303597807884216, 0.3753070831298828, 1.4420453310012817),
        "k": (3.982996940612793, 2.38555645942688, 1.6033592224121094),
    },
}
"""Complex IOR ``eta + i k`` per linear-sRGB channel (Mitsuba 3 presets Cr, Ag, Al, Au)."""

MITSUBA_CONDUCTOR_NAMES = {"chrome": "Cr", "silver": "Ag", "aluminium": "Al", "gold": "Au"}
"""Our preset name -> Mitsuba 3's ``conductor`` ``material`` name (same constants)."""


def _with_channels(cos, *params):
    """Broadcast ``cos`` (...) against per-channel params (C,) -> arrays of shape (..., C)."""
    cos = jnp.asarray(cos)
    params = [jnp.asarray(p, dtype=cos.dtype if jnp.issubdtype(cos.dtype, jnp.floating) else None) for p in params]
    if any(p.ndim > 0 for p in params):
        cos = cos[..., None]
    return (cos, *params)


def fresnel_schlick(cos: Float[Array, "..."], f0: Float[Array, "*C"]) -> Float[Array, "... *C"]:
    """Schlick's approximation ``F = f0 + (1 - f0) (1 - cos)^5``, ``cos`` clamped to [0, 1].

    ``f0`` is the reflectance at normal incidence: a scalar or per channel (C,).
    """
    cos, f0 = _with_channels(cos, f0)
    m = 1.0 - jnp.clip(cos, 0.0, 1.0)
    m2 = m * m
    return f0 + (1.0 - f0) * (m2 * m2 * m)


def fresnel_dielectric(cos: Float[Array, "..."], eta: Float[Array, "*C"]) -> Float[Array, "... *C"]:
    """Exact unpolarised Fresnel reflectance of a smooth dielectric interface.

    ``eta = n_t / n_i`` is the relative index (e.g. 1.5 for glass seen from air); ``cos``
    is measured on the incident side (``cos < 0`` means arriving from inside, where the
    relative index is ``1 / eta``, as in Mitsuba's ``fresnel``). With
    ``cos_t = sqrt(1 - (1 - cos^2) / eta^2)``,

        r_s = (cos - eta cos_t) / (cos + eta cos_t),  r_p = (eta cos - cos_t) / (eta cos + cos_t),
        F = (r_s^2 + r_p^2) / 2,

    and ``F = 1`` under total internal reflection.
    """
    cos, eta = _with_channels(cos, eta)
    inside = cos < 0
    eta_eff = jnp.where(inside, 1.0 / eta, eta)
    ci = jnp.abs(cos)
    sin2_t = (1.0 - ci * ci) / (eta_eff * eta_eff)
    tir = sin2_t >= 1.0
    ct = safe_sqrt(1.0 - sin2_t)
    rs = (ci - eta_eff * ct) / jnp.maximum(ci + eta_eff * ct, _DEN_MIN)
    rp = (eta_eff * ci - ct) / jnp.maximum(eta_eff * ci + ct, _DEN_MIN)
    return jnp.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


def fresnel_conductor(
    cos: Float[Array, "..."], eta: Float[Array, "*C"], k: Float[Array, "*C"]
) -> Float[Array, "... *C"]:
    """Exact unpolarised Fresnel reflectance of a conductor with complex index ``eta + i k``.

    The closed form of PBRT (3rd ed., 8.2.1) and Mitsuba's ``fresnel_conductor``: with
    ``c = cos`` (clamped to [0, 1]), ``s2 = 1 - c^2``, ``t0 = eta^2 - k^2 - s2``,
    ``|a^2 + b^2| = sqrt(t0^2 + 4 eta^2 k^2)``, ``a = sqrt((|a^2+b^2| + t0) / 2)``,

        R_s = (|a^2+b^2| + c^2 - 2 a c) / (|a^2+b^2| + c^2 + 2 a c),
        R_p = R_s (c^2 |a^2+b^2| + s2^2 - 2 a c s2) / (c^2 |a^2+b^2| + s2^2 + 2 a c s2),
        F = (R_s + R_p) / 2.

    ``k = 0`` reduces to :func:`fresnel_dielectric` (outside incidence). ``F -> 1`` at grazing.
    """
    cos, eta, k = _with_channels(cos, eta, k)
    c = jnp.clip(cos, 0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    eta2, k2 = eta * eta, k * k
    t0 = eta2 - k2 - s2
    a2pb2 = safe_sqrt(t0 * t0 + 4.0 * eta2 * k2)
    a = safe_sqrt(0.5 * (a2pb2 + t0))
    t1 = a2pb2 + c2
    t2 = 2.0 * c * a
    rs = (t1 - t2) / jnp.maximum(t1 + t2, _DEN_MIN)
    t3 = c2 * a2pb2 + s2 * s2
    t4 = t2 * s2
    rp = rs * (t3 - t4) / jnp.maximum(t3 + t4, _DEN_MIN)
    return 0.5 * (rp + rs)


def conductor_preset(name: str) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(eta, k)`` arrays of a preset in :data:`CONDUCTOR_PRESETS` (KeyError lists the names)."""
    try:
        p = CONDUCTOR_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown conductor {name!r}; presets are {sorted(CONDUCTOR_PRESETS)}") from None
    return jnp.asarray(p["eta"], jnp.float32), jnp.asarray(p["k"], jnp.float32)


# ======================================================================================
# Shading of a G-buffer
#
# Notation: ``n`` unit shading normal, ``v`` unit direction from the surface to the eye,
# ``l`` a direction light arrives from, ``h`` a microfacet normal, ``r = reflect(-v, n) =
# 2 (n.v) n - v`` the mirror direction. ``L(w)`` is the map's radiance looking along ``w``.
# Every ``shade_*`` function returns the outgoing radiance (..., C) at every G-buffer
# entry (misses included, where it is meaningless; :func:`composite` masks them).


def fresnel(material, cos: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """The material's Fresnel term at ``cos = v . h`` (h = n for smooth surfaces), times its tint."""
    cos = jnp.asarray(cos)
    if material.fresnel == "none":
        f = jnp.ones(cos.shape + (3,), cos.dtype)
    elif material.fresnel == "schlick":
        f = fresnel_schlick(cos, material.f0)
    elif material.fresnel == "dielectric":
        f = fresnel_dielectric(jnp.clip(cos, 0.0, 1.0), material.eta)
    elif material.fresnel == "conductor":
        f = fresnel_conductor(cos, material.eta, material.k)
    else:
        raise ValueError(f"unknown Fresnel model {material.fresnel!r}")
    return f * material.tint


def mirror_direction(gbuf) -> Float[Array, "... 3"]:
    """``r = reflect(-v, n) = 2 (n . v) n - v`` in world space."""
    return _reflect(-gbuf.view, gbuf.normal)


def _front(gbuf) -> Float[Array, "... 1"]:
    # Mitsuba's BSDFs are one-sided: a shading normal facing away from the viewer (which
    # smooth mesh normals can do near silhouettes) reflects nothing.
    return (_dot(gbuf.normal, gbuf.view) > 0)[..., None].astype(gbuf.view.dtype)


def shade_mirror(env, gbuf, material, filter: str = "bilinear") -> Float[Array, "... C"]:
    """Smooth specular reflection: ``L_o = F(n . v) L(r)``, ``r = reflect(-v, n)``."""
    r = mirror_direction(gbuf)
    cos = jnp.clip(_dot(gbuf.normal, gbuf.view), 0.0, 1.0)
    return fresnel(material, cos) * _lookup(env, r, filter) * _front(gbuf)


# --------------------------------------------------------------------------------------
# GGX microfacet model (Walter et al. 2007; Heitz 2014/2018), isotropic alpha.


def ggx_ndf(cos_h: Float[Array, "..."], alpha) -> Float[Array, "..."]:
    """GGX normal distribution ``D(h) = a^2 / (pi ((a^2 - 1) cos^2 + 1)^2)`` (0 below the surface)."""
    a2 = jnp.asarray(alpha) ** 2
    c2 = jnp.clip(cos_h, 0.0, 1.0) ** 2
    den = _math.pi * ((a2 - 1.0) * c2 + 1.0) ** 2
    ok = (cos_h > 0) & (den > 1e-30)
    return jnp.where(ok, a2 / jnp.where(ok, den, 1.0), 0.0)


def smith_g1(cos: Float[Array, "..."], alpha) -> Float[Array, "..."]:
    """Smith masking of GGX, ``G1 = 2 c / (c + sqrt(a^2 + (1 - a^2) c^2))`` for ``c = n . w > 0`` (else 0)."""
    a2 = jnp.asarray(alpha) ** 2
    c = jnp.clip(cos, 0.0, 1.0)
    root = safe_sqrt(a2 + (1.0 - a2) * c * c)
    den = c + root
    ok = (cos > 0) & (den > 1e-12)  # double where: no 0/0 in the unused branch's gradient
    return jnp.where(ok, 2.0 * c / jnp.where(ok, den, 1.0), 0.0)


def vndf_frame(v_local: Float[Array, "... 3"], alpha):
    """The part of :func:`sample_ggx_vndf` that depends on the view only: the stretched
    view ``vh``, its orthonormal frame ``t1, t2`` and the blend ``s = (1 + vh_z) / 2``
    (hoisted out of a loop over samples)."""
    alpha = jnp.asarray(alpha)
    vh = _safe_normalize(jnp.stack([alpha * v_local[..., 0], alpha * v_local[..., 1], v_local[..., 2]], -1))
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    has = lensq > 1e-20
    inv = jnp.where(has, _jax.lax.rsqrt(jnp.where(has, lensq, 1.0)), 0.0)
    t1 = jnp.where(has[..., None], jnp.stack([-vh[..., 1] * inv, vh[..., 0] * inv, jnp.zeros_like(inv)], -1),
                   jnp.array([1.0, 0.0, 0.0], vh.dtype))
    t2 = jnp.cross(vh, t1)
    return vh, t1, t2, 0.5 * (1.0 + vh[..., 2])


def vndf_from_frame(frame, alpha, rad, cos_phi, sin_phi) -> Float[Array, "... 3"]:
    """The microfacet normal of :func:`sample_ggx_vndf` from its view frame
    (:func:`vndf_frame`) and the disc point ``rad (cos phi, sin phi)``,
    ``rad = sqrt(u_0)``, ``phi = 2 pi u_1``."""
    vh, t1, t2, s = frame
    alpha = jnp.asarray(alpha)
    p1 = rad * cos_phi
    p2 = (1.0 - s) * safe_sqrt(1.0 - p1 * p1) + s * (rad * sin_phi)
    p3 = safe_sqrt(1.0 - p1 * p1 - p2 * p2)
    nh = p1[..., None] * t1 + p2[..., None] * t2 + p3[..., None] * vh
    return _safe_normalize(jnp.stack([alpha * nh[..., 0], alpha * nh[..., 1], jnp.maximum(nh[..., 2], 0.0)], -1))


def sample_ggx_vndf(v_local: Float[Array, "... 3"], alpha, u: Float[Array, "... 2"]) -> Float[Array, "... 3"]:
    """A microfacet normal drawn from GGX's distribution of visible normals (Heitz 2018).

    ``v_local``: the view direction in the local frame (normal = +Z), ``u`` uniform in
    [0, 1)^2. The density of ``h`` is ``G1(v) max(0, v.h) D(h) / (n . v)``. At ``alpha = 0``
    it returns +Z exactly, so the GGX paths reduce to the mirror.
    """
    phi = 2.0 * _math.pi * u[..., 1]
    return vndf_from_frame(vndf_frame(v_local, alpha), alpha, safe_sqrt(u[..., 0]), jnp.cos(phi), jnp.sin(phi))


def hammersley(n: int) -> _np.ndarray:
    """``n`` points of the 2-D Hammersley set ``((k + 1/2) / n, radical_inverse_2(k))``."""
    k = _np.arange(n)
    return _np.stack([(k + 0.5) / n, radical_inverse_base2(k)], axis=-1)


def sobol02(n: int) -> _np.ndarray:
    """The first ``n`` points of the 2-D Sobol (0, 2)-sequence in base 2: ``(radical_inverse_2(k),
    y_k)``, ``y_k`` the XOR of the direction numbers ``v_i = v_{i-1} xor (v_{i-1} >> 1)``
    (``v_1 = 1/2``) over the set bits of ``k``. Every run of ``2^m`` consecutive points
    starting at a multiple of ``2^m`` is a (0, m, 2)-net: one point in each of the ``2^m``
    elementary intervals of every shape, so a pixel's sub-samples can each take one run
    and still, all together, form the net of their union (:func:`shade_ggx_fis`)."""
    k = _np.arange(n, dtype=_np.uint64)
    y = _np.zeros(n, _np.uint64)
    v = _np.uint64(1 << 31)
    for i in range(max(int(n - 1).bit_length(), 1)):
        y ^= _np.where((k >> _np.uint64(i)) & _np.uint64(1), v, _np.uint64(0))
        v = v ^ (v >> _np.uint64(1))
    return _np.stack([radical_inverse_base2(k.astype(_np.int64)), y.astype(_np.float64) / 2.0**32], axis=-1)


def shade_ggx_reference(
    env,
    gbuf,
    material,
    num_samples: int = 256,
    key: _jax.Array | None = None,
    chunk: int = 32,
    filter: str = "bilinear",
) -> Float[Array, "... C"]:
    """Reference GGX reflection by importance sampling the visible normals against the map.

    GGX ``alpha = roughness^2`` (``roughness`` is the perceptual roughness, as in the
    lighting stage and Karis 2013; Mitsuba's ``alpha`` is our ``roughness**2``).
    ``L_o = int f(v, l) L(l) (n . l) dl`` with ``f = F(v.h) D(h) G1(v) G1(l) / (4 (n.v)(n.l))``
    (Smith separable masking, as Mitsuba 3's ``roughconductor``). Drawing ``h`` from the
    visible-normal density and ``l = reflect(-v, h)`` (pdf ``D_v(h) / (4 v.h)``) gives the
    estimator ``F(v.h) G1(l) L(l)``, averaged over ``num_samples`` Hammersley points
    Cranley-Patterson rotated per shading point (by ``key``, default a fixed key), in
    chunks of ``chunk`` samples to bound memory. Differentiable in the map, roughness and
    Fresnel parameters (the samples are reparameterised).
    """
    n, v = gbuf.normal, gbuf.view
    t, b = _frame(n)
    v_local = jnp.stack([_dot(v, t), _dot(v, b), _dot(v, n)], -1)
    batch = n.shape[:-1]
    chunk = max(1, min(chunk, num_samples))
    num_chunks = -(-num_samples // chunk)
    total = num_chunks * chunk
    base = jnp.asarray(hammersley(total), n.dtype).reshape(num_chunks, chunk, 2)
    key = _jax.random.PRNGKey(0) if key is None else key
    shift = _jax.random.uniform(key, batch + (1, 2), n.dtype)
    alpha = material.roughness * material.roughness  # perceptual roughness -> GGX alpha

    def body(acc, pts):
        u = jnp.mod(pts + shift, 1.0)  # (..., chunk, 2)
        vl = v_local[..., None, :]
        h = sample_ggx_vndf(vl, alpha, u)
        vdoth = _dot(vl, h)
        l_local = 2.0 * vdoth[..., None] * h - vl
        weight = fresnel(material, vdoth) * smith_g1(l_local[..., 2], alpha)[..., None]
        l_world = (l_local[..., 0:1] * t[..., None, :] + l_local[..., 1:2] * b[..., None, :]
                   + l_local[..., 2:3] * n[..., None, :])
        radiance = _lookup(env, l_world, filter)
        return acc + jnp.sum(weight * radiance, axis=-2), None

    chans = _lookup(env, n[..., :1, :], filter).shape[-1]
    acc0 = jnp.zeros(batch + (chans,), n.dtype)
    acc, _ = _jax.lax.scan(body, acc0, base)
    return acc / total * _front(gbuf)


class PixelSamples(NamedTuple):
    """Which of a pixel's ``count`` sub-pixel shading points this is (``index``, traced
    in the renderer's loop), with the sub-sample's own random ``key`` and the ``pixel_key``
    its pixel shares. Passed as the ``key`` of the shading functions: the reference path
    draws from ``key``; filtered importance sampling splits one point set of the pixel
    between its sub-samples (:func:`shade_ggx_fis`)."""

    key: _jax.Array
    pixel_key: _jax.Array
    index: _jax.Array
    count: int


def _own_key(key):
    """The random key of one shading point (a :class:`PixelSamples`' own, or ``key``)."""
    return key.key if isinstance(key, PixelSamples) else key


def shade_ggx_fis(
    mip,
    gbuf,
    material,
    num_samples: int = 16,
    key: _jax.Array | None = None,
    lod_bias: float = 0.0,
) -> Float[Array, "... C"]:
    """GGX reflection of a smooth map by filtered importance sampling (Krivanek & Colbert 2008).

    The estimator of :func:`shade_ggx_reference` (visible normals, ``F(v.h) G1(l) L(l)``,
    so no ``n = v = R`` assumption and ``n . l <= 0`` contributes nothing), but each of the
    ``num_samples`` samples reads the mip chain ``mip`` (a ``CubeMip``, or a ``PaddedMip``
    whose borders are already built) at the level whose
    texel solid angle matches the sample's, ``lod = 0.5 log2(Omega_s / Omega_0) + lod_bias``,
    ``Omega_s = 1 / (N pdf(l))``, ``pdf(l) = G1(v) D(h) / (4 n.v)``, ``Omega_0`` the finest
    texel's. The Hammersley points are Cranley-Patterson shifted per shading point (by
    ``key``, default a fixed key), so what error remains is noise, not a pattern.
    With ``key`` a :class:`PixelSamples` (the renderer's ``count`` sub-pixel samples), the
    points are those of the 2-D Sobol (0, 2)-sequence (:func:`sobol02`), shifted once per
    pixel: each shading point takes its own run of ``m = N / 2^floor(log2(count) / 2)``
    consecutive points (``N / 2`` at 4 samples per pixel, ``N / 4`` at 16), a net by
    itself, and the pixel's ``count m`` points together form a finer one; the lod is that
    of the pixel's ``count m`` samples. Where the sub-samples see the same lobe, they
    stratify it as ``count m`` points; where they do not, each still has a net of ``m``.
    Differentiable in the map, roughness and Fresnel.
    """
    batch = gbuf.normal.shape[:-1]
    count = key.count if isinstance(key, PixelSamples) else 1
    per_point = max(1, int(num_samples) >> (max(count.bit_length() - 1, 0) // 2))
    num_samples = per_point * count
    base = hammersley(num_samples) if count == 1 else sobol02(num_samples)
    if isinstance(key, PixelSamples):
        key, part = key.pixel_key, key.index
    else:
        key, part = (_jax.random.PRNGKey(0) if key is None else key), 0
    dtype = gbuf.normal.dtype
    shift = _jax.random.uniform(key, batch + (2,), dtype)
    alpha = material.roughness * material.roughness
    a2 = alpha * alpha
    sample = _spec.mip_sampler(mip)
    size0 = mip.size if isinstance(mip, _cm.PaddedMip) else mip.levels[0].size
    omega0 = 4.0 * _math.pi / (6.0 * size0 * size0)
    chans = mip.channels if isinstance(mip, _cm.PaddedMip) else mip.levels[0].channels
    pts = jnp.asarray(_np.stack([base[:, 0], _np.cos(2.0 * _np.pi * base[:, 1]), _np.sin(2.0 * _np.pi * base[:, 1])], -1),
                      dtype)
    # This shading point's share of the set: the part-th run of per_point consecutive points.
    pts = jnp.take(pts.reshape(count, per_point, 3), part, axis=0)

    def points(n, v, shift):  # (..., 3), (..., 3), (..., 2) -> (..., C)
        t, b = _frame(n)
        v_local = jnp.stack([_dot(v, t), _dot(v, b), _dot(v, n)], -1)
        nv = jnp.clip(v_local[..., 2], 1e-4, 1.0)
        g1v = smith_g1(nv, alpha)
        vframe = vndf_frame(v_local, alpha)  # per shading point, not per sample
        # The azimuth is periodic, so its Cranley-Patterson shift is a rotation: each sample's
        # (cos, sin) turned by the point's own angle, without a cos and sin per sample.
        cs, ss = jnp.cos(2.0 * _math.pi * shift[..., 1]), jnp.sin(2.0 * _math.pi * shift[..., 1])

        def body(acc, pt):
            rad = safe_sqrt(jnp.mod(pt[0] + shift[..., 0], 1.0))
            h = vndf_from_frame(vframe, alpha, rad, pt[1] * cs - pt[2] * ss, pt[2] * cs + pt[1] * ss)
            vdoth = _dot(v_local, h)
            l_local = 2.0 * vdoth[..., None] * h - v_local
            weight = fresnel(material, vdoth) * smith_g1(l_local[..., 2], alpha)[..., None]
            cos_h = h[..., 2]
            den = (1.0 - cos_h * cos_h) + a2 * cos_h * cos_h
            d = a2 / (_math.pi * jnp.maximum(den * den, 1e-30))
            pdf = g1v * d / (4.0 * nv)
            lod = 0.5 * jnp.log2(1.0 / (num_samples * jnp.maximum(pdf, 1e-30) * omega0)) + lod_bias
            l_world = l_local[..., 0:1] * t + l_local[..., 1:2] * b + l_local[..., 2:3] * n
            return acc + weight * sample(l_world, jnp.maximum(lod, 0.0)), None

        acc, _ = _jax.lax.scan(body, jnp.zeros(n.shape[:-1] + (chans,), dtype), pts)
        return acc

    n, v = jnp.broadcast_to(gbuf.normal, batch + (3,)), jnp.broadcast_to(gbuf.view, batch + (3,))
    # With many samples per point, chunks of points each take all their samples before the
    # next: the per-point state stays in cache instead of streaming the whole frame through
    # memory once per sample. With few, the chunks' loop costs more than it saves.
    if per_point >= _FIS_CHUNK_MIN_SAMPLES:
        rows = jnp.concatenate([n, v, shift], -1).reshape(-1, 8)
        acc = map_blocks(lambda r: points(r[:, 0:3], r[:, 3:6], r[:, 6:8]), rows, _FIS_CHUNK).reshape(batch + (chans,))
    else:
        acc = points(n, v, shift)
    return acc / per_point * _front(gbuf)


_FIS_CHUNK = 4096
_FIS_CHUNK_MIN_SAMPLES = 128
"""Shading points per chunk of :func:`shade_ggx_fis`, and the samples per point from which
it chunks (chosen by measurement: README, the glossy speed row)."""


def _to_cube(env, size: int | None = None):
    """``env`` as a CubeMap (a LatLong of height H becomes faces of the power of two >= H/2)."""
    if isinstance(env, _cm.CubeMap):
        return env
    if size is None:
        h = getattr(env, "height", 128)
        size = max(16, 1 << int(_np.ceil(_np.log2(max(h // 2, 1)))))
    return to_cube(env, size)


def _split_sum_base_size(env) -> int:
    """Face size of the prefiltered base: the power of two >= the lat-long height (a cube
    face of H texels has about the lat-long's texel angle at its centre and finer ones
    toward its corners), at least 32, at most 256; a CubeMap keeps its own size."""
    if isinstance(env, _cm.CubeMap):
        return env.size
    h = int(getattr(env, "height", 128))
    return int(min(256, max(32, 1 << int(_np.ceil(_np.log2(max(h, 1)))))))


def prefilter_for_split_sum(env, size: int | None = None, **kwargs):
    """The GGX-prefiltered chain (``envmap_jax.lighting.specular.prefilter_ggx``) of ``env``.

    Defaults (each measured against Mitsuba 3, ``tests/test_render_mitsuba.py``): the base
    face size of :func:`_split_sum_base_size` (or ``size``), and the levels of
    ``split_sum_levels``: roughness every 1/16 (linear interpolation between close levels),
    full resolution kept while the lobe is narrow, and the Smith lobe weight. Pass
    ``roughness=`` / ``sizes=`` / ``weight=`` to override. Compute it once per map and pass
    it to :func:`shade_ggx_split_sum` (or ``render``) as ``prefiltered``; it is linear in
    the map, so gradients flow through it.
    """
    cube = _to_cube(env, _split_sum_base_size(env) if size is None else size)
    if "roughness" not in kwargs and "num_levels" not in kwargs:
        rough, sizes = _spec.split_sum_levels(cube.size)
        kwargs.setdefault("roughness", rough)
        kwargs.setdefault("sizes", sizes)
    # 256 samples: within 0.1 point of 512 against Mitsuba (r = 0.1, 0.3, 0.6), half the time.
    kwargs.setdefault("samples", 256)
    return _spec.prefilter_ggx(cube, **kwargs)


_FRESNEL_NODES = 33


def shade_ggx_split_sum(env, gbuf, material, prefiltered=None, table=None, table_size: int = 32, key=None) -> Float[Array, "... C"]:
    """Fast GGX reflection with the split-sum approximation (Karis 2013), by the lighting stage.

    ``L_o ~= Lpre(r, roughness) sum_m W_m(n.v, roughness) F(c_m)``: ``Lpre`` the
    GGX-prefiltered map along ``r = reflect(-v, n)``, ``W`` the Fresnel-aware split-sum
    table (``envmap_jax.lighting.specular.split_sum_fresnel_table``, separable Smith
    masking as Mitsuba's ``roughconductor``) and ``F`` the material's own Fresnel curve
    (exact conductor / dielectric / Schlick, times its tint) at the table's ``v.h`` nodes,
    so no Schlick scale/bias stands in for a conductor. ``table``: an (n, n, 2) scale/bias
    table (``split_sum_table``) selects the classic ``F0 A + B`` instead, ``F0`` the
    material's Fresnel at normal incidence.
    """
    if prefiltered is None:
        prefiltered = prefilter_for_split_sum(env)
    if isinstance(prefiltered, SplitSpecular):
        # Lights + residual: the residual by the split sum, the lights by the exact BRDF.
        if prefiltered.prefiltered is None:
            spec = shade_ggx_fis(prefiltered.residual, gbuf, material, prefiltered.num_samples, key)
        else:
            if table is None:
                table = jnp.asarray(_spec.cached_split_sum_fresnel_table(table_size, _FRESNEL_NODES, 8192, "separable"))
            nodes = _spec.fresnel_nodes(table.shape[-1], gbuf.normal.dtype)
            spec = _spec.ggx_split_sum_fresnel(prefiltered.prefiltered, table, gbuf.normal, gbuf.view,
                                               material.roughness, fresnel(material, nodes)) * _front(gbuf)
        spec = spec + shade_lights_ggx(prefiltered.lights, gbuf.normal, gbuf.view, material.roughness,
                                       lambda c: fresnel(material, c), prefiltered.num_points)
        return spec * _front(gbuf)
    if table is not None and table.shape[-1] == 2:
        f0 = fresnel(material, jnp.ones(gbuf.normal.shape[:-1], gbuf.normal.dtype))
        spec = _spec.ggx_split_sum(prefiltered, table, gbuf.normal, gbuf.view, material.roughness, f0)
        return spec * _front(gbuf)
    if table is None:
        table = jnp.asarray(_spec.cached_split_sum_fresnel_table(table_size, _FRESNEL_NODES, 8192, "separable"))
    nodes = _spec.fresnel_nodes(table.shape[-1], gbuf.normal.dtype)
    f_nodes = fresnel(material, nodes)
    spec = _spec.ggx_split_sum_fresnel(prefiltered, table, gbuf.normal, gbuf.view, material.roughness, f_nodes)
    return spec * _front(gbuf)


# --------------------------------------------------------------------------------------
# Diffuse


def _texels(env):
    """Texel directions (T, 3), solid angles (T,), radiance (T, C) of a CubeMap or LatLong."""
    if isinstance(env, _cm.CubeMap):
        s = env.size
        return (_cm.texel_directions(s).reshape(-1, 3), _cm.texel_solid_angles(s).reshape(-1),
                env.faces.reshape(-1, env.channels))
    if isinstance(env, _ll.LatLong):
        h, w = env.height, env.width
        return (_ll.texel_directions(h, w).reshape(-1, 3), _ll.texel_solid_angles(h, w).reshape(-1),
                env.image.reshape(-1, env.channels))
    raise TypeError(f"irradiance quadrature needs a CubeMap or LatLong, not {type(env).__name__}")


def irradiance_quadrature(env, normals: Float[Array, "... 3"], chunk: int = 4096) -> Float[Array, "... C"]:
    """Irradiance by summing every texel: ``E(n) = sum_t L_t max(0, n . w_t) Omega_t``.

    Exact for the piecewise-constant map (up to the texel-centre cosine); the brute-force
    reference for the diffuse path. Cost O(#normals x #texels), done in chunks of normals.
    """
    dirs, omega, rad = _texels(env)
    weighted = rad * omega[:, None]
    flat = normals.reshape(-1, 3)
    p = flat.shape[0]
    pad = (-p) % chunk
    padded = jnp.concatenate([flat, jnp.zeros((pad, 3), flat.dtype)]).reshape(-1, chunk, 3)

    def one(nb):
        cosines = jnp.maximum(nb @ dirs.T, 0.0)
        return cosines @ weighted

    out = _jax.lax.map(one, padded).reshape(-1, rad.shape[-1])[:p]
    return out.reshape(normals.shape[:-1] + (rad.shape[-1],))


def irradiance_at(env, normals, method: str = "auto", order=None):
    """``E(n) = int L(w) max(0, n . w) dw``: the lighting stage's ``irradiance``.

    ``method``: ``"auto"``/``"sh"``/``"exact"`` are passed to
    ``envmap_jax.lighting.irradiance.irradiance``; ``"quadrature"`` is this module's
    brute-force texel sum.
    """
    if method == "quadrature":
        return irradiance_quadrature(env, normals)
    return _irradiance(env, normals, method=method, order=order)


def shade_diffuse(env, gbuf, material, irradiance_method: str = "auto", irradiance=None) -> Float[Array, "... C"]:
    """Lambertian: ``L_o = albedo E(n) / pi`` (``irradiance`` may be passed precomputed)."""
    e = irradiance_at(env, gbuf.normal, irradiance_method) if irradiance is None else irradiance
    return material.albedo * e / _math.pi


def shade_plastic(env, gbuf, material, method: str = "fast", irradiance_method: str = "auto",
                  num_samples: int = 256, key=None, prefiltered=None, filter: str = "bilinear") -> Float[Array, "... C"]:
    """Diffuse base under a dielectric coat (index ``eta``, GGX alpha ``roughness``).

    ``L_o = S(v) + (1 - F_d(n . v)) albedo E(n) / pi``, with ``S`` the coat's specular
    reflection (mirror for alpha = 0, else GGX with dielectric Fresnel) and ``F_d`` the exact
    dielectric Fresnel: the light the coat does not reflect reaches the Lambertian base
    (a single-scattering layering; inter-reflection inside the coat is neglected).
    """
    spec = shade_specular(env, gbuf, material, method, num_samples, key, prefiltered, filter)
    cos = jnp.clip(_dot(gbuf.normal, gbuf.view), 0.0, 1.0)
    trans = 1.0 - fresnel_dielectric(cos, material.eta)
    return spec + trans * shade_diffuse(env, gbuf, material, irradiance_method)


def is_concrete_zero(x) -> bool:
    """True when ``x`` is a concrete value that is zero everywhere; False for a traced value
    (it cannot be decided while tracing, so callers take the general path)."""
    try:
        return bool(_np.all(_np.asarray(x) == 0))
    except Exception:  # traced value: cannot decide, take the general path
        return False


def shade_specular(env, gbuf, material, method, num_samples, key, prefiltered, filter):
    """The specular layer of :func:`shade`: ``"mirror"`` (also for a concrete zero
    roughness), ``"reference"`` (:func:`shade_ggx_reference`) or ``"fast"``
    (:func:`shade_ggx_split_sum`); arguments as :func:`shade`."""
    if method == "mirror" or (method in ("fast", "reference") and is_concrete_zero(material.roughness)):
        return shade_mirror(env, gbuf, material, filter)
    if method == "reference":
        return shade_ggx_reference(env, gbuf, material, num_samples, _own_key(key), filter=filter)
    if method == "fast":
        return shade_ggx_split_sum(env, gbuf, material, prefiltered, key=key)
    raise ValueError(f"unknown shading method {method!r}; use 'fast', 'reference' or 'mirror'")


def shade(env, gbuf, material, method: str = "fast", irradiance_method: str = "auto",
          num_samples: int = 256, key=None, prefiltered=None, filter: str = "bilinear") -> Float[Array, "... C"]:
    """Outgoing radiance of the G-buffer's surface points under ``env``.

    ``method``: ``"fast"`` (mirror lookups, split-sum GGX) or ``"reference"`` (GGX by
    importance sampling, ``num_samples`` per point); smooth surfaces (alpha = 0) always
    use the exact mirror lookup. ``irradiance_method`` picks the diffuse irradiance.
    """
    if material.kind == "diffuse":
        return shade_diffuse(env, gbuf, material, irradiance_method)
    if material.kind == "plastic":
        return shade_plastic(env, gbuf, material, method, irradiance_method, num_samples, key, prefiltered, filter)
    return shade_specular(env, gbuf, material, method, num_samples, key, prefiltered, filter)


def background(env, gbuf, filter: str = "bilinear") -> Float[Array, "... C"]:
    """The skybox: the map seen along each camera ray, ``L(-view)``."""
    return _lookup(env, -gbuf.view, filter)


def composite(radiance, gbuf, sky=None) -> Float[Array, "... C"]:
    """``radiance`` where the mask is set, else ``sky`` (the skybox) or 0."""
    other = jnp.zeros_like(radiance) if sky is None else sky
    return jnp.where(gbuf.mask[..., None], radiance, other)


# --------------------------------------------------------------------------------------
# The seed's eye-space path


def eye_space_reflection(
    points_object: Float[Array, "... 3"],
    normals_object: Float[Array, "... 3"],
    model: Float[Array, "4 4"],
    view: Float[Array, "4 4"],
    orthographic: bool = False,
) -> Float[Array, "... 3"]:
    """World-space reflection vector computed as the seed's GLSL does, in eye space.

    ``p_e = (V M p)_xyz``, ``n_e = normalize(((V M)^-1)^T n)`` (the normal matrix),
    incident ``i = normalize(p_e)`` (perspective; ``-Z`` orthographic),
    ``r_e = reflect(i, n_e)``, then back to the world with ``inverse(V) (r_e, 0)``. It
    equals :func:`mirror_direction` of the world-space G-buffer (tested).
    """
    mv = view @ model
    ph = jnp.concatenate([points_object, jnp.ones(points_object.shape[:-1] + (1,), points_object.dtype)], -1)
    p_eye = jnp.einsum("ij,...j->...i", mv, ph)[..., :3]
    normal_matrix = jnp.linalg.inv(mv)[:3, :3].T
    n_eye = _safe_normalize(jnp.einsum("ij,...j->...i", normal_matrix, normals_object))
    if orthographic:
        incident = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], p_eye.dtype), p_eye.shape)
    else:
        incident = _safe_normalize(p_eye)
    r_eye = _reflect(incident, n_eye)
    inv_view = jnp.linalg.inv(view)
    return jnp.einsum("ij,...j->...i", inv_view[:3, :3], r_eye)
