"""Rotations of the sphere of directions: axis-angle maps, angles, checks and search grids.

Rotations are proper (3, 3) matrices acting on column vectors; a view's rotation is
camera-to-map (docs/conventions.md). Angles are radians unless a name says ``_deg``.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import CameraError
from ..maps.sphere import rotation_matrix

def rotation_from_axis_angle(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues: ``exp([w]_x) = I + a [w]_x + b [w]_x^2``, ``a = sin t / t``,
    ``b = (1 - cos t) / t^2``, ``t = |w|`` (radians, right-handed about ``w``).

    Smooth at ``w = 0``: there ``a, b`` are their Taylor series (double ``where``, so the
    gradient is the exact one, ``d exp([w]_x) / dw = [e_k]_x`` at 0, never NaN).
    """
    w = jnp.asarray(w)
    t2 = jnp.sum(w * w)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / (t * t))
    zero = jnp.zeros_like(w[0])
    k = jnp.stack([jnp.stack([zero, -w[2], w[1]]), jnp.stack([w[2], zero, -w[0]]), jnp.stack([-w[1], w[0], zero])])
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def axis_angle_from_rotation(r) -> np.ndarray:
    """The rotation vector ``w`` (radians, float64) with ``exp([w]_x) = r`` (the log map;
    angle in [0, pi]). Small angles: the axis from the antisymmetric part ``r - r^T =
    2 sin(t) [a]_x``; beyond pi / 2, where ``sin t`` loses it, from the symmetric part
    ``(r + r^T) / 2 - cos(t) I = (1 - cos t) a a^T`` (its largest column), signed by the
    antisymmetric part."""
    r = np.asarray(r, np.float64)
    angle = rotation_angle(r)
    cos = math.cos(angle)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-7:
        return 0.5 * v
    if angle < 0.5 * math.pi:
        return angle / (2.0 * math.sin(angle)) * v
    m = (0.5 * (r + r.T) - cos * np.eye(3)) / (1.0 - cos)
    axis = m[:, int(np.argmax(np.diag(m)))]
    axis = axis / np.linalg.norm(axis)
    if axis @ v < 0:
        axis = -axis
    return angle * axis


def rotation_angle(m: np.ndarray) -> float:
    """Rotation angle of ``m`` (radians) as ``atan2(|r - r^T| / 2, (tr r - 1) / 2)``:
    well conditioned at 0 and pi, where ``acos`` of the trace is not."""
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return math.atan2(0.5 * float(np.linalg.norm(v)), 0.5 * (float(np.trace(m)) - 1.0))


def rotation_angle_deg(a, b=None) -> float:
    """Angle (degrees) of the rotation ``a^T b`` (of ``a`` itself when ``b`` is None):
    the geodesic distance between two rotations."""
    a = np.asarray(a, np.float64)
    return math.degrees(rotation_angle(a if b is None else a.T @ np.asarray(b, np.float64)))


def check_rotation(r, what: str = "rotation", tol: float = 1e-3) -> np.ndarray:
    """``r`` as a float64 (3, 3) proper rotation, or :class:`CameraError` saying why not
    (shape, non-finite, ``|r^T r - I|_max > tol``, or ``det r < 0``: a reflection)."""
    try:
        m = np.asarray(r, np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"{what} is not a (3, 3) array of numbers") from None
    if m.shape != (3, 3):
        raise CameraError(f"{what} must be a (3, 3) rotation matrix; got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise CameraError(f"{what} holds NaN or Inf values")
    err = float(np.max(np.abs(m.T @ m - np.eye(3))))
    if err > tol:
        raise CameraError(f"{what} is not orthogonal: max |R^T R - I| = {err:.3g} (tolerance {tol:g})")
    if np.linalg.det(m) < 0:
        raise CameraError(f"{what} has determinant {np.linalg.det(m):.3g}: a reflection, not a rotation")
    # Project onto SO(3) (polar decomposition) so that small rounding does not accumulate.
    u, _, vt = np.linalg.svd(m)
    return u @ vt


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of unit quaternions ``q`` (N, 4) = ``(w, x, y, z)``."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def so3_grid(n: int = 4096) -> np.ndarray:
    """``n`` nearly uniform rotations (N, 3, 3), float64: the super-Fibonacci spiral on the
    unit quaternions (Alexa 2022): sample ``i`` has ``s = i + 1/2``, ``r = sqrt(s / n)``,
    ``R = sqrt(1 - s / n)``, angles ``2 pi s / sqrt(2)`` and ``2 pi s / psi`` (``psi^4 =
    psi + 4``), ``q = (r sin a, r cos a, R sin b, R cos b)``. Typical distance to the
    nearest sample ~ ``(6 pi / n)^(1/3)`` rad (9.5 degrees for n = 4096).
    """
    psi = 1.533751168755204288118041  # the real root > 1 of psi^4 = psi + 4
    s = np.arange(n, dtype=np.float64) + 0.5
    r, rr = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2.0 * np.pi * s / math.sqrt(2.0), 2.0 * np.pi * s / psi
    q = np.stack([r * np.sin(a), r * np.cos(a), rr * np.sin(b), rr * np.cos(b)], -1)
    return quaternion_matrices(q)


def yaw_grid(step_deg: float = 4.0, tilts_deg: Sequence[float] = (-8.0, 0.0, 8.0)) -> np.ndarray:
    """Rotations ``R_y(yaw) R_x(pitch) R_z(roll)`` (N, 3, 3): yaw over the full turn in
    ``step_deg`` steps, pitch and roll over ``tilts_deg`` (cameras at about one height,
    turned about the vertical, as in Debevec's two-view capture)."""
    yaws = np.arange(0.0, 360.0, float(step_deg))
    out = [np.asarray(rotation_matrix(y, p, r), np.float64) for y in yaws for p in tilts_deg for r in tilts_deg]
    return np.stack(out)


def local_grid(center, radius_deg: float = 30.0, step_deg: float = 5.0) -> np.ndarray:
    """Rotations ``center @ exp([w]_x)`` (N, 3, 3) for ``w`` on a cubic grid of spacing
    ``step_deg`` inside the ball ``|w| <= radius_deg`` (the search around a hint)."""
    c = check_rotation(center, "rotation hint")
    k = int(math.floor(radius_deg / step_deg))
    ax = np.deg2rad(np.arange(-k, k + 1) * step_deg)
    w = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    w = w[np.linalg.norm(w, axis=-1) <= math.radians(radius_deg) + 1e-12]
    rs = np.stack([np.asarray(rotation_from_axis_angle(jnp.asarray(v, jnp.float32)), np.float64) for v in w])
    return c[None] @ rs
