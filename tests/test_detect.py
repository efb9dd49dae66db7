"""Ball detection on synthetic photos: sub-pixel accuracy and the three ways to fail."""

import numpy as np
import pytest

from envmap_jax.errors import SphereNotFoundError
from envmap_jax.inverse.detect import detect_sphere


def _disc(h, w, discs, bg=0.1, seed=0, ss=4):
    """Anti-aliased textured discs (cx, cy, r) on a background, supersampled area coverage."""
    rng = np.random.default_rng(seed)
    o = (np.arange(ss) + 0.5) / ss
    yy = (np.arange(h)[:, None] + o[None, :]).ravel()
    xx = (np.arange(w)[:, None] + o[None, :]).ravel()
    img = np.full((h * ss, w * ss), bg)
    for cx, cy, r in discs:
        inside = (xx[None, :] - cx) ** 2 + (yy[:, None] - cy) ** 2 <= r * r
        shade = 0.6 + 0.3 * np.sin(xx[None, :] / 7.0) * np.cos(yy[:, None] / 5.0)
        img = np.where(inside, shade, img)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))
    img = img + 0.01 * rng.standard_normal(img.shape)
    return np.repeat(img[..., None], 3, axis=2)


def test_detects_circle_subpixel():
    det = detect_sphere(_disc(240, 320, [(171.3, 118.6, 73.4)]), linear=False)
    c = det.circle
    assert abs(c.cx - 171.3) < 0.3 and abs(c.cy - 118.6) < 0.3 and abs(c.r - 73.4) < 0.3, det.to_dict()
    assert det.confidence > 0.3


def test_no_sphere():
    rng = np.random.default_rng(5)
    img = np.repeat(rng.uniform(0.2, 0.3, (120, 160))[..., None], 3, axis=2)
    with pytest.raises(SphereNotFoundError, match="no sphere"):
        detect_sphere(img, linear=False)


def test_several_candidates():
    img = _disc(200, 400, [(100, 100, 60), (300, 100, 60)])
    with pytest.raises(SphereNotFoundError, match="several"):
        detect_sphere(img, linear=False)


def test_cut_by_frame():
    img = _disc(200, 200, [(60, 100, 80)])
    with pytest.raises(SphereNotFoundError, match="cut by the frame"):
        detect_sphere(img, linear=False)
