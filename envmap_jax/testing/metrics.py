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
them over the sphere's pixels (:func:`three_sphere_metrics`); :func:`evaluate_fit` does
the whole comparison of one fit.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from scipy.ndimage import binary_erosion

from ..inverse.uncertainty import observed_texels
from ..maps.convert import to_cube
from ..maps.cubemap import CubeMap, texel_solid_angles
from ..maps.latlong import LatLong
from ..render.camera import generate_rays
from ..render.geometry import intersect_sphere
from ..render.render import render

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
    materials = three_sphere_materials() if materials is None else materials
    return {name: np.asarray(render(env, "sphere", spec, camera, width, height, spp, background=False), np.float64)
            for name, spec in materials.items()}


def sphere_pixel_mask(camera, width: int, height: int, margin: int = 1) -> np.ndarray:
    """(H, W) pixels whose whole footprint lies on the unit sphere, eroded by ``margin``."""
    o, d = generate_rays(camera, width, height, 16)
    m = np.asarray(intersect_sphere(o, d).mask).all(-1)
    return binary_erosion(m, iterations=margin) if margin > 0 else m


def three_sphere_metrics(true_imgs: dict, est_imgs: dict, mask) -> dict[str, dict]:
    """Per material: si-RMSE and mean RGB angular error (degrees) over ``mask``."""
    return {name: {"si_rmse": si_rmse(est_imgs[name], ref, mask), "angular_deg": rgb_angular_error(est_imgs[name], ref, mask)}
            for name, ref in true_imgs.items()}


def evaluate_fit(fit, true_latlong, camera, width: int = 64, spp: int = 4, materials=None,
                 oracle: bool = True, std_threshold: float = 0.1) -> dict:
    """Compare a :class:`~envmap_jax.inverse.FitResult` with the true map (an (H, W, 3)
    lat-long array in the fit's frame).

    Map: the truth rasterised area-correctly onto the fit's cube (``to_cube``); over the
    observed texels (:func:`observed_texels`): PSNR after a log-space exposure scale,
    log-RMSE, the median relative radiance error (no exposure scale), and the ratio of total power (``sum L dOmega`` over the whole sphere).
    Spheres: :func:`three_sphere_renders` under the true lat-long map and the fitted cube
    (and, with ``oracle``, under the truth rasterised to the same cube: the error the
    face size alone costs), compared over the sphere's interior pixels.
    """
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
        # The radiance error over what the photo shows, at the face the fit chose.
        "radiance_median_rel": float(np.median((np.abs(est - truth) / np.maximum(truth, 1e-6))[np.broadcast_to(m3, est.shape)]))
        if obs.any() else float("nan"),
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
