"""Evaluating a recovered map against the truth ("no inverse crime" validation).

Metrics (all exposure-invariant: a photo fixes the map only up to the ball's unknown
reflectance and the camera's exposure, so each comparison first fits one scale):

* :func:`exposure_scale`: the single scale ``a`` aligning an estimate to a reference,
  ``"log"`` (``a = exp(median(log ref - log est))`` over the mask, robust to a few wild
  texels) or ``"lsq"`` (``a = <est, ref> / <est, est>``, least squares on linear values).
* :func:`aligned_psnr`: ``10 log10(peak^2 / MSE(a est, ref))`` over the mask, ``peak``
  the reference's maximum over the mask (HDR: a sun makes this peak huge, so the PSNR of
  maps with a sun reads high; :func:`aligned_log_rmse` is the complementary measure).
* :func:`si_rmse`: scale-invariant RMSE of an image, ``min_a |a x - y| / |y|`` over the
  mask (2-norms; i.e. relative to the RMS of the reference: dimensionless, 0 is perfect).
* :func:`rgb_angular_error`: per pixel, the angle in degrees between the RGB vectors of
  estimate and reference (colour only; invariant to any per-pixel scale), mean over mask.

The three-sphere protocol of the lighting-estimation literature (LeGendre et al. 2019,
"DeepLight"; Weber et al. 2018): re-render a diffuse, a rough and a mirror sphere under the
true and the recovered map with the same camera (:func:`three_sphere_renders`) and compare
them over the sphere's pixels (:func:`three_sphere_metrics`).

:func:`mitsuba_probe_photo` renders the photo of a ball with Mitsuba 3 (an independent
renderer: the model that fits the photo is not the one that made it); Mitsuba is imported
only there.
"""

from __future__ import annotations

import math
import os

import numpy as np

# --------------------------------------------------------------------------------------
# Metrics


def exposure_scale(est, ref, mask=None, method: str = "log") -> float:
    """The scale ``a`` minimising the misfit of ``a * est`` to ``ref`` over ``mask`` (see module doc).

    ``est``, ``ref``: arrays of one shape (..., C); ``mask`` broadcastable to it (None: all).
    ``"log"`` uses only entries where both are positive.
    """
    est = np.asarray(est, np.float64)
    ref = np.asarray(ref, np.float64)
    m = np.ones(est.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), est.shape)
    if method == "log":
        ok = m & (est > 0) & (ref > 0)
        if not ok.any():
            return 1.0
        return float(np.exp(np.median(np.log(ref[ok]) - np.log(est[ok]))))
    if method == "lsq":
        den = float(np.sum(est[m] ** 2))
        return float(np.sum(est[m] * ref[m]) / den) if den > 0 else 1.0
    raise ValueError(f"unknown method {method!r}; use 'log' or 'lsq'")


def aligned_psnr(est, ref, mask=None, method: str = "log") -> float:
    """PSNR (dB) of ``a * est`` against ``ref`` over ``mask``, ``a`` from :func:`exposure_scale`,
    peak = the reference's maximum over the mask."""
    est = np.asarray(est, np.float64)
    ref = np.asarray(ref, np.float64)
    m = np.ones(est.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), est.shape)
    a = exposure_scale(est, ref, m, method)
    mse = float(np.mean((a * est[m] - ref[m]) ** 2))
    peak = float(ref[m].max())
    return float(10.0 * math.log10(peak * peak / max(mse, 1e-300)))


def aligned_log_rmse(est, ref, mask=None, floor: float = 1e-3) -> float:
    """RMS of ``log(a est + f) - log(ref + f)`` (natural log, ``f = floor * mean(ref)``)
    over ``mask``, ``a`` the log-space exposure scale: ~ the typical relative error."""
    est = np.asarray(est, np.float64)
    ref = np.asarray(ref, np.float64)
    m = np.ones(est.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), est.shape)
    a = exposure_scale(est, ref, m, "log")
    f = floor * float(np.mean(ref[m]))
    d = np.log(a * est[m] + f) - np.log(ref[m] + f)
    return float(np.sqrt(np.mean(d * d)))


def si_rmse(img, ref, mask=None) -> float:
    """Scale-invariant relative RMSE ``min_a |a img - ref| / |ref|`` over the pixels in
    ``mask`` ((H, W) or broadcastable; None: all)."""
    img = np.asarray(img, np.float64)
    ref = np.asarray(ref, np.float64)
    m = np.ones(img.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool)[..., None] if np.ndim(mask) == img.ndim - 1 else np.asarray(mask, bool), img.shape)
    x, y = img[m], ref[m]
    a = float(np.dot(x, y) / np.dot(x, x)) if np.dot(x, x) > 0 else 0.0
    return float(np.linalg.norm(a * x - y) / max(np.linalg.norm(y), 1e-300))


