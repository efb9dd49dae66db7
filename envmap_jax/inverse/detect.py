"""Finding the ball in a photo: candidate circles, the outermost supported ring, an ellipse fit.

1. A display-encoded image (sRGB-encoded, normalised at the 99th luminance percentile, so
   edges in dark and bright areas count alike; colour kept: a rim can be a hue edge).
2. Candidates: peaks of a circle Hough transform on a reduced grey image (at most
   ``work_size`` pixels), ranked by significance against random edges, plus the circle
   inscribed in the frame (people crop to the ball: it often fills the frame, and then
   the frame border, not a Hough circle, bounds it).
3. Each candidate is refined on a finer image (at most ``refine_size`` pixels) by radial
   profiles: along ``num_rays`` rays from the centre, the local maxima of
   ``|d I / d rho|`` (summed over colour channels) are edge points. The *ring support*
   ``S(rho)`` is the fraction of rays with an edge point within a tolerance of ``rho``.
   A mirror ball compresses everything behind it into thin rings concentric with its
   outline, which often have more support than the outline itself (a dark band just inside
   the rim); the ball ends at the **outermost** ring whose support is at least half the
   strongest. The ray's edge point nearest that ring is kept; a robust circle fit
   re-centres the rays, three times with a shrinking tolerance (4 %, 1.5 %, 0.5 % of the
   radius, at least one pixel).
4. The outline is fitted as an **ellipse** (Fitzgibbon's direct least squares, then
   Huber-reweighted): under perspective a sphere's outline is a conic, the section of its
   tangent cone by the image plane, and only its centre of mass sits off the projection of
   the ball's centre.
5. Confidence = (coverage - outer support) x min(1, radial fraction / 0.8), in [0, 1]:
   ``coverage`` is the fraction of all
   ``num_rays`` directions with an edge point within ``max(1 px, 0.5 % r)`` of the fitted
   ellipse, ``outer support`` the largest ring support ``S`` in ``(1.03 r, 1.2 r]`` with
   the same tolerance. A reflection inside the ball has the outline around it, so its outer
   support is high; the ball's outline has only the background outside it. A wrong
   circle (a reflection, a smaller or shifted ring) therefore scores below the ball. The
   *radial fraction* is the share of gradient energy along the radius in the annulus
   ``0.8 r - 0.97 r``: a mirror ball squeezes its reflection toward the rim
   (``rho = sin(theta / 2)``), so its edges there run along the outline (isotropic texture:
   0.5); circles found in scenes without a ball lack that.

An equirectangular panorama (2:1, its left and right edges continuous) is refused up front.

:class:`SphereNotFoundError` is raised when no candidate reaches ``min_confidence`` (a
photo without a ball), when a second candidate not nested in the best scores within
``ambiguity`` of it (several balls), or when the outline runs off the frame (a cut ball).

Coordinates: pixel ``(i, j)`` covers ``[j, j + 1] x [i, i + 1]`` (centre
``(j + 0.5, i + 0.5)``), origin at the top-left corner, x right, y down: the convention of
:class:`~envmap_jax.inverse.model.SphereCircle` and ``ProbeView``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import SphereNotFoundError


class SphereCircle(NamedTuple):
    """The ball's outline as a circle: centre ``(cx, cy)`` and radius ``r`` in pixels (origin
    at the top-left corner, x right, y down). Field for field the same as
    ``envmap_jax.inverse.model.SphereCircle`` (a tuple of the same three numbers), which
    ``ProbeView`` takes."""

    cx: float
    cy: float
    r: float


class Ellipse(NamedTuple):
    """An outline ellipse: centre ``(cx, cy)`` (pixels), semi-axes ``a >= b`` (pixels) and
    the angle ``theta`` (radians) of the ``a`` axis from +x toward +y (image y down)."""

    cx: float
    cy: float
    a: float
    b: float
    theta: float

    def points(self, n: int = 360) -> np.ndarray:
        """(n, 2) points ``(x, y)`` evenly spaced in the ellipse's parameter."""
        t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        c, s = math.cos(self.theta), math.sin(self.theta)
        x, y = self.a * np.cos(t), self.b * np.sin(t)
        return np.stack([self.cx + c * x - s * y, self.cy + s * x + c * y], axis=-1)

    def radial_distance(self, pts: np.ndarray) -> np.ndarray:
        """Approximate signed distance of points to the ellipse (positive outside):
        ``(q - 1) / |grad q|`` of the implicit form ``q = (u/a)^2 + (v/b)^2``."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        dx, dy = pts[:, 0] - self.cx, pts[:, 1] - self.cy
        u, v = c * dx + s * dy, -s * dx + c * dy
        q = (u / self.a) ** 2 + (v / self.b) ** 2
        g = 2.0 * np.hypot(u / self.a**2, v / self.b**2)
        return (q - 1.0) / np.maximum(g, 1e-12)


class SphereDetection(NamedTuple):
    """A detected ball.

    * ``circle``: the outline as a circle, centre = the ellipse's centre, radius
      ``sqrt(a b)`` (the circle of the same area). This is what the orthographic model
      (``ProbeView`` with ``fov_deg=None``) uses; for a ball on the optical axis, or far
      away, the ellipse is a circle and the two agree.
    * ``rim``: (N, 2) measured sub-pixel outline points ``(x, y)`` (inliers of the ellipse
      fit). A perspective ``ProbeView`` takes them as ``rim``: ``sphere_from_rim`` turns
      their pixel rays into the tangent cone, which places the ball exactly (the ellipse's
      centre is *not* the projection of the ball's centre under perspective). ``outline(n)``
      gives noise-free points on the fitted ellipse for the same use.
    * ``ellipse``: the fitted :class:`Ellipse` (None only when the fit degenerates).
    * ``confidence`` in [0, 1]: ``(coverage - outer_support) x min(1, radial_fraction / 0.8)``
      (module doc): the fraction of directions around the centre where the photo has an
      edge on the outline, less the support of any ring concentric with it further out,
      discounted when the rim annulus lacks the mirror ball's radial squeeze.
    * ``hough_score``: the coarse Hough peak's edge fraction (0 for the frame candidate),
      ``rim_rms``: RMS distance (px) of the inliers to the ellipse, ``candidates``: the
      other refined candidates (dicts, for the report).
    """

    circle: SphereCircle
    confidence: float
    hough_score: float
    rim: np.ndarray
    rim_rms: float
    ellipse: Ellipse | None
    candidates: list
    coverage: float = 0.0
    outer_support: float = 0.0
    source: str = "hough"
    radial_fraction: float = 0.5

    def outline(self, n: int = 360) -> np.ndarray:
        """(n, 2) points on the fitted ellipse (the circle when there is none)."""
        if self.ellipse is not None:
            return self.ellipse.points(n)
        c = self.circle
        return Ellipse(c.cx, c.cy, c.r, c.r, 0.0).points(n)

    def to_dict(self) -> dict:
        return {
            "cx": float(self.circle.cx), "cy": float(self.circle.cy), "r": float(self.circle.r),
            "confidence": float(self.confidence), "coverage": float(self.coverage),
            "outer_support": float(self.outer_support),
            "radial_fraction": float(self.radial_fraction), "hough_score": float(self.hough_score),
            "candidate_source": self.source, "rim_points": int(len(self.rim)), "rim_rms_px": float(self.rim_rms),
            "ellipse": None if self.ellipse is None else dict(zip(Ellipse._fields, (float(v) for v in self.ellipse))),
        }


# --------------------------------------------------------------------------------------
# images


def _encoded(image: np.ndarray, linear: bool) -> np.ndarray:
    """(H, W, C) display-encoded values in [0, 1] (sRGB encoding of linear data scaled at
    the 99th luminance percentile; encoded data as given)."""
    img = np.asarray(image, np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if linear:
        lum = img.mean(axis=-1) if img.shape[-1] != 3 else img @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        scale = max(float(np.percentile(lum, 99.0)), 1e-12)
        x = np.clip(img / scale, 0.0, 1.0)
        img = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)
    return img.astype(np.float64)


def _grey(enc: np.ndarray) -> np.ndarray:
    return enc @ np.array([0.2126, 0.7152, 0.0722]) if enc.shape[-1] == 3 else enc.mean(axis=-1)


def _reduce(img: np.ndarray, max_size: int) -> tuple[np.ndarray, float]:
    """Box-reduce by an integer factor so the longer side is <= max_size; returns (image, factor)."""
    f = max(1, int(math.ceil(max(img.shape[:2]) / max_size)))
    if f == 1:
        return img, 1.0
    h, w = img.shape[0] // f * f, img.shape[1] // f * f
    # a sum of f^2 strided views: ~4x faster than a reshape-mean on 16 Mpx photos
    out = np.zeros((h // f, w // f, *img.shape[2:]), np.float64 if img.dtype == np.float64 else np.float32)
    for i in range(f):
        for j in range(f):
            out += img[i:h:f, j:w:f]
    return out / (f * f), float(f)


def _hough(grey: np.ndarray, min_radius: float, max_peaks: int = 12):
    """Hough peaks ``(significance, fraction, x, y, r)`` in work-image pixels (x, y the centre).

    The perimeter-normalised accumulator ``f`` (fraction of the circle on edges) favours
    small circles in textured areas (e.g. inside the reflection), so peaks are ranked by
    their significance against randomly placed edges of the image's density ``rho``:
    ``z = (f - rho) sqrt(N / (rho (1 - rho)))``, ``N = 2 pi r`` perimeter pixels.
    """
    from skimage.feature import canny
    from skimage.transform import hough_circle, hough_circle_peaks

    edges = canny(grey, sigma=1.5 if min(grey.shape) > 64 else 0.8)
    if edges.sum() < 10:
        return []
    r_max = 0.5 * min(grey.shape) * 1.02
    r_min = max(min_radius, 4.0)
    if r_min >= r_max:
        return []
    radii = np.unique(np.round(np.geomspace(r_min, r_max, int(math.log(r_max / r_min) / math.log(1.03)) + 2)).astype(int))
    acc = hough_circle(edges, radii, normalize=True)
    rho = float(np.clip(edges.mean(), 1e-3, 0.5))
    z = (acc - rho) * np.sqrt(2 * np.pi * radii[:, None, None] / (rho * (1 - rho)))
    sep = max(3, int(r_min))
    zs, xs, ys, rs = hough_circle_peaks(z, radii, min_xdistance=sep, min_ydistance=sep, total_num_peaks=max_peaks)
    ri = np.searchsorted(radii, rs)
    frac = acc[ri, ys, xs]
    # skimage's accumulator indexes pixel centres at integers: +0.5 for our convention
    return [(float(a), float(b), float(x) + 0.5, float(y) + 0.5, float(r)) for a, b, x, y, r in zip(zs, frac, xs, ys, rs)]


# --------------------------------------------------------------------------------------
# radial profiles, rings, fits


class _Profiles(NamedTuple):
    phi: np.ndarray        # (R,) ray angles
    radii: np.ndarray      # (K,) radial positions (px)
    peaks: np.ndarray      # (R, K) bool: local maximum of the radial gradient above threshold
    strength: np.ndarray   # (R, K) gradient magnitude
    inside: np.ndarray     # (R, K) bool: sample inside the frame


def _profiles(sm: np.ndarray, cx: float, cy: float, lo: float, hi: float, num_rays: int, step: float,
              rel: float = 0.25) -> _Profiles:
    """Radial gradient profiles of the (smoothed, (H, W, C)) image from ``(cx, cy)`` over
    radii ``[lo, hi]`` sampled every ``step`` px, and their significant local maxima."""
    from scipy.ndimage import map_coordinates

    k = int(min(max(math.ceil((hi - lo) / step), 8), 600))
    radii = np.linspace(lo, hi, k)
    phi = np.linspace(0.0, 2 * np.pi, num_rays, endpoint=False)
    xs = cx + radii[None, :] * np.cos(phi)[:, None]
    ys = cy + radii[None, :] * np.sin(phi)[:, None]
    h, w = sm.shape[:2]
    inside = (xs >= 0.5) & (xs <= w - 0.5) & (ys >= 0.5) & (ys <= h - 0.5)
    g = np.zeros(xs.shape)
    for c in range(sm.shape[2]):
        prof = map_coordinates(sm[..., c], [ys - 0.5, xs - 0.5], order=1, mode="nearest")
        g += np.abs(np.gradient(prof, radii, axis=1))
    g = np.where(inside, g, 0.0)
    pk = np.zeros(g.shape, bool)
    pk[:, 1:-1] = (g[:, 1:-1] >= g[:, :-2]) & (g[:, 1:-1] > g[:, 2:])
    # significant: above ``rel`` of the typical strongest edge of a ray
    ref = np.median(g.max(axis=1)[inside.any(axis=1)]) if inside.any() else 0.0
    pk &= g > rel * ref
    return _Profiles(phi, radii, pk, g, inside)


def _support(pr: _Profiles, tol: float) -> np.ndarray:
    """Ring support on the profile grid: for each radius of ``pr.radii``, the fraction of
    rays with a peak within ``tol`` (the peak mask dilated by ``tol`` along the ray)."""
    from scipy.ndimage import maximum_filter1d

    dr = float(pr.radii[1] - pr.radii[0])
    size = 2 * int(math.floor(tol / dr)) + 1
    return maximum_filter1d(pr.peaks.astype(np.uint8), size=size, axis=1, mode="constant").mean(axis=0)


def _subpixel(pr: _Profiles, k: np.ndarray) -> np.ndarray:
    """Radius of the gradient maximum at grid index ``k`` of each ray (parabolic peak)."""
    kk = np.clip(k, 1, len(pr.radii) - 2)
    idx = np.arange(len(k))
    g0, g1, g2 = pr.strength[idx, kk - 1], pr.strength[idx, kk], pr.strength[idx, kk + 1]
    den = g0 - 2 * g1 + g2
    off = np.where(np.abs(den) > 1e-12, 0.5 * (g0 - g2) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
    return pr.radii[kk] + np.clip(off, -1.0, 1.0) * (pr.radii[1] - pr.radii[0])


def _nearest_peaks(pr: _Profiles, rho, tol: float):
    """Per ray, the peak nearest ``rho`` (scalar or (R,)) within ``tol``: (R,) radius and ok."""
    rho = np.broadcast_to(np.asarray(rho, np.float64), pr.phi.shape)
    d = np.where(pr.peaks, np.abs(pr.radii[None, :] - rho[:, None]), np.inf)
    k = np.argmin(d, axis=1)
    dk = d[np.arange(len(k)), k]
    return _subpixel(pr, k), np.isfinite(dk) & (dk <= tol) & _reaches(pr, rho)


def _outermost_peaks(pr: _Profiles, rho: float, tol: float):
    """Per ray, the outermost peak within ``tol`` of ``rho``: (R,) radius and ok."""
    band = pr.peaks & (np.abs(pr.radii[None, :] - rho) <= tol)
    k = len(pr.radii) - 1 - np.argmax(band[:, ::-1], axis=1)
    return _subpixel(pr, k), band.any(axis=1) & _reaches(pr, rho)


def _reaches(pr: _Profiles, rho) -> np.ndarray:
    """(R,) rays that are still inside the frame at radius ``rho``: on the others a crop
    cut the ball before its rim, and the edge nearest ``rho`` is a reflection inside it."""
    rho = np.broadcast_to(np.asarray(rho, np.float64), pr.phi.shape)
    k = np.clip(np.searchsorted(pr.radii, rho), 0, len(pr.radii) - 1)
    return pr.inside[np.arange(len(k)), k]


def _fit_circle(pts: np.ndarray, iters: int = 10) -> tuple[float, float, float, np.ndarray]:
    """Robust geometric circle fit (Kasa start, then Huber-weighted Gauss-Newton)."""
    x, y = pts[:, 0], pts[:, 1]
    a = np.stack([x, y, np.ones_like(x)], -1)
    sol, *_ = np.linalg.lstsq(a, -(x * x + y * y), rcond=None)
    cx, cy = -sol[0] / 2, -sol[1] / 2
    r = math.sqrt(max(cx * cx + cy * cy - sol[2], 1e-12))
    for _ in range(iters):
        dx, dy = x - cx, y - cy
        d = np.hypot(dx, dy)
        res = d - r
        s = 1.4826 * np.median(np.abs(res)) + 1e-6
        w = np.minimum(1.0, 1.5 * s / np.maximum(np.abs(res), 1e-12))
        j = np.stack([-dx / np.maximum(d, 1e-12), -dy / np.maximum(d, 1e-12), -np.ones_like(d)], -1)
        jw = j * w[:, None]
        step, *_ = np.linalg.lstsq(jw.T @ j, -(jw.T @ res), rcond=None)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if np.max(np.abs(step)) < 1e-6:
            break
    res = np.hypot(x - cx, y - cy) - r
    return float(cx), float(cy), float(r), res


def _conic_to_ellipse(p: np.ndarray) -> Ellipse | None:
    a, b, c, d, e, f = p
    b, d, e = b / 2, d / 2, e / 2
    den = b * b - a * c
    if den >= 0:
        return None
    x0 = (c * d - b * e) / den
    y0 = (a * e - b * d) / den
    num = 2 * (a * e * e + c * d * d + f * b * b - 2 * b * d * e - a * c * f)
    root = math.sqrt((a - c) ** 2 + 4 * b * b)
    ax1 = num / (den * (root - (a + c)))
    ax2 = num / (den * (-root - (a + c)))
    if ax1 <= 0 or ax2 <= 0:
        return None
    s1, s2 = math.sqrt(ax1), math.sqrt(ax2)
    # angle of the axis belonging to s1 (eigenvector of [[a, b], [b, c]] with the smaller eigenvalue)
    w, v = np.linalg.eigh(np.array([[a, b], [b, c]]))
    if w[0] * w[1] <= 0:
        return None
    vmaj = v[:, int(np.argmin(np.abs(w)))]
    th = math.atan2(vmaj[1], vmaj[0])
    amaj, bmin = max(s1, s2), min(s1, s2)
    return Ellipse(float(x0), float(y0), float(amaj), float(bmin), float((th + math.pi / 2) % math.pi - math.pi / 2))


def fit_ellipse(pts: np.ndarray, weights: np.ndarray | None = None) -> Ellipse | None:
    """Fitzgibbon-Pilu-Fisher direct least-squares ellipse through (N, 2) points (N >= 5),
    optionally weighted; None when the points determine no ellipse. Coordinates are
    centred and scaled first (conditioning)."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 5:
        return None
    w = np.ones(len(pts)) if weights is None else np.asarray(weights, np.float64)
    m = (pts * w[:, None]).sum(0) / w.sum()
    s = float(np.sqrt((w * ((pts - m) ** 2).sum(1)).sum() / w.sum())) or 1.0
    x, y = (pts[:, 0] - m[0]) / s, (pts[:, 1] - m[1]) / s
    d1 = np.stack([x * x, x * y, y * y], -1) * np.sqrt(w)[:, None]
    d2 = np.stack([x, y, np.ones_like(x)], -1) * np.sqrt(w)[:, None]
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    try:
        t = -np.linalg.solve(s3, s2.T)
    except np.linalg.LinAlgError:
        return None
    mm = s1 + s2 @ t
    mm = np.array([mm[2] / 2, -mm[1], mm[0] / 2])
    vals, vecs = np.linalg.eig(mm)
    vecs = np.real(vecs)
    cond = 4 * vecs[0] * vecs[2] - vecs[1] ** 2
    good = np.nonzero(cond > 0)[0]
    if len(good) == 0:
        return None
    a1 = vecs[:, good[0]]
    a, b, c = a1
    d, e, f = t @ a1
    # undo the normalisation: x' = (X - mx)/s
    A, B, C = a / s**2, b / s**2, c / s**2
    D = d / s - 2 * A * m[0] - B * m[1]
    E = e / s - 2 * C * m[1] - B * m[0]
    F = f + A * m[0] ** 2 + B * m[0] * m[1] + C * m[1] ** 2 - d * m[0] / s - e * m[1] / s
    return _conic_to_ellipse(np.array([A, B, C, D, E, F]))


def _robust_ellipse(pts: np.ndarray, iters: int = 6) -> tuple[Ellipse | None, np.ndarray]:
    """Huber-reweighted ellipse fit; returns (ellipse, residuals in px)."""
    el = fit_ellipse(pts)
    if el is None:
        return None, np.full(len(pts), np.inf)
    for _ in range(iters):
        res = el.radial_distance(pts)
        s = 1.4826 * np.median(np.abs(res)) + 1e-3
        w = np.minimum(1.0, 1.5 * s / np.maximum(np.abs(res), 1e-12))
        new = fit_ellipse(pts, w)
        if new is None:
            break
        el = new
    return el, el.radial_distance(pts)


class _Outline(NamedTuple):
    ellipse: Ellipse | None
    circle: SphereCircle
    rim: np.ndarray
    rms: float
    coverage: float
    outer: float
    radial: float


def _radial_fraction(grad, cx: float, cy: float, r: float, lo: float = 0.8, hi: float = 0.97) -> float:
    """Fraction of the gradient energy that points along the radius in the annulus
    ``[lo r, hi r]``: a mirror ball squeezes its reflection radially toward the rim
    (``rho = sin(theta / 2)``, ``d rho / d theta -> 0``), so its edges there run along the
    outline and the fraction is well above the 0.5 of isotropic texture."""
    from scipy.ndimage import map_coordinates

    gy, gx = grad  # np.gradient of the channel-summed smoothed image
    n_r = max(4, int(min((hi - lo) * r, 64)))
    n_phi = max(64, int(min(2 * np.pi * r, 720)))
    rad = np.linspace(lo * r, hi * r, n_r)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)[None, :]
    xs, ys = cx + rad * np.cos(phi), cy + rad * np.sin(phi)
    inside = (xs >= 0.5) & (xs <= gx.shape[1] - 0.5) & (ys >= 0.5) & (ys <= gx.shape[0] - 0.5)
    vx = map_coordinates(gx, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    vy = map_coordinates(gy, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    er = (vx * np.cos(phi) + vy * np.sin(phi)) ** 2
    et = (-vx * np.sin(phi) + vy * np.cos(phi)) ** 2
    tot = float(np.sum((er + et)[inside]))
    return float(np.sum(er[inside])) / tot if tot > 0 else 0.5


def _outline(sm: np.ndarray, grad, cx: float, cy: float, r: float, num_rays: int, fit: str) -> _Outline | None:
    """Refine one candidate on the smoothed image ``sm`` (module doc, steps 3-5)."""
    # tolerances shrink as the centre converges: a coarse centre may be a few pixels off
    for tol_frac, tol_px, lo, hi in ((0.04, 3.0, 0.7, 1.3), (0.015, 1.5, 0.9, 1.1), (0.005, 1.0, 0.96, 1.04)):
        tol = max(tol_px, tol_frac * r)
        step = max(0.2, min(0.25 * tol, 0.01 * r))
        pr = _profiles(sm, cx, cy, lo * r, hi * r, num_rays, step)
        # The outermost ring with at least half the strongest support: the support is the
        # peak mask dilated by tol, so the ring sits tol inside the last supported radius;
        # on each ray the outermost edge within tol of it (an inner ring is a reflection).
        sup = _support(pr, tol)
        keep = np.nonzero(sup >= max(0.5 * sup.max(), 0.2))[0]
        if len(keep) == 0:
            return None
        rho = max(pr.radii[keep[-1]] - tol, pr.radii[0])
        rr, ok = _outermost_peaks(pr, rho, tol) if tol_frac > 0.005 else _nearest_peaks(pr, rho, tol)
        if ok.sum() < 12:
            return None
        pts = np.stack([cx + rr[ok] * np.cos(pr.phi[ok]), cy + rr[ok] * np.sin(pr.phi[ok])], -1)
        cx, cy, r, _ = _fit_circle(pts)
        if not (r > 2 and math.isfinite(cx) and math.isfinite(cy)):
            return None
    # final: edges near the circle, an ellipse through them, coverage against the ellipse
    tol = max(1.0, 0.005 * r)
    step = max(0.1, min(0.25, 0.002 * r))
    pr = _profiles(sm, cx, cy, 0.96 * r, 1.04 * r, num_rays, step)
    rr, ok = _nearest_peaks(pr, r, max(1.5, 0.02 * r))
    pts = np.stack([cx + rr * np.cos(pr.phi), cy + rr * np.sin(pr.phi)], -1)[ok]
    if len(pts) < 12:
        return None
    el, res = _robust_ellipse(pts) if fit == "ellipse" else (None, None)
    if el is not None and 0.5 * r < el.b <= el.a < 2.0 * r:
        # A chrome rim fades into the background (at grazing incidence the ball reflects
        # what lies just behind its outline): the outline is the outermost, possibly weak,
        # edge within a pixel or so of the fitted ellipse, not the strongest one inside it.
        for _ in range(2):
            ecx, ecy = el.cx, el.cy
            pr_w = _profiles(sm, ecx, ecy, 0.96 * r, 1.04 * r, num_rays, step, rel=0.1)
            u = np.stack([np.cos(pr_w.phi), np.sin(pr_w.phi)], -1)
            rho_e = np.full(num_rays, r)
            for _ in range(3):  # the ellipse's radius along each ray (Newton on the distance)
                rho_e = rho_e - el.radial_distance(np.array([ecx, ecy]) + rho_e[:, None] * u)
            band = max(1.5, 0.005 * r)
            near = pr_w.peaks & (np.abs(pr_w.radii[None, :] - rho_e[:, None]) <= band)
            k = len(pr_w.radii) - 1 - np.argmax(near[:, ::-1], axis=1)
            okw = near.any(axis=1) & _reaches(pr_w, rho_e)
            if okw.sum() < 12:
                break
            pts_w = (np.array([ecx, ecy]) + _subpixel(pr_w, k)[:, None] * u)[okw]
            el_w, res_w = _robust_ellipse(pts_w)
            if el_w is None or not (0.5 * r < el_w.b <= el_w.a < 2.0 * r):
                break
            el, res, pts = el_w, res_w, pts_w
    if el is None or not (0.5 * r < el.b <= el.a < 2.0 * r):
        ccx, ccy, cr, res = _fit_circle(pts)
        el = None
        circle = SphereCircle(ccx, ccy, cr)
    else:
        circle = SphereCircle(el.cx, el.cy, math.sqrt(el.a * el.b))
    inl = np.abs(res) <= tol
    coverage = float(inl.sum()) / num_rays
    rms = float(np.sqrt(np.mean(np.square(res[inl])))) if inl.any() else float("inf")
    # outer support: concentric rings further out than the outline
    r0 = circle.r
    pr_out = _profiles(sm, circle.cx, circle.cy, 1.0 * r0, 1.2 * r0 + 3 * tol, num_rays, max(0.2, min(0.5 * tol, 0.01 * r0)))
    sup_out = _support(pr_out, tol)[pr_out.radii > r0 + _outer_gap(r0, tol)]
    outer = float(sup_out.max()) if len(sup_out) else 0.0
    radial = _radial_fraction(grad, circle.cx, circle.cy, circle.r)
    return _Outline(el, circle, pts[inl], rms, coverage, outer, radial)


# A mirror ball's rim annulus holds at least this fraction of radial gradient energy
# (module doc); below it the confidence is discounted in proportion.
_RADIAL_FULL = 0.8


def _confidence(coverage: float, outer: float, radial: float) -> float:
    return float(max(0.0, coverage - outer) * min(1.0, radial / _RADIAL_FULL))


def _latlong_seam(enc: np.ndarray) -> bool:
    """True for an equirectangular panorama: 2:1 and its left and right columns meet (the
    longitude seam) as closely as neighbouring columns do, while those columns vary along
    their length far more than across the seam."""
    h, w = enc.shape[:2]
    if w != 2 * h or w < 16:
        return False
    seam = float(np.mean(np.abs(enc[:, 0] - enc[:, -1])))
    step = float(np.median(np.mean(np.abs(np.diff(enc, axis=1)), axis=(0, 2))))
    # ... and the columns carry content (a flat border meets itself trivially)
    content = float(np.mean(np.std(enc[:, 0], axis=0)))
    return seam <= 2.0 * step + 1e-6 and content > 10.0 * seam


def _outer_gap(r: float, tol: float) -> float:
    # Rings this far outside the outline are not the outline's own blur (smoothing, JPEG
    # ringing, the tolerance's dilation): 3 % of the radius, at least 3 tolerances.
    return max(0.03 * r, 3.0 * tol)


def _same_outline(a: SphereCircle, b: SphereCircle) -> bool:
    """Two refined circles that are one outline: centres and radii within 5 % of the radius."""
    return math.hypot(a.cx - b.cx, a.cy - b.cy) <= 0.05 * a.r and abs(a.r - b.r) <= 0.05 * a.r


def _merge_duplicates(results: list, circle_score) -> list:
    """One entry per outline from ``results`` ``(confidence, score, source, _Outline)``, best
    confidence first.

    Candidates often refine to the same outline; which of them represents it is decided by
    ``circle_score`` (a circle's support measured on a window fixed by the circle alone), not
    by the confidence: that is measured on the edges each refinement picked for itself (the
    weak edges within a pixel or so of its own ellipse), so a refinement that settled partly
    on a reflection ring a few pixels inside the rim (a start off by more than the coarse
    tolerance, e.g. the frame's inscribed circle when a crop cuts the ball) scores about as
    well as the rim itself, and which one wins is noise. Measured on one window both ways,
    the rim is clearly ahead (a real crop: 0.32 vs 0.20)."""
    groups: list[list] = []
    for res in sorted(results, key=lambda t: -t[0]):
        for grp in groups:
            if _same_outline(res[3].circle, grp[0][3].circle):
                grp.append(res)
                break
        else:
            groups.append([res])
    reps = [max(grp, key=lambda t: circle_score(t[3].circle)) if len(grp) > 1 else grp[0] for grp in groups]
    return sorted(reps, key=lambda t: -t[0])


def detect_sphere(
    image,
    *,
    linear: bool = True,
    min_radius: float | None = None,
    min_score: float = 0.3,
    ambiguity: float = 0.85,
    work_size: int = 400,
    refine_size: int = 2048,
    num_rays: int = 360,
    frame_tolerance: float = 1.0,
    min_significance: float = 8.0,
    min_confidence: float = 0.4,
    max_candidates: int = 6,
    fit: str = "ellipse",
    near: tuple | None = None,
) -> SphereDetection:
    """Find the one ball in ``image`` and return its outline (module doc for the method).

    Arguments:
        image: (H, W, 3) or (H, W): linear radiance if ``linear``, else display-encoded.
        min_radius: smallest ball radius to consider (pixels of ``image``; default 4 % of the
            shorter side, at least 4 work pixels).
        min_score, min_significance: a Hough peak needs this edge fraction and significance to
            become a candidate (the frame candidate needs neither).
        min_confidence: the best refined candidate needs this confidence, else no ball.
        ambiguity: a candidate outside the best one scoring ``>= ambiguity x`` its confidence
            makes the photo ambiguous (several balls).
        work_size, refine_size: longest side of the Hough and the refinement images.
        num_rays: radial profiles of the refinement (also the coverage's denominator).
        frame_tolerance: how far (refinement pixels) the outline may leave the frame.
        fit: ``"ellipse"`` or ``"circle"``.
        near: ``(cx, cy, r)`` where the ball is expected (e.g. found in another bracket of
            the same view): only candidates within half its radius of it, of a radius within
            30 % of it, are refined (it is one of them), with no ambiguity check and a
            confidence floor of ``min(min_confidence, 0.2)``; the outline may run off the
            frame (a hand crop cutting the ball: its visible arc still fixes the circle).

    Returns: :class:`SphereDetection` in ``image``'s pixels.

    Raises :class:`SphereNotFoundError` (module doc).
    """
    from scipy.ndimage import gaussian_filter

    if fit not in ("ellipse", "circle"):
        raise ValueError(f"fit must be 'ellipse' or 'circle'; got {fit!r}")
    raw = np.asarray(image, np.float32)
    h, w = raw.shape[:2]
    # reduce first (box filter on the data as given), then encode: 16 Mpx photos stay cheap
    fine, g = _reduce(raw if raw.ndim == 3 else raw[..., None], refine_size)
    enc = _encoded(fine, linear)
    if _latlong_seam(enc):
        raise SphereNotFoundError(
            f"no sphere found: the {w}x{h} image is an equirectangular panorama (its left and right edges meet), "
            "not a photo of a ball; use it as a map directly (envmap-jax convert)"
        )
    grey = _grey(enc)
    work, f = _reduce(grey, work_size)
    f *= g  # work pixel in photo pixels
    min_r = (min_radius / f) if min_radius is not None else max(4.0, 0.04 * min(work.shape))
    peaks = _hough(work, min_r)
    cands = [(p[1], "hough", p[2] * f, p[3] * f, p[4] * f) for p in peaks
             if p[1] >= min_score and p[0] >= min_significance][:max_candidates]
    # the ball filling the frame (a crop to the ball): the inscribed circle
    cands.append((0.0, "frame", 0.5 * w, 0.5 * h, 0.5 * min(w, h)))
    if near is not None:
        nx, ny, nr = (float(v) for v in near)
        cands = [(0.0, "near", nx, ny, nr)] + [c for c in cands if math.hypot(c[2] - nx, c[3] - ny) < 0.5 * nr
                                               and abs(c[4] - nr) < 0.3 * nr]
        min_confidence = min(min_confidence, 0.2)
        ambiguity = float("inf")

    sm = gaussian_filter(enc, (max(0.7, 0.5 * f / g), max(0.7, 0.5 * f / g), 0))
    grad = np.gradient(sm.sum(axis=-1))
    results = []
    for score, src, x, y, r in cands:
        if min_radius is not None and r < 0.7 * min_radius:
            continue
        o = _outline(sm, grad, x / g, y / g, r / g, num_rays, fit)
        if o is None:
            continue
        conf = _confidence(o.coverage, o.outer, o.radial)
        results.append((conf, score, src, o))
    if not results:
        raise SphereNotFoundError("no sphere found in the photo (no circular outline); give its outline with --sphere CX,CY,R")
    uniq = _merge_duplicates(results, lambda c: _circle_confidence(sm, grad, c.cx, c.cy, c.r, num_rays))
    conf, score, src, best = uniq[0]
    bc = best.circle
    if conf < min_confidence:
        raise SphereNotFoundError(
            f"no sphere found in the photo (best outline: confidence {conf:.2f} < {min_confidence:g}, at "
            f"({bc.cx * g:.0f}, {bc.cy * g:.0f}) r {bc.r * g:.0f}); give its outline with --sphere CX,CY,R"
        )
    rivals = [u for u in uniq[1:] if u[0] >= ambiguity * conf
              and math.hypot(u[3].circle.cx - bc.cx, u[3].circle.cy - bc.cy) > bc.r + 0.5 * u[3].circle.r]
    if rivals:
        c1 = rivals[0][3].circle
        raise SphereNotFoundError(
            f"several candidate spheres: circles at ({bc.cx * g:.0f}, {bc.cy * g:.0f}) r {bc.r * g:.0f} and "
            f"({c1.cx * g:.0f}, {c1.cy * g:.0f}) r {c1.r * g:.0f} score alike; give one with --sphere CX,CY,R"
        )
    tol = frame_tolerance if near is None else float("inf")
    if bc.cx - bc.r < -tol or bc.cy - bc.r < -tol or bc.cx + bc.r > fine.shape[1] + tol or bc.cy + bc.r > fine.shape[0] + tol:
        raise SphereNotFoundError(
            f"the sphere at ({bc.cx * g:.0f}, {bc.cy * g:.0f}) r {bc.r * g:.0f} is cut by the frame of the {w}x{h} "
            "photo; the whole ball must be in the picture"
        )
    el = None if best.ellipse is None else Ellipse(best.ellipse.cx * g, best.ellipse.cy * g, best.ellipse.a * g,
                                                   best.ellipse.b * g, best.ellipse.theta)
    circle = SphereCircle(bc.cx * g, bc.cy * g, bc.r * g)
    others = [{"cx": u[3].circle.cx * g, "cy": u[3].circle.cy * g, "r": u[3].circle.r * g, "confidence": u[0],
               "source": u[2]} for u in uniq[1:5]]
    return SphereDetection(circle, float(conf), float(score), best.rim * g, best.rms * g, el, others,
                           float(best.coverage), float(best.outer), src, float(best.radial))


def score_circles(image, circles, *, linear: bool = True, num_rays: int = 360, refine_size: int = 2048) -> list[float]:
    """The detector's confidence (module doc, step 5) of each GIVEN circle ``(cx, cy, r)``
    (pixels of ``image``) without moving it: how well the photo supports it as the ball's
    outline. The ball's true outline scores above reflections inside it, rings around it
    and shifted copies of it."""
    from scipy.ndimage import gaussian_filter

    raw = np.asarray(image, np.float32)
    fine, g = _reduce(raw if raw.ndim == 3 else raw[..., None], refine_size)
    sm = gaussian_filter(_encoded(fine, linear), (0.7, 0.7, 0))
    grad = np.gradient(sm.sum(axis=-1))
    return [_circle_confidence(sm, grad, *(float(v) / g for v in circle), num_rays) for circle in circles]


def _circle_confidence(sm: np.ndarray, grad, cx: float, cy: float, r: float, num_rays: int) -> float:
    """The confidence (module doc, step 5) of the circle ``(cx, cy, r)`` as given (pixels of
    the smoothed image ``sm``): ring support at ``r`` less the strongest ring further out, on
    one profile window ``[0.96 r, 1.2 r]`` that depends on the circle only."""
    tol = max(1.0, 0.005 * r)
    pr = _profiles(sm, cx, cy, 0.96 * r, 1.2 * r + 3 * tol, num_rays, max(0.1, min(0.5 * tol, 0.01 * r)))
    sup = _support(pr, tol)
    cov = float(sup[int(np.argmin(np.abs(pr.radii - r)))])
    rest = sup[pr.radii > r + _outer_gap(r, tol)]
    outer = float(rest.max()) if len(rest) else 0.0
    return _confidence(cov, outer, _radial_fraction(grad, cx, cy, r))


def score_circle(image, circle, *, linear: bool = True, num_rays: int = 360, refine_size: int = 2048) -> float:
    """:func:`score_circles` for one circle."""
    return score_circles(image, [circle], linear=linear, num_rays=num_rays, refine_size=refine_size)[0]
