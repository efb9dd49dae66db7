"""The least-squares solve: an environment map from photos of a shiny ball.

The problem (see :mod:`.model`): find cube texels ``x >= 0`` (6, S, S, 3) minimising

    sum_p rho( (A x - y)_p / sigma_p )  +  lam * sum_(i,j) in E  phi( (x_i - x_j) / s_x )

* ``A`` the linear photo model (:func:`.model.render_samples`), ``y`` the linear photo,
  ``sigma`` the per-pixel noise (:mod:`.photo`); censored (clipped) pixels give only a
  lower bound ``y_p <= (A x)_p`` and enter as the one-sided residual ``min(A x - y, 0)``.
* ``rho`` the robust loss (``"l2"``, ``"huber"`` or ``"cauchy"``), written as a residual
  ``sign(r) sqrt(2 rho(r))`` (Triggs et al.'s square-rooted robust residual) so that
  Gauss-Newton applies unchanged; near ``r = 0`` it is ``r`` itself (double ``where``).
* ``E`` the seam-aware 4-neighbour graph of the cube's texels (:func:`edge_pairs`): its
  quadratic form is the graph Laplacian, so directions never seen (behind the ball) are
  filled by harmonic interpolation, not invented. ``phi`` is quadratic (``"smooth"``),
  quadratic relative to the brightness (``"relative"``, the default: edge ``(i, j)``
  weighted by ``(s_x / (s_x + m_ij))^2`` with ``m_ij`` the mean of the two texels in a
  first least-squares fit, so the prior penalises *relative* changes, like a prior on
  log-radiance gradients, and a sun 1e4 times the scale costs nothing to keep: with the
  plain quadratic prior the discrepancy weight smeared a Mitsuba-rendered sun away,
  power ratio 0.34) or Huber (``"tv"``, edge-preserving). ``s_x`` is the map's radiance
  scale.
* ``lam`` is chosen by the discrepancy principle (Morozov): the smallest-regret ``lam``
  with ``chi^2(lam) = sum_p (A x_lam - y)_p^2 / sigma_p^2 = N`` (secant search in log-log,
  warm-started), or given.

Positivity by parameterisation: ``x = tau softplus(D z / tau)``, with ``D`` the Jacobi
scaling (``D_j = sqrt(c / h_j)`` for ``h_j`` a diagonal majoriser of ``A^T W A + lam L``),
so the Gauss-Newton matrix in ``z`` has diagonal ``~c``. The scaling is the
preconditioner (optimistix passes none to lineax); ``c`` grows with the problem size
because lineax's CG declares breakdown (NaN) when ``p^T A p < 200 eps n gamma`` -- the
float32 NaN trap of the issue: with the diagonal at ``c = n`` only directions with
relative eigenvalue under ``2e-4`` trip it.

Solvers: optimistix ``LevenbergMarquardt`` or ``GaussNewton`` with the matrix-free
``lineax.Normal(lineax.CG(...))`` (Jacobian-vector products by ``jax.linearize``, the
transpose by ``jax.linear_transpose``), the whole solve under one ``jax.jit``.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..errors import ConvergenceError, PhotoError
from ..maps.cubemap import CubeMap, padded_faces
from .model import ProbeOperator, ProbeSamples, apply_operator, probe_operator

# --------------------------------------------------------------------------------------
# Data


class ProbeData(eqx.Module):
    """Observations of the ball pixels: the rows of the least-squares problem.

    ``value``: (P, 3) linear radiance of each pixel (for censored entries: the clip level,
    a lower bound); ``sigma``: (P, 3) noise standard deviation; ``censored``: (P, 3) True
    where the pixel was clipped. ``samples`` holds the geometry (:class:`ProbeSamples`).
    """

    samples: ProbeSamples
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]


# --------------------------------------------------------------------------------------
# Seam-aware neighbour graph of the cube's texels


@functools.lru_cache(maxsize=16)
def _edge_pairs_np(size: int) -> np.ndarray:
    n = 6 * size * size
    # Non-corner border texels of the padded faces are exact copies of the neighbouring
    # face's edge texel, so padding a map of texel indices gives the neighbours across seams.
    with jax.ensure_compile_time_eval():
        ids = jnp.arange(n, dtype=jnp.float32).reshape(6, size, size, 1)
        pad = np.asarray(padded_faces(ids))[..., 0].round().astype(np.int64)
    own = pad[:, 1:-1, 1:-1]
    nbrs = [pad[:, 1:-1, 2:], pad[:, 1:-1, :-2], pad[:, 2:, 1:-1], pad[:, :-2, 1:-1]]
    pairs = np.concatenate([np.stack([own.ravel(), nb.ravel()], -1) for nb in nbrs])
    pairs = np.sort(pairs, axis=1)
    pairs = np.unique(pairs, axis=0)
    return pairs.astype(np.int32)


def edge_pairs(size: int) -> Int[Array, "E 2"]:
    """Unique pairs of 4-neighbour texels (flat indices into (6*S*S)), across seams too.

    Every texel has exactly 4 neighbours, so there are ``12 S^2`` pairs.
    """
    return jnp.asarray(_edge_pairs_np(size))


def edge_differences(x: Float[Array, "6 S S C"]) -> Float[Array, "E C"]:
    """``x_i - x_j`` over :func:`edge_pairs`; ``|D x|^2 = x^T L x`` with ``L`` the graph Laplacian."""
    size, chans = x.shape[1], x.shape[3]
    pairs = edge_pairs(size)
    flat = x.reshape(-1, chans)
    return flat[pairs[:, 0]] - flat[pairs[:, 1]]


# --------------------------------------------------------------------------------------
# Robust residuals and positivity


def robust_residual(r: Float[Array, "..."], loss: str, delta: float) -> Float[Array, "..."]:
    """``sign(r) sqrt(2 rho(r))`` for ``rho`` = l2 (``r^2 / 2``), Huber or Cauchy at scale ``delta``.

    Huber: ``r`` for ``|r| <= delta``, else ``sign(r) sqrt(2 delta |r| - delta^2)`` (C1).
    Cauchy: ``sign(r) delta sqrt(log(1 + (r / delta)^2))``, taken as ``r`` near 0 where
    the square root's derivative would be 0 * inf.
    """
    if loss == "l2":
        return r
    a = jnp.abs(r)
    if loss == "huber":
        big = a > delta
        safe = jnp.where(big, a, delta)
        return jnp.where(big, jnp.sign(r) * jnp.sqrt(2.0 * delta * safe - delta * delta), r)
    if loss == "cauchy":
        small = a < 1e-4 * delta
        safe = jnp.where(small, delta, r)
        val = jnp.sign(safe) * delta * jnp.sqrt(jnp.log1p((safe / delta) ** 2))
        return jnp.where(small, r, val)
    raise ValueError(f"unknown loss {loss!r}; use 'l2', 'huber' or 'cauchy'")


def _positive(v, tau):
    """``tau softplus(v / tau)``: positive, ``~v`` for ``v >> tau``, smooth everywhere."""
    return tau * jax.nn.softplus(v / tau)


def _positive_inverse(x, tau):
    """Inverse of :func:`_positive` for ``x > 0`` (``x`` is floored at ``tau * 1e-3``)."""
    u = jnp.maximum(x, 1e-3 * tau) / tau
    # log(expm1(u)) without overflow for large u.
    return tau * jnp.where(u > 20.0, u, jnp.log(jnp.expm1(jnp.minimum(u, 20.0))))


# --------------------------------------------------------------------------------------
# A conjugate-gradient solver for lineax with a relative stopping rule


class RelativeCG(lx.AbstractLinearSolver):
    """CG for positive semi-definite operators, stopping at ``|r| <= rtol |b|`` (2-norms).

    A drop-in ``lineax`` solver (use it as ``lineax.Normal(RelativeCG(...))`` inside
    optimistix). It differs from ``lineax.CG`` where that one fails on this problem:
    lineax tests each element against ``atol + rtol |b_i|`` (never met where ``b_i = 0``,
    e.g. texels nobody sees) and returns NaN when ``p^T A p < 200 eps n gamma``, which in
    float32 for n ~ 1e5 unknowns trips on ordinary steps (the issue's "CG produced NaN
    inside LM"). Here a non-positive curvature ``p^T A p <= 0`` simply ends the
    iteration with the iterate reached, and reaching ``max_steps`` is not a failure:
    the step is an inexact Newton step whose quality LM's trust region judges.
    """

    rtol: float
    max_steps: int

    def init(self, operator, options):
        del options
        return lx.linearise(operator)

    def compute(self, state, vector, options):
        del options
        from jax.flatten_util import ravel_pytree

        b, unravel = ravel_pytree(vector)

        def mv(v):
            return ravel_pytree(state.mv(unravel(v)))[0]

        bb = jnp.dot(b, b)
        stop = jnp.square(self.rtol) * bb

        def cond(c):
            _, _, _, rr, k, broke = c
            return (k < self.max_steps) & (rr > stop) & (~broke)

        def body(c):
            x, r, p, rr, k, _ = c
            ap = mv(p)
            pap = jnp.dot(p, ap)
            ok = pap > 0
            alpha = jnp.where(ok, rr / jnp.where(ok, pap, 1.0), 0.0)
            x = x + alpha * p
            r = r - alpha * ap
            rr_new = jnp.dot(r, r)
            beta = jnp.where(rr > 0, rr_new / jnp.where(rr > 0, rr, 1.0), 0.0)
            p = r + beta * p
            return x, r, p, rr_new, k + 1, ~ok

        init = (jnp.zeros_like(b), b, b, bb, jnp.array(0), jnp.array(False))
        x, _, _, _, k, _ = jax.lax.while_loop(cond, body, init)
        return unravel(x), lx.RESULTS.successful, {"num_steps": k, "max_steps": self.max_steps}

    def transpose(self, state, options):
        return state.transpose(), options

    def conj(self, state, options):
        return lx.conj(state), options

    def assume_full_rank(self):
        return False


# --------------------------------------------------------------------------------------
# The residual function and one solve at a fixed prior weight


class _Config(NamedTuple):
    """Static choices of one solve (hashable: part of the jit cache key)."""

    solver: str = "gn"
    loss: str = "huber"
    delta: float = 3.0
    prior: str = "relative"
    prior_delta: float = 0.05
    positivity: bool = True
    max_steps: int = 10
    cg_steps: int = 100
    cg_rtol: float = 1e-3
    linear: str = "relcg"
    # Termination (optimistix's Cauchy test on the accepted step, RMS norm): residuals
    # are in units of the noise and z is dimensionless (~1), so atol = 5e-2 means "the
    # step moved the residuals by 5 % of the noise (RMS)"; a linear problem's remaining
    # error is then about cg_rtol times that. (float32 rounding alone moves them ~1 %.)
    rtol: float = 1e-3
    atol: float = 5e-2
    progress: bool = False


class _Args(eqx.Module):
    op: ProbeOperator
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]
    scale: Float[Array, "6 S S 3"]  # Jacobi scaling D (x = positive(D z))
    lam: Float[Array, ""]
    tau: Float[Array, ""]
    map_scale: Float[Array, ""]
    edge_w: Float[Array, "E 3"]  # per-edge prior weights (1: the plain quadratic prior)


def _map_from_z(z, args: _Args, cfg: _Config):
    v = args.scale * z
    return _positive(v, args.tau) if cfg.positivity else v


def _data_residual(x, args: _Args):
    """Whitened residual ``(A x - y) / sigma``, one-sided where censored."""
    r = (apply_operator(args.op, x) - args.value) / args.sigma
    return jnp.where(args.censored, jnp.minimum(r, 0.0), r)


def _prior_residual(x, args: _Args, cfg: _Config):
    d = edge_differences(x) / args.map_scale * jnp.sqrt(args.edge_w)
    if cfg.prior == "tv":
        d = robust_residual(d, "huber", cfg.prior_delta)
    elif cfg.prior not in ("smooth", "relative"):
        raise ValueError(f"unknown prior {cfg.prior!r}; use 'relative', 'smooth' or 'tv'")
    return jnp.sqrt(args.lam) * d


def _residuals(z, args: _Args, cfg: _Config):
    x = _map_from_z(z, args, cfg)
    r = robust_residual(_data_residual(x, args), cfg.loss, cfg.delta)
    return (r, _prior_residual(x, args, cfg))


def _diag_majoriser(op: ProbeOperator, sigma) -> Float[Array, "6 S S 3"]:
    """Diagonal of ``A^T W A`` with ``W = 1 / sigma^2``: ``sum_p w_p A_pj^2`` (exact,
    from the sparse entries; one segment sum)."""
    w = 1.0 / jnp.square(sigma)
    contrib = jnp.square(op.vals) * w[op.rows]
    n = 6 * op.size * op.size
    return jax.ops.segment_sum(contrib, op.cols, num_segments=n).reshape(6, op.size, op.size, 3)


def _make_solver(cfg: _Config):
    if cfg.linear == "relcg":
        linear = lx.Normal(RelativeCG(rtol=cfg.cg_rtol, max_steps=cfg.cg_steps))
    elif cfg.linear == "cg":
        # lineax's own CG, truncated (no tolerance test, which it could not meet).
        linear = lx.Normal(lx.CG(rtol=0.0, atol=0.0, max_steps=cfg.cg_steps))
    elif cfg.linear == "qr":
        linear = lx.QR()  # dense: materialises the Jacobian (for comparison only)
    else:
        raise ValueError(f"unknown linear solver {cfg.linear!r}")
    verbose = _progress_printer if cfg.progress else False
    if cfg.solver == "lm":
        return optx.LevenbergMarquardt(rtol=cfg.rtol, atol=cfg.atol, norm=optx.rms_norm, linear_solver=linear, verbose=verbose)
    if cfg.solver == "gn":
        return optx.GaussNewton(rtol=cfg.rtol, atol=cfg.atol, norm=optx.rms_norm, linear_solver=linear, verbose=verbose)
    raise ValueError(f"unknown solver {cfg.solver!r}; use 'lm' or 'gn'")


def _progress_printer(**kwargs):
    """optimistix ``verbose`` callback: step, loss and step size (not the huge ``y``)."""
    keep = ("num_steps", "loss_this_step", "step_size")
    names = [kwargs[k][0] for k in keep if k in kwargs]
    vals = [kwargs[k][1] for k in keep if k in kwargs]
    if names:
        jax.debug.print("fit: " + ", ".join(n + " {}" for n in names), *vals)


class SolveStats(NamedTuple):
    """Outcome of one solve at a fixed prior weight."""

    steps: Int[Array, ""]
    result_ok: Bool[Array, ""]
    chi2: Float[Array, ""]
    num_data: Float[Array, ""]
    loss: Float[Array, ""]
    finite: Bool[Array, ""]


def _loss(z, args, cfg):
    res = _residuals(z, args, cfg)
    return 0.5 * (jnp.sum(jnp.square(res[0])) + jnp.sum(jnp.square(res[1])))


def _stats(z, args, cfg, steps, ok):
    x = _map_from_z(z, args, cfg)
    r = _data_residual(x, args)
    active = (~args.censored) | (r < 0)
    chi2 = jnp.sum(jnp.where(active, r * r, 0.0))
    num = jnp.sum(active).astype(jnp.float32)
    loss = _loss(z, args, cfg)
    finite = jnp.all(jnp.isfinite(z)) & jnp.isfinite(loss)
    return SolveStats(steps, ok, chi2, num, loss, finite)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _solve_jit(z0, args: _Args, cfg: _Config):
    fn = lambda z, a: _residuals(z, a, cfg)  # noqa: E731
    sol = optx.least_squares(fn, _make_solver(cfg), z0, args, max_steps=cfg.max_steps, throw=False)
    ok = sol.result == optx.RESULTS.successful
    return sol.value, _stats(sol.value, args, cfg, sol.stats["num_steps"], ok)


def map_scale(value, censored, reflectance) -> Float[Array, ""]:
    """Typical radiance of the map: median of value / reflectance over uncensored pixels
    (the clip level when every pixel is censored; 1 when nothing is positive)."""
    ratio = value / jnp.maximum(reflectance, 1e-6)
    med = jnp.nanmedian(jnp.where(censored, jnp.nan, ratio))
    alt = jnp.nanmax(jnp.where(censored, ratio, jnp.nan))
    med = jnp.where(jnp.isfinite(med) & (med > 0), med, alt)
    return jnp.where(jnp.isfinite(med) & (med > 0), med, 1.0)


class Problem(NamedTuple):
    """Everything a solve at one face size needs (built by :func:`make_problem`)."""

    op: ProbeOperator
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]
    h_data: Float[Array, "6 S S 3"]
    map_scale: Float[Array, ""]
    edge_w: Float[Array, "E 3"] | None = None

    @property
    def size(self) -> int:
        return self.op.size

    def edge_weights(self) -> Float[Array, "E 3"]:
        """Per-edge prior weights (ones for the plain quadratic prior)."""
        if self.edge_w is None:
            return jnp.ones((12 * self.size * self.size, 3), jnp.float32)
        return self.edge_w

    def args(self, lam) -> _Args:
        """Solver arguments at prior weight ``lam``: the Jacobi scaling makes the
        Gauss-Newton matrix's diagonal uniform (``z`` is dimensionless, ~1)."""
        lam = jnp.asarray(lam, jnp.float32)
        ew = self.edge_weights()
        pairs = edge_pairs(self.size)
        n = 6 * self.size * self.size
        # Diagonal of the weighted graph Laplacian: the sum of each texel's edge weights.
        deg = jax.ops.segment_sum(jnp.concatenate([ew, ew]), jnp.concatenate([pairs[:, 0], pairs[:, 1]]), num_segments=n)
        h = self.h_data + lam * deg.reshape(self.h_data.shape) / jnp.square(self.map_scale)
        h_mean = jnp.mean(h)
        scale = self.map_scale * jnp.sqrt(h_mean / jnp.maximum(h, 1e-12 * h_mean))
        return _Args(self.op, self.value, self.sigma, self.censored, scale, lam, 1e-3 * self.map_scale, self.map_scale, ew)

    def with_relative_prior(self, x: Float[Array, "6 S S 3"]) -> "Problem":
        """The prior made relative to the brightness of a first estimate ``x``:
        edge ``(i, j)`` weighted by ``w_ij = (s / (s + m_ij))^2``, ``m_ij = (x_i^+ + x_j^+) / 2``,
        ``s`` the map's radiance scale (module doc, ``"relative"`` prior)."""
        pairs = edge_pairs(self.size)
        flat = jnp.maximum(jnp.asarray(x, jnp.float32).reshape(-1, 3), 0.0)
        m = 0.5 * (flat[pairs[:, 0]] + flat[pairs[:, 1]])
        return self._replace(edge_w=jnp.square(self.map_scale / (self.map_scale + m)))


def make_problem(data: ProbeData, size: int, interpolation: str = "bilinear") -> Problem:
    """Build the sparse operator for face ``size`` (``interpolation``: see
    :func:`~.model.probe_operator`) and the solver's fixed arrays."""
    op = probe_operator(data.samples, size, interpolation)
    refl = jnp.mean(data.samples.reflectance, axis=1)
    return Problem(op, data.value, data.sigma, data.censored, _diag_majoriser(op, data.sigma),
                   map_scale(data.value, data.censored, refl))


def _z_from_x(x, args: _Args, positivity: bool):
    v = _positive_inverse(x, args.tau) if positivity else x
    return v / args.scale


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
    prior_weight: float | str = "auto",
    solver: str = "gn",
    loss: str = "huber",
    delta: float = 3.0,
    prior: str = "relative",
    positivity: bool = True,
    max_steps: int = 10,
    cg_steps: int = 100,
    cg_rtol: float = 1e-3,
    linear: str = "relcg",
    x0: CubeMap | None = None,
    lam_range: tuple[float, float] = (1e-6, 1e3),
    max_solves: int = 6,
    progress: bool = False,
    raise_on_failure: bool = True,
) -> MapFit:
    """Fit cube texels of face ``size`` to ``data`` (module doc for the objective).

    ``prior_weight``: a number (``lam``, dimensionless: the prior is written in units of
    the map's radiance scale and the data in units of the noise), ``"discrepancy"``: the
    discrepancy principle ``chi^2 = N`` searched over ``lam_range`` (at most
    ``max_solves`` warm-started solves), ``"gcv"``: generalised cross-validation on the
    problem linearised at a first fit (:mod:`.regularization`), or ``"auto"``: the
    discrepancy principle, and where it cannot be met (``chi^2 / N > 1.5`` at the
    smallest weight: model misfit, which the noise level does not describe) the smallest
    weight, or ``"misfit"``: the largest weight whose ``chi^2`` stays within one standard
    deviation of the best fit's
    (:func:`~envmap_jax.inverse.regularization.misfit_prior_weight`). The rule used is
    in ``MapFit.rule``, the curve it was read from in ``MapFit.gcv``. ``solver``: ``"gn"`` (Gauss-Newton) or
    ``"lm"`` (Levenberg-Marquardt), both matrix-free (``linear="relcg"``:
    :class:`RelativeCG`, ``"cg"``: lineax's CG, ``"qr"``: dense QR). Raises
    :class:`ConvergenceError`, stating the residual reached, when a solve produces
    non-finite values or ends far from the data, unless ``raise_on_failure`` is False.
    """
    prob = data if isinstance(data, Problem) else make_problem(data, size)
    size = prob.size
    cfg = _Config(
        solver=solver, loss=loss, delta=float(delta), prior=prior, positivity=bool(positivity),
        max_steps=int(max_steps), cg_steps=int(cg_steps), cg_rtol=float(cg_rtol), linear=linear, progress=bool(progress),
    )
    x_init = jnp.full((6, size, size, 3), 1.0, jnp.float32) * prob.map_scale if x0 is None else jnp.asarray(x0.faces, jnp.float32)
    history = []
    cfg_linear = cfg._replace(positivity=False)

    def run(lam, x_start, c=cfg_linear):
        args = prob.args(lam)
        z, st = _solve_jit(_z_from_x(x_start, args, c.positivity), args, c)
        x = _map_from_z(z, args, c)
        rec = {
            "prior_weight": float(lam), "chi2": float(st.chi2), "num_data": int(st.num_data), "steps": int(st.steps),
            "converged": bool(st.result_ok), "finite": bool(st.finite), "loss": float(st.loss),
            "positivity": c.positivity, "loss_fn": c.loss,
        }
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
    rule = "given"
    gcv = None
    if isinstance(prior_weight, str):
        if prior_weight not in ("auto", "discrepancy", "gcv", "misfit"):
            raise ValueError(f"prior_weight must be a number, 'auto', 'discrepancy', 'gcv' or 'misfit'; got {prior_weight!r}")
        if prior_weight in ("gcv", "misfit"):
            x_fit, rec = (x_init, history[-1]) if history else run(min(max(1e-2, lam_range[0]), lam_range[1]), x_init)
        else:
            x_fit, rec = _discrepancy_search(run, x_init, lam_range, max_solves)
            rule = "discrepancy principle chi2 = N"
        pinned = (prior_weight == "auto" and rec["finite"] and rec["prior_weight"] <= lam_range[0] * 1.001
                  and rec["chi2"] > 1.5 * max(rec["num_data"], 1))
        from .regularization import gcv_prior_weight, misfit_prior_weight
        from .uncertainty import linearize_problem

        if prior_weight == "gcv":
            lam_gcv, gcv = gcv_prior_weight(linearize_problem(prob, np.asarray(x_fit), cfg.loss, cfg.delta), lam_range)
            rule = "GCV"
            x_fit, rec = run(lam_gcv, x_fit)
        elif prior_weight == "misfit":
            lam_m, curve = misfit_prior_weight(linearize_problem(prob, np.asarray(x_fit), cfg.loss, cfg.delta), lam_range)
            rule = "discrepancy with the misfit as noise"
            gcv = curve
            x_fit, rec = run(lam_m, x_fit)
        elif pinned:
            # The model cannot reach the noise level at any weight (misfit, not noise), so
            # the discrepancy principle is undefined; the data cannot tell the weights
            # apart and the smallest one trusts them most. (Measured on Mitsuba photos of
            # rooitou_park: GCV and the misfit rule both chose weights that smeared the sun.)
            rule = ("smallest weight: chi2 = N unreachable (chi2/N = "
                    f"{rec['chi2'] / max(rec['num_data'], 1):.3g} at the smallest weight)")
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


