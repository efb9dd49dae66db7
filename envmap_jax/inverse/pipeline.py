"""The whole pipeline: photos of a shiny ball -> HDR environment map, uncertainty, report.

:func:`fit_probe` reads as its stages: load the photos (merge brackets) -> locate the ball
(detect or take the outline; the camera) -> choose the model (the ball's roughness, the
texel model, the face size from the data) -> the data (values, noise, censoring) -> solve
(the prior weight chosen) -> uncertainty -> report (:class:`~.report.FitReport`). Several
views go through :func:`~.multiview.fit_views` between the same first and last stages.

Face size (:func:`choose_face`). Over the last three of ``FitConfig.face_sizes`` up to
the largest face the data allow (at least ``min_pixels_per_texel`` ball pixels per texel,
and for a rough ball at most what its lobe passes, :func:`~.resolution.glossy_face_size`),
each level's least-smoothed map is scored by generalised cross-validation against one
noise model (the finest level's),

    GCV(S) = N chi^2(S) / (N - dof(S))^2,     dof(S) = the texel channels the pixels see,

(the effective number of parameters of a least-smoothed fit, where every observed texel
is fitted). GCV falls while a finer face explains more of the photo than it adds freedom,
and rises once the extra texels only fit noise. A finer face is kept only where it lowers
GCV by at least ``_FACE_MIN_GAIN`` against the next coarser one. The search starts at
the two finest levels (the coarser's map warm-starts the finer) and steps down while
the finer of a pair does not pay, so a photo sharp enough for the finest face costs two
levels, not three. The levels are in the report.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..errors import MaterialError, PhotoError
from ..maps.cubemap import CubeMap
from .config import DEFAULTS, FitConfig
from .data import ProbeData, probe_data
from .detect import Ellipse, detect_sphere, fit_ellipse
from .model import Ball, ProbeView, SphereCircle, parse_ball, sphere_centre, sphere_outline
from .multiview import fit_views
from .noise_level import bright_rows, estimate_noise_level
from .operator import apply_operator, probe_operator
from .parametric import cube_size_for, describe, fit_parametric, render_parametric, select_parametric
from .parametric import to_cube as parametric_cube
from .grey_ball import GreyBall, clipped_lights, clipped_message, fit_clipped_powers, grey_ball_rows
from .photo import BracketMerge, Photo, downsample_photo, load_photo, merge_exposures
from .problem import Problem, make_problem
from .report import FaceChoice, FaceLevel, FitReport, PriorWeightChoice, ResidualSummary, SolveSummary
from .resolution import choose_cube_size, glossy_face_size, texel_window
from .roughness import fit_roughness
from .samples import ProbeSamples, ball_samples
from .solve import fit_map
from .uncertainty import coarse_posterior_std, posterior_std


class FitResult(NamedTuple):
    """Result of :func:`fit_probe`: ``map`` (CubeMap, camera frame: +Z toward the camera,
    +Y up; docs/conventions.md), ``uncertainty`` (CubeMap of per-texel std, same units, or
    None), ``residual`` (H, W, 3) model minus photo on the used ball pixels (NaN elsewhere;
    at the working resolution; a list of them for several views), ``report``
    (:class:`~.report.FitReport`; ``report.to_dict()`` is its JSON)."""

    map: CubeMap
    uncertainty: CubeMap | None
    residual: np.ndarray | list
    report: FitReport


# --------------------------------------------------------------------------------------
# Load


def load_photos(photos, config: FitConfig) -> list[Photo]:
    """Each entry of ``photos`` (a path or a :class:`~.photo.Photo`, or a list of them) as
    a Photo; paths are read with the config's response and clip level."""
    plist = list(photos) if isinstance(photos, (list, tuple)) else [photos]
    if not plist:
        raise PhotoError("no photo given")
    out = []
    for p in plist:
        if isinstance(p, Photo):
            out.append(p)
        elif isinstance(p, (str, bytes)) or hasattr(p, "__fspath__"):
            out.append(load_photo(p, response=config.response, clip_level=config.clip_level))
        else:
            raise PhotoError(f"cannot use {type(p).__name__} as a photo: give a path or an envmap_jax.inverse.Photo")
    for ph in out:
        if bool(np.all(np.asarray(ph.clipped))):
            raise PhotoError(f"every pixel of {ph.source} is clipped: there is nothing to fit (use a shorter exposure)")
    return out


def one_view(loaded: list[Photo], exposure_times=None) -> tuple[Photo, BracketMerge | None]:
    """The photo of one view: the only one, or the brackets merged
    (:func:`~.photo.merge_exposures`: registered onto one outline when their sizes differ,
    exposure times given, from EXIF when it fits the pixels, else measured; the camera's
    response recovered), and the merge's record (None for a single photo)."""
    if len(loaded) == 1:
        if exposure_times is not None and len(list(exposure_times)) != 1:
            raise PhotoError(f"{len(list(exposure_times))} exposure times for 1 photo")
        return loaded[0], None
    merged = merge_exposures(loaded, exposure_times)
    if bool(np.all(np.asarray(merged.photo.clipped))):
        raise PhotoError(f"every pixel of {merged.photo.source} is clipped: there is nothing to fit (use a shorter exposure)")
    return merged.photo, merged


