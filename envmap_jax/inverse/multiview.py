"""Several photos (views) of one ball in one solve, with known or estimated relative rotation.

Why (Debevec 1998): one photo of a mirror ball sees the whole sphere of directions except
a cap behind the ball (the rim, where the mapping is compressed to nothing), and it sees
the camera and the photographer at the ball's centre (the reflection straight back).
A second photo taken from about 90 degrees away sees both of those places cleanly.

Frames. View ``i`` maps its camera-frame mirror directions ``d`` into the map frame by
``R_i d`` (:class:`~.model.ProbeView`'s ``rotation``: camera-to-map). The map is in the
frame of view 0's rotation: identity unless given, i.e. the FIRST view's camera frame
(+Z back toward the first camera, +Y up in its image). For a second camera whose axes,
written in the first camera's frame, are the columns of ``Q``, ``R_1 = Q``.

The joint problem is the single-view one (:mod:`.fit`) with the rows of every view,
each view's photo divided by its exposure scale ``s_i`` (``s_0 = 1``; photos of one
ball may differ in exposure):

    y_i ~ s_i A_i(R_i) x,        A_i(R) x = mean_k F(cos_ik) L_x(R d_ik)     (linear in x)

Estimation of ``(R_i, s_i)`` for ``i >= 1`` (rotations and exposures not given):

1. Reference: view 0 alone, fitted by :func:`~.fit.fit_map` at the final face (least
   squares, fixed prior weight) and reduced to a coarse face for the search
   (:func:`coarsen_reference`). Its texels are classed per colour channel by coverage
   (:func:`reference_map`): observed (enough unclipped pixels), bounded (seen mostly in
   clipped pixels: a lower bound) or neither (the rim-compressed cap behind the ball,
   and the cone around the camera itself, the blind spot).
2. Misfit of photo ``i`` against ``s A_i(R) x_ref`` in the LOG domain,
   ``r = (log(s m + eps) - log(y + eps)) / sigma_log`` (:class:`ViewRows`: lamp edges
   count as much as dim walls), one-sided where the photo is clipped (``min(r, 0)``) and
   where the reference is only a bound (``max(r, 0)``), robust (Cauchy), averaged over
   the pixels whose every sub-sample's four bilinear taps are classed, leaving out the
   view's own blind spot: ``E(R, s) = mean_{p in O(R)} rho(r_p)``.
3. The misfit is multimodal (a sky looks alike in many directions): a coarse search
   scores a near-uniform grid of rotations (:func:`so3_grid`, super-Fibonacci; or
   :func:`yaw_grid`; or a :func:`local_grid` around a ``rotation_hint``) on the coarse
   reference, ``s`` in closed form for each (the median of ``log y - log m``).
4. Refinement: Levenberg-Marquardt (optimistix) on ``(w, log s)``, ``R = exp([w]_x) R_0``
   (axis-angle about the current estimate: smooth at the identity, no gimbal lock),
   differentiating through the seamless bilinear cube lookup (the directions are a
   function of ``R``). The overlap classes are held fixed inside one LM run and
   re-evaluated between runs, so a run cannot move pixels out of the overlap to lower
   its misfit. Coarse to fine: the best few distinct grid candidates are refined on the
   coarse reference, re-scored on the fine one, the best refined there, and a local grid
   around it checks for a deeper minimum nearby (:func:`estimate_rotation`).
5. With three views or more, rounds of leave-one-out refinement: each view against the
   map of all the OTHER views at their current estimates. (Not against the joint map:
   measured with two views, alternating joint map <-> rotation drifted from 0.39 to
   0.68 degrees in four rounds, as a map that includes view ``i`` pulls ``R_i`` toward
   whatever it was.)
6. A last LM polish against the other views' map at twice the face (``polish_size``):
   the misfit against a face-S map is biased by what that map cannot represent
   (measured on 128 px photos of the procedural sky: 0.39-0.41 degrees at face 16,
   0.21-0.25 after the face-32 polish). Then the joint map.

Too little overlap (no candidate rotation puts ``min_overlap`` of a view's pixels on
texels the reference observes) raises :class:`ViewOverlapError`.

The blind spots: each view's camera and photographer appear at its own ball centre, and
a second view about 90 degrees away sees those directions cleanly. Where both data
sets enter the joint solve, a robust loss does NOT settle it for the clean view (measured,
two synthetic views with a dark photographer disc: median error in the photographer's
cone 0.78 with Huber, 0.52 with least squares, against 0.07 for the other view alone):
the noise model of :func:`~.fit.probe_data` scales with the local maximum, so the
photographer's dark pixels carry a smaller noise and outweigh the other view's bright
ones. So each view's blind spot is left out of the map solves wherever another view sees
it cleanly (``mask_blind_spots``, :func:`blind_spot_covered`; Debevec's two-view recipe):
the error there becomes 0.068.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..errors import CameraError, ConvergenceError, PhotoError
from ..maps.cubemap import CubeMap, PaddedCube, lookup_cube, pad_cube
from ..maps.sphere import rotate


class ViewOverlapError(ConvergenceError):
    """Two views share too few directions to relate them (rotation or exposure)."""


# --------------------------------------------------------------------------------------
# Rotations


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
    angle = _angle(r)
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


def _angle(m: np.ndarray) -> float:
    """Rotation angle of ``m`` (radians) as ``atan2(|r - r^T| / 2, (tr r - 1) / 2)``:
    well conditioned at 0 and pi, where ``acos`` of the trace is not."""
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return math.atan2(0.5 * float(np.linalg.norm(v)), 0.5 * (float(np.trace(m)) - 1.0))


def rotation_angle_deg(a, b=None) -> float:
    """Angle (degrees) of the rotation ``a^T b`` (of ``a`` itself when ``b`` is None):
    the geodesic distance between two rotations."""
    a = np.asarray(a, np.float64)
    return math.degrees(_angle(a if b is None else a.T @ np.asarray(b, np.float64)))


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


def _quaternion_matrices(q: np.ndarray) -> np.ndarray:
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
    return _quaternion_matrices(q)


def yaw_grid(step_deg: float = 4.0, tilts_deg: Sequence[float] = (-8.0, 0.0, 8.0)) -> np.ndarray:
    """Rotations ``R_y(yaw) R_x(pitch) R_z(roll)`` (N, 3, 3): yaw over the full turn in
    ``step_deg`` steps, pitch and roll over ``tilts_deg`` (cameras at about one height,
    turned about the vertical, as in Debevec's two-view capture)."""
    from ..maps.sphere import rotation_matrix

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


# --------------------------------------------------------------------------------------
# One view's pixels against a reference map: the rotation / exposure misfit


class ViewRows(eqx.Module):
    """The pixels of one view in its CAMERA frame, for the rotation solve (log domain).

    ``dirs`` (P, K, 3) camera-frame mirror directions of the sub-samples, ``reflectance``
    (P, K, 3); ``log_value`` (P, 3) ``log(y + eps)`` of the linear photo ``y`` (for clipped
    entries, of the clip level: a lower bound); ``log_sigma`` (P, 3) its noise,
    ``sqrt(e^2 + (sigma_y / (y + eps))^2)`` with ``e`` the relative representation error
    of a reference map; ``censored`` (P, 3); ``eps`` the floor (1e-3 of the view's median).

    Why logs: the rotation is found by where things are, and the edges of a lamp or a
    window tell it as much as those of a dim wall; a linear residual (noise relative to
    the local maximum, as the map solve uses) gives the sky around a lamp the lamp's
    noise and hides the edge. The exposure becomes an offset, ``log s``.
    """

    dirs: Float[Array, "P K 3"]
    reflectance: Float[Array, "P K 3"]
    log_value: Float[Array, "P 3"]
    log_sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]
    eps: Float[Array, ""]

    def first_sample(self) -> "ViewRows":
        """Only the first sub-sample of each pixel (a cheaper model for the coarse search)."""
        return ViewRows(self.dirs[:, :1], self.reflectance[:, :1], self.log_value, self.log_sigma, self.censored, self.eps)

    def subset(self, idx) -> "ViewRows":
        idx = jnp.asarray(idx)
        return ViewRows(*(getattr(self, f)[idx] for f in ("dirs", "reflectance", "log_value", "log_sigma", "censored")),
                        self.eps)

    @property
    def num_pixels(self) -> int:
        return int(self.log_value.shape[0])