def rgb_angular_error(img, ref, mask=None) -> float:
    """Mean over ``mask`` ((H, W)) of the angle (degrees) between the RGB vectors of
    ``img`` and ``ref`` (pixels where either vector is zero are skipped)."""
    img = np.asarray(img, np.float64)
    ref = np.asarray(ref, np.float64)
    m = np.ones(img.shape[:-1], bool) if mask is None else np.asarray(mask, bool)
    ni = np.linalg.norm(img, axis=-1)
    nr = np.linalg.norm(ref, axis=-1)
    ok = m & (ni > 0) & (nr > 0)
    cos = np.sum(img * ref, axis=-1)[ok] / (ni[ok] * nr[ok])
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean())


def observed_texels(std, value, threshold: float = 0.1) -> np.ndarray:
    """Texels (6, S, S) the photo determines: posterior std (mean over channels) below
    ``threshold`` times the median texel value of ``value`` (the fitted or true map)."""
    s = np.asarray(std, np.float64).mean(axis=-1)
    return s < threshold * float(np.median(np.asarray(value, np.float64)))


# --------------------------------------------------------------------------------------
# Geometry of the probe photo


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
    from ..maps.procedural import sky_radiance
    from .model import ProbeView, SphereCircle, parse_ball, sample_geometry
    from .photo import photo_from_array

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


# --------------------------------------------------------------------------------------
# Three-sphere protocol


def three_sphere_materials(rough: float = 0.3) -> dict[str, str]:
    """Material strings of the protocol: diffuse (albedo 0.8), GGX of perceptual roughness
    ``rough`` (alpha = rough^2), GGX of alpha = ``rough`` (the other reading of "GGX 0.3"),
    and a perfect mirror."""
    return {
        "diffuse": "diffuse:0.8",
        f"ggx_r{rough:g}": f"ggx:{rough:g}",
        f"ggx_alpha{rough:g}": f"ggx:{math.sqrt(rough):.6g}",
        "mirror": "mirror",
    }


def three_sphere_renders(env, camera, width: int, height: int, spp: int = 4, materials=None) -> dict[str, np.ndarray]:
    """Renders (H, W, 3) of the unit sphere under ``env`` for each protocol material, no
    background (the sky behind the sphere is the ball's blind spot; it is not compared)."""
    from ..render.render import render

    materials = three_sphere_materials() if materials is None else materials
    return {name: np.asarray(render(env, "sphere", spec, camera, width, height, spp, background=False), np.float64)
            for name, spec in materials.items()}


def sphere_pixel_mask(camera, width: int, height: int, margin: int = 1) -> np.ndarray:
    """(H, W) pixels whose whole footprint lies on the unit sphere, eroded by ``margin``."""
    from scipy.ndimage import binary_erosion

    from ..render import camera as _cam
    from ..render import geometry as _geo

    o, d = _cam.generate_rays(camera, width, height, 16)
    m = np.asarray(_geo.intersect_sphere(o, d).mask).all(-1)
    return binary_erosion(m, iterations=margin) if margin > 0 else m


def three_sphere_metrics(true_imgs: dict, est_imgs: dict, mask) -> dict[str, dict]:
    """Per material: si-RMSE and mean RGB angular error (degrees) over ``mask``."""
    return {name: {"si_rmse": si_rmse(est_imgs[name], ref, mask), "angular_deg": rgb_angular_error(est_imgs[name], ref, mask)}
            for name, ref in true_imgs.items()}


# --------------------------------------------------------------------------------------
# Photos rendered by Mitsuba 3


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
    from ..maps.convert import latlong_for_mitsuba

    return latlong_for_mitsuba(image)


def mitsuba_probe_photo(env_image, ball: str = "chrome", size: int = 256, fov_deg: float = 20.0, fill: float = 0.85,
                        spp: int = 64, seed: int = 0, roughness: float = 0.0) -> tuple[np.ndarray, tuple[float, float, float]]:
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
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {
            "type": "perspective", "fov": float(fov_deg), "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, dist], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "multijitter", "sample_count": spp},
        },
        "ball": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0,
                 "bsdf": bsdf},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_image(np.asarray(env_image, np.float32)))},
    })
    img = np.array(mi.render(scene, spp=spp, seed=seed), np.float64)
    return img, probe_circle(size, size, fov_deg, dist)


