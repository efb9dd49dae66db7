"""Many probes, one compiled program: a batched, shardable map solve.

:func:`~.pipeline.fit_probe` makes its choices photo by photo (the face size by GCV, the
prior weight by the discrepancy principle), so two photos rarely run the same program.
:func:`fit_probes` fixes the structure instead:

1. Canonical ball. Each photo's ball (given or detected; box-reduced as
   :func:`~.pipeline.locate` does) is resampled (bilinear, :func:`canonical_photo`) onto a
   canonical working ball: radius ``R`` pixels, centred in a ``(2R + 2)`` square frame,
   orthographic. ``R`` is the largest rung of the ladder ``16 * 2^(k/4)`` (rounded) not
   above the photo's own working radius, so a ball is shrunk by less than ``2^(1/4)``
   (at most 30 % of its pixels lost) and never enlarged (interpolated pixels are not
   data). An orthographic mirror ball's image depends on its outline only, so every photo
   on the same canonical ball shares ONE geometry: one set of samples, one sparse operator
   ``A``; only the data ``y``, ``sigma`` and the censoring differ. The noise becomes that
   of the bilinear mix, ``sqrt(sum_k w_k^2 sigma_k^2)`` (:func:`resampled_noise`); a
   canonical pixel touching a clipped or an out-of-frame pixel is censored.
2. Groups. Photos are grouped by what changes the program: the canonical radius and the
   texel model (``"area"`` or ``"bilinear"``, :func:`~.pipeline.choose_interpolation`,
   per photo unless given); the ball (material, roughness) is the config's, one for all.
3. One choice per group (reported in :class:`GroupFit`): the face size and the prior
   weight are chosen on ``choose_from`` representatives (evenly spaced over the group,
   first and last included) with the per-photo rules -- the face by
   :func:`~.pipeline.choose_face` (GCV over the face sizes, or ``config.size``), the weight by
   :func:`~.solve.fit_map`'s rule ``config.prior_weight`` at that face -- and the group
   takes the lower median face and the geometric median weight
   (``exp(median(log lam_i))``). A number given for either is used as is.
4. The solve: the stages of :func:`~.solve.fit_map` at a fixed weight (the least-smoothed
   least-squares fit that sets the relative prior's brightness scale; the fit at ``lam``
   without positivity; from it, clamped positive, the softplus-positive fit, kept for the
   photos whose fit has negative texels and skipped, by a ``lax.cond`` on the batch, when
   none has), written for one photo and ``jax.vmap``-ed over the batch axis of the data
   under one ``jax.jit``: one compilation per group shape. The result equals a loop of ``fit_map`` over the same problems (to float32
   rounding; tests/test_batch.py).
5. Devices. With ``mesh`` (a :class:`jax.sharding.Mesh` with a ``"batch"`` axis,
   :func:`batch_mesh`), the data are placed with ``NamedSharding(mesh, P("batch"))``
   (the operator replicated) and jit's SPMD partitioner splits the program; the batch is
   padded to a multiple of the axis size with copies of its first photo and the padding
   dropped after.

Not covered (use :func:`~.pipeline.fit_probe`): perspective views, brackets, several
views, a fitted roughness, a grey ball, ``model="sh"``, the posterior uncertainty.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Bool, Float

from ..errors import PhotoError
from ..maps.cubemap import CubeMap
from .config import DEFAULTS, FitConfig
from .data import map_scale, probe_data
from .model import ProbeView, SphereCircle, parse_ball
from .operator import ProbeOperator, apply_operator, edge_pair_array, probe_operator
from .photo import Photo
from .pipeline import choose_face, choose_interpolation, face_cap, load_photos, locate, working_radius
from .problem import (
    Problem,
    SolveArgs,
    SolveConfig,
    diag_majoriser,
    map_from_z,
    residuals,
    z_from_x,
)
from .registration import resample_to_circle
from .report import FaceChoice, PriorWeightChoice
from .resolution import texel_window
from .samples import ProbeSamples, ball_samples
from .solve import fit_map, map_solver

#: The canonical radii: ``round(16 * 2^(k/4))`` pixels, k = 0, 1, ...
_LADDER_BASE = 16
_LADDER_STEP = 2.0 ** 0.25

#: The mesh axis the batch is split over.
BATCH_AXIS = "batch"


def canonical_radius(radius: float) -> int:
    """The canonical working radius (pixels) of a ball of outline radius ``radius``: the
    largest ``round(16 * 2^(k/4))`` not above it. Raises :class:`PhotoError` below 16."""
    if not (radius >= _LADDER_BASE):
        raise PhotoError(f"the ball's radius is {radius:.3g} px; a batched fit needs at least {_LADDER_BASE} px")
    k = int(math.floor(math.log(radius / _LADDER_BASE) / math.log(_LADDER_STEP) + 1e-9))
    while k > 0 and round(_LADDER_BASE * _LADDER_STEP**k) > radius:
        k -= 1
    return int(round(_LADDER_BASE * _LADDER_STEP**k))


def canonical_view(radius: int) -> ProbeView:
    """The canonical ball: radius ``radius`` pixels at the centre of a ``2 radius + 2``
    square frame, orthographic, camera frame."""
    n = 2 * int(radius) + 2
    return ProbeView(n, n, SphereCircle(n / 2.0, n / 2.0, float(radius)), None)


def resampled_noise(sigma: Float[np.ndarray, "H W C"], source: SphereCircle, target: SphereCircle,
                    size: tuple[int, int]) -> Float[np.ndarray, "h w C"]:
    """The noise std of :func:`~.registration.resample_to_circle`'s bilinear resampling
    of an image with independent per-pixel noise ``sigma``: a pixel read as
    ``sum_k w_k x_k`` from its four neighbours has the std ``sqrt(sum_k w_k^2 sigma_k^2)``
    (at most ``max sigma_k``; ``2/3`` of it on average over the sub-pixel position, so
    interpolating ``sigma`` itself would over-state the noise by 1.5 and the
    discrepancy principle would over-smooth). Same sample positions and edge rule
    (nearest) as ``resample_to_circle``."""
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    k = source.r / target.r
    x = source.cx + k * (xx - target.cx) - 0.5
    y = source.cy + k * (yy - target.cy) - 0.5
    var = np.square(np.asarray(sigma, np.float64))

    def taps(t, n):
        # The two neighbours along one axis and their weights; where both clamp onto one
        # pixel (beyond the edge) it is read once, with weight 1.
        t0 = np.floor(t)
        i0, i1 = np.clip(t0, 0, n - 1).astype(np.int64), np.clip(t0 + 1, 0, n - 1).astype(np.int64)
        f = t - t0
        same = i0 == i1
        return ((i0, np.where(same, 1.0, 1.0 - f)), (i1, np.where(same, 0.0, f)))

    out = np.zeros((h, w, var.shape[-1]))
    for iy, wy in taps(y, var.shape[0]):
        for ix, wx in taps(x, var.shape[1]):
            out += np.square(wy * wx)[..., None] * var[iy, ix]
    return np.sqrt(out).astype(np.float32)


def canonical_photo(photo: Photo, circle: SphereCircle, radius: int) -> tuple[Photo, ProbeView]:
    """``photo`` resampled (bilinear) so that its ball ``circle`` (pixels of ``photo``)
    lands on the canonical ball of ``radius`` (:func:`canonical_view`), and that view.

    ``sigma`` becomes the std of the interpolated noise (:func:`resampled_noise`; the
    canonical pixels' noise is then correlated between neighbours, which leaves the
    expected ``chi^2`` the same); a canonical pixel is censored where any pixel it reads
    is clipped, or where it reads outside the photo (value 0: a lower bound that
    constrains nothing)."""
    view = canonical_view(radius)
    target = view.circle
    size = (view.width, view.height)
    src = SphereCircle(float(circle.cx), float(circle.cy), float(circle.r))
    lin, inside = resample_to_circle(np.asarray(photo.linear, np.float32), src, target, size)
    clip, _ = resample_to_circle(np.asarray(photo.clipped, np.float32), src, target, size)
    clipped = (clip > 0.0) | ~inside[..., None]
    sig = np.where(inside[..., None], resampled_noise(np.asarray(photo.sigma), src, target, size),
                   float(np.max(np.asarray(photo.sigma))))
    out = Photo(np.asarray(lin, np.float32), np.asarray(sig, np.float32), np.asarray(clipped), photo.exposure_time,
                photo.hdr, photo.source, None, "the batched fit's canonical ball")
    return out, view


def batch_mesh(devices: Sequence | None = None) -> Mesh:
    """A one-axis :class:`~jax.sharding.Mesh` named ``"batch"`` over ``devices``
    (default: ``jax.devices()``, every device of every process)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh needs at least one device")
    return Mesh(np.asarray(devs, dtype=object), (BATCH_AXIS,))


