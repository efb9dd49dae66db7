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
* Brackets (:func:`merge_exposures`): registered onto one ball outline when they differ
  (:mod:`.registration`), exposure times given, from EXIF or measured, the camera response
  recovered from them (:mod:`.response`), then the Debevec-Malik merge
  ``E = sum_i w(c_i) f^-1(c_i) / t_i / sum_i w(c_i)`` with the hat weight
  ``w(c) = min(c, 1 - c)`` on code values, zero where clipped; ``E`` is in units of the
  first photo's exposure (``E t_0``). Pixels clipped in every bracket stay censored at the
  strongest lower bound, ``f^-1(clip) / t_min``.
* Clipped lights (:func:`clipped_light_bound`): a light clipped in every photo has a power
  of at least the clip level times the solid angle its clipped pixels see on the ball.
"""

from __future__ import annotations

import math
import os
from typing import Literal, NamedTuple, Sequence

import equinox as eqx
import numpy as np
from jaxtyping import Array, Bool, Float
from skimage.measure import label

from ..errors import PhotoError, ShapeError
from ..io import read_image
from .noise import estimate_photo_noise
from .registration import BracketRegistration, locate_brackets, resample_to_circle
from .response import CameraResponse, recover_response, srgb_oetf, srgb_response

LDR_FORMATS = ("jpeg", "png", "tiff", "bmp", "targa", "webp", "pnm")


class Photo(eqx.Module):
    """A linear photo: ``linear`` (H, W, 3) radiance, ``sigma`` (H, W, 3) noise std,
    ``clipped`` (H, W, 3) censored mask; ``exposure_time`` in seconds (None if unknown),
    ``hdr`` whether the source was HDR, ``source`` a name for messages, ``fov_deg`` the
    vertical field of view from EXIF (:func:`camera_from_exif`: only for the camera's full
    frame; None if unknown or cropped: orthographic), ``camera_reason`` why (for the report)."""

    linear: Float[Array, "H W 3"]
    sigma: Float[Array, "H W 3"]
    clipped: Bool[Array, "H W 3"]
    exposure_time: float | None = eqx.field(static=True, default=None)
    hdr: bool = eqx.field(static=True, default=True)
    source: str = eqx.field(static=True, default="<array>")
    fov_deg: float | None = eqx.field(static=True, default=None)
    camera_reason: str = eqx.field(static=True, default="")

    @property
    def height(self) -> int:
        return int(self.linear.shape[0])

    @property
    def width(self) -> int:
        return int(self.linear.shape[1])


def linearize(code: np.ndarray, response: str | float | np.ndarray | CameraResponse = "srgb") -> tuple[np.ndarray, np.ndarray]:
    """Linear values and the slope ``d linear / d code`` for LDR code values in [0, 1].

    ``response``: ``"srgb"`` (IEC 61966-2-1 EOTF), a number ``gamma`` (``c ** gamma``), a
    1-D table of linear values for equally spaced codes (interpolated), or a
    :class:`~envmap_jax.inverse.response.CameraResponse` (per channel; ``code`` (..., 3)).
    """
    if isinstance(response, CameraResponse):
        lin, slope = response.to_linear(code)
        return lin.astype(np.float32), slope.astype(np.float32)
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
    noise_model: Literal["immerkaer", "photo"] = "immerkaer",
) -> Photo:
    """A :class:`Photo` from an (H, W, 3) array: linear radiance if ``hdr``, else code
    values in [0, 1] (linearised by ``response``, clipped at ``clip_level``).

    ``noise``: the noise std (linear units for HDR, code units for LDR) if known, else
    estimated: ``noise_model="immerkaer"`` one std per channel (:func:`estimate_noise`) plus
    the quantisation step; ``"photo"`` (LDR): per pixel, sensor noise by intensity plus
    the JPEG quantisation read off the photo (:func:`~.noise.estimate_photo_noise`). Raises :class:`PhotoError` for non-finite or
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
        if noise is None and noise_model == "photo":
            sig = slope * estimate_photo_noise(img, ~clipped.any(axis=-1), bits=bits).sigma
        else:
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
    noise_model: Literal["immerkaer", "photo"] = "immerkaer",
) -> Photo:
    """Read a photo (any OpenImageIO format) as a :class:`Photo`.

    8/16-bit files are LDR (linearised, clipped pixels censored); float files (EXR, HDR)
    are HDR. The exposure time is ``exposure_time`` if given, else EXIF ``ExposureTime``.
    Raises :class:`envmap_jax.errors.ImageReadError` for unreadable files.
    """
    img, meta = read_image(path, linearize="none")
    is_ldr = str(meta.get("sample_type", "")).startswith(("uint", "int")) and meta.get("format") != "hdr"
    t = exposure_time if exposure_time is not None else meta.get("exposure_time")
    photo = photo_from_array(
        img, hdr=not is_ldr, response=response, clip_level=clip_level, bits=int(meta.get("bit_depth") or 8),
        exposure_time=t, noise=noise, source=os.fspath(path), noise_model=noise_model,
    )
    cam = camera_from_exif(meta)
    return Photo(photo.linear, photo.sigma, photo.clipped, photo.exposure_time, photo.hdr, photo.source, cam.fov_deg,
                 cam.reason)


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