# --------------------------------------------------------------------------------------
# Locate


class Located(NamedTuple):
    """The ball found in a photo: the working photo (box-reduced by ``factor``), its
    :class:`~.model.ProbeView`, the outline's record for the report, the camera's
    description, and the detection (None for a given outline)."""

    work: Photo
    view: ProbeView
    sphere: dict
    camera: str
    factor: int
    detection: object


def locate(photo: Photo, sphere, fov, orthographic, rotation, max_radius: int, *, index: int | None = None,
           detection=None) -> Located:
    """The ball in ``photo``: detected (``sphere="auto"``; an earlier ``detection`` reused)
    or given as ``(cx, cy, r)`` pixels; the camera (field of view given, from EXIF, or
    orthographic); the working photo, box-reduced so the ball's radius is at most
    ``max_radius`` pixels."""
    where = "" if index is None else f" (view {index}, {photo.source})"
    if isinstance(sphere, str):
        if sphere != "auto":
            raise ValueError(f"sphere must be 'auto' or (cx, cy, r); got {sphere!r}")
        if detection is None:
            detection = detect_sphere(np.asarray(photo.linear), linear=True)
        circle = detection.circle
        sph = {"source": "detected", **detection.to_dict()}
    else:
        vals = tuple(float(v) for v in sphere)
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals) or vals[2] <= 0:
            raise ValueError(f"sphere must be (cx, cy, r) with r > 0{where}; got {sphere!r}")
        circle = SphereCircle(*vals)
        sph = {"source": "given", "cx": circle.cx, "cy": circle.cy, "r": circle.r}
    fov_source = "given"
    if fov is None and not orthographic and photo.fov_deg is not None:
        fov, fov_source = float(photo.fov_deg), "EXIF"
    if orthographic is None:
        orthographic = fov is None
    if not orthographic and fov is None:
        raise ValueError(f"a perspective fit needs the field of view (fov){where}; the photo's EXIF does not give it")
    factor = max(1, int(math.ceil(circle.r / max_radius)))
    work = downsample_photo(photo, factor)
    sc = 1.0 / factor
    wcircle = SphereCircle(float(circle.cx) * sc, float(circle.cy) * sc, float(circle.r) * sc)
    rim = None if detection is None else np.asarray(detection.rim, np.float64) * sc
    view = ProbeView(int(work.width), int(work.height), wcircle, None if orthographic else float(fov), rim,
                     None if rotation is None else np.asarray(rotation, np.float64))
    if detection is not None and not orthographic:
        # The perspective model places the ball by the tangent cone through the detected rim
        # (model.sphere_centre): its outline is the ellipse the camera allows (the major axis
        # toward the principal point, the eccentricity set by the angle off axis), reported
        # beside the free ellipse the detector fits without the camera.
        pts = sphere_outline(np.asarray(sphere_centre(view)), float(fov), view.width, view.height, 360) * factor
        el = fit_ellipse(pts)
        sph["outline_under_camera"] = None if el is None else dict(zip(Ellipse._fields, (float(v) for v in el)))
    why = photo.camera_reason
    camera = (f"orthographic ({why})" if why and fov is None else "orthographic") if orthographic \
        else f"perspective fov {float(fov):.4g} deg ({fov_source})"
    return Located(work, view, {**sph, "working_downsample": factor, "photo_size": [photo.width, photo.height]},
                   camera, factor, detection)


# A fitted roughness is searched on a ball of at most this radius (its face-16 coarse maps
# need ~2000 pixels, and each pixel costs 128 lobe samples per candidate); the photo is
# then reduced for the roughness found.
_ROUGHNESS_RADIUS = 64


def working_radius(roughness: float, config: FitConfig) -> int:
    """Ball radius (pixels) of the working photo: ``max_radius`` for a smooth ball; for a
    rough one, twice what gives ``pixels_per_texel`` pixels per texel of the face its lobe
    supports (:func:`~.resolution.glossy_face_size`; the ball covers ``pi r^2`` pixels,
    the map ``6 S^2`` texels): finer pixels add no detail the lobe passes, and each costs
    ``lobe samples x 4`` operator entries."""
    if roughness == 0:
        return config.max_radius
    face = glossy_face_size(roughness)
    need = math.sqrt(6.0 * face * face * config.pixels_per_texel / math.pi)
    return int(min(config.max_radius, max(16, math.ceil(2.0 * need))))


def resolve_roughness(ball: Ball, roughness, loc: Located) -> tuple[Ball, dict]:
    """The ball with its roughness: its own (``roughness`` None), given, or fitted
    (``"fit"``: :func:`~.roughness.fit_roughness`), and the record of where it came from."""
    if roughness is None:
        return ball, {"value": ball.roughness, "source": "ball"}
    if roughness == "fit":
        rf = fit_roughness(loc.work, loc.view, ball)
        return ball.with_roughness(rf.roughness), {
            "value": rf.roughness, "source": "fitted (roughest ball with chi2/N <= the noise level)",
            "level": rf.level, "face_size": rf.face_size, "curve": rf.curve.tolist(), "time_s": rf.time_s}
    return ball.with_roughness(float(roughness)), {"value": float(roughness), "source": "given"}


