"""One view of the ball aligned to a reference map: its rotation and exposure.

Frames. View ``i`` maps its camera-frame mirror directions ``d`` into the map frame by
``R_i d`` (camera-to-map). The misfit of photo ``i`` against ``s A_i(R) x_ref`` is taken in
the LOG domain, ``r = (log(s m + eps) - log(y + eps)) / sigma_log`` (:class:`ViewRows`: lamp
edges count as much as dim walls), one-sided where the photo is clipped (``min(r, 0)``) and
where the reference is only a bound (``max(r, 0)``), robust (Cauchy), averaged over the
pixels whose every sub-sample's four bilinear taps are classed (:func:`reference_map`:
observed, bounded or neither), leaving out the view's own blind spot (the camera and the
photographer at the ball's centre): ``E(R, s) = mean_{p in O(R)} rho(r_p)``.

The misfit is multimodal (a sky looks alike in many directions): :func:`estimate_rotation`
scores a near-uniform grid of rotations (:mod:`.rotations`) on a coarse reference, ``s`` in
closed form for each (the median of ``log y - log m``), then refines the best by
Levenberg-Marquardt on ``(w, log s)``, ``R = exp([w]_x) R_0``, differentiating through the
seamless bilinear cube lookup (:func:`refine_rotation`), coarse to fine, with local grids
and restarts a fraction of a texel away to escape shallow minima.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..errors import ConvergenceError
from ..maps.cubemap import CubeMap, PaddedCube, downsample_cube, lookup_cube, pad_cube, texel_directions
from ..maps.sphere import rotate
from .data import probe_data
from .problem import robust_residual
from .rotations import check_rotation, local_grid, rotation_angle_deg, rotation_from_axis_angle, so3_grid, yaw_grid
from .solvers import SolverSpec, least_squares_solver

class ViewOverlapError(ConvergenceError):
    """Two views share too few directions to relate them (rotation or exposure)."""

# Residuals are in noise units and the parameters are radians and log-exposure: the RMS
# tests stop when a step changes them by ~1e-6 (far below the attainable accuracy). Each
# damped step by SmallDenseLeastSquares (four columns).
_REFINE_SOLVER = SolverSpec(method="lm", linear="small_dense", rtol=1e-6, atol=1e-6)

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
    rot = rotation_from_axis_angle(params[:3]) @ args.base
    model, _ = _model_and_overlap(rot, args.rows, args.ref)
    r = robust_residual(_whitened(model, params[3], args.rows, args.lower), cfg.loss, cfg.delta)
    return r * args.used


@functools.partial(jax.jit, static_argnames=("cfg", "max_steps", "fix_rotation"))
def _refine_jit(params0, args: _RefineArgs, cfg: _MisfitConfig, max_steps: int, fix_rotation: bool):
    if fix_rotation:
        # The exposure alone: a one-parameter LM on log s (the rotation is known).
        def fn(log_s, a):
            return _refine_residuals(jnp.concatenate([jnp.zeros(3, params0.dtype), log_s[None]]), a, cfg)

        sol = optx.least_squares(fn, least_squares_solver(_REFINE_SOLVER), params0[3], args, max_steps=max_steps, throw=False)
        value = jnp.concatenate([jnp.zeros(3, params0.dtype), sol.value[None]])
    else:
        fn = lambda p, a: _refine_residuals(p, a, cfg)  # noqa: E731
        sol = optx.least_squares(fn, least_squares_solver(_REFINE_SOLVER), params0, args, max_steps=max_steps, throw=False)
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

def blind_spot_pixels(samples, blind_spot_deg: float) -> np.ndarray:
    """(P,) True for the pixels whose camera-frame mirror direction (mean over the
    sub-samples) lies within ``blind_spot_deg`` of +Z: where the camera and the
    photographer appear (the reflection straight back)."""
    mean_dir = np.asarray(jnp.mean(samples.dirs, axis=1), np.float64)
    cos = mean_dir[:, 2] / np.maximum(np.linalg.norm(mean_dir, axis=-1), 1e-12)
    return cos >= math.cos(math.radians(blind_spot_deg))


def view_rows(samples, photo, *, model_error: float = 0.1, blind_spot_deg: float = 30.0) -> ViewRows:
    """:class:`ViewRows` of one view from its :func:`camera_samples`; ``model_error`` the
    relative (log) representation error of the reference map it will be compared with.
    Pixels whose mirror direction lies within ``blind_spot_deg`` of the camera (+Z: the
    camera and the photographer) are left out: they agree between views at the wrong
    rotation (every view sees its own camera there), so they would pull toward it."""
    d = probe_data(photo, samples, model_error=0.0)
    value = np.maximum(np.asarray(d.value, np.float64), 0.0)
    cen = np.asarray(d.censored)
    eps = 1e-3 * max(float(np.median(value[~cen])) if (~cen).any() else float(np.median(value)), 1e-12)
    log_sigma = np.sqrt(model_error**2 + np.square(np.asarray(d.sigma, np.float64) / (value + eps)))
    keep = np.nonzero(~blind_spot_pixels(samples, blind_spot_deg))[0]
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
    s = ref.cube.size // 2

    def all4(m):
        return np.asarray(m, bool).reshape(6, s, 2, s, 2, 3).all(axis=(2, 4))

    observed = all4(ref.observed)
    return ReferenceMap(downsample_cube(ref.cube), observed, all4(np.asarray(ref.observed) | np.asarray(ref.bounded)) & ~observed)
