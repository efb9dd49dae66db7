"""Parametric environment maps for the inverse problem: spherical harmonics plus a few
spherical-Gaussian suns, fitted to the ball's pixels and chosen from the data.

The map (:class:`ParametricEnv`)::

    L(w) = sum_{l <= L, m} c_lm Y_lm(w)  +  sum_k a_k exp(kappa_k (mu_k . w - 1))

``Y_lm`` the real orthonormal SH of :mod:`envmap_jax.lighting.sh` (z polar axis, flat
index ``l*l + l + m``, no Condon-Shortley phase), ``c`` ((L+1)^2, 3) coefficients,
``mu_k`` unit light directions (toward the light, docs/conventions.md), ``kappa_k > 0`` sharpness,
``a_k >= 0`` (3,) peak radiance. A lobe is evaluated as ``exp(-kappa |mu - w|^2 / 2)``,
equal for unit vectors and free of the cancellation in ``1 - mu . w`` that would cost a
``kappa = 1e4`` lobe its float32 accuracy near the peak. Its power (radiance times solid
angle, the irradiance it gives a surface facing it, as in :mod:`envmap_jax.lighting.lights`) is

    P_k = int a_k exp(kappa_k (mu_k . w - 1)) dw = 2 pi a_k (1 - exp(-2 kappa_k)) / kappa_k.

The pixel model (:func:`render_parametric`). Pixel ``p`` records the mean of ``R L`` over
its footprint. The SH part, smooth at pixel scale, is the sample mean of :mod:`.model`,
``mean_k R_pk sum c Y(w_pk)``. A lobe is NOT point-sampled: a sun narrower than the
sample spacing would fall between the samples (its power undetermined; a fit grows
spikes there), and at HDR contrast the Gaussian tails of a lobe wide enough to be seen
by the samples would spill into the neighbouring pixels. It is averaged analytically over
the pixel's footprint on the sphere (:func:`_pixel_lobes`), so its power is seen
wherever it is and however small it is, and stays in the pixels that hold it.

The fit (:func:`fit_parametric`)::

    minimise  sum_p rho( (m_p - y_p) / sigma_p ),   one-sided min(., 0) where censored,

with ``rho`` and the censored rows exactly as in :mod:`.problem` (:func:`~.problem.robust_residual`).
Unknowns and their parameterisation (positivity and no singularities by construction):

* SH coefficients: linear, unconstrained. (A sum of SH cannot be made non-negative by a
  parameterisation and stay linear; :func:`describe` reports the background's minimum
  over the sphere so a negative background shows in the report.)
* directions: ``mu = normalize(m_0 + r tanh(alpha / r) t_1 + r tanh(beta / r) t_2)`` in the
  tangent chart of the residual peak ``m_0`` that created the light: smooth, no pole, no
  gauge freedom, and the light stays within ``r`` (a few pixels, or its own width) of
  that peak: a light found on the sun stays on the sun, misfit elsewhere gets its own;
* sharpness: ``kappa = exp(log k_lo + (log k_hi - log k_lo) sigmoid(s))``, inside
  ``kappa_range`` (default 2 .. 1e6: widths 40 deg .. 0.06 deg);
* amplitudes: ``a = s_k softplus(q)``, ``s_k`` the start amplitude (so ``q ~ 1``).

Scaling: every unknown is divided by the norm of its column of the whitened Jacobian at
the start (Jacobi scaling), so the Gauss-Newton matrix has a unit diagonal whatever the
units: a 3e5 sun, kappa = 1e4 and SH of a unit sky are equally well conditioned in
float32. The solve is optimistix Levenberg-Marquardt (default; its trust region tuned,
:class:`~.solvers.EagerTrustRegion`) or Gauss-Newton with Armijo backtracking, each step by Cholesky of
the normal equations (a few hundred unknowns), all under one ``jax.jit`` whose shapes
depend only on the data and on the largest order and light count: the candidates of a
model selection differ only in masks (unused unknowns are pinned by unit residuals), so
they share one compilation.

Lights are found greedily: fit the SH; take the pixel with the largest radiance excess
``sum_c (y - m)_c / sum_c R_c``; place a lobe there by a matched filter over the
neighbouring pixels (direction on a tangent grid, sharpness on a log grid); refit SH and
its amplitude linearly; repeat the filter once on the cleaned residual; then refit every
unknown jointly (LM); repeat for the next light.

Model selection (:func:`select_parametric`) is by BIC (see its docstring).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..errors import ConvergenceError, NonFiniteError, ShapeError
from ..lighting.sh import num_coeffs, sh_eval, sh_order_of
from ..maps.cubemap import CubeMap, face_st, texel_directions, texel_solid_angles
from ..maps.sphere import fibonacci_sphere, frame, safe_normalize
from ..render.camera import subpixel_offsets
from .data import ProbeData, map_scale
from .problem import robust_residual
from .samples import ProbeSamples
from .solvers import SolverSpec, least_squares_solver

__all__ = [
    "ParametricEnv",
    "sh_only",
    "ParametricFit",
    "ParametricSelection",
    "radiance",
    "light_power",
    "to_cube",
    "describe",
    "cube_size_for",
    "render_parametric",
    "fit_parametric",
    "select_parametric",
]

# --------------------------------------------------------------------------------------
# The map


class ParametricEnv(eqx.Module):
    """SH background plus spherical-Gaussian lights (module doc for the formula).

    ``sh``: ((L+1)^2, 3) coefficients; ``directions``: (K, 3) unit vectors toward the
    lights; ``sharpness``: (K,) ``kappa > 0``; ``amplitude``: (K, 3) peak radiance ``>= 0``.
    ``K = 0`` is allowed (SH only).
    """

    sh: Float[Array, "N 3"]
    directions: Float[Array, "K 3"]
    sharpness: Float[Array, "K"]
    amplitude: Float[Array, "K 3"]

    def __check_init__(self):
        sh, d, k, a = (getattr(v, "shape", None) for v in (self.sh, self.directions, self.sharpness, self.amplitude))
        if sh is None or len(sh) != 2 or sh[1] != 3:
            raise ShapeError(f"ParametricEnv.sh must have shape ((L+1)^2, 3); got {sh}")
        try:
            sh_order_of(sh[0])
        except ValueError:
            raise ShapeError(f"ParametricEnv.sh has {sh[0]} rows, not a square number (L+1)^2") from None
        if d is None or len(d) != 2 or d[1] != 3:
            raise ShapeError(f"ParametricEnv.directions must have shape (K, 3); got {d}")
        n = d[0]
        if k != (n,) or a != (n, 3):
            raise ShapeError(f"ParametricEnv with {n} lights needs sharpness ({n},) and amplitude ({n}, 3); got {k} and {a}")

    @property
    def order(self) -> int:
        return sh_order_of(self.sh.shape[0])

    @property
    def num_lights(self) -> int:
        return int(self.directions.shape[0])

    def radiance(self, dirs: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """``L(dirs)``, see :func:`radiance`."""
        return radiance(self, dirs)

    def light_power(self) -> Float[Array, "K 3"]:
        """Power of every light, see :func:`light_power`."""
        return light_power(self)

    def to_cube(self, size: int, **kwargs) -> CubeMap:
        """Area-correct cube map, see :func:`to_cube`."""
        return to_cube(self, size, **kwargs)

    def describe(self) -> dict:
        """JSON-serialisable summary, see :func:`describe`."""
        return describe(self)


def sh_only(coeffs: Float[Array, "N 3"]) -> ParametricEnv:
    """A :class:`ParametricEnv` without lights."""
    coeffs = jnp.asarray(coeffs)
    dt = coeffs.dtype
    return ParametricEnv(coeffs, jnp.zeros((0, 3), dt), jnp.zeros((0,), dt), jnp.zeros((0, 3), dt))


def _lobes(dirs: Float[Array, "... 3"], mu: Float[Array, "K 3"], kappa: Float[Array, "K"]) -> Float[Array, "... K"]:
    """``exp(-kappa |mu - w|^2 / 2) = exp(kappa (mu . w - 1))`` for unit ``w`` and ``mu``."""
    diff = dirs[..., None, :] - mu
    d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2 + diff[..., 2] ** 2
    return jnp.exp(-0.5 * kappa * d2)


def radiance(env: ParametricEnv, dirs: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``L(w) = sum c_lm Y_lm(w) + sum_k a_k exp(kappa_k (mu_k . w - 1))`` at ``dirs``
    (any length; zero -> +Z). Finite values and gradients everywhere (polynomial SH,
    a lobe exponent that is ``<= 0``)."""
    d = safe_normalize(jnp.asarray(dirs, env.sh.dtype))
    out = jnp.einsum("...n,nc->...c", sh_eval(env.order, d).astype(env.sh.dtype), env.sh)
    if env.num_lights:
        out = out + _lobes(d, env.directions, env.sharpness) @ env.amplitude
    return out