# --------------------------------------------------------------------------------------
# Choose the model


_PEAK_RATIO_AREA = 100.0


def choose_interpolation(lin: np.ndarray, cen: np.ndarray, requested: str) -> tuple[str, str]:
    """``"area"`` when the ball's brightest unclipped pixel (mean of RGB) exceeds
    ``_PEAK_RATIO_AREA`` times the median or any pixel is clipped (a source brighter than
    the photo records: texel means keep its power), else ``"bilinear"`` (a smooth map is
    better served by the smooth model); a requested mode passes through."""
    if requested != "auto":
        return requested, "given"
    lum = lin.mean(axis=-1)
    ok = ~cen.any(axis=-1)
    ratio = float(lum[ok].max() / max(float(np.median(lum[ok])), 1e-30)) if ok.any() else math.inf
    if cen.any() or ratio > _PEAK_RATIO_AREA:
        why = f"{float(cen.mean()):.2%} clipped" if cen.any() else f"peak / median {ratio:.3g} > {_PEAK_RATIO_AREA:g}"
        return "area", f"auto: a bright source ({why}): texel means, power kept"
    return "bilinear", f"auto: no bright source (peak / median {ratio:.3g} <= {_PEAK_RATIO_AREA:g})"


def face_cap(ball: Ball, num_pixels: int, config: FitConfig) -> tuple[int, str]:
    """The largest face the data allow: a power of two with at least
    ``min_pixels_per_texel`` ball pixels per texel, within ``face_sizes``, and for a rough
    ball at most what its lobe passes (``S <= 0.80 / alpha``)."""
    ppt = config.min_pixels_per_texel
    top = max(config.face_sizes)
    cap = choose_cube_size(num_pixels, ppt, minimum=min(config.face_sizes), maximum=top)
    rule = f">= {ppt:g} ball pixels per texel"
    if ball.roughness > 0:
        cap = glossy_face_size(ball.roughness, num_pixels, pixels_per_texel=ppt, minimum=min(config.face_sizes),
                               maximum=top)
        rule += f", and at most what a GGX lobe of roughness {ball.roughness:.3g} passes (S <= 0.80 / alpha)"
    return int(cap), rule


# A finer face is kept only where it lowers GCV by at least this fraction against the
# next coarser (a finer face costs a compilation and a larger solve).
_FACE_MIN_GAIN = 0.1
_FACE_LEVELS = 3


def _upsample(faces: np.ndarray, size: int) -> np.ndarray:
    """A face-``s`` map as a face-``size`` one (``size / s`` a power of two): each texel
    copied onto the finer texels it covers (same face orientation)."""
    k = size // faces.shape[1]
    return np.repeat(np.repeat(np.asarray(faces), k, axis=1), k, axis=2)


class FaceSearch(NamedTuple):
    """:func:`choose_face`'s result: the face, its rule and levels for the report, the
    problem at that face and its least-smoothed map (the warm start of the final solve)."""

    choice: FaceChoice
    problem: Problem
    samples: ProbeSamples
    data: ProbeData
    start: CubeMap | None
    floor_misfit: float | None = None  # chi^2 / N of ``start`` (a least-smoothed fit)


# The estimated noise is used when the least-smoothed fit's misfit in it is at most this
# per datum. Above it the misfit is dominated by what the noise model does not describe
# (a sun over a few pixels, far finer than a texel), and a discrepancy on it would answer
# to those pixels alone (bench_fit_mitsuba.py --quick --model-error auto lists the values).
_ESTIMATE_MAX_MISFIT = 50.0


def _least_smoothed(prob: Problem, config: FitConfig) -> CubeMap:
    """The least-smoothed map of ``prob`` (the face search's fit at each level)."""
    fit = fit_map(prob, prior_weight=10.0 * float(config.prior_range[0]), loss="l2", prior="smooth", positivity=False,
                  solver=config.solver, raise_on_failure=False)
    return fit.cube


def _level(work, view, ball, config, margin, interpolation, size):
    smp = ball_samples(view, ball, spp=config.spp, margin=margin, face_size=size)
    data = probe_data(work, smp, model_error=config.provisional_model_error, window=texel_window(view.circle.r, size))
    return smp, data, make_problem(data, size, interpolation)


