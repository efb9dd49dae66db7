"""The noise model of real photos: sensor noise from flat-region residuals, JPEG
quantisation read off the 8 x 8 block DCT. Validated on synthetic photos with known noise,
JPEG-compressed by OpenImageIO at known quality, against the true error (decoded - clean)."""

import numpy as np
import pytest

from envmap_jax.inverse.noise import estimate_photo_noise, ijg_luma_table


def _jpeg(code, quality, path):
    oiio = pytest.importorskip("OpenImageIO")
    spec = oiio.ImageSpec(code.shape[1], code.shape[0], 3, "uint8")
    spec.attribute("Compression", f"jpeg:{quality}")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.clip(np.round(code * 255), 0, 255).astype(np.uint8))
    out.close()
    inp = oiio.ImageInput.open(str(path))
    img = inp.read_image("uint8").astype(np.float64) / 255
    inp.close()
    return img


def _clean(n=256):
    yy, xx = np.mgrid[0:n, 0:n] / n
    img = np.stack([0.3 + 0.3 * xx, 0.4 + 0.2 * yy, 0.5 - 0.2 * xx * yy], -1)
    return img + 0.2 * ((np.sin(40 * xx) * np.sin(25 * yy)) > 0.6)[..., None]  # sharp texture


# (true noise std, JPEG quality, chi2/N bounds). Measured chi2/N: 0.50, 0.86, 2.07 (sigma
# 0.004) and 0.71, 0.53, 1.77 (0.01); the flat Immerkaer model gives 2.8-119 on the same
# photos. Quality 75 stays high: the chroma tables (4:2:0) are not modelled.
CASES = [(0.004, 95, 0.3, 1.5), (0.004, 90, 0.5, 1.5), (0.004, 75, 1.0, 3.0),
         (0.01, 95, 0.4, 1.5), (0.01, 90, 0.3, 1.5), (0.01, 75, 1.0, 3.0)]


@pytest.mark.parametrize("sigma,quality,lo,hi", CASES)
def test_jpeg_noise_model_against_the_true_error(tmp_path, sigma, quality, lo, hi):
    from envmap_jax.inverse.photo import estimate_noise

    clean = _clean()
    noisy = clean + sigma * np.random.default_rng(quality).standard_normal(clean.shape)
    dec = _jpeg(noisy, quality, tmp_path / "p.jpg")
    est = estimate_photo_noise(dec)
    assert est.jpeg_quality is not None and abs(est.jpeg_quality - quality) <= 5  # measured 95, 89, 71
    observed = est.jpeg_table != ijg_luma_table(quality)
    assert observed.mean() < 0.9  # most steps read off exactly or within rounding
    chi2 = float(np.mean(((dec - clean) / est.sigma) ** 2))
    assert lo < chi2 < hi, chi2
    flat = np.sqrt(estimate_noise(dec) ** 2 + (1 / (255 * np.sqrt(12))) ** 2)
    old = float(np.mean(((dec - clean) / flat) ** 2))
    assert abs(np.log(old)) > abs(np.log(chi2)) + 0.5, (old, chi2)  # the old model is far off: the test can tell


def test_no_jpeg_structure_sensor_noise_only():
    """An 8-bit PNG-like photo (no JPEG): no table found, the sensor term alone, chi2/N = 1."""
    clean = _clean()
    code = np.round(np.clip(clean + 0.01 * np.random.default_rng(1).standard_normal(clean.shape), 0, 1) * 255) / 255
    est = estimate_photo_noise(code)
    assert est.jpeg_table is None and est.jpeg_quality is None
    np.testing.assert_allclose(est.read, 0.01, rtol=0.1)  # measured 0.0099-0.0100
    assert 0.85 < np.mean(((code - clean) / est.sigma) ** 2) < 1.15  # measured 1.02


def test_signal_dependent_noise_is_fitted():
    """Poisson-Gaussian noise sigma^2 = a + b I: both parameters recovered."""
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:256, 0:256] / 256
    clean = np.repeat((0.05 + 0.9 * xx)[..., None], 3, axis=2)
    a, b = 0.003**2, 0.012**2
    noisy = clean + np.sqrt(a + b * clean) * rng.standard_normal(clean.shape)
    est = estimate_photo_noise(noisy, jpeg=False, bits=16)
    np.testing.assert_allclose(np.asarray(est.gain), b, rtol=0.25)
    np.testing.assert_allclose(np.asarray(est.read) ** 2 + 0.5 * np.asarray(est.gain), a + 0.5 * b, rtol=0.15)
