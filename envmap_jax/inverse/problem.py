"""The map solve's objective: residuals, priors, robust losses and positivity.

Find cube texels ``x >= 0`` (6, S, S, 3) minimising

    sum_p rho( (A x - y)_p / sigma_p )  +  lam * sum_(i,j) in E  phi( (x_i - x_j) / s_x )

* ``A`` the photo operator (:mod:`.operator`), ``y`` the linear photo, ``sigma`` the
  per-pixel noise (:mod:`.data`); censored (clipped) pixels give only a lower bound
  ``y_p <= (A x)_p`` and enter as the one-sided residual ``min(A x - y, 0)``.
* ``rho`` the robust loss (``"l2"``, ``"huber"`` or ``"cauchy"``), written as a residual
  ``sign(r) sqrt(2 rho(r))`` (Triggs et al.'s square-rooted robust residual) so that
  Gauss-Newton applies unchanged; near ``r = 0`` it is ``r`` itself (double ``where``).
* ``E`` the seam-aware 4-neighbour graph of the cube's texels
  (:func:`~.operator.edge_pairs`): its quadratic form is the graph Laplacian, so
  directions never seen (behind the ball) are filled by harmonic interpolation, not
  invented. ``phi`` is quadratic (``"smooth"``), quadratic relative to the brightness
  (``"relative"``, the default: edge ``(i, j)`` weighted by ``(s_x / (s_x + m_ij))^2``
  with ``m_ij`` the mean of the two texels in a first least-squares fit, so the prior
  penalises relative changes, like a prior on log-radiance gradients, and a sun far above
  the scale costs little to keep) or Huber (``"tv"``, edge-preserving). ``s_x`` is the
  map's radiance scale (:func:`~.data.map_scale`).

Positivity by parameterisation: ``x = tau softplus(D z / tau)``, with ``D`` the Jacobi
scaling (``D_j = sqrt(c / h_j)`` for ``h_j`` a diagonal majoriser of ``A^T W A + lam L``),
so the Gauss-Newton matrix in ``z`` has a uniform diagonal. The scaling is the
preconditioner (optimistix passes none to lineax).

:func:`linearize_problem` gives the same problem as sparse normal equations (float64,
scipy) at a fitted map, for the posterior (:mod:`.uncertainty`) and the prior-weight
rules (:mod:`.prior_weight`).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Bool, Float, Int

from .data import ProbeData, map_scale
from .operator import ProbeOperator, apply_operator, edge_differences, edge_pair_array, probe_operator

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


def positive(v, tau):
    """``tau softplus(v / tau)``: positive, ``~v`` for ``v >> tau``, smooth everywhere."""
    return tau * jax.nn.softplus(v / tau)


def positive_inverse(x, tau):
    """Inverse of :func:`positive` for ``x > 0`` (``x`` is floored at ``tau * 1e-3``)."""
    u = jnp.maximum(x, 1e-3 * tau) / tau
    # log(expm1(u)) without overflow for large u.
    return tau * jnp.where(u > 20.0, u, jnp.log(jnp.expm1(jnp.minimum(u, 20.0))))


class SolveConfig(NamedTuple):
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
    # The linear stage's CG ends where an iteration lowers the loss (chi^2 / 2) by less
    # than this (solve.map_solver).
    cg_decrease_atol: float = 0.1
    linear: str = "relcg"
    # Termination (optimistix's Cauchy test on the accepted step, RMS norm): residuals
    # are in units of the noise and z is dimensionless (~1), so atol = 5e-2 means "the
    # step moved the residuals by 5 % of the noise (RMS)"; a linear problem's remaining
    # error is then about cg_rtol times that. (float32 rounding alone moves them ~1 %.)
    rtol: float = 1e-3
    atol: float = 5e-2
    progress: bool = False
    # traced: the positivity switch is read from SolveArgs.positive (a value, not this
    # config's ``positivity``), so one compiled program serves both stages of a solve.
    traced: bool = False


class SolveArgs(eqx.Module):
    op: ProbeOperator
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]
    scale: Float[Array, "6 S S 3"]  # Jacobi scaling D (x = positive(D z))
    lam: Float[Array, ""]
    tau: Float[Array, ""]
    map_scale: Float[Array, ""]
    edge_w: Float[Array, "E 3"]  # per-edge prior weights (1: the plain quadratic prior)
    positive: Bool[Array, ""] | None = None  # x = positive(D z)? (read under SolveConfig.traced)
    # The prior's edge pairs, an argument: as a constant, the program would embed them
    # (0.4 MB at face 64) in each place they are used.
    pairs: Int[Array, "E 2"] | None = None


def map_from_z(z, args: SolveArgs, cfg: SolveConfig):
    v = args.scale * z
    if cfg.traced:
        return jnp.where(args.positive, positive(v, args.tau), v)
    return positive(v, args.tau) if cfg.positivity else v


def data_residual(x, args: SolveArgs):
    """Whitened residual ``(A x - y) / sigma``, one-sided where censored."""
    r = (apply_operator(args.op, x) - args.value) / args.sigma
    return jnp.where(args.censored, jnp.minimum(r, 0.0), r)


def prior_residual(x, args: SolveArgs, cfg: SolveConfig):
    d = edge_differences(x, args.pairs) / args.map_scale * jnp.sqrt(args.edge_w)
    if cfg.prior == "tv":
        d = robust_residual(d, "huber", cfg.prior_delta)
    elif cfg.prior not in ("smooth", "relative"):
        raise ValueError(f"unknown prior {cfg.prior!r}; use 'relative', 'smooth' or 'tv'")
    return jnp.sqrt(args.lam) * d


def residuals(z, args: SolveArgs, cfg: SolveConfig):
    x = map_from_z(z, args, cfg)
    r = robust_residual(data_residual(x, args), cfg.loss, cfg.delta)
    return (r, prior_residual(x, args, cfg))


@jax.jit
def diag_majoriser(op: ProbeOperator, sigma) -> Float[Array, "6 S S 3"]:
    """Diagonal of ``A^T W A`` with ``W = 1 / sigma^2``: ``sum_p w_p A_pj^2`` (exact,
    from the sparse entries; one segment sum)."""
    w = 1.0 / jnp.square(sigma)
    contrib = jnp.square(op.vals) * w[op.rows]
    n = 6 * op.size * op.size
    return jax.ops.segment_sum(contrib, op.cols, num_segments=n).reshape(6, op.size, op.size, 3)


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

    def args(self, lam, positive: bool | None = None) -> SolveArgs:
        """Solver arguments at prior weight ``lam``: the Jacobi scaling makes the
        Gauss-Newton matrix's diagonal uniform (``z`` is dimensionless, ~1). ``positive``:
        the positivity switch as a value (for :class:`SolveConfig` ``traced``), or None."""
        pos = None if positive is None else jnp.asarray(bool(positive))
        # Edge weights always as an array: one compiled set-up for every prior.
        full = self._replace(edge_w=self.edge_weights())
        return _solve_args(full, jnp.asarray(lam, jnp.float32), edge_pair_array(self.size), pos)

    def with_relative_prior(self, x: Float[Array, "6 S S 3"]) -> "Problem":
        """The prior made relative to the brightness of a first estimate ``x``:
        edge ``(i, j)`` weighted by ``w_ij = (s / (s + m_ij))^2``, ``m_ij = (x_i^+ + x_j^+) / 2``,
        ``s`` the map's radiance scale (module doc, ``"relative"`` prior)."""
        return self._replace(edge_w=_relative_edge_weights(jnp.asarray(x, jnp.float32), self.map_scale,
                                                           edge_pair_array(self.size)))