def choose_face(work: Photo, view: ProbeView, ball: Ball, config: FitConfig, margin: float, interpolation: str,
                num_pixels: int) -> FaceSearch:
    """The face size: given (``config.size``), or by GCV from the two finest levels down
    (module doc)."""
    cap, cap_rule = face_cap(ball, num_pixels, config)
    if config.size != "auto":
        size = int(config.size)
        smp, data, prob = _level(work, view, ball, config, margin, interpolation, size)
        return FaceSearch(FaceChoice(size, "given", cap), prob, smp, data, None)
    sizes = [s for s in config.face_sizes if s <= cap] or [cap]
    if config.face_criterion == "cap":
        size = sizes[-1]
        smp, data, prob = _level(work, view, ball, config, margin, interpolation, size)
        return FaceSearch(FaceChoice(size, f"the largest face with {cap_rule}", cap), prob, smp, data, None)
    # At most _FACE_LEVELS levels, ending at the cap: each costs a compilation and a solve.
    sizes = sizes[-_FACE_LEVELS:]
    # One noise model for every level (the finest's window), so their misfits compare.
    smp_ref = ball_samples(view, ball.with_roughness(0.0), spp=config.spp, margin=margin)
    ref = probe_data(work, smp_ref, model_error=config.provisional_model_error, window=texel_window(view.circle.r, sizes[-1]))
    y, sig = np.asarray(ref.value, np.float64), np.asarray(ref.sigma, np.float64)
    active = ~np.asarray(ref.censored)
    n = int(active.sum())
    lam = 10.0 * float(config.prior_range[0])  # the least-smoothed fit (as fit_map's first)
    levels, scored = [], {}

    def score(size, x_coarse):
        t0 = time.perf_counter()
        smp, data, prob = _level(work, view, ball, config, margin, interpolation, size)
        x0 = None if x_coarse is None else CubeMap(jnp.asarray(_upsample(x_coarse, size), jnp.float32))
        fit = fit_map(prob, prior_weight=lam, loss="l2", prior="smooth", positivity=False, x0=x0,
                      solver=config.solver, raise_on_failure=False)
        m = np.asarray(apply_operator(prob.op, fit.cube.faces), np.float64)
        r = (m - y) / sig
        chi2 = float(np.sum(np.where(active | (r < 0), r * r, 0.0)))
        seen = np.zeros(6 * size * size, bool)
        seen[np.asarray(prob.op.cols)] = True
        dof = min(3.0 * float(seen.sum()), 0.99 * n)
        levels.append(FaceLevel(size, chi2 / max(n, 1), time.perf_counter() - t0))
        scored[size] = (n * chi2 / (n - dof) ** 2, smp, data, prob, fit.cube, chi2 / max(n, 1))

    def finer_pays(k):  # sizes[k + 1] lowers GCV by at least the gain over sizes[k]
        return scored[sizes[k + 1]][0] <= (1.0 - _FACE_MIN_GAIN) * scored[sizes[k]][0]

    # From the top: the two finest levels first (the coarser warm-starts the finer), then
    # down one level at a time while the finer of a pair does not pay. With GCV's usual
    # shape this keeps the level the bottom-up walk keeps, one solve and one compilation
    # fewer wherever the finest level pays (the common case for a sharp photo).
    k = len(sizes) - 1
    if k > 0:
        score(sizes[k - 1], None)
        score(sizes[k], np.asarray(scored[sizes[k - 1]][4].faces))
        while not finer_pays(k - 1):
            k -= 1
            if k == 0:
                break
            score(sizes[k - 1], None)
    else:
        score(sizes[0], None)
    size = sizes[k]
    _, smp, data, prob, start, floor_misfit = scored[size]
    stop = (f"the finest allowed: it lowers GCV by at least {_FACE_MIN_GAIN:.0%} over the next coarser"
            if k == len(sizes) - 1 else
            "the coarsest searched" if k == 0 else
            f"the next finer face lowers GCV by less than {_FACE_MIN_GAIN:.0%}, and this one by more over the next coarser")
    rule = (f"over {sizes} from the top (cap: {cap_rule}), GCV = N chi2 / (N - dof)^2 with dof = the texel "
            f"channels the pixels see, one noise model; {stop}")
    return FaceSearch(FaceChoice(size, rule, cap, tuple(levels)), prob, smp, data, start, floor_misfit)


# --------------------------------------------------------------------------------------
# Solve (the parametric model)


def _fit_parametric_model(data, config: FitConfig, loss: str):
    """SH (+ spherical-Gaussian lights) fitted to ``data``: given, or chosen by BIC.
    Returns the fit and its record."""
    if config.sh_order == "auto" or config.num_lights == "auto":
        # Orders above 4 rarely pay under BIC on a ball photo, and each order's chain of
        # light additions costs seconds.
        orders = range(0, 5) if config.sh_order == "auto" else [int(config.sh_order)]
        max_lights = 4 if config.num_lights == "auto" else int(config.num_lights)
        sel = select_parametric(data, orders=orders, max_lights=max_lights, loss=loss)
        return sel.model, {"rule": f"BIC over SH orders {list(orders)} x 0..{max_lights} lights "
                                   "(overdispersion-corrected)", **sel.report()}
    pf = fit_parametric(data, int(config.sh_order), int(config.num_lights), loss=loss)
    return pf, {"rule": "given", "chosen": describe(pf.env), "chi2": pf.chi2, "steps": pf.steps,
                "converged": pf.converged}


# --------------------------------------------------------------------------------------
# The pipeline


def _ball_record(ball: Ball, source: dict) -> dict:
    return {"name": ball.name, "kind": ball.kind, "roughness": ball.roughness,
            "tint": [float(t) for t in np.asarray(ball.tint)], "roughness_source": source}


class FitWarning(UserWarning):
    """A choice the data could not make (the command line prints it as one line)."""


def _warn(found: list, text: str) -> None:
    found.append(text)
    warnings.warn(text, FitWarning, stacklevel=3)