class _Reference(eqx.Module):
    """The reference map (padded once) and its texel classes as a 6-channel padded
    indicator map: channels 0-2 observed, 3-5 observed or bounded (per colour channel)."""

    cube: PaddedCube
    classes: PaddedCube


class ReferenceMap(NamedTuple):
    """A map to compare a view with: ``cube``; ``observed`` (6, S, S, 3) texel channels
    the data determine; ``bounded`` (6, S, S, 3) texel channels known only as lower bounds
    (seen mostly in clipped pixels: the map there is at about the clip level, the truth
    at least that). Per colour channel: a sky often clips in blue alone."""

    cube: CubeMap
    observed: np.ndarray
    bounded: np.ndarray


def _reference(ref: ReferenceMap) -> _Reference:
    s = ref.cube.size
    obs = np.asarray(ref.observed, np.float32).reshape(6, s, s, 3)
    either = np.maximum(obs, np.asarray(ref.bounded, np.float32).reshape(6, s, s, 3))
    ind = jnp.asarray(np.concatenate([obs, either], axis=-1))
    return _Reference(pad_cube(CubeMap(jnp.asarray(ref.cube.faces, jnp.float32))), pad_cube(CubeMap(ind)))


class _Overlap(NamedTuple):
    """Per pixel and channel: ``exact`` (every tap of every sub-sample on observed texels:
    the model is the value) and ``lower`` (on observed or bounded texels, some bounded:
    the model is a lower bound of the value)."""

    exact: Bool[Array, "P 3"]
    lower: Bool[Array, "P 3"]

    @property
    def any(self):
        return self.exact | self.lower


def _model_and_overlap(rot, rows: ViewRows, ref: _Reference):
    """Unscaled model ``A(R) x_ref`` (P, 3) and the :class:`_Overlap` of each pixel (the
    bilinear indicator is 1 only when all four taps are in the class)."""
    dirs = rotate(rot, rows.dirs)
    model = jnp.mean(rows.reflectance * lookup_cube(ref.cube, dirs), axis=1)
    ind = jnp.min(lookup_cube(ref.classes, dirs), axis=1) > 0.999
    return model, _Overlap(ind[:, :3], ind[:, 3:] & ~ind[:, :3])


def _log_model(model, rows: ViewRows):
    return jnp.log(jnp.maximum(model, 0.0) + rows.eps)


def _log_exposure(model, rows: ViewRows, overlap: _Overlap):
    """Closed-form robust exposure: median of ``log(y + eps) - log(m + eps)`` over exactly
    modelled, unclipped entries (0 when there are none)."""
    ok = overlap.exact & (~rows.censored)
    med = jnp.nanmedian(jnp.where(ok, rows.log_value - _log_model(model, rows), jnp.nan))
    return jnp.where(jnp.isfinite(med), med, 0.0)


def _whitened(model, log_s, rows: ViewRows, lower):
    """``(log(s m + eps) - log(y + eps)) / log_sigma``: one-sided ``min(r, 0)`` where the
    pixel is clipped (y is a lower bound); where the model is a lower bound (``lower``),
    ``max(r, 0)`` for an unclipped pixel (only a model above the photo contradicts it)
    and 0 for a clipped one (two lower bounds say nothing about each other)."""
    r = (_log_model(jnp.exp(log_s) * model, rows) - rows.log_value) / rows.log_sigma
    exact = jnp.where(rows.censored, jnp.minimum(r, 0.0), r)
    bound = jnp.where(rows.censored, 0.0, jnp.maximum(r, 0.0))
    return jnp.where(lower, bound, exact)


class _MisfitConfig(NamedTuple):
    loss: str = "cauchy"
    delta: float = 3.0


def _rho(r, cfg: _MisfitConfig):
    from .fit import robust_residual

    return 0.5 * jnp.square(robust_residual(r, cfg.loss, cfg.delta))


def _misfit(model, overlap: _Overlap, log_s, rows: ViewRows, cfg: _MisfitConfig):
    """``E(R, s)`` of the module doc (mean over the compared pixels; lower is better) and
    the overlap: the fraction of the view's pixel channels on observed texels."""
    rho = _rho(_whitened(model, log_s, rows, overlap.lower), cfg)
    used = overlap.any.astype(rho.dtype)
    count = jnp.sum(used)
    # The mean over the compared pixels. (A fixed cost for the others would favour the
    # rotations that look where the reference looked, i.e. the identity, over the ones
    # that see what it did not: the very point of a second view.) Per pixel: x 3 channels.
    e = 3.0 * jnp.sum(rho * used) / jnp.maximum(count, 1.0)
    # The overlap that counts is with determined values (bounds alone fix no exposure).
    return jnp.where(count > 0, e, jnp.inf), jnp.mean(overlap.exact.astype(rho.dtype))


_SCORE_BATCH = 64


@functools.partial(jax.jit, static_argnames=("cfg",))
def _score_jit(rots, rows: ViewRows, ref: _Reference, cfg: _MisfitConfig):
    def one(rot):
        model, overlap = _model_and_overlap(rot, rows, ref)
        log_s = _log_exposure(model, rows, overlap)
        e, ov = _misfit(model, overlap, log_s, rows, cfg)
        return e, ov, log_s

    return jax.lax.map(one, rots, batch_size=16)