# --------------------------------------------------------------------------------------
# The batched solve


class BatchSolveConfig(NamedTuple):
    """Static choices of the batched solve (hashable: part of the jit cache key):
    ``solve`` (:class:`~.problem.SolveConfig`, positivity as requested),
    ``first_fit`` (the least-smoothed least-squares start of :func:`~.solve.fit_map`,
    which it makes for a robust loss or the relative prior), ``out_sharding`` (where the
    result goes; None: where jit puts it)."""

    solve: SolveConfig
    first_fit: bool
    out_sharding: NamedSharding | None = None


class BatchSolution(NamedTuple):
    """The batched solve's result, one entry per photo: ``faces`` (B, 6, S, S, 3),
    ``chi2`` (B,) and ``num_data`` (B,) over the active data, ``steps`` (B,) Gauss-Newton
    steps over all stages, ``converged`` and ``finite`` (B,)."""

    faces: Float[Array, "B 6 S S 3"]
    chi2: Float[Array, "B"]
    num_data: Float[Array, "B"]
    steps: Float[Array, "B"]
    converged: Bool[Array, "B"]
    finite: Bool[Array, "B"]


_TRACES = {"count": 0}


def trace_count() -> int:
    """How many times the batched program has been traced in this process (each trace is
    one compilation: one per group shape, mesh and configuration)."""
    return int(_TRACES["count"])