def _discrepancy_search(run, x_init, lam_range, max_solves):
    """Morozov's discrepancy principle: ``lam`` with ``chi^2(lam) = N``.

    ``chi^2`` grows monotonically with ``lam``; a secant search on ``log chi^2`` against
    ``log lam`` (slope clamped to [0.05, 2]), each solve warm-started from the last,
    stopping within 20 % of the target or at a bound of ``lam_range``.
    """
    lo, hi = math.log(lam_range[0]), math.log(lam_range[1])
    log_lam = min(max(math.log(1e-2), lo), hi)
    x_cur, rec = run(math.exp(log_lam), x_init)
    target = math.log(max(rec["num_data"], 1))
    pts = [(log_lam, math.log(max(rec["chi2"], 1e-30)))]
    best = (x_cur, rec)

    def miss(r):
        return abs(math.log(max(r["chi2"], 1e-30)) - target) if r["finite"] else math.inf

    for _ in range(max_solves - 1):
        err = pts[-1][1] - target
        if not rec["finite"] or abs(err) < math.log(1.2):
            break
        if len(pts) == 1:
            new = log_lam - 1.5 * err
        else:
            (l0, c0), (l1, c1) = pts[-2], pts[-1]
            slope = (c1 - c0) / (l1 - l0) if l1 != l0 else 0.5
            new = l1 - err / min(max(slope, 0.05), 2.0)
        new = min(max(new, lo), hi)
        if abs(new - pts[-1][0]) < 1e-3:
            break  # pinned at a bound of lam_range
        log_lam = new
        x_cur, rec = run(math.exp(log_lam), x_cur)
        pts.append((log_lam, math.log(max(rec["chi2"], 1e-30))))
        if miss(rec) <= miss(best[1]):
            best = (x_cur, rec)
    return best


