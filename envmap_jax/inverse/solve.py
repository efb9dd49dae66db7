"""The map solve: cube texels from the data at a fixed or chosen prior weight.

The objective is :mod:`.problem`'s. Solvers: optimistix ``GaussNewton`` or
``LevenbergMarquardt`` (:func:`~.solvers.least_squares_solver`) with the matrix-free
``lineax.Normal(RelativeCG)`` (Jacobian-vector products by ``jax.linearize``, the
transpose by ``jax.linear_transpose``), the whole solve under one ``jax.jit``.

Two stages: without the positivity constraint (the robust, censored problem is piecewise
linear and Gauss-Newton converges in a few steps; the prior weight is searched here),
then, only when the result has negative texels, from it with the softplus positivity.
In the linear stage each step's CG also ends where an iteration lowers the loss by less
than ``cg_decrease_atol`` (:func:`map_solver`). The prior weight (:mod:`.prior_weight`):
given, or by the discrepancy principle, GCV or the misfit rule.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.export
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..errors import ConvergenceError
from ..maps.cubemap import CubeMap
from .config import DEFAULTS, Loss, Prior, PriorRule, Solver
from .data import ProbeData
from .operator import apply_operator
from .prior_weight import discrepancy_search, gcv_prior_weight, misfit_prior_weight
from .problem import (
    Problem,
    SolveArgs,
    SolveConfig,
    data_residual,
    linearize_problem,
    make_problem,
    map_from_z,
    pad_problem,
    residuals,
    z_from_x,
)
from .programs import cached_call
from .solvers import SolverSpec, least_squares_solver

def _seen_texels(prob: Problem) -> int:
    """Texels of the problem's map that some pixel sees."""
    seen = np.zeros(6 * prob.size * prob.size, bool)
    seen[np.asarray(prob.op.cols)] = True
    return int(seen.sum())


def solver_spec(cfg: SolveConfig) -> SolverSpec:
    """The optimistix solver of a map solve (:func:`~.solvers.least_squares_solver`)."""
    return SolverSpec(method=cfg.solver, linear=cfg.linear, rtol=cfg.rtol, atol=cfg.atol, cg_rtol=cfg.cg_rtol,
                      cg_steps=cfg.cg_steps, progress=cfg.progress)


def map_solver(cfg: SolveConfig, args: SolveArgs):
    """The optimistix solver of one map solve (inside its program): :func:`solver_spec`'s,
    with the CG's decrease test on in the linear stage and off in the positivity stage.

    In the linear stage (no positivity) an iteration that lowers the Gauss-Newton model
    of the loss (``chi^2 / 2``) by less than ``cfg.cg_decrease_atol`` ends the CG: the
    rest of the step lies in the directions the data barely determine, and there CG
    crawls (its relative-residual test, taken on the small gradient of a warm start, ran
    100 iterations in each later step for a few hundredths of one chi^2 unit). The
    positivity stage keeps its whole CG budget: a truncated step there is short, and the
    RMS step test would then end the solve before the clamped texels have moved."""
    if cfg.traced:
        atol = jnp.where(args.positive, 0.0, cfg.cg_decrease_atol)
    else:
        atol = 0.0 if cfg.positivity else cfg.cg_decrease_atol
    return least_squares_solver(solver_spec(cfg), cg_decrease_atol=jnp.asarray(atol, jnp.float32))


class SolveStats(NamedTuple):
    """Outcome of one solve at a fixed prior weight."""

    steps: Int[Array, ""]
    result_ok: Bool[Array, ""]
    chi2: Float[Array, ""]
    num_data: Float[Array, ""]
    loss: Float[Array, ""]
    finite: Bool[Array, ""]


# A solve's program returns SolveStats: named so that jax.export can write it (programs).
jax.export.register_namedtuple_serialization(SolveStats, serialized_name="envmap_jax.inverse.SolveStats")


def _loss(z, args, cfg):
    res = residuals(z, args, cfg)
    return 0.5 * (jnp.sum(jnp.square(res[0])) + jnp.sum(jnp.square(res[1])))