def score_rotations(rots, rows: ViewRows, reference: ReferenceMap, *, loss: str = "cauchy",
                    delta: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Misfit ``E`` (N,), overlap fraction (N,) and closed-form ``log s`` (N,) of each
    candidate rotation (N, 3, 3) of ``rows`` against ``reference`` (module doc, step 2).

    The candidates go through one compiled batch of fixed size (the last one padded), so
    any number of them costs one compilation per pixel set."""
    rots = np.asarray(rots, np.float32).reshape(-1, 3, 3)
    n = rots.shape[0]
    pad = (-n) % _SCORE_BATCH
    rots = np.concatenate([rots, np.broadcast_to(np.eye(3, dtype=np.float32), (pad, 3, 3))])
    ref = _reference(reference)
    cfg = _MisfitConfig(loss, float(delta))
    out = [_score_jit(jnp.asarray(rots[i:i + _SCORE_BATCH]), rows, ref, cfg) for i in range(0, len(rots), _SCORE_BATCH)]
    e, ov, ls = (np.concatenate([np.asarray(o[k], np.float64) for o in out])[:n] for k in range(3))
    return e, ov, ls


class _RefineArgs(eqx.Module):
    rows: ViewRows
    ref: _Reference
    base: Float[Array, "3 3"]
    used: Float[Array, "P 3"]
    lower: Bool[Array, "P 3"]


def _refine_residuals(params, args: _RefineArgs, cfg: _MisfitConfig):
    """Square-rooted robust residuals of the pixels in the (fixed) overlap set; params =
    ``(w_x, w_y, w_z, log s)``, ``R = exp([w]_x) R_base``."""
    from .fit import robust_residual

    rot = rotation_from_axis_angle(params[:3]) @ args.base
    model, _ = _model_and_overlap(rot, args.rows, args.ref)
    r = robust_residual(_whitened(model, params[3], args.rows, args.lower), cfg.loss, cfg.delta)
    return r * args.used


class SmallDenseLeastSquares(lx.AbstractLinearSolver):
    """Least squares for operators with a handful of columns (here 4: the rotation and
    the exposure): the columns ``A e_k`` by one product (a ``jvp``) each, unrolled, then
    the ``n x n`` normal equations ``(A^T A) x = A^T b`` solved directly.

    Why not lineax's ``QR``, or a ``vmap`` over the basis: XLA's CPU backend (jax 0.10.2)
    miscompiles batched tangents of this residual under ``jit`` -- ``jit(jacfwd(f))``
    and ``jit(vmap(linearize(f)[1]))`` return wrong columns (errors as large as the
    entries; even for ``f = lambda w: mean(c * (d + w) ** 2, axis=1)`` with a few thousand
    rows), while unbatched ``jvp`` / ``vjp`` under ``jit`` are exact (checked in the
    tests). And not a matrix-free CG: it pays 2 products per iteration where 4 in all
    suffice.
    """

    def init(self, operator, options):
        del options
        from jax.flatten_util import ravel_pytree

        x0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), operator.in_structure())
        flat0, unravel = ravel_pytree(x0)
        basis = jnp.eye(flat0.shape[0], dtype=flat0.dtype)
        # (n, m): row k is A e_k; a Python loop on purpose (n is small and static; see above).
        cols = jnp.stack([ravel_pytree(operator.mv(unravel(basis[k])))[0] for k in range(flat0.shape[0])])
        return cols, unravel

    def compute(self, state, vector, options):
        del options
        from jax.flatten_util import ravel_pytree

        cols, unravel = state
        b = ravel_pytree(vector)[0]
        normal = cols @ cols.T
        # A relative ridge far below any real curvature keeps a rank-deficient step finite.
        ridge = 1e-10 * jnp.maximum(jnp.max(jnp.diag(normal)), 1e-30)
        x = jnp.linalg.solve(normal + ridge * jnp.eye(normal.shape[0], dtype=normal.dtype), cols @ b)
        return unravel(x), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        raise NotImplementedError("SmallDenseLeastSquares is used only forward (optimistix steps)")

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return False


def _lm():
    """Levenberg-Marquardt with :class:`SmallDenseLeastSquares` for its damped steps.
    Residuals are in noise units and the parameters are radians and log-exposure: the
    RMS tests stop when a step changes them by ~1e-6 (far below the attainable accuracy)."""
    return optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6, norm=optx.rms_norm, linear_solver=SmallDenseLeastSquares())


@functools.partial(jax.jit, static_argnames=("cfg", "max_steps", "fix_rotation"))
def _refine_jit(params0, args: _RefineArgs, cfg: _MisfitConfig, max_steps: int, fix_rotation: bool):
    if fix_rotation:
        # The exposure alone: a one-parameter LM on log s (the rotation is known).
        def fn(log_s, a):
            return _refine_residuals(jnp.concatenate([jnp.zeros(3, params0.dtype), log_s[None]]), a, cfg)

        sol = optx.least_squares(fn, _lm(), params0[3], args, max_steps=max_steps, throw=False)
        value = jnp.concatenate([jnp.zeros(3, params0.dtype), sol.value[None]])
    else:
        fn = lambda p, a: _refine_residuals(p, a, cfg)  # noqa: E731
        sol = optx.least_squares(fn, _lm(), params0, args, max_steps=max_steps, throw=False)
        value = sol.value
    return value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


class RotationEstimate(NamedTuple):
    """One view's rotation (camera-to-map, float64 (3, 3)) and exposure scale against a
    reference, with ``misfit`` (``E``, per compared pixel), ``overlap`` (fraction of the
    view's pixels on observed texels), LM ``steps`` and ``passes`` (overlap
    re-evaluations), ``last_change_deg`` (how far the last pass moved the rotation: the
    convergence measure; LM's own test rarely fires, as Gauss-Newton on a bilinear map
    keeps taking steps of a fraction of a texel) and ``lm_converged`` (that test)."""

    rotation: np.ndarray
    exposure: float
    misfit: float
    overlap: float
    steps: int
    passes: int
    last_change_deg: float
    lm_converged: bool


def refine_rotation(rows: ViewRows, reference: ReferenceMap, rotation, *, log_exposure: float | None = None,
                    fix_rotation: bool = False, loss: str = "cauchy", delta: float = 3.0, max_passes: int = 10,
                    max_steps: int = 20, tol_deg: float = 0.02) -> RotationEstimate:
    """Levenberg-Marquardt refinement of ``(R, s)`` from ``rotation`` (module doc, step 4).

    Passes of at most ``max_steps`` LM steps, each holding the overlap classes fixed at
    the current ``R`` and restarting from where the last ended; they stop when a pass
    moved the rotation by less than ``tol_deg`` and left the classes as they were (up to
    0.1 % of the entries), or after ``max_passes``. ``fix_rotation``: estimate ``s`` alone
    (the rotation is known). ``s`` starts from its closed form unless ``log_exposure`` is
    given.
    """
    cfg = _MisfitConfig(loss, float(delta))
    ref = _reference(reference)
    rot = jnp.asarray(check_rotation(rotation), jnp.float32)
    model, overlap = _model_and_overlap(rot, rows, ref)
    log_s = float(_log_exposure(model, rows, overlap)) if log_exposure is None else float(log_exposure)
    steps, passes, ok, last = 0, 0, True, 0.0
    for _ in range(max_passes):
        passes += 1
        args = _RefineArgs(rows, ref, rot, overlap.any.astype(jnp.float32), overlap.lower)
        p0 = jnp.asarray([0.0, 0.0, 0.0, log_s], jnp.float32)
        p, n, ok_p = _refine_jit(p0, args, cfg, int(max_steps), bool(fix_rotation))
        steps += int(n)
        ok = bool(ok_p)
        last = math.degrees(float(jnp.linalg.norm(p[:3])))
        rot = rotation_from_axis_angle(p[:3]) @ rot
        log_s = float(p[3])
        model, new = _model_and_overlap(rot, rows, ref)
        changed = int(jnp.sum((new.exact != overlap.exact) | (new.lower != overlap.lower)))
        overlap = new
        if changed <= max(1, 3 * rows.num_pixels // 1000) and last < tol_deg:
            break
    e, ov = _misfit(model, overlap, jnp.asarray(log_s), rows, cfg)
    r64 = check_rotation(np.asarray(rot, np.float64), tol=1e-2)
    return RotationEstimate(r64, float(math.exp(log_s)), float(e), float(ov), steps, passes, last, ok)


def _distinct_best(rots: np.ndarray, scores: np.ndarray, valid: np.ndarray, count: int, min_sep_deg: float) -> list[int]:
    """Indices of the ``count`` best-scoring valid candidates at least ``min_sep_deg`` apart."""
    order = [int(i) for i in np.argsort(scores) if valid[i]]
    picked: list[int] = []
    for i in order:
        if all(rotation_angle_deg(rots[i], rots[j]) >= min_sep_deg for j in picked):
            picked.append(i)
        if len(picked) == count:
            break
    return picked


def _stride_subset(rows: ViewRows, count: int) -> ViewRows:
    """Every k-th pixel, about ``count`` of them (a fixed stride: the picture, not every pixel)."""
    return rows.subset(np.arange(0, rows.num_pixels, max(1, rows.num_pixels // int(count))))


def search_grid(search: str = "so3", *, rotation_hint=None, hint_radius_deg: float = 30.0,
                grid_size: int = 4096) -> tuple[np.ndarray, str]:
    """The candidate rotations of the coarse search and a description: :func:`so3_grid`
    (``"so3"``), :func:`yaw_grid` (``"yaw"``), or with ``rotation_hint`` the
    :func:`local_grid` of radius ``hint_radius_deg`` around it."""
    if rotation_hint is not None:
        return local_grid(rotation_hint, hint_radius_deg), f"local grid of {hint_radius_deg:g} deg around the hint"
    if search == "so3":
        return so3_grid(int(grid_size)), f"super-Fibonacci SO(3) grid of {int(grid_size)}"
    if search == "yaw":
        return yaw_grid(), "yaw grid (4 deg) x pitch, roll in {-8, 0, 8} deg"
    raise ValueError(f"unknown search {search!r}; use 'so3' or 'yaw' (or give rotation_hint)")


def estimate_rotation(rows: ViewRows, search_reference: ReferenceMap, reference: ReferenceMap | None = None, *,
                      search: str = "so3", rotation_hint=None, hint_radius_deg: float = 30.0, grid_size: int = 4096,
                      search_pixels: int = 1000, refine_pixels: int = 2000, candidates: int = 4,
                      min_overlap: float = 0.1, loss: str = "cauchy", delta: float = 3.0,
                      local_levels: Sequence[tuple[float, float]] = ((10.0, 2.5),), multistart_deg: float = 1.0,
                      view_name: str = "view") -> tuple[RotationEstimate, dict]:
    """One view's ``(R, s)``: coarse search, then LM coarse to fine (module doc, steps 2-4).

    1. The grid (:func:`search_grid`) is scored on ``search_pixels`` pixels against
       ``search_reference`` (a coarse map: its misfit varies slowly, so a grid point near
       the truth scores well).
    2. The ``candidates`` best grid rotations at least 20 degrees apart are refined by LM
       on ``refine_pixels`` pixels against the same coarse map. (Gauss-Newton on a
       bilinear map takes steps of a fraction of a texel, so the far way is walked on the
       coarse map: from 14 degrees off, 40 steps there reach ~1.4 degrees where 250 steps
       on a face-16 map were needed.)
    3. The refined candidates are scored on every pixel against ``reference`` (finer;
       default the search reference); the best is refined by LM against it.
    4. For each ``(radius, step)`` of ``local_levels``, a :func:`local_grid` around the
       result is scored against ``reference``; when its best point lies elsewhere, LM
       refines it too and the lower misfit wins (measured on the procedural sky, 128 px
       photos: an LM minimum 4.8 degrees off escaped so). Then LM from the six turns of
       ``multistart_deg`` about the axes (the misfit of a bilinear map keeps shallow minima
       a fraction of a texel apart: measured, LM stuck at 0.79 degrees from the truth,
       the restarts reach 0.29-0.50 degrees with misfits 0.1-0.4 % lower).

    Raises :class:`ViewOverlapError` when no candidate puts ``min_overlap`` of the view's
    pixels on directions the reference observes.
    """
    t0 = time.perf_counter()
    reference = search_reference if reference is None else reference
    grid, how = search_grid(search, rotation_hint=rotation_hint, hint_radius_deg=hint_radius_deg, grid_size=grid_size)
    scores, overlaps, _ = score_rotations(grid, _stride_subset(rows, search_pixels).first_sample(), search_reference,
                                          loss=loss, delta=delta)
    valid = overlaps >= min_overlap
    if not valid.any():
        raise ViewOverlapError(
            f"{view_name} shares too few directions with the reference: no rotation of the {len(grid)} searched "
            f"puts {min_overlap:.0%} of its pixels on directions the reference observes (best {overlaps.max():.1%}); "
            "take the photos closer together (less than about 120 degrees apart) or give the rotation")
    picked = _distinct_best(grid, scores, valid, int(candidates), 20.0)
    t_search = time.perf_counter()
    sub = _stride_subset(rows, refine_pixels)
    coarse = [refine_rotation(sub, search_reference, grid[i], loss=loss, delta=delta, max_passes=3, tol_deg=0.1)
              for i in picked]
    fine_scores, fine_overlaps, _ = score_rotations(np.stack([c.rotation for c in coarse]), rows, reference,
                                                    loss=loss, delta=delta)
    fine_scores = np.where(fine_overlaps >= min_overlap, fine_scores, np.inf)
    if not np.isfinite(fine_scores).any():
        raise ViewOverlapError(
            f"{view_name}: every refined rotation leaves less than {min_overlap:.0%} of its pixels on directions the "
            f"reference observes (best {fine_overlaps.max():.1%})")
    k = int(np.argmin(fine_scores))
    best = refine_rotation(rows, reference, coarse[k].rotation, log_exposure=math.log(coarse[k].exposure),
                           loss=loss, delta=delta)
    # The fine misfit of a feature-poor scene keeps shallow local minima a few degrees
    # from the truth (measured: 4.8 degrees off on a 128 px photo of the procedural sky)
    # and a fraction of a texel apart; local grids on the fine map find the deeper one.
    escaped = []
    for radius, step in local_levels:
        local = local_grid(best.rotation, radius, step)
        local_scores, local_overlaps, _ = score_rotations(local, rows, reference, loss=loss, delta=delta)
        local_scores = np.where(local_overlaps >= min_overlap, local_scores, np.inf)
        j = int(np.argmin(local_scores))
        moved = False
        if rotation_angle_deg(local[j], best.rotation) > 0.5 * step:
            other = refine_rotation(rows, reference, local[j], log_exposure=math.log(best.exposure), loss=loss,
                                    delta=delta)
            if other.misfit < best.misfit:
                best, moved = other, True
        escaped.append({"radius_deg": radius, "step_deg": step, "candidates": int(len(local)), "moved": moved})
    # Multi-start at a fraction of a texel: LM from the six turns of +-multistart_deg about
    # the map axes; the lowest misfit wins (the bilinear map's misfit has minima that close).
    moved = False
    if multistart_deg > 0:
        center = best.rotation
        for turn in range(6):
            w = np.zeros(3)
            w[turn // 2] = math.radians(multistart_deg) * (1.0 if turn % 2 else -1.0)
            start = np.asarray(rotation_from_axis_angle(jnp.asarray(w, jnp.float32)), np.float64) @ center
            other = refine_rotation(rows, reference, start, log_exposure=math.log(best.exposure), loss=loss, delta=delta)
            if other.misfit < best.misfit:
                best, moved = other, True
        escaped.append({"multistart_deg": multistart_deg, "starts": 6, "moved": moved})
    others = [float(fine_scores[j]) for j in range(len(coarse))
              if np.isfinite(fine_scores[j]) and rotation_angle_deg(coarse[j].rotation, best.rotation) > 5.0]
    info = {
        "search": how, "grid_candidates": int(len(grid)), "search_pixels": min(int(search_pixels), rows.num_pixels),
        "candidates": [{"grid_misfit": float(scores[i]), "grid_angle_deg": rotation_angle_deg(grid[i]),
                        "coarse_angle_deg": rotation_angle_deg(c.rotation), "coarse_steps": c.steps,
                        "fine_misfit": float(f)} for i, c, f in zip(picked, coarse, fine_scores)],
        "chosen": k, "grid_to_final_deg": rotation_angle_deg(grid[picked[k]], best.rotation),
        "local_search": escaped,
        "misfit": best.misfit, "next_distinct_misfit": min(others) if others else None,
        "time_s": {"search": t_search - t0, "refine": time.perf_counter() - t_search},
    }
    return best, info


# --------------------------------------------------------------------------------------
# Building the per-view rows and the reference maps


def _check_inputs(views, photos):
    from .model import ProbeView

    views, photos = list(views), list(photos)
    if len(views) != len(photos):
        raise PhotoError(f"{len(views)} views but {len(photos)} photos: give one photo per view")
    if len(views) < 1:
        raise PhotoError("no view given")
    for i, (v, p) in enumerate(zip(views, photos)):
        if not isinstance(v, ProbeView):
            raise PhotoError(f"view {i} is a {type(v).__name__}, not an envmap_jax.inverse.ProbeView")
        shape = tuple(np.shape(getattr(p, "linear", None)))
        if shape != (v.height, v.width, 3):
            raise PhotoError(f"photo {i} ({getattr(p, 'source', type(p).__name__)}) has shape {shape}, "
                             f"but view {i} describes a {v.width}x{v.height} RGB photo")
    return views, photos


def _with_rotation(view, rot):
    from .model import ProbeView

    return ProbeView(view.width, view.height, view.circle, view.fov_deg,
                     None if view.rim is None else np.asarray(view.rim, np.float64),
                     None if rot is None else np.asarray(rot, np.float64))


def camera_samples(view, ball, *, spp: int = 2, margin: float = 0.5):
    """:func:`~.model.ball_samples` of a view in its CAMERA frame (its own ``rotation``
    ignored): computed once per view, then rotated into the map frame as needed."""
    from .model import ball_samples

    return ball_samples(_with_rotation(view, None), ball, spp=spp, margin=margin)


def _blind_spot_pixels(samples, blind_spot_deg: float) -> np.ndarray:
    """(P,) True for the pixels whose camera-frame mirror direction (mean over the
    sub-samples) lies within ``blind_spot_deg`` of +Z: where the camera and the
    photographer appear (the reflection straight back)."""
    mean_dir = np.asarray(jnp.mean(samples.dirs, axis=1), np.float64)
    cos = mean_dir[:, 2] / np.maximum(np.linalg.norm(mean_dir, axis=-1), 1e-12)
    return cos >= math.cos(math.radians(blind_spot_deg))


def blind_spot_covered(rotations, i: int, blind_spot_deg: float = 30.0, rim_deg: float = 150.0) -> list[int]:
    """The views that see view ``i``'s blind spot cleanly: its cone (``blind_spot_deg``
    around ``R_i (0, 0, 1)``) lies outside their own blind spot and inside ``rim_deg``
    of their axis (beyond it the mirror ball compresses the directions into its rim):
    ``2 b <= angle(R_i z, R_j z) <= rim_deg - b``."""
    a = np.asarray(rotations[i], np.float64)[:, 2]
    out = []
    for j, r in enumerate(rotations):
        if j == i or r is None:
            continue
        ang = math.degrees(math.acos(float(np.clip(a @ np.asarray(r, np.float64)[:, 2], -1.0, 1.0))))
        if 2.0 * blind_spot_deg <= ang <= rim_deg - blind_spot_deg:
            out.append(j)
    return out


def _map_data(samples, view, photo, rot, exposure: float, index: int, *, model_error: float, face: int,
              drop_blind_spot: float | None = None):
    """The rows of one view in the map frame (directions ``R d``), its photo divided by
    ``exposure``; the noise model of :func:`~.fit.probe_data` for a face-``face`` map.
    ``drop_blind_spot``: leave out the pixels of the view's blind spot of that radius."""
    from .fit import ProbeData, probe_data, texel_window
    from .model import ProbeSamples

    keep = np.arange(samples.num_pixels)
    if drop_blind_spot is not None:
        keep = np.nonzero(~_blind_spot_pixels(samples, drop_blind_spot))[0]
    dirs = samples.dirs[keep]
    dirs = dirs if rot is None else rotate(jnp.asarray(rot, jnp.float32), dirs)
    smp = ProbeSamples(samples.pixel[keep], jnp.full((keep.size,), index, jnp.int32), dirs, samples.reflectance[keep])
    d = probe_data(photo, smp, model_error=model_error, window=texel_window(view.circle.r, face))
    inv = 1.0 / float(exposure)
    return ProbeData(d.samples, d.value * inv, d.sigma * inv, d.censored)


