"""The data of the map solve: the ball pixels' values, noise and censoring.

Noise model (:func:`probe_data`): ``sigma^2 = sigma_photo^2 + (model_error * M)^2`` with
``M`` the photo's local maximum over a window of a few texels: a cube of finite
resolution misplaces detail finer than a texel, and real balls are not ideal spheres, so
the model's error scales with the brightest detail nearby, not with the pixel itself.
Clipped pixels are censored: they give only a lower bound ``y_p <= (A x)_p``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..errors import PhotoError
from .photo import local_max_noise
from .samples import ProbeSamples, concat_samples

class ProbeData(eqx.Module):
    """Observations of the ball pixels: the rows of the least-squares problem.

    ``value``: (P, 3) linear radiance of each pixel (for censored entries: the clip level,
    a lower bound); ``sigma``: (P, 3) noise standard deviation; ``censored``: (P, 3) True
    where the pixel was clipped. ``samples`` holds the geometry (:class:`ProbeSamples`).
    """

    samples: ProbeSamples
    value: Float[Array, "P 3"]
    sigma: Float[Array, "P 3"]
    censored: Bool[Array, "P 3"]


def map_scale(value, censored, reflectance) -> Float[Array, ""]:
    """Typical radiance of the map: median of value / reflectance over uncensored pixels
    (the clip level when every pixel is censored; 1 when nothing is positive)."""
    ratio = value / jnp.maximum(reflectance, 1e-6)
    med = jnp.nanmedian(jnp.where(censored, jnp.nan, ratio))
    alt = jnp.nanmax(jnp.where(censored, ratio, jnp.nan))
    med = jnp.where(jnp.isfinite(med) & (med > 0), med, alt)
    return jnp.where(jnp.isfinite(med) & (med > 0), med, 1.0)


def probe_data(photo, samples: ProbeSamples, *, model_error: float = 0.0, window: int = 1) -> ProbeData:
    """The rows of the problem: the values, noise and censoring of ``samples``' pixels in ``photo``.

    ``sigma^2 = sigma_photo^2 + (model_error * M)^2`` with ``M`` the photo's local maximum
    over ``window`` x ``window`` pixels (:func:`~envmap_jax.inverse.photo.local_max_noise`):
    the model's error (finite map resolution, a ball that is not ideal) scales with the
    brightest detail nearby, not with the pixel itself. The noise is floored at ``1e-4``
    of the median unclipped value (a noise-free synthetic photo stays well posed).
    Raises :class:`PhotoError` when every ball pixel is clipped.
    """
    pix = np.asarray(samples.pixel)
    lin = np.asarray(photo.linear).reshape(-1, 3)[pix]
    cen = np.asarray(photo.clipped).reshape(-1, 3)[pix]
    if cen.all():
        raise PhotoError(f"every pixel on the ball in {photo.source} is clipped: there is nothing to fit")
    if model_error > 0:
        sig_img = local_max_noise(photo.linear, photo.sigma, model_error, window)
    else:
        sig_img = np.asarray(photo.sigma)
    sig = np.asarray(sig_img, np.float64).reshape(-1, 3)[pix]
    floor = 1e-4 * max(float(np.median(lin[~cen])) if (~cen).any() else 1.0, 1e-12)
    sig = np.maximum(sig, floor).astype(np.float32)
    return ProbeData(samples, jnp.asarray(lin), jnp.asarray(sig), jnp.asarray(cen))


def concat_data(parts: list[ProbeData]) -> ProbeData:
    """Join the rows of several photos (their samples carry the photo index) into one problem."""
    return ProbeData(concat_samples([p.samples for p in parts]),
                     *(jnp.concatenate([getattr(p, f) for p in parts]) for f in ("value", "sigma", "censored")))