# Aspect ratios of camera sensors (and their portrait forms): the 35 mm-equivalent focal
# length describes the diagonal of such a frame; a file of another shape was cropped.
_SENSOR_ASPECTS = (3 / 2, 4 / 3, 16 / 9)


class CameraChoice(NamedTuple):
    """How the pipeline should model a photo's camera, and why (one line for the report).

    ``projection``: ``"perspective"`` (``fov_deg`` the vertical field of view) or
    ``"orthographic"`` (``fov_deg`` None)."""

    projection: Literal["perspective", "orthographic"]
    fov_deg: float | None
    reason: str

    def to_dict(self) -> dict:
        return {"projection": self.projection, "fov_deg": self.fov_deg, "reason": self.reason}


def camera_from_exif(meta: dict) -> CameraChoice:
    """The EXIF field of view (:func:`fov_from_exif`) only when the file is the camera's
    full frame, else orthographic, with the reason.

    Full frame: EXIF's pixel dimensions (``Exif:PixelXDimension / PixelYDimension``) have the
    file's aspect ratio (the same size, or the frame resized as a whole), and that aspect
    ratio is a sensor's (3:2, 4:3, 16:9, either orientation). A hand crop, or a square
    crop whose editor rewrote the EXIF dimensions, fails one of these: the 35 mm figure
    then describes a frame the file is not, and the field of view it gives is wrong.
    """
    f35 = meta.get("focal_length_35mm")
    w, h = meta.get("width"), meta.get("height")
    if not f35 or f35 <= 0 or not w or not h:
        return CameraChoice("orthographic", None, "orthographic: no 35 mm-equivalent focal length in EXIF")
    px, py = (meta.get("exif_pixel_size") or [None, None])[:2]
    if not px or not py:
        return CameraChoice("orthographic", None,
                            "orthographic: EXIF gives no pixel dimensions, so the file may be a crop of the frame")
    if abs(math.log((px / py) / (w / h))) > 0.01:
        return CameraChoice("orthographic", None,
                            f"orthographic: the {w}x{h} file is a crop of the camera's {int(px)}x{int(py)} frame")
    aspect = max(w, h) / min(w, h)
    if min(abs(math.log(aspect / a)) for a in _SENSOR_ASPECTS) > 0.01:
        return CameraChoice("orthographic", None,
                            f"orthographic: the {w}x{h} file's aspect ratio {aspect:.3g} is no camera sensor's "
                            "(3:2, 4:3, 16:9), so it is a crop")
    fov, why = fov_from_exif(meta)
    if fov is None:
        return CameraChoice("orthographic", None, f"orthographic: {why}")
    resized = "" if (int(px), int(py)) == (int(w), int(h)) else f", the {int(px)}x{int(py)} frame resized"
    return CameraChoice("perspective", fov, f"perspective {fov:.4g} deg: {why}, full frame{resized}")


class BracketMerge(NamedTuple):
    """Result of :func:`merge_exposures`.

    ``photo``: the merged HDR :class:`Photo` (radiance in units of the first photo's
    exposure, i.e. ``E t_0``; censored where every bracket clips); ``response``: the
    camera response used (:class:`~envmap_jax.inverse.response.CameraResponse`, recovered
    or sRGB), with the exposure times and how they were obtained; ``registration``: how
    the brackets were put onto one outline (:class:`~.registration.BracketRegistration`),
    None when they were already aligned (same size, no circle to register on);
    ``notes``: lines for the report (measured times and why, registration, ...).
    """

    photo: Photo
    response: CameraResponse
    registration: BracketRegistration | None
    notes: tuple

    @property
    def exposure_times(self) -> tuple:
        return self.response.exposure_times

    def to_dict(self) -> dict:
        return {"response": self.response.to_dict(),
                "registration": None if self.registration is None else self.registration.to_dict(),
                "notes": list(self.notes)}