def view_rows(samples, photo, *, model_error: float = 0.1, blind_spot_deg: float = 30.0) -> ViewRows:
    """:class:`ViewRows` of one view from its :func:`camera_samples`; ``model_error`` the
    relative (log) representation error of the reference map it will be compared with.
    Pixels whose mirror direction lies within ``blind_spot_deg`` of the camera (+Z: the
    camera and the photographer) are left out: they agree between views at the wrong
    rotation (every view sees its own camera there), so they would pull toward it."""
    from .fit import probe_data

    d = probe_data(photo, samples, model_error=0.0)
    value = np.maximum(np.asarray(d.value, np.float64), 0.0)
    cen = np.asarray(d.censored)
    eps = 1e-3 * max(float(np.median(value[~cen])) if (~cen).any() else float(np.median(value)), 1e-12)
    log_sigma = np.sqrt(model_error**2 + np.square(np.asarray(d.sigma, np.float64) / (value + eps)))
    keep = np.nonzero(~_blind_spot_pixels(samples, blind_spot_deg))[0]
    rows = ViewRows(samples.dirs, samples.reflectance, jnp.asarray(np.log(value + eps), jnp.float32),
                    jnp.asarray(log_sigma, jnp.float32), d.censored, jnp.asarray(eps, jnp.float32))
    return rows.subset(keep)