# --------------------------------------------------------------------------------------
# The whole pipeline: photos -> map, uncertainty, report


class FitResult(NamedTuple):
    """Result of :func:`fit_probe`: ``map`` (CubeMap, camera frame: +Z toward the camera,
    +Y up), ``uncertainty`` (CubeMap of per-texel std, same units), ``residual`` (H, W, 3)
    model minus photo on the used ball pixels (NaN elsewhere; at the working resolution),
    ``report`` (JSON-serialisable dict)."""

    map: CubeMap
    uncertainty: CubeMap | None
    residual: np.ndarray | list
    report: dict


def _as_photo(p, response, clip_level, exposure_time=None):
    from .photo import Photo, load_photo

    if isinstance(p, Photo):
        return p
    if isinstance(p, (str, bytes)) or hasattr(p, "__fspath__"):
        return load_photo(p, response=response, clip_level=clip_level, exposure_time=exposure_time)
    raise PhotoError(f"cannot use {type(p).__name__} as a photo: give a path or an envmap_jax.inverse.Photo")


def texel_window(radius_px: float, face: int, texels: float = 3.0) -> int:
    """Odd window (pixels) spanning ``texels`` cube texels at the centre of a ball of
    outline radius ``radius_px``: there a texel of ``pi / (2 S)`` radians covers
    ``radius_px pi / (4 S)`` pixels (mirror-ball mapping ``rho = sin(theta / 2)``)."""
    px = radius_px * math.pi / (4.0 * face)
    return 2 * int(math.ceil(0.5 * texels * px)) + 1


