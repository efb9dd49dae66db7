"""Least-squares solvers: the linear solvers inside each Gauss-Newton step, and the one
factory (:func:`least_squares_solver`) that builds every optimistix solver of the stage.

* :class:`RelativeCG`: CG on the normal equations that stops on a relative residual and
  treats non-positive curvature as the end of the iteration (float32-safe for ~1e5
  unknowns, where lineax's CG declares breakdown).
* :class:`SmallDenseLeastSquares`: the normal equations of an operator with a handful of
  columns, built by one ``jvp`` per column.
* :class:`EagerTrustRegion`: optimistix's classical trust region started at a small
  damping and relaxed whenever the quadratic model is within a factor two.
"""

from __future__ import annotations

from typing import Callable, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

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

    ``decrease_atol`` (a number or a traced scalar; 0 turns it off): the iteration also
    ends once one iteration lowers the quadratic ``q(x) = x^T A x / 2 - b^T x`` by less
    than it (CG's ``k``-th iteration lowers ``q`` by ``alpha_k r_k^T r_k / 2``). Inside
    Gauss-Newton, ``q`` is the model's change of the loss ``|r|^2 / 2``, so for whitened
    residuals this is a tolerance in units of ``chi^2 / 2``, where ``rtol`` alone is
    relative to the step's gradient and, on the small gradient of a warm start, asks
    for digits the data do not determine.
    """

    rtol: float
    max_steps: int
    decrease_atol: float | Array = 0.0

    def init(self, operator, options):
        del options
        return lx.linearise(operator)

    def compute(self, state, vector, options):
        del options
        b, unravel = ravel_pytree(vector)

        def mv(v):
            return ravel_pytree(state.mv(unravel(v)))[0]

        bb = jnp.dot(b, b)
        stop = jnp.square(self.rtol) * bb

        def cond(c):
            _, _, _, rr, k, done = c
            return (k < self.max_steps) & (rr > stop) & (~done)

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
            # This iteration lowered the quadratic 1/2 x^T A x - b^T x by alpha rr / 2.
            small = 0.5 * alpha * rr < self.decrease_atol
            return x, r, p, rr_new, k + 1, (~ok) | small

        init = (jnp.zeros_like(b), b, b, bb, jnp.array(0), jnp.array(False))
        x, _, _, _, k, _ = jax.lax.while_loop(cond, body, init)
        return unravel(x), lx.RESULTS.successful, {"num_steps": k, "max_steps": self.max_steps}

    def transpose(self, state, options):
        return state.transpose(), options

    def conj(self, state, options):
        return lx.conj(state), options

    def assume_full_rank(self):
        return False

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
        x0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), operator.in_structure())
        flat0, unravel = ravel_pytree(x0)
        basis = jnp.eye(flat0.shape[0], dtype=flat0.dtype)
        # (n, m): row k is A e_k; a Python loop on purpose (n is small and static; see above).
        cols = jnp.stack([ravel_pytree(operator.mv(unravel(basis[k])))[0] for k in range(flat0.shape[0])])
        return cols, unravel

    def compute(self, state, vector, options):
        del options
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

class EagerTrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust-region update, starting from ``initial_step_size``.

    optimistix starts LM at step size 1 (damping ``lambda = 1``, the size of the unit
    diagonal of our Jacobi-scaled Gauss-Newton matrix) and grows it only when the quadratic
    model predicts the reduction to within 1 %; on the lobes' curved landscape that keeps
    the damping high for tens of steps. Here the damping starts at ``1 / initial_step_size``
    and is relaxed whenever the prediction is within a factor 2 (Nocedal & Wright's
    usual constants: accept above 0.01, grow above 0.5)."""

    initial_step_size: float = 1e2

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda s: s.step_size, state, jnp.asarray(self.initial_step_size, jnp.float32))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        # At the optimum the predicted decrease falls below float32 rounding of the loss, so
        # the ratio test rejects every step and (termination being tested on accepted steps)
        # LM would spin to max_steps. Accept such a step when it is harmless (not worse
        # beyond rounding): the Cauchy test then ends the solve.
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = self.predict_reduction(y_diff, f_info)
        f0, f1 = f_info.as_min(), f_eval_info.as_min()
        tol = 1e-5 * jnp.abs(f0) + 1e-30
        settled = (-predicted <= tol) & (f1 <= f0 + tol)
        return step_size, accept | settled, result, state

def progress_printer(**kwargs):
    """optimistix ``verbose`` callback: step, loss and step size (not the huge ``y``)."""
    keep = ("num_steps", "loss_this_step", "step_size")
    names = [kwargs[k][0] for k in keep if k in kwargs]
    vals = [kwargs[k][1] for k in keep if k in kwargs]
    if names:
        jax.debug.print("fit: " + ", ".join(n + " {}" for n in names), *vals)