def _stage(x_start, args: SolveArgs, cfg: SolveConfig):
    """One optimistix solve from map ``x_start`` (as :func:`~.solve.fit_map`'s ``run``):
    the map reached, its Gauss-Newton steps and whether the solve succeeded."""
    fn = lambda z, a: residuals(z, a, cfg)  # noqa: E731
    z0 = z_from_x(x_start, args, cfg)
    sol = optx.least_squares(fn, map_solver(cfg, args), z0, args, max_steps=cfg.max_steps, throw=False)
    return map_from_z(sol.value, args, cfg), sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def _problem(op, reflectance, value, sigma, censored, x_first, cfg: SolveConfig) -> Problem:
    """One photo's :class:`~.problem.Problem` on the shared operator; with the relative
    prior, its edge weights from the first fit ``x_first`` (None: not yet made)."""
    prob = Problem(op, value, sigma, censored, diag_majoriser(op, sigma), map_scale(value, censored, reflectance))
    return prob.with_relative_prior(x_first) if cfg.prior == "relative" and x_first is not None else prob


def solve_linear(op: ProbeOperator, reflectance: Float[Array, "P 3"], value: Float[Array, "P 3"],
                 sigma: Float[Array, "P 3"], censored: Bool[Array, "P 3"], lam: Float[Array, ""],
                 lam_first: Float[Array, ""], cfg: BatchSolveConfig):
    """:func:`~.solve.fit_map`'s stages before positivity, at the fixed prior weight
    ``lam``, for one photo's data: the first fit (l2, smooth prior, from the flat map at
    the radiance scale, weight ``lam_first``: fit_map's ``10 * lam_range[0]``) when
    ``cfg.first_fit``, then the fit at ``lam`` without positivity from it (the relative
    prior's edge weights from the first fit). ``reflectance`` (P, 3): each pixel's mean
    sample reflectance (the radiance scale, :func:`~.data.map_scale`). Returns the first
    fit (the start where there is none), the fit, its steps and success."""
    sc = cfg.solve
    prob = _problem(op, reflectance, value, sigma, censored, None, sc)
    x = jnp.full((6, op.size, op.size, 3), 1.0, jnp.float32) * prob.map_scale
    linear = sc._replace(positivity=False)
    steps = jnp.zeros((), jnp.int32)
    if cfg.first_fit:
        x, s0, _ = _stage(x, prob.args(lam_first), linear._replace(loss="l2", prior="smooth"))
        steps = steps + s0
    args = _problem(op, reflectance, value, sigma, censored, x, sc).args(lam)
    x1, s1, ok = _stage(x, args, linear)
    return x, x1, steps + s1, ok


