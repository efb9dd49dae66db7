"""The noise of a real (JPEG) photo, estimated from the photo itself.

What a fit calls noise is every departure of a pixel from the radiance the model predicts
at that pixel. In an 8-bit JPEG of a chrome ball three parts dominate (code units, per
channel ``c``):

    sigma_c^2(x) = a_c + b_c I_c(x)                       sensor (read + shot), after demosaicing
                 + (1 / 64) sum_{k : C_k(B(x)) != 0} q_k^2 / 12      JPEG quantisation
                 + 1 / (12 (2^8 - 1)^2)                   the 8-bit rounding

* **Sensor**: the residual of a local smooth fit (the pixel minus the mean of its 5 x 5
  neighbourhood, scaled by ``sqrt(25 / 24)``: exact for white noise; demosaicing and lens
  blur correlate neighbouring pixels over about one pixel, which this residual still
  sees almost fully) in *flat* regions (the lower half of the local gradient
  magnitude), per intensity bin (robust: MAD), then ``sigma^2 = a + b I`` fitted to
  the bins (Poisson-Gaussian; ``a, b >= 0``).
* **JPEG**: the luminance quantisation table ``q_k`` (8 x 8) is read off the photo: the
  8 x 8 block DCT of the decoded luminance has, for frequency ``k``, coefficients at
  multiples of ``q_k``; the largest step ``q`` for which ``mean cos(2 pi C_k / q)`` stays
  high is it (a divisor of ``q_k`` scores as high, a multiple does not). A coefficient
  kept (``|C_k| > q_k / 2``) carries a uniform rounding error of variance ``q_k^2 / 12``;
  the orthonormal DCT spreads it evenly over the block's 64 pixels. Coefficients rounded to
  zero discard detail the smooth model would not have held either (flat blocks: the sensor
  term covers them), so busy blocks (a reflection's edges) get the larger sigma. The IJG
  quality that best matches the table is reported. The chroma tables are not estimated
  (the luminance term is applied to every channel).

:func:`estimate_photo_noise` returns a :class:`NoiseEstimate` (per-pixel sigma and the
parameters, for the report); arrays only (this module sits below :mod:`.photo`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

# IJG (libjpeg) standard luminance table (ITU-T T.81 Annex K), quality 50.
_IJG_LUMA = np.array([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55], [14, 13, 16, 24, 40, 57, 69, 56],
    [14, 17, 22, 29, 51, 87, 80, 62], [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]], np.float64)


def ijg_luma_table(quality: int) -> np.ndarray:
    """The (8, 8) luminance quantisation table libjpeg writes at ``quality`` (1-100)."""
    q = int(min(max(quality, 1), 100))
    scale = 5000 / q if q < 50 else 200 - 2 * q
    return np.clip(np.floor((_IJG_LUMA * scale + 50) / 100), 1, 255)


class NoiseEstimate(NamedTuple):
    """Noise of a photo in code units (fractions of full scale).

    ``sigma`` (H, W, 3) per-pixel standard deviation; ``read`` (3,) ``sqrt(a_c)``;
    ``gain`` (3,) ``b_c`` (``sigma^2 = a + b I``); ``jpeg_table`` (8, 8) estimated luminance
    quantisation steps (0..255 units; None when the photo shows no 8 x 8 block structure)
    and ``jpeg_quality`` the nearest IJG quality; ``jpeg_sigma_mean`` the quantisation
    term's mean over the photo; ``bins`` (K,) intensities and ``bin_sigma`` (K, 3) the
    flat-region residual std measured in each (the data ``a + b I`` was fitted to)."""

    sigma: np.ndarray
    read: tuple
    gain: tuple
    jpeg_table: np.ndarray | None
    jpeg_quality: int | None
    jpeg_sigma_mean: float
    bins: np.ndarray
    bin_sigma: np.ndarray

    def to_dict(self) -> dict:
        return {"read_noise": list(self.read), "shot_gain": list(self.gain),
                "jpeg_quality": self.jpeg_quality, "jpeg_sigma_mean": self.jpeg_sigma_mean,
                "jpeg_table": None if self.jpeg_table is None else self.jpeg_table.astype(int).tolist(),
                "sigma_median": float(np.median(self.sigma)),
                "bins": [float(b) for b in self.bins], "bin_sigma": np.asarray(self.bin_sigma).tolist()}


def _box5(x):
    from scipy.ndimage import uniform_filter

    return uniform_filter(x, size=(5, 5) + (1,) * (x.ndim - 2), mode="reflect")


def sensor_noise(code: np.ndarray, mask: np.ndarray | None = None, num_bins: int = 12):
    """``(read, gain, bins, bin_sigma)`` of ``sigma_c^2 = a_c + b_c I`` from the flat-region
    residual of a 5 x 5 mean (module doc). ``mask``: pixels to use (e.g. the ball)."""
    from scipy.ndimage import gaussian_filter

    c = np.asarray(code, np.float64)
    res = (c - _box5(c)) * math.sqrt(25.0 / 24.0)
    lum = c.mean(axis=-1)
    sm = gaussian_filter(lum, 1.5)
    gy, gx = np.gradient(sm)
    grad = np.hypot(gx, gy)
    use = np.ones(lum.shape, bool) if mask is None else np.asarray(mask, bool)
    use[:2], use[-2:], use[:, :2], use[:, -2:] = False, False, False, False
    use &= (c > 0.02).all(-1) & (c < 0.97).all(-1)  # clipped or black pixels have no noise to see
    if use.sum() < 200:
        z = np.zeros(3)
        return z, z, np.zeros(0), np.zeros((0, 3))
    flat = use & (grad <= np.percentile(grad[use], 50))
    edges = np.quantile(lum[flat], np.linspace(0, 1, num_bins + 1))
    bins, sig = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = flat & (lum >= lo) & (lum <= hi)
        if sel.sum() < 50:
            continue
        r = res[sel]
        bins.append(float(lum[sel].mean()))
        sig.append(1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0))
    bins, sig = np.asarray(bins), np.asarray(sig)
    a, b = np.zeros(3), np.zeros(3)
    if len(bins) >= 2:
        design = np.stack([np.ones_like(bins), bins], -1)
        for ch in range(3):
            from scipy.optimize import nnls

            (a[ch], b[ch]), _ = nnls(design, sig[:, ch] ** 2)
    elif len(bins) == 1:
        a = sig[0] ** 2
    return np.sqrt(a), b, bins, sig


def jpeg_table(code: np.ndarray, max_blocks: int = 20000, seed: int = 0) -> np.ndarray | None:
    """The (8, 8) luminance quantisation steps (0..255 units) read off a decoded JPEG's 8 x 8
    block DCT (module doc); None for a photo with no block structure (a PNG, a resampled
    or cropped-off-grid JPEG)."""
    from scipy.fft import dctn

    c = np.asarray(code, np.float64)
    h, w = c.shape[0] // 8 * 8, c.shape[1] // 8 * 8
    if h < 16 or w < 16:
        return None
    y = (0.299 * c[:h, :w, 0] + 0.587 * c[:h, :w, 1] + 0.114 * c[:h, :w, 2]) * 255.0 - 128.0
    blocks = y.reshape(h // 8, 8, w // 8, 8).transpose(0, 2, 1, 3).reshape(-1, 8, 8)
    if len(blocks) > max_blocks:
        blocks = blocks[np.random.default_rng(seed).choice(len(blocks), max_blocks, replace=False)]
    coef = dctn(blocks, axes=(1, 2), norm="ortho").reshape(len(blocks), 64)
    table = np.zeros(64)
    found = 0
    qs = np.arange(2, 121)
    for k in range(1, 64):
        ck = coef[:, k]
        ok = np.zeros(len(qs), bool)
        for i, q in enumerate(qs):
            # only coefficients that must sit on a non-zero multiple of q test it (small
            # ones fit any large q); decoding rounds pixels, blurring each multiple by ~0.3
            big = ck[np.abs(ck) > 0.5 * q + 0.5]
            ok[i] = len(big) >= 30 and np.mean(np.cos(2 * np.pi * big / q)) > 0.6
        if ok.any():
            table[k] = float(qs[ok].max())
            found += 1
        else:
            table[k] = np.nan  # no step above 1 is seen (or too few kept coefficients)
    if found < 5:  # no step seen: not a JPEG (or quality ~100, or cropped off the 8 x 8 grid)
        return None
    # the DC step (k = 0) is not identifiable the same way (block means vary smoothly): take
    # the IJG table's ratio to its neighbours
    table[0] = np.nan
    t = table.reshape(8, 8)
    q = _nearest_quality(t)
    ref = ijg_luma_table(q)
    return np.where(np.isnan(t), ref, t)


def _nearest_quality(table: np.ndarray) -> int:
    ok = ~np.isnan(table)
    errs = [np.mean(np.abs(np.log(ijg_luma_table(q)[ok]) - np.log(np.maximum(table[ok], 1)))) for q in range(1, 101)]
    return int(np.argmin(errs)) + 1


def jpeg_sigma(code: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(H, W) quantisation std (code units) of each pixel: its 8 x 8 block's kept
    coefficients' ``q_k^2 / 12`` spread over 64 pixels (module doc)."""
    from scipy.fft import dctn

    c = np.asarray(code, np.float64)
    h, w = c.shape[0] // 8 * 8, c.shape[1] // 8 * 8
    y = (0.299 * c[:h, :w, 0] + 0.587 * c[:h, :w, 1] + 0.114 * c[:h, :w, 2]) * 255.0 - 128.0
    blocks = y.reshape(h // 8, 8, w // 8, 8).transpose(0, 2, 1, 3)
    coef = dctn(blocks, axes=(2, 3), norm="ortho")
    kept = np.abs(coef) > 0.5 * table
    kept[..., 0, 0] = True
    k64 = kept.reshape(*kept.shape[:2], 64)
    t64 = table.reshape(64)
    # Coefficients rounded to zero lost what they held. Model each frequency's coefficients
    # as Laplacian of scale lam_k, from the fraction p_k kept: P(|C| > q/2) = exp(-q / (2 lam));
    # then E[C^2 | |C| < q/2] is the variance a zeroed one carries. It is counted in blocks
    # with detail (3 or more AC coefficients kept); a flat block lost only noise, which the
    # sensor term measures.
    p_k = np.clip(k64.reshape(-1, 64).mean(axis=0), 1e-4, 0.999)
    lam = -t64 / (2.0 * np.log(p_k))
    hq = 0.5 * t64
    x = hq / lam
    # E[C^2 ; |C| < h] / P(|C| < h) for a Laplacian: lam^2 (2 - e^-x (x^2 + 2 x + 2)) / (1 - e^-x)
    v0 = lam**2 * (2.0 - np.exp(-x) * (x * x + 2 * x + 2)) / np.maximum(1.0 - np.exp(-x), 1e-12)
    v0 = np.minimum(v0, t64**2 / 12.0)
    busy = k64[..., 1:].sum(axis=-1) >= 3
    var = ((k64 * t64**2 / 12.0).sum(axis=-1) + busy * ((~k64) * v0).sum(axis=-1)) / 64.0  # 0..255 units^2
    out = np.full(c.shape[:2], float(np.median(var)))
    out[:h, :w] = np.repeat(np.repeat(var, 8, axis=0), 8, axis=1)
    return np.sqrt(out) / 255.0


def estimate_photo_noise(code: np.ndarray, mask: np.ndarray | None = None, *, bits: int = 8,
                         jpeg: bool | None = None) -> NoiseEstimate:
    """The noise model of the module doc for (H, W, 3) code values in [0, 1].

    ``mask``: pixels the sensor term is measured on (default all); ``jpeg``: whether to
    look for JPEG quantisation (None: look, and use it when the photo shows it).
    """
    c = np.asarray(code, np.float64)
    # the sensor term from at most ~4 Mpx (a central window: plenty of flat pixels per bin)
    h, w = c.shape[:2]
    win = 2048
    if h * w > win * win:
        y0, x0 = max(0, (h - win) // 2), max(0, (w - win) // 2)
        sub = (slice(y0, y0 + win), slice(x0, x0 + win))
        read, gain, bins, bin_sigma = sensor_noise(c[sub], None if mask is None else np.asarray(mask)[sub])
    else:
        read, gain, bins, bin_sigma = sensor_noise(c, mask)
    var = read[None, None, :] ** 2 + gain[None, None, :] * c
    table = jpeg_table(c) if jpeg is not False else None
    quality = None
    js_mean = 0.0
    if table is not None:
        quality = _nearest_quality(table)
        js = jpeg_sigma(c, table)
        js_mean = float(js.mean())
        var = var + js[..., None] ** 2
    var = var + 1.0 / (12.0 * (2.0**bits - 1.0) ** 2)
    return NoiseEstimate(np.sqrt(var).astype(np.float32), tuple(float(v) for v in read), tuple(float(v) for v in gain),
                         table, quality, js_mean, bins, bin_sigma)
