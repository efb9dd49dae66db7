"""The roughness of a glossy probe ball, fitted from its photo.

A sharper ball under a blurrier map explains the same photo (GGX lobes compose nearly
under convolution), so the photo bounds the roughness from above only; of all the balls
the photo allows, :func:`fit_roughness` takes the roughest (the sharpest map), "allows"
being the discrepancy principle on coarse exact map fits (:func:`coarse_map_misfit`).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..errors import MaterialError
from .data import ProbeData
from .model import ProbeView, parse_ball
from .operator import edge_pair_array
from .photo import Photo, photo_from_array
from .problem import make_problem
from .samples import ball_samples

class RoughnessFit(NamedTuple):
    """Result of :func:`fit_roughness`: the estimate ``roughness``; ``curve`` (N, 2), every
    evaluated (roughness, misfit) pair sorted by roughness, the misfit being chi^2 per
    datum of the coarse map fit at that roughness; ``level`` the misfit the estimate
    reaches; the ``face_size``, ``prior_weight`` and ``lobe_samples`` used;
    ``evaluations``, ``solves`` (Cholesky solves per evaluation and channel) and wall
    time ``time_s``."""

    roughness: float
    curve: np.ndarray
    level: float
    face_size: int
    prior_weight: float
    lobe_samples: int
    evaluations: int
    solves: list
    time_s: float


def nonnegative_qp(normal: np.ndarray, rhs: np.ndarray, passive: np.ndarray | None = None,
                    max_iter: int = 2000) -> tuple[np.ndarray, np.ndarray, int]:
    """``argmin_{x >= 0} x^T N x / 2 - b^T x`` for a positive definite ``N`` (dense): the
    active-set method of Lawson & Hanson in its normal-equation form (Bro & de Jong 1997),
    warm-started and adding variables in blocks.

    ``x`` stays feasible and the objective never rises: solve the free ("passive") block
    ``N_PP z_P = b_P``; where ``z`` leaves the orthant, step from ``x`` toward ``z`` only
    until the first free variable reaches 0 and fix it there; once ``z_P > 0``, take it,
    and free every fixed variable whose gradient ``b - N x`` is positive; stop when none
    is (the KKT conditions). ``passive``: the starting free set (default: where the
    unconstrained minimiser is positive; a similar problem's set is better), which
    leaves a handful of Cholesky solves. Returns ``(x, free set, Cholesky solves)``.
    """
    n = rhs.shape[0]
    solves = 0

    def solve(free):
        nonlocal solves
        z = np.zeros(n)
        if free.any():
            z[free] = sla.cho_solve(sla.cho_factor(normal[np.ix_(free, free)], lower=True, check_finite=False),
                                    rhs[free])
        solves += 1
        return z

    if passive is None:
        passive = solve(np.ones(n, bool)) > 0
    free = np.asarray(passive, bool).copy()
    # A feasible start with x > 0 on the free set: drop the free variables the guess's
    # solution sends negative until none is (each pass only removes variables).
    z = solve(free)
    while np.any(z[free] <= 0.0):
        free &= z > 0.0
        z = solve(free)
    x = z
    tol = 1e-10 * max(float(np.abs(rhs).max()), 1e-300)
    for _ in range(max_iter):
        grad = rhs - normal @ x
        grad[free] = -np.inf
        best = int(np.argmax(grad))
        if not grad[best] > tol:
            break
        free[best] = True
        z = solve(free)
        while np.any(z[free] <= 0.0):
            bad = free & (z <= 0.0)
            step = float(np.min(x[bad] / np.maximum(x[bad] - z[bad], 1e-300)))
            x = x + step * (z - x)
            free &= x > 1e-14 * max(float(x.max()), 1e-300)
            x[~free] = 0.0
            z = solve(free)
        x = z
    return x, free, solves


class CoarseFit(NamedTuple):
    """Result of :func:`coarse_map_misfit`: ``map`` (6, S, S, C) for the fitted channels,
    ``misfit`` chi^2 per datum, ``free`` (C, 6 S^2) the texels positivity leaves free,
    ``solves`` the Cholesky solves per channel."""

    map: np.ndarray
    misfit: float
    free: np.ndarray
    solves: tuple


def coarse_map_misfit(problem, prior_weight: float, channels=(0, 1, 2), *, positive: bool = True,
                      free: np.ndarray | None = None) -> CoarseFit:
    """A map and its data misfit for the l2 loss and a fixed prior weight: the objective of
    :func:`~.solve.fit_map` (``loss="l2"``, given ``prior_weight``), solved exactly, per
    channel in ``channels``.

    ``min (A x - y)^T W (A x - y) + (lam / s_x^2) |D x|^2`` on the dense normal equations
    (float64; ``W`` the inverse noise variances, 0 for censored entries, which carry only
    a bound; ``D`` the texel differences of :func:`~.operator.edge_pairs`; ``s_x`` the
    problem's map scale), subject to ``x >= 0`` when ``positive`` (:func:`nonnegative_qp`,
    started from the free sets ``free`` (C, 6 S^2) when given: the minimiser fit_map's
    softplus positivity approaches), else one Cholesky solve. Dense, so for small faces (at most
    32). ``problem``: a :class:`~.problem.Problem` (:func:`~.problem.make_problem`). The misfit
    is ``chi^2 / N`` over the uncensored entries of the channels.
    """
    size = problem.size
    n = 6 * size * size
    if size > 32:
        raise ValueError(f"coarse_map_misfit solves densely: use a face of at most 32, not {size}")
    rows = np.asarray(problem.op.rows)
    cols = np.asarray(problem.op.cols)
    vals = np.asarray(problem.op.vals, np.float64)
    y = np.asarray(problem.value, np.float64)
    w = np.where(np.asarray(problem.censored), 0.0, 1.0 / np.square(np.asarray(problem.sigma, np.float64)))
    pairs = edge_pair_array(size)
    e = pairs.shape[0]
    d = sp.csr_matrix((np.concatenate([np.ones(e), -np.ones(e)]),
                       (np.tile(np.arange(e), 2), pairs.T.reshape(-1))), shape=(e, n))
    lap = ((d.T @ d) * (float(prior_weight) / float(problem.map_scale) ** 2)).toarray()
    channels = tuple(int(c) for c in channels)
    x = np.zeros((n, len(channels)))
    free_out = np.ones((len(channels), n), bool)
    solves = []
    chi2, count = 0.0, 0
    for j, c in enumerate(channels):
        a = sp.csr_matrix((vals[:, c], (rows, cols)), shape=(problem.op.num_pixels, n))
        normal = (a.T @ sp.diags(w[:, c]) @ a).toarray() + lap
        rhs = a.T @ (w[:, c] * y[:, c])
        if positive:
            start = None if free is None else free[min(j, len(free) - 1)]
            x[:, j], free_out[j], k = nonnegative_qp(normal, rhs, start)
        else:
            x[:, j], k = sla.cho_solve(sla.cho_factor(normal, lower=True, check_finite=False), rhs), 1
        solves.append(k)
        r = (a @ x[:, j] - y[:, c]) * np.sqrt(w[:, c])
        chi2 += float(np.sum(r * r))
        count += int(np.count_nonzero(w[:, c]))
    return CoarseFit(x.reshape(6, size, size, len(channels)), chi2 / max(count, 1), free_out, tuple(solves))


def _crossing(r0: float, m0: float, r1: float, m1: float, level: float) -> float:
    """Log-log interpolation of where the misfit reaches ``level`` between two candidates."""
    if m1 <= m0:
        return r1
    t = (math.log(level) - math.log(m0)) / (math.log(m1) - math.log(m0))
    return float(math.exp(math.log(r0) + min(max(t, 0.0), 1.0) * (math.log(r1) - math.log(r0))))


def fit_roughness(
    photo,
    view: ProbeView,
    ball="chrome",
    *,
    bounds: tuple[float, float] = (0.1, 0.8),
    face_size: int = 16,
    prior_weight: float = 1e-2,
    target: float = 1.0,
    grid: int = 7,
    refine: int = 4,
    spp: int = 1,
    lobe_samples: int = 128,
    margin: float = 1.0,
    model_error: float = 0.02,
    channels=(1,),
    positive: bool = False,
) -> RoughnessFit:
    """The ball's roughness from one photo: the roughest ball that still fits the photo to
    its noise, by a 1-D search in log roughness.

    Each candidate ``r`` gets a coarse map fit (face ``face_size``, l2 loss, smoothness
    prior of fixed weight ``prior_weight``; :func:`coarse_map_misfit`: fit_map's objective
    solved exactly, on ``channels``, by default green only), scored by its data misfit
    ``m(r) = chi^2 / N`` with ``sigma^2 = sigma_photo^2 + (model_error y)^2``. ``grid``
    candidates evenly spaced in log ``r`` over ``bounds``, then ``refine`` bisection steps
    (log ``r``) on the bracket where ``m`` first reaches the level ``max(target, 2 m_min)``
    beyond its minimum; the estimate is the log-log interpolated crossing.

    Why not the minimum of ``m``. A sharper ball under a blurrier map explains the same
    photo: GGX lobes compose (nearly) under convolution, so for ``r < r_true`` the map
    ``B x_true`` (``B`` a blur, direction-dependent like the lobe's foreshortening near
    the rim) reproduces the photo, while ``r > r_true`` needs a *sharpened* map, which the
    smoothness prior penalises and the finite face limits. ``m(r)`` is therefore low and
    flat-ish for ``r <= r_true`` and rises steeply beyond: the photo bounds the roughness
    from above only. The low part even slopes the wrong way (a sharper ball restores
    detail the coarse face cannot hold), so the minimum lands far below ``r_true``
    (measured, 64^2 photos: at r = 0.1, the lower bound, for r_true = 0.3 and 0.4). A
    convex, shift-invariant smoothness prior cannot pick the right point either: a blur
    is an average of shifts, so by Jensen it never raises the prior, which therefore
    favours the sharp-ball, blurry-map end.

    What breaks the tie is a prior *choice*, stated: of all the balls the photo allows,
    take the roughest -- the sharpest map, attributing to the scene no blur the ball can
    explain (real maps have sharp edges and compact sources). "Allows" is Morozov's
    discrepancy principle, as for the prior weight of :func:`~.solve.fit_map`: the
    roughest ``r`` with ``chi^2 / N <= target`` (1: the noise level), or twice the
    plateau if the coarse map cannot reach the noise at all. The smoothness prior's part
    is to make the rise steep and the crossing well defined: it stops the map from
    deconvolving its way after a too-rough ball. So must the data: with fewer ball pixels
    than texels the map deconvolves freely (measured, 48^2 photo, face 16, r_true = 0.4:
    crossing at 0.63; with positivity, ``positive=True``, an exact but slower
    non-negative solve, 0.43), so that case is refused unless ``positive``. The estimate
    errs high by what the noise cannot rule out.

    For wide lobes (r above about 0.45) the rise is shallow and face 16 deconvolves too
    easily: use it for r ~0.25-0.45 (faces several times
    :func:`~.resolution.glossy_face_size` of ``r_true``; the operator accurate to well
    under ``model_error``: ``lobe_samples * spp^2 = 128`` samples per pixel; the accuracy
    against Mitsuba renders is in tests/test_glossy.py).

    ``photo``: a :class:`~.photo.Photo` or a linear (H, W, 3) array (HDR); ``view`` its
    :class:`~.model.ProbeView`; ``ball``: the Fresnel and tint (its roughness is
    ignored). Returns ``bounds[1]`` when no candidate reaches the level (the ball is at
    least that rough) and ``bounds[0]`` when the misfit is above it from the start.
    Raises :class:`MaterialError` for bad ``bounds``.
    """
    t0 = time.perf_counter()
    base = parse_ball(ball)
    lo, hi = (float(b) for b in bounds)
    if not (0.0 < lo < hi <= 1.0):
        raise MaterialError(f"roughness bounds must satisfy 0 < low < high <= 1; got {bounds}")
    if not isinstance(photo, Photo):
        photo = photo_from_array(np.asarray(photo, np.float32), hdr=True)
    lin_img = np.asarray(photo.linear, np.float64).reshape(-1, 3)
    sig_img = np.asarray(photo.sigma, np.float64).reshape(-1, 3)
    cen_img = np.asarray(photo.clipped).reshape(-1, 3)
    cache: dict[float, float] = {}
    warm: dict[float, np.ndarray] = {}
    solves: list = []

    def misfit(r: float) -> float:
        r = float(r)
        if r not in cache:
            smp = ball_samples(view, base.with_roughness(r), spp=spp, margin=margin, lobe_samples=lobe_samples)
            pix = np.asarray(smp.pixel)
            val = lin_img[pix]
            sig = np.sqrt(sig_img[pix] ** 2 + (model_error * val) ** 2)
            sig = np.maximum(sig, 1e-4 * max(float(np.median(val)), 1e-12))
            data = ProbeData(smp, jnp.asarray(val, jnp.float32), jnp.asarray(sig, jnp.float32),
                             jnp.asarray(cen_img[pix]))
            # Warm start positivity's free set from the nearest roughness already fitted.
            near = min(warm, key=lambda q: abs(math.log(q / r))) if warm else None
            prob = make_problem(data, face_size)
            if positive is False and prob.op.num_pixels < 6 * face_size * face_size:
                raise ValueError(
                    f"fit_roughness needs more ball pixels ({prob.op.num_pixels}) than map texels "
                    f"(6 x {face_size}^2): an underdetermined map deconvolves freely; use a smaller face_size"
                )
            res = coarse_map_misfit(prob, prior_weight, channels, positive=positive,
                                    free=None if near is None else warm[near])
            warm[r] = res.free
            cache[r] = res.misfit
            solves.append(res.solves)
        return cache[r]

    def curve() -> np.ndarray:
        return np.array(sorted(cache.items()), np.float64)

    for g in np.exp(np.linspace(math.log(lo), math.log(hi), int(grid))):
        misfit(g)
    c = curve()
    i0 = int(np.argmin(c[:, 1]))
    level = max(float(target), 2.0 * float(c[i0, 1]))
    above = np.nonzero((np.arange(len(c)) > i0) & (c[:, 1] >= level))[0]
    if not above.size:
        r_hat = hi
    elif above[0] == 0:
        r_hat = lo
    else:
        a, b = float(c[above[0] - 1, 0]), float(c[above[0], 0])
        for _ in range(int(refine)):
            mid = math.sqrt(a * b)
            if misfit(mid) >= level:
                b = mid
            else:
                a = mid
        r_hat = _crossing(a, cache[a], b, cache[b], level)
    c = curve()
    return RoughnessFit(r_hat, c, level, int(face_size), float(prior_weight), int(lobe_samples), len(cache),
                        solves, time.perf_counter() - t0)
