"""Registering exposure brackets of one view onto one ball outline.

Brackets shot by hand, or cropped to the ball one by one, differ by a shift and a scale:
each photo's ball is found (:func:`~envmap_jax.inverse.detect.detect_sphere`; the
best-exposed bracket first, the others searched near it), and every photo is resampled
by the similarity that maps its outline onto the reference one,

    x_ref = c_ref + (r_ref / r_i) (x_i - c_i),

so pixel ``p`` of the registered photo ``i`` is read (bilinearly) at
``c_i + (r_i / r_ref) (p - c_ref)``. The reference is the best-exposed bracket (fewest
clipped or black pixels); the registered photos have its size. A mirror ball's image
depends only on where the ball is and how large (the camera's small motion between
brackets moves the ball, not what it reflects), so this is exact for an orthographic view
and, for a ball far from the camera, to first order otherwise.

Arrays only (this module sits below :mod:`.photo`, which calls it from
:func:`~envmap_jax.inverse.photo.merge_exposures`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from .detect import SphereCircle, detect_sphere


class BracketRegistration(NamedTuple):
    """Where the ball is in each bracket and how each maps onto the reference.

    ``circles``: each photo's outline (its own pixels); ``reference``: index of the
    reference photo; ``scale`` (P,): ``r_ref / r_i``; ``shift_px`` (P,): how far each
    ball's centre sits from the reference's, after scaling (pixels of the reference);
    ``resampled`` (P,): whether the photo had to be resampled (False for the reference and
    photos already on its outline within ``0.25`` px); ``size``: (width, height) of the
    registered photos.
    """

    circles: tuple
    reference: int
    scale: tuple
    shift_px: tuple
    resampled: tuple
    size: tuple

    def to_dict(self) -> dict:
        return {"circles": [[float(v) for v in c] for c in self.circles], "reference": int(self.reference),
                "scale": [float(s) for s in self.scale], "shift_px": [float(s) for s in self.shift_px],
                "resampled": [bool(r) for r in self.resampled], "size": list(self.size)}


def exposure_quality(code: np.ndarray) -> float:
    """Fraction of pixels usefully exposed (all channels within codes 0.05-0.95)."""
    c = np.asarray(code)
    return float(np.mean(np.all((c > 0.05) & (c < 0.95), axis=-1)))


def locate_brackets(codes: Sequence[np.ndarray], circles: Sequence | None = None, **detect_kwargs) -> BracketRegistration:
    """Find the ball in each bracket (or take ``circles``, one ``(cx, cy, r)`` or None per
    photo) and the similarity onto the best-exposed one.

    Arguments:
        codes: P display-encoded (H_i, W_i, 3) arrays in [0, 1] (sizes may differ).
        circles: known outlines (None entries are detected).
        detect_kwargs: passed to :func:`detect_sphere` for the reference photo.

    Raises :class:`~envmap_jax.errors.SphereNotFoundError` when the ball cannot be found.
    """
    codes = [np.asarray(c, np.float32) for c in codes]
    p = len(codes)
    given = list(circles) if circles is not None else [None] * p
    if len(given) != p:
        raise ValueError(f"{len(given)} circles given for {p} photos")
    ref = int(np.argmax([exposure_quality(c) for c in codes]))
    found: list[SphereCircle | None] = [None if g is None else SphereCircle(*(float(v) for v in g)) for g in given]
    if found[ref] is None:
        found[ref] = detect_sphere(codes[ref], linear=False, **detect_kwargs).circle
    cr = found[ref]
    for i in range(p):
        if found[i] is None:
            # the same ball at about the same place: a hand crop shifts it by a few pixels; a
            # resized photo (more than 20 % smaller or larger) scales it
            s = math.sqrt(codes[i].shape[0] * codes[i].shape[1] / (codes[ref].shape[0] * codes[ref].shape[1]))
            s = 1.0 if abs(math.log(s)) < math.log(1.2) else s
            found[i] = detect_sphere(codes[i], linear=False, near=(cr.cx * s, cr.cy * s, cr.r * s)).circle
    scale = tuple(cr.r / c.r for c in found)
    shift = tuple(math.hypot(c.cx - cr.cx, c.cy - cr.cy) for c in found)
    same_size = [codes[i].shape == codes[ref].shape for i in range(p)]
    resampled = tuple(bool(i != ref and (not same_size[i] or shift[i] > 0.25 or abs(found[i].r - cr.r) > 0.25))
                      for i in range(p))
    return BracketRegistration(tuple(found), ref, scale, shift, resampled, (codes[ref].shape[1], codes[ref].shape[0]))


def resample_to_circle(image: np.ndarray, source: SphereCircle, target: SphereCircle, size: tuple[int, int],
                       order: int = 1, cval: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (H, W, C) resampled so that outline ``source`` lands on ``target``, into a
    ``size = (width, height)`` frame; returns (image, inside): ``inside`` (h, w) marks pixels
    read from within the source frame (others are ``cval``). ``order`` 1: bilinear, 0: nearest."""
    from scipy.ndimage import map_coordinates

    w, h = size
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    k = source.r / target.r
    sx = source.cx + k * (xx - target.cx)
    sy = source.cy + k * (yy - target.cy)
    img = np.asarray(image)
    inside = (sx >= 0.0) & (sx <= img.shape[1]) & (sy >= 0.0) & (sy <= img.shape[0])
    out = np.stack([map_coordinates(img[..., c].astype(np.float64), [sy - 0.5, sx - 0.5], order=order, mode="nearest")
                    for c in range(img.shape[-1])], -1)
    out = np.where(inside[..., None], out, cval)
    return out.astype(img.dtype if img.dtype != bool else np.float64), inside
