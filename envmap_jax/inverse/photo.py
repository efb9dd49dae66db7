"""Photos as data: loading, linearising, clipping (censoring) masks, noise, bracketed HDR merge.

A :class:`Photo` holds linear radiance (arbitrary units), a per-pixel noise standard
deviation and a ``clipped`` mask. Clipped pixels are *censored*: the true value is at
least the stored one (a lower bound), so the fit uses them as one-sided constraints,
never as data.

* LDR (8/16-bit JPEG, PNG, TIFF): code values ``c`` in [0, 1] are linearised by the sRGB
  EOTF (or ``c ** gamma``, or a given response table); a channel at or above
  ``clip_level`` (default 0.98: JPEG rings near white) is clipped. Noise is the
  quantisation step (``1 / (2^bits sqrt 12)``) plus sensor noise estimated from the
  image, both in code units, carried to linear units by the EOTF's slope.
* HDR (EXR, HDR): values are linear; noise is estimated from the image (Immerkaer's
  Laplacian-difference estimator, median form, robust to edges).
* Brackets: Debevec-Malik merge ``E = sum_i w(c_i) v_i / t_i / sum_i w(c_i)`` with the hat
  weight ``w(c) = min(c, 1 - c)`` on code values, zero where clipped; ``E`` is in units of
  the first photo's exposure (``E t_0``). Pixels clipped in every bracket stay censored
  at the strongest lower bound, ``clip / t_min``.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import equinox as eqx
import numpy as np
from jaxtyping import Array, Bool, Float

from ..errors import PhotoError, ShapeError

LDR_FORMATS = ("jpeg", "png", "tiff", "bmp", "targa", "webp", "pnm")


class Photo(eqx.Module):
    """A linear photo: ``linear`` (H, W, 3) radiance, ``sigma`` (H, W, 3) noise std,
    ``clipped`` (H, W, 3) censored mask; ``exposure_time`` in seconds (None if unknown),
    ``hdr`` whether the source was HDR, ``source`` a name for messages, ``fov_deg`` the
    vertical field of view from EXIF (:func:`fov_from_exif`; None if unknown)."""

    linear: Float[Array, "H W 3"]
    sigma: Float[Array, "H W 3"]
    clipped: Bool[Array, "H W 3"]
    exposure_time: float | None = eqx.field(static=True, default=None)
    hdr: bool = eqx.field(static=True, default=True)
    source: str = eqx.field(static=True, default="<array>")
    fov_deg: float | None = eqx.field(static=True, default=None)

    @property
    def height(self) -> int:
        return int(self.linear.shape[0])

    @property
    def width(self) -> int:
        return int(self.linear.shape[1])


def linearize(code: np.ndarray, response: str | float | np.ndarray = "srgb") -> tuple[np.ndarray, np.ndarray]:
    """Linear values and the slope ``d linear / d code`` for LDR code values in [0, 1].

    ``response``: ``"srgb"`` (IEC 61966-2-1 EOTF), a number ``gamma`` (``c ** gamma``), or
    a 1-D table of linear values for equally spaced codes (interpolated).
    """
    c = np.clip(np.asarray(code, np.float32), 0.0, 1.0)
    if isinstance(response, str):
        if response != "srgb":
            raise ValueError(f"unknown response {response!r}; use 'srgb', a gamma or a table")
        lo = c <= 0.04045
        lin = np.where(lo, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)
        slope = np.where(lo, 1.0 / 12.92, 2.4 / 1.055 * ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 1.4)
        return lin, slope
    if np.isscalar(response):
        g = float(response)
        if not (g > 0):
            raise ValueError(f"gamma must be positive; got {g}")
        return c**g, g * np.maximum(c, 1e-6) ** (g - 1.0)
    table = np.asarray(response, np.float64).ravel()
    if table.size < 2 or np.any(np.diff(table) < 0):
        raise ValueError("a response table needs at least 2 non-decreasing entries")
    grid = np.linspace(0.0, 1.0, table.size)
    lin = np.interp(c, grid, table)
    slope = np.interp(c, 0.5 * (grid[1:] + grid[:-1]), np.diff(table) / np.diff(grid))
    return lin, slope


def estimate_noise(image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-channel noise standard deviation (C,) by Immerkaer's estimator (1996), median form.

    The 3x3 kernel ``[[1,-2,1],[-2,4,-2],[1,-2,1]]`` cancels planes and constant
    curvature; for white noise its output has std ``6 sigma``. The median of ``|.|``
    over the interior (``mask`` pixels whose 3x3 neighbourhood is inside the mask) divided
    by ``0.6745 * 6`` is robust to the minority of pixels on edges.
    """
    img = np.asarray(image, np.float32)
    if mask is None and img.shape[0] * img.shape[1] > 2**21:
        # A central window of 2 M pixels is plenty for a noise level (and 10x faster).
        h0, w0 = (img.shape[0] - 1448) // 2, (img.shape[1] - 1448) // 2
        img = img[max(h0, 0) : max(h0, 0) + 1448, max(w0, 0) : max(w0, 0) + 1448]
    k = (
        img[:-2, :-2] - 2 * img[:-2, 1:-1] + img[:-2, 2:]
        - 2 * img[1:-1, :-2] + 4 * img[1:-1, 1:-1] - 2 * img[1:-1, 2:]
        + img[2:, :-2] - 2 * img[2:, 1:-1] + img[2:, 2:]
    )
    if mask is not None:
        m = np.asarray(mask, bool)
        inner = m[:-2, :-2] & m[:-2, 2:] & m[2:, :-2] & m[2:, 2:] & m[1:-1, 1:-1]
        if inner.sum() < 16:
            inner = np.ones(k.shape[:2], bool)
        k = k[inner]
    else:
        k = k.reshape(-1, k.shape[-1])
    return np.median(np.abs(k), axis=0) / (0.6745 * 6.0)


