"""Real spherical harmonics of any order: evaluation, projection, reconstruction, rotation
and ringing windows.

Basis (the one of Ramamoorthi & Hanrahan 2001, three.js and Sloan's "Stupid SH tricks"
*without* the Condon-Shortley phase), written on the world direction ``w = (x, y, z)``
with ``z`` as the polar axis (``z = cos theta``, ``x + i y = sin theta e^{i phi}``):

    Y_l^0     = N_l^0 P_l^0(z)
    Y_l^{+m}  = sqrt(2) N_l^m P_l^m(z) cos(m phi)        (m > 0)
    Y_l^{-m}  = sqrt(2) N_l^m P_l^m(z) sin(m phi)
    N_l^m     = sqrt((2l + 1) / (4 pi) (l - m)! / (l + m)!),   P_l^m >= 0 near z = 1,

orthonormal on the sphere, stored at flat index ``l*l + l + m`` (so order ``L`` has
``(L+1)^2`` coefficients). For example ``Y_1^{-1} = 0.488603 y``, ``Y_1^0 = 0.488603 z``,
``Y_1^1 = 0.488603 x``, ``Y_2^{-2} = 1.092548 xy`` ... ``Y_2^2 = 0.546274 (x^2 - y^2)``.

Evaluation never forms angles: ``P_l^m(z) / sin^m(theta)`` is a polynomial in ``z``
computed with the stable three-term recurrence of the *normalised* functions
(``Q_l^m = a_lm (z Q_{l-1}^m - b_lm Q_{l-2}^m)``), and ``sin^m(theta) (cos m phi, sin m phi)
= Re/Im (x + i y)^m`` by complex multiplication. So every function is a polynomial in
``(x, y, z)``: finite with finite gradients everywhere, poles included.

Sums over texels (projections) are blocked and finished with a pairwise tree, so float32
projections of maps with 3e5 suns keep ~1e-7 relative accuracy.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps.sphere import safe_normalize
from .quadrature import blocked_weighted_sum, env_texels, map_layout, texel_geometry, tree_sum

# Older private names, kept for callers outside this package.
_layout = map_layout
_texel_geometry_np = texel_geometry

__all__ = [
    "num_coeffs",
    "sh_index",
    "sh_order_of",
    "sh_eval",
    "sh_project",
    "sh_project_samples",
    "sh_reconstruct",
    "sh_rotation_matrix",
    "sh_rotate",
    "sh_window",
    "sh_band_window",
    "apply_sh_window",
    "env_texels",
    "clamped_cosine_sh",
    "clamped_cosine_kernel",
    "zonal_kernel_coeffs",
]


def num_coeffs(order: int) -> int:
    """Number of coefficients of an order-``order`` expansion, ``(order + 1)^2``."""
    return (int(order) + 1) ** 2


def sh_index(l: int, m: int) -> int:
    """Flat index ``l*l + l + m`` of ``Y_l^m``."""
    return l * l + l + m


def sh_order_of(n_coeffs: int) -> int:
    """Order ``L`` with ``(L + 1)^2 == n_coeffs``; raises ``ValueError`` otherwise."""
    order = int(round(np.sqrt(n_coeffs))) - 1
    if (order + 1) ** 2 != n_coeffs or order < 0:
        raise ValueError(f"{n_coeffs} is not a square number of SH coefficients")
    return order


def band_of_index(order: int) -> np.ndarray:
    """Band ``l`` of every flat index, ((order+1)^2,) int."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order + 1)])


