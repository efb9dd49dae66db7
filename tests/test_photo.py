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


def test_clipped_light_bound_is_a_lower_bound_on_the_true_power():
    """A mirror ball (orthographic) under a sky plus a small sun of known power, photographed
    in 8 bits: the sun clips; the bound from its clipped pixels lies below its true power and
    above the power the clip level alone could hold outside the sun."""
    from envmap_jax.inverse.photo import clipped_light_bound
    from envmap_jax.maps.probe_maps import mirrorball_ab_to_dir

    n, r = 256, 120.0
    cx = cy = 128.0
    yy, xx = np.mgrid[0:n, 0:n] + 0.5
    a, b = (xx - cx) / r, (cy - yy) / r
    inside = a * a + b * b < 1
    d = np.asarray(mirrorball_ab_to_dir(np.clip(a, -1, 1).astype(np.float32), np.clip(b, -1, 1).astype(np.float32)))
    sun_dir = np.array([0.3, 0.5, 0.81])
    sun_dir /= np.linalg.norm(sun_dir)
    cosang = d @ sun_dir
    half = np.radians(3.0)  # a disc of 3 deg radius
    sun_l = 500.0
    sun = (cosang > np.cos(half)) * sun_l
    sky = 0.2 + 0.1 * d[..., 1]
    lin = np.where(inside, sky + sun, 0.05)[..., None] * np.ones(3)
    code = np.clip(np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.clip(lin, 0, 1) ** (1 / 2.4) - 0.055), 0, 1)
    ph = photo_from_array(np.round(code * 255) / 255, hdr=False, noise=0.0)
    bound = clipped_light_bound(ph, (cx, cy, r))
    true_power = sun_l * 2 * np.pi * (1 - np.cos(half))  # radiance x solid angle of the disc
    assert bound is not None and "at least" in bound.message and "brackets or a grey ball" in bound.message
    assert bound.luminance_power < true_power  # measured 0.0083 vs 4.31: a bound (8-bit clips at 1)
    # the bound is the clip level over the sun's solid angle (what the photo can prove)
    np.testing.assert_allclose(bound.solid_angle_sr, 2 * np.pi * (1 - np.cos(half)), rtol=0.15)  # 0.00833 vs 0.00861
    np.testing.assert_allclose(bound.luminance_power, bound.solid_angle_sr * max(bound.clip_level), rtol=0.02)
    # a chrome ball (F ~ 0.6) raises it by 1/F
    chrome = clipped_light_bound(ph, (cx, cy, r), reflectance=0.6)
    assert chrome.luminance_power == pytest.approx(bound.luminance_power / 0.6, rel=1e-6)
    assert clipped_light_bound(photo_from_array(np.full((32, 32, 3), 0.5), hdr=False), (16, 16, 15)) is None


def test_camera_from_exif_full_frame_only():
    from envmap_jax.inverse.photo import camera_from_exif

    full = {"width": 6000, "height": 4000, "focal_length_35mm": 24.0, "exif_pixel_size": [6000, 4000]}
    c = camera_from_exif(full)
    assert c.projection == "perspective" and c.fov_deg == pytest.approx(2 * np.degrees(np.arctan(12 / 24)), rel=1e-9)
    resized = camera_from_exif({**full, "width": 1500, "height": 1000})
    assert resized.projection == "perspective" and "resized" in resized.reason
    crop = camera_from_exif({**full, "width": 2000, "height": 1500})
    assert crop.projection == "orthographic" and "crop" in crop.reason
    # a square file whose editor wrote its own size into EXIF (FrostKiwi tokyo: 2960 x 2960)
    square = camera_from_exif({"width": 2960, "height": 2960, "focal_length_35mm": 104.0, "exif_pixel_size": [2960, 2960]})
    assert square.projection == "orthographic" and "aspect" in square.reason
    assert camera_from_exif({"width": 10, "height": 10}).projection == "orthographic"
    assert camera_from_exif({**full, "exif_pixel_size": [None, None]}).fov_deg is None


@pytest.mark.data
@pytest.mark.slow
def test_load_photo_camera_choice_on_shared_photos(shared_data):
    from envmap_jax.inverse.photo import load_photo

    tokyo = load_photo(shared_data("probes", "frostkiwi_mirrorball", "tokyo.jpg"))
    assert tokyo.fov_deg is None and "aspect" in tokyo.camera_reason
    rec = load_photo(shared_data("probes", "olapietka_multiexposure", "rec1.jpg"))
    assert rec.fov_deg is None and "no 35 mm" in rec.camera_reason
