"""Choosing the prior weight: the discrepancy principle, generalised cross-validation (GCV), and the misfit rule.

The discrepancy principle (:func:`~.solve.fit_map`, ``chi^2(lam) = N``)
needs the noise level to be right. When the model cannot reach it at any weight (a sun
finer than a texel, a ball that is not an ideal sphere: ``chi^2 / N > 1`` even at
``lam -> 0``), it pins at the smallest weight and the map fills with noise. GCV (Golub,
Heath & Wahba 1979) does not need the noise level: for the problem linearised at a fit
(:func:`~.problem.linearize_problem`; the active set of censored
rows and the robust IRLS weights held fixed),

    x_lam = H_lam^-1 A^T W y,   H_lam = A^T W A + lam / s_x^2 D^T D,
    GCV(lam) = N chi^2(lam) / (N - dof(lam))^2,
    chi^2(lam) = |W^1/2 (A x_lam - y)|^2,   dof(lam) = tr(H_lam^-1 A^T W A)

summed over the three channels (one ``lam`` for all), ``N`` the active rows. ``dof`` is
the trace of the influence matrix ``W^1/2 A H^-1 A^T W^1/2``, computed exactly (dense)
for small maps, else by Hutchinson's estimator ``mean_k v_k^T H^-1 (A^T W A) v_k`` with
the same Rademacher probes at every ``lam`` (so the curve is smooth in ``lam``). Every
solve is a sparse LU factorisation of ``H_lam`` (scipy): direct, so the curve does not
depend on an iterative solver's tolerance.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse.linalg as spla

from .problem import LinearizedProblem, sparse_identity

class GCVCurve(NamedTuple):
    """GCV evaluated at prior weights ``lams`` (ascending): ``gcv``, ``chi2`` (whitened
    residual), ``dof`` (effective number of parameters), ``num_data`` (active rows)."""

    lams: np.ndarray
    gcv: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    num_data: int

    def to_dict(self) -> dict:
        return {"prior_weight": self.lams.tolist(), "gcv": self.gcv.tolist(), "chi2": self.chi2.tolist(),
                "dof": self.dof.tolist(), "num_data": self.num_data}


def _gcv_point(lin: LinearizedProblem, lam: float, probes: np.ndarray | None, with_dof: bool = True) -> tuple[float, float]:
    """``(chi^2, dof)`` at one ``lam`` (all channels)."""
    chi2 = 0.0
    dof = 0.0
    for c in range(3):
        h = lin.hessian(c, lam)
        n = h.shape[0]
        # Texels no row sees and no prior couples (lam = 0) make H singular; a ridge far
        # below any data or prior curvature keeps the factorisation defined.
        ridge = 1e-10 * max(float(h.diagonal().max()), 1e-30)
        h = h + ridge * sparse_identity(n)
        lu = spla.splu(h)
        x = lu.solve(np.asarray(lin.rhs[c], np.float64))
        r = lin.ops[c] @ x - lin.values[:, c]
        chi2 += float(np.sum(lin.weights[:, c] * r * r))
        if not with_dof:
            continue
        if probes is None:
            dof += float(np.trace(lu.solve(lin.data[c].toarray())))
        else:
            dof += float(np.mean(np.sum(probes * lu.solve(lin.data[c] @ probes), axis=0)))
    return chi2, dof


def gcv_curve(lin: LinearizedProblem, lams, *, probes: int = 16, exact_limit: int = 1536, seed: int = 0) -> GCVCurve:
    """GCV at each prior weight in ``lams`` (module doc); exact traces when the map has
    at most ``exact_limit`` texels per channel, else ``probes`` Hutchinson probes."""
    lams = np.sort(np.asarray(lams, np.float64).ravel())
    n = lin.priors[0].shape[0]
    v = None
    if n > exact_limit:
        v = np.random.default_rng(seed).choice([-1.0, 1.0], size=(n, int(probes)))
    num = int(np.sum(lin.weights > 0))
    pts = [_gcv_point(lin, float(lam), v) for lam in lams]
    chi2 = np.array([p[0] for p in pts])
    dof = np.array([p[1] for p in pts])
    den = np.maximum(num - dof, 1e-9 * num)
    return GCVCurve(lams, num * chi2 / den**2, chi2, dof, num)


def gcv_prior_weight(
    lin: LinearizedProblem,
    lam_range: tuple[float, float] = (1e-6, 1e3),
    *,
    points: int = 10,
    refine: int = 4,
    probes: int = 16,
    exact_limit: int = 1536,
    seed: int = 0,
) -> tuple[float, GCVCurve]:
    """The GCV-minimising prior weight in ``lam_range`` and the curve it was read from.

    ``points`` log-spaced weights, then ``refine`` golden-section steps (in ``log lam``)
    in the bracket around the best grid point. A minimum at the end of the range is
    returned as is (the curve, in the report, shows it).
    """
    lo, hi = math.log(lam_range[0]), math.log(lam_range[1])
    grid = np.exp(np.linspace(lo, hi, int(points)))
    curve = gcv_curve(lin, grid, probes=probes, exact_limit=exact_limit, seed=seed)
    k = int(np.argmin(curve.gcv))
    lams, vals = list(curve.lams), list(curve.gcv)
    chi2, dof = list(curve.chi2), list(curve.dof)
    if 0 < k < len(grid) - 1 and refine > 0:
        a, b = math.log(grid[k - 1]), math.log(grid[k + 1])
        g = (math.sqrt(5.0) - 1.0) / 2.0
        cache: dict[float, float] = {}

        def f(t):
            if t not in cache:
                c = gcv_curve(lin, [math.exp(t)], probes=probes, exact_limit=exact_limit, seed=seed)
                cache[t] = float(c.gcv[0])
                lams.append(float(c.lams[0]))
                vals.append(float(c.gcv[0]))
                chi2.append(float(c.chi2[0]))
                dof.append(float(c.dof[0]))
            return cache[t]

        c, d = b - g * (b - a), a + g * (b - a)
        for _ in range(int(refine)):
            if f(c) < f(d):
                b, d = d, c
                c = b - g * (b - a)
            else:
                a, c = c, d
                d = a + g * (b - a)
    order = np.argsort(lams)
    full = GCVCurve(np.asarray(lams)[order], np.asarray(vals)[order], np.asarray(chi2)[order],
                    np.asarray(dof)[order], curve.num_data)
    best = float(full.lams[int(np.argmin(full.gcv))])
    return best, full


def misfit_prior_weight(
    lin: LinearizedProblem, lam_range: tuple[float, float] = (1e-6, 1e3), *, points: int = 19, slack: float = 1.0
) -> tuple[float, dict]:
    """The discrepancy principle with the misfit as the noise: the largest prior weight whose
    ``chi^2`` exceeds the least-regularised one by at most ``slack`` standard deviations of
    a ``chi^2_N`` variable, ``chi^2(lam) <= chi^2(lam_min) + slack sqrt(2 N)``.

    For when the model cannot reach the noise level (``chi^2 / N > 1`` at every weight: a
    sun finer than a texel, a ball that is not ideal). GCV is no help there: with many more
    rows than texels its curve can be nearly flat over many decades and its minimum
    arbitrary (a weight that smears a sun). This rule keeps every weight the data cannot tell apart from
    the best fit, and no more: a sun's few pixels, each many sigma from a smeared sun,
    stop the weight before it smears. ``chi^2`` at ``points`` log-spaced weights from the
    linearised problem (sparse LU, no traces), interpolated in ``log lam``.
    """
    lams = np.exp(np.linspace(math.log(lam_range[0]), math.log(lam_range[1]), int(points)))
    chi2 = np.array([_gcv_point(lin, float(v), None, with_dof=False)[0] for v in lams])
    num = int(np.sum(lin.weights > 0))
    target = float(chi2[0]) + float(slack) * math.sqrt(2.0 * num)
    below = np.nonzero(chi2 <= target)[0]
    k = int(below.max()) if below.size else 0
    if k >= len(lams) - 1:
        lam = float(lams[-1])
    else:
        # chi^2 grows with lam: interpolate log lam linearly in chi^2 between the bracket.
        t = (target - chi2[k]) / max(chi2[k + 1] - chi2[k], 1e-30)
        lam = float(math.exp(math.log(lams[k]) + min(max(t, 0.0), 1.0) * (math.log(lams[k + 1]) - math.log(lams[k]))))
    return lam, {"prior_weight": lams.tolist(), "chi2": chi2.tolist(), "target_chi2": target, "num_data": num}

def discrepancy_search(run, x_init, lam_range, max_solves, *, target_factor: float = 1.0, known=None,
                       start: float = 1e-2, floor_misfit: float | None = None, excess: float | None = None):
    """Morozov's discrepancy principle: ``lam`` with ``chi^2(lam) = c N`` (``c`` =
    ``target_factor``: 1 for a noise model that describes the misfit, the estimated
    overdispersion otherwise).

    ``run(lam, x_start) -> (x, record)`` solves at one weight. ``chi^2`` grows
    monotonically with ``lam`` from ``chi^2_0``, the least-smoothed fit's misfit. Without
    an estimate of ``chi^2_0``: a secant search on ``log chi^2`` against ``log lam``
    (slope clamped to [0.05, 2]). With one (``floor_misfit = chi^2_0 / N``, from a fit at
    the smallest weight: the pipeline's face search has one): the secant runs on the
    *excess* ``log(chi^2 - chi^2_0)``, which near the floor grows like ``lam^2`` and further
    up like ``lam^s``, ``s`` about 0.4-1 (a first step takes ``s = 0.75``, later ones the
    measured slope, clamped to [0.2, 3]), where ``log chi^2`` is flat: the search then
    needs two or three solves where the plain secant needs five or six, and it never solves
    near the floor, where the problem is worst conditioned. Either way a bracketed target
    is interpolated between the bracket's ends (kept within its inner 80 %); each solve is
    warm-started from the last; the search stops within 20 % of the target (or half the
    gap between ``known``'s misfit and the target, when narrower; with a floor: the
    excess within a factor 1.5), at a bound of
    ``lam_range`` or after ``max_solves`` solves. ``start``: the first weight tried.
    ``known``: ``(lam, x, record)`` of a solve already made (the secant's first point;
    when its misfit already reaches the target, no solve is made).
    ``excess``: with ``known`` a solve at the smallest weight, the target is
    ``chi^2_known + excess`` (absolute; ``target_factor`` unused) and the floor is
    ``chi^2_known`` itself (the secant's first point is then the first solve: the floor
    has no excess to take a slope from).
    Returns ``(x, record)`` of the solve closest to the target.
    """
    lo, hi = math.log(lam_range[0]), math.log(lam_range[1])
    pts, best = [], None
    floor = None

    absolute = None if excess is None or known is None else float(known[2]["chi2"]) + float(excess)

    def target_of(r):
        if absolute is not None:
            return math.log(max(absolute, 1e-30))
        return math.log(max(target_factor * r["num_data"], 1e-30))

    def miss(r):
        # Distance to the target in the search's ordinate: with a floor, the excess (a
        # target just above the floor is then met as closely as one far above it).
        if not r["finite"]:
            return math.inf
        if floor is None:
            return abs(math.log(max(r["chi2"], 1e-30)) - target_of(r))
        return abs(coord(r["chi2"]) - coord(math.exp(target_of(r))))

    # A later solve replaces the best one unless it is further from the target by more than
    # float32 rounding of chi^2: where chi^2 = N is out of reach, chi^2 is flat near the
    # floor, and the search's direction (toward the floor) must not hang on rounding.
    tie = 1e-4

    def coord(chi2):
        # The search's ordinate: log chi^2, or log of its excess over the floor.
        if floor is None:
            return math.log(max(chi2, 1e-30))
        return math.log(max(chi2 - floor, 1e-6 * floor))

    tol = math.log(1.2)
    if known is not None:
        lam_k, x_k, rec_k = known
        if absolute is None:
            pts.append((math.log(lam_k), rec_k["chi2"]))
        best = (x_k, rec_k)
        gap = target_of(rec_k) - math.log(max(rec_k["chi2"], 1e-30))
        if rec_k["finite"] and gap <= 0:
            return best  # the smallest weight already misfits at least the target: no search
        # A target just above the smallest weight's misfit (a model error estimated from it)
        # needs a band narrower than the gap, or the search would stop where it starts.
        tol = min(tol, 0.5 * gap)
    log_lam = min(max(math.log(start), lo), hi)
    x_cur, rec = run(math.exp(log_lam), x_init if best is None else best[0])
    pts.append((log_lam, rec["chi2"]))
    target_chi2 = math.exp(target_of(rec))
    if absolute is not None:
        floor = float(known[2]["chi2"])
    elif floor_misfit is not None and math.isfinite(floor_misfit) and floor_misfit * rec["num_data"] < 0.95 * target_chi2:
        floor = float(floor_misfit) * rec["num_data"]
    if best is None or miss(rec) <= miss(best[1]) + tie:
        best = (x_cur, rec)
    if floor is not None:
        tol = math.log(1.5)  # the excess within a factor 1.5: lam within about 1.5-3x
    for _ in range(max_solves - 1):
        if not rec["finite"] or miss(rec) < tol:
            break
        target = coord(target_chi2)
        cur = [(l, coord(c)) for l, c in pts]
        err = cur[-1][1] - target
        below = [p for p in cur if p[1] < target]
        above = [p for p in cur if p[1] > target]
        if below and above:
            # A bracket: interpolate the ordinate linearly in log lam between its ends.
            (l0, c0), (l1, c1) = max(below), min(above)
            t = (target - c0) / (c1 - c0) if c1 != c0 else 0.5
            new = l0 + min(max(t, 0.1), 0.9) * (l1 - l0)
        elif floor is not None:
            if len(cur) >= 2:
                (l0, c0), (l1, c1) = sorted(cur[-2:])
                slope = (c1 - c0) / (l1 - l0) if l1 != l0 else 0.75
                slope = min(max(slope, 0.2), 3.0)
            else:
                # From one point: the excess grows like lam^s, s about 0.75 (1 far above the
                # floor, where a target set by the texel count lies).
                slope = 1.0 if absolute is not None else 0.75
            new = cur[-1][0] - err / slope
        elif len(cur) == 1:
            new = log_lam - 1.5 * err
        else:
            (l0, c0), (l1, c1) = sorted(cur[-2:])
            slope = (c1 - c0) / (l1 - l0) if l1 != l0 else 0.5
            new = cur[-1][0] - err / min(max(slope, 0.05), 2.0)
        new = min(max(new, lo), hi)
        if abs(new - pts[-1][0]) < 1e-3:
            break  # pinned at a bound of lam_range
        log_lam = new
        x_cur, rec = run(math.exp(log_lam), x_cur)
        pts.append((log_lam, rec["chi2"]))
        if miss(rec) <= miss(best[1]) + tie:
            best = (x_cur, rec)
    return best
