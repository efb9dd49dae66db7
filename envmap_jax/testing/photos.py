"""Synthetic photos of a probe ball for tests and benchmarks (no inverse crime).

:func:`analytic_probe_photo` renders the ball under the ANALYTIC procedural sky (no cube
map in between); :func:`mitsuba_probe_photo` renders it with Mitsuba 3, an independent
renderer (imported only when called: an optional dependency); :func:`ldr_photo` turns a
linear image into an 8-bit sRGB photo.
"""

from __future__ import annotations

import math
import os

import jax.numpy as jnp
import numpy as np

from ..inverse import Photo, ProbeView, SphereCircle, parse_ball, photo_from_array, sample_geometry
from ..inverse.model import sphere_outline
from ..inverse.photo import local_max_noise
from ..io import linear_to_srgb
from ..maps.convert import latlong_for_mitsuba
from ..maps.procedural import sky_radiance

def probe_camera_distance(fov_deg: float, fill: float) -> float:
    """Distance from a pinhole camera (vertical fov ``fov_deg``) to the centre of a unit
    ball whose outline radius is ``fill`` times half the image height (on-axis ball:
    the outline is a circle of angular radius ``asin(1 / d)``, so
    ``tan(asin(1 / d)) = fill tan(fov / 2)``)."""
    half = math.atan(fill * math.tan(math.radians(fov_deg) / 2.0))
    return 1.0 / math.sin(half)


def probe_circle(width: int, height: int, fov_deg: float, distance: float) -> tuple[float, float, float]:
    """The outline ``(cx, cy, r)`` in pixels of the unit ball at the origin seen from
    ``(0, 0, distance)`` looking at it (centre of the image, radius from the cone angle)."""
    r = math.tan(math.asin(1.0 / distance)) / math.tan(math.radians(fov_deg) / 2.0) * height / 2.0
    return width / 2.0, height / 2.0, r


def analytic_probe_photo(sky, size: int, fov_deg: float = 20.0, *, ball="chrome", rotation=None, fill: float = 0.85,
                         exposure: float = 1.0, noise: float = 0.003, seed: int = 0, background: float = 0.05,
                         supersample: int = 4):
    """An HDR photo of a smooth ball under the ANALYTIC procedural ``sky``
    (:func:`~envmap_jax.maps.procedural.sky_radiance` in float64 at ``supersample^2``
    sub-pixel mirror directions ``R d``, the ball's Fresnel; no cube map in between, so a
    fit of it commits no inverse crime), times ``exposure``, plus Gaussian noise of
    ``noise`` times the median ball pixel. Perspective camera (``fov_deg``), ball outline
    ``fill`` of the half height (:func:`probe_circle`); ``rotation`` the camera-to-map
    rotation. Returns the :class:`~.photo.Photo` and its :class:`~.model.ProbeView` (at
    identity rotation: what a fit is told)."""
    circle = SphereCircle(*probe_circle(size, size, fov_deg, probe_camera_distance(fov_deg, fill)))
    view = ProbeView(size, size, circle, fov_deg)
    k = int(supersample)
    o = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(o, o)
    jj, ii = np.meshgrid(np.arange(size), np.arange(size))
    geo = sample_geometry(ProbeView(size, size, circle, fov_deg, None, rotation),
                          jj[..., None] + ox.ravel(), ii[..., None] + oy.ravel())
    b = parse_ball(ball)
    rad = sky_radiance(sky, np.asarray(geo.dirs, np.float64)) * np.asarray(b.reflectance(geo.cos), np.float64)
    img = np.where(np.asarray(geo.hit)[..., None], rad, background).mean(axis=2) * exposure
    sigma = noise * float(np.median(img))
    img = img + sigma * np.random.default_rng(seed).standard_normal(img.shape)
    return photo_from_array(img.astype(np.float32), hdr=True, noise=sigma, source=f"analytic sky {seed}"), view


_LLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"


def mitsuba_variant() -> str:
    """Set and return a working Mitsuba 3 variant (``llvm_ad_rgb`` when Debian's libLLVM 19
    is present, as drjit aborts on the system's LLVM 15; else ``scalar_rgb``).
    Raises ImportError when Mitsuba is not installed."""
    if os.path.exists(_LLVM19):
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", _LLVM19)
    import mitsuba as mi

    for v in ("llvm_ad_rgb", "scalar_rgb"):
        try:
            mi.set_variant(v)
            mi.load_dict({"type": "diffuse"})  # forces the backend to initialise
            return v
        except Exception:  # noqa: BLE001  (backend missing: try the next one)
            continue
    raise ImportError("no usable Mitsuba 3 variant (llvm_ad_rgb or scalar_rgb)")


def mitsuba_envmap_image(image: np.ndarray) -> np.ndarray:
    """The (2H + 1, W) image Mitsuba's envmap needs to match our lookup (see
    :func:`envmap_jax.maps.convert.latlong_for_mitsuba`)."""
    return latlong_for_mitsuba(image)


def outline_circle(points) -> tuple[float, float, float]:
    """The least-squares circle ``(cx, cy, r)`` through (n, 2) outline points (Kasa: linear
    in ``(cx, cy, r^2 - cx^2 - cy^2)``): what a user measuring a circle on the photo gives."""
    p = np.asarray(points, np.float64)
    a = np.column_stack([2.0 * p[:, 0], 2.0 * p[:, 1], np.ones(len(p))])
    (cx, cy, c), *_ = np.linalg.lstsq(a, np.sum(p * p, axis=1), rcond=None)
    return float(cx), float(cy), float(math.sqrt(c + cx * cx + cy * cy))


