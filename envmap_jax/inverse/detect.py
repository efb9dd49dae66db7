"""Finding the ball in a photo (scikit-image): edges, circle Hough transform, sub-pixel rim.

1. A grey image (luminance, sRGB-encoded so that edges in dark and bright areas count
   alike) is reduced to at most ``work_size`` pixels on its longer side.
2. Canny edges and ``skimage.transform.hough_circle`` over radii from ``min_radius``
   to half the shorter side, normalised by the circle's perimeter, so a peak's value is
   the fraction of the outline that has edge support (the Hough score).
3. The best peak is refined on a finer image (at most ``refine_size`` pixels): along
   ``num_rays`` radial profiles through the coarse circle, the rim is the maximum of the
   radial derivative (parabolic sub-pixel peak); a robust (Huber) geometric circle fit to
   those rim points gives centre and radius, and an ellipse is fitted for reference
   (under perspective the outline is an ellipse; :mod:`.model` uses the rim points).
4. Confidence = Hough score x fraction of rim points within 1.5 px of the fitted circle.

:class:`SphereNotFoundError` is raised when no circle scores ``min_score``, when another
circle (not inside the best one) scores within ``ambiguity`` of it (several candidate
balls), or when the best circle runs off the frame (a cut ball).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import SphereNotFoundError
from .model import SphereCircle


class SphereDetection(NamedTuple):
    """A detected ball: ``circle`` (pixels, origin top-left), ``confidence`` in [0, 1],
    ``hough_score``, ``rim`` (N, 2) sub-pixel outline points (x, y), ``rim_rms`` (px),
    ``ellipse`` (xc, yc, a, b, theta) or None, ``candidates`` the other Hough peaks."""

    circle: SphereCircle
    confidence: float
    hough_score: float
    rim: np.ndarray
    rim_rms: float
    ellipse: tuple | None
    candidates: list

    def to_dict(self) -> dict:
        return {
            "cx": float(self.circle.cx), "cy": float(self.circle.cy), "r": float(self.circle.r),
            "confidence": float(self.confidence), "hough_score": float(self.hough_score),
            "rim_points": int(len(self.rim)), "rim_rms_px": float(self.rim_rms),
            "ellipse": None if self.ellipse is None else [float(v) for v in self.ellipse],
        }


def _grey(image: np.ndarray, linear: bool) -> np.ndarray:
    img = np.asarray(image, np.float64)
    lum = img @ np.array([0.2126, 0.7152, 0.0722]) if img.ndim == 3 else img
    if linear:
        # Encode so that edges in shadows weigh like edges in highlights.
        scale = np.percentile(lum, 99.0)
        lum = np.clip(lum / max(scale, 1e-12), 0.0, 1.0)
        lum = np.where(lum <= 0.0031308, 12.92 * lum, 1.055 * np.maximum(lum, 0.0031308) ** (1 / 2.4) - 0.055)
    return lum


def _reduce(grey: np.ndarray, max_size: int) -> tuple[np.ndarray, float]:
    """Box-reduce by an integer factor so the longer side is <= max_size; returns (image, factor)."""
    f = max(1, int(math.ceil(max(grey.shape) / max_size)))
    if f == 1:
        return grey, 1.0
    h, w = grey.shape[0] // f * f, grey.shape[1] // f * f
    return grey[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3)), float(f)


def _hough(grey: np.ndarray, min_radius: float, max_peaks: int = 12):
    """Hough peaks ``(significance, fraction, x, y, r)`` in work-image pixels.

    The perimeter-normalised accumulator ``f`` (fraction of the circle on edges) favours
    small circles in textured areas (e.g. inside the reflection), so peaks are ranked by
    their significance against randomly placed edges of the image's density ``rho``:
    ``z = (f - rho) sqrt(N / (rho (1 - rho)))``, ``N = 2 pi r`` perimeter pixels.
    """
    from skimage.feature import canny
    from skimage.transform import hough_circle, hough_circle_peaks

    edges = canny(grey, sigma=1.5)
    if edges.sum() < 10:
        return []
    r_max = 0.5 * min(grey.shape) * 1.02
    r_min = max(min_radius, 4.0)
    if r_min >= r_max:
        return []
    radii = np.unique(np.round(np.geomspace(r_min, r_max, int(math.log(r_max / r_min) / math.log(1.02)) + 2)).astype(int))
    acc = hough_circle(edges, radii, normalize=True)
    rho = float(np.clip(edges.mean(), 1e-3, 0.5))
    z = (acc - rho) * np.sqrt(2 * np.pi * radii[:, None, None] / (rho * (1 - rho)))
    sep = max(3, int(r_min))
    zs, xs, ys, rs = hough_circle_peaks(z, radii, min_xdistance=sep, min_ydistance=sep, total_num_peaks=max_peaks)
    ri = np.searchsorted(radii, rs)
    frac = acc[ri, ys, xs]
    return [(float(a), float(b), float(x), float(y), float(r)) for a, b, x, y, r in zip(zs, frac, xs, ys, rs)]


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


def _circle_edge_search(sm: np.ndarray, cx: float, cy: float, r: float, span: float, band: float, steps: int = 7):
    """Daugman's integro-differential search: the circle maximising the jump of the mean
    intensity along it, ``|d/dr mean_phi I(c + r (cos phi, sin phi))|``, over centres in
    ``+-span`` and radii in ``r +- band``. Reflections inside the ball have edges, but not
    along a whole circle, so the ball's outline wins."""
    from scipy.ndimage import map_coordinates

    phi = np.linspace(0.0, 2 * np.pi, 256, endpoint=False)
    offs = np.linspace(-span, span, steps)
    ox, oy = np.meshgrid(offs, offs, indexing="xy")
    ox, oy = ox.ravel(), oy.ravel()
    radii = np.linspace(r - band, r + band, 64)
    xs = cx + ox[:, None, None] + radii[None, :, None] * np.cos(phi)[None, None, :]
    ys = cy + oy[:, None, None] + radii[None, :, None] * np.sin(phi)[None, None, :]
    inside = (xs >= 0) & (xs <= sm.shape[1]) & (ys >= 0) & (ys <= sm.shape[0])
    vals = map_coordinates(sm, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    cnt = np.maximum(inside.sum(axis=2), 1)
    mean = np.where(inside, vals, 0.0).sum(axis=2) / cnt
    jump = np.abs(np.gradient(mean, radii, axis=1)) * (inside.mean(axis=2) > 0.6)
    k = np.unravel_index(np.argmax(jump), jump.shape)
    return cx + ox[k[0]], cy + oy[k[0]], radii[k[1]]


def _refine(grey: np.ndarray, cx: float, cy: float, r: float, num_rays: int, band: float):
    """Rim points along radial profiles: the extremum of the radial derivative within
    ``band`` of the circle (parabolic sub-pixel peak)."""
    from scipy.ndimage import gaussian_filter, map_coordinates

    sm = gaussian_filter(grey, 1.0)
    radii = np.arange(r - band, r + band, 0.25)
    phi = np.linspace(0.0, 2 * np.pi, num_rays, endpoint=False)
    # pixel (i, j) has its centre at (j + 0.5, i + 0.5) in our coordinates
    xs = cx + radii[None, :] * np.cos(phi)[:, None]
    ys = cy + radii[None, :] * np.sin(phi)[:, None]
    inside = (xs >= 0.5) & (xs <= grey.shape[1] - 0.5) & (ys >= 0.5) & (ys <= grey.shape[0] - 0.5)
    prof = map_coordinates(sm, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    grad = np.abs(np.gradient(prof, axis=1))
    grad = np.where(inside, grad, 0.0)
    k = np.argmax(grad, axis=1)
    kk = np.clip(k, 1, len(radii) - 2)
    g0, g1, g2 = grad[np.arange(num_rays), kk - 1], grad[np.arange(num_rays), kk], grad[np.arange(num_rays), kk + 1]
    den = g0 - 2 * g1 + g2
    off = np.where(np.abs(den) > 1e-12, 0.5 * (g0 - g2) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
    rr = radii[kk] + np.clip(off, -1, 1) * 0.25
    strength = grad[np.arange(num_rays), k]
    ok = inside.all(axis=1) & (strength > 0.3 * np.median(strength[strength > 0])) if np.any(strength > 0) else np.zeros(num_rays, bool)
    pts = np.stack([cx + rr * np.cos(phi), cy + rr * np.sin(phi)], -1)
    return pts[ok]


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
) -> SphereDetection:
    """Find the one ball in ``image`` ((H, W, 3) or (H, W); linear radiance if ``linear``,
    else display-encoded) and return its outline (module doc for the method)."""
    grey_full = _grey(image, linear)
    h, w = grey_full.shape
    work, f = _reduce(grey_full, work_size)
    min_r = (min_radius / f) if min_radius is not None else max(6.0, 0.04 * min(work.shape))
    peaks = _hough(work, min_r)
    if not peaks or peaks[0][1] < min_score or peaks[0][0] < min_significance:
        best = peaks[0][1] if peaks else 0.0
        raise SphereNotFoundError(
            f"no sphere found in the photo (best circle has edge support {best:.2f}); "
            "give its outline with --sphere CX,CY,R"
        )
    z0, s0, x0, y0, r0 = peaks[0]
    # Circles that are not nested in (or a near-duplicate of) the best one are rivals.
    rivals = [p for p in peaks[1:] if p[0] >= ambiguity * z0 and math.hypot(p[2] - x0, p[3] - y0) > r0 + 0.5 * p[4]]
    if rivals:
        _, _, x1, y1, r1 = rivals[0]
        raise SphereNotFoundError(
            f"several candidate spheres: circles at ({(x0 + 0.5) * f:.0f}, {(y0 + 0.5) * f:.0f}) r {r0 * f:.0f} and "
            f"({(x1 + 0.5) * f:.0f}, {(y1 + 0.5) * f:.0f}) r {r1 * f:.0f} score alike; give one with --sphere CX,CY,R"
        )
    from scipy.ndimage import gaussian_filter

    fine, g = _reduce(grey_full, refine_size)
    # coarse pixel (i, j) centre (j + 0.5, i + 0.5) -> full-res coordinates * f
    cx, cy, r = (x0 + 0.5) * f / g, (y0 + 0.5) * f / g, r0 * f / g
    step = f / g  # one work-image pixel in fine pixels
    sm = gaussian_filter(fine, max(1.0, 0.5 * step))
    for span, band in ((3.0 * step, 0.06 * r), (0.75 * step, 1.5 * step), (0.2 * step, 0.5 * step)):
        cx, cy, r = _circle_edge_search(sm, cx, cy, r, span, max(band, 1.0))
    pts = _refine(fine, cx, cy, r, num_rays, band=max(2.0, 0.75 * step))
    if len(pts) < 12:
        raise SphereNotFoundError("no sphere found: the circle's rim could not be located (too few edge points)")
    cx, cy, r, res = _fit_circle(pts)
    inl = np.abs(res) < 1.5
    rim = pts * g
    cx, cy, r = cx * g, cy * g, r * g
    rms = float(np.sqrt(np.mean(np.square(res[inl])))) * g if inl.any() else float("inf")
    ellipse = None
    try:
        from skimage.measure import EllipseModel

        em = EllipseModel.from_estimate(rim[inl]) if hasattr(EllipseModel, "from_estimate") else None
        if em is not None and bool(em):
            ellipse = (*(float(v) for v in em.center), *(float(v) for v in em.axis_lengths), float(em.theta))
    except Exception:  # ellipse is informative only
        ellipse = None
    tol = frame_tolerance * max(g, 1.0)
    if cx - r < -tol or cy - r < -tol or cx + r > w + tol or cy + r > h + tol:
        raise SphereNotFoundError(
            f"the sphere at ({cx:.0f}, {cy:.0f}) r {r:.0f} is cut by the frame of the {w}x{h} photo; "
            "the whole ball must be in the picture"
        )
    conf = float(s0 * inl.mean())
    cands = [{"cx": (p[2] + 0.5) * f, "cy": (p[3] + 0.5) * f, "r": p[4] * f, "score": p[1], "significance": p[0]} for p in peaks[1:5]]
    return SphereDetection(SphereCircle(cx, cy, r), conf, float(s0), rim[inl], rms, ellipse, cands)
