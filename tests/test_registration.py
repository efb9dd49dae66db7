"""Brackets cropped to different sizes and moved: each ball found, resampled onto one
outline, merged as one view."""

import numpy as np
import pytest

from envmap_jax.inverse.detect import SphereCircle
from envmap_jax.inverse.photo import merge_exposures, photo_from_array
from envmap_jax.inverse.registration import locate_brackets, resample_to_circle


def _ball_radiance(a, b):
    """Radiance on a mirror-ball-like disc at normalised position (a, b): rings squeezed
    toward the rim plus a smooth gradient, a bright patch (about 4 decades in all)."""
    rho2 = np.clip(a * a + b * b, 0, 1)
    theta = 2 * np.arcsin(np.sqrt(rho2))  # mirror-ball angle from the view direction
    base = 0.35 + 0.15 * np.cos(3 * theta) + 0.1 * a
    spot = 20.0 * np.exp(-((a - 0.3) ** 2 + (b - 0.4) ** 2) / 0.01)
    return np.stack([base * 0.9, base, base * 1.1], -1) + spot[..., None]


def _photo(w, h, circle, t, ss=4, bg=0.03):
    """An 8-bit sRGB photo (supersampled) of the ball at ``circle`` exposed for ``t``."""
    cx, cy, r = circle
    o = (np.arange(ss) + 0.5) / ss
    ys = (np.arange(h)[:, None] + o[None, :]).ravel()
    xs = (np.arange(w)[:, None] + o[None, :]).ravel()
    a = (xs[None, :] - cx) / r
    b = (cy - ys[:, None]) / r
    inside = a * a + b * b <= 1
    rad = np.where(inside[..., None], _ball_radiance(a, b), bg * (1 + 0.3 * np.sin(xs[None, :, None] / 9.0)))
    lin = np.clip(rad * t, 0, 1).reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    code = np.round(np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055) * 255) / 255
    return code


CIRCLES = [(80.3, 78.6, 60.2), (74.1, 83.4, 57.5), (86.7, 75.2, 63.9)]
SIZES = [(160, 156), (150, 166), (172, 152)]
TIMES = [0.5, 0.125, 1 / 32]


def test_resample_to_circle_is_exact_for_a_similarity():
    img = np.random.default_rng(0).uniform(size=(40, 50, 3))
    # x -> 25.5 + 2 (x - 20) maps pixel centres of the source onto pixel centres of the target
    src, dst = SphereCircle(20.0, 18.0, 10.0), SphereCircle(25.5, 22.5, 20.0)
    out, inside = resample_to_circle(img, src, dst, (90, 70))
    back, _ = resample_to_circle(out, dst, src, (50, 40))
    # a pixel centre of the source maps to a pixel centre of the 2x target: round trip exact there
    assert np.allclose(back[12:30, 12:35], img[12:30, 12:35], atol=1e-9)
    assert inside.mean() < 1.0


def test_registered_merge_of_moved_and_cropped_brackets():
    codes = [_photo(w, h, c, t) for (w, h), c, t in zip(SIZES, CIRCLES, TIMES)]
    reg = locate_brackets(codes)
    for got, want in zip(reg.circles, CIRCLES):
        assert np.allclose(got, want, atol=0.35), (got, want)  # measured within 0.15 px
    photos = [photo_from_array(c.astype(np.float32), hdr=False, exposure_time=t, noise=0.0) for c, t in zip(codes, TIMES)]
    m = merge_exposures(photos)
    assert m.registration is not None and sum(m.registration.resampled) == 2
    ref = m.registration.reference
    cx, cy, r = m.registration.circles[ref]
    w, h = m.registration.size
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    a, b = (xx - cx) / r, (cy - yy) / r
    inner = a * a + b * b < 0.85**2  # away from the rim (resampling blurs the outline)
    truth = _ball_radiance(a, b) * TIMES[0]
    est = np.asarray(m.photo.linear)
    ok = inner[..., None] & ~np.asarray(m.photo.clipped)
    rel = np.abs(est[ok] / truth[ok] - 1)
    assert np.median(rel) < 0.03 and np.percentile(rel, 95) < 0.15  # measured median 0.005, 95 % 0.020
    # the bright patch (clipped at the longest exposure) is recovered from the shorter ones
    spot = inner & ((a - 0.3) ** 2 + (b - 0.4) ** 2 < 0.002)
    assert np.asarray(m.photo.clipped)[spot].mean() < 0.05
    assert np.median(est[spot] / truth[spot]) == pytest.approx(1.0, rel=0.1)  # measured 0.993


def _hand_cropped_brackets():
    """The olapietka crops rec1-3, two of them cropped again by hand (5 px off the top-left;
    7 px off the bottom and 3 off the right, cutting the ball), merged; and the outlines
    their uncropped brackets give, shifted by the crops."""
    from envmap_jax.inverse.photo import Photo, load_photo

    from tests.conftest import data_path

    rec = [load_photo(data_path("probes", "olapietka_multiexposure", f"rec{i}.jpg")) for i in (1, 2, 3)]

    def crop(p, t, b, l, r):
        h, w = p.height, p.width
        return Photo(p.linear[t:h - b, l:w - r], p.sigma[t:h - b, l:w - r], p.clipped[t:h - b, l:w - r],
                     p.exposure_time, p.hdr, p.source + " (cropped)")

    whole = locate_brackets([np.asarray(p.linear) ** (1 / 2.2) for p in rec])
    m = merge_exposures([rec[0], crop(rec[1], 5, 0, 5, 0), crop(rec[2], 0, 7, 0, 3)])
    want = [whole.circles[0], (whole.circles[1][0] - 5, whole.circles[1][1] - 5, whole.circles[1][2]), whole.circles[2]]
    return m, want


@pytest.mark.data
def test_hand_cropped_real_brackets_register_onto_one_circle():
    """Each ball is found, the crop's shift recovered, and the brackets merge as one view
    (no refusal)."""
    m, want = _hand_cropped_brackets()
    got = m.registration.circles
    for g, w in zip(got[:2], want[:2]):
        assert np.allclose(g, w, atol=1.5), (g, w)  # measured within 0.9 px (rec2)
    assert sum(m.registration.resampled) == 2 and "registered" in m.notes[0]


@pytest.mark.data
def test_hand_cropped_bracket_cut_by_the_frame_registers():
    """rec3 cropped 7 px off the bottom and 3 off the right (the crop cuts the ball on two
    sides). The frame's inscribed circle starts 3.5 px off and refines to a circle whose lower
    arc lies on a reflection ring 2-4.6 px inside the rim, (73.6, 71.0) r 71.3; its confidence
    tied the rim's (0.381 vs 0.375, decided by noise: numpy 2.4.6, scipy 1.17.1, scikit-image
    0.26.0 picked it). Duplicates are now represented by the circle the photo supports best on
    a fixed window (0.32 vs 0.20)."""
    m, want = _hand_cropped_brackets()
    assert np.allclose(m.registration.circles[2], want[2], atol=1.5), (m.registration.circles[2], want[2])
    # measured within 0.3 px: (73.70, 73.17) r 73.02 vs (73.67, 73.45) r 73.32
    assert np.isfinite(np.asarray(m.photo.linear)).all()
