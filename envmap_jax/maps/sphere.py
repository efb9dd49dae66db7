"""Directions on the unit sphere: safe normalisation, reflection, frames, rotations.

Conventions (docs/conventions.md): right-handed world frame, +Y up. A direction ``w`` means
"light arriving from ``w``"; ``L(w)`` is the radiance seen looking along ``w``.

Every function takes arrays with leading batch dimensions, ``(..., 3)``, and is finite in
value and gradient for every input, the zero vector included: where a quantity is
singular we use the double-``where`` pattern so that the unused branch never sees the
singular argument (otherwise ``grad`` would propagate ``0 * inf = nan``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import ShapeError

_TINY = 1e-30
TINY = _TINY  # squared lengths at or below this count as zero (safe_norm, safe_sqrt, safe_normalize)


def _sum_last(x: Float[Array, "... d"]) -> Float[Array, "..."]:
    """Sum over a short last axis as explicit adds: XLA's CPU reduction kernels over a
    size-3 axis are several times slower than the adds (and slow the gradients too)."""
    d = x.shape[-1]
    if d > 8:
        return jnp.sum(x, axis=-1)
    out = x[..., 0]
    for k in range(1, d):
        out = out + x[..., k]
    return out


def check_directions(dirs, name: str = "dirs") -> Float[Array, "... 3"]:
    """``dirs`` as an array of shape (..., 3), or :class:`~envmap_jax.errors.ShapeError`.

    A last axis of 1, 2 or 4 is never read as something else: JAX clamps out-of-range
    indices, so ``d[..., 2]`` of a (N, 2) array would silently be ``d[..., 1]``.
    """
    dirs = jnp.asarray(dirs)
    if dirs.ndim == 0 or dirs.shape[-1] != 3:
        raise ShapeError(f"{name} must have shape (..., 3) (3-vectors in the last axis); got shape {tuple(dirs.shape)}")
    if not jnp.issubdtype(dirs.dtype, jnp.floating):
        dirs = dirs.astype(jnp.float32)
    return dirs


# Below this largest |component| a direction's gradient is set to zero (see
# :func:`rescale_directions`); 2^-102 ~ 2e-31 keeps every gradient finite in float32 (a
# 3e5 step between neighbouring texels of a 256^2 face gives at most ~2e38) while any
# direction of length 1e-30 keeps its exact gradient.
_MIN_SCALE_EXP = -102


@jax.custom_jvp
def rescale_directions(dirs: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``dirs`` times an exact power of two that brings its largest |component| into [0.5, 1).

    A direction-only function ``f(d) = f(c d)`` (c > 0) is then evaluated on well-scaled
    input; its gradient with respect to the raw ``d`` is ``c grad f(c d)``, exact, with no
    ``1 / |d|^2`` factor that overflows for tiny ``d`` (a bilinear cube lookup at
    ``|d| = 1e-30`` used to give NaN). The scale ``c = 2^-e`` is piecewise constant, so the
    JVP is ``c dd``. For ``max|d_i| < 2^-102`` (incl. zero; XLA's CPU flushes float32
    denormals to zero) the tangent is zero: the exact one would overflow float32.
    """
    return _rescale(dirs)[0]


def _rescale(dirs):
    # The power of two from the float32 exponent field E of m = max |d_i| (m = 1.f 2^(E-127)):
    # c = 2^(126 - E) puts m in [0.5, 1). Bit operations: jnp.frexp / ldexp cost ~10x more.
    m = jnp.maximum(jnp.maximum(jnp.abs(dirs[..., 0]), jnp.abs(dirs[..., 1])), jnp.abs(dirs[..., 2]))
    if m.dtype != jnp.float32:
        _, e = jnp.frexp(m)
        e = jnp.clip(e, -1000, 1000)
        return dirs * jnp.ldexp(jnp.ones_like(m), -e)[..., None], jnp.ldexp(jnp.ones_like(m), -e), e >= _MIN_SCALE_EXP + 1
    biased = jax.lax.shift_right_logical(jax.lax.bitcast_convert_type(m, jnp.int32), 23) & 255
    c = jax.lax.bitcast_convert_type(jax.lax.shift_left(jnp.clip(253 - biased, 2, 252), 23), jnp.float32)
    ok = biased >= 127 + _MIN_SCALE_EXP
    return dirs * c[..., None], c, ok


@rescale_directions.defjvp
def _rescale_directions_jvp(primals, tangents):
    (dirs,), (dd,) = primals, tangents
    out, c, ok = _rescale(dirs)
    return out, jnp.where(ok[..., None], dd * c[..., None], 0.0)


