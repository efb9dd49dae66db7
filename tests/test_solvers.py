"""inverse.solvers: RelativeCG's stopping tests against a float64 CG written out in numpy,
and the map solve's decrease test against the full CG budget."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from envmap_jax.inverse import ProbeData, ProbeView, SphereCircle, ball_samples, fit_map, parse_ball, render_samples
from envmap_jax.inverse.solvers import RelativeCG
from envmap_jax.maps.cubemap import CubeMap


def _chain(n: int = 300, shift: float = 1e-4) -> np.ndarray:
    """An ill-conditioned SPD matrix: the 1-D Laplacian plus a small shift (condition
    number ~ 4 / (shift + (pi / n)^2))."""
    a = 2.0 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    return a + shift * np.eye(n)


def _cg64(a: np.ndarray, b: np.ndarray, steps: int) -> tuple[list[np.ndarray], list[float]]:
    """Plain CG in float64 from 0: the iterates x_1..x_steps and each iteration's decrease
    of q(x) = x^T A x / 2 - b^T x."""
    x, r = np.zeros_like(b), b.copy()
    p, rr = r.copy(), float(r @ r)
    xs, dec = [], []
    for _ in range(steps):
        ap = a @ p
        alpha = rr / float(p @ ap)
        x = x + alpha * p
        r = r - alpha * ap
        dec.append(0.5 * alpha * rr)
        xs.append(x.copy())
        rr_new = float(r @ r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return xs, dec


def _solve(a, b, tol: float, **kw) -> tuple[np.ndarray, int]:
    """RelativeCG under jit, its decrease tolerance a traced value (as the map solve's)."""
    op = lx.MatrixLinearOperator(jnp.asarray(a, jnp.float32), lx.positive_semidefinite_tag)
    run = jax.jit(lambda v, t: lx.linear_solve(op, v, RelativeCG(decrease_atol=t, **kw), throw=False))
    sol = run(jnp.asarray(b, jnp.float32), jnp.asarray(tol, jnp.float32))
    return np.asarray(sol.value, np.float64), int(sol.stats["num_steps"])


def test_relative_cg_solves_a_well_conditioned_system_to_its_tolerance():
    rng = np.random.default_rng(0)
    m = rng.standard_normal((80, 80))
    a = m @ m.T / 80 + np.eye(80)
    b = rng.standard_normal(80)
    x, k = _solve(a, b, 0.0, rtol=1e-5, max_steps=200)
    exact = np.linalg.solve(a, b)
    assert k < 200
    assert np.linalg.norm(a @ x - b) <= 2e-5 * np.linalg.norm(b)
    assert np.linalg.norm(x - exact) <= 1e-4 * np.linalg.norm(exact)


@pytest.mark.parametrize("tol", [1e-2, 1e-4])
def test_relative_cg_decrease_test_stops_where_float64_cg_gains_less_than_it(tol):
    # b = A x_true, as in a fit: the data pin the well-conditioned modes, and the modes
    # of small eigenvalue carry little of b, and little gain.
    a = _chain()
    b = a @ np.random.default_rng(1).standard_normal(a.shape[0])
    xs, dec = _cg64(a, b, 300)
    # The float64 reference stops after the first iteration whose decrease is below tol.
    k_ref = next(i + 1 for i, d in enumerate(dec) if d < tol)
    x, k = _solve(a, b, tol, rtol=1e-12, max_steps=300)
    _, k_full = _solve(a, b, 0.0, rtol=1e-12, max_steps=300)
    assert 4 * k_ref < k_full  # the test ends the iteration early on this system
    assert abs(k - k_ref) <= 1  # float32 rounding may move the crossing by one iteration
    ref = xs[k - 1]
    assert np.linalg.norm(x - ref) <= 1e-4 * np.linalg.norm(ref)
    # What the stop leaves: the gain still available, against the whole gain.
    q = lambda v: 0.5 * v @ a @ v - b @ v  # noqa: E731
    q_min = q(np.linalg.solve(a, b))
    assert q(x) - q_min <= 1e-3 * abs(q_min)


def _random_map_problem() -> ProbeData:
    """A 96^2 orthographic chrome-ball photo of a face-16 map of random texels in [1, 2]
    (the model the solve fits), with Gaussian noise of 1e-2 of the median (seed 0)."""
    rng = np.random.default_rng(0)
    truth = CubeMap(jnp.asarray(1.0 + rng.random((6, 16, 16, 3)), jnp.float32))
    view = ProbeView(96, 96, SphereCircle(48.0, 48.0, 46.0))
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = render_samples(truth, smp)
    sig = jnp.full_like(y, 1e-2) * jnp.median(y)
    y = y + sig * jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
    return ProbeData(smp, y, sig, jnp.zeros(y.shape, bool))


@pytest.mark.parametrize("lam", [1e-4, 1e-1])
def test_map_solve_linear_stage_with_the_decrease_test_reaches_the_full_budget_loss(lam):
    data = _random_map_problem()
    kw = dict(size=16, prior_weight=lam, loss="l2", prior="smooth", positivity=False)
    full = fit_map(data, cg_decrease_atol=0.0, **kw)
    fast = fit_map(data, **kw)  # the default decrease test
    coarse = fit_map(data, cg_decrease_atol=1e4, raise_on_failure=False, **kw)  # negative control: far too loose
    lf, lq, lc = (f.history[-1]["loss"] for f in (full, fast, coarse))
    assert abs(lq - lf) <= 1e-3 * lf
    assert lc > 1.05 * lf  # the check sees a truncated solve
    x_full, x_fast = np.asarray(full.cube.faces), np.asarray(fast.cube.faces)
    assert np.linalg.norm(x_fast - x_full) <= 5e-3 * np.linalg.norm(x_full)