def merge_exposures(
    photos: Sequence[Photo],
    exposure_times: Sequence[float] | None = None,
    *,
    response: Literal["recover", "srgb"] | CameraResponse = "recover",
    relative_exposures: Literal["auto", "metadata", "measured"] = "auto",
    register: Literal["auto", "always", "never"] = "auto",
    circles: Sequence | None = None,
    smoothness: float = 50.0,
    ratio_tolerance: float = 2.0,
) -> BracketMerge:
    """Merge an exposure-bracketed set of LDR photos of one view into one HDR photo.

    1. Registration (``register="auto"``: when the photos differ in size or ``circles``
       are given; ``"always"``: also detect and compare the balls of same-size photos):
       each ball found and every photo resampled onto the best-exposed one's outline
       (:mod:`.registration`); pixels that fall outside a photo's frame are left out of it.
    2. Exposure times: ``exposure_times`` (given; e.g. the CLI's ``--exposures``), else
       EXIF when complete and consistent with the pixels, else measured from the pixels
       the brackets share (``relative_exposures="auto"``, the default; ``"measured"``
       forces measuring, ``"metadata"`` insists on EXIF and raises when it disagrees).
    3. The camera response: recovered from the brackets (``response="recover"``:
       Debevec-Malik with a smoothness prior, :func:`~.response.recover_response`), the sRGB
       EOTF (``"srgb"``), or a given :class:`~.response.CameraResponse`. The photos' code
       values are their linear values re-encoded by sRGB (the inverse of
       :func:`photo_from_array`'s default linearisation).
    4. ``E = sum_i w(c_i) f^-1(c_i) / t_i / sum_i w(c_i) * t_0``, hat weights
       ``w(c) = min(c, 1 - c)`` on code values, zero where clipped or outside the frame;
       noise propagated through the response's slope. Pixels clipped in every bracket stay
       censored at the strongest lower bound ``f^-1(clip) / t_min * t_0``.

    Raises :class:`PhotoError` for fewer than two photos, HDR inputs, wrong numbers of
    times, non-positive or repeated times, or (``"metadata"``) EXIF times that disagree
    with the pixels; :class:`~envmap_jax.errors.SphereNotFoundError` when photos of
    different sizes must be registered and a ball cannot be found.
    """
    if relative_exposures not in ("auto", "metadata", "measured"):
        raise ValueError(f"relative_exposures must be 'auto', 'metadata' or 'measured', not {relative_exposures!r}")
    if register not in ("auto", "always", "never"):
        raise ValueError(f"register must be 'auto', 'always' or 'never', not {register!r}")
    photos = list(photos)
    if len(photos) < 2:
        raise PhotoError("a bracketed merge needs at least two photos")
    if any(p.hdr for p in photos):
        raise PhotoError("bracketed photos must be LDR (8/16-bit); an HDR photo needs no merge: "
                         + ", ".join(p.source for p in photos if p.hdr))
    names = [p.source for p in photos]
    if exposure_times is not None:
        times_given = [float(t) for t in exposure_times]
        if len(times_given) != len(photos):
            raise PhotoError(f"{len(times_given)} exposure times given for {len(photos)} photos")
        if any(not (math.isfinite(t) and t > 0) for t in times_given):
            raise PhotoError(f"exposure times must be positive; got {times_given}")
        if len(set(times_given)) < len(times_given):
            raise PhotoError(f"bracketed photos need different exposure times; got {times_given}")
    else:
        times_given = None
    exif = [p.exposure_time for p in photos]
    notes: list[str] = []

    # 1. registration onto one outline
    lin = [np.asarray(p.linear, np.float64) for p in photos]
    sig = [np.asarray(p.sigma, np.float64) for p in photos]
    clip = [np.asarray(p.clipped) for p in photos]
    code = [srgb_oetf(x) for x in lin]
    sizes = {x.shape for x in lin}
    reg = None
    if register == "always" or (register == "auto" and (len(sizes) > 1 or circles is not None)):
        reg = locate_brackets(code, circles)
        ref = reg.circles[reg.reference]
        valid = []
        for i in range(len(photos)):
            if not reg.resampled[i]:
                valid.append(np.ones(lin[reg.reference].shape[:2], bool) if lin[i].shape == lin[reg.reference].shape
                             else None)
                continue
            src = reg.circles[i]
            code[i], inside = resample_to_circle(code[i], src, ref, reg.size)
            lin[i], _ = resample_to_circle(lin[i], src, ref, reg.size)
            sig[i], _ = resample_to_circle(sig[i], src, ref, reg.size)
            c_i, _ = resample_to_circle(clip[i].astype(np.float64), src, ref, reg.size, order=0)
            clip[i] = c_i > 0.5
            valid.append(inside)
        valid = [np.ones(lin[reg.reference].shape[:2], bool) if v is None else v for v in valid]
        moved = [f"{names[i]} ({reg.shift_px[i]:.1f} px, x{reg.scale[i]:.3f})" for i in range(len(photos)) if reg.resampled[i]]
        notes.append("brackets registered onto the ball of " + names[reg.reference]
                     + (": " + ", ".join(moved) if moved else " (already aligned)"))
    elif len(sizes) > 1:
        raise PhotoError("bracketed photos must all have the same size to merge unregistered; got "
                         + ", ".join(f"{n} {x.shape[1]}x{x.shape[0]}" for n, x in zip(names, lin)))
    else:
        valid = [np.ones(lin[0].shape[:2], bool) for _ in photos]
    codes = np.stack(code)
    valid_all = np.all(np.stack(valid), axis=0)

    # 2-3. exposure times and response
    if isinstance(response, CameraResponse) or response == "srgb":
        resp = response if isinstance(response, CameraResponse) else srgb_response()
        times, source, note = _times_for_fixed_response(codes, resp, times_given, exif, relative_exposures,
                                                        ratio_tolerance, names, valid_all)
        resp = resp._replace(exposure_times=tuple(times), exposure_source=source,
                             exif_times=tuple(exif), note=note)
    elif response == "recover":
        exif_arg = None if relative_exposures == "measured" else exif
        resp = recover_response(codes, times_given, valid=valid_all, smoothness=smoothness, exif_times=exif_arg)
        if relative_exposures == "metadata" and times_given is None and resp.exposure_source != "exif":
            raise PhotoError(f"exposure metadata inconsistent: {resp.note or 'EXIF exposure times missing'}")
    else:
        raise ValueError(f"response must be 'recover', 'srgb' or a CameraResponse; got {response!r}")
    if resp.note:
        notes.append(resp.note)
    times = np.asarray(resp.exposure_times, np.float64)

    # 4. the merge, through the response
    lin_r, slope = zip(*(resp.to_linear(c) for c in codes))
    lin_r, slope = np.stack(lin_r), np.stack(slope)
    clip_s = np.stack(clip)
    valid_s = np.stack(valid)[..., None]
    # noise in code units, from each photo's sigma through the sRGB slope it was made with
    _, srgb_slope = linearize(codes.reshape(-1, 3), "srgb")
    sig_code = np.stack(sig) / np.maximum(srgb_slope.reshape(codes.shape), 1e-12)
    sig_r = slope * sig_code
    w = np.where(clip_s | ~valid_s, 0.0, np.minimum(codes, 1.0 - codes) + 1e-4)
    t = times[:, None, None, None]
    t0 = times[0]
    wsum = w.sum(axis=0)
    est = (w * lin_r / t).sum(axis=0) / np.maximum(wsum, 1e-12) * t0
    var = (w * w * sig_r * sig_r / (t * t)).sum(axis=0) / np.maximum(wsum, 1e-12) ** 2 * t0 * t0
    censored = (clip_s | ~valid_s).all(axis=0) & (clip_s & valid_s).any(axis=0)
    bound = (np.where(clip_s & valid_s, lin_r, 0.0) / t).max(axis=0) * t0
    est = np.where(censored, bound, est)
    sd = np.where(censored, (np.where(valid_s, sig_r, np.inf) / t).min(axis=0) * t0, np.sqrt(var))
    nothing = wsum <= 0
    sd = np.where(nothing & ~censored, np.inf, sd)
    if nothing.any() and not censored.all():
        est = np.where(nothing & ~censored, 0.0, est)
    fovs = {p.fov_deg for p in photos}
    reasons = {p.camera_reason for p in photos}
    merged = Photo(np.asarray(est, np.float32), np.asarray(np.minimum(sd, 3e38), np.float32), censored, float(t0), True,
                   "merge(" + ", ".join(names) + ")", fovs.pop() if len(fovs) == 1 and reg is None else None,
                   reasons.pop() if len(reasons) == 1 and reg is None else
                   "orthographic: brackets registered by resampling (a perspective camera no longer applies)")
    return BracketMerge(merged, resp, reg, tuple(notes))