def solve_positive(op: ProbeOperator, reflectance: Float[Array, "P 3"], value: Float[Array, "P 3"],
                   sigma: Float[Array, "P 3"], censored: Bool[Array, "P 3"], x_first: Float[Array, "6 S S 3"],
                   x_fit: Float[Array, "6 S S 3"], lam: Float[Array, ""], cfg: BatchSolveConfig):
    """fit_map's positive stage for one photo: the softplus-positive fit at ``lam`` from
    ``x_fit`` clamped at ``1e-3`` of the radiance scale (the same problem as
    :func:`solve_linear`'s, rebuilt from ``x_first``). Returns the map, steps, success."""
    prob = _problem(op, reflectance, value, sigma, censored, x_first, cfg.solve)
    return _stage(jnp.maximum(x_fit, 1e-3 * prob.map_scale), prob.args(lam), cfg.solve)


def _misfit(op, value, sigma, censored, x):
    """``chi^2`` and the number of active data of map ``x`` (censored entries count where
    the model undershoots them), as fit_map's records."""
    r = (apply_operator(op, x) - value) / sigma  # problem.data_residual, without its solver arguments
    r = jnp.where(censored, jnp.minimum(r, 0.0), r)
    active = (~censored) | (r < 0)
    return jnp.sum(jnp.where(active, r * r, 0.0)), jnp.sum(active).astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("cfg",))
def solve_batch(op: ProbeOperator, reflectance: Float[Array, "P 3"], value: Float[Array, "B P 3"],
                sigma: Float[Array, "B P 3"], censored: Bool[Array, "B P 3"], lam: Float[Array, ""],
                lam_first: Float[Array, ""], cfg: BatchSolveConfig) -> BatchSolution:
    """:func:`~.solve.fit_map` at the fixed weight ``lam`` for every photo of a group:
    :func:`solve_linear` vmapped over the batch axis of ``value``, ``sigma`` and
    ``censored`` (B, P, 3), then, when any photo's map has a negative texel,
    :func:`solve_positive` vmapped and kept for those photos (a ``lax.cond`` on the whole
    batch: a batch that needs none skips the stage). The operator, reflectance and
    weights are shared. One jit: placed on a mesh, its SPMD partitioner splits the batch
    axis."""
    _TRACES["count"] += 1  # runs at trace time only: counts compilations
    x0, x1, steps, ok = jax.vmap(functools.partial(solve_linear, op, reflectance, lam=lam, lam_first=lam_first,
                                                   cfg=cfg))(value, sigma, censored)
    x_fit = x1
    if cfg.solve.positivity:
        finite = jnp.all(jnp.isfinite(x1), axis=(1, 2, 3, 4))
        need = finite & (jnp.min(x1, axis=(1, 2, 3, 4)) < 0.0)

        def positive(_):
            x2, s2, ok2 = jax.vmap(functools.partial(solve_positive, op, reflectance, lam=lam, cfg=cfg))(
                value, sigma, censored, x0, x1)
            pick = need[:, None, None, None, None]
            return jnp.where(pick, x2, x1), steps + jnp.where(need, s2, 0), jnp.where(need, ok2, ok)

        x_fit, steps, ok = jax.lax.cond(jnp.any(need), positive, lambda _: (x1, steps, ok), None)
    chi2, num = jax.vmap(functools.partial(_misfit, op))(value, sigma, censored, x_fit)
    finite = jnp.all(jnp.isfinite(x_fit), axis=(1, 2, 3, 4)) & jnp.isfinite(chi2)
    out = BatchSolution(x_fit, chi2, num, steps.astype(jnp.float32), ok, finite)
    if cfg.out_sharding is not None:
        out = BatchSolution(*(jax.lax.with_sharding_constraint(a, cfg.out_sharding) for a in out))
    return out


# --------------------------------------------------------------------------------------
# Results


