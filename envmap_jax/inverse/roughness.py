"""Glossy (rough) probe balls: the GGX forward model as samples, the map resolution a lobe
supports, and the ball's roughness fitted from the photo.

Forward model. A rough ball (GGX microfacets, isotropic ``alpha = r^2`` with ``r`` the
perceptual roughness of :mod:`envmap_jax.render.materials`; Mitsuba 3's ``roughconductor``
with ``distribution = "ggx"`` and the same ``alpha``) sends toward the camera, from a
surface point with unit normal ``n`` seen along the unit direction ``v`` (toward the camera),

    L_o(v) = int_H f(v, l) L(l) (n . l) dl,
    f(v, l) = F(v . h) D(h) G1(v) G1(l) / (4 (n . v) (n . l)),     h = (v + l) / |v + l|,

``D`` the GGX normal distribution, ``G1`` Smith's GGX masking and ``G = G1(v) G1(l)`` the
*separable* shadowing-masking term: Mitsuba's ``MicrofacetDistribution::G`` is "Smith's
separable shadowing-masking approximation" (``smith_g1(wi, m) * smith_g1(wo, m)``, in
``mitsuba/render/microfacet.h``) and its ``roughconductor`` draws visible normals
(``sample_visible = true``), which changes only its noise, not its expectation. The
render module's ``shade_ggx_reference`` uses the same model. Drawing ``h`` from the
distribution of visible normals ``D_v(h) = G1(v) max(0, v . h) D(h) / (n . v)`` (Heitz
2018, :func:`envmap_jax.render.shading.sample_ggx_vndf`) and ``l = 2 (v . h) h - v``
(pdf ``D_v(h) / (4 v . h)``), each draw carries the weight

    f(v, l) (n . l) / pdf(l) = F(v . h) G1(l)

(``0`` when ``l`` falls below the horizon: ``G1 = 0`` there, no NaN). Each sub-pixel sample
``k`` of the mirror model thus becomes ``M`` lobe samples ``(l_km, w_km = tint F G1)`` and

    pixel = (1 / (K M)) sum_(k, m) w_km L(l_km),

still LINEAR in the map and in the very :class:`~.model.ProbeSamples` form (``dirs`` and
``reflectance`` of shape (P, K M, 3)) that :func:`~.model.probe_operator` turns into a
sparse matrix, so the whole fitting machinery applies unchanged.

Lobe points: the ``M``-point Hammersley set, Cranley-Patterson shifted for every
(pixel, sub-pixel sample) by the point of the R2 Kronecker sequence (Roberts 2018) indexed
by ``pixel * K + k``: within a pixel the ``K`` shifted copies interleave, and between
pixels the quadrature errors decorrelate (noise, which the fit averages over the many
pixels of a texel, rather than a pattern it would copy into the map). Deterministic.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..errors import MaterialError
from ..maps.sphere import frame, safe_normalize
from .model import Ball, ProbeSamples, ProbeView, choose_cube_size

# --------------------------------------------------------------------------------------
# The lobe's width and the map resolution it supports


def _check_roughness(roughness) -> float:
    r = float(roughness)
    if not (0.0 <= r <= 1.0):  # NaN fails both comparisons
        raise MaterialError(f"ball roughness must lie in [0, 1] (perceptual, alpha = r^2); got {roughness}")
    return r


def lobe_median_angle(roughness: float) -> float:
    """Half-angle (radians) of the cone around the mirror direction holding half of a GGX
    lobe's energy at normal incidence: ``2 atan(alpha)``, ``alpha = roughness^2``.

    The GGX half-vector density ``D(h) cos(theta_h)`` has the cumulative distribution
    ``P(tan^2 theta_h < t) = t / (alpha^2 + t)`` (median at ``tan theta_h = alpha``), and
    the reflected direction turns by ``2 theta_h``.
    """
    a = _check_roughness(roughness) ** 2
    return 2.0 * math.atan(a)


def _xk1_root(attenuation: float) -> float:
    """``x`` with ``x K_1(x) = attenuation`` (``x K_1(x)`` falls from 1 at 0 to 0 at infinity)."""
    from scipy.optimize import brentq
    from scipy.special import k1

    return float(brentq(lambda x: x * k1(x) - attenuation, 1e-6, 200.0, xtol=1e-10))


def glossy_face_size(
    roughness: float,
    num_pixels: int | None = None,
    *,
    attenuation: float = 0.1,
    pixels_per_texel: float = 8.0,
    minimum: int = 4,
    maximum: int = 256,
) -> int:
    """The largest power-of-two cube face the ball supports: the finer of what its lobe
    passes (bandwidth) and, given ``num_pixels``, what its pixels sample
    (:func:`~.model.choose_cube_size`, ``pixels_per_texel``), clamped to [``minimum``,
    ``maximum``]. ``roughness = 0`` (a mirror) has no bandwidth limit.

    Bandwidth (small-angle model). GGX slopes ``m`` have the density
    ``(1 / (pi alpha^2)) (1 + |m|^2 / alpha^2)^-2``, whose 2-D Fourier transform is
    ``(alpha |k|) K_1(alpha |k|)`` (a Matern-1 pair; 1 at k = 0). The reflected direction
    turns by twice the slope, so the lobe passes map detail of angular frequency ``w``
    (radians^-1) with gain ``T(w) = x K_1(x)``, ``x = 2 alpha w``. A face of ``S`` texels
    spans 90 degrees, texel pitch ``pi / (2 S)``, Nyquist frequency ``w = 2 S``, so its
    finest detail reaches the photo with gain ``T = x K_1(x)`` at ``x = 4 alpha S``.
    Texels whose detail the photo sees ``attenuation`` times weaker (default 0.1: at the
    1-2 % noise and model error of real probes, a 10x weaker signal is at the noise) are
    fixed by the prior, not the data, so ``S <= x* / (4 alpha)`` with
    ``x* K_1(x*) = attenuation`` (``x* = 3.21`` for 0.1): ``S = 0.80 / alpha``, i.e. a
    texel pitch of ``1.96 alpha``, about the lobe's median half-angle
    ``2 atan(alpha)`` (:func:`lobe_median_angle`) -- the texel is about half the lobe's
    angular width. Measured faces: r = 0.1 -> 64, 0.2 -> 16, 0.3 -> 8, 0.4 -> 4.
    """
    r = _check_roughness(roughness)
    if not (0.0 < attenuation < 1.0):
        raise ValueError(f"attenuation must lie in (0, 1); got {attenuation}")
    size = int(maximum)
    if r > 0.0:
        s = _xk1_root(attenuation) / (4.0 * r * r)
        size = 2 ** int(math.floor(math.log2(max(s, 1.0))))
    if num_pixels is not None:
        size = min(size, choose_cube_size(num_pixels, pixels_per_texel, minimum, maximum))
    return int(min(max(size, minimum), maximum))


def lobe_texels(roughness: float, face_size: int) -> float:
    """Texels of a face-``face_size`` cube under the lobe's 90 %-energy cone (half-angle
    ``2 atan(3 alpha)``: ``tan^2 theta_h = 9 alpha^2`` holds 90 % of ``D cos``), at the
    mean texel solid angle ``4 pi / (6 S^2)``."""
    a = _check_roughness(roughness) ** 2
    cone = 2.0 * math.pi * (1.0 - math.cos(min(2.0 * math.atan(3.0 * a), math.pi)))
    return cone / (4.0 * math.pi / (6.0 * face_size * face_size))


def default_lobe_samples(roughness: float, face_size: int, subpixel_samples: int, per_pixel: int = 128,
                         per_texel: float = 4.0, maximum: int = 64) -> int:
    """Lobe samples per sub-pixel sample: ``per_pixel`` lobe samples per pixel in all, or
    ``per_texel`` per texel under the lobe (:func:`lobe_texels`) when a fine face puts
    more texels there, shared by the pixel's ``subpixel_samples``; a power of two, at
    most ``maximum``.

    Why 128: the operator's quadrature error (RMS over the ball pixels, relative, against a
    256-lobe-sample operator; 96^2 photo of potsdamer_platz, spp 2) is 1.4 / 2.3 / 2.7 %
    at 64 samples per pixel and 0.8 / 1.1 / 1.1 % at 128 for r = 0.2 / 0.3 / 0.4, and
    barely depends on the face (4 to 16): it comes from the map's contrast under the lobe.
    1 % stays below the 2 % model error a fit assumes, and it is noise-like (the lobe
    points decorrelate between pixels), so the fit averages it further.
    """
    k = max(int(subpixel_samples), 1)
    need = max(float(per_pixel), per_texel * lobe_texels(roughness, face_size)) / k
    m = 2 ** int(math.ceil(math.log2(max(need, 1.0))))
    return int(min(max(m, 1), maximum))


# --------------------------------------------------------------------------------------
# Geometry of the sub-pixel samples


class SampleFrames(NamedTuple):
    """Per-sample surface frames in the camera's frame: unit ``normal`` (..., 3), unit
    ``to_camera`` (..., 3) (``v``, from the surface toward the eye), ``hit`` (...)."""

    normal: Float[Array, "... 3"]
    to_camera: Float[Array, "... 3"]
    hit: Bool[Array, "..."]


def sample_frames(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]) -> SampleFrames:
    """Normal and view direction of the ball at raster positions ``(x, y)`` (camera frame).

    Orthographic: ``n = (a, b, sqrt(1 - a^2 - b^2))`` at the normalised image position
    ``(a, b)``, ``v = +Z``. Perspective: the exact ray-sphere hit
    (:func:`envmap_jax.render.geometry.intersect_sphere`) of the pixel ray ``u``, ``v = -u``.
    The mirror direction ``2 (n . v) n - v`` is :func:`~.model.sample_geometry`'s.
    """
    from ..maps.sphere import safe_sqrt
    from .model import _camera, _perspective_hit, orthographic_ab, sphere_centre

    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    if view.orthographic:
        a, b, rho2 = orthographic_ab(view, x, y)
        n = jnp.stack([a, b, safe_sqrt(1.0 - rho2)], axis=-1)
        v = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), n.shape)
        return SampleFrames(safe_normalize(n), v, rho2 <= 1.0)
    u, normal, hit = _perspective_hit(_camera(view), sphere_centre(view), x, y, view.width, view.height)
    return SampleFrames(normal, -u, hit)


# --------------------------------------------------------------------------------------
# Lobe samples


_PLASTIC = 1.324717957244746  # real root of x^3 = x + 1: the R2 sequence's generator


def _r2_points(index: np.ndarray) -> np.ndarray:
    """Points ``frac(1/2 + i (1/g, 1/g^2))`` of the R2 sequence (float64, exact enough for
    indices up to ~1e12)."""
    step = np.array([1.0 / _PLASTIC, 1.0 / (_PLASTIC * _PLASTIC)])
    return np.mod(0.5 + np.asarray(index, np.float64)[..., None] * step, 1.0)


def lobe_points(pixel: np.ndarray, subpixel_samples: int, lobe_samples: int) -> np.ndarray:
    """(P, K, M, 2) points in [0, 1)^2: the ``M``-point Hammersley set shifted (mod 1) by the
    R2 point of index ``pixel * K + k`` (see module doc)."""
    from ..render.shading import hammersley

    base = hammersley(int(lobe_samples))  # (M, 2)
    k = int(subpixel_samples)
    index = np.asarray(pixel, np.int64)[:, None] * k + np.arange(k)[None, :]
    shift = _r2_points(index)  # (P, K, 2)
    return np.mod(base[None, None] + shift[:, :, None, :], 1.0)


class LobeSamples(NamedTuple):
    """Reflected directions ``dirs`` (..., M, 3) in the frame of the inputs, ``cos_vh``
    (..., M) between the view and the microfacet normal (the Fresnel angle) and ``cos_l``
    (..., M) between the reflected direction and the surface normal (negative: below the
    horizon)."""

    dirs: Float[Array, "... M 3"]
    cos_vh: Float[Array, "... M"]
    cos_l: Float[Array, "... M"]


def sample_lobe(normal: Float[Array, "... 3"], to_camera: Float[Array, "... 3"], alpha,
                points: Float[Array, "... M 2"]) -> LobeSamples:
    """GGX reflected directions for visible normals drawn at ``points``
    (:func:`envmap_jax.render.shading.sample_ggx_vndf`), ``l = 2 (v . h) h - v``.

    ``v`` is lifted to the horizon where rounding puts it a hair below (``n . v >= 0``).
    """
    from ..render.shading import sample_ggx_vndf

    t, b = frame(normal)
    v_local = jnp.stack([jnp.sum(to_camera * t, -1), jnp.sum(to_camera * b, -1),
                         jnp.maximum(jnp.sum(to_camera * normal, -1), 0.0)], axis=-1)
    v_local = safe_normalize(v_local)[..., None, :]  # (..., 1, 3)
    h = sample_ggx_vndf(v_local, alpha, jnp.asarray(points, v_local.dtype))
    cos_vh = jnp.sum(v_local * h, -1)
    l_local = 2.0 * cos_vh[..., None] * h - v_local
    dirs = (l_local[..., 0:1] * t[..., None, :] + l_local[..., 1:2] * b[..., None, :]
            + l_local[..., 2:3] * normal[..., None, :])
    return LobeSamples(safe_normalize(dirs), cos_vh, l_local[..., 2])


def lobe_weights(ball: Ball, cos_vh: Float[Array, "..."], cos_l: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """``tint F(v . h) G1(l)``: the estimator of ``f (n . l) / pdf`` for visible-normal
    sampling; 0 below the horizon."""
    from ..render.shading import smith_g1

    return ball.reflectance(cos_vh) * smith_g1(cos_l, ball.alpha)[..., None]


@functools.partial(jax.jit, static_argnames=("kind",))
def _lobe_kernel(normal, to_camera, points, alpha, eta, k, tint, rotation, kind: str):
    """Directions (map frame) and weights of the lobe samples, one compiled kernel for
    every roughness (``alpha`` is traced; the Ball's roughness is static)."""
    from ..render.shading import smith_g1

    lobe = sample_lobe(normal, to_camera, alpha, points)
    dirs = jnp.einsum("ij,...j->...i", rotation, lobe.dirs)
    smooth = Ball(eta, k, tint, kind)  # only its Fresnel is used
    return dirs, smooth.reflectance(lobe.cos_vh) * smith_g1(lobe.cos_l, alpha)[..., None]


def glossy_samples(
    view: ProbeView,
    ball: Ball,
    xs: Float[Array, "P K"],
    ys: Float[Array, "P K"],
    pixel: Int[Array, "P"],
    photo: Int[Array, "P"],
    *,
    lobe_samples: int | None = None,
    face_size: int | None = None,
) -> ProbeSamples:
    """:class:`~.model.ProbeSamples` of a glossy ball: ``lobe_samples`` GGX lobe directions
    (map frame) and weights for each of the ``K`` sub-pixel positions ``(xs, ys)`` of the
    ``P`` pixels (all on the ball; :func:`~.model.ball_samples` selects them and calls this).

    ``lobe_samples=None``: :func:`default_lobe_samples` for the face ``face_size`` (None:
    :func:`glossy_face_size` of this ball and ``P`` pixels).
    """
    rough = _check_roughness(ball.roughness)
    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    num_pixels, k = xs.shape
    if face_size is None:
        face_size = glossy_face_size(rough, num_pixels)
    m = default_lobe_samples(rough, int(face_size), k) if lobe_samples is None else int(lobe_samples)
    if m < 1:
        raise ValueError(f"lobe_samples must be a positive integer; got {lobe_samples}")
    fr = sample_frames(view, xs, ys)
    pts = jnp.asarray(lobe_points(np.asarray(pixel), k, m), jnp.float32)
    rot = jnp.eye(3, dtype=jnp.float32) if view.rotation is None else jnp.asarray(view.rotation, jnp.float32)
    dirs, weights = _lobe_kernel(fr.normal, fr.to_camera, pts, jnp.float32(ball.alpha), ball.eta, ball.k, ball.tint,
                                 rot, ball.kind)
    return ProbeSamples(
        pixel=jnp.asarray(pixel, jnp.int32),
        photo=jnp.asarray(photo, jnp.int32),
        dirs=dirs.reshape(num_pixels, k * m, 3),
        reflectance=weights.reshape(num_pixels, k * m, 3),
    )


# --------------------------------------------------------------------------------------
# The ball's roughness from the photo


class RoughnessFit(NamedTuple):
    """Result of :func:`fit_roughness`: the estimate ``roughness``; ``curve`` (N, 2), every
    evaluated (roughness, misfit) pair sorted by roughness, the misfit being chi^2 per
    datum of the coarse map fit at that roughness; ``level`` the misfit the estimate
    reaches; the ``face_size``, ``prior_weight`` and ``lobe_samples`` used;
    ``evaluations``, ``solves`` (Cholesky solves per evaluation and channel) and wall
    time ``time_s``."""

    roughness: float
    curve: np.ndarray
    level: float
    face_size: int
    prior_weight: float
    lobe_samples: int
    evaluations: int
    solves: list
    time_s: float


def _nonnegative_qp(normal: np.ndarray, rhs: np.ndarray, passive: np.ndarray | None = None,
                    max_iter: int = 2000) -> tuple[np.ndarray, np.ndarray, int]:
    """``argmin_{x >= 0} x^T N x / 2 - b^T x`` for a positive definite ``N`` (dense): the
    active-set method of Lawson & Hanson in its normal-equation form (Bro & de Jong 1997),
    warm-started and adding variables in blocks.

    ``x`` stays feasible and the objective never rises: solve the free ("passive") block
    ``N_PP z_P = b_P``; where ``z`` leaves the orthant, step from ``x`` toward ``z`` only
    until the first free variable reaches 0 and fix it there; once ``z_P > 0``, take it,
    and free every fixed variable whose gradient ``b - N x`` is positive; stop when none
    is (the KKT conditions). ``passive``: the starting free set (default: where the
    unconstrained minimiser is positive; a similar problem's set is better), which
    leaves a handful of Cholesky solves. Returns ``(x, free set, Cholesky solves)``.
    """
    import scipy.linalg as sla

    n = rhs.shape[0]
    solves = 0

    def solve(free):
        nonlocal solves
        z = np.zeros(n)
        if free.any():
            z[free] = sla.cho_solve(sla.cho_factor(normal[np.ix_(free, free)], lower=True, check_finite=False),
                                    rhs[free])
        solves += 1
        return z

    if passive is None:
        passive = solve(np.ones(n, bool)) > 0
    free = np.asarray(passive, bool).copy()
    # A feasible start with x > 0 on the free set: drop the free variables the guess's
    # solution sends negative until none is (each pass only removes variables).
    z = solve(free)
    while np.any(z[free] <= 0.0):
        free &= z > 0.0
        z = solve(free)
    x = z
    tol = 1e-10 * max(float(np.abs(rhs).max()), 1e-300)
    for _ in range(max_iter):
        grad = rhs - normal @ x
        grad[free] = -np.inf
        best = int(np.argmax(grad))
        if not grad[best] > tol:
            break
        free[best] = True
        z = solve(free)
        while np.any(z[free] <= 0.0):
            bad = free & (z <= 0.0)
            step = float(np.min(x[bad] / np.maximum(x[bad] - z[bad], 1e-300)))
            x = x + step * (z - x)
            free &= x > 1e-14 * max(float(x.max()), 1e-300)
            x[~free] = 0.0
            z = solve(free)
        x = z
    return x, free, solves


class CoarseFit(NamedTuple):
    """Result of :func:`coarse_map_misfit`: ``map`` (6, S, S, C) for the fitted channels,
    ``misfit`` chi^2 per datum, ``free`` (C, 6 S^2) the texels positivity leaves free,
    ``solves`` the Cholesky solves per channel."""

    map: np.ndarray
    misfit: float
    free: np.ndarray
    solves: tuple


def coarse_map_misfit(problem, prior_weight: float, channels=(0, 1, 2), *, positive: bool = True,
                      free: np.ndarray | None = None) -> CoarseFit:
    """A map and its data misfit for the l2 loss and a fixed prior weight: the objective of
    :func:`~.fit.fit_map` (``loss="l2"``, given ``prior_weight``), solved exactly, per
    channel in ``channels``.

    ``min (A x - y)^T W (A x - y) + (lam / s_x^2) |D x|^2`` on the dense normal equations
    (float64; ``W`` the inverse noise variances, 0 for censored entries, which carry only
    a bound; ``D`` the texel differences of :func:`~.fit.edge_pairs`; ``s_x`` the
    problem's map scale), subject to ``x >= 0`` when ``positive`` (:func:`_nonnegative_qp`,
    started from the free sets ``free`` (C, 6 S^2) when given: the minimiser fit_map's
    softplus positivity approaches), else one Cholesky solve. Dense, so for small faces (at most
    32). ``problem``: a :class:`~.fit.Problem` (:func:`~.fit.make_problem`). The misfit
    is ``chi^2 / N`` over the uncensored entries of the channels.
    """
    import scipy.linalg as sla
    import scipy.sparse as sp

    from .fit import _edge_pairs_np

    size = problem.size
    n = 6 * size * size
    if size > 32:
        raise ValueError(f"coarse_map_misfit solves densely: use a face of at most 32, not {size}")
    rows = np.asarray(problem.op.rows)
    cols = np.asarray(problem.op.cols)
    vals = np.asarray(problem.op.vals, np.float64)
    y = np.asarray(problem.value, np.float64)
    w = np.where(np.asarray(problem.censored), 0.0, 1.0 / np.square(np.asarray(problem.sigma, np.float64)))
    pairs = _edge_pairs_np(size)
    e = pairs.shape[0]
    d = sp.csr_matrix((np.concatenate([np.ones(e), -np.ones(e)]),
                       (np.tile(np.arange(e), 2), pairs.T.reshape(-1))), shape=(e, n))
    lap = ((d.T @ d) * (float(prior_weight) / float(problem.map_scale) ** 2)).toarray()
    channels = tuple(int(c) for c in channels)
    x = np.zeros((n, len(channels)))
    free_out = np.ones((len(channels), n), bool)
    solves = []
    chi2, count = 0.0, 0
    for j, c in enumerate(channels):
        a = sp.csr_matrix((vals[:, c], (rows, cols)), shape=(problem.op.num_pixels, n))
        normal = (a.T @ sp.diags(w[:, c]) @ a).toarray() + lap
        rhs = a.T @ (w[:, c] * y[:, c])
        if positive:
            start = None if free is None else free[min(j, len(free) - 1)]
            x[:, j], free_out[j], k = _nonnegative_qp(normal, rhs, start)
        else:
            x[:, j], k = sla.cho_solve(sla.cho_factor(normal, lower=True, check_finite=False), rhs), 1
        solves.append(k)
        r = (a @ x[:, j] - y[:, c]) * np.sqrt(w[:, c])
        chi2 += float(np.sum(r * r))
        count += int(np.count_nonzero(w[:, c]))
    return CoarseFit(x.reshape(6, size, size, len(channels)), chi2 / max(count, 1), free_out, tuple(solves))


def _crossing(r0: float, m0: float, r1: float, m1: float, level: float) -> float:
    """Log-log interpolation of where the misfit reaches ``level`` between two candidates."""
    if m1 <= m0:
        return r1
    t = (math.log(level) - math.log(m0)) / (math.log(m1) - math.log(m0))
    return float(math.exp(math.log(r0) + min(max(t, 0.0), 1.0) * (math.log(r1) - math.log(r0))))


def fit_roughness(
    photo,
    view: ProbeView,
    ball="chrome",
    *,
    bounds: tuple[float, float] = (0.1, 0.8),
    face_size: int = 16,
    prior_weight: float = 1e-2,
    target: float = 1.0,
    grid: int = 7,
    refine: int = 4,
    spp: int = 1,
    lobe_samples: int = 128,
    margin: float = 1.0,
    model_error: float = 0.02,
    channels=(1,),
    positive: bool = False,
) -> RoughnessFit:
    """The ball's roughness from one photo: the roughest ball that still fits the photo to
    its noise, by a 1-D search in log roughness.

    Each candidate ``r`` gets a coarse map fit (face ``face_size``, l2 loss, smoothness
    prior of fixed weight ``prior_weight``; :func:`coarse_map_misfit`: fit_map's objective
    solved exactly, on ``channels``, by default green only), scored by its data misfit
    ``m(r) = chi^2 / N`` with ``sigma^2 = sigma_photo^2 + (model_error y)^2``. ``grid``
    candidates evenly spaced in log ``r`` over ``bounds``, then ``refine`` bisection steps
    (log ``r``) on the bracket where ``m`` first reaches the level ``max(target, 2 m_min)``
    beyond its minimum; the estimate is the log-log interpolated crossing.

    Why not the minimum of ``m``. A sharper ball under a blurrier map explains the same
    photo: GGX lobes compose (nearly) under convolution, so for ``r < r_true`` the map
    ``B x_true`` (``B`` a blur, direction-dependent like the lobe's foreshortening near
    the rim) reproduces the photo, while ``r > r_true`` needs a *sharpened* map, which the
    smoothness prior penalises and the finite face limits. ``m(r)`` is therefore low and
    flat-ish for ``r <= r_true`` and rises steeply beyond: the photo bounds the roughness
    from above only. The low part even slopes the wrong way (a sharper ball restores
    detail the coarse face cannot hold), so the minimum lands far below ``r_true``
    (measured, 64^2 photos: at r = 0.1, the lower bound, for r_true = 0.3 and 0.4). A
    convex, shift-invariant smoothness prior cannot pick the right point either: a blur
    is an average of shifts, so by Jensen it never raises the prior, which therefore
    favours the sharp-ball, blurry-map end.

    What breaks the tie is a prior *choice*, stated: of all the balls the photo allows,
    take the roughest -- the sharpest map, attributing to the scene no blur the ball can
    explain (real maps have sharp edges and compact sources). "Allows" is Morozov's
    discrepancy principle, as for the prior weight of :func:`~.fit.fit_map`: the
    roughest ``r`` with ``chi^2 / N <= target`` (1: the noise level), or twice the
    plateau if the coarse map cannot reach the noise at all. The smoothness prior's part
    is to make the rise steep and the crossing well defined: it stops the map from
    deconvolving its way after a too-rough ball. So must the data: with fewer ball pixels
    than texels the map deconvolves freely (measured, 48^2 photo, face 16, r_true = 0.4:
    crossing at 0.63; with positivity, ``positive=True``, an exact but slower
    non-negative solve, 0.43), so that case is refused unless ``positive``. The estimate
    errs high by what the noise cannot rule out.

    Measured (64^2 photos, fov 20, face 16, model_error 0.02, defaults): our model
    rendered from potsdamer_platz at r = 0.4 -> 0.446; Mitsuba roughconductor photos:
    potsdamer_platz r = 0.3 -> 0.295, 0.4 -> 0.436, st_fagans_interior 0.4 -> 0.389; but
    r = 0.5 -> 0.69: for wide lobes the rise is shallow and face 16 deconvolves too
    easily. Use it for r ~0.25-0.45 (faces several times :func:`glossy_face_size` of
    ``r_true``; the operator accurate to well under ``model_error``: ``lobe_samples *
    spp^2 = 128`` samples per pixel, ~1 %).

    ``photo``: a :class:`~.photo.Photo` or a linear (H, W, 3) array (HDR); ``view`` its
    :class:`~.model.ProbeView`; ``ball``: the Fresnel and tint (its roughness is
    ignored). Returns ``bounds[1]`` when no candidate reaches the level (the ball is at
    least that rough) and ``bounds[0]`` when the misfit is above it from the start.
    Raises :class:`MaterialError` for bad ``bounds``.
    """
    import time

    from .fit import ProbeData, make_problem
    from .model import ball_samples, parse_ball
    from .photo import Photo, photo_from_array

    t0 = time.perf_counter()
    base = parse_ball(ball)
    lo, hi = (float(b) for b in bounds)
    if not (0.0 < lo < hi <= 1.0):
        raise MaterialError(f"roughness bounds must satisfy 0 < low < high <= 1; got {bounds}")
    if not isinstance(photo, Photo):
        photo = photo_from_array(np.asarray(photo, np.float32), hdr=True)
    lin_img = np.asarray(photo.linear, np.float64).reshape(-1, 3)
    sig_img = np.asarray(photo.sigma, np.float64).reshape(-1, 3)
    cen_img = np.asarray(photo.clipped).reshape(-1, 3)
    cache: dict[float, float] = {}
    warm: dict[float, np.ndarray] = {}
    solves: list = []

    def misfit(r: float) -> float:
        r = float(r)
        if r not in cache:
            smp = ball_samples(view, base.with_roughness(r), spp=spp, margin=margin, lobe_samples=lobe_samples)
            pix = np.asarray(smp.pixel)
            val = lin_img[pix]
            sig = np.sqrt(sig_img[pix] ** 2 + (model_error * val) ** 2)
            sig = np.maximum(sig, 1e-4 * max(float(np.median(val)), 1e-12))
            data = ProbeData(smp, jnp.asarray(val, jnp.float32), jnp.asarray(sig, jnp.float32),
                             jnp.asarray(cen_img[pix]))
            # Warm start positivity's free set from the nearest roughness already fitted.
            near = min(warm, key=lambda q: abs(math.log(q / r))) if warm else None
            prob = make_problem(data, face_size)
            if positive is False and prob.op.num_pixels < 6 * face_size * face_size:
                raise ValueError(
                    f"fit_roughness needs more ball pixels ({prob.op.num_pixels}) than map texels "
                    f"(6 x {face_size}^2): an underdetermined map deconvolves freely; use a smaller face_size"
                )
            res = coarse_map_misfit(prob, prior_weight, channels, positive=positive,
                                    free=None if near is None else warm[near])
            warm[r] = res.free
            cache[r] = res.misfit
            solves.append(res.solves)
        return cache[r]

    def curve() -> np.ndarray:
        return np.array(sorted(cache.items()), np.float64)

    for g in np.exp(np.linspace(math.log(lo), math.log(hi), int(grid))):
        misfit(g)
    c = curve()
    i0 = int(np.argmin(c[:, 1]))
    level = max(float(target), 2.0 * float(c[i0, 1]))
    above = np.nonzero((np.arange(len(c)) > i0) & (c[:, 1] >= level))[0]
    if not above.size:
        r_hat = hi
    elif above[0] == 0:
        r_hat = lo
    else:
        a, b = float(c[above[0] - 1, 0]), float(c[above[0], 0])
        for _ in range(int(refine)):
            mid = math.sqrt(a * b)
            if misfit(mid) >= level:
                b = mid
            else:
                a = mid
        r_hat = _crossing(a, cache[a], b, cache[b], level)
    c = curve()
    return RoughnessFit(r_hat, c, level, int(face_size), float(prior_weight), int(lobe_samples), len(cache),
                        solves, time.perf_counter() - t0)