# Host-side set-up of each solve, one compiled program each (op by op, every call in a
# fresh process would pay a compilation or cache load per operation). The edge pairs are
# arguments, not constants: XLA would otherwise fold the whole Laplacian at compile time.
@jax.jit
def _solve_args(prob: Problem, lam: Float[Array, ""], pairs: Int[Array, "E 2"], positive) -> SolveArgs:
    ew = prob.edge_w  # Problem.args passes the weights as an array (ones for the plain prior)
    n = 6 * prob.size * prob.size
    # Diagonal of the weighted graph Laplacian: the sum of each texel's edge weights.
    deg = jax.ops.segment_sum(jnp.concatenate([ew, ew]), jnp.concatenate([pairs[:, 0], pairs[:, 1]]), num_segments=n)
    h = prob.h_data + lam * deg.reshape(prob.h_data.shape) / jnp.square(prob.map_scale)
    h_mean = jnp.mean(h)
    scale = prob.map_scale * jnp.sqrt(h_mean / jnp.maximum(h, 1e-12 * h_mean))
    return SolveArgs(prob.op, prob.value, prob.sigma, prob.censored, scale, lam, 1e-3 * prob.map_scale, prob.map_scale, ew,
                     positive, pairs)


@jax.jit
def _relative_edge_weights(x: Float[Array, "6 S S 3"], scale: Float[Array, ""], pairs: Int[Array, "E 2"]) -> Float[Array, "E 3"]:
    flat = jnp.maximum(x.reshape(-1, 3), 0.0)
    m = 0.5 * (flat[pairs[:, 0]] + flat[pairs[:, 1]])
    return jnp.square(scale / (scale + m))