def ldr_photo(hdr, exposure: float | None = None, key: float = 0.18, bits: int = 8) -> tuple[np.ndarray, float]:
    """An 8-bit sRGB photo (code values in [0, 1]) of a linear image: ``exposure`` times
    the radiance (default: the median pixel mapped to ``key``), clipped at 1, sRGB
    encoded, quantised to ``bits``. Returns the codes and the exposure used."""
    from ..io import linear_to_srgb

    hdr = np.asarray(hdr, np.float64)
    if exposure is None:
        lum = hdr.mean(axis=-1)
        exposure = key / float(np.median(lum[lum > 0]))
    code = np.asarray(linear_to_srgb(np.clip(hdr * exposure, 0.0, 1.0).astype(np.float32)), np.float64)
    q = 2.0**bits - 1.0
    return np.round(np.clip(code, 0.0, 1.0) * q) / q, float(exposure)


# --------------------------------------------------------------------------------------
# Noise model for rendered (noise-free) photos, and the whole evaluation of one fit


def texel_window(radius_px: float, face: int, texels: float = 3.0) -> int:
    """:func:`envmap_jax.inverse.fit.texel_window`."""
    from .fit import texel_window as _tw

    return _tw(radius_px, face, texels)


def local_scale_sigma(linear, sigma, relative: float, window: int) -> np.ndarray:
    """:func:`envmap_jax.inverse.photo.local_max_noise` (the noise model ``fit_probe`` uses)."""
    from .photo import local_max_noise

    return local_max_noise(linear, sigma, relative, window)


def with_local_sigma(photo, relative: float, window: int):
    """``photo`` (a :class:`~envmap_jax.inverse.photo.Photo`) with :func:`local_scale_sigma` noise."""
    import jax.numpy as jnp

    from .photo import Photo

    sig = local_scale_sigma(photo.linear, photo.sigma, relative, window)
    return Photo(photo.linear, jnp.asarray(sig), photo.clipped, photo.exposure_time, photo.hdr, photo.source, photo.fov_deg)


def evaluate_fit(fit, true_latlong, camera, width: int = 64, spp: int = 4, materials=None,
                 oracle: bool = True, std_threshold: float = 0.1) -> dict:
    """Compare a :class:`~envmap_jax.inverse.fit.FitResult` with the true map (an (H, W, 3)
    lat-long array in the fit's frame).

    Map: the truth rasterised area-correctly onto the fit's cube (``to_cube``); over the
    observed texels (:func:`observed_texels`): PSNR after a log-space exposure scale,
    log-RMSE, and the ratio of total power (``sum L dOmega`` over the whole sphere).
    Spheres: :func:`three_sphere_renders` under the true lat-long map and the fitted cube
    (and, with ``oracle``, under the truth rasterised to the same cube: the error the
    face size alone costs), compared over the sphere's interior pixels.
    """
    import jax.numpy as jnp

    from ..maps.convert import to_cube
    from ..maps.cubemap import CubeMap, texel_solid_angles
    from ..maps.latlong import LatLong

    est = np.asarray(fit.map.faces, np.float64)
    size = est.shape[1]
    true_env = LatLong(jnp.asarray(true_latlong, jnp.float32))
    truth = np.asarray(to_cube(true_env, size).faces, np.float64)
    std = np.asarray(fit.uncertainty.faces, np.float64)
    obs = observed_texels(std, est, std_threshold)
    m3 = obs[..., None]
    sa = np.asarray(texel_solid_angles(size), np.float64)[..., None]
    out = {
        "face_size": size,
        "observed_fraction": float(obs.mean()),
        "exposure_scale": exposure_scale(est, truth, m3),
        "psnr_db": aligned_psnr(est, truth, m3),
        "log_rmse": aligned_log_rmse(est, truth, m3),
        "power_ratio": [float(v) for v in (est * sa).sum((0, 1, 2)) / (truth * sa).sum((0, 1, 2))],
    }
    mask = sphere_pixel_mask(camera, width, width)
    ref = three_sphere_renders(true_env, camera, width, width, spp, materials)
    got = three_sphere_renders(fit.map, camera, width, width, spp, materials)
    out["spheres"] = three_sphere_metrics(ref, got, mask)
    images = {"true": ref, "fit": got}
    if oracle:
        orc = three_sphere_renders(CubeMap(jnp.asarray(truth, jnp.float32)), camera, width, width, spp, materials)
        out["spheres_oracle"] = three_sphere_metrics(ref, orc, mask)
    return out, images, {"truth_cube": truth, "observed": obs}