def _prior_weight_choice(value, rule, curve, config: FitConfig, found: list) -> PriorWeightChoice:
    searched = value is not None and not isinstance(config.prior_weight, (int, float))
    at_floor = searched and value <= 1.001 * float(config.prior_range[0])
    at_ceiling = searched and value >= 0.999 * float(config.prior_range[1])
    if at_floor:
        _warn(found, f"the prior weight sits at the search's lower bound ({value:.3g}): the data do not fix it "
                     f"({rule}); the map may hold noise")
    if at_ceiling:
        _warn(found, f"the prior weight sits at the search's upper bound ({value:.3g}): the data do not fix it "
                     f"({rule}); the map may be smoother than the photo")
    return PriorWeightChoice(value, rule, at_floor, curve, at_ceiling)


def _clipped_lights(cube: CubeMap, loc: Located, ball: Ball, size: int, grey: GreyBall | None,
                    found: list) -> tuple[CubeMap, dict | None]:
    """The lights the chrome ball clips (:func:`~.grey_ball.clipped_lights`): with a grey
    ball, their power solved from its shading and put back into ``cube``; without, their
    lower bounds, and a warning. Returns the map and the report's record (None when nothing
    on the ball is clipped and there is no grey ball)."""
    if ball.roughness > 0:
        return cube, None  # a glossy lobe spreads a clipped light: no per-pixel bound holds
    lights = clipped_lights(loc.view, loc.work, ball, size)
    if grey is None:
        if lights:
            _warn(found, clipped_message(lights, grey=False))
            return cube, {"lights": [l.to_dict() for l in lights], "grey_ball": None}
        return cube, None
    sc = 1.0 / loc.factor
    g = GreyBall(SphereCircle(grey.circle.cx * sc, grey.circle.cy * sc, grey.circle.r * sc), grey.albedo)
    rows = grey_ball_rows(loc.view, loc.work, g)
    record = {"circle": [grey.circle.cx, grey.circle.cy, grey.circle.r], "albedo": grey.albedo,
              "pixels": int(rows.value.shape[0])}
    if not lights:
        return cube, {"lights": [], "grey_ball": {**record, "note": "nothing on the chrome ball is clipped"}}
    gf = fit_clipped_powers(cube, lights, rows, g.albedo)
    record.update(chi2_per_datum=gf.chi2_per_datum, message=clipped_message(gf.lights, grey=True))
    return gf.map, {"lights": [l.to_dict() for l in gf.lights], "grey_ball": record}


def _as_grey_ball(grey) -> GreyBall | None:
    """``grey_ball`` as given to :func:`fit_probe`: None, a :class:`~.grey_ball.GreyBall`, or
    ``(cx, cy, r)`` / ``(cx, cy, r, albedo)`` pixels."""
    if grey is None or isinstance(grey, GreyBall):
        return grey
    vals = tuple(float(v) for v in grey)
    if len(vals) not in (3, 4) or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"grey_ball must be (cx, cy, r) or (cx, cy, r, albedo); got {grey!r}")
    return GreyBall(SphereCircle(*vals[:3]), *vals[3:])