def reference_map(problem, cube: CubeMap, camera_rotations=(), *, min_coverage: float = 0.25,
                  blind_spot_deg: float = 30.0) -> ReferenceMap:
    """The :class:`ReferenceMap` of a ``cube`` fitted to ``problem`` (a simple coverage rule).

    With ``c_j = sum_p A_pj`` the weight of the pixels on texel ``j`` (per channel), split
    into unclipped and clipped pixels: a texel is covered where ``c_j`` (mean over
    channels) exceeds ``min_coverage`` times its median (the rim of the ball, where
    directions are compressed, gives few pixels per texel and fails it); a covered
    channel is observed where the unclipped pixels give more than half of ``c_j``, else
    bounded.
    Both exclude the cones of ``blind_spot_deg`` around each reference camera's direction
    ``R_j (0, 0, 1)`` (``camera_rotations``: camera-to-map rotations of the views in
    ``problem``), where the camera and the photographer are. (Not the posterior std: with
    the map solve's noise model, relative to the local maximum, the sky around a lamp has
    a large std, and the lamp's edges -- what best shows where the lamp is -- would be
    left out.)
    """
    from ..maps.cubemap import texel_directions

    size = cube.size
    n = 6 * size * size
    op = problem.op
    w = np.asarray(op.vals, np.float64)  # (nnz, 3)
    rows = np.asarray(op.rows)
    cols = np.asarray(op.cols)
    clipped = np.asarray(problem.censored)[rows]  # (nnz, 3)
    cover = np.stack([np.bincount(cols, weights=w[:, c], minlength=n) for c in range(3)], -1)
    cover_clipped = np.stack([np.bincount(cols, weights=w[:, c] * clipped[:, c], minlength=n) for c in range(3)], -1)
    mean_cover = cover.mean(axis=-1)
    floor = min_coverage * float(np.median(mean_cover[mean_cover > 0])) if (mean_cover > 0).any() else np.inf
    covered = (mean_cover > floor)[:, None]
    observed = covered & (cover - cover_clipped > 0.5 * cover)
    bounded = covered & ~observed
    dirs = np.asarray(texel_directions(size), np.float64).reshape(-1, 3)
    blind = np.zeros(n, bool)
    for r in camera_rotations:
        axis = np.asarray(r, np.float64) @ np.array([0.0, 0.0, 1.0])
        blind |= dirs @ axis > math.cos(math.radians(blind_spot_deg))
    shape = (6, size, size, 3)
    return ReferenceMap(cube, (observed & ~blind[:, None]).reshape(shape), (bounded & ~blind[:, None]).reshape(shape))