def merge_brackets(photos: Sequence[Photo], exposure_times: Sequence[float] | None = None, ratio_tolerance: float = 2.0,
                   relative_exposures: str = "auto", **kwargs) -> Photo:
    """:func:`merge_exposures`' merged photo (the same arguments; ``kwargs``: ``response``,
    ``register``, ``circles``, ``smoothness``). Kept for callers that only need the photo;
    the report's response curve and notes come from :func:`merge_exposures`."""
    return merge_exposures(photos, exposure_times, relative_exposures=relative_exposures,
                           ratio_tolerance=ratio_tolerance, **kwargs).photo


def _times_for_fixed_response(codes, resp, times_given, exif, mode, tol, names, valid):
    """Exposure times for a fixed response: given, EXIF (checked against the pixels), or
    the brightness ratios measured on pixels well exposed in two photos."""
    lin = np.stack([resp.to_linear(c)[0] for c in codes])
    clip = (codes >= 0.98) | ~valid[None, ..., None]
    if times_given is not None:
        return list(times_given), "given", ""
    ratios = _measured_ratios(lin, clip, codes)
    have_exif = all(t is not None and t > 0 for t in exif) and len(set(exif)) == len(exif)
    if mode != "measured" and have_exif:
        bad = [i for i, m in enumerate(ratios) if i and m is not None and not (
            exif[i] / exif[0] / tol <= m <= exif[i] / exif[0] * tol)]
        if not bad:
            return list(exif), "exif", ""
        i = bad[0]
        note = (f"EXIF exposure times disagree with the pixels: {names[i]} is {ratios[i]:.3g}x as bright as {names[0]}, "
                f"its exposure time ratio is {exif[i] / exif[0]:.3g}; exposure times measured from the pixels instead")
        if mode == "metadata":
            raise PhotoError(f"exposure metadata inconsistent: {note}")
    else:
        if mode == "metadata":
            raise PhotoError(f"exposure time unknown for {[n for n, t in zip(names, exif) if t is None]}: "
                             "give the exposure times (--exposures T1,T2,...)")
        note = "exposure times measured from the pixels the brackets share"
    if any(r is None for r in ratios):
        raise PhotoError("too few pixels are well exposed in two photos to measure their exposure ratio; "
                         "give the exposure times (--exposures T1,T2,...)")
    scale = exif[0] if exif[0] else 1.0
    return [scale * r for r in ratios], "measured", note