def off_axis_centre(fov_deg: float, fill: float, offset_deg: float) -> np.ndarray:
    """Camera-frame centre of a unit ball whose outline has about the angular size of
    :func:`probe_camera_distance`'s (``fill``), its centre ``offset_deg`` off the optical
    axis (-Z) toward the image's upper right (+X, +Y equally)."""
    dist = probe_camera_distance(fov_deg, fill)
    t = math.radians(offset_deg)
    return dist * np.array([math.sin(t) / math.sqrt(2.0), math.sin(t) / math.sqrt(2.0), -math.cos(t)])


def mitsuba_probe_photo(env_image, ball: str = "chrome", size: int = 256, fov_deg: float = 20.0, fill: float = 0.85,
                        spp: int = 64, seed: int = 0, roughness: float = 0.0,
                        offset_deg: float = 0.0) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A ``size`` x ``size`` HDR photo (linear, float64) of a unit ball under the lat-long
    ``env_image`` (H, W, 3), rendered by Mitsuba 3's path tracer (perspective camera on
    +Z looking at the ball, vertical fov ``fov_deg``, box filter, ``spp`` samples), and
    the ball's outline ``(cx, cy, r)`` from the known geometry (``fill``: outline radius
    over half the image height). ``ball``: ``"chrome"`` (Mitsuba's ``conductor`` with
    ``material = "Cr"``) or ``"mirror"`` (``material = "none"``). The camera frame is
    the world frame, so the fitted map is directly comparable with ``env_image``.
    ``roughness`` > 0: a glossy ball, Mitsuba's ``roughconductor`` (same ``material``,
    ``distribution = "ggx"``, ``alpha = roughness**2``: our perceptual roughness);
    ``0`` renders the smooth ``conductor`` exactly as before.
    ``offset_deg`` > 0: the ball off the optical axis (:func:`off_axis_centre`; the camera
    at the origin looking along -Z, so the camera frame is still the world frame); its
    outline is then an ellipse, and the circle returned is the least-squares circle
    through it (:func:`outline_circle` of :func:`sphere_outline`).
    """
    variant = mitsuba_variant()
    import mitsuba as mi

    presets = {"chrome": "Cr", "mirror": "none", "silver": "Ag", "aluminium": "Al", "gold": "Au"}
    if ball not in presets:
        raise ValueError(f"unknown ball {ball!r}; use one of {sorted(presets)}")
    roughness = float(roughness)
    if not (0.0 <= roughness <= 1.0):
        raise ValueError(f"roughness must lie in [0, 1]; got {roughness}")
    bsdf = {"type": "conductor", "material": presets[ball]}
    if roughness > 0.0:
        bsdf = {"type": "roughconductor", "material": presets[ball], "distribution": "ggx",
                "alpha": roughness * roughness, "sample_visible": True}
    dist = probe_camera_distance(fov_deg, fill)
    mi.set_variant(variant)
    if offset_deg:
        centre = off_axis_centre(fov_deg, fill, offset_deg)
        eye, target = [0.0, 0.0, 0.0], [0.0, 0.0, -1.0]
    else:
        centre = np.zeros(3)
        eye, target = [0.0, 0.0, dist], [0.0, 0.0, 0.0]
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {
            "type": "perspective", "fov": float(fov_deg), "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=eye, target=target, up=[0.0, 1.0, 0.0]),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "multijitter", "sample_count": spp},
        },
        "ball": {"type": "sphere", "center": [float(v) for v in centre], "radius": 1.0,
                 "bsdf": bsdf},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_image(np.asarray(env_image, np.float32)))},
    })
    img = np.array(mi.render(scene, spp=spp, seed=seed), np.float64)
    if offset_deg:
        return img, outline_circle(sphere_outline(centre, fov_deg, size, size))
    return img, probe_circle(size, size, fov_deg, dist)


def ldr_photo(hdr, exposure: float | None = None, key: float = 0.18, bits: int = 8) -> tuple[np.ndarray, float]:
    """An 8-bit sRGB photo (code values in [0, 1]) of a linear image: ``exposure`` times
    the radiance (default: the median pixel mapped to ``key``), clipped at 1, sRGB
    encoded, quantised to ``bits``. Returns the codes and the exposure used."""
    hdr = np.asarray(hdr, np.float64)
    if exposure is None:
        lum = hdr.mean(axis=-1)
        exposure = key / float(np.median(lum[lum > 0]))
    code = np.asarray(linear_to_srgb(np.clip(hdr * exposure, 0.0, 1.0).astype(np.float32)), np.float64)
    q = 2.0**bits - 1.0
    return np.round(np.clip(code, 0.0, 1.0) * q) / q, float(exposure)


def local_scale_sigma(linear, sigma, relative: float, window: int) -> np.ndarray:
    """:func:`envmap_jax.inverse.photo.local_max_noise` (the noise model ``fit_probe`` uses)."""
    return local_max_noise(linear, sigma, relative, window)


def with_local_sigma(photo, relative: float, window: int):
    """``photo`` (a :class:`~envmap_jax.inverse.photo.Photo`) with :func:`local_scale_sigma` noise."""
    sig = local_scale_sigma(photo.linear, photo.sigma, relative, window)
    return Photo(photo.linear, jnp.asarray(sig), photo.clipped, photo.exposure_time, photo.hdr, photo.source, photo.fov_deg)


def encode_srgb(x):
    """The sRGB transfer function (float64 NumPy), for synthetic 8-bit photos."""
    x = np.maximum(np.asarray(x, np.float64), 0.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)