def fit_probe(photos, config: FitConfig = DEFAULTS, *, sphere="auto", fov: float | None = None,
              exposure_times=None, rotation=None, views: bool = False, rotations=None, exposures=None,
              grey_ball=None, **overrides) -> FitResult:
    """An HDR environment map from photos of a shiny ball.

    Arguments:
        photos: a path or :class:`~.photo.Photo`, or a list of them: exposure brackets of
            one view (merged; ``exposure_times`` in seconds where the files carry none),
            or with ``views=True`` separate views of the ball (each its own size, outline
            and camera; ``rotations`` (3, 3) camera-to-map and ``exposures`` scales, one
            entry or None per view, estimated where None; the map is in view 0's frame).
        config: the :class:`~.config.FitConfig`; ``overrides`` replace its fields
            (``fit_probe(p, size=16)`` is ``fit_probe(p, FitConfig(size=16))``).
        sphere: ``"auto"`` (detected) or ``(cx, cy, r)`` pixels (with ``views``: a list).
        fov: vertical field of view in degrees (perspective); None: the photo's EXIF,
            else orthographic (``config.orthographic`` forces either).
        rotation: (3, 3) camera-to-map rotation of a single view (None: the camera frame).
        grey_ball: a diffuse ball in the same photo (:class:`~.grey_ball.GreyBall`, or
            ``(cx, cy, r[, albedo])`` pixels, albedo 0.18 by default): the power of every
            light the chrome ball clips is then solved from its shading
            (:mod:`.grey_ball`). Without one, a clipped light is reported (and warned) as a
            lower bound on its power.

    Returns:
        :class:`FitResult`: the map (cube, linear radiance in the photo's units; frame
        of docs/conventions.md), its posterior std, the residual image(s), the report.

    Raises :class:`~envmap_jax.errors.PhotoError`,
    :class:`~envmap_jax.errors.SphereNotFoundError`,
    :class:`~envmap_jax.errors.MaterialError`, :class:`~envmap_jax.errors.ConvergenceError`
    or ``ValueError`` (never returns a silently wrong map).
    """
    cfg = config.replace(**overrides) if overrides else config
    t_start = time.perf_counter()
    found: list[str] = []
    loaded = load_photos(photos, cfg)
    ball = parse_ball(cfg.ball)
    if grey_ball is not None and (views or cfg.model != "cube"):
        raise ValueError("a grey ball is fitted with one view and model='cube'")
    if views:
        return _fit_several_views(loaded, ball, cfg, sphere, fov, rotations, exposures, t_start, found)
    if rotations is not None or exposures is not None:
        raise ValueError("rotations and exposures describe separate views: pass views=True (brackets share one view)")
    photo, merged = one_view(loaded, exposure_times)
    grey = _as_grey_ball(grey_ball)

    # Locate (a rough ball limits the working resolution before anything is sampled).
    rough0 = ball.roughness if cfg.roughness is None else (0.0 if cfg.roughness == "fit" else float(cfg.roughness))
    radius = min(cfg.max_radius, _ROUGHNESS_RADIUS) if cfg.roughness == "fit" else working_radius(rough0, cfg)
    loc = locate(photo, sphere, fov, cfg.orthographic, rotation, radius)
    margin = cfg.margin if cfg.margin is not None else (1.0 if loc.detection is not None else 0.5)

    # Choose the model.
    ball, rough_source = resolve_roughness(ball, cfg.roughness, loc)
    if cfg.roughness == "fit":
        loc = locate(photo, sphere, fov, cfg.orthographic, rotation, working_radius(ball.roughness, cfg),
                     detection=loc.detection)
    if grey is not None and ball.roughness > 0:
        raise MaterialError("a grey ball is fitted beside a smooth (mirror or chrome) ball; "
                            f"ball {ball.name!r} has roughness {ball.roughness:g}")
    if cfg.model == "sh" and ball.roughness > 0:
        raise MaterialError("model='sh' is for smooth balls (its lights are averaged over a mirror pixel's footprint); "
                            f"ball {ball.name!r} has roughness {ball.roughness:g}: use model='cube'")
    mirror = ball_samples(loc.view, ball.with_roughness(0.0), spp=cfg.spp, margin=margin)
    pix = np.asarray(mirror.pixel)
    lin0 = np.asarray(loc.work.linear).reshape(-1, 3)[pix]
    cen0 = np.asarray(loc.work.clipped).reshape(-1, 3)[pix]
    loss = cfg.data_loss
    t_prep = time.perf_counter()
    details: dict = {"model": {"working_downsample": loc.factor, "ball_pixels": int(pix.size),
                               "clipped_fraction": float(cen0.mean()), "solver": cfg.solver}}
    if merged is not None:
        details["brackets"] = merged.to_dict()

    # model_error "auto", or "photo" on a photo made from 8-bit codes: estimated (cube model)
    estimate = cfg.estimates_model_error(not all(ph.hdr for ph in loaded))
    if cfg.model == "sh":
        # The texel window of the noise model: the face of 8 pixels per texel.
        wface = choose_cube_size(int(pix.size), 8.0)
        data = probe_data(loc.work, mirror, model_error=cfg.provisional_model_error, window=texel_window(loc.view.circle.r, wface))
        pf, record = _fit_parametric_model(data, cfg, loss)
        size = cube_size_for(pf.env) if cfg.size == "auto" else int(cfg.size)
        face = FaceChoice(size, "cube export: texels finer than the sharpest SH band and light (cube_size_for)"
                          if cfg.size == "auto" else "given", cube_size_for(pf.env))
        cube = parametric_cube(pf.env, size)
        model_val = np.asarray(render_parametric(pf.env, data.samples))
        details["model"]["parametric"] = record
        pw = PriorWeightChoice(None, "none: the parametric model is its own prior")
        solve = SolveSummary(int(pf.steps), 1, bool(pf.converged))
        t_fit = time.perf_counter()
        std, method, interp, interp_rule, prior = None, "none: not computed for model='sh'", None, None, None
        level = None
        samples = data.samples
    else:
        interp, interp_rule = choose_interpolation(lin0, cen0, cfg.interpolation)
        search = choose_face(loc.work, loc.view, ball, cfg, margin, interp, int(pix.size))
        face, data, samples = search.choice, search.data, search.samples
        prob, start, floor_misfit, excess, level = search.problem, search.start, search.floor_misfit, None, None
        window = texel_window(loc.view.circle.r, face.size)
        used = False
        if estimate:
            if start is None:
                start = _least_smoothed(prob, cfg)
            level, est_data, est_prob = estimate_noise_level(loc.work, data, prob, start.faces, window)
            # The estimate describes the misfit only where what it leaves out is small: a
            # sun finer than a texel can hold chi^2_0 / N at hundreds in the estimated noise,
            # and the discrepancy on it would then answer to those few pixels alone.
            used = level.floor_misfit <= _ESTIMATE_MAX_MISFIT
            if used:
                data, prob, floor_misfit, excess = est_data, est_prob, None, level.dof
        fit = fit_map(prob, prior_weight=cfg.prior_weight, solver=cfg.solver, loss=loss, prior=cfg.prior,
                      delta=cfg.delta, lam_range=tuple(cfg.prior_range), max_solves=cfg.max_solves,
                      progress=cfg.progress, x0=start, floor_misfit=floor_misfit, target_excess=excess,
                      guard=bright_rows(data))
        t_fit = time.perf_counter()
        cube = fit.cube
        std, method = (None, None)
        if cfg.uncertainty:
            if face.size > cfg.uncertainty_max_face and face.size % cfg.uncertainty_max_face == 0:
                # A sparse factorisation of the finest map's Hessian takes minutes at face
                # 128 and above; its coarse version costs about a second.
                std, method = coarse_posterior_std(fit.problem, data, fit.cube, fit.prior_weight,
                                                   cfg.uncertainty_max_face, interpolation=interp, loss=loss,
                                                   delta=cfg.delta)
            else:
                std, method = posterior_std(fit.problem, fit.cube, fit.prior_weight, loss=loss, delta=cfg.delta)
        cube, details["clipped_lights"] = _clipped_lights(cube, loc, ball, face.size, grey, found)
        model_val = np.asarray(apply_operator(prob.op, fit.cube.faces))
        pw = _prior_weight_choice(fit.prior_weight, fit.rule, fit.gcv, cfg, found)
        solve = SolveSummary(int(fit.steps), int(fit.solves), bool(fit.converged), tuple(fit.history))
        prior = cfg.prior
        details["model"]["samples_per_pixel"] = int(samples.dirs.shape[1])
        if ball.roughness > 0:
            details["model"]["lobe_samples_per_pixel"] = int(samples.dirs.shape[1])
    t_unc = time.perf_counter()

    # Report.
    lin, sig, cen = (np.asarray(a) for a in (data.value, data.sigma, data.censored))
    resid = np.full((loc.work.height * loc.work.width, 3), np.nan, np.float32)
    resid[np.asarray(samples.pixel)] = model_val - lin
    window = texel_window(loc.view.circle.r, face.size if cfg.model == "cube" else wface)
    noise = {"median_sigma": float(np.median(sig)), "relative": float(np.median(sig) / max(float(np.median(lin)), 1e-12))}
    if level is not None and used:
        noise.update(model_error=level.model_error, model_error_rule="estimated: " + level.rule, estimate=level.to_dict())
    elif level is not None:
        noise.update(model_error=cfg.provisional_model_error,
                     model_error_rule=(f"fixed at {cfg.provisional_model_error:g} of the local maximum over {window}x{window} "
                                       f"pixels: the estimate (k = {level.model_error:.3g}, s = {level.photo_scale:.3g}) "
                                       f"leaves chi2_0 / N = {level.floor_misfit:.3g} > {_ESTIMATE_MAX_MISFIT:g} at the "
                                       "smallest weight (a misfit the noise model does not describe: a source finer "
                                       "than a texel, a ball that is not ideal)"),
                     estimate=level.to_dict(), estimate_used=False)
    else:
        noise.update(model_error=cfg.provisional_model_error,
                     model_error_rule=("fixed (the parametric model)" if estimate
                                       else "fixed (a linear HDR photo)" if cfg.model_error == "photo" else "given")
                     + f", relative to the local maximum over {window}x{window} pixels (3 texels)")
    report = FitReport(
        photos=tuple(ph.source for ph in loaded), merged_brackets=len(loaded) > 1, views=1, sphere=loc.sphere,
        camera=loc.camera, ball=_ball_record(ball, rough_source), map_model=cfg.model, face=face,
        interpolation=interp, interpolation_rule=interp_rule, loss=loss + (" (auto)" if cfg.loss == "auto" else ""),
        prior=prior, prior_weight=pw, solve=solve, residual=ResidualSummary.of(model_val, lin, sig, cen), noise=noise,
        uncertainty=method, frame="camera" if rotation is None else "the given rotation's map frame",
        time_s={"prepare": t_prep - t_start, "solve": t_fit - t_prep, "uncertainty": t_unc - t_fit,
                "total": time.perf_counter() - t_start},
        warnings=tuple(found), details=details)
    return FitResult(cube, std, resid.reshape(loc.work.height, loc.work.width, 3), report)