def _measured_ratios(lin, clip, code) -> list[float | None]:
    """Brightness of each photo against the first: median ratio on pixels well exposed in both."""
    out: list[float | None] = [1.0]
    for i in range(1, lin.shape[0]):
        good = (~clip[0]) & (~clip[i]) & (code[0] > 0.1) & (code[0] < 0.9) & (code[i] > 0.1) & (code[i] < 0.9)
        out.append(float(np.median(lin[i][good] / np.maximum(lin[0][good], 1e-12))) if good.sum() >= 50 else None)
    return out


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
                 photo.fov_deg, photo.camera_reason)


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
    loc = local_max(linear, window)[..., None]
    return np.sqrt(np.asarray(sigma, np.float64) ** 2 + (relative * loc) ** 2).astype(np.float32)


def local_max(linear, window: int) -> np.ndarray:
    """(H, W) the photo's maximum over channels in a ``window`` x ``window`` neighbourhood
    (edges replicated): the ``M`` of :func:`local_max_noise`."""
    from scipy.ndimage import maximum_filter

    lin = np.asarray(linear, np.float64)
    return maximum_filter(lin.max(axis=-1), size=int(window), mode="nearest")


class ClippedLightBound(NamedTuple):
    """A lower bound on the brightest clipped light's power, seen on a mirror ball.

    ``power`` (3,): at least ``sum_pixels L_clip / F * dOmega`` per channel, in radiance x
    steradian (the photo's linear units times sr, the unit of a light's power in the fit
    report); ``luminance_power`` the same for luminance (Rec. 709 weights);
    ``solid_angle_sr`` the directions its clipped pixels see; ``num_pixels``; ``centre_px``
    (x, y) of the clipped region; ``clip_level`` (3,) the largest linear value it holds
    per channel. ``message`` the line the command prints on stderr.
    """

    power: tuple
    luminance_power: float
    solid_angle_sr: float
    num_pixels: int
    centre_px: tuple
    clip_level: tuple
    message: str

    def to_dict(self) -> dict:
        return {"power_lower_bound": list(self.power), "luminance_power_lower_bound": self.luminance_power,
                "solid_angle_sr": self.solid_angle_sr, "num_pixels": self.num_pixels,
                "centre_px": list(self.centre_px), "clip_level": list(self.clip_level), "message": self.message}