def dot(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Euclidean inner product over the last axis."""
    return _sum_last(a * b)


def safe_norm(v: Float[Array, "... d"], axis: int = -1) -> Float[Array, "..."]:
    """``|v|`` with a zero (not NaN) gradient at ``v = 0``."""
    sq = _sum_last(jnp.moveaxis(v * v, axis, -1))
    pos = sq > _TINY
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """``sqrt(max(x, 0))`` with a finite gradient at and below zero."""
    pos = x > _TINY
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_normalize(
    v: Float[Array, "... 3"], fallback: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> Float[Array, "... 3"]:
    """``v / |v|``; the zero vector maps to ``fallback`` (default +Z) with zero gradient.

    Inputs need not be unit length. Values and gradients are finite for all inputs.
    """
    v = jnp.asarray(v)
    sq = _sum_last(v * v)[..., None]
    pos = sq > _TINY
    inv = jax.lax.rsqrt(jnp.where(pos, sq, 1.0))
    fb = jnp.asarray(fallback, dtype=v.dtype)
    return jnp.where(pos, v * inv, fb)


# atan(a) = a * P(a^2) on [-tan(pi/8), tan(pi/8)]: least-squares/Lawson fit of degree 4 in
# a^2 made for this library (max error 3.5e-9 in float64, 4e-8 rad in float32). XLA's CPU
# atan2 is scalar code and costs more than a whole bilinear lookup; this vectorises.
_ATAN_COEFFS = (0.99999991, -0.33332203, 0.19961951, -0.13754712, 0.07734321)
_TAN_PI_8 = 0.41421356237309503


def _atan_unit(a):
    """atan(a) for a in [0, 1] (one reduction about tan(pi/4) = 1, then the polynomial)."""
    big = a > _TAN_PI_8
    b = jnp.where(big, (a - 1.0) / (a + 1.0), a)
    z = b * b
    p = _ATAN_COEFFS[-1]
    for c in _ATAN_COEFFS[-2::-1]:
        p = p * z + c
    return jnp.where(big, np.pi / 4, 0.0) + b * p


@jax.custom_jvp
def safe_atan2(y: Float[Array, "..."], x: Float[Array, "..."]) -> Float[Array, "..."]:
    """``atan2(y, x)`` in (-pi, pi]; 0 with a zero gradient at ``x = y = 0`` (not NaN).

    Octant reduction to ``atan(min/max)`` and a polynomial (accurate to 4e-8 rad in
    float32), vectorised, unlike XLA's CPU ``atan2``. Its derivative is the exact one,
    ``(x dy - y dx) / (x^2 + y^2)`` (custom JVP: cheaper than differentiating the
    reduction, and the same for forward and reverse mode).
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    # Select rather than min/max: at |x| = |y| min/max would split the gradient between
    # both arguments and zero d(lo/hi); either branch formula is exact there.
    swap = ay > ax
    hi = jnp.where(swap, ay, ax)
    lo = jnp.where(swap, ax, ay)
    ok = hi > 0
    a = jnp.where(ok, lo / jnp.where(ok, hi, 1.0), 0.0)
    r = _atan_unit(a)
    r = jnp.where(swap, np.pi / 2 - r, r)
    r = jnp.where(x < 0, np.pi - r, r)
    return jnp.where(y < 0, -r, r)


@safe_atan2.defjvp
def _safe_atan2_jvp(primals, tangents):
    y, x = primals
    dy, dx = tangents
    r2 = x * x + y * y
    ok = r2 > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, r2, 1.0), 0.0)
    return safe_atan2(y, x), (x * dy - y * dx) * inv


def reflect(i: Float[Array, "... 3"], n: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """GLSL ``reflect``: ``i - 2 (n . i) n`` for an incident direction ``i`` and unit normal ``n``.

    The mirror direction seen by a viewer at ``v`` (pointing from the surface to the eye)
    is ``reflect(-v, n) = 2 (n . v) n - v``.
    """
    return i - 2.0 * dot(n, i)[..., None] * n


def frame(n: Float[Array, "... 3"]) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """An orthonormal tangent frame ``(t, b)`` with ``t x b = n`` for unit ``n``.

    Duff et al. 2017 ("Building an orthonormal basis, revisited"): branch-free except for
    the sign of ``n_z``, continuous everywhere else, exact at ``n = -Z``.
    """
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    s = jnp.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (s + z)
    b = x * y * a
    t = jnp.stack([1.0 + s * x * x * a, s * b, -s * x], axis=-1)
    bb = jnp.stack([b, s + y * y * a, -y], axis=-1)
    return t, bb


def rotation_matrix(yaw: float, pitch: float = 0.0, roll: float = 0.0, degrees: bool = True):
    """3x3 rotation ``R = R_y(yaw) R_x(pitch) R_z(roll)`` (right-handed, +Y up).

    ``yaw`` turns about +Y (positive = counter-clockwise seen from above, +Z toward +X),
    ``pitch`` about +X, ``roll`` about +Z. Works on traced values.
    """
    yaw, pitch, roll = (jnp.asarray(a, dtype=jnp.float32) for a in (yaw, pitch, roll))
    if degrees:
        yaw, pitch, roll = jnp.deg2rad(yaw), jnp.deg2rad(pitch), jnp.deg2rad(roll)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    one, zero = jnp.ones_like(cy), jnp.zeros_like(cy)
    ry = jnp.array([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    rx = jnp.array([[one, zero, zero], [zero, cp, -sp], [zero, sp, cp]])
    rz = jnp.array([[cr, -sr, zero], [sr, cr, zero], [zero, zero, one]])
    return ry @ rx @ rz


def rotate(r: Float[Array, "3 3"], dirs: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Apply ``R`` to each direction: ``R @ w``."""
    r = jnp.asarray(r, dirs.dtype)
    return jnp.stack([_sum_last(r[i] * dirs) for i in range(3)], axis=-1)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit directions (spherical Fibonacci lattice), float64 numpy."""
    k = np.arange(n) + 0.5
    y = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=-1)


def uniform_sphere(key: jax.Array, shape: tuple[int, ...]) -> Float[Array, "... 3"]:
    """Uniform random unit directions of the given batch shape."""
    v = jax.random.normal(key, shape + (3,))
    return safe_normalize(v)
