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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps.sphere import fibonacci_sphere, safe_normalize
from .quadrature import blocked_weighted_sum, env_texels, map_layout, texel_geometry

# Older private names, kept for callers outside this package.
_layout = map_layout
_texel_geometry_np = texel_geometry

__all__ = [
    "num_coeffs",
    "sh_index",
    "sh_order_of",
    "sh_eval",
    "sh_project",
    "project_latlong",
    "UNROLLED_MAX_ORDER",
    "project_latlong64",
    "latlong_projection",
    "LatLongProjection",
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
    if int(order) > UNROLLED_MAX_ORDER:
        return _sh_basis_scan(int(order), d[..., 0], d[..., 1], d[..., 2])
    basis = _sh_basis(int(order), d[..., 0], d[..., 1], d[..., 2], jnp)
    return jnp.stack(basis, axis=-1)


UNROLLED_MAX_ORDER = 8
"""Up to this order :func:`sh_eval` writes the recurrence out term by term; above it, one
loop over the bands (written out, the ~(L+1)^2 operations of a high order take XLA far
longer to compile as one program than to run)."""


@functools.lru_cache(maxsize=16)
def _band_recurrence(order: int):
    """Per band ``l`` and order ``m`` (arrays (L+1, L+1)) the coefficients of
    ``Q_l^m = A (z Q_{l-1}^m - B Q_{l-2}^m) + C``: the three-term recurrence for ``m < l - 1``,
    ``Q_{m+1}^m = sqrt(2m + 3) z Q_m^m``, the seed ``Q_m^m = C`` and 0 for ``m > l``."""
    n = order + 1
    a, b, c = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    q_mm = 1.0 / np.sqrt(4.0 * np.pi)
    for m in range(n):
        if m > 0:
            q_mm *= np.sqrt((2.0 * m + 1.0) / (2.0 * m))
        c[m, m] = q_mm
        if m + 1 < n:
            a[m + 1, m] = np.sqrt(2.0 * m + 3.0)
        for l in range(m + 2, n):
            a[l, m] = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b[l, m] = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
    # out[l, L + m] is Y_l^m: its flat index l^2 + l + m
    flat = np.array([l * (2 * order + 1) + order + m for l in range(n) for m in range(-l, l + 1)])
    return a, b, c, flat


def _sectoral(x, y, z, n: int):
    """Re and Im of ``(x + i y)^m`` for m = 0..n-1 by a scan (the products of :func:`_sh_basis`):
    two (n, ...) arrays."""
    def power(carry, _):
        cr, ci = carry
        return (cr * x - ci * y, ci * x + cr * y), (cr, ci)

    _, (cm, sm) = jax.lax.scan(power, (jnp.ones_like(z), jnp.zeros_like(z)), None, length=n)
    return cm, sm


def _sh_basis_scan(order: int, x, y, z):
    """:func:`_sh_basis` as one ``lax.scan`` over the bands, all ``m`` at once: (..., (L+1)^2)."""
    a, b, c, flat = _band_recurrence(order)
    dtype = z.dtype
    cm, sm = (jnp.moveaxis(u, 0, -1) for u in _sectoral(x, y, z, order + 1))  # (..., M)
    scale = jnp.asarray(np.where(np.arange(order + 1) > 0, np.sqrt(2.0), 1.0), dtype)
    zz = z[..., None]

    def band(carry, coef):
        q1, q2 = carry
        al, bl, cl = coef
        q = al * (zz * q1 - bl * q2) + cl
        cos_part = scale * q * cm  # m = 0..L
        sin_part = (scale * q * sm)[..., :0:-1]  # m = L..1, for -m
        return (q, q1), jnp.concatenate([sin_part, cos_part], axis=-1)  # index L + m

    zeros = jnp.zeros(z.shape + (order + 1,), dtype)
    coefs = tuple(jnp.asarray(v, dtype) for v in (a, b, c))
    _, rows = jax.lax.scan(band, (zeros, zeros), coefs)  # (L+1, ..., 2L+1)
    rows = jnp.moveaxis(rows, 0, -2).reshape(z.shape + (-1,))
    return rows[..., flat]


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
    in the map. A lat-long map with ``order <= W / 2`` is projected separably
    (:func:`project_latlong`); otherwise the sums are blocked + pairwise (module doc).
    """
    kind, shape, values = _layout(env)
    if kind == "latlong" and int(order) <= shape[1] // 2:
        return project_latlong(env.image, int(order))
    w = jnp.asarray(_projection_weights_np(kind, shape, int(order)), values.dtype)
    return blocked_weighted_sum(w, values)


# A lat-long map's texel centres lie on circles of latitude about +Y, at longitudes that
# step uniformly with the column. In a frame whose polar axis is +Y (the "native" frame
# w' = (z, x, y), a cyclic permutation, hence a rotation) every basis function factors as
# Q(y) trig(|m| phi'), so its projection is a DFT along each row followed by a sum over the
# rows: O(H W log W + H L^2) instead of O(H W L^2), and no (H W, K) constant. The native
# coefficients are turned into the standard ones band by band (rotations do not mix bands).


def _native(dirs: np.ndarray) -> np.ndarray:
    """Directions in the native frame of a lat-long map: its pole +Y becomes the basis' z."""
    return np.stack([dirs[..., 2], dirs[..., 0], dirs[..., 1]], axis=-1)


class LatLongProjection(NamedTuple):
    """Constants of the separable projection of an (H, W) lat-long map (see
    :func:`latlong_projection`); numpy, built once per layout, order and band set.

    ``shift`` (M,) complex: ``exp(-i pi m / W)``, turning the row DFT into sums against
    ``cos``/``sin(m theta_w)`` at column centres ``theta_w = 2 pi (w + 1/2) / W``.
    ``legendre`` (M, S, 2H): per ``|m|`` and slot, the row weights ``(a_h, b_h)`` with
    ``Y'_k(w_hw) Omega_h = a_h cos(|m| theta_w) + b_h sin(|m| theta_w)``.
    ``slot`` (K,): index into the flattened (M, S) result of each native coefficient.
    ``rotation`` (B, D, D), ``band_index`` (B, D): per band the matrix from native to
    standard coefficients and the positions of the band's coefficients among the K (-1:
    padding). ``coeffs`` (K,): flat standard indices returned, in order.
    """

    shift: np.ndarray
    legendre: np.ndarray
    slot: np.ndarray
    rotation: np.ndarray
    band_index: np.ndarray
    coeffs: np.ndarray


@functools.lru_cache(maxsize=32)
def latlong_projection(height: int, width: int, order: int, bands: tuple[int, ...] | None = None) -> LatLongProjection:
    """The constants of :func:`project_latlong` for an (H, W) map, up to ``order``, for the
    bands ``bands`` (all by default), checked on columns not used to fit them.

    Raises ValueError for ``order > W / 2`` (the row DFT cannot resolve ``|m| > W / 2``).
    """
    order = int(order)
    if order > width // 2:
        raise ValueError(f"a separable projection to order {order} needs a map at least {2 * order} texels wide")
    bands = tuple(range(order + 1)) if bands is None else tuple(sorted(int(b) for b in bands))
    coeffs = np.array([sh_index(l, m) for l in bands for m in range(-l, l + 1)])
    grid = texel_geometry("latlong", (height, width))[0].reshape(height, width, 3)
    omega = texel_geometry("latlong", (height, width))[1].reshape(height, width)[:, 0]
    # Three columns determine (a_h, b_h) for every |m| <= W / 2 (at |m| = W / 2 the cosine
    # vanishes on every column centre, and so does its row sum); two others check them.
    fit_cols = np.unique(np.array([0, 1, 3]) % width)
    check_cols = np.unique(np.array([2, width // 2 + 1, width - 1]) % width)
    theta = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    m_of = np.array([abs(m) for l in bands for m in range(-l, l + 1)])
    per_m = [np.flatnonzero(m_of == mu) for mu in range(order + 1)]
    slots = max(len(k) for k in per_m)
    legendre = np.zeros((order + 1, slots, 2 * height))
    slot = np.zeros(len(coeffs), np.int64)
    y_fit = sh_eval64(order, _native(grid[:, fit_cols]))[..., coeffs] * omega[:, None, None]  # (H, F, K)
    y_check = sh_eval64(order, _native(grid[:, check_cols]))[..., coeffs] * omega[:, None, None]
    for mu, ks in enumerate(per_m):
        if not len(ks):
            continue
        design = np.stack([np.cos(mu * theta), np.sin(mu * theta)], axis=-1)  # (W, 2)
        ab = np.einsum("cf,hfn->hnc", np.linalg.pinv(design[fit_cols]), y_fit[..., ks])  # (H, n, 2)
        err = np.abs(np.einsum("fc,hnc->hfn", design[check_cols], ab) - y_check[..., ks]).max()
        if err > 1e-9 * max(np.abs(y_check[..., ks]).max(), 1e-300):
            raise AssertionError(f"lat-long columns are not uniform in longitude (fit error {err:.2e})")
        legendre[mu, : len(ks), :height] = ab[..., 0].T
        legendre[mu, : len(ks), height:] = ab[..., 1].T
        slot[ks] = mu * slots + np.arange(len(ks))
    # Native from standard: Y(P w) = D Y(w) per band, so c_native = D c_standard.
    probe = fibonacci_sphere(max(64, 4 * (2 * order + 1)))
    width_b = 2 * max(bands) + 1
    rotation = np.zeros((len(bands), width_b, width_b))
    band_index = -np.ones((len(bands), width_b), np.int64)
    start = 0
    y_std_all, y_nat_all = sh_eval64(order, probe), sh_eval64(order, _native(probe))
    for i, l in enumerate(bands):
        idx = np.arange(l * l, (l + 1) * (l + 1))
        d_t = np.linalg.lstsq(y_std_all[:, idx], y_nat_all[:, idx], rcond=None)[0]
        rotation[i, : len(idx), : len(idx)] = np.linalg.inv(d_t.T)
        band_index[i, : len(idx)] = start + np.arange(len(idx))
        start += len(idx)
    return LatLongProjection(np.exp(-1j * np.pi * np.arange(order + 1) / width), legendre, slot, rotation,
                             band_index, coeffs)


def project_latlong(
    image: Float[Array, "H W C"], order: int, bands: tuple[int, ...] | None = None
) -> Float[Array, "K C"]:
    """:func:`sh_project` of an (H, W, C) lat-long image, computed separably.

    ``L_k = sum_h sum_w L_hw Y_k(w_hw) Omega_h``: a real DFT along each row gives
    ``sum_w L_hw (cos, sin)(m theta_w)`` for ``m <= order``; the row weights of
    :func:`latlong_projection` sum them over the rows into native-frame coefficients,
    which one rotation per band turns into the standard ones. Returns the coefficients
    of ``bands`` (all bands by default; flat order of ``latlong_projection(...).coeffs``),
    (K, C) in the image's dtype. Linear in the image (differentiable, vmappable); equal to
    the texel sum to float32 rounding (the DFT's error grows like ``log W``).
    """
    h, w, _ = image.shape
    pj = latlong_projection(h, w, int(order), None if bands is None else tuple(bands))
    return _separable(image, pj, jnp)


def project_latlong64(image: np.ndarray, order: int, bands: tuple[int, ...] | None = None) -> np.ndarray:
    """float64 numpy twin of :func:`project_latlong` (for choices made outside jit)."""
    image = np.asarray(image, np.float64)
    h, w, _ = image.shape
    return _separable(image, latlong_projection(h, w, int(order), None if bands is None else tuple(bands)), np)


def _separable(image, pj: LatLongProjection, xp):
    """The separable projection of :func:`project_latlong` with numpy or jax (``xp``)."""
    c = image.shape[-1]
    m = pj.legendre.shape[0]
    const = (lambda a: jnp.asarray(a, image.dtype)) if xp is jnp else (lambda a: a)
    exact = {"precision": jax.lax.Precision.HIGHEST} if xp is jnp else {}
    shift = pj.shift.astype(np.complex64) if image.dtype == np.float32 else pj.shift
    f = xp.fft.rfft(image, axis=1)[:, :m] * xp.asarray(shift)[None, :, None]
    g = xp.concatenate([f.real, -f.imag], axis=0).transpose(1, 0, 2).astype(image.dtype)  # (M, 2H, C)
    per_slot = xp.einsum("msk,mkc->msc", const(pj.legendre), g, **exact)
    native = per_slot.reshape(-1, c)[pj.slot]
    padded = xp.where((pj.band_index >= 0)[..., None], native[np.maximum(pj.band_index, 0)], 0.0)
    std = xp.einsum("bij,bjc->bic", const(pj.rotation), padded, **exact)
    # band_index counts the coefficients row by row, so its valid entries are in order.
    return std.reshape(-1, c)[np.flatnonzero(pj.band_index.reshape(-1) >= 0)]


def sh_project_samples(
    order: int, dirs: Float[Array, "N 3"], values: Float[Array, "N C"], weights: Float[Array, "N"]
) -> Float[Array, "K C"]:
    """Projection of scattered samples: ``sum_i values_i Y(dirs_i) weights_i`` (quadrature)."""
    basis = sh_eval(order, dirs) * weights[:, None]
    return blocked_weighted_sum(basis, values)


def sh_reconstruct(coeffs: Float[Array, "K C"], dirs: Float[Array, "... 3"]) -> Float[Array, "... C"]:
    """``f(w) = sum_k coeffs_k Y_k(w)`` at ``dirs`` (order inferred from ``coeffs.shape[0]``).

    Above order 8 the sum is taken band by band inside the recurrence (:func:`_sh_sum_scan`),
    without forming the (..., (L+1)^2) basis."""
    order = sh_order_of(coeffs.shape[0])
    if order > UNROLLED_MAX_ORDER:
        d = safe_normalize(jnp.asarray(dirs)).astype(coeffs.dtype)
        return _sh_sum_scan(order, coeffs, d[..., 0], d[..., 1], d[..., 2])
    return jnp.einsum("...k,kc->...c", sh_eval(order, dirs).astype(coeffs.dtype), coeffs)


def _sh_sum_scan(order: int, coeffs, x, y, z):
    """``sum_lm c_lm Y_l^m(x, y, z)``, (..., C): one ``lax.scan`` over the bands carrying
    ``Q_{l-1}^m, Q_{l-2}^m`` for all m and the running sum; per band two (P, M) x (M, C)
    products (the ``+m`` and ``-m`` terms)."""
    a, b, c, _ = _band_recurrence(order)
    n = order + 1
    dtype = coeffs.dtype
    batch = z.shape
    x, y, z = (u.reshape(-1) for u in (x, y, z))

    cm, sm = _sectoral(x, y, z, n)
    scale = np.where(np.arange(n) > 0, np.sqrt(2.0), 1.0)[:, None]
    t_cos, t_sin = (jnp.asarray(scale, dtype) * cm).T, (jnp.asarray(scale, dtype) * sm).T  # (P, M)
    # Coefficients per band and m: cos part c_{l,m} (0 <= m <= l), sin part c_{l,-m} (1 <= m <= l).
    ls, ms = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    pad = coeffs.shape[0]
    i_cos = np.where(ms <= ls, ls * ls + ls + ms, pad)
    i_sin = np.where((ms >= 1) & (ms <= ls), ls * ls + ls - ms, pad)
    padded = jnp.concatenate([coeffs, jnp.zeros((1, coeffs.shape[1]), dtype)])
    c_cos, c_sin = padded[i_cos], padded[i_sin]  # (L+1, M, C)
    zz = z[:, None]

    def band(carry, per_band):
        q1, q2, acc = carry
        al, bl, cl, cc, cs = per_band
        q = al * (zz * q1 - bl * q2) + cl
        acc = acc + (q * t_cos) @ cc + (q * t_sin) @ cs
        return (q, q1, acc), None

    zeros = jnp.zeros((z.shape[0], n), dtype)
    acc0 = jnp.zeros((z.shape[0], coeffs.shape[1]), dtype)
    per_band = tuple(jnp.asarray(v, dtype) for v in (a, b, c)) + (c_cos, c_sin)
    (_, _, acc), _ = jax.lax.scan(band, (zeros, zeros, acc0), per_band)
    return acc.reshape(batch + (coeffs.shape[1],))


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