def _per_view(value, n: int, what: str, scalar_len: int | None = None) -> list:
    """One entry per view: a single value (a string, a number, None, or a ``scalar_len``
    sequence of numbers such as a circle) is shared by every view; a list must have ``n``
    entries."""
    if value is None or isinstance(value, (str, int, float, np.number)):
        return [value] * n
    seq = list(value)
    if scalar_len is not None and len(seq) == scalar_len and all(isinstance(v, (int, float, np.number)) for v in seq):
        if n == 1:
            return [tuple(seq)]
        raise PhotoError(f"give one {what[:-1] if what.endswith('s') else what} per view ({n} views), not one for all")
    if len(seq) != n:
        raise PhotoError(f"{len(seq)} {what} for {n} views: give one per view")
    return seq


def _fit_several_views(loaded, ball, cfg: FitConfig, sphere, fov, rotations, exposures, t_start,
                       found: list) -> FitResult:
    """:func:`fit_probe` with ``views=True``: each photo located on its own, then
    :func:`~.multiview.fit_views`; the residual is a list of per-view images."""
    n = len(loaded)
    if cfg.model != "cube":
        raise ValueError("several views are fitted as a cube map (model='cube')")
    spheres = _per_view(sphere, n, "spheres", scalar_len=3)
    fovs = _per_view(fov, n, "fields of view")
    radius = cfg.max_radius if ball.roughness == 0 or cfg.roughness is not None else working_radius(ball.roughness, cfg)
    locs = [locate(ph, spheres[i], fovs[i], cfg.orthographic, None, radius, index=i) for i, ph in enumerate(loaded)]
    ball, rough_source = resolve_roughness(ball, cfg.roughness, locs[0])
    margin = cfg.margin if cfg.margin is not None else (1.0 if any(isinstance(s, str) for s in spheres) else 0.5)
    mirror_px = [np.asarray(ball_samples(lc.view, ball.with_roughness(0.0), spp=cfg.spp, margin=margin).pixel)
                 for lc in locs]
    counts = [int(p.size) for p in mirror_px]
    cap, cap_rule = face_cap(ball, sum(counts), cfg)
    if cfg.size == "auto":
        # Several views: the pixel rule of one view (8 per texel) over all of them, capped.
        face = FaceChoice(min(cap, choose_cube_size(sum(counts), cfg.pixels_per_texel)),
                          f"largest power of two with >= {cfg.pixels_per_texel:g} ball pixels per texel of every view "
                          f"together (cap: {cap_rule})", cap)
    else:
        face = FaceChoice(int(cfg.size), "given", cap)
    loss = cfg.data_loss
    exif_t = [ph.exposure_time for ph in loaded]
    # The texel model from every view's ball pixels, each divided by its median (the
    # exposures are not known yet).
    rel = [np.asarray(lc.work.linear).reshape(-1, 3)[p] for lc, p in zip(locs, mirror_px)]
    rel = [r / max(float(np.median(r)), 1e-30) for r in rel]
    cen = [np.asarray(lc.work.clipped).reshape(-1, 3)[p] for lc, p in zip(locs, mirror_px)]
    interp, interp_rule = choose_interpolation(np.concatenate(rel), np.concatenate(cen), cfg.interpolation)
    mv = fit_views([lc.view for lc in locs], [lc.work for lc in locs], ball, rotations=rotations, exposures=exposures,
                   size=face.size, coarse_size=min(8, face.size), prior_weight=cfg.prior_weight, loss=loss,
                   model_error=cfg.provisional_model_error, spp=cfg.spp, margin=margin, uncertainty=cfg.uncertainty,
                   interpolation=interp)
    t_fit = time.perf_counter()
    resid_imgs, parts = [], []
    for i, lc in enumerate(locs):
        v = lc.view
        vr = ProbeView(v.width, v.height, v.circle, v.fov_deg, None if v.rim is None else np.asarray(v.rim),
                       np.asarray(mv.rotations[i], np.float64))
        smp = ball_samples(vr, ball, spp=cfg.spp, margin=margin, face_size=face.size)
        d = probe_data(lc.work, smp, model_error=cfg.provisional_model_error, window=texel_window(v.circle.r, face.size))
        m = np.asarray(apply_operator(probe_operator(smp, face.size, interp), mv.map.faces)) * mv.exposures[i]
        lin = np.asarray(d.value)
        img = np.full((lc.work.height * lc.work.width, 3), np.nan, np.float32)
        img[np.asarray(smp.pixel)] = m - lin
        resid_imgs.append(img.reshape(lc.work.height, lc.work.width, 3))
        parts.append((m, lin, np.asarray(d.sigma), np.asarray(d.censored)))
    joint = mv.report["joint"]
    pw = _prior_weight_choice(joint["prior_weight"], joint.get("rule"), None, cfg, found)
    details = {
        "model": {"ball_pixels": counts, "interpolation_rule": interp_rule + " (the joint map)"},
        "per_view_input": [lc.sphere for lc in locs], "views_fit": mv.report,
        "rotations": [np.asarray(r).tolist() for r in mv.rotations],
        "exposures": {"scale": mv.exposures,
                      "exif_ratio": [None if t is None or exif_t[0] is None else float(t) / float(exif_t[0])
                                     for t in exif_t]},
    }
    report = FitReport(
        photos=tuple(ph.source for ph in loaded), merged_brackets=False, views=n, sphere=locs[0].sphere,
        camera=locs[0].camera, ball=_ball_record(ball, rough_source), map_model="cube", face=face,
        interpolation=interp, interpolation_rule=interp_rule + " (the joint map)",
        loss=loss + (" (auto)" if cfg.loss == "auto" else ""), prior="relative", prior_weight=pw,
        solve=SolveSummary(int(joint["iterations"]), int(joint["solves"]), bool(joint["converged"])),
        residual=ResidualSummary.of(*(np.concatenate(a) for a in zip(*parts))), noise={"model_error": cfg.provisional_model_error,
                                                                                 "model_error_rule": "fixed: several views do not estimate it"
                                                                                 if cfg.model_error in ("auto", "photo") else "given"},
        uncertainty="posterior std of the joint solve" if cfg.uncertainty else None, frame="view 0's camera frame",
        time_s={"solve": t_fit - t_start, "total": time.perf_counter() - t_start}, warnings=tuple(found),
        details=details)
    return FitResult(mv.map, mv.uncertainty, resid_imgs, report)