class GroupFit(NamedTuple):
    """One group of :func:`fit_probes`: the photos sharing one program.

    ``indices``: the photos (positions in the input); ``radius``: the canonical ball's
    radius (pixels), ``margin`` the rim margin (pixels) of its samples, ``num_pixels`` the
    ball pixels; ``interpolation`` and its rule; ``face`` (:class:`~.report.FaceChoice`)
    and ``prior_weight`` (:class:`~.report.PriorWeightChoice`): what was chosen and why;
    ``representatives``: the photos the choices were made on and ``choices`` what each
    gave (face size, prior weight; None where given); ``faces`` (b, 6, S, S, 3) the maps as
    the program returned them (on a mesh: sharded over its devices when ``b`` is a
    multiple of its batch axis; otherwise the padding is cut off on the host); ``time_s``:
    seconds to choose and to solve."""

    indices: tuple
    radius: int
    margin: float
    num_pixels: int
    interpolation: str
    interpolation_rule: str
    face: FaceChoice
    prior_weight: PriorWeightChoice
    representatives: tuple
    choices: tuple
    faces: Float[Array, "b 6 S S 3"]
    time_s: dict


class BatchFit(NamedTuple):
    """Result of :func:`fit_probes`, per photo in input order: ``maps`` (CubeMaps, camera
    frame, linear radiance in each photo's units), ``chi2_per_datum`` (B,) over the active
    data, ``steps`` (B,) Gauss-Newton steps, ``converged`` (B,), ``group`` (B,) index into
    ``groups`` (:class:`GroupFit`: the choices and why), ``photos`` (sources),
    ``spheres`` (each outline: source, cx, cy, r in the photo's pixels, the working
    downsample), ``warnings``."""

    maps: tuple
    chi2_per_datum: np.ndarray
    steps: np.ndarray
    converged: np.ndarray
    group: np.ndarray
    groups: tuple
    photos: tuple
    spheres: tuple
    warnings: tuple

    @property
    def faces(self) -> Float[Array, "B 6 S S 3"]:
        """Every map stacked (B, 6, S, S, 3); raises ``ValueError`` when groups chose
        different face sizes (then read ``maps`` or ``groups[g].faces``)."""
        sizes = {g.face.size for g in self.groups}
        if len(sizes) != 1:
            raise ValueError(f"the groups have different face sizes {sorted(sizes)}: read maps or groups[g].faces")
        return jnp.stack([m.faces for m in self.maps])


# --------------------------------------------------------------------------------------
# The batch


class _Prepared(NamedTuple):
    photo: Photo
    view: ProbeView
    radius: int
    detected: bool
    interpolation: str
    interpolation_rule: str
    sphere: dict
    warning: str | None


def _spheres_for(spheres, n: int) -> list:
    """One outline per photo: ``"auto"`` for all, or a list of ``"auto"`` / ``(cx, cy, r)``."""
    if isinstance(spheres, str):
        return [spheres] * n
    seq = list(spheres)
    if n > 1 and len(seq) == 3 and all(isinstance(v, (int, float, np.number)) for v in seq):
        raise ValueError(f"spheres: give one (cx, cy, r) per photo ({n} photos) or 'auto', not one for all")
    if len(seq) != n:
        raise ValueError(f"spheres: {len(seq)} outlines for {n} photos: give one per photo (or 'auto')")
    return seq


def _check_config(cfg: FitConfig) -> None:
    if cfg.model != "cube":
        raise ValueError("fit_probes fits cube maps (model='cube'); use fit_probe for model='sh'")
    if cfg.roughness == "fit":
        raise ValueError("fit_probes needs the ball's roughness: fit it on one photo (fit_probe(..., roughness='fit')) "
                         "and pass the number")
    if cfg.orthographic is False:
        raise ValueError("fit_probes fits orthographic views (a ball cropped or far away); "
                         "use fit_probe for a perspective fit")