def _unit_lobe_power(kappa):
    """``int exp(kappa (mu . w - 1)) dw = 2 pi (1 - exp(-2 kappa)) / kappa`` (no cancellation)."""
    return 2.0 * np.pi * (-jnp.expm1(-2.0 * kappa)) / kappa


def light_power(env: ParametricEnv) -> Float[Array, "K 3"]:
    """Power (radiance x solid angle) of every lobe: ``2 pi a (1 - exp(-2 kappa)) / kappa``."""
    return env.amplitude * _unit_lobe_power(env.sharpness)[:, None]


# --------------------------------------------------------------------------------------
# The ball's pixels: SH point-sampled, lobes integrated over each sample's footprint


class _Footprints(eqx.Module):
    """Each ball pixel's footprint on the sphere, as the locally affine map from pixel
    coordinates ``t`` (unit square centred on the pixel, x right, y down) to directions:
    ``w(t) ~ centre + E t``. Stored: ``centre`` (P, 3); ``to_pixel`` (P, 2, 3) =
    ``(E^T E)^{-1} E^T`` (tangent offset -> pixel coordinates); ``gram`` (P, 3) =
    ``(G11, G12, G22)`` of ``G = E^T E`` (rad^2 per pixel^2); ``refl`` (P, 3) the pixel's
    mean reflectance."""

    centre: Float[Array, "P 3"]
    to_pixel: Float[Array, "P 2 3"]
    gram: Float[Array, "P 3"]
    refl: Float[Array, "P 3"]


def _footprints(dirs: Float[Array, "P K 3"], refl: Float[Array, "P K 3"]) -> _Footprints:
    """Footprints from the sub-pixel samples: ``E`` is the least-squares fit of the sample
    directions against their offsets (:func:`envmap_jax.render.camera.subpixel_offsets`,
    the layout :func:`.model.ball_samples` uses for a smooth ball). One sample per pixel
    gives ``E = 0``: lobes are then point-sampled at the sample. Samples drawn from a
    glossy ball's GGX lobe are not a pixel grid: this model is for smooth (mirror,
    conductor) balls."""
    k = dirs.shape[1]
    with jax.ensure_compile_time_eval():  # a constant, also when traced under jit
        offs = np.asarray(subpixel_offsets(k), np.float64)  # (K, 2), x right, y down, in [0, 1)
    oc = offs - offs.mean(axis=0)
    gram_o = oc.T @ oc
    pinv = np.linalg.pinv(gram_o) if k > 1 else np.zeros((2, 2))
    mean = jnp.mean(dirs, axis=1)
    e = jnp.einsum("pkc,ki,ij->pcj", dirs - mean[:, None, :], jnp.asarray(oc, dirs.dtype), jnp.asarray(pinv, dirs.dtype))
    centre = mean + jnp.einsum("pcj,j->pc", e, jnp.asarray(0.5 - offs.mean(axis=0), dirs.dtype))
    g = jnp.einsum("pci,pcj->pij", e, e)
    det = g[:, 0, 0] * g[:, 1, 1] - g[:, 0, 1] ** 2
    ok = det > 1e-30
    inv = jnp.stack([jnp.stack([g[:, 1, 1], -g[:, 0, 1]], -1), jnp.stack([-g[:, 0, 1], g[:, 0, 0]], -1)], -2)
    inv = jnp.where(ok[:, None, None], inv / jnp.where(ok, det, 1.0)[:, None, None], 0.0)
    to_pixel = jnp.einsum("pij,pcj->pic", inv, e)
    gram = jnp.stack([g[:, 0, 0], g[:, 0, 1], g[:, 1, 1]], axis=-1)
    return _Footprints(safe_normalize(centre), to_pixel, gram, jnp.mean(refl, axis=1))


_SQRT2 = math.sqrt(2.0)


def _interval_mean(d, sigma):
    """Mean over ``x`` in [-1/2, 1/2] of ``exp(-(x - d)^2 / (2 sigma^2))`` (a Gaussian
    profile averaged over one pixel), from ``erfc`` of ``|d|`` so the tails keep their
    relative accuracy; the point value ``exp(-d^2 / (2 sigma^2))`` when ``sigma >> 1``."""
    broad = sigma > 100.0
    s = jnp.where(broad, 1.0, sigma)
    x, e = jnp.abs(d) / (s * _SQRT2), 0.5 / (s * _SQRT2)
    box = (math.sqrt(math.pi) / 2.0) * (jax.scipy.special.erfc(x - e) - jax.scipy.special.erfc(x + e)) / (2.0 * e)
    return jnp.where(broad, jnp.exp(-0.5 * jnp.square(d / sigma)), box)


def _truncated_mean(d, sigma):
    """Mean of ``x`` under ``exp(-(x - d)^2 / (2 sigma^2))`` restricted to [-1/2, 1/2]:
    ``|d| + sigma (phi(lo) - phi(hi)) / (Phi(hi) - Phi(lo))`` (sign of ``d`` restored; 0 for
    a broad profile). Where that mass is below 1e-12 (the profile > 7 sigma beyond the
    edge; float32 ratios of its tails and their derivatives would be 0/0) the Mills-ratio asymptote
    ``1/2 - sigma^2 / (|d| - 1/2)`` is used instead."""
    a = jnp.abs(d)
    lo, hi = (-0.5 - a) / sigma, (0.5 - a) / sigma
    mass = 0.5 * (jax.scipy.special.erfc(-hi / _SQRT2) - jax.scipy.special.erfc(-lo / _SQRT2))
    ok = mass > 1e-12  # mass^2 (in the derivative of the ratio) must not underflow float32
    lo_s, hi_s = jnp.where(ok, lo, 0.0), jnp.where(ok, hi, 1.0)
    dens = (jnp.exp(-0.5 * lo_s * lo_s) - jnp.exp(-0.5 * hi_s * hi_s)) / math.sqrt(2.0 * math.pi)
    exact = a + sigma * dens / jnp.where(ok, mass, 1.0)
    beyond = jnp.maximum(a - 0.5, sigma)
    asymptote = 0.5 - sigma * sigma / beyond
    return jnp.sign(d) * jnp.clip(jnp.where(ok, exact, asymptote), 0.0, 0.5)