def probe_data(photo, samples: ProbeSamples, *, model_error: float = 0.0, window: int = 1) -> ProbeData:
    """The rows of the problem: the values, noise and censoring of ``samples``' pixels in ``photo``.

    ``sigma^2 = sigma_photo^2 + (model_error * M)^2`` with ``M`` the photo's local maximum
    over ``window`` x ``window`` pixels (:func:`~envmap_jax.inverse.photo.local_max_noise`):
    the model's error (finite map resolution, a ball that is not ideal) scales with the
    brightest detail nearby, not with the pixel itself. The noise is floored at ``1e-4``
    of the median unclipped value (a noise-free synthetic photo stays well posed).
    Raises :class:`PhotoError` when every ball pixel is clipped.
    """
    from .photo import local_max_noise

    pix = np.asarray(samples.pixel)
    lin = np.asarray(photo.linear).reshape(-1, 3)[pix]
    cen = np.asarray(photo.clipped).reshape(-1, 3)[pix]
    if cen.all():
        raise PhotoError(f"every pixel on the ball in {photo.source} is clipped: there is nothing to fit")
    if model_error > 0:
        sig_img = local_max_noise(photo.linear, photo.sigma, model_error, window)
    else:
        sig_img = np.asarray(photo.sigma)
    sig = np.asarray(sig_img, np.float64).reshape(-1, 3)[pix]
    floor = 1e-4 * max(float(np.median(lin[~cen])) if (~cen).any() else 1.0, 1e-12)
    sig = np.maximum(sig, floor).astype(np.float32)
    return ProbeData(samples, jnp.asarray(lin), jnp.asarray(sig), jnp.asarray(cen))


def concat_data(parts: list[ProbeData]) -> ProbeData:
    """Join the rows of several photos (their samples carry the photo index) into one problem."""
    from .model import concat_samples

    return ProbeData(concat_samples([p.samples for p in parts]),
                     *(jnp.concatenate([getattr(p, f) for p in parts]) for f in ("value", "sigma", "censored")))


def _locate(photo, sphere, fov, orthographic, rotation, max_radius: int, index: int | None = None, detection=None):
    """The ball in ``photo``: detected (or an earlier ``detection`` of it reused) or given,
    the camera (field of view given, from EXIF, or orthographic) and the working photo,
    box-reduced so the ball's radius is at most ``max_radius`` pixels. Returns (working
    photo, ProbeView, report entries, factor, detection or None)."""
    from .detect import detect_sphere
    from .model import ProbeView, SphereCircle
    from .photo import downsample_photo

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
    camera = "orthographic" if orthographic else f"perspective fov {float(fov):.4g} deg ({fov_source})"
    return work, view, {"sphere": sph, "camera": camera}, factor, detection