def _sh_basis(order: int, x, y, z, xp):
    """List of the ``(order+1)^2`` basis functions at unit (x, y, z) (numpy or jax via ``xp``)."""
    n = num_coeffs(order)
    out = [None] * n
    # Sectoral terms Re/Im (x + i y)^m, m = 0..L.
    cm, sm = [xp.ones_like(z)], [xp.zeros_like(z)]
    for m in range(1, order + 1):
        cm.append(cm[-1] * x - sm[-1] * y)
        sm.append(sm[-1] * x + cm[-2] * y)
    q_mm = 1.0 / np.sqrt(4.0 * np.pi)  # Q_0^0
    for m in range(order + 1):
        if m > 0:
            q_mm = q_mm * np.sqrt((2.0 * m + 1.0) / (2.0 * m))
        scale = 1.0 if m == 0 else np.sqrt(2.0)
        q_prev2 = None
        q_prev = q_mm * xp.ones_like(z)
        for l in range(m, order + 1):
            if l == m:
                q = q_prev
            elif l == m + 1:
                q = np.sqrt(2.0 * m + 3.0) * z * q_prev
                q_prev2, q_prev = q_prev, q
            else:
                a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
                b = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
                q = a * (z * q_prev - b * q_prev2)
                q_prev2, q_prev = q_prev, q
            if m == 0:
                out[sh_index(l, 0)] = q
            else:
                out[sh_index(l, m)] = scale * q * cm[m]
                out[sh_index(l, -m)] = scale * q * sm[m]
    return out


def sh_eval(order: int, dirs: Float[Array, "... 3"]) -> Float[Array, "... K"]:
    """Real orthonormal SH ``Y_l^m(w)`` for ``l <= order``: (..., (order+1)^2).

    ``dirs`` need not be unit length (they are normalised; zero -> +Z). Any order; the
    recurrence is the stable normalised one (module doc). Differentiable everywhere.
    """
    d = safe_normalize(jnp.asarray(dirs))
    basis = _sh_basis(int(order), d[..., 0], d[..., 1], d[..., 2], jnp)
    return jnp.stack(basis, axis=-1)


def sh_eval64(order: int, dirs: np.ndarray) -> np.ndarray:
    """float64 numpy version of :func:`sh_eval` for unit ``dirs`` (..., 3) -> (..., (order+1)^2)."""
    d = np.asarray(dirs, np.float64)
    return np.stack(_sh_basis(int(order), d[..., 0], d[..., 1], d[..., 2], np), axis=-1)


# --------------------------------------------------------------------------------------
# Projection and reconstruction


@functools.lru_cache(maxsize=32)
def _projection_weights_np(kind: str, shape: tuple[int, ...], order: int) -> np.ndarray:
    """(T, K) float64 ``Y_k(w_t) * Omega_t`` for a layout (cached; the map is not involved)."""
    dirs, omega = _texel_geometry_np(kind, shape)
    return sh_eval64(order, dirs) * omega[:, None]


def sh_project(env, order: int) -> Float[Array, "K C"]:
    """SH coefficients ``L_lm = sum_t L_t Y_lm(w_t) Omega_t`` of a ``CubeMap`` or ``LatLong``.

    ``Omega_t`` are the exact texel solid angles and ``w_t`` the texel centres, i.e. the
    map is read as piecewise constant over texels and the basis is sampled at texel
    centres. Returns ((order+1)^2, C) in the map's dtype; linear (hence differentiable)
    in the map. Sums are blocked + pairwise (module doc).
    """
    kind, shape, values = _layout(env)
    w = jnp.asarray(_projection_weights_np(kind, shape, int(order)), values.dtype)
    return blocked_weighted_sum(w, values)


def sh_project_samples(
    order: int, dirs: Float[Array, "N 3"], values: Float[Array, "N C"], weights: Float[Array, "N"]
) -> Float[Array, "K C"]:
    """Projection of scattered samples: ``sum_i values_i Y(dirs_i) weights_i`` (quadrature)."""
    basis = sh_eval(order, dirs) * weights[:, None]
    return blocked_weighted_sum(basis, values)


def sh_reconstruct(coeffs: Float[Array, "K C"], dirs: Float[Array, "... 3"]) -> Float[Array, "... C"]:
    """``f(w) = sum_k coeffs_k Y_k(w)`` at ``dirs`` (order inferred from ``coeffs.shape[0]``)."""
    order = sh_order_of(coeffs.shape[0])
    return jnp.einsum("...k,kc->...c", sh_eval(order, dirs).astype(coeffs.dtype), coeffs)


# --------------------------------------------------------------------------------------
# Rotation