def make_problem(data: ProbeData, size: int, interpolation: str = "bilinear") -> Problem:
    """Build the sparse operator for face ``size`` (``interpolation``: see
    :func:`~.operator.probe_operator`) and the solver's fixed arrays."""
    op = probe_operator(data.samples, size, interpolation)
    h_data, scale = _problem_arrays(op, data.value, data.sigma, data.censored, data.samples.reflectance)
    return Problem(op, data.value, data.sigma, data.censored, h_data, scale)


def bucket_size(n: int, steps_per_octave: int = 4) -> int:
    """The smallest ``ceil(2^(k / steps_per_octave))`` that is ``>= n`` (``n >= 1``): sizes
    that differ by less than a step share one bucket."""
    n = max(int(n), 1)
    k = int(np.ceil(steps_per_octave * np.log2(n)))
    while int(np.ceil(2.0 ** (k / steps_per_octave))) < n:  # guard log2's rounding
        k += 1
    while k > 0 and int(np.ceil(2.0 ** ((k - 1) / steps_per_octave))) >= n:
        k -= 1
    return int(np.ceil(2.0 ** (k / steps_per_octave)))


def pad_problem(prob: Problem, steps_per_octave: int = 4) -> Problem:
    """``prob`` with its pixels and operator entries padded to :func:`bucket_size`, so that
    photos whose balls differ by a few pixels share the compiled solve (a fresh process
    loads it from the persistent cache instead of compiling it anew).

    A padded pixel has no operator entries, value 0, sigma 1 and is censored: its one-sided
    residual ``min(A x - y, 0) / sigma`` is 0 for every map, so it adds nothing to the
    objective, its Jacobian or ``chi^2``, and is never counted as a datum. Padded entries
    have weight 0 and sit on the last (padded) row, so the rows stay sorted. ``h_data`` and
    ``map_scale`` are unchanged (the padding adds nothing to either).
    """
    op = prob.op
    p, nnz = op.num_pixels, int(op.rows.shape[0])
    p_pad, nnz_pad = bucket_size(p + 1, steps_per_octave), bucket_size(nnz, steps_per_octave)
    extra_p, extra_e = p_pad - p, nnz_pad - nnz
    rows = np.concatenate([np.asarray(op.rows), np.full(extra_e, p_pad - 1, np.int32)])
    cols = np.concatenate([np.asarray(op.cols), np.zeros(extra_e, np.int32)])
    vals = np.concatenate([np.asarray(op.vals), np.zeros((extra_e, 3), np.float32)])
    chans = prob.value.shape[-1]

    def rows_of(a, fill):
        a = np.asarray(a)
        return jnp.asarray(np.concatenate([a, np.full((extra_p, chans), fill, a.dtype)]))

    padded = ProbeOperator(jnp.asarray(rows), jnp.asarray(cols), jnp.asarray(vals), p_pad, op.size)
    return prob._replace(op=padded, value=rows_of(prob.value, 0.0), sigma=rows_of(prob.sigma, 1.0),
                         censored=rows_of(prob.censored, True))


def with_sigma(prob: Problem, sigma: Float[Array, "P 3"], reflectance: Float[Array, "P K 3"]) -> Problem:
    """``prob`` with the rows' noise replaced (the operator kept; the solver's diagonal and
    the map scale recomputed; a relative prior's edge weights kept)."""
    h_data, scale = _problem_arrays(prob.op, prob.value, sigma, prob.censored, reflectance)
    return prob._replace(sigma=sigma, h_data=h_data, map_scale=scale)