_ROUGHNESS_RADIUS = 64


def _glossy_radius(roughness: float, pixels_per_texel: float, max_radius: int) -> int:
    """Ball radius (pixels) a rough ball's photo is reduced to: twice what gives
    ``pixels_per_texel`` pixels per texel of the face its lobe supports
    (:func:`~.glossy.glossy_face_size`; the ball covers ``pi r^2`` pixels, the map
    ``6 S^2`` texels). Finer pixels add no detail the lobe passes, and each costs
    ``lobe samples x 4`` operator entries."""
    from .glossy import glossy_face_size

    face = glossy_face_size(roughness)
    need = math.sqrt(6.0 * face * face * pixels_per_texel / math.pi)
    return int(min(max_radius, max(16, math.ceil(2.0 * need))))


def _resolve_roughness(ball_obj, roughness, work, view, report):
    """The ball with its roughness: as given in the ball string, given here, or fitted
    (``"fit"``: :func:`~.glossy.fit_roughness`, its curve in the report)."""
    from ..errors import MaterialError

    if roughness is None:
        report["ball_roughness"] = {"value": ball_obj.roughness, "source": "ball"}
        return ball_obj
    if isinstance(roughness, str):
        if roughness != "fit":
            raise MaterialError(f"roughness must be a number in [0, 1] or 'fit'; got {roughness!r}")
        from .glossy import fit_roughness

        rf = fit_roughness(work, view, ball_obj)
        report["ball_roughness"] = {
            "value": rf.roughness, "source": "fitted (roughest ball with chi2/N <= the noise level)",
            "level": rf.level, "face_size": rf.face_size, "curve": rf.curve.tolist(), "time_s": rf.time_s}
        return ball_obj.with_roughness(rf.roughness)
    r = float(roughness)
    if not (0.0 <= r <= 1.0):
        raise MaterialError(f"roughness must lie in [0, 1] (perceptual, alpha = r^2); got {roughness}")
    report["ball_roughness"] = {"value": r, "source": "given"}
    return ball_obj.with_roughness(r)


def _face_for(ball_obj, view, size, spp, margin, pixels_per_texel, num_pixels=None):
    """Face size (given, or the largest the pixels and the ball's lobe support) and its rule."""
    from .glossy import glossy_face_size
    from .model import ball_samples, choose_cube_size

    if num_pixels is None:
        num_pixels = ball_samples(view, ball_obj.with_roughness(0.0), spp=spp, margin=margin).num_pixels
    rule = f"largest power of two with >= {pixels_per_texel:g} ball pixels per texel"
    auto = choose_cube_size(num_pixels, pixels_per_texel)
    if ball_obj.roughness > 0:
        auto = glossy_face_size(ball_obj.roughness, num_pixels, pixels_per_texel=pixels_per_texel)
        rule += f", and at most what a GGX lobe of roughness {ball_obj.roughness:.3g} passes (S <= 0.80 / alpha)"
    return (auto if size == "auto" else int(size)), auto, rule


def _fit_parametric_model(data, sh_order, num_lights, loss, report):
    """SH (+ spherical-Gaussian lights) fitted to ``data``: given, or chosen by BIC."""
    from .parametric import describe, fit_parametric, select_parametric

    for name, v, top in (("sh_order", sh_order, 8), ("num_lights", num_lights, 8)):
        if not (v == "auto" or (isinstance(v, (int, np.integer)) and 0 <= int(v) <= top)):
            raise ValueError(f"{name} must be 'auto' or an integer in [0, {top}]; got {v!r}")
    if sh_order == "auto" or num_lights == "auto":
        # Orders above 4 rarely pay under BIC on a ball photo, and each order's chain of
        # light additions costs seconds (measured: 4-9 s per candidate, 128^2 photo).
        orders = range(0, 5) if sh_order == "auto" else [int(sh_order)]
        max_lights = 4 if num_lights == "auto" else int(num_lights)
        sel = select_parametric(data, orders=orders, max_lights=max_lights, loss=loss)
        report["model"]["parametric"] = {"rule": "BIC over SH orders "
                                         f"{list(orders)} x 0..{max_lights} lights (overdispersion-corrected)",
                                         **sel.report()}
        return sel.model
    pf = fit_parametric(data, int(sh_order), int(num_lights), loss=loss)
    report["model"]["parametric"] = {"rule": "given", "chosen": describe(pf.env), "chi2": pf.chi2,
                                     "steps": pf.steps, "converged": pf.converged}
    return pf