def coarsen_reference(ref: ReferenceMap) -> ReferenceMap:
    """The reference at half the face size: the map area-correctly reduced
    (:func:`~envmap_jax.maps.cubemap.downsample_cube`), a parent texel observed when its
    four children are, bounded when they are all observed or bounded and it is not."""
    from ..maps.cubemap import downsample_cube

    s = ref.cube.size // 2

    def all4(m):
        return np.asarray(m, bool).reshape(6, s, 2, s, 2, 3).all(axis=(2, 4))

    observed = all4(ref.observed)
    return ReferenceMap(downsample_cube(ref.cube), observed, all4(np.asarray(ref.observed) | np.asarray(ref.bounded)) & ~observed)


# --------------------------------------------------------------------------------------
# Map solves


def _solve_map(parts, size, *, prior_weight, loss, uncertainty: bool, interpolation: str = "bilinear"):
    """Map of face ``size`` from ProbeData ``parts`` (:func:`~.fit.fit_map`; texel model
    ``interpolation``, :func:`~.model.probe_operator`), its posterior std (or None) and
    the problem."""
    from .fit import concat_data, fit_map, make_problem
    from .uncertainty import posterior_std

    data = parts[0] if len(parts) == 1 else concat_data(parts)
    prob = make_problem(data, int(size), interpolation)
    fit = fit_map(prob, prior_weight=prior_weight, loss=loss)
    # fit.problem: the problem with the relative prior's edge weights the solve used.
    std = posterior_std(fit.problem, fit.cube, fit.prior_weight, loss=loss)[0] if uncertainty else None
    return fit, std, prob


def _per_view_residuals(prob, cube, parts) -> list[dict]:
    """chi^2 per datum, median relative misfit and outlier fraction (|r| > 9 sigma, the
    pixels a robust loss sets aside) of each view's rows under the joint map."""
    from .model import apply_operator

    model = np.asarray(apply_operator(prob.op, cube.faces), np.float64)
    val = np.asarray(prob.value, np.float64)
    sig = np.asarray(prob.sigma, np.float64)
    cen = np.asarray(prob.censored)
    out, start = [], 0
    for part in parts:
        n = part.samples.num_pixels
        sl = slice(start, start + n)
        start += n
        r = (model[sl] - val[sl]) / sig[sl]
        active = (~cen[sl]) | (r < 0)
        unc = ~cen[sl]
        out.append({
            "pixels": int(n),
            "chi2_per_datum": float(np.sum(np.where(active, r * r, 0.0)) / max(int(active.sum()), 1)),
            "median_relative": float(np.median(np.abs(model[sl] - val[sl])[unc] / np.maximum(np.abs(val[sl][unc]), 1e-12))) if unc.any() else None,
            "outlier_fraction": float(np.mean(np.abs(r[unc]) > 9.0)) if unc.any() else None,
            "clipped_fraction": float(cen[sl].mean()),
        })
    return out


class MultiViewFit(NamedTuple):
    """Result of :func:`fit_views`: the joint ``map`` (CubeMap in the map frame: view 0's
    camera frame unless view 0's rotation was given), its posterior std ``uncertainty``
    (or None), per-view ``rotations`` (float64 (3, 3) camera-to-map) and ``exposures``
    (scale of each photo relative to view 0's), and the ``report`` (JSON-serialisable)."""

    map: CubeMap
    uncertainty: CubeMap | None
    rotations: list
    exposures: list
    report: dict


