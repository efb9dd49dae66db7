"""Posterior spread of a fitted map: per-texel standard deviation from the Gauss-Newton Hessian.

At the solution the (linearised, whitened) problem is ``min |W^1/2 (A x - y)|^2 + lam' |D x|^2``
per channel, so the Laplace approximation of the posterior has covariance
``H^-1``, ``H = A^T W A + lam' D^T D`` (``lam' = lam / s_x^2``, :mod:`.fit`), with ``W``
the inverse noise variances of the *active* rows: uncensored pixels, and censored ones
whose bound the map violates; satisfied censored pixels and robust-loss outliers (Huber
weight ``min(1, delta / |r|)``) carry (less or) no information. Texels that no pixel sees
are held only by the smoothness prior, so their variance is large: unseen directions come
out uncertain, as they should.

``diag(H^-1)``: exact (dense inverse, float64) when ``6 S^2 <= exact_limit``, else the
Hutchinson estimate ``mean_k v_k * H^-1 v_k`` over Rademacher probes ``v_k``, each solve
by a sparse LU factorisation of ``H`` (scipy), which costs one factorisation per channel.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..maps.cubemap import CubeMap
from .fit import Problem, _data_residual, _edge_pairs_np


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
    import jax.numpy as jnp
    import scipy.sparse as sp

    size = problem.size
    n = 6 * size * size
    args = problem.args(1.0)
    r = np.asarray(_data_residual(jnp.asarray(x, jnp.float32), args))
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
    pairs = _edge_pairs_np(size)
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


def posterior_std(
    problem: Problem,
    cube: CubeMap,
    prior_weight: float,
    *,
    loss: str = "huber",
    delta: float = 3.0,
    method: str = "auto",
    exact_limit: int = 2400,
    probes: int = 48,
    seed: int = 0,
) -> tuple[CubeMap, str]:
    """Per-texel posterior standard deviation (same shape as the map) and the method used
    (``"exact"`` or ``"hutchinson-<probes>"``); see the module doc."""
    import scipy.sparse.linalg as spla

    size = problem.size
    n = 6 * size * size
    lin = linearize_problem(problem, np.asarray(cube.faces), loss, delta)
    hs = [lin.hessian(c, prior_weight) for c in range(3)]
    if method == "auto":
        method = "exact" if n <= exact_limit else "hutchinson"
    var = np.zeros((n, 3))
    rng = np.random.default_rng(seed)
    for c, h in enumerate(hs):
        # A tiny ridge keeps H invertible when a whole connected region has no data and
        # no prior (lam = 0); it is far below any data or prior curvature.
        ridge = 1e-9 * max(float(h.diagonal().max()), 1e-30)
        if method == "exact":
            hd = h.toarray() + ridge * np.eye(n)
            var[:, c] = np.diag(np.linalg.inv(hd))
        elif method == "hutchinson":
            lu = spla.splu((h + ridge * _identity(n)).tocsc())
            v = rng.choice([-1.0, 1.0], size=(n, probes))
            var[:, c] = np.mean(v * lu.solve(v), axis=1)
        else:
            raise ValueError(f"unknown method {method!r}; use 'auto', 'exact' or 'hutchinson'")
    std = np.sqrt(np.maximum(var, 0.0)).reshape(6, size, size, 3).astype(np.float32)
    label = method if method == "exact" else f"hutchinson-{probes}"
    return CubeMap(std), label


def _identity(n):
    import scipy.sparse as sp

    return sp.identity(n, format="csc")