def fit_probe(
    photos,
    *,
    size: int | str = "auto",
    sphere="auto",
    fov: float | None = None,
    orthographic: bool | None = None,
    ball="chrome",
    roughness: float | str | None = None,
    model: str = "cube",
    sh_order: int | str = "auto",
    num_lights: int | str = "auto",
    views: bool = False,
    rotations=None,
    exposures=None,
    interpolation: str = "auto",
    exposure_times=None,
    response="srgb",
    clip_level: float = 0.98,
    rotation=None,
    prior: str = "relative",
    prior_weight: float | str = "auto",
    loss: str = "auto",
    solver: str = "gn",
    spp: int = 2,
    margin: float | None = None,
    max_radius: int = 192,
    pixels_per_texel: float = 8.0,
    model_error: float = 0.02,
    uncertainty: bool = True,
    progress: bool = False,
) -> FitResult:
    """An HDR environment map from photos of a shiny ball.

    ``photos``: a path / :class:`~envmap_jax.inverse.photo.Photo`, or a list of them:
    exposure brackets of one view (merged; same size, known exposure times), or with
    ``views=True`` separate views of the ball (:func:`~.multiview.fit_views`: each its own
    size, outline and camera; their rotations relative to view 0 and exposure scales
    estimated unless ``rotations`` / ``exposures`` give them, one entry or None per view;
    the map is in view 0's camera frame).

    ``sphere``: ``"auto"`` (:func:`~envmap_jax.inverse.detect.detect_sphere`) or
    ``(cx, cy, r)`` in pixels (with ``views``: a list, one per view, or ``"auto"``).
    ``fov``: vertical field of view in degrees (perspective); when not given, the photo's
    EXIF 35 mm-equivalent focal length gives it
    (:func:`~envmap_jax.inverse.photo.fov_from_exif`), and without that (or with
    ``orthographic=True``) the camera is taken as far away. ``ball``: ``"chrome"``
    (default, Mitsuba's Cr Fresnel), ``"mirror"``, another conductor preset, ``NAME*SCALE``
    for a tint, a rough ball (``"chrome:0.3"``, ``"ggx:0.2"``: the GGX forward model of
    :mod:`.glossy`) or a :class:`~envmap_jax.inverse.model.Ball`. ``roughness``: overrides
    the ball's (a number) or ``"fit"``: the roughest ball that fits the photo to its noise
    (:func:`~.glossy.fit_roughness`; for r ~ 0.25-0.45).

    ``model``: ``"cube"`` (texels; ``size`` a face or ``"auto"``: ``pixels_per_texel`` ball
    pixels per texel, a power of two, and for a rough ball at most what its lobe passes,
    :func:`~.glossy.glossy_face_size`) or ``"sh"``: SH of order ``sh_order`` plus
    ``num_lights`` spherical-Gaussian lights (:mod:`.parametric`; ``"auto"``: chosen by
    BIC, orders 0-4 and at most 4 lights, or at most ``num_lights`` when the order is
    ``"auto"`` and the count given), exported to a cube of face ``size`` (``"auto"``: what
    its sharpest part needs, :func:`~.parametric.cube_size_for`); smooth balls only, and
    no per-texel uncertainty (``uncertainty`` is None).

    ``interpolation``: how a pixel sees the texels (:func:`~.model.probe_operator`):
    ``"bilinear"``, ``"area"`` (box: each texel the mean radiance of its solid angle) or
    ``"auto"``: area where the photo holds a source far brighter than its surroundings
    (brightest unclipped ball pixel over 100 times the median, or any clipped pixel),
    bilinear otherwise (:func:`_choose_interpolation`; with several views, for the joint map).

    The photo is box-reduced so the ball radius is at most ``max_radius`` pixels (a rough
    ball: twice what its face needs, :func:`_glossy_radius`). ``model_error``: error
    relative to the local maximum added in quadrature to the noise (:func:`probe_data`;
    default 0.02: a cube of finite resolution misplaces detail finer than a texel, and
    real balls are not ideal spheres). ``loss``: ``"l2"``, ``"huber"``, ``"cauchy"`` or
    ``"auto"`` = l2: a robust loss treats a sun finer than a texel as an outlier and drops
    its energy (measured on rooitou_park, one view: power ratio 0.3 against 1.25 with l2;
    two Mitsuba views, 256^2, face 32: diffuse re-render error 1.19 degrees with Huber,
    0.31 with l2), and the one outlier of several views, each camera and photographer at
    its own ball centre, is left out by the blind-spot masking of
    :func:`~.multiview.fit_views` instead. ``prior_weight``: see :func:`fit_map`. ``rotation``: (3, 3) camera-to-map
    rotation of a single view.

    Raises :class:`PhotoError`, :class:`~envmap_jax.errors.SphereNotFoundError`,
    :class:`~envmap_jax.errors.MaterialError` or :class:`ConvergenceError` (never returns
    a silently wrong map).
    """
    from ..errors import MaterialError
    from .model import ball_samples, parse_ball
    from .photo import merge_brackets
    from .uncertainty import posterior_std

    t_start = time.perf_counter()
    if model not in ("cube", "sh"):
        raise ValueError(f"model must be 'cube' or 'sh'; got {model!r}")
    if interpolation not in ("auto", "bilinear", "area"):
        raise ValueError(f"interpolation must be 'auto', 'bilinear' or 'area'; got {interpolation!r}")
    if loss not in ("auto", "l2", "huber", "cauchy"):
        raise ValueError(f"loss must be auto, l2, huber or cauchy; got {loss!r}")
    if not (model_error >= 0 and math.isfinite(model_error)):
        raise ValueError(f"model_error must be a number >= 0; got {model_error}")
    if roughness is not None and not (roughness == "fit" or (isinstance(roughness, (int, float, np.number))
                                                             and 0.0 <= float(roughness) <= 1.0)):
        raise MaterialError(f"roughness must be a number in [0, 1] (perceptual, alpha = r^2) or 'fit'; got {roughness!r}")
    plist = list(photos) if isinstance(photos, (list, tuple)) else [photos]
    if not plist:
        raise PhotoError("no photo given")
    loaded = [_as_photo(p, response, clip_level) for p in plist]
    ball_obj = parse_ball(ball)
    if views:
        return _fit_views_probe(loaded, ball_obj, t_start, size=size, sphere=sphere, fov=fov,
                                orthographic=orthographic, roughness=roughness, model=model, rotations=rotations,
                                exposures=exposures, prior_weight=prior_weight, loss=loss, spp=spp, margin=margin,
                                max_radius=max_radius, pixels_per_texel=pixels_per_texel, model_error=model_error,
                                uncertainty=uncertainty, interpolation=interpolation)
    if rotations is not None or exposures is not None:
        raise ValueError("rotations and exposures describe separate views: pass views=True (brackets share one view)")
    if len({ph.linear.shape for ph in loaded}) > 1:
        raise PhotoError(
            "photos of different sizes cannot be merged as brackets of one view: "
            + ", ".join(f"{ph.source} is {ph.width}x{ph.height}" for ph in loaded)
            + " (separate views of the ball: views=True, or --views)"
        )
    photo = loaded[0] if len(loaded) == 1 else merge_brackets(loaded, exposure_times)
    if bool(np.all(np.asarray(photo.clipped))):
        raise PhotoError(f"every pixel of {photo.source} is clipped: there is nothing to fit (use a shorter exposure)")

    report: dict[str, Any] = {"photos": [ph.source for ph in loaded], "merged_brackets": len(loaded) > 1,
                              "photo_size": [photo.width, photo.height]}
    # A rough ball limits the working resolution before anything is sampled. A fitted
    # roughness is searched on a ball of at most _ROUGHNESS_RADIUS pixels (its face-16
    # coarse maps need ~2000 pixels, and each pixel costs 128 lobe samples per candidate),
    # and the photo is then reduced for the roughness found.
    fit_rough = isinstance(roughness, str) and roughness == "fit"
    if fit_rough:
        radius = min(max_radius, _ROUGHNESS_RADIUS)
    elif roughness is None and ball_obj.roughness > 0:
        radius = _glossy_radius(ball_obj.roughness, pixels_per_texel, max_radius)
    else:
        radius = max_radius if roughness is None or float(roughness) == 0 else _glossy_radius(
            float(roughness), pixels_per_texel, max_radius)
    work, view, located, factor, detection = _locate(photo, sphere, fov, orthographic, rotation, radius)
    report["sphere"] = located["sphere"]
    if margin is None:
        margin = 1.0 if detection is not None else 0.5
    ball_obj = _resolve_roughness(ball_obj, roughness, work, view, report)
    if fit_rough:
        radius = max_radius if ball_obj.roughness == 0 else _glossy_radius(ball_obj.roughness, pixels_per_texel,
                                                                           max_radius)
        work, view, located, factor, _ = _locate(photo, sphere, fov, orthographic, rotation, radius,
                                                 detection=detection)
    if model == "sh" and ball_obj.roughness > 0:
        raise MaterialError("model='sh' is for smooth balls (its lights are averaged over a mirror pixel's footprint); "
                            f"ball {ball_obj.name!r} has roughness {ball_obj.roughness:g}: use model='cube'")
    face, size_auto, size_rule = _face_for(ball_obj, view, size if model == "cube" else "auto", spp, margin,
                                           pixels_per_texel)
    samples = ball_samples(view, ball_obj, spp=spp, margin=margin, face_size=face)
    window = texel_window(view.circle.r, face)
    data = probe_data(work, samples, model_error=model_error, window=window)
    lin, sig, cen = (np.asarray(a) for a in (data.value, data.sigma, data.censored))
    pix = np.asarray(samples.pixel)
    report["model"] = {
        "camera": located["camera"], "ball": ball_obj.name, "ball_kind": ball_obj.kind,
        "ball_roughness": ball_obj.roughness, "tint": [float(v) for v in np.asarray(ball_obj.tint)], "map": model,
        "face_size": face, "face_size_auto": size_auto, "size_rule": size_rule,
        "working_downsample": factor, "ball_pixels": samples.num_pixels, "samples_per_pixel": int(samples.dirs.shape[1]),
        "clipped_fraction": float(cen.mean()), "loss": loss, "prior": prior, "solver": solver,
    }
    if ball_obj.roughness > 0:
        report["model"]["lobe_samples_per_pixel"] = int(samples.dirs.shape[1])
    report["noise_estimate"] = {"median_sigma": float(np.median(sig)), "relative": float(np.median(sig) / max(float(np.median(lin)), 1e-12)),
                                "model_error": model_error,
                                "model_error_rule": f"relative to the local maximum over {window}x{window} pixels (3 texels)"}
    if loss == "auto":
        loss = "l2"
        report["model"]["loss"] = "l2 (auto)"
    t_prep = time.perf_counter()
    std, method = (None, None)
    if model == "sh":
        from .parametric import cube_size_for, render_parametric
        from .parametric import to_cube as parametric_cube

        pf = _fit_parametric_model(data, sh_order, num_lights, loss, report)
        face = cube_size_for(pf.env) if size == "auto" else int(size)
        report["model"].update(face_size=face, face_size_auto=cube_size_for(pf.env),
                               size_rule="cube export: texels finer than the sharpest SH band and light (cube_size_for)",
                               prior=None, solver="lm")
        cube = parametric_cube(pf.env, face)
        model_val = np.asarray(render_parametric(pf.env, data.samples))
        report["prior_weight"] = {"value": None, "rule": "none: the parametric model is its own prior"}
        report["solve"] = {"iterations": pf.steps, "converged": pf.converged}
        t_fit = time.perf_counter()
        method = "none: not computed for model='sh'"
        # Non-finite fits raise in fit_parametric / select_parametric; a fit that used up
        # its LM steps is reported (solve.converged), as for the cube model.
    else:
        interpolation, rule = _choose_interpolation(lin, cen, interpolation)
        report["model"].update(interpolation=interpolation, interpolation_rule=rule)
        prob = make_problem(data, face, interpolation)
        fit = fit_map(prob, prior_weight=prior_weight, solver=solver, loss=loss, prior=prior, progress=progress)
        t_fit = time.perf_counter()
        cube = fit.cube
        if uncertainty:
            std, method = posterior_std(fit.problem, fit.cube, fit.prior_weight, loss=loss)
        model_val = np.asarray(apply_operator(prob.op, fit.cube.faces))
        report["prior_weight"] = {"value": fit.prior_weight, "rule": fit.rule}
        if fit.gcv is not None:
            report["prior_weight"]["curve"] = fit.gcv.to_dict() if hasattr(fit.gcv, "to_dict") else fit.gcv
        report["solve"] = {"iterations": fit.steps, "solves": fit.solves, "converged": fit.converged, "history": fit.history}
    t_unc = time.perf_counter()
    resid = np.full((work.height * work.width, 3), np.nan, np.float32)
    resid[pix] = model_val - lin
    resid = resid.reshape(work.height, work.width, 3)
    report["residual"] = _residual_summary(model_val, lin, sig, cen)
    report["uncertainty"] = {"method": method}
    report["time_s"] = {"prepare": t_prep - t_start, "solve": t_fit - t_prep, "uncertainty": t_unc - t_fit, "total": t_unc - t_start}
    return FitResult(cube, std, resid, report)