_ESTIMATE_MODES = ("auto", "refine", "none")


def _resolve_inputs(views, rotations, exposures, rotation_hints, estimate):
    """Known rotations (float64, checked) or None per view, known exposures or None, hints."""
    n = len(views)
    if estimate not in _ESTIMATE_MODES:
        raise ValueError(f"unknown estimate {estimate!r}; use one of {_ESTIMATE_MODES}")
    lists = {}
    for name, given in (("rotations", rotations), ("exposures", exposures), ("rotation_hints", rotation_hints)):
        lst = [None] * n if given is None else list(given)
        if len(lst) != n:
            raise PhotoError(f"{len(lst)} {name} for {n} views: give one entry (or None) per view")
        lists[name] = lst
    rots = []
    for i, r in enumerate(lists["rotations"]):
        r = r if r is not None else views[i].rotation
        rots.append(None if r is None else check_rotation(r, f"rotation of view {i}"))
    if rots[0] is None:
        rots[0] = np.eye(3)
    hints = [None if h is None else check_rotation(h, f"rotation hint of view {i}") for i, h in enumerate(lists["rotation_hints"])]
    exps = []
    for i, s in enumerate(lists["exposures"]):
        if s is not None and not (float(s) > 0 and math.isfinite(float(s))):
            raise PhotoError(f"exposure of view {i} must be positive and finite; got {s}")
        exps.append(None if s is None else float(s))
    if exps[0] is None:
        exps[0] = 1.0
    if estimate == "none":
        missing = [i for i in range(n) if rots[i] is None]
        if missing:
            raise CameraError(f"estimate='none' needs every view's rotation; views {missing} have none")
        exps = [1.0 if s is None else s for s in exps]
    return rots, exps, hints


