"""Photos: linearisation, clipping, noise estimate, bracketed merge and its bad inputs."""

import numpy as np
import pytest

from envmap_jax.errors import PhotoError
from envmap_jax.inverse.photo import downsample_photo, estimate_noise, linearize, merge_brackets, photo_from_array


def test_linearize_srgb_gamma_table():
    c = np.linspace(0, 1, 101)
    lin, slope = linearize(c, "srgb")
    ref = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)  # IEC 61966-2-1
    np.testing.assert_allclose(lin, ref, atol=1e-6)
    num = np.gradient(ref, c)
    np.testing.assert_allclose(slope[5:-5], num[5:-5], rtol=2e-2)
    np.testing.assert_allclose(linearize(c, 2.2)[0], c**2.2, atol=1e-6)
    np.testing.assert_allclose(linearize(c, np.linspace(0, 2, 11))[0], 2 * c, atol=1e-6)


def test_ldr_clipping_and_noise_model():
    img = np.full((20, 20, 3), 0.5)
    img[:5, :5, 0] = 1.0
    ph = photo_from_array(img, hdr=False, noise=0.0)
    clipped = np.asarray(ph.clipped)
    assert clipped[:5, :5, 0].all() and clipped.sum() == 25
    # quantisation noise carried through the EOTF slope: 1/(255 sqrt 12) code units
    _, slope = linearize(np.array([0.5]))
    np.testing.assert_allclose(np.asarray(ph.sigma)[10, 10, 1], slope[0] / (255 * np.sqrt(12)), rtol=1e-5)


def test_estimate_noise_white_noise_on_smooth_image():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:200, 0:200] / 200.0
    base = np.stack([xx, yy, xx * yy], -1) * 2 + 0.3 * np.sin(3 * xx)[..., None]
    sig = np.array([0.01, 0.02, 0.005])
    est = estimate_noise(base + sig * rng.standard_normal(base.shape))
    np.testing.assert_allclose(est, sig, rtol=0.1)


def _brackets(times, scene):
    out = []
    for t in times:
        lin = np.clip(scene * t, 0, 1)
        code = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
        code = np.round(code * 255) / 255
        out.append(photo_from_array(code, hdr=False, exposure_time=t, noise=0.0))
    return out


def test_merge_brackets_recovers_radiance():
    rng = np.random.default_rng(1)
    scene = np.exp(rng.uniform(np.log(0.05), np.log(400.0), (32, 32, 3)))  # 4 decades
    times = [1 / 10, 1 / 40, 1 / 160, 1 / 640]
    merged = merge_brackets(_brackets(times, scene))
    est = np.asarray(merged.linear) / times[0]
    ok = ~np.asarray(merged.clipped)
    assert ok.mean() > 0.95
    rel = np.abs(est[ok] - scene[ok]) / scene[ok]
    assert np.median(rel) < 0.01 and rel.max() < 0.2
    # pixels clipped everywhere are lower bounds, not data
    bright = scene * times[-1] > 1
    assert np.all(np.asarray(merged.clipped)[bright])
    assert np.all(est[bright] <= scene[bright] * 1.01)


def test_merge_brackets_bad_input():
    scene = np.full((16, 16, 3), 2.0)
    ph = _brackets([0.1, 0.2], scene)
    small = photo_from_array(np.full((8, 8, 3), 0.5), hdr=False, exposure_time=0.3)
    with pytest.raises(PhotoError, match="same size"):
        merge_brackets([ph[0], small], register="never")
    with pytest.raises(PhotoError, match="different exposure times"):
        merge_brackets(ph, exposure_times=[0.1, 0.1])
    with pytest.raises(PhotoError, match="2 exposure times given for 3"):
        merge_brackets(ph + ph[:1], exposure_times=[0.1, 0.2])
    with pytest.raises(PhotoError, match="at least two"):
        merge_brackets(ph[:1])
    hdr = photo_from_array(np.full((16, 16, 3), 0.5), hdr=True)
    with pytest.raises(PhotoError, match="LDR"):
        merge_brackets([ph[0], hdr])


