"""``envmap-jax demo``: the whole pipeline on the built-in procedural scene.

1. the procedural sky (a 1e5 sun, three lamps) written as lat-long EXR, OpenEXR cube and
   a horizontal-cross HDR, each read back and checked;
2. diffuse irradiance by the exact, SH (order 2) and auto methods, timed, with their
   errors against the exact convolution; the auto model's choice;
3. mirror, chrome, GGX and diffuse spheres rendered under the map (EXR + PNG);
4. the inverse problem: a noisy, clipped 8-bit photo of a chrome ball is rendered, an
   HDR map is fitted back from it, and the recovery errors are printed.

Everything goes into ``out`` (default ``demo_out/``) with a ``summary.json``.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import io
from .inverse import ProbeView, SphereCircle, fit_probe, parse_ball, photo_from_array, sample_geometry
from .lighting import eval_irradiance_model, irradiance, irradiance_auto
from .maps import CubeMap, procedural_sky, to_cube
from .maps.cubemap import texel_directions
from .maps.procedural import default_sky, sky_radiance
from .render import render
from .testing import encode_srgb


def _rel_errors(est, ref) -> tuple[float, float]:
    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    floor = 1e-2 * float(np.mean(ref))
    rel = np.abs(est - ref) / np.maximum(ref, floor)
    return float(rel.mean()), float(rel.max())


def _timed(f, *args, **kw):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args, **kw))
    return out, time.perf_counter() - t0


def demo_fit(size: int = 256, face: int = 16, noise: float = 0.01, seed: int = 0, fov: float = 20.0,
             out: str | None = None) -> dict:
    """The whole pipeline on the built-in procedural scene (no inverse crime).

    A ``size`` x ``size`` 8-bit sRGB photo of a chrome ball (perspective, ``fov``) is
    rendered from the *analytic* scene (:func:`~envmap_jax.maps.procedural.sky_radiance`,
    4 x 4 samples per pixel, Mitsuba's Cr Fresnel), with Gaussian noise of ``noise``
    (code units) and clipping at 1 (the sun and lamps saturate). It is then detected, fitted
    (face ``face``) and compared with the area-correct rasterisation of the same scene over
    the texels the photo sees. Returns a dict of errors and the fit report. With ``out``
    (a folder), also writes the photo (``fit_photo.png``), the fitted map, the true map,
    the uncertainty map (cube EXRs) and the residual image there.
    """
    t0 = time.perf_counter()
    sky = default_sky()
    ball = parse_ball("chrome")
    r_img = 0.42 * size
    view = ProbeView(size, size, SphereCircle(size / 2, size / 2, r_img), fov)
    k = 4
    offs = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(offs, offs)
    jj, ii = np.meshgrid(np.arange(size), np.arange(size))
    xs = jj[..., None] + ox.ravel()
    ys = ii[..., None] + oy.ravel()
    geo = sample_geometry(view, xs, ys)
    dirs = np.asarray(geo.dirs, np.float64)
    rad = sky_radiance(sky, dirs) * np.asarray(ball.reflectance(geo.cos), np.float64)
    # Background: a dim grey wall so the outline has contrast.
    rad = np.where(np.asarray(geo.hit)[..., None], rad, 0.05)
    img = rad.mean(axis=2)
    exposure = 0.25 / float(np.median(img[img > 0.06]))
    rng = np.random.default_rng(seed)
    enc = np.asarray(encode_srgb(img * exposure))
    code = np.clip(np.round((enc + noise * rng.standard_normal(enc.shape)) * 255.0) / 255.0, 0.0, 1.0)
    photo = photo_from_array(code, hdr=False, source="demo")
    res = fit_probe(photo, size=face, fov=fov, ball=ball, model_error=0.02)
    truth = np.asarray(procedural_sky(face, sky=sky).faces, np.float64) * exposure
    est = np.asarray(res.map.faces, np.float64)
    std = np.asarray(res.uncertainty.faces, np.float64)
    # Texels the photo determines: posterior std well below the map's scale.
    seen = std < 0.1 * np.median(truth)
    bright = truth > 0.9  # saturated in the photo: only a lower bound is known
    ok = seen & ~bright
    rel = np.abs(est - truth)[ok] / truth[ok]
    log_rmse = float(np.sqrt(np.mean(np.square(np.log(est[ok] + 1e-6) - np.log(truth[ok] + 1e-6)))))
    unseen_ratio = float(np.median(std[~seen]) / np.median(std[seen])) if (~seen).any() and seen.any() else None
    if out is not None:
        io.write_image(os.path.join(out, "fit_photo.png"), io.srgb_to_linear(code))
        io.write_envmap(os.path.join(out, "fit_map.exr"), res.map, layout="cube")
        io.write_envmap(os.path.join(out, "fit_truth.exr"), CubeMap(jnp.asarray(truth, jnp.float32)), layout="cube")
        io.write_envmap(os.path.join(out, "fit_uncertainty.exr"), res.uncertainty, layout="cube")
        io.write_image(os.path.join(out, "fit_residual.exr"), np.nan_to_num(np.asarray(res.residual), nan=0.0))
    return {
        "photo": [size, size], "face_size": face, "seen_fraction": float(seen.mean()),
        "median_relative_error": float(np.median(rel)), "p90_relative_error": float(np.percentile(rel, 90)),
        "log_rmse": log_rmse, "saturated_texels_lower_bound_ok": float(np.mean(est[bright & seen] >= 0.5)) if (bright & seen).any() else None,
        "unseen_std_over_seen_std": unseen_ratio, "prior_weight": res.report["prior_weight"]["value"],
        "prior_weight_rule": res.report["prior_weight"]["rule"],
        "iterations": res.report["solve"]["iterations"], "time_s": time.perf_counter() - t0,
        "detected_sphere": res.report["sphere"],
    }


def run_demo(out: str = "demo_out") -> dict:
    os.makedirs(out, exist_ok=True)
    summary: dict = {}
    t_all = time.perf_counter()

    print("1. procedural sky: a sun of radiance 1e5 (0.53 deg across) and three coloured lamps")
    sky_ll = procedural_sky(128, "latlong")
    sky = to_cube(sky_ll, 64)
    layouts = {"sky_latlong.exr": ("latlong", sky_ll), "sky_cube.exr": ("cube", sky), "sky_cross.hdr": ("cross-h", sky)}
    for name, (layout, env) in layouts.items():
        path = os.path.join(out, name)
        io.write_envmap(path, env, layout=layout)
        back = io.read_envmap(path)
        info = io.envmap_info(path)
        print(f"   wrote {name:16s} layout {info['layout']:8s} max {max(info['max']):.4g}  read back as {type(back).__name__}")
    summary["sky"] = {"files": list(layouts)}

    print("2. diffuse irradiance E(n) = int L(w) max(0, n.w) dw at 6x16^2 normals")
    normals = texel_directions(16).reshape(-1, 3)
    ref, t_exact = _timed(irradiance, sky, normals, method="exact")
    sh2, t_sh = _timed(irradiance, sky, normals, method="sh", order=2)
    t0 = time.perf_counter()
    model = irradiance_auto(sky)  # chooses lights and SH order for the map, then fits
    auto_vals = jax.block_until_ready(eval_irradiance_model(model, normals))
    t_auto = time.perf_counter() - t0
    rows = {"exact": (ref, t_exact), "sh order 2": (sh2, t_sh), "auto": (auto_vals, t_auto)}
    summary["irradiance"] = {}
    print(f"   {'method':12s} {'time s':>8s} {'mean err':>9s} {'max err':>9s}")
    for name, (vals, secs) in rows.items():
        mean, mx = _rel_errors(vals, ref)
        summary["irradiance"][name] = {"seconds": secs, "mean_rel_err": mean, "max_rel_err": mx}
        print(f"   {name:12s} {secs:8.3f} {100 * mean:8.2f}% {100 * mx:8.2f}%")
    choice = model.describe()
    summary["irradiance"]["auto_choice"] = {k: v for k, v in choice.items() if k != "candidates"}
    print(f"   auto chose the {choice['family']} model: {choice['num_lights_total']} exact lights + SH order "
          f"{choice['order']} for the rest (estimated mean/max error {100 * choice['est_mean']:.2f}%/"
          f"{100 * choice['est_max']:.2f}%, {choice['status']}; {len(choice['candidates'])} candidates weighed)")
    print("   (times include compilation: each is a first call)")
    e_map = CubeMap(eval_irradiance_model(model, texel_directions(32)))
    io.write_envmap(os.path.join(out, "irradiance.exr"), e_map, layout="cube")

    print("3. spheres under the map (256x256, 4 spp)")
    summary["render"] = {}
    for material in ("mirror", "chrome", "ggx:0.3", "diffuse:0.8"):
        img, secs = _timed(render, sky, "sphere", material, None, 256, 256, 4)
        stem = "sphere_" + material.replace(":", "_").replace(".", "p")
        io.write_image(os.path.join(out, stem + ".exr"), np.asarray(img))
        io.write_image(os.path.join(out, stem + ".png"), np.asarray(img), exposure=-1.0)
        summary["render"][material] = {"seconds": secs, "file": stem + ".png"}
        print(f"   {material:12s} {secs:6.2f} s  -> {stem}.png")

    print("4. fit an HDR map from a noisy, clipped 8-bit photo of a chrome ball")
    fit_summary = demo_fit(out=out)
    summary["fit"] = fit_summary
    sph = fit_summary["detected_sphere"]
    n = fit_summary["photo"][0]  # demo_fit renders the ball at the image centre, radius 0.42 n
    print(f"   detected the ball at ({sph['cx']:.2f}, {sph['cy']:.2f}), radius {sph['r']:.2f} px "
          f"(rendered at ({n / 2:.2f}, {n / 2:.2f}), radius {0.42 * n:.2f}), confidence {sph.get('confidence', float('nan')):.2f}")
    print(f"   fitted a 6x{fit_summary['face_size']}^2 map in {fit_summary['time_s']:.1f} s "
          f"({fit_summary['iterations']} iterations, prior weight {fit_summary['prior_weight']:.3g}: "
          f"{fit_summary['prior_weight_rule'].split(' (')[0]})")
    print(f"   over the {100 * fit_summary['seen_fraction']:.0f}% of texels the photo determines: median relative "
          f"error {100 * fit_summary['median_relative_error']:.1f}%, 90th percentile "
          f"{100 * fit_summary['p90_relative_error']:.1f}%")
    if fit_summary.get("saturated_texels_lower_bound_ok") is not None:
        print(f"   clipped (censored) texels at or above their bound: {100 * fit_summary['saturated_texels_lower_bound_ok']:.0f}%")
    if fit_summary.get("unseen_std_over_seen_std") is not None:
        print(f"   texels behind the ball are {fit_summary['unseen_std_over_seen_std']:.0f}x more uncertain than seen ones")
    summary["seconds"] = time.perf_counter() - t_all
    tmp = os.path.join(out, ".summary.json.tmp")
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=2, default=str)
    os.replace(tmp, os.path.join(out, "summary.json"))
    print(f"done in {summary['seconds']:.1f} s; everything is in {out}/ (summary.json)")
    return summary