def _pixel_lobes(fp: _Footprints, mu: Float[Array, "L 3"], kappa: Float[Array, "L"]) -> Float[Array, "P L"]:
    """Mean of each unit lobe ``exp(kappa (mu . w - 1)) = exp(-kappa |mu - w|^2 / 2)`` over
    each pixel's footprint.

    ``mu`` is placed in the pixel's tangent plane at the offset ``o`` along its tangential
    direction with ``|o| = |mu - centre|`` (the chord: so the exponent at the pixel centre is
    exact for any angle), in pixel coordinates ``s = (E^T E)^{-1} E^T o``. There the lobe is
    ``exp(-(t - s)^T Q (t - s) / 2)``, ``Q = kappa E^T E``, and its mean over the unit
    pixel square factors by the chain rule (``t_1`` marginal, then ``t_2`` given ``t_1``):
    the exact mean of the ``t_1`` marginal over the pixel (:func:`_interval_mean`,
    ``sigma_1^2 = (Q^-1)_11``) times that of the ``t_2`` conditional (``sigma_2^2 = 1 / Q_22``,
    centre ``s_2 - (Q_12 / Q_22)(t_1* - s_1)``) at ``t_1*``, the mean of ``t_1`` over the
    pixel (:func:`_truncated_mean`). Exact for a lobe much broader than a pixel (its value
    at the centre) and for one much sharper (``P / (a Omega_pixel)`` inside, 0 outside:
    pixels tile the sphere, so its power is seen wherever it is, and none of it leaks into
    the neighbours of an HDR photo); between, the one approximation is the conditional
    taken at ``t_1*``.
    """
    c = fp.centre[:, None, :]
    d = mu[None, :, :] - c  # (P, L, 3)
    chord2 = jnp.sum(d * d, axis=-1)
    cos_t = jnp.sum(mu[None, :, :] * c, axis=-1)
    v = mu[None, :, :] - cos_t[..., None] * c  # tangential part, |v| = sin(theta)
    # |o| = chord = 2 sin(theta/2) = |v| sqrt(2 / (1 + cos theta)): smooth through theta = 0;
    # near the antipode the tangential direction is undefined and any tangent will do.
    far = cos_t < -1.0 + 1e-6
    o_near = v * jnp.sqrt(2.0 / (1.0 + jnp.where(far, 0.0, cos_t)))[..., None]
    o = jnp.where(far[..., None], 2.0 * frame(fp.centre)[0][:, None, :], o_near)
    s = jnp.einsum("pic,plc->pli", fp.to_pixel, o)  # (P, L, 2)
    g11, g12, g22 = (fp.gram[:, None, i] for i in range(3))
    det = g11 * g22 - g12 * g12
    degenerate = det <= 1e-30  # one sample per pixel: no footprint, point-sample the lobe
    det_s = jnp.where(degenerate, 1.0, det)
    g22s = jnp.where(degenerate, 1.0, g22)

    # t_1 marginal over the pixel, times the t_2 conditional at t_1*
    sigma1 = jnp.sqrt(g22s / (kappa * det_s))
    sigma2 = 1.0 / jnp.sqrt(kappa * g22s)
    t1 = _truncated_mean(s[..., 0], sigma1)
    box = _interval_mean(s[..., 0], sigma1) * _interval_mean(s[..., 1] - (g12 / g22s) * (t1 - s[..., 0]), sigma2)
    point = jnp.exp(-0.5 * kappa * chord2)
    return jnp.where(degenerate, point, box)


def render_parametric(env: ParametricEnv, samples: ProbeSamples) -> Float[Array, "P 3"]:
    """Model value of every ball pixel: ``mean_k R_pk sum c Y(w_pk)`` (SH, smooth at pixel
    scale, point-sampled) plus ``R_p sum_j a_j M_pj`` with ``M_pj`` the mean of lobe ``j``
    over the pixel's footprint (:func:`_pixel_lobes`) and ``R_p`` the pixel's mean reflectance.

    This is the area mean of ``L`` over the pixel that a camera records, for a sun of any
    size: a lobe point-sampled between the samples would be invisible, and its Gaussian
    tails would spill into the neighbouring pixels of an HDR photo. Differentiable in ``env``.
    """
    dirs = safe_normalize(jnp.asarray(samples.dirs, env.sh.dtype))
    refl = jnp.asarray(samples.reflectance, env.sh.dtype)
    out = jnp.mean(refl * jnp.einsum("pkn,nc->pkc", sh_eval(env.order, dirs).astype(env.sh.dtype), env.sh), axis=1)
    if env.num_lights:
        fp = _footprints(dirs, refl)
        out = out + fp.refl * (_pixel_lobes(fp, env.directions, env.sharpness) @ env.amplitude)
    return out


# --------------------------------------------------------------------------------------
# Rasterisation: area-correct texel means