def photo_from_array(
    image,
    *,
    hdr: bool,
    response: str | float | np.ndarray = "srgb",
    clip_level: float = 0.98,
    bits: int = 8,
    exposure_time: float | None = None,
    noise: float | Sequence[float] | None = None,
    source: str = "<array>",
) -> Photo:
    """A :class:`Photo` from an (H, W, 3) array: linear radiance if ``hdr``, else code
    values in [0, 1] (linearised by ``response``, clipped at ``clip_level``).

    ``noise``: the noise std (linear units for HDR, code units for LDR) if known, else
    estimated (:func:`estimate_noise`). Raises :class:`PhotoError` for non-finite or
    negative-only data, :class:`ShapeError` for a wrong shape.
    """
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 3:
        raise ShapeError(f"a photo must be an (H, W, 3) array with H, W >= 3; got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise PhotoError(f"photo {source} holds NaN or Inf values")
    if hdr:
        sig = np.asarray(noise, np.float64) if noise is not None else estimate_noise(img)
        sig = np.broadcast_to(np.maximum(sig, 1e-6 * max(float(np.median(np.abs(img))), 1e-12)), img.shape)
        lin = np.maximum(img, 0.0)
        clipped = np.zeros(img.shape, bool)
    else:
        lin, slope = linearize(img, response)
        clipped = img >= clip_level
        q = 1.0 / ((2.0**bits - 1.0) * math.sqrt(12.0))
        s_code = np.asarray(noise, np.float64) if noise is not None else estimate_noise(img)
        sig = slope * np.sqrt(q * q + np.square(s_code))
    return Photo(
        np.asarray(lin, np.float32), np.asarray(sig, np.float32), np.asarray(clipped), exposure_time, bool(hdr), source
    )


def load_photo(
    path,
    *,
    response: str | float | np.ndarray = "srgb",
    clip_level: float = 0.98,
    exposure_time: float | None = None,
    noise=None,
) -> Photo:
    """Read a photo (any OpenImageIO format) as a :class:`Photo`.

    8/16-bit files are LDR (linearised, clipped pixels censored); float files (EXR, HDR)
    are HDR. The exposure time is ``exposure_time`` if given, else EXIF ``ExposureTime``.
    Raises :class:`envmap_jax.errors.ImageReadError` for unreadable files.
    """
    from ..io import read_image

    img, meta = read_image(path, linearize="none")
    is_ldr = str(meta.get("sample_type", "")).startswith(("uint", "int")) and meta.get("format") != "hdr"
    t = exposure_time if exposure_time is not None else meta.get("exposure_time")
    photo = photo_from_array(
        img, hdr=not is_ldr, response=response, clip_level=clip_level, bits=int(meta.get("bit_depth") or 8),
        exposure_time=t, noise=noise, source=os.fspath(path),
    )
    fov, _ = fov_from_exif(meta)
    return Photo(photo.linear, photo.sigma, photo.clipped, photo.exposure_time, photo.hdr, photo.source, fov)


# Diagonal of the 36 x 24 mm frame: the "35 mm equivalent" focal length is defined by it
# (CIPA DC-008, FocalLengthIn35mmFilm), so it is independent of the sensor's aspect ratio.
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


def fov_from_exif(meta: dict) -> tuple[float | None, str]:
    """Vertical field of view (degrees) of a photo from its EXIF metadata, and why / why not.

    With ``f35`` the 35 mm-equivalent focal length (``Exif:FocalLengthIn35mmFilm``), the
    image diagonal spans 43.27 mm at focal length ``f35``, so for a ``W x H`` image the
    vertical half-extent is ``h = 43.27 / 2 * H / sqrt(W^2 + H^2)`` and
    ``fov = 2 atan(h / f35)``. The physical focal length alone does not give it (the sensor
    size is not in EXIF). A file whose aspect ratio differs from the camera's
    (``Exif:PixelXDimension / PixelYDimension``) was cropped after capture, which the
    35 mm figure does not know about: no field of view then. ``meta``: :func:`envmap_jax.io.read_image`'s.
    """
    f35 = meta.get("focal_length_35mm")
    w, h = meta.get("width"), meta.get("height")
    if not f35 or f35 <= 0 or not w or not h:
        return None, "no 35 mm-equivalent focal length in EXIF"
    px, py = (meta.get("exif_pixel_size") or [None, None])[:2]
    if px and py and abs(math.log((px / py) / (w / h))) > 0.01 and abs(math.log((py / px) / (w / h))) > 0.01:
        return None, f"the {w}x{h} file was cropped from the camera's {int(px)}x{int(py)} frame"
    half = 0.5 * _FULL_FRAME_DIAGONAL_MM * h / math.hypot(w, h)
    return math.degrees(2.0 * math.atan(half / f35)), f"EXIF 35 mm-equivalent focal length {f35:g} mm"


def _hat(code):
    return np.minimum(code, 1.0 - code)


def merge_brackets(photos: Sequence[Photo], exposure_times: Sequence[float] | None = None, ratio_tolerance: float = 2.0,
                   relative_exposures: str = "metadata") -> Photo:
    """Merge an exposure-bracketed set of LDR photos of one view into one HDR :class:`Photo`.

    Exposure times come from ``exposure_times`` or each photo's ``exposure_time`` (EXIF).
    Raises :class:`PhotoError` if the photos differ in size, if some or all lack an
    exposure time, if two photos share an exposure time, or if the brightness ratio
    measured on pixels well exposed in both differs from the ratio of exposure times
    by more than ``ratio_tolerance`` (inconsistent metadata). With
    ``relative_exposures="measured"`` the exposure ratios are instead taken from those
    brightness ratios (for cameras whose JPEG tone curve or auto-ISO makes EXIF times
    disagree with the pixels, as in the olapietka set: measured 0.026 where EXIF says
    1/16); the first photo's exposure time still sets the scale.
    """
    if relative_exposures not in ("metadata", "measured"):
        raise ValueError(f"relative_exposures must be 'metadata' or 'measured', not {relative_exposures!r}")
    photos = list(photos)
    if len(photos) < 2:
        raise PhotoError("a bracketed merge needs at least two photos")
    shapes = {p.linear.shape for p in photos}
    if len(shapes) > 1:
        raise PhotoError(f"bracketed photos must all have the same size; got {sorted(s[:2] for s in shapes)}")
    if exposure_times is None:
        times = [p.exposure_time for p in photos]
        if any(t is None for t in times):
            missing = [p.source for p in photos if p.exposure_time is None]
            raise PhotoError(f"exposure time unknown for {missing}: give the exposure times or photos with EXIF ExposureTime")
    else:
        times = list(exposure_times)
        if len(times) != len(photos):
            raise PhotoError(f"{len(times)} exposure times given for {len(photos)} photos")
    times = np.asarray(times, np.float64)
    if np.any(~np.isfinite(times)) or np.any(times <= 0):
        raise PhotoError(f"exposure times must be positive; got {times.tolist()}")
    if len(set(times.tolist())) < len(times):
        raise PhotoError(f"bracketed photos need different exposure times; got {times.tolist()}")

    lin = np.stack([np.asarray(p.linear, np.float64) for p in photos])
    sig = np.stack([np.asarray(p.sigma, np.float64) for p in photos])
    clip = np.stack([np.asarray(p.clipped) for p in photos])
    # Code values for the hat weights (sRGB re-encoding of the linear values).
    code = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.maximum(lin, 0.0031308) ** (1 / 2.4) - 0.055)
    if relative_exposures == "measured":
        ratios = _measured_ratios(lin, clip, code)
        if any(r is None for r in ratios):
            raise PhotoError("too few pixels are well exposed in two photos to measure their exposure ratio")
        times = times[0] * np.asarray(ratios, np.float64)
    else:
        _check_ratios(lin, clip, code, times, ratio_tolerance, [p.source for p in photos])
    w = np.where(clip, 0.0, _hat(code) + 1e-4)
    t = times[:, None, None, None]
    t0 = times[0]
    wsum = w.sum(axis=0)
    est = (w * lin / t).sum(axis=0) / np.maximum(wsum, 1e-12) * t0
    var = (w * w * sig * sig / (t * t)).sum(axis=0) / np.maximum(wsum, 1e-12) ** 2 * t0 * t0
    all_clipped = clip.all(axis=0)
    # Strongest lower bound: the clipped value of the shortest exposure.
    bound = (np.where(clip, lin, 0.0) / t).max(axis=0) * t0
    est = np.where(all_clipped, bound, est)
    sd = np.where(all_clipped, (sig / t).min(axis=0) * t0, np.sqrt(var))
    fovs = {p.fov_deg for p in photos}
    return Photo(np.asarray(est, np.float32), np.asarray(sd, np.float32), all_clipped, float(t0), True,
                 "merge(" + ", ".join(p.source for p in photos) + ")", fovs.pop() if len(fovs) == 1 else None)


