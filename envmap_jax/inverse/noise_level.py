"""The noise level of a fit, estimated from the data: the model error the photo's own noise leaves out.

The data's noise model (:mod:`.data`) is

    sigma_p^2(k, s) = s^2 sigma_photo,p^2 + (k M_p)^2,

``sigma_photo`` the photo's noise (:mod:`.noise`, or the bracket merge's), ``M_p`` the
photo's local maximum over a window of a few texels, ``k`` the relative model error (a
cube of finite resolution misplaces detail finer than a texel, a real ball is not an
ideal sphere, a JPEG's blocks and its demosaicing are not in the model) and ``s`` a
scale on the photo's noise (1 unless that noise alone already over-explains the misfit).
A fixed ``k`` is wrong both ways: on a real JPEG the misfit is tens of times the noise
(``chi^2 / N`` of 10-60 at every prior weight, so the discrepancy principle has no
solution and pins the weight at its floor), on a fine map of a large clean photo it is a
fraction of it (the principle then pins the weight at its ceiling).

The estimate, from a least-smoothed fit ``x_0`` of the face chosen (prior weight near 0,
so ``x_0`` is what the texels can fit and the residual ``r = A x_0 - y`` is what they
cannot): where the model holds, ``E r_p^2 = (1 - h_p) sigma_p^2`` with leverage
``h_p``, on average ``dof / N`` (``dof``: the texel channels the pixels determine). A
sun finer than a texel leaves a residual no weight removes, in a few pixels, many sigma
out: the scale is therefore matched by *medians*, not means. The misfit a cube cannot
hold sits in the bright part of the photo (near a sun, a lamp's edge), where ``k M``
dominates, while the dark majority sees the photo's noise; one median over all pixels
would see only the latter. So the entries are binned by ``t^2 = M^2 / sigma_photo^2``
(16 bins of equal count), and in each

    median_b  r^2 / sigma_photo^2  =  q (1 - dof / N) (s^2 + k^2 t_b^2),     q = 0.4549 (median of chi^2_1),

``t_b^2`` the bin's median, is fitted for ``s^2, k^2 >= 0`` by non-negative least squares
in relative terms (each bin's median has the same relative error). The entries a
clipped pixel censors are left out; above ``2^18`` entries a fixed subsample (seed 0) is
used.

The prior weight is then chosen by the discrepancy principle on that noise, with the
unmodelled residual held as it is: ``chi^2(lam) = chi^2_0 + dof`` (where the model holds,
``E chi^2_0 = N - dof`` and this is Morozov's ``chi^2 = N``). Spreading a sun's residual
over the noise instead (a mean-matched scale) would smooth every other source in the map.
A sum over every row still lets the prior dim a sun's few pixels for the many others'
sake, so the brightest entries (:func:`bright_rows`) keep a discrepancy of their own:
their misfit may rise by at most one per entry over the least-smoothed fit's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from scipy.optimize import nnls

from .data import ProbeData
from .operator import apply_operator
from .photo import local_max
from .problem import Problem, with_sigma

_MEDIAN_CHI2_1 = 0.45493642311957283
_MAX_ENTRIES = 1 << 18
_BINS = 16


class NoiseLevel(NamedTuple):
    """The estimate of :func:`estimate_noise_level` (module doc).

    ``model_error`` ``k`` and ``photo_scale`` ``s`` (either may be 0); ``dof`` the texel channels the
    pixels determine (the leverage correction); ``num_data`` the active entries of the
    least-smoothed fit; ``floor_misfit`` its ``chi^2 / N`` in the estimated noise,
    ``target_misfit`` the discrepancy target ``(chi^2_0 + dof) / N``; ``window`` the
    local-maximum window (pixels); ``face`` the face it was estimated at.
    """

    model_error: float
    photo_scale: float
    dof: float
    num_data: int
    floor_misfit: float
    target_misfit: float
    window: int
    face: int

    @property
    def rule(self) -> str:
        return (f"sigma^2 = s^2 sigma_photo^2 + (k M)^2, M the local maximum over {self.window}x{self.window} pixels; "
                f"k = {self.model_error:.3g}, s = {self.photo_scale:.3g} from the least-smoothed fit at face {self.face}: "
                f"per bin of M / sigma_photo, median r^2 / sigma_photo^2 = 0.455 (1 - dof / N) (s^2 + k^2 M^2 / "
                f"sigma_photo^2), dof = {self.dof:.0f} of N = {self.num_data}")

    def to_dict(self) -> dict:
        return {"model_error": self.model_error, "photo_scale": self.photo_scale, "dof": self.dof,
                "num_data": self.num_data, "floor_misfit": self.floor_misfit, "target_misfit": self.target_misfit,
                "window": self.window, "face": self.face, "rule": self.rule}


# A source this many times the median pixel dominates the light (as choose_interpolation's test).
BRIGHT = 100.0


def bright_rows(data: ProbeData) -> np.ndarray:
    """(P, 3) bool: the unclipped entries above ``BRIGHT`` times the median unclipped value
    (a sun, a lamp). The prior weight's discrepancy sums over every row, so a few such
    pixels could be dimmed for the many others' sake; :func:`~.solve.fit_map` guards them
    (their misfit may rise by at most one per entry over the least-smoothed fit)."""
    y = np.asarray(data.value, np.float64)
    cen = np.asarray(data.censored)
    if not (~cen).any():
        return np.zeros(y.shape, bool)
    return (~cen) & (y > BRIGHT * max(float(np.median(y[~cen])), 1e-30))


def determined_dof(problem: Problem) -> float:
    """The texel channels the pixels determine at a vanishing prior weight: per channel,
    the texels some pixel sees, at most the pixels that see them (``3 min(seen, P)``,
    and below ``0.99 N``, the active entries)."""
    seen = np.zeros(6 * problem.size * problem.size, bool)
    seen[np.asarray(problem.op.cols)] = True
    n = float(np.sum(~np.asarray(problem.censored)))
    return min(3.0 * min(float(seen.sum()), float(problem.op.num_pixels)), 0.99 * max(n, 1.0))


def _binned_scale(r2, sp2, m2, target: float, bins: int = _BINS) -> tuple[float, float]:
    """``(s, k)`` from the residual (module doc): per bin of ``t^2 = M^2 / sigma_photo^2``
    (equal counts), ``median(r^2 / sigma_photo^2) / target`` against ``s^2 + k^2 t^2``
    at the bin's median ``t^2``, fitted in relative terms (each bin's median has the same
    relative error), non-negative."""
    t2 = m2 / sp2
    ratio = r2 / sp2
    order = np.argsort(t2, kind="stable")
    rows, ys = [], []
    for g in np.array_split(order, min(bins, max(order.size // 50, 1))):
        if g.size == 0:
            continue
        rows.append([1.0, float(np.median(t2[g]))])
        ys.append(max(float(np.median(ratio[g])) / target, 1e-30))
    a = np.asarray(rows) / np.asarray(ys)[:, None]
    (s2, k2), _ = nnls(a, np.ones(len(ys)))
    return math.sqrt(max(s2, 0.0)), math.sqrt(max(k2, 0.0))


def estimate_noise_level(photo, data: ProbeData, problem: Problem, x0, window: int) -> tuple[NoiseLevel, ProbeData, Problem]:
    """The noise of ``data``'s rows re-estimated from the least-smoothed fit ``x0``
    (6, S, S, 3) of ``problem`` (module doc).

    Arguments:
        photo: the working :class:`~.photo.Photo` the rows were read from (its
            ``sigma`` is ``sigma_photo``, its ``linear`` gives ``M``).
        data, problem: the rows and the problem at the face chosen.
        x0: the least-smoothed map (prior weight near 0).
        window: the local-maximum window, pixels (:func:`~.resolution.texel_window`).

    Returns:
        ``(level, data, problem)``: the :class:`NoiseLevel`, and the rows and problem
        with ``sigma`` replaced (the operator is unchanged).
    """
    pix = np.asarray(data.samples.pixel)
    y = np.asarray(data.value, np.float64)
    cen = np.asarray(data.censored)
    sp = np.asarray(photo.sigma, np.float64).reshape(-1, 3)[pix]
    m = local_max(photo.linear, window).reshape(-1)[pix][:, None] * np.ones((1, 3))
    model = np.asarray(apply_operator(problem.op, jnp.asarray(x0, jnp.float32)), np.float64)
    r = model - y
    dof = determined_dof(problem)
    keep = ~cen
    r2, sp2, m2 = (np.square(a[keep]) for a in (r, sp, m))
    if r2.size > _MAX_ENTRIES:
        sel = np.random.default_rng(0).choice(r2.size, _MAX_ENTRIES, replace=False)
        r2, sp2, m2 = r2[sel], sp2[sel], m2[sel]
    n_keep = max(int(keep.sum()), 1)
    target = _MEDIAN_CHI2_1 * max(1.0 - dof / n_keep, 0.01)
    # The same floor as probe_data's: a noise-free photo stays well posed.
    floor = 1e-4 * max(float(np.median(y[keep])) if keep.any() else 1.0, 1e-12)
    sp2 = np.maximum(sp2, floor * floor)
    s, k = _binned_scale(r2, sp2, m2, target)
    sigma = np.sqrt(np.maximum(s * s * sp * sp, floor * floor) + np.square(k * m)).astype(np.float32)
    active = (~cen) | (r < 0)
    chi2 = float(np.sum(np.where(active, np.square(r) / np.square(sigma.astype(np.float64)), 0.0)))
    num = max(int(active.sum()), 1)
    level = NoiseLevel(float(k), float(s), float(dof), num, chi2 / num, (chi2 + dof) / num, int(window), problem.size)
    sig = jnp.asarray(sigma)
    return level, ProbeData(data.samples, data.value, sig, data.censored), with_sigma(problem, sig, data.samples.reflectance)