@functools.lru_cache(maxsize=16)
def _exact_quadrature_np(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre (in z) x uniform (in phi) rule exact for polynomials of degree 2*order."""
    nz = order + 1
    nphi = 2 * order + 1
    zs, wz = np.polynomial.legendre.leggauss(nz)
    phi = 2.0 * np.pi * np.arange(nphi) / nphi
    zz, pp = np.meshgrid(zs, phi, indexing="ij")
    r = np.sqrt(np.maximum(0.0, 1.0 - zz * zz))
    dirs = np.stack([r * np.cos(pp), r * np.sin(pp), zz], axis=-1).reshape(-1, 3)
    w = (wz[:, None] * np.full(nphi, 2.0 * np.pi / nphi)[None, :]).reshape(-1)
    return dirs, w


def sh_rotation_matrix(order: int, rotation: Float[Array, "3 3"]) -> Float[Array, "K K"]:
    """Block-diagonal matrix ``D`` with ``Y(R w) = D Y(w)`` for every ``w`` (bands don't mix).

    ``D_{ij} = int Y_i(R w) Y_j(w) dw``, computed with a quadrature rule that is exact for
    the degree-2L polynomials involved (Gauss-Legendre x uniform longitude), so ``D`` is
    exact to rounding for any order and differentiable in ``R``.
    """
    order = int(order)
    dirs_np, w_np = _exact_quadrature_np(order)
    rotation = jnp.asarray(rotation)
    dirs = jnp.asarray(dirs_np, rotation.dtype)
    y = sh_eval(order, dirs)
    y_rot = sh_eval(order, jnp.einsum("ij,nj->ni", rotation, dirs))
    d = jnp.einsum("ni,nj,n->ij", y_rot, y, jnp.asarray(w_np, rotation.dtype))
    band = band_of_index(order)
    return jnp.where(jnp.asarray(band[:, None] == band[None, :]), d, 0.0)


def sh_rotate(coeffs: Float[Array, "K C"], rotation: Float[Array, "3 3"]) -> Float[Array, "K C"]:
    """Coefficients of the map rotated by ``R``: ``L'(w) = L(R^T w)``.

    Equivalently ``sh_reconstruct(sh_rotate(c, R), R @ w) == sh_reconstruct(c, w)``: what
    was seen along ``w`` is seen along ``R w`` afterwards (the convention of
    ``maps.sphere.rotate``).  ``c' = D(R) c`` with ``D`` from :func:`sh_rotation_matrix`.
    """
    order = sh_order_of(coeffs.shape[0])
    d = sh_rotation_matrix(order, jnp.asarray(rotation, coeffs.dtype))
    return d @ coeffs


# --------------------------------------------------------------------------------------
# Windows


@functools.lru_cache(maxsize=64)
def _nonneg_heat_parameter(order: int) -> float:
    """Smallest ``t`` with ``sum_l (2l+1) A_l e^{-t l(l+1)} P_l(x) >= 0`` on [-1, 1] (float64)."""
    a = np.asarray([clamped_cosine_sh(l) for l in range(order + 1)])
    xs = np.cos(np.linspace(0.0, np.pi, 4001))
    pl = np.stack([np.polynomial.legendre.Legendre.basis(l)(xs) for l in range(order + 1)], axis=1)
    lw = np.arange(order + 1) * (np.arange(order + 1) + 1.0)
    peak = np.sum((2 * np.arange(order + 1) + 1) * a) / (4 * np.pi)

    def min_kernel(t):
        k = pl @ ((2 * np.arange(order + 1) + 1) * a * np.exp(-t * lw)) / (4 * np.pi)
        return k.min() / peak

    if min_kernel(0.0) >= 0.0:
        return 0.0
    lo, hi = 0.0, 1.0
    while min_kernel(hi) < 0.0:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if min_kernel(mid) < 0.0 else (lo, mid)
    return hi * (1.0 + 1e-6)


def sh_band_window(order: int, kind: str = "hann", width: float | None = None) -> np.ndarray:
    """Per-band multipliers ``w_l``, l = 0..order (float64 numpy); see :func:`sh_window`."""
    order = int(order)
    l = np.arange(order + 1, dtype=np.float64)
    w = float(order + 1) if width is None else float(width)
    if kind in ("none", None):
        return np.ones(order + 1)
    if kind == "hann":
        return np.where(l < w, 0.5 * (1.0 + np.cos(np.pi * l / w)), 0.0)
    if kind == "lanczos":
        return np.where(l < w, np.sinc(l / w), 0.0)
    if kind == "gauss":
        sigma = w
        return np.exp(-0.5 * (l * (l + 1.0)) / (sigma * sigma))
    if kind == "nonneg":
        t = _nonneg_heat_parameter(order)
        return np.exp(-t * l * (l + 1.0))
    raise ValueError(f"unknown SH window {kind!r}; use none, hann, lanczos, gauss or nonneg")


def sh_window(order: int, kind: str = "hann", width: float | None = None) -> np.ndarray:
    """Ringing window as per-coefficient multipliers, ((order+1)^2,) float64 numpy.

    ``w_l`` (repeated over the 2l+1 coefficients of band l):
      - ``"hann"``: ``(1 + cos(pi l / W)) / 2`` with ``W = width or order + 1`` (Sloan 2008);
      - ``"lanczos"``: ``sinc(l / W) = sin(pi l / W) / (pi l / W)``;
      - ``"gauss"``: ``exp(-l (l+1) / (2 width^2))``;
      - ``"nonneg"``: the heat-kernel window ``exp(-t l (l+1))`` with the smallest ``t``
        for which the windowed order-``order`` clamped-cosine kernel
        ``sum_l (2l+1)/(4 pi) A_l w_l P_l(x)`` is >= 0 for all x. Irradiance computed with
        it from a non-negative map is then non-negative for every normal (the SH
        irradiance is a positive combination of kernel values); at order 2 it removes the
        -3.96 % lobe of the plain expansion;
      - ``"none"``: all ones.
    Multiply coefficients by ``window[:, None]`` (or use :func:`apply_sh_window`).
    """
    bands = sh_band_window(order, kind, width)
    return bands[band_of_index(int(order))]


def apply_sh_window(coeffs: Float[Array, "K C"], kind: str = "hann", width: float | None = None):
    """``coeffs * window[:, None]`` for the window of :func:`sh_window`."""
    order = sh_order_of(coeffs.shape[0])
    return coeffs * jnp.asarray(sh_window(order, kind, width), coeffs.dtype)[:, None]


# --------------------------------------------------------------------------------------
# Zonal kernels (Funk-Hecke): a kernel k(n . w) acts on band l as the factor
# A_l = 2 pi int_{-1}^{1} k(x) P_l(x) dx.


@functools.lru_cache(maxsize=256)
def clamped_cosine_sh(l: int) -> float:
    """``A_l = 2 pi int_0^1 x P_l(x) dx``: the Funk-Hecke factor of ``max(0, cos)``.

    ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_l = 0`` for odd ``l > 1`` and for even ``l``
    ``A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * l! / (2^l ((l/2)!)^2)`` (Ramamoorthi &
    Hanrahan 2001), computed through log-gamma so large ``l`` stay finite.
    """
    l = int(l)
    if l == 0:
        return math.pi
    if l == 1:
        return 2.0 * math.pi / 3.0
    if l % 2:
        return 0.0
    h = l // 2
    ratio = math.exp(math.lgamma(l + 1) - l * math.log(2.0) - 2.0 * math.lgamma(h + 1))
    sign = -1.0 if (h % 2 == 0) else 1.0  # (-1)^(h - 1)
    return 2.0 * math.pi * sign * ratio / ((l + 2.0) * (l - 1.0))


def zonal_kernel_coeffs(order: int) -> np.ndarray:
    """Per-coefficient clamped-cosine factors ``A_l`` (repeated over m), ((order+1)^2,) float64."""
    return np.asarray([clamped_cosine_sh(int(l)) for l in band_of_index(order)])


def clamped_cosine_kernel(order: int, x, window: str | None = None) -> np.ndarray:
    """Order-``order`` SH approximation of ``max(0, x)``: ``sum_l (2l+1)/(4 pi) A_l w_l P_l(x)``.

    This is the SH irradiance of a unit directional light at angle ``acos(x)`` from the
    normal (float64 numpy).
    """
    x = np.asarray(x, np.float64)
    w = sh_band_window(order, window or "none")
    coef = [(2 * l + 1) / (4 * np.pi) * clamped_cosine_sh(l) * w[l] for l in range(order + 1)]
    return np.polynomial.legendre.legval(x, coef)