def _measured_ratios(lin, clip, code) -> list[float | None]:
    """Brightness of each photo against the first: median ratio on pixels well exposed in both."""
    out: list[float | None] = [1.0]
    for i in range(1, lin.shape[0]):
        good = (~clip[0]) & (~clip[i]) & (code[0] > 0.1) & (code[0] < 0.9) & (code[i] > 0.1) & (code[i] < 0.9)
        out.append(float(np.median(lin[i][good] / np.maximum(lin[0][good], 1e-12))) if good.sum() >= 50 else None)
    return out


def _check_ratios(lin, clip, code, times, tol, names):
    """Refuse metadata whose exposure ratios disagree with the measured brightness ratios."""
    for i, measured in enumerate(_measured_ratios(lin, clip, code)):
        if i == 0 or measured is None:
            continue
        expected = times[i] / times[0]
        if not (expected / tol <= measured <= expected * tol):
            raise PhotoError(
                f"exposure metadata inconsistent: {names[i]} is {measured:.3g}x as bright as {names[0]}, "
                f"but its exposure time ratio is {expected:.3g} (pass relative_exposures='measured' to use "
                "the measured ratios)"
            )


def downsample_photo(photo: Photo, factor: int) -> Photo:
    """Box-filter a photo by an integer ``factor`` (pixel = mean of ``factor^2`` pixels).

    Pixel coordinates scale by ``1 / factor``. A coarse pixel containing a clipped one is
    censored (its mean with clipped pixels at their clip values is a lower bound).
    """
    if factor <= 1:
        return photo
    h, w = photo.height // factor * factor, photo.width // factor * factor

    def blocks(a):
        a = np.asarray(a)[:h, :w]
        return a.reshape(h // factor, factor, w // factor, factor, 3)

    lin = blocks(photo.linear).astype(np.float64).mean(axis=(1, 3))
    sig = np.sqrt(np.square(blocks(photo.sigma).astype(np.float64)).sum(axis=(1, 3))) / factor**2
    clip = blocks(photo.clipped).any(axis=(1, 3))
    return Photo(np.asarray(lin, np.float32), np.asarray(sig, np.float32), clip, photo.exposure_time, photo.hdr, photo.source,
                 photo.fov_deg)


def local_max_noise(linear, sigma, relative: float, window: int) -> np.ndarray:
    """Per-pixel noise ``sqrt(sigma^2 + (relative * M)^2)``, ``M`` the photo's maximum (over
    channels) in a ``window`` x ``window`` neighbourhood: a model error that scales with
    the local maximum, not with the pixel's own value.

    Why: a map of finite resolution (or a ball that is not an ideal sphere) cannot place
    detail finer than its texel (a sun, an edge), and the misfit spreads over the texel's
    footprint at the level of the brightest pixel there. A relative error on the pixel's
    *own* value trusts the dark pixels around a sun 1000x more than the sun and pushes the
    sun's texel down: measured, 70 % of a clear-sky map's power was lost that way.
    """
    from scipy.ndimage import maximum_filter

    lin = np.asarray(linear, np.float64)
    loc = maximum_filter(lin.max(axis=-1), size=int(window), mode="nearest")[..., None]
    return np.sqrt(np.asarray(sigma, np.float64) ** 2 + (relative * loc) ** 2).astype(np.float32)