def _stats(z, args, cfg, steps, ok):
    x = map_from_z(z, args, cfg)
    r = data_residual(x, args)
    active = (~args.censored) | (r < 0)
    chi2 = jnp.sum(jnp.where(active, r * r, 0.0))
    num = jnp.sum(active).astype(jnp.float32)
    loss = _loss(z, args, cfg)
    finite = jnp.all(jnp.isfinite(z)) & jnp.isfinite(loss)
    return SolveStats(steps, ok, chi2, num, loss, finite)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _solve_jit(x0, args: SolveArgs, cfg: SolveConfig):
    """One solve from the map ``x0``: the map reached and its :class:`SolveStats` (the
    variable change both ways inside, so a face costs one program)."""
    fn = lambda z, a: residuals(z, a, cfg)  # noqa: E731
    z0 = z_from_x(x0, args, cfg)
    sol = optx.least_squares(fn, map_solver(cfg, args), z0, args, max_steps=cfg.max_steps, throw=False)
    ok = sol.result == optx.RESULTS.successful
    return map_from_z(sol.value, args, cfg), _stats(sol.value, args, cfg, sol.stats["num_steps"], ok)


def _guarded(run, known, excess: float, n_guard: int):
    """``run`` and ``known`` with ``chi2`` replaced by the guarded search's ordinate
    (:func:`fit_map`'s ``guard``); the true misfit kept as ``chi2_all``."""
    base, base_g = known[2]["chi2"], known[2]["chi2_guard"]

    def combined(rec):
        d_all = (rec["chi2"] - base) / excess
        d_guard = (rec["chi2_guard"] - base_g) / max(n_guard, 1)
        return {**rec, "chi2": base + excess * max(d_all, d_guard), "chi2_all": rec["chi2"],
                "binding": "the brightest rows" if d_guard > d_all else "all rows"}

    def guarded_run(lam, x_start):
        x, rec = run(lam, x_start)
        return x, combined(rec)

    return guarded_run, (known[0], known[1], combined(known[2]))


class MapFit(NamedTuple):
    """A fitted map and how it was obtained (see :func:`fit_map`)."""

    cube: CubeMap
    prior_weight: float
    chi2: float
    num_data: int
    steps: int
    solves: int
    history: list
    converged: bool
    rule: str = "given"
    gcv: Any = None
    problem: Any = None  # the Problem solved (with the relative prior's edge weights)


