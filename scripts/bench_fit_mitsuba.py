"""Benchmark: no inverse crime -- fit maps to chrome-ball photos rendered by Mitsuba 3.

For each Poly Haven map (area-averaged to a small lat-long first):
  1. Mitsuba 3 renders a square photo of a unit ball (path tracer, perspective camera on
     +Z, vertical fov 20 deg, the ball's outline 85 % of the half-height; box filter):
       chrome-hdr   conductor "Cr" (= our "chrome"), linear HDR, the known outline given;
       mirror-hdr   perfect mirror, linear HDR, the known outline given (not run by
                    default: with the Fresnel known it matched chrome-hdr to 3 digits
                    on every metric in the session-2 run; --kinds adds it);
       chrome-ldr   the chrome photo exposed (median ball pixel -> 0.18), clipped at 1,
                    8-bit sRGB; the ball found automatically (detect_sphere), clipped
                    pixels censored (lower bounds);
       chrome-offaxis, chrome-offaxis-auto
                    the chrome ball 15 deg off the optical axis (camera at the origin
                    looking down -Z, vertical fov 50 deg, outline about 0.45 of the
                    half-height): its outline is an ellipse. Given: the least-squares
                    circle through the exact outline (what a user measures); auto: detected.
  2. envmap_jax.fit_probe with its defaults (face size by GCV coarse to fine; the prior
     weight by the discrepancy principle; l2 loss for one view; the area texel model where
     the photo holds a bright source). Mitsuba's photos are noise free, so the noise is
     the model error, 2 % of the local maximum over ~3 texels
     (envmap_jax.inverse.photo.local_max_noise); --model-error auto estimates it instead
     (envmap_jax.inverse.noise_level).
  3. The recovered map against the truth over the texels the posterior std calls
     observed (PSNR after a log-space exposure scale, log-RMSE, power ratio), and the
     three-sphere protocol: diffuse (albedo 0.8), GGX perceptual roughness 0.3
     (alpha 0.09), GGX alpha 0.3, and mirror spheres rendered by envmap_jax.render under
     the true and the recovered map, from the photo's own viewpoint (the ball's blind
     spot, -Z, lies behind the spheres there; only their pixels are compared, no
     background): si-RMSE (relative, after the best scale) and mean RGB angular error.
     "oracle" rows: the truth rasterised to the same cube face, i.e. what the face size
     alone costs.
  4. --cli: each photo written as a user has it (float EXR, or 8-bit PNG for LDR) and
     fitted by whole ``envmap-jax fit`` calls in fresh processes, the first with an empty
     compile cache, the second with the cache the first left: the time a user waits.
Targets: diffuse angular error < 1 deg, si-RMSE < 0.05, radiance median error <= 5 %,
each whole fit call <= 15 s.
Writes DIR/bench_fit_mitsuba.json and DIR/bench_fit_mitsuba.png.

    python scripts/bench_fit_mitsuba.py [--quick] [--cli] [--out notebooks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# The face by fit_probe's own choice (size="auto"); True: the old fixed rule of 8 ball
# pixels per texel (choose_cube_size), for comparison (--fixed-face).
FIXED_FACE = False
DATA = ROOT.parent / "shared" / "data" / "envmaps" / "polyhaven_1k"
MAPS = ("rooitou_park", "st_fagans_interior", "potsdamer_platz")
FOV, FILL = 20.0, 0.85


def load_truth(name: str, height: int) -> np.ndarray:
    """The Poly Haven map ``name`` area-averaged to ``height`` x ``2 height`` (to_latlong)."""
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_latlong

    return np.asarray(to_latlong(read_envmap(DATA / f"{name}_1k.hdr"), height).image, np.float64)


OFF_AXIS = {"fov": 50.0, "fill": 0.45, "offset_deg": 15.0}


def _write_photo(path: str, pixels: np.ndarray, ldr: bool):
    """The photo as a user has it: 8-bit PNG codes for an LDR photo, float EXR for HDR."""
    import OpenImageIO as oiio

    if ldr:
        spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, oiio.UINT8)
        data = np.round(np.clip(pixels, 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, oiio.FLOAT)
        data = np.ascontiguousarray(pixels, np.float32)
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec) or not out.write_image(data) or not out.close():
        raise OSError(f"could not write {path}: {oiio.geterror()}")


def time_cli(pixels: np.ndarray, ldr: bool, sphere, fov: float, ball: str, rel) -> dict:
    """Whole ``envmap-jax fit`` calls on the photo, each in a fresh process (interpreter,
    imports, compilation and writing included): the first with an empty compile cache,
    the second with the cache the first left."""
    import subprocess
    import tempfile

    work = tempfile.mkdtemp(prefix="bench_fit_mitsuba_cli_")
    photo = os.path.join(work, "ball.png" if ldr else "ball.exr")
    _write_photo(photo, pixels, ldr)
    env = dict(os.environ, XDG_CACHE_HOME=os.path.join(work, "cache"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    args = [sys.executable, "-m", "envmap_jax.cli", "fit", photo, "--fov", f"{fov:g}", "--ball", ball,
            "--model-error", str(rel)]
    if sphere != "auto":
        args += ["--sphere", ",".join(f"{v:.4f}" for v in sphere)]
    out = {}
    try:
        for label in ("first_s", "cached_s"):
            outp = os.path.join(work, f"{label}.exr")
            rep = os.path.join(work, f"{label}.json")
            t0 = time.perf_counter()
            r = subprocess.run(args + ["--out", outp, "--report", rep], env=env, capture_output=True, text=True)
            out[label] = time.perf_counter() - t0
            if r.returncode != 0:
                out["error"] = f"exit {r.returncode}: {r.stderr.strip()[-300:]}"
                break
            with open(rep) as fh:
                report = json.load(fh)
            out[label.replace("_s", "_face")] = report["face"]["size"]
            out[label.replace("_s", "_stages_s")] = report["time_s"]  # the fit's own stages (no imports)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def run_case(truth, kind: str, photo_size: int, render_size: int, spp: int, loss: str, rel="auto",
             cli: bool = False):
    """Render, fit and evaluate one photo; returns (row dict, images for the figure).
    ``cli``: also time whole ``envmap-jax fit`` calls on it (:func:`time_cli`)."""

    from envmap_jax.errors import SphereNotFoundError
    from envmap_jax.inverse import choose_cube_size, fit_probe, photo_from_array
    from envmap_jax import testing as E
    from envmap_jax.render.camera import look_at

    ball = "mirror" if kind.startswith("mirror") else "chrome"
    off = "offaxis" in kind
    fov = OFF_AXIS["fov"] if off else FOV
    t0 = time.perf_counter()
    if off:
        hdr, circle = E.mitsuba_probe_photo(truth, ball, photo_size, fov, OFF_AXIS["fill"], spp,
                                            offset_deg=OFF_AXIS["offset_deg"])
    else:
        hdr, circle = E.mitsuba_probe_photo(truth, ball, photo_size, FOV, FILL, spp)
    t_render = time.perf_counter() - t0
    face = choose_cube_size(int(math.pi * circle[2] ** 2))
    row = {"kind": kind, "photo_size": photo_size, "true_circle": list(circle), "mitsuba_render_s": t_render}
    if kind.endswith("ldr"):
        # Expose for the ball (median ball pixel -> 0.18): the sun and bright sky clip.
        yy, xx = np.mgrid[:photo_size, :photo_size] + 0.5
        on_ball = np.hypot(xx - circle[0], yy - circle[1]) < circle[2]
        code, exposure = E.ldr_photo(hdr, exposure=0.18 / float(np.median(hdr[on_ball].mean(-1))))
        photo = photo_from_array(code.astype(np.float32), hdr=False, source=f"{kind}.png")
        row["ldr_exposure"] = exposure
        row["clipped_fraction_ball"] = None
        sphere = "auto"
        shown = code
    else:
        photo = photo_from_array(hdr.astype(np.float32), hdr=True, source=f"{kind}.exr")
        sphere = "auto" if kind.endswith("auto") else circle
        shown = None
    t1 = time.perf_counter()
    try:
        fit = fit_probe(photo, size=face if FIXED_FACE else "auto", sphere=sphere, fov=fov, ball=ball, model_error=rel,
                        loss=loss)
    except SphereNotFoundError as exc:
        row["error"] = f"SphereNotFoundError: {exc}"
        return row, None
    row["fit_s"] = time.perf_counter() - t1
    rep = fit.report
    row.update({
        "face_size": rep["model"]["face_size"], "prior_weight": rep["prior_weight"]["value"],
        "prior_weight_rule": rep["prior_weight"]["rule"], "loss": rep["model"]["loss"],
        "interpolation": rep["model"].get("interpolation"), "interpolation_rule": rep["model"].get("interpolation_rule"),
        "chi2_per_datum": rep["residual"]["chi2_per_datum"], "iterations": rep["solve"]["iterations"],
        "clipped_fraction_ball": rep["model"]["clipped_fraction"], "sphere": rep["sphere"],
        "fit_time_breakdown_s": rep["time_s"],
    })
    if cli:
        row["cli"] = time_cli(shown if shown is not None else hdr, shown is not None, sphere, fov, ball, rel)
    row["model_error"] = rep.noise.get("model_error")
    row["model_error_rule"] = rep.noise.get("model_error_rule")
    if sphere == "auto":
        c = rep["sphere"]
        row["detection_error_px"] = {"centre": float(math.hypot(c["cx"] - circle[0], c["cy"] - circle[1])),
                                     "radius": float(c["r"] - circle[2])}
    # The spheres are rendered from an on-axis viewpoint: every map here is in the world frame.
    d = E.probe_camera_distance(FOV, FILL)
    camera = look_at((0.0, 0.0, d), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), FOV)
    t2 = time.perf_counter()
    metrics, images, extra = E.evaluate_fit(fit, truth, camera, render_size, 4)
    row["evaluate_s"] = time.perf_counter() - t2
    row.update(metrics)
    images = {"photo": hdr if shown is None else shown, "photo_is_code": shown is not None, "fit": fit,
              "spheres": images, **extra}
    return row, images


def _tonemap(x, ref_scale):
    return np.clip(np.asarray(x, np.float64) / ref_scale, 0.0, 1.0) ** (1 / 2.2)


def figure(path, results):
    import matplotlib

    matplotlib.use("Agg")
    import jax.numpy as jnp
    import matplotlib.pyplot as plt

    from envmap_jax.maps.convert import to_latlong
    from envmap_jax.maps.cubemap import CubeMap

    rows = [(name, r, im) for name, r, im in results if im is not None]
    cols = ["photo", "true map", "recovered map", "posterior std", "diffuse true", "diffuse fit",
            "GGX r0.3 true", "GGX r0.3 fit", "mirror true", "mirror fit"]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.0 * len(cols), 1.9 * len(rows) + 0.4), squeeze=False)
    for (name, row, im), ax in zip(rows, axes):
        fit = im["fit"]
        truth_ll = im["truth_latlong"]
        scale = float(np.percentile(truth_ll, 99))
        ll_fit = np.asarray(to_latlong(fit.map, truth_ll.shape[0] // 2).image)
        ll_std = np.asarray(to_latlong(CubeMap(jnp.asarray(fit.uncertainty.faces)), truth_ll.shape[0] // 2).image)
        photo = im["photo"] if im["photo_is_code"] else _tonemap(im["photo"], scale)
        panels = [photo, _tonemap(truth_ll, scale), _tonemap(ll_fit * row["exposure_scale"], scale),
                  np.log10(ll_std.mean(-1) + 1e-6)]
        sph = im["spheres"]
        for key in ("diffuse", "ggx_r0.3", "mirror"):
            t, f = sph["true"][key], sph["fit"][key]
            s = float(np.percentile(t, 99.5)) or 1.0
            a = float(np.sum(t * f) / max(np.sum(f * f), 1e-30))
            panels += [_tonemap(t, s), _tonemap(a * f, s)]
        for k, (a, p) in enumerate(zip(ax, panels)):
            a.imshow(p, cmap="magma" if k == 3 else None)
            a.set_xticks([])
            a.set_yticks([])
        ax[0].set_ylabel(f"{name}\n{row['kind']}", fontsize=7)
    for a, c in zip(axes[0], cols):
        a.set_title(c, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256^2 photos of 256x128 maps (else 512^2 of 512x256)")
    ap.add_argument("--out", default=str(ROOT / "notebooks" / "results"))
    ap.add_argument("--maps", default=",".join(MAPS))
    ap.add_argument("--kinds", default="chrome-hdr,chrome-ldr,chrome-offaxis,chrome-offaxis-auto",
                    help="of chrome-hdr, mirror-hdr, chrome-ldr, chrome-offaxis, chrome-offaxis-auto")
    ap.add_argument("--model-error", default=None,
                    help="fit_probe's model_error: auto (estimated) or a number (default: fit_probe's, 0.02)")
    ap.add_argument("--cli", action="store_true",
                    help="also time whole `envmap-jax fit` calls on each photo (fresh processes, empty then warm cache)")
    ap.add_argument("--fixed-face", action="store_true", help="face by the old rule (8 ball pixels per texel)")
    ap.add_argument("--loss", default="auto", help="fit_probe loss (auto = l2 for one view; huber treats a sun as an outlier)")
    args = ap.parse_args(argv)
    global FIXED_FACE
    FIXED_FACE = bool(args.fixed_face)
    from envmap_jax import testing as E
    from envmap_jax.inverse.config import DEFAULTS

    try:
        variant = E.mitsuba_variant()
    except ImportError as exc:
        print(f"mitsuba is not available: {exc}", file=sys.stderr)
        return 2
    if not DATA.exists():
        print(f"real test data not available: {DATA}", file=sys.stderr)
        return 2
    photo_size, map_height, render_size, spp = (256, 128, 64, 64) if args.quick else (512, 256, 128, 64)
    os.makedirs(args.out, exist_ok=True)
    results, table = [], []
    for name in args.maps.split(","):
        truth = load_truth(name, map_height)
        for kind in args.kinds.split(","):
            me = (DEFAULTS.model_error if args.model_error is None else
                  args.model_error if args.model_error == "auto" else float(args.model_error))
            row, im = run_case(truth, kind, photo_size, render_size, spp, args.loss, me, cli=args.cli)
            row["map"] = name
            row["map_size"] = [map_height, 2 * map_height]
            if im is not None:
                im["truth_latlong"] = truth
            results.append((name, row, im))
            table.append(row)
            _print_row(row)
    summary = {"variant": variant, "fov_deg": FOV, "fill": FILL, "off_axis": OFF_AXIS, "quick": args.quick,
               "loss": args.loss, "model_error": DEFAULTS.model_error if args.model_error is None else args.model_error,
               "targets": {"diffuse_angular_deg": 1.0, "si_rmse": 0.05, "radiance_median_rel": 0.05, "fit_s": 15.0},
               "rows": table}
    with open(os.path.join(args.out, "bench_fit_mitsuba.json"), "w") as fh:
        json.dump(summary, fh, indent=1, default=float)
    figure(os.path.join(args.out, "bench_fit_mitsuba.png"), results)
    print(f"wrote {os.path.join(args.out, 'bench_fit_mitsuba.json')} and bench_fit_mitsuba.png")
    return 0


def _print_row(row):
    if "error" in row:
        print(f"{row['map']:20s} {row['kind']:19s} FAILED: {row['error']}")
        return
    sp, orc = row["spheres"], row.get("spheres_oracle", {})
    mats = list(sp)
    head = f"{'map':20s} {'kind':19s} {'face':>4s} {'lam':>8s} {'k':>7s} {'fit s':>6s} {'obs':>5s} {'med rel':>7s} {'PSNR':>6s} {'logRMSE':>7s} {'power':>6s} " + \
        " ".join(f"{'si:' + m[:9]:>12s}" for m in mats) + f" {'diff ang':>8s}"
    print(head)
    power = float(np.mean(row["power_ratio"]))
    line = (f"{row['map']:20s} {row['kind']:19s} {row['face_size']:4d} {row['prior_weight']:8.1e} {row['model_error']:7.4f} "
            f"{row['fit_s']:6.1f} {row['observed_fraction']:5.2f} {row['radiance_median_rel']:7.4f} {row['psnr_db']:6.1f} "
            f"{row['log_rmse']:7.3f} {power:6.3f} "
            + " ".join(f"{sp[m]['si_rmse']:12.4f}" for m in mats) + f" {sp['diffuse']['angular_deg']:8.3f}")
    print(line)
    if orc:
        print(f"{'  (oracle: truth on the same cube)':70s}" + " ".join(f"{orc[m]['si_rmse']:12.4f}" for m in mats)
              + f" {orc['diffuse']['angular_deg']:8.3f}")
    if "cli" in row:
        c = row["cli"]
        print(f"  whole fit call: first {c.get('first_s', float('nan')):.1f} s, cached {c.get('cached_s', float('nan')):.1f} s"
              + (f" ({c['error']})" if "error" in c else ""))
    if "detection_error_px" in row:
        print(f"  detected sphere: centre off by {row['detection_error_px']['centre']:.2f} px, radius by "
              f"{row['detection_error_px']['radius']:+.2f} px; clipped fraction {row['clipped_fraction_ball']:.3f}")


if __name__ == "__main__":
    sys.exit(main())