def test_merge_exposures_exif_that_disagrees_is_replaced_by_measured_times():
    """EXIF claims 10x, the pixels say 2x: by default the merge measures the ratio (and
    says why); insisting on the metadata raises."""
    from envmap_jax.inverse.photo import merge_exposures

    rng = np.random.default_rng(2)
    varied = np.exp(rng.uniform(np.log(0.5), np.log(4.0), (40, 40, 3)))
    a, b = _brackets([0.1, 0.2], varied)
    a, b = (photo_from_array(np.asarray(srgb(p)), hdr=False, exposure_time=t, noise=0.0) for p, t in ((a, 0.1), (b, 1.0)))
    with pytest.raises(PhotoError, match="inconsistent"):
        merge_exposures([a, b], response="srgb", relative_exposures="metadata")
    m = merge_exposures([a, b], response="srgb")
    assert m.response.exposure_source == "measured" and "disagree" in m.notes[0]
    assert m.exposure_times[1] / m.exposure_times[0] == pytest.approx(2.0, rel=0.02)  # measured 2.00
    ok = ~np.asarray(m.photo.clipped)
    np.testing.assert_allclose(np.asarray(m.photo.linear)[ok] / 0.1, varied[ok], rtol=0.05)
    # the same with the response recovered from the two photos
    m2 = merge_exposures([a, b])
    assert m2.response.exposure_source == "measured"
    assert m2.exposure_times[1] / m2.exposure_times[0] == pytest.approx(2.0, rel=0.05)
    # times without EXIF are measured too, never refused
    a0, b0 = (photo_from_array(np.asarray(srgb(p)), hdr=False, noise=0.0) for p in (a, b))
    assert merge_exposures([a0, b0]).response.exposure_source == "measured"


def srgb(photo):
    from envmap_jax.inverse.response import srgb_oetf

    return srgb_oetf(np.asarray(photo.linear, np.float64)).astype(np.float32)


def test_downsample_photo_censoring():
    img = np.full((8, 8, 3), 0.5)
    img[0, 0] = 1.0
    ph = downsample_photo(photo_from_array(img, hdr=False, noise=0.0), 4)
    assert ph.linear.shape == (2, 2, 3)
    assert np.asarray(ph.clipped)[0, 0].all() and not np.asarray(ph.clipped)[1, 1].any()


def test_fov_from_exif_closed_form_and_crops():
    from envmap_jax.inverse.photo import fov_from_exif

    # A 36 x 24 mm frame at f35 = 24 mm: vertical half-extent 12 mm, fov = 2 atan(12/24).
    meta = {"width": 3000, "height": 2000, "focal_length_35mm": 24.0, "exif_pixel_size": [6000, 4000]}
    fov, why = fov_from_exif(meta)
    assert fov == pytest.approx(2 * np.degrees(np.arctan(12.0 / 24.0)), rel=1e-9)
    assert "35 mm" in why
    # portrait orientation: the same camera frame, rotated
    fov_p, _ = fov_from_exif({**meta, "width": 2000, "height": 3000})
    assert fov_p == pytest.approx(2 * np.degrees(np.arctan(18.0 / 24.0)), rel=1e-9)
    # a square crop of a 3:2 frame: the 35 mm figure no longer describes the file
    assert fov_from_exif({**meta, "width": 2000, "height": 2000})[0] is None
    assert fov_from_exif({"width": 10, "height": 10})[0] is None


def test_load_photo_reads_fov_from_exif(shared_data):
    from envmap_jax.inverse.photo import load_photo

    ph = load_photo(shared_data("probes", "olapietka_multiexposure", "raw1.jpg"))
    # Sony ILCE-6400 at 19.8 mm, EXIF FocalLengthIn35mmFilm = 29, 1500 x 1000 (downsized
    # from 6000 x 4000): 2 atan((43.27 / 2 * 1000 / 1802.8) / 29) = 44.96 deg.
    assert ph.fov_deg == pytest.approx(44.96, abs=0.02)
    assert ph.exposure_time == pytest.approx(0.1, rel=1e-6)


def test_local_max_noise_follows_the_brightest_neighbour():
    from envmap_jax.inverse.photo import local_max_noise

    img = np.full((9, 9, 3), 0.1, np.float32)
    img[4, 4] = [100.0, 50.0, 10.0]  # a sun
    sig = np.full(img.shape, 0.01, np.float32)
    out = local_max_noise(img, sig, 0.02, 3)
    near = np.sqrt(0.01**2 + (0.02 * 100.0) ** 2)
    far = np.sqrt(0.01**2 + (0.02 * 0.1) ** 2)
    assert np.allclose(out[3:6, 3:6], near, rtol=1e-6)  # every pixel next to the sun, all channels
    assert np.allclose(out[0, 0], far, rtol=1e-6)
    assert np.allclose(local_max_noise(img, sig, 0.0, 3), sig)