#: Clipped pixels count within this fraction of the outline radius: the rim compresses the
#: cap behind the ball into a ring a pixel or two wide, where a pixel mixes directions tens of
#: degrees apart (and the ball's edge with the background).
CLIPPED_INNER = 0.97


def mirror_pixel_solid_angle(radius: float) -> float:
    """Solid angle (sr) one pixel sees on an orthographic mirror ball of ``radius`` pixels:
    the disc maps onto the whole sphere with ``dOmega = 4 dA`` (:mod:`envmap_jax.maps.probe_maps`),
    so ``4 / r^2``."""
    return 4.0 / float(radius) ** 2


def clipped_regions(photo: Photo, circle, inner: float = CLIPPED_INNER) -> np.ndarray:
    """Connected clipped regions on the ball: (H, W) int labels, 0 off them, 1..n each
    region (8-connected; a pixel counts when any channel is clipped and its centre lies
    within ``inner`` of the radius of ``circle`` = ``(cx, cy, r)`` pixels)."""
    cx, cy, r = (float(v) for v in circle)
    yy, xx = np.mgrid[0 : photo.height, 0 : photo.width] + 0.5
    on_ball = np.hypot(xx - cx, yy - cy) < inner * r
    return np.asarray(label(np.asarray(photo.clipped).any(axis=-1) & on_ball, connectivity=2))


def clipped_light_bound(photo: Photo, circle, *, reflectance: float | Sequence[float] = 1.0,
                        inner: float = CLIPPED_INNER) -> ClippedLightBound | None:
    """The lower bound on the power of the brightest light that clips on the ball (None
    when no pixel on the ball is censored).

    Censored pixels are lower bounds (:class:`Photo`): the radiance they see is at least
    ``value / F`` (``F`` the ball's reflectance, ``reflectance``; 1 for a mirror, ~0.6 for
    chrome at normal incidence: give the ball's, a lower ``F`` raises the bound). Each
    pixel sees :func:`mirror_pixel_solid_angle`, so a region of :func:`clipped_regions`
    holds a light of power at least ``sum value / F * 4 / r^2`` (a clipped channel at its
    clip value, the others at their measured value: also at least what the light gives
    there). The brightest light is the region with the largest bound (luminance).
    :func:`~envmap_jax.inverse.grey_ball.clipped_lights` is the same bound per region, with
    the ball's Fresnel per pixel and the map texels each region covers.
    """
    lab = clipped_regions(photo, circle, inner)
    n = int(lab.max())
    if n == 0:
        return None
    lin = np.asarray(photo.linear, np.float64)
    refl = np.broadcast_to(np.asarray(reflectance, np.float64), (3,))
    d_omega = mirror_pixel_solid_angle(float(circle[2]))
    sums = np.stack([np.bincount(lab.ravel(), weights=lin[..., c].ravel(), minlength=n + 1)[1:] for c in range(3)], -1)
    power = sums / refl * d_omega
    lum = power @ np.array([0.2126, 0.7152, 0.0722])
    k = int(np.argmax(lum))
    region = lab == k + 1
    npx = int(region.sum())
    ys, xs = np.nonzero(region)
    clip_lvl = tuple(float(v) for v in lin[region].max(axis=0))
    p = tuple(float(v) for v in power[k])
    msg = (f"the brightest light is clipped: its power is at least {lum[k]:.4g} (luminance x sr; RGB {p[0]:.4g}, "
           f"{p[1]:.4g}, {p[2]:.4g}; {npx} clipped pixels, {npx * d_omega:.3g} sr); give brackets or a grey ball")
    return ClippedLightBound(p, float(lum[k]), float(npx * d_omega), npx, (float(xs.mean() + 0.5), float(ys.mean() + 0.5)),
                             clip_lvl, msg)