def fit_views(
    views,
    photos,
    ball="chrome",
    *,
    rotations=None,
    exposures=None,
    estimate: str = "auto",
    rotation_hints=None,
    hint_radius_deg: float = 30.0,
    search: str = "so3",
    grid_size: int = 4096,
    size: int = 16,
    coarse_size: int = 8,
    prior_weight: float | str = "auto",
    reference_prior_weight: float = 1e-2,
    loss: str = "huber",
    rotation_loss: str = "cauchy",
    model_error: float = 0.02,
    rotation_model_error: float = 0.1,
    spp: int = 2,
    margin: float = 0.5,
    rounds: int = 1,
    polish_size: int | str | None = "auto",
    min_overlap: float = 0.1,
    blind_spot_deg: float = 30.0,
    mask_blind_spots: bool = True,
    observed_threshold: float = 0.1,
    uncertainty: bool = True,
    interpolation: str = "bilinear",
) -> MultiViewFit:
    """One environment map from several photos of one ball (module doc).

    ``views``: :class:`~.model.ProbeView` per photo (each its own size, outline, camera);
    ``photos``: :class:`~.photo.Photo` per view (linear). ``ball``: material of the ball
    (one ball: the same for all views). ``rotations``: None or one entry per view, each a
    (3, 3) camera-to-map rotation or None (unknown; a view's own ``rotation`` counts as
    given; view 0 defaults to the identity). ``exposures``: None or one scale per view
    (None entries are estimated; view 0's is 1 unless given).

    ``estimate``: ``"auto"`` estimates the unknown rotations (coarse search, then LM)
    and the unknown exposures; ``"refine"`` also refines the given rotations of views
    1.. from where they are (no search); ``"none"`` estimates nothing (every rotation must
    be given; unknown exposures are 1). ``rotation_hints``: optional per-view rough
    rotations that restrict the search to ``hint_radius_deg`` around them.
    ``search``/``grid_size``: the coarse search (:func:`so3_grid` or :func:`yaw_grid`).
    ``size``: face of the joint map; ``coarse_size``: face of the search's reference.
    ``prior_weight``: of the joint solve (``"auto"``: discrepancy principle);
    ``reference_prior_weight``: of the reference solves (fixed: cheaper, and a coarse
    map cannot reach chi^2 = N anyway). ``loss``: robust loss of the map solves
    (``"huber"`` lets a clean view out-vote another's photographer); ``rotation_loss``:
    of the rotation solves. ``model_error``: relative noise added for the map solves
    (:func:`~.fit.probe_data`); ``rotation_model_error``: for the rotation solves against
    a reference map. ``rounds``: leave-one-out refinement rounds at face ``size`` (three
    views or more). ``polish_size``: face of the references of a last LM refinement of
    the estimated rotations (``"auto"``: ``2 size``; None: none).
    ``blind_spot_deg``: the cone around each camera's own direction (the camera and the
    photographer) left out of the rotation solves, and, with ``mask_blind_spots``, out of
    the map solves wherever another view sees it cleanly (:func:`blind_spot_covered`).
    ``min_overlap``: least fraction of a view's pixels that must fall on directions the
    reference determines. ``interpolation``: texel model of the joint map
    (:func:`~.model.probe_operator`; the references and the rotation solves, which
    differentiate through the lookup, stay bilinear).

    Raises :class:`~envmap_jax.errors.PhotoError` (counts or sizes do not match),
    :class:`~envmap_jax.errors.CameraError` (a rotation that is not one),
    :class:`ViewOverlapError` (views that share too few directions) or
    :class:`~envmap_jax.errors.ConvergenceError`.
    """
    from .model import parse_ball

    t_start = time.perf_counter()
    views, photos = _check_inputs(views, photos)
    n = len(views)
    rots, exps, hints = _resolve_inputs(views, rotations, exposures, rotation_hints, estimate)
    known_rot = [r is not None for r in rots]
    known_exp = [s is not None for s in exps]
    ball_obj = parse_ball(ball)
    cam = [camera_samples(v, ball_obj, spp=int(spp), margin=float(margin)) for v in views]
    rkw = {"model_error": rotation_model_error, "blind_spot_deg": blind_spot_deg}
    report: dict[str, Any] = {
        "views": n, "estimate": estimate, "face_size": int(size), "coarse_size": int(coarse_size),
        "polish_size": polish_size, "loss": loss,
        "rotation_loss": rotation_loss, "photos": [p.source for p in photos], "blind_spot_deg": blind_spot_deg,
        "interpolation": interpolation,
        "given": {"rotations": known_rot, "exposures": known_exp},
    }
    per_view: list[dict] = [{"rotation_source": "given" if known_rot[i] else "estimated",
                             "exposure_source": "given" if known_exp[i] else "estimated"} for i in range(n)]
    timing: dict[str, float] = {}
    need_rot = [] if estimate == "none" else [i for i in range(1, n) if not known_rot[i] or estimate == "refine"]
    need_exp = [] if estimate == "none" else [i for i in range(1, n) if not known_exp[i]]
    for i in need_rot:
        per_view[i]["rotation_source"] = "refined" if known_rot[i] else "estimated"

    def masked(i, members):
        """The blind-spot radius to leave out of view ``i``'s rows, or None (kept: no other
        member sees it cleanly, or masking is off)."""
        if not mask_blind_spots or rots[i] is None:
            return None
        others = [rots[j] if j in members else None for j in range(n)]
        others[i] = rots[i]
        return blind_spot_deg if blind_spot_covered(others, i, blind_spot_deg) else None

    def reference(members, face):
        """Map (fixed prior weight) of views ``members`` at their current estimates."""
        parts = [_map_data(cam[j], views[j], photos[j], rots[j], exps[j], k, model_error=model_error, face=face,
                           drop_blind_spot=masked(j, members)) for k, j in enumerate(members)]
        # Least squares (one solve, not two): the photographer, the one outlier that
        # matters, is left out of the comparison by the blind spot.
        fit_r, _, prob_r = _solve_map(parts, face, prior_weight=reference_prior_weight, loss="l2", uncertainty=False)
        return reference_map(prob_r, fit_r.cube, [rots[j] for j in members], blind_spot_deg=blind_spot_deg)

    def record(i, stage, est, ref, **extra):
        per_view[i].setdefault("stages", []).append({
            "stage": stage, "rotation_angle_deg": rotation_angle_deg(rots[0], est.rotation), "exposure": est.exposure,
            "misfit": est.misfit, "overlap": est.overlap, "steps": est.steps, "passes": est.passes,
            "last_change_deg": est.last_change_deg, "reference_observed_fraction": float(ref.observed.mean()),
            "reference_bounded_fraction": float(ref.bounded.mean()), **extra})

    def against_others(i, face, stage, fix_rotation):
        """Refine view ``i``'s rotation (unless fixed) and exposure against the map of all
        the other views at face ``face``."""
        members = [j for j in range(n) if j != i]
        ref = reference(members, face)
        est = refine_rotation(rows[i], ref, rots[i], fix_rotation=fix_rotation, loss=rotation_loss,
                              log_exposure=math.log(exps[i]))
        if est.overlap < min_overlap:
            raise ViewOverlapError(f"view {i} overlaps views {members} on only {est.overlap:.1%} of its pixels")
        if not fix_rotation:
            rots[i] = est.rotation
        if not known_exp[i]:
            exps[i] = est.exposure
        record(i, stage, est, ref, reference_views=members)

    # Stage 1: view 0 alone as the reference (coarse for the search, fine for the LM).
    t0 = time.perf_counter()
    todo = sorted(set(need_rot) | set(need_exp))
    rows = {i: view_rows(cam[i], photos[i], **rkw) for i in todo}
    if todo:
        ref_f = reference([0], size)
        searched = [i for i in need_rot if not known_rot[i]]
        ref_c = None
        if searched:
            ratio = size // coarse_size
            if size % coarse_size == 0 and ratio >= 1 and ratio & (ratio - 1) == 0:
                # The fine reference reduced: as good for a search as a coarse solve, and free.
                ref_c = ref_f
                while ref_c.cube.size > coarse_size:
                    ref_c = coarsen_reference(ref_c)
            else:
                ref_c = reference([0], coarse_size)
        for i in todo:
            if i in searched:
                est, info = estimate_rotation(rows[i], ref_c, ref_f, search=search, rotation_hint=hints[i],
                                              hint_radius_deg=hint_radius_deg, grid_size=grid_size,
                                              min_overlap=min_overlap, loss=rotation_loss, view_name=f"view {i}")
                per_view[i]["search"] = info
            else:  # a given rotation: refined from where it is, or held (exposure only)
                est = refine_rotation(rows[i], ref_f, rots[i], fix_rotation=i not in need_rot, loss=rotation_loss,
                                      log_exposure=None if exps[i] is None else math.log(exps[i]))
            if est.overlap < min_overlap:
                what = "rotation" if i in need_rot else "exposure"
                raise ViewOverlapError(
                    f"view {i} overlaps view 0 on only {est.overlap:.1%} of its pixels (at least {min_overlap:.0%} "
                    f"needed to estimate its {what}); take the photos closer together")
            if i in need_rot:
                rots[i] = est.rotation
            if not known_exp[i]:
                exps[i] = est.exposure
            record(i, "against view 0", est, ref_f)
    timing["view0_reference"] = time.perf_counter() - t0

    # Stage 2: leave-one-out rounds (three views or more: with two, the other view IS view 0).
    t0 = time.perf_counter()
    for rnd in range(int(rounds) if n > 2 else 0):
        for i in todo:
            against_others(i, size, f"leave-one-out round {rnd + 1}", fix_rotation=i not in need_rot)
    timing["rounds"] = time.perf_counter() - t0

    # Stage 3: the rotations polished against finer references (the misfit against a
    # face-S map is biased by what a face-S map cannot represent: measured on 128 px
    # photos of the procedural sky, 0.39-0.41 degrees at face 16, 0.21-0.25 after a
    # face-32 polish).
    t0 = time.perf_counter()
    fine = 2 * int(size) if polish_size == "auto" else (None if polish_size is None else int(polish_size))
    polish = [i for i in need_rot] if fine is not None and fine > size else []
    for i in polish:
        against_others(i, fine, f"polish at face {fine}", fix_rotation=False)
    timing["polish"] = time.perf_counter() - t0

    # Stage 4: the joint map.
    t0 = time.perf_counter()
    exps = [1.0 if s is None else s for s in exps]
    parts = [_map_data(cam[i], views[i], photos[i], rots[i], exps[i], i, model_error=model_error, face=size,
                       drop_blind_spot=masked(i, range(n))) for i in range(n)]
    report["blind_spots_masked"] = [masked(i, range(n)) is not None for i in range(n)]
    fit, std, prob = _solve_map(parts, size, prior_weight=prior_weight, loss=loss, uncertainty=uncertainty,
                                interpolation=interpolation)
    timing["joint"] = time.perf_counter() - t0
    residuals = _per_view_residuals(prob, fit.cube, parts)
    for i in range(n):
        per_view[i].update({
            "rotation": np.asarray(rots[i]).tolist(), "rotation_angle_deg": rotation_angle_deg(rots[0], rots[i]),
            "axis_angle_deg": np.degrees(axis_angle_from_rotation(np.asarray(rots[0]).T @ rots[i])).tolist(),
            "exposure": exps[i], "residual": residuals[i]})
    report["per_view"] = per_view
    observed = None
    if std is not None:
        from .evaluate import observed_texels

        observed = float(observed_texels(np.asarray(std.faces), np.asarray(fit.cube.faces), observed_threshold).mean())
    report["joint"] = {"prior_weight": fit.prior_weight, "rule": fit.rule, "iterations": fit.steps, "solves": fit.solves,
                       "converged": fit.converged, "observed_fraction": observed}
    timing["total"] = time.perf_counter() - t_start
    report["time_s"] = timing
    return MultiViewFit(fit.cube, std, [np.asarray(r) for r in rots], [float(s) for s in exps], report)
