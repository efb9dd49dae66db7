"""Camera response from brackets (Debevec-Malik with a smoothness prior) against a known
float64 response, and on the olapietka brackets."""

import numpy as np
import pytest

from envmap_jax.errors import PhotoError
from envmap_jax.inverse.response import recover_response, srgb_eotf

from tests.conftest import data_path


def _camera_inverse(z):
    """A known, non-sRGB inverse response (monotone; exponent ~1.7 with a shoulder)."""
    return z**1.7 * (1.0 + 0.3 * np.sin(np.pi * z))


def _brackets(times, seed=0):
    rng = np.random.default_rng(seed)
    radiance = np.exp(rng.uniform(np.log(0.02), np.log(20.0), (48, 48, 3)))
    zz = np.linspace(0.0, 1.0, 4097)
    xx = _camera_inverse(zz)
    codes = np.stack([np.round(np.interp(np.clip(radiance * t * 3.0, 0, xx[-1]), xx, zz) * 255) / 255 for t in times])
    return codes, radiance


def _curve_error(resp, lo=0.1, hi=0.9):
    c = np.linspace(lo, hi, 33)
    got = resp.to_linear(np.repeat(c[:, None], 3, 1))[0]
    ref = (_camera_inverse(c) / _camera_inverse(0.5) * srgb_eotf(0.5))[:, None]  # the gauge: mid-grey as sRGB's
    return np.abs(got / ref - 1.0).max()


TIMES = [1 / 10, 1 / 40, 1 / 160]


def test_response_recovered_with_given_or_exif_times():
    codes, _ = _brackets(TIMES)
    given = recover_response(codes, TIMES)
    assert given.exposure_source == "given" and given.kind == "debevec"
    assert _curve_error(given) < 0.02  # measured 0.005 (8-bit quantisation)
    exif = recover_response(codes, exif_times=TIMES)
    assert exif.exposure_source == "exif" and exif.exposure_times == pytest.approx(TIMES)
    assert _curve_error(exif) < 0.02
    # the typed result carries the curve for the report
    d = exif.to_dict()
    assert len(d["curve"]["code"]) == 17 and d["exposure_source"] == "exif"
    # an sRGB-assumed curve would be far off for this camera: the test can tell
    c = np.linspace(0.1, 0.9, 33)
    assert np.abs(srgb_eotf(c) / (_camera_inverse(c) / _camera_inverse(0.5) * srgb_eotf(0.5)) - 1).max() > 0.3


def test_exif_times_that_disagree_are_measured_instead():
    """EXIF ratios 2 (true 4): a response with exponent 0.85 would fit them, which no camera
    has, so the times are measured from the pixels, and the report says why."""
    codes, _ = _brackets(TIMES)
    resp = recover_response(codes, exif_times=[0.1, 0.05, 0.025])
    assert resp.exposure_source == "measured" and "disagree" in resp.note
    # measured times have the exponent ambiguity (Grossberg-Nayar): fixed at sRGB's between
    # codes 0.25 and 0.5, so ratios are right to the degree this camera is sRGB-like there
    ratios = np.asarray(resp.exposure_times) / resp.exposure_times[0]
    assert ratios[1] == pytest.approx(0.25, rel=0.25) and ratios[2] == pytest.approx(1 / 16, rel=0.4)  # 0.206, 0.042
    assert np.all(np.diff(ratios) < 0)


def test_measured_times_on_an_srgb_camera():
    """With no times at all, an sRGB-like camera gives its exposure ratios back."""
    rng = np.random.default_rng(3)
    radiance = np.exp(rng.uniform(np.log(0.02), np.log(20.0), (48, 48, 3)))
    lin = np.stack([np.clip(radiance * t * 3.0, 0, 1) for t in TIMES])
    codes = np.round((np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)) * 255) / 255
    resp = recover_response(codes)
    ratios = np.asarray(resp.exposure_times) / resp.exposure_times[0]
    np.testing.assert_allclose(ratios, [1, 0.25, 1 / 16], rtol=0.03)  # measured within 0.1 %
    srgb_gamma = np.log(srgb_eotf(0.8) / srgb_eotf(0.2)) / np.log(4.0)  # 2.09
    assert np.abs(resp.gamma() - srgb_gamma).max() < 0.05  # measured 0.0013


def test_no_overlap_is_a_clear_error():
    codes = np.zeros((2, 8, 8, 3))
    codes[1] = 1.0
    with pytest.raises(PhotoError, match="too few well-exposed"):
        recover_response(codes)


@pytest.mark.data
@pytest.mark.slow
def test_olapietka_brackets_response_and_merge():
    """raw1-3 (EXIF 1/10, 1/40, 1/160 s): with the response recovered from them, the EXIF
    times fit the pixels (the sRGB assumption made them look inconsistent); the camera's
    curve is flatter than sRGB (a JPEG tone curve). rec1-3 (crops, no EXIF): times measured."""
    from envmap_jax.inverse.photo import load_photo, merge_exposures

    raw = [load_photo(data_path("probes", "olapietka_multiexposure", f"raw{i}.jpg")) for i in (1, 2, 3)]
    m = merge_exposures(raw)
    assert m.response.exposure_source == "exif"
    assert np.all((1.3 < m.response.gamma()) & (m.response.gamma() < 2.0))  # measured 1.46, 1.57, 1.79
    assert np.asarray(m.photo.clipped).mean() < 0.5 * np.asarray(raw[0].clipped).mean()
    rec = [load_photo(data_path("probes", "olapietka_multiexposure", f"rec{i}.jpg")) for i in (1, 2, 3)]
    mr = merge_exposures(rec)
    assert mr.response.exposure_source == "measured"
    r = np.asarray(mr.exposure_times) / mr.exposure_times[0]
    assert 1.0 > r[1] > r[2] > 0.0  # measured 0.171, 0.031
    given = merge_exposures(rec, [0.1, 0.025, 0.00625])
    assert given.response.exposure_source == "given" and given.exposure_times == pytest.approx((0.1, 0.025, 0.00625))