@jax.jit
def _problem_arrays(op: ProbeOperator, value, sigma, censored, reflectance):
    return diag_majoriser(op, sigma), map_scale(value, censored, jnp.mean(reflectance, axis=1))


def z_from_x(x, args: SolveArgs, cfg: SolveConfig):
    """The solver's variable for the map ``x`` (the inverse of :func:`map_from_z`)."""
    if cfg.traced:
        v = jnp.where(args.positive, positive_inverse(x, args.tau), x)
    else:
        v = positive_inverse(x, args.tau) if cfg.positivity else x
    return v / args.scale

class LinearizedProblem(NamedTuple):
    """The whitened problem linearised at a fitted map, per channel ``c`` (float64, scipy):
    ``data[c] = A_c^T W_c A_c``, ``rhs[c] = A_c^T W_c y_c``, ``priors[c] = D^T E_c D`` (the
    seam-aware graph Laplacian with the problem's edge weights ``E_c``), ``weights`` (P, 3) the active rows' ``W`` (0 for satisfied censored
    rows; IRLS-reduced for robust-loss outliers), ``ops[c] = A_c``, ``lam_unit`` the factor
    turning ``lam`` into the Laplacian's weight (``1 / s_x^2``)."""

    ops: list
    weights: np.ndarray
    values: np.ndarray
    data: list
    rhs: list
    priors: list
    lam_unit: float

    def hessian(self, c: int, lam: float):
        """``H_c = A_c^T W_c A_c + lam / s_x^2 D^T D`` (CSC)."""
        return (self.data[c] + lam * self.lam_unit * self.priors[c]).tocsc()


def linearize_problem(problem: Problem, x: np.ndarray, loss: str = "l2", delta: float = 3.0) -> LinearizedProblem:
    """The active set and robust weights at ``x``, and the sparse normal-equation pieces
    (see :class:`LinearizedProblem` and the module doc)."""
    size = problem.size
    n = 6 * size * size
    # The whitened residual (the operator's program is the face search's; the rest on the
    # host): a censored row is active where its bound is violated (r < 0), and then its
    # one-sided residual is r itself.
    m = np.asarray(apply_operator(problem.op, jnp.asarray(x, jnp.float32)))
    r = (m - np.asarray(problem.value, np.float32)) / np.asarray(problem.sigma, np.float32)
    censored = np.asarray(problem.censored)
    active = (~censored) | (r < 0)
    w = np.where(active, 1.0 / np.square(np.asarray(problem.sigma, np.float64)), 0.0)
    if loss in ("huber", "cauchy"):
        a = np.abs(r)
        w = w * (np.minimum(1.0, delta / np.maximum(a, 1e-12)) if loss == "huber" else 1.0 / (1.0 + (a / delta) ** 2))
    rows = np.asarray(problem.op.rows)
    cols = np.asarray(problem.op.cols)
    vals = np.asarray(problem.op.vals, np.float64)
    y = np.asarray(problem.value, np.float64)
    pairs = edge_pair_array(size)
    e = pairs.shape[0]
    d = sp.csr_matrix(
        (np.concatenate([np.ones(e), -np.ones(e)]), (np.tile(np.arange(e), 2), np.concatenate([pairs[:, 0], pairs[:, 1]]))),
        shape=(e, n),
    )
    ew = np.asarray(problem.edge_weights(), np.float64)
    ops, data, rhs, priors = [], [], [], []
    for c in range(3):
        a = sp.csr_matrix((vals[:, c], (rows, cols)), shape=(problem.op.num_pixels, n))
        ops.append(a)
        data.append((a.T @ sp.diags(w[:, c]) @ a).tocsc())
        rhs.append(a.T @ (w[:, c] * y[:, c]))
        priors.append((d.T @ sp.diags(ew[:, c]) @ d).tocsc())
    return LinearizedProblem(ops, w, y, data, rhs, priors, 1.0 / float(problem.map_scale) ** 2)

def sparse_identity(n: int):
    """The (n, n) identity as a scipy CSC matrix."""
    return sp.identity(n, format="csc")