_PEAK_RATIO_AREA = 100.0


def _choose_interpolation(lin: np.ndarray, cen: np.ndarray, requested: str) -> tuple[str, str]:
    """``"area"`` when the ball's brightest unclipped pixel (mean of RGB) exceeds
    ``_PEAK_RATIO_AREA`` times the median or any pixel is clipped (a source brighter than
    the photo records), else ``"bilinear"``; a requested mode passes through. Measured on
    Mitsuba photos (128^2, face 8; diffuse re-render angular error, bilinear / area):
    rooitou_park (a sun, peak / median 3.2e4) 1.38 / 0.65 degrees, st_fagans_interior
    (lamps, 182) 0.41 / 0.42 with si-RMSE 0.026 / 0.014, potsdamer_platz (overcast, 43)
    0.021 / 0.075: a smooth map is better served by the smooth model."""
    if requested != "auto":
        return requested, "given"
    lum = lin.mean(axis=-1)
    ok = ~cen.any(axis=-1)
    ratio = float(lum[ok].max() / max(float(np.median(lum[ok])), 1e-30)) if ok.any() else math.inf
    if cen.any() or ratio > _PEAK_RATIO_AREA:
        why = f"{float(cen.mean()):.2%} clipped" if cen.any() else f"peak / median {ratio:.3g} > {_PEAK_RATIO_AREA:g}"
        return "area", f"auto: a bright source ({why}): texel means, power kept"
    return "bilinear", f"auto: no bright source (peak / median {ratio:.3g} <= {_PEAK_RATIO_AREA:g})"


def _residual_summary(model_val, lin, sig, cen) -> dict:
    """chi^2 per active datum (censored entries only where violated), RMS misfit relative
    to the mean unclipped value, and the censored entries the model undershoots by > 3 sigma."""
    r_w = (model_val - lin) / sig
    active = (~cen) | (r_w < 0)
    return {"chi2_per_datum": float(np.sum(np.where(active, r_w**2, 0)) / max(active.sum(), 1)),
            "rms_relative": float(np.sqrt(np.mean(np.square((model_val - lin)[~cen]))) / max(float(np.mean(lin[~cen])), 1e-12)) if (~cen).any() else None,
            "censored_violations": int(np.sum(cen & (r_w < -3)))}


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


def _fit_views_probe(loaded, ball_obj, t_start, *, size, sphere, fov, orthographic, roughness, model, rotations,
                     exposures, prior_weight, loss, spp, margin, max_radius, pixels_per_texel, model_error,
                     uncertainty, interpolation) -> FitResult:
    """:func:`fit_probe` with ``views=True``: each photo located on its own, then
    :func:`~.multiview.fit_views`; the residual is a list of per-view images."""
    from .model import ball_samples
    from .multiview import fit_views

    n = len(loaded)
    if model != "cube":
        raise ValueError("several views are fitted as a cube map (model='cube')")
    for ph in loaded:
        if bool(np.all(np.asarray(ph.clipped))):
            raise PhotoError(f"every pixel of {ph.source} is clipped: there is nothing to fit")
    spheres = _per_view(sphere, n, "spheres", scalar_len=3)
    fovs = _per_view(fov, n, "fields of view")
    radius = max_radius if ball_obj.roughness == 0 or roughness is not None else _glossy_radius(
        ball_obj.roughness, pixels_per_texel, max_radius)
    works, pviews, located = [], [], []
    for i, ph in enumerate(loaded):
        w, v, loc, factor, det = _locate(ph, spheres[i], fovs[i], orthographic, None, radius, index=i)
        works.append(w)
        pviews.append(v)
        located.append({**loc, "working_downsample": factor, "photo_size": [ph.width, ph.height]})
    report: dict[str, Any] = {"photos": [ph.source for ph in loaded], "merged_brackets": False, "views": n,
                              "per_view_input": located}
    ball_obj = _resolve_roughness(ball_obj, roughness, works[0], pviews[0], report)
    if margin is None:  # as for one view: a detected outline is known to about a pixel
        margin = 1.0 if any(isinstance(sp, str) for sp in spheres) else 0.5
    mirror_px = [ball_samples(v, ball_obj.with_roughness(0.0), spp=spp, margin=margin).pixel for v in pviews]
    counts = [int(p.shape[0]) for p in mirror_px]
    face, size_auto, size_rule = _face_for(ball_obj, pviews[0], size, spp, margin, pixels_per_texel, sum(counts))
    loss_used = "l2" if loss == "auto" else loss
    exif_t = [ph.exposure_time for ph in loaded]
    # The texel model from every view's ball pixels, each divided by its median (the
    # exposures are not known yet).
    rel = [np.asarray(w.linear).reshape(-1, 3)[np.asarray(p)] for w, p in zip(works, mirror_px)]
    rel = [r / max(float(np.median(r)), 1e-30) for r in rel]
    cen = [np.asarray(w.clipped).reshape(-1, 3)[np.asarray(p)] for w, p in zip(works, mirror_px)]
    interpolation, interp_rule = _choose_interpolation(np.concatenate(rel), np.concatenate(cen), interpolation)
    mv = fit_views(pviews, works, ball_obj, rotations=rotations, exposures=exposures, size=face,
                   coarse_size=min(8, face), prior_weight=prior_weight, loss=loss_used, model_error=model_error,
                   spp=spp, margin=margin, uncertainty=uncertainty, interpolation=interpolation)
    t_fit = time.perf_counter()
    resid_imgs, model_all, lin_all, sig_all, cen_all = [], [], [], [], []
    for i, (w, v) in enumerate(zip(works, pviews)):
        vr = type(v)(v.width, v.height, v.circle, v.fov_deg, None if v.rim is None else np.asarray(v.rim),
                     np.asarray(mv.rotations[i], np.float64))
        smp = ball_samples(vr, ball_obj, spp=spp, margin=margin, face_size=face)
        d = probe_data(w, smp, model_error=model_error, window=texel_window(v.circle.r, face))
        m = np.asarray(apply_operator(probe_operator(smp, face, interpolation), mv.map.faces)) * mv.exposures[i]
        lin = np.asarray(d.value)
        img = np.full((w.height * w.width, 3), np.nan, np.float32)
        img[np.asarray(smp.pixel)] = m - lin
        resid_imgs.append(img.reshape(w.height, w.width, 3))
        model_all.append(m), lin_all.append(lin), sig_all.append(np.asarray(d.sigma)), cen_all.append(np.asarray(d.censored))
    report["sphere"] = located[0]["sphere"]
    report["model"] = {"camera": located[0]["camera"], "ball": ball_obj.name, "ball_kind": ball_obj.kind,
                       "ball_roughness": ball_obj.roughness, "tint": [float(t) for t in np.asarray(ball_obj.tint)],
                       "map": "cube", "face_size": face, "face_size_auto": size_auto,
                       "size_rule": size_rule + " (ball pixels of every view together)", "ball_pixels": counts,
                       "loss": loss_used + (" (auto)" if loss == "auto" else ""), "prior": "relative",
                       "interpolation": interpolation, "interpolation_rule": interp_rule + " (the joint map)",
                       "frame": "view 0's camera frame"}
    report["views_fit"] = mv.report
    report["rotations"] = [np.asarray(r).tolist() for r in mv.rotations]
    report["exposures"] = {"scale": mv.exposures,
                           "exif_ratio": [None if t is None or exif_t[0] is None else float(t) / float(exif_t[0]) for t in exif_t]}
    report["prior_weight"] = {"value": mv.report["joint"]["prior_weight"], "rule": mv.report["joint"].get("rule")}
    report["solve"] = {"iterations": mv.report["joint"]["iterations"], "solves": mv.report["joint"]["solves"],
                       "converged": mv.report["joint"]["converged"]}
    report["residual"] = _residual_summary(*(np.concatenate(a) for a in (model_all, lin_all, sig_all, cen_all)))
    report["uncertainty"] = {"method": "posterior std of the joint solve" if uncertainty else None}
    report["time_s"] = {"solve": t_fit - t_start, "total": time.perf_counter() - t_start}
    return FitResult(mv.map, mv.uncertainty, resid_imgs, report)