@functools.lru_cache(maxsize=16)
def _sub_texels_np(size: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (6, S, S, k*k, 3) of a k x k grid of sub-texel centres and their
    exact solid angles (6, S, S, k*k) (they sum to each texel's solid angle): the texels of
    the face-``S k`` cube, regrouped by the face-``S`` texel they fall in."""
    n = size * k
    with jax.ensure_compile_time_eval():  # NumPy constants even when called under jit
        dirs = np.asarray(texel_directions(n), np.float64)
        omega = np.asarray(texel_solid_angles(n), np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    dirs = dirs.reshape(6, size, k, size, k, 3).transpose(0, 1, 3, 2, 4, 5).reshape(6, size, size, k * k, 3)
    omega = omega.reshape(6, size, k, size, k).transpose(0, 1, 3, 2, 4).reshape(6, size, size, k * k)
    return dirs, omega


def _lobe_nodes(mu: Float[Array, "K 3"], kappa: Float[Array, "K"], n_u: int, n_phi: int) -> Float[Array, "K M 3"]:
    """Directions of ``n_u x n_phi`` equal-power strata of every lobe.

    With ``u = 1 - mu . w`` and ``phi`` the azimuth about ``mu``, ``dw = du dphi`` and the
    lobe is ``exp(-kappa u)``: strata of equal power are equal steps of the CDF
    ``F(u) = (1 - exp(-kappa u)) / (1 - exp(-2 kappa))`` times equal steps in ``phi``.
    Node ``i`` sits at ``F^{-1}((i + 1/2) / n_u)`` (``-log1p(xi expm1(-2 kappa)) / kappa``).
    """
    xi = (jnp.arange(n_u, dtype=mu.dtype) + 0.5) / n_u
    u = -jnp.log1p(xi[None, :] * jnp.expm1(-2.0 * kappa)[:, None]) / kappa[:, None]  # (K, n_u)
    u = jnp.clip(u, 0.0, 2.0)
    cos_t = 1.0 - u
    sin_t = jnp.sqrt(jnp.clip(u * (2.0 - u), 0.0, 1.0))
    phi = 2.0 * np.pi * (jnp.arange(n_phi, dtype=mu.dtype) + 0.5) / n_phi
    t1, t2 = frame(mu)
    ring = jnp.cos(phi)[None, :, None] * t1[:, None, :] + jnp.sin(phi)[None, :, None] * t2[:, None, :]  # (K, n_phi, 3)
    nodes = cos_t[:, :, None, None] * mu[:, None, None, :] + sin_t[:, :, None, None] * ring[:, None, :, :]
    return safe_normalize(nodes.reshape(mu.shape[0], n_u * n_phi, 3))


def _texel_index(dirs: Float[Array, "... 3"], size: int):
    """Flat texel index ``(face * S + row) * S + col`` of the texel containing each direction."""
    face, s, t = face_st(dirs)
    col = jnp.clip(jnp.floor(s * size), 0, size - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(t * size), 0, size - 1).astype(jnp.int32)
    return (face * size + row) * size + col


@functools.partial(jax.jit, static_argnames=("size", "k_sh", "k_lobe", "n_u", "n_phi"))
def _to_cube_jit(env: ParametricEnv, size: int, k_sh: int, k_lobe: int, n_u: int, n_phi: int):
    dt = env.sh.dtype
    with jax.ensure_compile_time_eval():
        omega_t = texel_solid_angles(size, dt)  # (6, S, S)
    # SH part: solid-angle-weighted mean of k_sh x k_sh sub-texel samples, face by face.
    d_sh, w_sh = (jnp.asarray(a, dt) for a in _sub_texels_np(size, k_sh))

    def sh_face(args):
        d, w = args
        vals = jnp.einsum("...n,nc->...c", sh_eval(env.order, d).astype(dt), env.sh)
        return jnp.einsum("ijs,ijsc->ijc", w, vals)

    faces = jax.lax.map(sh_face, (d_sh, w_sh)) / omega_t[..., None]
    if env.num_lights == 0:
        return faces
    mu, kappa, amp = env.directions, env.sharpness, env.amplitude
    power = light_power(env)  # (K, 3), the closed form
    # Broad lobes (width >= 6 sub-sample spacings): supersampled texel means, rescaled
    # so that the rasterised power equals the closed form (removes the small quadrature bias).
    d_lb, w_lb = (jnp.asarray(a, dt) for a in _sub_texels_np(size, k_lobe))

    def lobe_face(args):
        d, w = args
        return jnp.einsum("ijs,ijsk->ijk", w, _lobes(d, mu, kappa))  # (S, S, K) lobe integrals

    lobe_int = jax.lax.map(lobe_face, (d_lb, w_lb))  # (6, S, S, K)
    raster_power = jnp.sum(lobe_int, axis=(0, 1, 2))
    ok = raster_power > 0
    fix = jnp.where(ok, _unit_lobe_power(kappa) / jnp.where(ok, raster_power, 1.0), 0.0)
    spacing = 2.0 / (size * k_lobe)  # sub-sample spacing at a face centre, radians
    broad = (1.0 / jnp.sqrt(kappa) >= 6.0 * spacing) & ok
    broad_part = jnp.einsum("fijk,k,kc->fijc", lobe_int, jnp.where(broad, fix, 0.0), amp)
    # Sharp lobes: n_u x n_phi equal-power strata, each depositing its power in its texel.
    nodes = _lobe_nodes(mu, kappa, n_u, n_phi)
    idx = _texel_index(nodes, size).reshape(-1)
    node_power = jnp.where(broad[:, None], 0.0, power)[:, None, :] / (n_u * n_phi)
    node_power = jnp.broadcast_to(node_power, nodes.shape[:2] + (3,)).reshape(-1, 3)
    sharp_part = jax.ops.segment_sum(node_power, idx, num_segments=6 * size * size).reshape(6, size, size, 3)
    return faces + (broad_part + sharp_part) / omega_t[..., None]


def to_cube(env: ParametricEnv, size: int, *, supersample: int | None = None, lobe_supersample: int | None = None,
            lobe_nodes: int = 256) -> CubeMap:
    """Rasterise ``env`` into a ``CubeMap`` of face ``size`` whose texels are the MEANS of
    ``L`` over their footprints (so ``sum_t L_t Omega_t`` is the map's power).

    * SH part: ``supersample^2`` sub-texel samples weighted by their exact solid angles
      (default ``clip(ceil(8 (L+1) / size), 1, 8)``: >= 16 samples per shortest wavelength).
    * Broad lobes (``1/sqrt(kappa) >= 6`` sub-sample spacings at ``lobe_supersample``,
      default ``clip(ceil(256 / size), 4, 32)``): the same supersampling (midpoint error
      ``<~ 1e-3``), rescaled per lobe to the closed-form power.
    * Sharp lobes: integrated by ``lobe_nodes^2`` equal-power strata of the lobe
      (:func:`_lobe_nodes`), each adding its power to the texel that contains it: the power
      is the closed form to rounding however small the lobe is against a texel.
    """
    size = int(size)
    if size < 1:
        raise ShapeError(f"cube face size must be >= 1; got {size}")
    k_sh = int(supersample) if supersample is not None else int(min(8, max(1, math.ceil(8 * (env.order + 1) / size))))
    k_lobe = int(lobe_supersample) if lobe_supersample is not None else int(min(32, max(4, math.ceil(256 / size))))
    return CubeMap(_to_cube_jit(env, size, k_sh, k_lobe, int(lobe_nodes), int(lobe_nodes)))


def cube_size_for(env: ParametricEnv, max_size: int = 256, min_size: int = 8) -> int:
    """Face size a cube export of ``env`` needs: the smallest power of two whose texel
    spacing ``pi / (2 S)`` is at most a quarter of the SH's shortest half-wavelength
    ``pi / L`` (``S >= 2 L``) and at most the width ``1 / sqrt(kappa)`` of every lobe
    (clipped to ``[min_size, max_size]``; the export keeps every lobe's power anyway)."""
    need = 2.0 * env.order
    if env.num_lights:
        need = max(need, float(np.max(np.pi / 2.0 * np.sqrt(np.asarray(env.sharpness, np.float64)))))
    s = min_size
    while s < need and s < max_size:
        s *= 2
    return int(min(s, max_size))


def _direction_angles(d: np.ndarray) -> tuple[float, float]:
    """Elevation above the XZ plane and azimuth from +Z toward +X, degrees (procedural.default_sky's)."""
    x, y, z = (float(v) for v in d)
    return math.degrees(math.asin(max(-1.0, min(1.0, y)))), math.degrees(math.atan2(x, z))


def describe(env: ParametricEnv) -> dict:
    """A JSON-serialisable summary for reports: order, coefficient count, the background's
    mean radiance (``c_00 / sqrt(4 pi)``), its minimum over 4096 directions (negative means
    the SH background undershoots somewhere), its power ``sqrt(4 pi) c_00``, and per light
    direction, elevation/azimuth, sharpness, angular width ``1 / sqrt(kappa)``, peak
    radiance and power; the suggested cube face (:func:`cube_size_for`)."""
    sh = np.asarray(env.sh, np.float64)
    grid = jnp.asarray(fibonacci_sphere(4096), env.sh.dtype)
    bg = np.asarray(jnp.einsum("gn,nc->gc", sh_eval(env.order, grid), env.sh), np.float64)
    lights = []
    powers = np.asarray(light_power(env), np.float64)
    for j in range(env.num_lights):
        d = np.asarray(env.directions[j], np.float64)
        elev, azim = _direction_angles(d)
        kappa = float(env.sharpness[j])
        lights.append({
            "direction": d.tolist(), "elevation_deg": elev, "azimuth_deg": azim, "sharpness": kappa,
            "width_deg": math.degrees(1.0 / math.sqrt(kappa)), "amplitude": np.asarray(env.amplitude[j], np.float64).tolist(),
            "power": powers[j].tolist(),
        })
    return {
        "model": "sh+lights", "sh_order": env.order, "sh_coefficients": int(sh.shape[0]), "num_lights": env.num_lights,
        "num_parameters": _num_parameters(env.order, env.num_lights),
        "background_mean": (sh[0] / math.sqrt(4.0 * math.pi)).tolist(), "background_min": bg.min(axis=0).tolist(),
        "background_power": (sh[0] * math.sqrt(4.0 * math.pi)).tolist(), "lights": lights,
        "total_power": (sh[0] * math.sqrt(4.0 * math.pi) + powers.sum(axis=0)).tolist(),
        "suggested_cube_size": cube_size_for(env),
    }


def _num_parameters(order: int, num_lights: int) -> int:
    """Free scalars: 3 per SH coefficient; 2 (direction) + 1 (sharpness) + 3 (amplitude) per light."""
    return 3 * num_coeffs(order) + 6 * num_lights


# --------------------------------------------------------------------------------------
# The least-squares problem (padded to the largest candidate; masks select a candidate)


class _Design(eqx.Module):
    """Fixed arrays of one data set: ``basis[p, n, c] = mean_k R_pkc Y_n(w_pk)``, the samples,
    their footprints and the observations."""

    basis: Float[Array, "P N 3"]
    dirs: Float[Array, "P K 3"]
    refl: Float[Array, "P K 3"]
    footprints: _Footprints
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]


class _Chart(eqx.Module):
    """Where the unknowns ``x`` (flat, dimensionless) sit: natural unknowns
    ``u = centre + scale * x`` laid out as [SH (N*3) | chart offsets (L*2) | sharpness
    logits (L) | amplitude pre-softplus (L*3)]; ``active`` 0 for pinned entries. Light
    ``j`` lives in the tangent chart ``(tan1, tan2)`` of its ``anchor``, within ``reach``."""

    centre: Float[Array, "n"]
    scale: Float[Array, "n"]
    active: Float[Array, "n"]
    sh_mask: Float[Array, "N"]
    light_mask: Float[Array, "L"]
    anchor: Float[Array, "L 3"]
    tan1: Float[Array, "L 3"]
    tan2: Float[Array, "L 3"]
    reach: Float[Array, "L"]
    amp_scale: Float[Array, "L"]
    log_kappa_lo: Float[Array, "L"]
    log_kappa_hi: Float[Array, "L"]


class _SolveConfig(NamedTuple):
    solver: str = "lm"
    loss: str = "l2"
    delta: float = 3.0
    max_steps: int = 60
    # Cauchy termination (RMS norms) on the accepted step: x is dimensionless (unit Jacobian
    # columns) and residuals are in units of sigma, so 1e-4 means "the step moved the fit by
    # 1e-4 of the noise"; tighter tests only chase float32 rounding of the loss.
    rtol: float = 1e-4
    atol: float = 1e-4


def _unpack(u, chart: _Chart):
    """Natural unknowns -> (SH (N, 3), directions (L, 3), sharpness (L,), amplitudes (L, 3)), masked."""
    n, l = chart.sh_mask.shape[0], chart.light_mask.shape[0]
    i = 0
    sh = u[i:i + 3 * n].reshape(n, 3) * chart.sh_mask[:, None]
    i += 3 * n
    ab = u[i:i + 2 * l].reshape(l, 2)
    i += 2 * l
    s = u[i:i + l]
    i += l
    q = u[i:i + 3 * l].reshape(l, 3)
    off = chart.reach[:, None] * jnp.tanh(ab / chart.reach[:, None])  # each light stays within reach of its anchor
    mu = safe_normalize(chart.anchor + off[:, :1] * chart.tan1 + off[:, 1:] * chart.tan2)
    kappa = jnp.exp(chart.log_kappa_lo + (chart.log_kappa_hi - chart.log_kappa_lo) * jax.nn.sigmoid(s))
    amp = chart.amp_scale[:, None] * jax.nn.softplus(q) * chart.light_mask[:, None]
    return sh, mu, kappa, amp


def _model(sh, mu, kappa, amp, design: _Design) -> Float[Array, "P 3"]:
    """The pixel model of :func:`render_parametric` from the precomputed SH design and the lobes."""
    out = jnp.einsum("pnc,nc->pc", design.basis, sh)
    if mu.shape[0]:
        out = out + design.footprints.refl * (_pixel_lobes(design.footprints, mu, kappa) @ amp)
    return out


def _whitened(model, design: _Design):
    """``(m - y) / sigma``, one-sided ``min(., 0)`` on censored entries (as in :mod:`.problem`)."""
    r = (model - design.value) / design.sigma
    return jnp.where(design.censored, jnp.minimum(r, 0.0), r)


_RIDGE = 1e-3


def _residuals(x, args, cfg: _SolveConfig):
    chart, design = args
    u = chart.centre + chart.scale * x
    r = _whitened(_model(*_unpack(u, chart), design), design)
    # Pinned (inactive) unknowns: a unit residual keeps them at the start, so every
    # candidate shares one compiled solve. Active ones get a 1e-3 ridge (1e-6 of the unit
    # Jacobi-scaled curvature): it keeps the normal equations positive definite when a
    # lobe's sharpness or position has no data (a saturated logit, a lobe off the ball).
    return robust_residual(r, cfg.loss, cfg.delta), jnp.where(chart.active > 0, _RIDGE, 1.0) * x

def _solver_spec(cfg: _SolveConfig) -> SolverSpec:
    """LM with the eager trust region, or Gauss-Newton with Armijo backtracking; each step
    by Cholesky of the (few hundred square) normal equations: XLA's CPU QR of the tall
    Jacobian costs ~1000 times more and buys nothing once the unknowns are scaled."""
    if cfg.solver not in ("lm", "gn"):
        raise ValueError(f"unknown solver {cfg.solver!r}; use 'lm' or 'gn'")
    return SolverSpec(method="lm" if cfg.solver == "lm" else "gn_armijo", linear="cholesky", rtol=cfg.rtol,
                      atol=cfg.atol, trust_region="eager")


def _make_solver(cfg: _SolveConfig):
    return least_squares_solver(_solver_spec(cfg))

class _Stats(NamedTuple):
    chi2: Float[Array, ""]
    num_active: Float[Array, ""]
    steps: Any
    ok: Bool[Array, ""]
    finite: Bool[Array, ""]


def _chi2(model, design: _Design):
    """chi^2 of the whitened residual over active entries (uncensored, or censored and violated)."""
    r = _whitened(model, design)
    active = (~design.censored) | (r < 0)
    return jnp.sum(jnp.where(active, r * r, 0.0)), jnp.sum(active).astype(r.dtype)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _solve_jit(chart: _Chart, design: _Design, cfg: _SolveConfig):
    fn = lambda x, a: _residuals(x, a, cfg)  # noqa: E731
    x0 = jnp.zeros_like(chart.centre)
    sol = optx.least_squares(fn, _make_solver(cfg), x0, (chart, design), max_steps=cfg.max_steps, throw=False)
    u = chart.centre + chart.scale * sol.value
    parts = _unpack(u, chart)
    chi2, num = _chi2(_model(*parts, design), design)
    finite = jnp.all(jnp.isfinite(u)) & jnp.isfinite(chi2)
    return parts, _Stats(chi2, num, sol.stats["num_steps"], sol.result == optx.RESULTS.successful, finite)


@jax.jit
def _column_norms(chart: _Chart, design: _Design) -> Float[Array, "n"]:
    """Norms of the columns of the whitened (two-sided) model Jacobian w.r.t. ``u`` at ``centre``."""

    def f(u):
        return ((_model(*_unpack(u, chart), design) - design.value) / design.sigma).reshape(-1)

    jac = jax.jacfwd(f)(chart.centre)
    return jnp.sqrt(jnp.sum(jnp.square(jac), axis=0))


@jax.jit
def _model_jit(sh, mu, kappa, amp, design):
    return _model(sh, mu, kappa, amp, design)


@functools.partial(jax.jit, static_argnames=("order",))
def _make_design(dirs, refl, value, sigma, censored, order: int) -> _Design:
    dirs = safe_normalize(dirs)
    basis = jnp.einsum("pkc,pkn->pnc", refl, sh_eval(order, dirs).astype(refl.dtype)) / dirs.shape[1]
    return _Design(basis, dirs, refl, _footprints(dirs, refl), value, sigma, censored)


def _check_data(data: ProbeData) -> None:
    if not isinstance(data, ProbeData):
        raise TypeError(f"expected envmap_jax.inverse.ProbeData, not {type(data).__name__}")
    p, k = data.samples.dirs.shape[:2]
    shapes = {"samples.dirs": (data.samples.dirs.shape, (p, k, 3)), "samples.reflectance": (data.samples.reflectance.shape, (p, k, 3)),
              "value": (data.value.shape, (p, 3)), "sigma": (data.sigma.shape, (p, 3)), "censored": (data.censored.shape, (p, 3))}
    for name, (got, want) in shapes.items():
        if tuple(got) != want:
            raise ShapeError(f"ProbeData.{name} has shape {tuple(got)}; expected {want} for {p} pixels x {k} samples")
    if p == 0:
        raise ShapeError("ProbeData has no pixels")
    for name in ("value", "sigma"):
        if not bool(jnp.all(jnp.isfinite(getattr(data, name)))):
            raise NonFiniteError(f"ProbeData.{name} holds NaN or Inf values")
    if not bool(jnp.all(data.sigma > 0)):
        raise ShapeError("ProbeData.sigma must be positive everywhere (it whitens the residuals)")


# --------------------------------------------------------------------------------------
# Greedy light search and the refit


class _Problem(NamedTuple):
    design: _Design
    n_max: int  # padded SH coefficient count
    l_max: int  # padded light count (>= 1)
    kappa_range: tuple[float, float]
    scale: float  # typical radiance of the map (fit.map_scale)


def _prepare(data: ProbeData, max_order: int, max_lights: int, kappa_range) -> _Problem:
    _check_data(data)
    lo, hi = (float(v) for v in kappa_range)
    if not (0.0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"kappa_range must be 0 < lo < hi < inf; got {kappa_range}")
    if int(max_order) < 0 or int(max_lights) < 0:
        raise ValueError(f"SH order and light count must be >= 0; got {max_order}, {max_lights}")
    f32 = jnp.float32
    design = _make_design(jnp.asarray(data.samples.dirs, f32), jnp.asarray(data.samples.reflectance, f32),
                          jnp.asarray(data.value, f32), jnp.asarray(data.sigma, f32), jnp.asarray(data.censored, bool),
                          int(max_order))
    refl = jnp.mean(design.refl, axis=1)
    return _Problem(design, num_coeffs(max_order), max(1, int(max_lights)), (lo, hi),
                    float(map_scale(design.value, design.censored, refl)))


class _State(NamedTuple):
    """Unpadded current estimate (numpy float64 for bookkeeping)."""

    sh: np.ndarray  # (n_active, 3)
    mu: np.ndarray  # (n_lights, 3)
    kappa: np.ndarray  # (n_lights,)
    amp: np.ndarray  # (n_lights, 3)
    anchor: np.ndarray  # (n_lights, 3) the residual peak each light was created at
    reach: np.ndarray  # (n_lights,) radians it may move from there


def _padded(state: _State, prob: _Problem):
    """State padded to the problem's shapes, with masks."""
    n, l = prob.n_max, prob.l_max
    k = state.mu.shape[0]
    sh = np.zeros((n, 3))
    sh[: state.sh.shape[0]] = state.sh
    sh_mask = (np.arange(n) < state.sh.shape[0]).astype(np.float64)
    mu = np.tile([0.0, 0.0, 1.0], (l, 1))
    mu[:k] = state.mu
    kappa = np.full(l, math.sqrt(prob.kappa_range[0] * prob.kappa_range[1]))
    kappa[:k] = state.kappa
    amp = np.zeros((l, 3))
    amp[:k] = state.amp
    light_mask = (np.arange(l) < k).astype(np.float64)
    return sh, sh_mask, mu, kappa, amp, light_mask


def _padded_anchors(state: _State, prob: _Problem):
    k, l = state.mu.shape[0], prob.l_max
    anchor = np.tile([0.0, 0.0, 1.0], (l, 1))
    anchor[:k] = state.anchor
    reach = np.ones(l)
    reach[:k] = state.reach
    return anchor, reach


def _chart_for(state: _State, prob: _Problem) -> _Chart:
    """Chart centred on ``state`` (tangent chart at its directions, amplitude scale = its
    amplitudes), with the Jacobi scaling measured there."""
    sh, sh_mask, mu, kappa, amp, light_mask = _padded(state, prob)
    lo, hi = np.full(prob.l_max, math.log(prob.kappa_range[0])), np.full(prob.l_max, math.log(prob.kappa_range[1]))
    frac = np.clip((np.log(kappa) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    s = np.log(frac) - np.log1p(-frac)
    floor = 1e-6 * prob.scale
    amp_scale = np.maximum(amp.max(axis=1), floor)
    ratio = np.maximum(amp / amp_scale[:, None], 1e-4)
    q = np.where(ratio > 20, ratio, np.log(np.expm1(np.minimum(ratio, 20))))  # softplus^{-1}
    q = np.where(light_mask[:, None] > 0, q, 0.0)
    anchor, reach = _padded_anchors(state, prob)
    t1, t2 = (np.asarray(v, np.float64) for v in frame(jnp.asarray(anchor, jnp.float32)))
    # Current directions in the anchors' charts (gnomonic offsets, inverse of the tanh bound).
    gn = mu / np.maximum(np.sum(mu * anchor, axis=1, keepdims=True), 0.05) - anchor
    comp = np.stack([np.sum(gn * t1, axis=1), np.sum(gn * t2, axis=1)], axis=1)
    ab = reach[:, None] * np.arctanh(np.clip(comp / reach[:, None], -0.99, 0.99))
    ab = np.where(light_mask[:, None] > 0, ab, 0.0)
    centre = np.concatenate([sh.ravel(), ab.ravel(), s, q.ravel()])
    active = np.concatenate([np.repeat(sh_mask, 3), np.repeat(light_mask, 2), light_mask, np.repeat(light_mask, 3)])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    chart = _Chart(f32(centre), f32(np.ones_like(centre)), f32(active), f32(sh_mask), f32(light_mask), f32(anchor), f32(t1), f32(t2),
                   f32(reach), f32(amp_scale), f32(lo), f32(hi))
    norms = np.asarray(_column_norms(chart, prob.design), np.float64)
    ref = norms[active > 0].max() if np.any(active > 0) else 1.0
    good = (active > 0) & (norms > 1e-7 * max(ref, 1e-30))
    scale = np.where(good, 1.0 / np.where(good, norms, 1.0), 1.0)
    return eqx.tree_at(lambda c: c.scale, chart, f32(scale))


def _refine(state: _State, prob: _Problem, cfg: _SolveConfig):
    if cfg.loss != "l2":
        # A robust loss's square-rooted residual is nearly flat far beyond delta, so LM
        # started where a new sun is still off by tens of sigma creeps and stops short
        # (measured: a sun 30 % dim, 4 deg off); start it from the least-squares solve,
        # as fit.fit_map and IRLS do.
        state, _ = _refine(state, prob, cfg._replace(loss="l2"))
    chart = _chart_for(state, prob)
    (sh, mu, kappa, amp), st = _solve_jit(chart, prob.design, cfg)
    n, k = state.sh.shape[0], state.mu.shape[0]
    g = lambda a: np.asarray(a, np.float64)  # noqa: E731
    new = _State(g(sh)[:n], g(mu)[:k], g(kappa)[:k], g(amp)[:k], state.anchor, state.reach)
    return new, st


@jax.jit
def _linear_fit(design: _Design, sh_mask, fixed, columns):
    """Weighted linear least squares of (masked SH, one new lobe per channel) for each of
    ``G`` candidate lobe columns ``columns`` (G, P, 3), with ``fixed`` (P, 3) known model
    parts subtracted. Censored rows are used as equalities (a start value only).
    Returns chi^2 (G,), SH (G, N, 3) and lobe amplitudes (G, 3)."""
    w = 1.0 / design.sigma  # (P, 3)
    target = (design.value - fixed) * w
    basis = design.basis * sh_mask[None, :, None]

    def one(b, col, wc, tc):
        a = jnp.concatenate([b, col[:, None]], axis=1) * wc[:, None]
        norms = jnp.sqrt(jnp.sum(a * a, axis=0))
        ok = norms > 0
        inv = jnp.where(ok, 1.0 / jnp.where(ok, norms, 1.0), 0.0)
        an = a * inv
        # Normal equations of the column-normalised system, Cholesky with a 1e-6 ridge
        # (zero columns, masked or unseen, get a unit diagonal and a zero coefficient).
        gram = an.T @ an + jnp.diag(jnp.where(ok, 1e-6, 1.0))
        sol = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(gram, lower=True), an.T @ tc)
        coef = sol * inv
        r = a @ coef - tc
        return coef, jnp.sum(r * r)

    per_channel = jax.vmap(one, in_axes=(2, 1, 1, 1))  # over the 3 channels
    coef, chi2 = jax.vmap(lambda col: per_channel(basis, col, w, target))(columns)  # (G, 3, N+1), (G, 3)
    return jnp.sum(chi2, axis=1), jnp.moveaxis(coef[:, :, :-1], 1, 2), coef[:, :, -1]


@jax.jit
def _lobe_columns(design: _Design, mu, kappas):
    """``R_pc M_p`` of a unit lobe at ``mu`` for each candidate ``kappa``: (G, P, 3)."""
    mus = jnp.broadcast_to(mu, kappas.shape + (3,))
    g = _pixel_lobes(design.footprints, mus, kappas)  # (P, G)
    return jnp.einsum("pc,pg->gpc", design.footprints.refl, g)


def _current_model(state: _State, prob: _Problem, with_sh: bool = True) -> Float[Array, "P 3"]:
    sh, _, mu, kappa, amp, _ = _padded(state, prob)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    sh = f32(sh) if with_sh else jnp.zeros((prob.n_max, 3), jnp.float32)
    return _model_jit(sh, f32(mu), f32(kappa), f32(amp), prob.design)


def _peak_pixel(design: _Design, model) -> tuple[np.ndarray, float]:
    """Mean direction of the pixel with the largest radiance excess ``sum_c (y - m)_c / sum_c R_c``
    and that pixel's angular radius (largest angle from it to one of its samples)."""
    excess = np.asarray(jnp.sum(design.value - model, axis=1) / jnp.sum(jnp.mean(design.refl, axis=1), axis=1))
    p = int(np.argmax(excess))
    d = np.asarray(design.dirs[p], np.float64)
    v = d.sum(axis=0)
    v = v / max(np.linalg.norm(v), 1e-30)
    radius = float(np.max(np.arccos(np.clip(d @ v, -1.0, 1.0))))
    return v, max(radius, 1e-4)


@jax.jit
def _matched_filter(design: _Design, model, candidates, kappas, window):
    """Gain in chi^2 of adding one lobe (direction ``candidates`` (D, 3) x sharpness
    ``kappas`` (G,)) with the rest of the model held, over the pixels of ``window`` (P,):
    per channel ``max(<g, r>, 0)^2 / <g, g>`` in the noise-weighted inner product,
    ``r = y - m`` (one-sided on censored rows). Returns gains (D, G) and the amplitudes
    ``max(<g, r>, 0) / <g, g>`` (D, G, 3)."""
    r = design.value - model
    r = jnp.where(design.censored, jnp.maximum(r, 0.0), r)
    w = window[:, None] / jnp.square(design.sigma)

    def one_direction(mu):
        col = _lobe_columns(design, mu, kappas)
        num = jnp.maximum(jnp.einsum("gpc,pc->gc", col, w * r), 0.0)
        den = jnp.einsum("gpc,pc->gc", col * col, w)
        ok = den > 0
        inv = jnp.where(ok, 1.0 / jnp.where(ok, den, 1.0), 0.0)
        return jnp.sum(num * num * inv, axis=-1), num * inv

    return jax.lax.map(one_direction, candidates)


def _tangent_grid(centre: np.ndarray, spacing: float, half: int) -> np.ndarray:
    """(2 half + 1)^2 unit directions on a square grid of ``spacing`` radians in the tangent plane of ``centre``."""
    t1, t2 = (np.asarray(v, np.float64) for v in frame(jnp.asarray(centre, jnp.float32)))
    o = spacing * np.arange(-half, half + 1)
    a, b = np.meshgrid(o, o, indexing="ij")
    v = centre + a.reshape(-1, 1) * t1 + b.reshape(-1, 1) * t2
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _new_light_start(prob: _Problem, model, centre: np.ndarray, radius: float, kappas: np.ndarray):
    """Direction, sharpness and amplitude of the next light, found around the peak-residual
    pixel (``centre``, angular ``radius``) by the matched filter over the pixels within
    10 pixel radii (a light explains its own neighbourhood: misfit of the SH elsewhere on
    the sphere, e.g. at a sharp horizon, must not pull it away or make it broad), on two
    tangent grids (half the pixel radius over +-2 radii, then an eighth). A lobe sharper
    than a pixel can sit anywhere in it at the same chi^2, so each stage takes the
    centroid of the candidates within 1 (chi^2 units: indistinguishable) of the best."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    near = np.asarray(prob.design.footprints.centre, np.float64) @ centre >= math.cos(min(3.0 * radius, math.pi))
    window = f32(near.astype(np.float64))
    spacing = radius / 2.0
    for _ in range(2):
        cand = _tangent_grid(centre, spacing, 4)
        gain, amp = (np.asarray(v, np.float64) for v in _matched_filter(prob.design, model, f32(cand), f32(kappas), window))
        best = np.where(np.isfinite(gain), gain, -np.inf).max(axis=1)
        ties = best >= best.max() - 1.0
        v = cand[ties].sum(axis=0)
        centre = v / np.linalg.norm(v) if np.linalg.norm(v) > 0 else cand[int(np.argmax(best))]
        spacing /= 4.0
    gain, amp = (np.asarray(v, np.float64)[0] for v in _matched_filter(prob.design, model, f32(centre[None]), f32(kappas), window))
    g = int(np.argmax(np.where(np.isfinite(gain), gain, -np.inf)))
    return centre, float(kappas[g]), amp[g]


def _start_sh(prob: _Problem, order: int) -> _State:
    """SH-only linear least-squares start of order ``order``."""
    n = num_coeffs(order)
    mask = jnp.asarray(np.arange(prob.n_max) < n, jnp.float32)
    zeros = jnp.zeros_like(prob.design.value)
    _, sh, _ = _linear_fit(prob.design, mask, zeros, zeros[None])
    e = np.zeros((0, 3))
    return _State(np.asarray(sh[0], np.float64)[:n], e, np.zeros(0), e.copy(), e.copy(), np.zeros(0))


def _add_light(state: _State, prob: _Problem, num_kappa: int = 25, rounds: int = 2) -> _State:
    """Greedy step: a new lobe at the peak residual (:func:`_new_light_start`: direction and
    sharpness from a log grid of ``num_kappa`` values, with the SH held), then the SH and
    its amplitude from the joint linear least-squares fit with the existing lights held.
    A bright sun rings through the SH fit that did not know about it, which biases the
    first matched filter; so the filter is run again (``rounds`` in all) on the residual of
    the refitted SH, the new lobe's own contribution added back."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    model = _current_model(state, prob)
    centre, radius = _peak_pixel(prob.design, model)
    kappas = np.geomspace(*prob.kappa_range, num_kappa)
    lights_only = _current_model(state, prob, with_sh=False)
    _, sh_mask, _, _, _, _ = _padded(state, prob)
    sh = np.asarray(state.sh, np.float64)
    n = state.sh.shape[0]
    for _ in range(rounds):
        mu0, kappa0, amp0 = _new_light_start(prob, model, centre, radius, kappas)
        cols = _lobe_columns(prob.design, f32(mu0), f32([kappa0]))
        _, sh_new, a = _linear_fit(prob.design, f32(sh_mask), lights_only, cols)
        a_lin = np.asarray(a[0], np.float64)
        a_new = np.where(np.isfinite(a_lin) & (a_lin > 0), a_lin, amp0)
        sh = np.asarray(sh_new[0], np.float64)[:n]
        # residual model for the next round: refitted SH + old lights, without the new lobe
        model = _current_model(state._replace(sh=sh), prob)
        centre = mu0
    floor = 1e-3 * max(float(np.max(a_new)), 1e-6 * prob.scale)
    # The light may move a few pixels (or its own width, if broader) from where it was found.
    reach = min(0.5, max(3.0 * radius, 2.0 / math.sqrt(kappa0)))
    return _State(sh, np.concatenate([state.mu, mu0[None]]),
                  np.concatenate([state.kappa, [kappa0]]), np.concatenate([state.amp, np.maximum(a_new, floor)[None]]),
                  np.concatenate([state.anchor, mu0[None]]), np.concatenate([state.reach, [reach]]))


class ParametricFit(NamedTuple):
    """One fitted candidate: the map, its misfit and its cost.

    ``chi2``: sum of squared whitened residuals over active entries (censored entries only
    where violated); ``num_data``: number of scalar data (pixels x 3); ``num_params``:
    free scalars (:func:`_num_parameters`); ``steps``: solver steps; ``time_s``: wall time
    of this candidate (its start and refit); ``pixel_deg``: per light, the angular size
    ``sqrt(Omega)`` of the pixel that sees it. A light narrower than its pixel
    (``width_deg`` of :func:`describe` below ``pixel_deg``) has a well-determined power but
    its sharpness and sub-pixel position are only loosely constrained by the data."""

    env: ParametricEnv
    order: int
    num_lights: int
    chi2: float
    num_data: int
    num_params: int
    steps: int
    converged: bool
    finite: bool
    time_s: float
    pixel_deg: tuple = ()


def _as_env(state: _State) -> ParametricEnv:
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return ParametricEnv(f(state.sh), f(state.mu.reshape(-1, 3)), f(state.kappa), f(state.amp.reshape(-1, 3)))


def _pixel_sizes_deg(prob: _Problem, dirs: np.ndarray) -> tuple:
    """Angular size (degrees) of the pixel whose footprint centre is nearest each direction."""
    fp = prob.design.footprints
    g = np.asarray(fp.gram, np.float64)
    size = np.degrees(np.sqrt(np.sqrt(np.maximum(g[:, 0] * g[:, 2] - g[:, 1] ** 2, 0.0))))
    nearest = np.argmax(np.asarray(dirs, np.float64).reshape(-1, 3) @ np.asarray(fp.centre, np.float64).T, axis=1)
    return tuple(float(size[i]) for i in nearest)


def _chain(prob: _Problem, order: int, num_lights: int, cfg: _SolveConfig) -> list[ParametricFit]:
    """Fits of order ``order`` with 0, 1, ..., ``num_lights`` lights, each light added greedily."""
    fits = []
    t0 = time.perf_counter()
    state = _start_sh(prob, order)
    for k in range(num_lights + 1):
        if k:
            t0 = time.perf_counter()
            state = _add_light(state, prob)
        state, st = _refine(state, prob, cfg)
        fits.append(ParametricFit(
            env=_as_env(state), order=order, num_lights=k, chi2=float(st.chi2), num_data=int(prob.design.value.size),
            num_params=_num_parameters(order, k), steps=int(st.steps), converged=bool(st.ok), finite=bool(st.finite),
            time_s=time.perf_counter() - t0, pixel_deg=_pixel_sizes_deg(prob, state.mu),
        ))
    return fits


def _check_fit(fit: ParametricFit) -> None:
    if not fit.finite or not math.isfinite(fit.chi2):
        raise ConvergenceError(
            f"the parametric fit (order {fit.order}, {fit.num_lights} lights) did not converge: "
            f"non-finite values after {fit.steps} steps"
        )


def fit_parametric(
    data: ProbeData,
    order: int,
    num_lights: int = 0,
    *,
    loss: str = "l2",
    delta: float = 3.0,
    solver: str = "lm",
    max_steps: int = 60,
    kappa_range: tuple[float, float] = (2.0, 1e6),
    raise_on_failure: bool = True,
) -> ParametricFit:
    """Fit SH of order ``order`` plus ``num_lights`` spherical-Gaussian lights to ``data``.

    Lights are added greedily (module doc), each addition followed by a joint
    Levenberg-Marquardt (``solver="lm"``) or Gauss-Newton (``"gn"``) refit of every
    unknown. ``loss``: ``"l2"``, ``"huber"`` or ``"cauchy"`` at scale ``delta`` (in units of
    sigma, :func:`~.problem.robust_residual`); censored entries are lower bounds. ``kappa_range``
    bounds the sharpness. Raises :class:`~envmap_jax.errors.ConvergenceError` when the
    result is not finite (unless ``raise_on_failure`` is False).

    Robust losses refit from the least-squares solution; the lights themselves are found on
    least-squares residuals (a robust weight would discount an unmodelled sun as an
    outlier), so a gross outlier right beside a sub-pixel sun can still misplace it
    (measured: 5 % of pixels + 5x the median, one next to the sun: the SH stays right, max
    coefficient error 0.010 against 0.76 for l2, but the sun ends 3-4 deg off, 30 % dim).
    Compiles once per (data shape, order, light count, solver, loss).
    """
    cfg = _SolveConfig(solver=solver, loss=loss, delta=float(delta), max_steps=int(max_steps))
    _make_solver(cfg)  # unknown solver -> ValueError before any work
    robust_residual(jnp.zeros(()), loss, float(delta))  # unknown loss -> ValueError
    prob = _prepare(data, order, num_lights, kappa_range)
    fit = _chain(prob, int(order), int(num_lights), cfg)[-1]
    if raise_on_failure:
        _check_fit(fit)
    return fit


# --------------------------------------------------------------------------------------
# Model selection


class ParametricSelection(NamedTuple):
    """Result of :func:`select_parametric`: the chosen ``model`` (:class:`ParametricFit`),
    ``table`` (one dict per candidate: order, lights, params, chi2, chi2_per_datum,
    criterion, time_s, steps, converged), the ``criterion`` name, the ``overdispersion``
    factor used, and ``compile_s``: how much longer the first order's candidates took than
    the median of the others with the same light count (compilation, mostly; None with one
    order). The times in the table are wall times, the first order's including it."""

    model: ParametricFit
    table: list
    criterion: str
    overdispersion: float
    compile_s: float | None

    def report(self) -> dict:
        """JSON-serialisable: the choice, the rule and the whole table."""
        return {"chosen": {"order": self.model.order, "num_lights": self.model.num_lights, **describe(self.model.env),
                           "light_pixel_deg": list(self.model.pixel_deg)},
                "criterion": self.criterion, "overdispersion": self.overdispersion, "candidates": self.table,
                "compile_s": self.compile_s}


def _criterion(chi2: float, k: int, n: int, c_hat: float, kind: str) -> float:
    if kind == "bic":
        return chi2 / c_hat + k * math.log(n)
    if kind == "aic":
        return chi2 / c_hat + 2.0 * k
    raise ValueError(f"unknown criterion {kind!r}; use 'bic' or 'aic'")


def select_parametric(
    data: ProbeData,
    orders=tuple(range(9)),
    max_lights: int = 4,
    criterion: str = "bic",
    *,
    overdispersion: float | str = "auto",
    loss: str = "l2",
    delta: float = 3.0,
    solver: str = "lm",
    max_steps: int = 60,
    kappa_range: tuple[float, float] = (2.0, 1e6),
) -> ParametricSelection:
    """Choose the SH order and the light count from the data; fit every candidate.

    Every ``order`` in ``orders`` is fitted with 0 .. ``max_lights`` greedily added lights
    (one chain per order, one compiled solve for all). The choice minimises

        BIC = chi^2 / c + k ln N      (criterion="bic", default)
        AIC = chi^2 / c + 2 k         (criterion="aic")

    with ``chi^2`` whitened by the noise sigma (so ``chi^2 = -2 log likelihood + const``
    for Gaussian noise), ``k`` the free scalars (3 per coefficient, 6 per light), ``N``
    the number of scalar data.

    Why BIC: with the noise known, it is the large-sample log marginal likelihood of each
    candidate, so it is *consistent* (it finds the true order and light count as the data
    grow), where AIC keeps a fixed chance of adding spurious coefficients; a ball photo
    has 10^3 - 10^5 pixels, so the ``ln N`` penalty (7 - 12 per scalar) is what keeps
    noise out of an order-8 expansion, and a sun (chi^2 drops of 10^3 and more) still
    passes it easily. It needs one fit per candidate, unlike K-fold cross-validation
    (K fits, and held-out folds of a mirror ball are whole regions of the sphere, which
    extrapolating SH cannot predict). Its caveat, a true map outside the family (real
    suns are not Gaussians, horizons are not band-limited), makes ``chi^2 >> N`` for every
    candidate, and then every extra coefficient "helps". ``overdispersion="auto"`` applies
    the quasi-likelihood correction (Burnham & Anderson, 2002, sec. 2.5):
    ``c = max(1, chi^2 / (N - k))`` of the best-fitting candidate (normally the largest),
    i.e. the noise is rescaled so the most flexible model fits to chi^2 ~ N; give
    ``overdispersion=1.0`` to trust sigma.
    """
    orders = sorted({int(o) for o in orders})
    if not orders or orders[0] < 0:
        raise ValueError(f"orders must be a non-empty list of SH orders >= 0; got {orders}")
    _criterion(1.0, 1, 2, 1.0, criterion)  # unknown criterion -> ValueError before any work
    cfg = _SolveConfig(solver=solver, loss=loss, delta=float(delta), max_steps=int(max_steps))
    _make_solver(cfg)
    robust_residual(jnp.zeros(()), loss, float(delta))
    prob = _prepare(data, orders[-1], max_lights, kappa_range)
    chains = [_chain(prob, order, int(max_lights), cfg) for order in orders]
    fits = [f for chain in chains for f in chain]
    compile_s = None
    if len(chains) > 1:
        compile_s = sum(max(0.0, first.time_s - float(np.median([c[k].time_s for c in chains[1:]])))
                        for k, first in enumerate(chains[0]))
    usable = [f for f in fits if f.finite and math.isfinite(f.chi2)]
    if not usable:
        raise ConvergenceError("no parametric candidate converged to finite values")
    n = int(prob.design.value.size)
    if overdispersion == "auto":
        # The smallest chi^2 per degree of freedom (normally the largest candidate's; a
        # candidate stuck in a poor local minimum must not inflate it).
        c_hat = max(1.0, min(f.chi2 / max(n - f.num_params, 1) for f in usable))
    else:
        c_hat = float(overdispersion)
        if not c_hat > 0:
            raise ValueError(f"overdispersion must be 'auto' or > 0; got {overdispersion}")
    table = []
    best = None
    for f in fits:
        crit = _criterion(f.chi2, f.num_params, n, c_hat, criterion) if f.finite else math.inf
        table.append({"order": f.order, "lights": f.num_lights, "params": f.num_params, "chi2": f.chi2,
                      "chi2_per_datum": f.chi2 / n, "criterion": crit, "time_s": f.time_s, "steps": f.steps,
                      "converged": f.converged})
        if best is None or crit < best[0]:
            best = (crit, f)
    return ParametricSelection(best[1], table, criterion, c_hat, compile_s)
