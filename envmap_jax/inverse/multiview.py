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

The joint problem is the single-view one (:mod:`.solve`) with the rows of every view,
each view's photo divided by its exposure scale ``s_i`` (``s_0 = 1``; photos of one
ball may differ in exposure):

    y_i ~ s_i A_i(R_i) x,        A_i(R) x = mean_k F(cos_ik) L_x(R d_ik)     (linear in x)

Estimation of ``(R_i, s_i)`` for ``i >= 1`` (rotations and exposures not given):

1. Reference: view 0 alone, fitted by :func:`~.solve.fit_map` at the final face (least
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
the noise model of :func:`~.data.probe_data` scales with the local maximum, so the
photographer's dark pixels carry a smaller noise and outweigh the other view's bright
ones. So each view's blind spot is left out of the map solves wherever another view sees
it cleanly (``mask_blind_spots``, :func:`blind_spot_covered`; Debevec's two-view recipe):
the error there becomes 0.068.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..errors import CameraError, PhotoError
from ..maps.cubemap import CubeMap
from ..maps.sphere import rotate
from .alignment import (
    ViewOverlapError,
    blind_spot_pixels,
    coarsen_reference,
    estimate_rotation,
    reference_map,
    refine_rotation,
    view_rows,
)
from .config import DEFAULTS
from .data import ProbeData, concat_data, probe_data
from .model import ProbeView, parse_ball
from .operator import apply_operator
from .problem import make_problem
from .resolution import texel_window
from .rotations import axis_angle_from_rotation, check_rotation, rotation_angle_deg
from .samples import ProbeSamples, ball_samples
from .solve import fit_map
from .uncertainty import observed_texels, posterior_std

def _check_inputs(views, photos):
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
    return ProbeView(view.width, view.height, view.circle, view.fov_deg,
                     None if view.rim is None else np.asarray(view.rim, np.float64),
                     None if rot is None else np.asarray(rot, np.float64))


def camera_samples(view, ball, *, spp: int = 2, margin: float = 0.5):
    """:func:`~.samples.ball_samples` of a view in its CAMERA frame (its own ``rotation``
    ignored): computed once per view, then rotated into the map frame as needed."""
    return ball_samples(_with_rotation(view, None), ball, spp=spp, margin=margin)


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
    ``exposure``; the noise model of :func:`~.data.probe_data` for a face-``face`` map.
    ``drop_blind_spot``: leave out the pixels of the view's blind spot of that radius."""
    keep = np.arange(samples.num_pixels)
    if drop_blind_spot is not None:
        keep = np.nonzero(~blind_spot_pixels(samples, drop_blind_spot))[0]
    dirs = samples.dirs[keep]
    dirs = dirs if rot is None else rotate(jnp.asarray(rot, jnp.float32), dirs)
    smp = ProbeSamples(samples.pixel[keep], jnp.full((keep.size,), index, jnp.int32), dirs, samples.reflectance[keep])
    d = probe_data(photo, smp, model_error=model_error, window=texel_window(view.circle.r, face))
    inv = 1.0 / float(exposure)
    return ProbeData(d.samples, d.value * inv, d.sigma * inv, d.censored)


def _solve_map(parts, size, *, prior_weight, loss, uncertainty: bool, interpolation: str = "bilinear"):
    """Map of face ``size`` from ProbeData ``parts`` (:func:`~.solve.fit_map`; texel model
    ``interpolation``, :func:`~.operator.probe_operator`), its posterior std (or None) and
    the problem."""
    data = parts[0] if len(parts) == 1 else concat_data(parts)
    prob = make_problem(data, int(size), interpolation)
    fit = fit_map(prob, prior_weight=prior_weight, loss=loss)
    # fit.problem: the problem with the relative prior's edge weights the solve used.
    std = posterior_std(fit.problem, fit.cube, fit.prior_weight, loss=loss)[0] if uncertainty else None
    return fit, std, prob


def _per_view_residuals(prob, cube, parts) -> list[dict]:
    """chi^2 per datum, median relative misfit and outlier fraction (|r| > 9 sigma, the
    pixels a robust loss sets aside) of each view's rows under the joint map."""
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
    prior_weight: float | str = DEFAULTS.prior_weight,
    reference_prior_weight: float = 1e-2,
    loss: str = DEFAULTS.data_loss,
    rotation_loss: str = "cauchy",
    model_error: float = DEFAULTS.provisional_model_error,
    rotation_model_error: float = 0.1,
    spp: int = DEFAULTS.spp,
    margin: float = 0.5,
    rounds: int = 1,
    polish_size: int | str | None = "auto",
    min_overlap: float = 0.1,
    blind_spot_deg: float = 30.0,
    mask_blind_spots: bool = True,
    observed_threshold: float = 0.1,
    uncertainty: bool = DEFAULTS.uncertainty,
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
    map cannot reach chi^2 = N anyway). ``loss``: loss of the map solves (the
    blind spots are masked, so least squares by default); ``rotation_loss``:
    of the rotation solves. ``model_error``: relative noise added for the map solves
    (:func:`~.data.probe_data`); ``rotation_model_error``: for the rotation solves against
    a reference map. ``rounds``: leave-one-out refinement rounds at face ``size`` (three
    views or more). ``polish_size``: face of the references of a last LM refinement of
    the estimated rotations (``"auto"``: ``2 size``; None: none).
    ``blind_spot_deg``: the cone around each camera's own direction (the camera and the
    photographer) left out of the rotation solves, and, with ``mask_blind_spots``, out of
    the map solves wherever another view sees it cleanly (:func:`blind_spot_covered`).
    ``min_overlap``: least fraction of a view's pixels that must fall on directions the
    reference determines. ``interpolation``: texel model of the joint map
    (:func:`~.operator.probe_operator`; the references and the rotation solves, which
    differentiate through the lookup, stay bilinear).

    Raises :class:`~envmap_jax.errors.PhotoError` (counts or sizes do not match),
    :class:`~envmap_jax.errors.CameraError` (a rotation that is not one),
    :class:`ViewOverlapError` (views that share too few directions) or
    :class:`~envmap_jax.errors.ConvergenceError`.
    """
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
        observed = float(observed_texels(np.asarray(std.faces), np.asarray(fit.cube.faces), observed_threshold).mean())
    report["joint"] = {"prior_weight": fit.prior_weight, "rule": fit.rule, "iterations": fit.steps, "solves": fit.solves,
                       "converged": fit.converged, "observed_fraction": observed}
    timing["total"] = time.perf_counter() - t_start
    report["time_s"] = timing
    return MultiViewFit(fit.cube, std, [np.asarray(r) for r in rots], [float(s) for s in exps], report)