def _prepare(photo: Photo, sphere, cfg: FitConfig, max_radius: int, ball) -> _Prepared:
    loc = locate(photo, sphere, None, True, None, max_radius)
    r_work = float(loc.view.circle.r)
    radius = canonical_radius(r_work)
    canon, view = canonical_photo(loc.work, loc.view.circle, radius)
    detected = loc.detection is not None
    margin = cfg.margin if cfg.margin is not None else (1.0 if detected else 0.5)
    mirror = ball_samples(view, ball.with_roughness(0.0), spp=cfg.spp, margin=margin)
    pix = np.asarray(mirror.pixel)
    lin0 = np.asarray(canon.linear).reshape(-1, 3)[pix]
    cen0 = np.asarray(canon.clipped).reshape(-1, 3)[pix]
    interp, rule = choose_interpolation(lin0, cen0, cfg.interpolation)
    warn = None
    if photo.fov_deg is not None:
        warn = (f"{photo.source}: its EXIF gives a field of view ({photo.fov_deg:.3g} deg); the batched fit treats the "
                "ball as orthographic (use fit_probe for a perspective fit)")
    return _Prepared(canon, view, radius, detected, interp, rule,
                     {**loc.sphere, "canonical_radius": radius, "working_radius": r_work}, warn)


def _data_rows(prepared: Sequence[_Prepared], samples: ProbeSamples, cfg: FitConfig, radius: int, size: int):
    """Values, noise and censoring (b, P, 3) of the group's photos on the shared samples."""
    window = texel_window(radius, size)
    rows = [probe_data(p.photo, samples, model_error=cfg.provisional_model_error, window=window) for p in prepared]
    return tuple(np.stack([np.asarray(getattr(d, f)) for d in rows]) for f in ("value", "sigma", "censored"))


