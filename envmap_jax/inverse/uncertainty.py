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
from .data import ProbeData
from .problem import Problem, linearize_problem, make_problem, sparse_identity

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
    order = None  # the fill-reducing ordering, shared by channels of one sparsity pattern
    for c, h in enumerate(hs):
        # A tiny ridge keeps H invertible when a whole connected region has no data and
        # no prior (lam = 0); it is far below any data or prior curvature.
        ridge = 1e-9 * max(float(h.diagonal().max()), 1e-30)
        if method == "exact":
            hd = h.toarray() + ridge * np.eye(n)
            var[:, c] = np.diag(np.linalg.inv(hd))
        elif method == "hutchinson":
            hr = (h + ridge * sparse_identity(n)).tocsc()
            hr.sort_indices()
            # Rademacher probes (as rng.choice([-1, 1]) draws them, at half its cost)
            v = np.array([-1.0, 1.0])[rng.integers(0, 2, size=(n, probes))]
            lu, p, order = _spd_lu(hr, order)
            var[:, c] = np.mean(v * _solve_blocks(lu, p, v), axis=1)
        else:
            raise ValueError(f"unknown method {method!r}; use 'auto', 'exact' or 'hutchinson'")
    std = np.sqrt(np.maximum(var, 0.0)).reshape(6, size, size, 3).astype(np.float32)
    label = method if method == "exact" else f"hutchinson-{probes}"
    return CubeMap(std), label

def _spd_lu(h, order):
    """Sparse LU of the SPD ``h`` (CSC): ``(lu, p, order)``. H is symmetric positive
    definite: a symmetric ordering and no pivoting halve the factor's fill-in against the
    default (COLAMD, partial pivoting). ``order``: a symmetric permutation found before,
    with the pattern (``indptr``, ``indices``) it was found on; reused where ``h`` has that
    pattern (``lu`` then factors ``h[p][:, p]``), else SuperLU's minimum degree orders
    ``h`` anew (``p`` None) and the ``order`` returned is the one it found."""
    opts = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if order is not None and np.array_equal(order[1], h.indptr) and np.array_equal(order[2], h.indices):
        return spla.splu(h[order[0]][:, order[0]].tocsc(), permc_spec="NATURAL", **opts), order[0], order
    lu = spla.splu(h, permc_spec="MMD_AT_PLUS_A", **opts)
    return lu, None, (np.argsort(lu.perm_c), h.indptr.copy(), h.indices.copy())


def _solve_blocks(lu, p, rhs, block: int = 16):
    """``h^-1 rhs`` from :func:`_spd_lu`'s factor, the right-hand sides in blocks
    (SuperLU's solve is fastest on a few columns at a time)."""
    out = np.empty_like(rhs)
    for i in range(0, rhs.shape[1], block):
        b = rhs[:, i:i + block]
        if p is None:
            out[:, i:i + block] = lu.solve(np.ascontiguousarray(b))
        else:
            out[p, i:i + block] = lu.solve(np.ascontiguousarray(b[p]))
    return out


def box_reduce(faces: np.ndarray, size: int) -> np.ndarray:
    """A (6, S, S, C) map as (6, size, size, C): the mean of each k x k block, k = S / size."""
    f = np.asarray(faces, np.float64)
    k = f.shape[1] // size
    return f.reshape(6, size, k, size, k, f.shape[-1]).mean(axis=(2, 4))


def coarse_posterior_std(
    problem: Problem,
    data: ProbeData,
    cube: CubeMap,
    prior_weight: float,
    size: int,
    *,
    interpolation: str = "bilinear",
    loss: str = "huber",
    delta: float = 3.0,
    probes: int = 48,
    seed: int = 0,
) -> tuple[CubeMap, str]:
    """:func:`posterior_std` of a face-``S`` fit estimated on the face-``size`` problem
    (``size`` dividing ``S``), for maps whose sparse factorisation would take minutes.

    The same data, prior weight and prior (the relative prior's weights taken from the
    fitted map box-reduced to ``size``), linearised at that reduced map; each coarse
    texel's std is given to the ``k x k`` texels it covers, times ``k`` (``k = S / size``):
    a texel ``k`` times finer sees ``k^2`` times fewer pixels, so where the data hold it
    its variance is ``k^2`` times larger. Where only the prior holds a texel (directions
    the ball does not show) this scaling is a rough guide, not the posterior. Returns the
    std (face ``S``) and the method label.
    """
    fine = problem.size
    if fine % size or size >= fine:
        raise ValueError(f"size {size} must divide the problem's face {fine} and be smaller")
    k = fine // size
    x = box_reduce(np.asarray(cube.faces), size)
    coarse = make_problem(data, size, interpolation)
    if problem.edge_w is not None:
        coarse = coarse.with_relative_prior(x.astype(np.float32))
    std, label = posterior_std(coarse, CubeMap(x.astype(np.float32)), prior_weight, loss=loss, delta=delta,
                               probes=probes, seed=seed)
    up = np.repeat(np.repeat(np.asarray(std.faces), k, axis=1), k, axis=2) * k
    return CubeMap(up.astype(np.float32)), f"{label} at face {size}, each std given to its {k}x{k} texels x{k}"


def observed_texels(std, value, threshold: float = 0.1) -> np.ndarray:
    """Texels (6, S, S) the photo determines: posterior std (mean over channels) below
    ``threshold`` times the median texel value of ``value`` (the fitted or true map)."""
    s = np.asarray(std, np.float64).mean(axis=-1)
    return s < threshold * float(np.median(np.asarray(value, np.float64)))