def demo_fit(size: int = 256, face: int = 16, noise: float = 0.01, seed: int = 0, fov: float = 20.0,
             out: str | None = None) -> dict:
    """The whole pipeline on the built-in procedural scene (no inverse crime).

    A ``size`` x ``size`` 8-bit sRGB photo of a chrome ball (perspective, ``fov``) is
    rendered from the *analytic* scene (:func:`~envmap_jax.maps.procedural.sky_radiance`,
    4 x 4 samples per pixel, Mitsuba's Cr Fresnel), with Gaussian noise of ``noise``
    (code units) and clipping at 1 (the sun and lamps saturate). It is then detected, fitted
    (face ``face``) and compared with the area-correct rasterisation of the same scene over
    the texels the photo sees. Returns a dict of errors and the fit report. With ``out``
    (a folder), also writes the photo (``fit_photo.png``), the fitted map, the true map,
    the uncertainty map (cube EXRs) and the residual image there.
    """
    import jax.numpy as jnp

    from ..maps.procedural import default_sky, procedural_sky, sky_radiance
    from .model import ProbeView, SphereCircle, parse_ball, sample_geometry
    from .photo import photo_from_array

    t0 = time.perf_counter()
    sky = default_sky()
    ball = parse_ball("chrome")
    r_img = 0.42 * size
    view = ProbeView(size, size, SphereCircle(size / 2, size / 2, r_img), fov)
    k = 4
    offs = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(offs, offs)
    jj, ii = np.meshgrid(np.arange(size), np.arange(size))
    xs = jj[..., None] + ox.ravel()
    ys = ii[..., None] + oy.ravel()
    geo = sample_geometry(view, xs, ys)
    dirs = np.asarray(geo.dirs, np.float64)
    rad = sky_radiance(sky, dirs) * np.asarray(ball.reflectance(geo.cos), np.float64)
    # Background: a dim grey wall so the outline has contrast.
    rad = np.where(np.asarray(geo.hit)[..., None], rad, 0.05)
    img = rad.mean(axis=2)
    exposure = 0.25 / float(np.median(img[img > 0.06]))
    rng = np.random.default_rng(seed)
    enc = np.asarray(_encode_srgb(img * exposure))
    code = np.clip(np.round((enc + noise * rng.standard_normal(enc.shape)) * 255.0) / 255.0, 0.0, 1.0)
    photo = photo_from_array(code, hdr=False, source="demo")
    res = fit_probe(photo, size=face, fov=fov, ball=ball, model_error=0.02)
    truth = np.asarray(procedural_sky(face, sky=sky).faces, np.float64) * exposure
    est = np.asarray(res.map.faces, np.float64)
    std = np.asarray(res.uncertainty.faces, np.float64)
    # Texels the photo determines: posterior std well below the map's scale.
    seen = std < 0.1 * np.median(truth)
    bright = truth > 0.9  # saturated in the photo: only a lower bound is known
    ok = seen & ~bright
    rel = np.abs(est - truth)[ok] / truth[ok]
    log_rmse = float(np.sqrt(np.mean(np.square(np.log(est[ok] + 1e-6) - np.log(truth[ok] + 1e-6)))))
    unseen_ratio = float(np.median(std[~seen]) / np.median(std[seen])) if (~seen).any() and seen.any() else None
    if out is not None:
        import os

        from .. import io as _io
        from ..maps import CubeMap

        _io.write_image(os.path.join(out, "fit_photo.png"), _io.srgb_to_linear(code))
        _io.write_envmap(os.path.join(out, "fit_map.exr"), res.map, layout="cube")
        _io.write_envmap(os.path.join(out, "fit_truth.exr"), CubeMap(jnp.asarray(truth, jnp.float32)), layout="cube")
        _io.write_envmap(os.path.join(out, "fit_uncertainty.exr"), res.uncertainty, layout="cube")
        _io.write_image(os.path.join(out, "fit_residual.exr"), np.nan_to_num(np.asarray(res.residual), nan=0.0))
    return {
        "photo": [size, size], "face_size": face, "seen_fraction": float(seen.mean()),
        "median_relative_error": float(np.median(rel)), "p90_relative_error": float(np.percentile(rel, 90)),
        "log_rmse": log_rmse, "saturated_texels_lower_bound_ok": float(np.mean(est[bright & seen] >= 0.5)) if (bright & seen).any() else None,
        "unseen_std_over_seen_std": unseen_ratio, "prior_weight": res.report["prior_weight"]["value"],
        "prior_weight_rule": res.report["prior_weight"]["rule"],
        "iterations": res.report["solve"]["iterations"], "time_s": time.perf_counter() - t0,
        "detected_sphere": res.report["sphere"],
    }


def _encode_srgb(x):
    x = np.maximum(np.asarray(x, np.float64), 0.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)