def _representatives(n: int, k: int) -> list[int]:
    k = max(1, min(int(k), n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def _place(arrays, mesh: Mesh | None):
    """The batch arrays padded to a multiple of the mesh's batch axis (copies of the first
    photo) and placed ``P("batch")``; returns them, the replicated sharding (for what every
    photo shares) and the batch sharding (None, None without a mesh)."""
    if mesh is None:
        return tuple(jnp.asarray(a) for a in arrays), None, None
    n = int(mesh.shape[BATCH_AXIS])
    b = arrays[0].shape[0]
    pad = (-b) % n
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    out = []
    for a in arrays:
        if pad:
            a = np.concatenate([a, np.repeat(a[:1], pad, axis=0)])
        out.append(jax.device_put(a, sharding))
    return tuple(out), NamedSharding(mesh, PartitionSpec()), sharding


def _group_face(members, idx, reps, view, ball, cfg: FitConfig, margin: float, interp: str,
                num_pixels: int) -> tuple[FaceChoice, list]:
    """The group's face: given, or the lower median of :func:`~.pipeline.choose_face` on
    each representative; and what each gave (None where given)."""
    if cfg.size != "auto":
        return FaceChoice(int(cfg.size), "given", face_cap(ball, num_pixels, cfg)[0]), [None] * len(reps)
    found = [choose_face(members[r].photo, view, ball, cfg, margin, interp, num_pixels).choice for r in reps]
    sizes = sorted(c.size for c in found)
    rule = (f"lower median of the per-photo choices {sizes} on photos {[idx[r] for r in reps]} of the group "
            f"(each: {found[0].rule})")
    return FaceChoice(sizes[(len(sizes) - 1) // 2], rule, found[0].cap, found[0].levels), [c.size for c in found]


def _group_prior_weight(op, refl, rows, reps, idx, cfg: FitConfig) -> tuple[PriorWeightChoice, list]:
    """The group's prior weight: given, or the geometric median of :func:`~.solve.fit_map`'s
    rule ``cfg.prior_weight`` on each representative's problem; and what each gave."""
    lo, hi = (float(v) for v in cfg.prior_range)
    if not isinstance(cfg.prior_weight, str):
        return PriorWeightChoice(float(cfg.prior_weight), "given"), [None] * len(reps)
    lams, rules = [], []
    for r in reps:
        value, sigma, censored = (jnp.asarray(a[r]) for a in rows)
        prob = Problem(op, value, sigma, censored, diag_majoriser(op, sigma), map_scale(value, censored, refl))
        fit = fit_map(prob, prior_weight=cfg.prior_weight, solver=cfg.solver, loss=cfg.data_loss, prior=cfg.prior,
                      delta=cfg.delta, lam_range=(lo, hi), max_solves=cfg.max_solves, raise_on_failure=False)
        lams.append(float(fit.prior_weight))
        rules.append(fit.rule)
    lam = float(np.exp(np.median(np.log(lams))))
    who = [idx[r] for r in reps]
    rule = f"geometric median of the per-photo weights {[f'{v:.3g}' for v in lams]} on photos {who} (each: {rules[0]})"
    return PriorWeightChoice(lam, rule, lam <= 1.001 * lo, {"photos": who, "weights": lams, "rules": rules},
                             lam >= 0.999 * hi), lams


def _fit_group(members: Sequence[_Prepared], idx: list, radius: int, interp: str, ball, cfg: FitConfig,
               choose_from: int, mesh: Mesh | None) -> tuple[GroupFit, BatchSolution]:
    """One group: its choices, its rows on the shared operator, the batched solve; the
    group's record and the solution on the host (padding dropped)."""
    t0 = time.perf_counter()
    view = members[0].view
    margin = cfg.margin if cfg.margin is not None else (1.0 if any(p.detected for p in members) else 0.5)
    mirror_px = ball_samples(view, ball.with_roughness(0.0), spp=cfg.spp, margin=margin).num_pixels
    reps = _representatives(len(idx), choose_from)
    face, face_sizes = _group_face(members, idx, reps, view, ball, cfg, margin, interp, mirror_px)
    samples = ball_samples(view, ball, spp=cfg.spp, margin=margin, face_size=face.size)
    op = probe_operator(samples, face.size, interp)
    # The seam graph is host data (cached per face size): built here, outside the trace.
    edge_pair_array(face.size)
    refl = jnp.mean(samples.reflectance, axis=1)
    rows = _data_rows(members, samples, cfg, radius, face.size)
    pw, lams = _group_prior_weight(op, refl, rows, reps, idx, cfg)
    t_choose = time.perf_counter()

    loss = cfg.data_loss
    sc = SolveConfig(solver=cfg.solver, loss=loss, delta=float(cfg.delta), prior=cfg.prior, positivity=True)
    placed, rep_sharding, out_sharding = _place(rows, mesh)
    op_in, refl_in = (op, refl) if rep_sharding is None else jax.device_put((op, refl), rep_sharding)
    bcfg = BatchSolveConfig(sc, loss != "l2" or cfg.prior == "relative", out_sharding)
    lam_first = 10.0 * float(cfg.prior_range[0])  # fit_map's least-smoothed first fit
    sol = solve_batch(op_in, refl_in, *placed, jnp.float32(pw.value), jnp.float32(lam_first), bcfg)
    b = len(idx)
    host = BatchSolution(*(_host(a)[:b] for a in sol))
    faces = sol.faces if sol.faces.shape[0] == b else jnp.asarray(host.faces)
    group = GroupFit(tuple(idx), int(radius), float(margin), int(samples.num_pixels), interp,
                     members[0].interpolation_rule, face, pw, tuple(idx[r] for r in reps),
                     tuple(zip(face_sizes, lams)), faces,
                     {"choose": t_choose - t0, "solve": time.perf_counter() - t_choose})
    return group, host


def _host(a) -> np.ndarray:
    """A result array on this host: as is, or gathered from every process when the mesh
    spans devices of several (``multihost_utils.process_allgather``; untested: one host)."""
    if getattr(a, "is_fully_addressable", True):
        return np.asarray(a)
    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


def fit_probes(photos, config: FitConfig = DEFAULTS, *, spheres="auto", choose_from: int = 3,
               mesh: Mesh | None = None, **overrides) -> BatchFit:
    """Environment maps of many photos of a shiny ball, one compiled program per group.

    Arguments:
        photos: a list of paths or :class:`~.photo.Photo` (one view each; loaded with the
            config's response and clip level).
        config: the :class:`~.config.FitConfig`; ``overrides`` replace its fields
            (``size=16``, ``prior_weight=1.0``: given, not chosen). ``model`` must be
            ``"cube"`` and ``roughness`` a number or None (the ball's own).
        spheres: ``"auto"`` (each ball detected) or one ``"auto"`` / ``(cx, cy, r)``
            (pixels of its photo) per photo.
        choose_from: how many photos of a group the face size and prior weight are chosen
            on (module doc, step 3).
        mesh: a :class:`~jax.sharding.Mesh` with a ``"batch"`` axis (:func:`batch_mesh`):
            the batch is split over its devices by jit's SPMD partitioner. None: the
            default device.

    Returns:
        :class:`BatchFit`: the maps in input order, per-photo misfit and steps, and per
        group (:class:`GroupFit`) the face size and prior weight with their rules.

    The maths is the module doc's: each ball resampled onto a canonical orthographic
    ball (radius ``16 * 2^(k/4)`` px), photos grouped by that radius and the texel model,
    one face size (lower median) and prior weight (geometric median) per group from the
    per-photo rules on ``choose_from`` representatives, then :func:`~.solve.fit_map`'s
    fixed-weight stages vmapped over the group under one jit.

    Raises ``ValueError`` (an empty list, outlines that do not match the photos, an
    unsupported configuration, a mesh without a ``"batch"`` axis) before any work, and
    :class:`~envmap_jax.errors.PhotoError` or
    :class:`~envmap_jax.errors.SphereNotFoundError` for a photo that cannot be fitted.
    """
    cfg = config.replace(**overrides) if overrides else config
    plist = list(photos) if isinstance(photos, (list, tuple)) else None
    if plist is None:
        raise ValueError(f"photos must be a list of paths or Photos; got {type(photos).__name__}")
    if not plist:
        raise ValueError("fit_probes: no photo given")
    sph = _spheres_for(spheres, len(plist))
    _check_config(cfg)
    if mesh is not None and BATCH_AXIS not in mesh.shape:
        raise ValueError(f"mesh must have a {BATCH_AXIS!r} axis (batch_mesh()); got axes {tuple(mesh.shape)}")
    if not (isinstance(choose_from, int) and choose_from >= 1):
        raise ValueError(f"choose_from must be a positive integer; got {choose_from!r}")
    ball = parse_ball(cfg.ball)
    if cfg.roughness is not None:
        ball = ball.with_roughness(float(cfg.roughness))

    loaded = load_photos(plist, cfg)
    max_radius = working_radius(ball.roughness, cfg)
    prepared = [_prepare(ph, s, cfg, max_radius, ball) for ph, s in zip(loaded, sph)]
    keys = sorted({(p.radius, p.interpolation) for p in prepared})
    group_of = np.array([keys.index((p.radius, p.interpolation)) for p in prepared])

    maps: list = [None] * len(prepared)
    chi2n = np.zeros(len(prepared))
    steps = np.zeros(len(prepared), np.int64)
    conv = np.zeros(len(prepared), bool)
    groups = []
    for g, (radius, interp) in enumerate(keys):
        idx = [i for i in range(len(prepared)) if group_of[i] == g]
        group, host = _fit_group([prepared[i] for i in idx], idx, radius, interp, ball, cfg, choose_from, mesh)
        c2 = host.chi2 / np.maximum(host.num_data, 1.0)
        for j, i in enumerate(idx):
            maps[i] = CubeMap(jnp.asarray(host.faces[j]))
            chi2n[i], steps[i] = float(c2[j]), int(host.steps[j])
            conv[i] = bool(host.converged[j]) and bool(host.finite[j])
        groups.append(group)
    warns = [p.warning for p in prepared if p.warning]
    for g in groups:
        pw = g.prior_weight
        if pw.at_floor or pw.at_ceiling:
            where = "lower" if pw.at_floor else "upper"
            warns.append(f"group of photos {list(g.indices)}: the prior weight sits at the search's {where} bound "
                         f"({pw.value:.3g}): the data do not fix it")
    for i in range(len(prepared)):
        if not chi2n[i] <= 1e4:  # NaN included: what fit_map raises on
            warns.append(f"{loaded[i].source}: the map does not fit the photo (chi2 per datum {chi2n[i]:.4g}; about 1 "
                         "expected): fit it alone with fit_probe")
    return BatchFit(tuple(maps), chi2n, steps, conv, group_of, tuple(groups), tuple(ph.source for ph in loaded),
                    tuple(p.sphere for p in prepared), tuple(warns))