def _quiet(**kwargs):
    del kwargs


class GaussNewtonFamily(optx.AbstractGaussNewton):
    """An optimistix Gauss-Newton-type least-squares solver assembled from a descent and a
    search: Gauss-Newton (``NewtonDescent`` + unit ``LearningRate``), Levenberg-Marquardt
    (``DampedNewtonDescent`` + a trust region) or damped Gauss-Newton (``NewtonDescent`` +
    Armijo backtracking). Built by :func:`least_squares_solver`."""

    rtol: float
    atol: float
    norm: Callable
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    verbose: Callable


LinearKind = Literal["relcg", "cg", "qr", "cholesky", "small_dense"]


class SolverSpec(NamedTuple):
    """Static description of one optimistix least-squares solver (hashable: a jit key).

    ``method``: ``"gn"`` (Gauss-Newton), ``"lm"`` (Levenberg-Marquardt) or ``"gn_armijo"``
    (Gauss-Newton with Armijo backtracking). ``linear``: the linear solver of each step:
    ``"relcg"`` (:class:`RelativeCG` on the normal equations, matrix-free), ``"cg"``
    (lineax's CG, truncated at ``cg_steps``), ``"qr"`` (dense QR), ``"cholesky"`` (dense
    normal equations) or ``"small_dense"`` (:class:`SmallDenseLeastSquares`).
    ``trust_region``: for ``"lm"``, optimistix's ``"classical"`` update or
    :class:`EagerTrustRegion` (``"eager"``). ``rtol``/``atol``: optimistix's Cauchy
    termination on the accepted step (RMS norm). ``cg_rtol``, ``cg_steps``:
    :class:`RelativeCG`'s stopping tests. ``progress``: print each step."""

    method: Literal["gn", "lm", "gn_armijo"] = "gn"
    linear: LinearKind = "relcg"
    rtol: float = 1e-3
    atol: float = 5e-2
    cg_rtol: float = 1e-3
    cg_steps: int = 100
    trust_region: Literal["classical", "eager"] = "classical"
    progress: bool = False


def _linear_solver(spec: SolverSpec, decrease_atol) -> lx.AbstractLinearSolver:
    if spec.linear == "relcg":
        return lx.Normal(RelativeCG(rtol=spec.cg_rtol, max_steps=spec.cg_steps, decrease_atol=decrease_atol))
    if spec.linear == "cg":
        # lineax's own CG, truncated (no tolerance test, which it could not meet).
        return lx.Normal(lx.CG(rtol=0.0, atol=0.0, max_steps=spec.cg_steps))
    if spec.linear == "qr":
        return lx.QR()  # dense: materialises the Jacobian (for comparison only)
    if spec.linear == "cholesky":
        return lx.Normal(lx.Cholesky())
    if spec.linear == "small_dense":
        return SmallDenseLeastSquares()
    raise ValueError(f"unknown linear solver {spec.linear!r}; use one of {LinearKind.__args__}")


def least_squares_solver(spec: SolverSpec, *, cg_decrease_atol: float | Float[Array, ""] = 0.0) -> GaussNewtonFamily:
    """The one factory of every optimistix least-squares solver in the inverse stage (the
    map solve, the parametric fit and the view alignment). ``cg_decrease_atol``:
    :class:`RelativeCG`'s decrease test (0: off), a number or a traced value (the map
    solve sets it per stage inside one program, so it is not part of the static spec). Raises ``ValueError`` for an unknown method, linear solver or trust region."""
    linear = _linear_solver(spec, cg_decrease_atol)
    verbose = progress_printer if spec.progress else _quiet
    if spec.method == "gn":
        descent, search = optx.NewtonDescent(linear_solver=linear), optx.LearningRate(1.0)
    elif spec.method == "gn_armijo":
        descent = optx.NewtonDescent(linear_solver=linear)
        search = optx.BacktrackingArmijo(decrease_factor=0.5, slope=0.1)
    elif spec.method == "lm":
        descent = optx.DampedNewtonDescent(linear_solver=linear)
        if spec.trust_region == "classical":
            search = optx.ClassicalTrustRegion()
        elif spec.trust_region == "eager":
            search = EagerTrustRegion(high_cutoff=0.5, low_cutoff=0.01, high_constant=3.0, low_constant=0.25)
        else:
            raise ValueError(f"unknown trust region {spec.trust_region!r}; use 'classical' or 'eager'")
    else:
        raise ValueError(f"unknown solver {spec.method!r}; use 'gn', 'lm' or 'gn_armijo'")
    return GaussNewtonFamily(spec.rtol, spec.atol, optx.rms_norm, descent, search, verbose)
