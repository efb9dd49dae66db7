"""Posterior spread of a fitted map: per-texel standard deviation from the Gauss-Newton Hessian.

At the solution the (linearised, whitened) problem is ``min |W^1/2 (A x - y)|^2 + lam' |D x|^2``
per channel, so the Laplace approximation of the posterior has covariance
``H^-1``, ``H = A^T W A + lam' D^T D`` (``lam' = lam / s_x^2``, :mod:`.problem`), with ``W``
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

import numpy as np
import scipy.sparse.linalg as spla

from ..maps.cubemap import CubeMap
from .problem import Problem, linearize_problem, sparse_identity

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
            # H is symmetric positive definite: a symmetric ordering and no pivoting halve
            # the factor's fill-in against the default (COLAMD, partial pivoting).
            lu = spla.splu((h + ridge * sparse_identity(n)).tocsc(), permc_spec="MMD_AT_PLUS_A",
                           diag_pivot_thresh=0.0, options={"SymmetricMode": True})
            v = rng.choice([-1.0, 1.0], size=(n, probes))
            var[:, c] = np.mean(v * lu.solve(v), axis=1)
        else:
            raise ValueError(f"unknown method {method!r}; use 'auto', 'exact' or 'hutchinson'")
    std = np.sqrt(np.maximum(var, 0.0)).reshape(6, size, size, 3).astype(np.float32)
    label = method if method == "exact" else f"hutchinson-{probes}"
    return CubeMap(std), label

def observed_texels(std, value, threshold: float = 0.1) -> np.ndarray:
    """Texels (6, S, S) the photo determines: posterior std (mean over channels) below
    ``threshold`` times the median texel value of ``value`` (the fitted or true map)."""
    s = np.asarray(std, np.float64).mean(axis=-1)
    return s < threshold * float(np.median(np.asarray(value, np.float64)))