def fit_map(
    data: ProbeData | Problem,
    size: int | None = None,
    *,
    prior_weight: float | PriorRule = DEFAULTS.prior_weight,
    solver: Solver = DEFAULTS.solver,
    loss: Loss = DEFAULTS.data_loss,
    delta: float = DEFAULTS.delta,
    prior: Prior = DEFAULTS.prior,
    positivity: bool = True,
    max_steps: int = 10,
    cg_steps: int = 100,
    cg_rtol: float = 1e-3,
    cg_decrease_atol: float = SolveConfig._field_defaults["cg_decrease_atol"],
    linear: str = "relcg",
    x0: CubeMap | None = None,
    lam_range: tuple[float, float] = DEFAULTS.prior_range,
    max_solves: int = DEFAULTS.max_solves,
    progress: bool = False,
    raise_on_failure: bool = True,
    floor_misfit: float | None = None,
    target_excess: float | None = None,
    guard: np.ndarray | None = None,
) -> MapFit:
    """Fit cube texels of face ``size`` to ``data`` (module doc for the objective).

    ``prior_weight``: a number (``lam``, dimensionless: the prior is written in units of
    the map's radiance scale and the data in units of the noise), ``"discrepancy"``: the
    discrepancy principle ``chi^2 = N`` searched over ``lam_range`` (at most
    ``max_solves`` warm-started solves), ``"gcv"``: generalised cross-validation on the
    problem linearised at a first fit (:mod:`.prior_weight`), ``"model_error"``: the
    discrepancy principle, and where the smallest weight already misfits (``chi^2 > N``:
    model error the noise level does not describe) the discrepancy principle on the noise
    rescaled by the overdispersion ``c = chi^2_min / (N - dof)`` estimated from that fit
    (``dof``: the texel channels the pixels see), i.e. ``chi^2 = c N``; ``"auto"``: the
    same, but the smallest weight where ``chi^2 = N`` is out of reach (the pipeline
    reports that weight as a warning); or ``"misfit"``:
    the largest weight whose ``chi^2`` stays within one standard deviation of the best
    fit's
    (:func:`~.prior_weight.misfit_prior_weight`). The rule used is
    in ``MapFit.rule``, the curve it was read from in ``MapFit.gcv``. ``solver``: ``"gn"`` (Gauss-Newton) or
    ``"lm"`` (Levenberg-Marquardt), both matrix-free (``linear="relcg"``:
    :class:`RelativeCG`, ``"cg"``: lineax's CG, ``"qr"``: dense QR); ``cg_steps``,
    ``cg_rtol`` and ``cg_decrease_atol`` (in units of the loss ``chi^2 / 2``; 0: off) its
    stopping tests (:func:`map_solver`). Raises
    :class:`ConvergenceError`, stating the residual reached, when a solve produces
    non-finite values or ends far from the data, unless ``raise_on_failure`` is False.
    ``floor_misfit``: ``chi^2 / N`` of a least-smoothed fit of the same data, when one was
    made (the pipeline's face search): the discrepancy search then starts at ``lam = 1``
    and steps on the excess misfit (:func:`~.prior_weight.discrepancy_search`), and
    ``"auto"`` with ``floor_misfit > 1.5`` solves once at the smallest weight instead of
    searching down to it (then checks that ``chi^2 = N`` is indeed out of reach there).
    ``target_excess``: for ``"auto"`` and ``"discrepancy"`` on a noise estimated from the
    data (:mod:`.noise_level`: ``dof``), the target is ``chi^2(lam) = chi^2_0 +
    target_excess`` instead of ``N``, ``chi^2_0`` the misfit of a solve at the smallest
    weight (made first; the search's known floor). ``guard``: (P, 3) bool, rows with a
    discrepancy of their own: their misfit may rise by at most one per row over that
    floor (the pipeline guards the brightest sources, whose few pixels a sum over every
    row would let the prior dim). The search then runs on
    ``chi^2_0 + target_excess max(d_all / target_excess, d_guard / n_guard)``, ``d`` each
    misfit's rise over the floor (both grow with ``lam``: the weight found meets both).
    Without ``target_excess`` (the given noise), the floor is solved first and, where it
    lies below ``N``, ``target_excess = N - chi^2_0``: the same ``chi^2 = N``, guarded.
    """
    prob = data if isinstance(data, Problem) else make_problem(data, size)
    size = prob.size
    cfg = SolveConfig(
        solver=solver, loss=loss, delta=float(delta), prior=prior, positivity=bool(positivity),
        max_steps=int(max_steps), cg_steps=int(cg_steps), cg_rtol=float(cg_rtol),
        cg_decrease_atol=float(cg_decrease_atol), linear=linear, progress=bool(progress),
    )
    x_init = jnp.full((6, size, size, 3), 1.0, jnp.float32) * prob.map_scale if x0 is None else jnp.asarray(x0.faces, jnp.float32)
    history = []
    cfg_linear = cfg._replace(positivity=False)
    guard_rows = None if guard is None or not np.any(guard) else np.asarray(guard, bool)
    if guard_rows is not None:
        value, sigma = np.asarray(prob.value, np.float64), np.asarray(prob.sigma, np.float64)

    # The solves run on the problem padded to a size bucket (pad_problem: the same
    # objective), so a photo a few pixels larger reuses the compiled program.
    padded = [pad_problem(prob)]

    def run(lam, x_start, c=cfg_linear):
        args = padded[0].args(lam, positive=c.positivity)
        # "relative" and "smooth" differ only in the edge weights, and the two stages only
        # in the positivity switch (data, not structure): one compiled program serves all.
        key = c._replace(prior="smooth" if c.prior == "relative" else c.prior, positivity=False, traced=True)
        # Through the program cache (when on): a later process skips tracing the solve.
        x, st = cached_call(_solve_jit, key, jnp.asarray(x_start, jnp.float32), args)
        rec = {
            "prior_weight": float(lam), "chi2": float(st.chi2), "num_data": int(st.num_data), "steps": int(st.steps),
            "converged": bool(st.result_ok), "finite": bool(st.finite), "loss": float(st.loss),
            "positivity": c.positivity, "loss_fn": c.loss,
        }
        if guard_rows is not None:
            r = (np.asarray(apply_operator(prob.op, x), np.float64) - value) / sigma
            rec["chi2_guard"] = float(np.sum(np.where(guard_rows, r * r, 0.0)))
        history.append(rec)
        return x, rec

    # Stage 1, without the positivity constraint: the (robust, censored) problem is
    # piecewise linear and Gauss-Newton converges in a few steps; the prior weight is
    # searched here. Stage 2 starts from it, clamped positive: starting the softplus
    # parameterisation far away instead leaves texels stuck on its flat side.
    if (cfg.loss != "l2" or cfg.prior == "relative") and x0 is None:
        # A robust loss's square-rooted residual is nearly flat for residuals far beyond
        # delta, so Gauss-Newton started from a flat map creeps; start it from the
        # least-squares fit (which is what IRLS does on its first pass). The relative
        # prior takes its brightness scale from the same first fit.
        # The brightness scale wants the least-smoothed fit (a smooth prior at 1e-2
        # already flattens a sun to 1 % of its radiance).
        if cfg.prior == "relative":
            lam0 = 10.0 * lam_range[0]
        else:
            lam0 = prior_weight if not isinstance(prior_weight, str) else min(max(1e-2, lam_range[0]), lam_range[1])
        x_init, _ = run(float(lam0), x_init, cfg_linear._replace(loss="l2", prior="smooth"))
    if cfg.prior == "relative":
        prob = prob.with_relative_prior(x_init)
        padded[0] = padded[0]._replace(edge_w=prob.edge_w)
    rule = "given"
    gcv = None
    if isinstance(prior_weight, str):
        if prior_weight not in ("auto", "discrepancy", "model_error", "gcv", "misfit"):
            raise ValueError("prior_weight must be a number, 'auto', 'discrepancy', 'model_error', 'gcv' or 'misfit'; "
                             f"got {prior_weight!r}")
        if prior_weight in ("gcv", "misfit"):
            x_fit, rec = (x_init, history[-1]) if history else run(min(max(1e-2, lam_range[0]), lam_range[1]), x_init)
            lin = linearize_problem(prob, np.asarray(x_fit), cfg.loss, cfg.delta)
            if prior_weight == "gcv":
                lam_sel, gcv = gcv_prior_weight(lin, lam_range)
                rule = "GCV"
            else:
                lam_sel, gcv = misfit_prior_weight(lin, lam_range)
                rule = "discrepancy with the misfit as noise"
            x_fit, rec = run(lam_sel, x_fit)
        elif prior_weight in ("discrepancy", "auto"):
            known = None
            tf = 1.0
            guard_fixed = False
            if target_excess is None and guard_rows is not None:
                # The fixed noise with guarded bright rows: the floor solved first; where
                # chi2 = N lies above it, that target is chi2_0 + (N - chi2_0), searched with
                # the guard as on an estimated noise.
                x_lo, rec_lo = run(lam_range[0], x_init)
                known = (lam_range[0], x_lo, rec_lo)
                num = max(rec_lo["num_data"], 1)
                floor_misfit = rec_lo["chi2"] / num
                if rec_lo["finite"] and rec_lo["chi2"] < num:
                    target_excess, guard_fixed = float(num - rec_lo["chi2"]), True
            elif target_excess is not None:
                # The floor solved exactly under this noise: the target sits target_excess above it.
                x_lo, rec_lo = run(lam_range[0], x_init)
                known = (lam_range[0], x_lo, rec_lo)
                num = max(rec_lo["num_data"], 1)
                floor_misfit = rec_lo["chi2"] / num
                tf = (rec_lo["chi2"] + float(target_excess)) / num  # for the rule's text
            elif prior_weight == "auto" and floor_misfit is not None and floor_misfit > 1.5:
                # The least-smoothed fit already misfits: the search would end at the
                # smallest weight. Solve there once; search only if chi2 = N is within reach.
                x_lo, rec_lo = run(lam_range[0], x_init)
                known = (lam_range[0], x_lo, rec_lo)
            if (target_excess is None and known is not None and rec_lo["finite"]
                    and rec_lo["chi2"] > 1.5 * max(rec_lo["num_data"], 1)):
                x_fit, rec = x_lo, rec_lo
            elif floor_misfit is not None:
                search_run, search_known = run, known
                if guard_rows is not None and target_excess is not None:
                    search_run, search_known = _guarded(run, known, float(target_excess), int(guard_rows.sum()))
                x_fit, rec = discrepancy_search(search_run, x_init if known is None else known[1], lam_range,
                                                max_solves - (known is not None), known=search_known, start=1.0,
                                                floor_misfit=floor_misfit, excess=target_excess)
                if "chi2_all" in rec:
                    rec = {**rec, "chi2": rec["chi2_all"]}
            else:
                x_fit, rec = discrepancy_search(run, x_init, lam_range, max_solves)
            rule = ("discrepancy principle chi2 = N" if target_excess is None or guard_fixed else
                    f"discrepancy principle on the estimated noise: chi2 = chi2_0 + dof = {tf:.3g} N "
                    f"(chi2_0 / N = {floor_misfit:.3g} at the smallest weight, dof = {float(target_excess):.0f})")
            if guard_rows is not None and target_excess is not None:
                rule += (f"; the {int(guard_rows.sum())} brightest rows' misfit rising by at most one per row "
                         f"({rec.get('binding', 'all rows')} bind)")
            if (prior_weight == "auto" and target_excess is None and rec["finite"]
                    and rec["prior_weight"] <= lam_range[0] * 1.001 and rec["chi2"] > 1.5 * max(rec["num_data"], 1)):
                # The model cannot reach the noise level at any weight: the smallest weight
                # trusts the data most (the pipeline reports it as a warning). Smoothing to
                # a noise rescaled by the misfit ("model_error") blurs the sharpest sources,
                # whose misfit dominates it (test_fit_mitsuba's lamps).
                rule = ("smallest weight: chi2 = N unreachable (chi2/N = "
                        f"{rec['chi2'] / max(rec['num_data'], 1):.3g} at the smallest weight)")
        else:
            # "model_error": the least-smoothed fit tells whether chi2 = N is reachable.
            # Where it is not, the misfit is model error the noise level does not describe,
            # estimated from that fit as an overdispersion c = chi2_min / (N - dof), dof the
            # texel channels the pixels see (each fitted at the smallest weight); the
            # discrepancy principle is then applied to the noise so rescaled: chi2 = c N.
            x_lo, rec_lo = run(lam_range[0], x_init)
            num = max(rec_lo["num_data"], 1)
            factor = 1.0
            rule = "discrepancy principle chi2 = N"
            if rec_lo["finite"] and rec_lo["chi2"] > num:
                dof = min(3.0 * _seen_texels(prob), 0.99 * num)
                factor = rec_lo["chi2"] / (num - dof)
                rule = (f"discrepancy principle with the model error estimated from the least-smoothed fit: chi2 = c N, "
                        f"c = chi2_min / (N - dof) = {factor:.3g} (chi2_min / N = {rec_lo['chi2'] / num:.3g}, "
                        f"dof = {dof:.0f} of N = {num})")
            x_fit, rec = discrepancy_search(run, x_lo, lam_range, max_solves - 1, target_factor=factor,
                                            known=(lam_range[0], x_lo, rec_lo))
    else:
        x_fit, rec = run(float(prior_weight), x_init)
    if positivity and rec["finite"] and float(jnp.min(x_fit)) < 0.0:
        floor = 1e-3 * float(prob.map_scale)
        x_fit, rec = run(rec["prior_weight"], jnp.maximum(x_fit, floor), cfg)

    per_datum = rec["chi2"] / max(rec["num_data"], 1)
    if raise_on_failure and not (rec["finite"] and np.isfinite(rec["chi2"])):
        raise ConvergenceError(
            f"the fit did not converge: non-finite values after {rec['steps']} steps "
            f"(chi^2 per datum reached {per_datum:.4g})"
        )
    if raise_on_failure and per_datum > 1e4:
        raise ConvergenceError(
            f"the fit did not converge in {rec['steps']} steps: chi^2 per datum reached {per_datum:.4g} "
            "(about 1 expected); the ball model, the sphere or the exposure does not fit the photo"
        )
    return MapFit(
        cube=CubeMap(x_fit), prior_weight=rec["prior_weight"], chi2=rec["chi2"], num_data=rec["num_data"],
        steps=sum(h["steps"] for h in history), solves=len(history), history=history, converged=rec["converged"],
        rule=rule, gcv=gcv, problem=prob,
    )
