"""Benchmark: what a SECOND photo of the chrome ball buys (no inverse crime, Mitsuba 3).

For each Poly Haven map (area-averaged to a ``size / 2`` x ``size`` lat-long first):
  1. Mitsuba 3 renders two square HDR photos of a unit ``conductor`` "Cr" ball (path
     tracer, perspective camera on +Z, vertical fov 20 deg, outline 85 % of the
     half-height, box filter, multijitter 64 spp):
       photo 0   the map as it is (camera frame = world frame = the truth's frame;
                 :func:`envmap_jax.testing.mitsuba_probe_photo`);
       photo 1   the map turned in the world by ``Q`` = yaw 90 deg @ pitch 7 @ roll -5
                 (Mitsuba's own ``rotate`` transforms; ``Q`` read back from Mitsuba's
                 matrix), times an exposure scale ``--exposure1`` (default 0.6). The
                 ball at world direction ``d`` then shows ``L(Q^T d)``: photo 1's
                 camera-to-map rotation is ``Q^T``.
  2. Three fits with ``envmap_jax.fit_probe`` (chrome ball, the known outline, fov 20,
     face ``--face``, model error 0.02, every other setting its default):
       single       photo 0 alone (l2 loss, auto prior weight);
       two-known    both photos, ``views=True``, ``rotations=[None, Q^T]`` (photo 1's
                    exposure still estimated; fit_probe's default loss, l2);
       two-est      both photos, ``views=True``, rotation and exposure estimated;
       two-known-huber  as two-known with ``loss="huber"`` (the default for several
                    views until session 3: it drops a sun's energy).
     Each map is in view 0's frame, i.e. the truth's frame.
  3. ``evaluate_fit`` against the truth: over the observed texels (posterior std), PSNR
     after a log-space exposure scale and log-RMSE; power ratio over the whole sphere;
     the three-sphere protocol (diffuse 0.8, GGX r 0.3, GGX alpha 0.3, mirror; rendered
     from photo 0's viewpoint by envmap_jax.render): si-RMSE and mean RGB angular error.
     "oracle": the truth rasterised to the same face (what the face size alone costs).
     The oracle depends only on the truth and the face, so it is rendered once per map
     and face and reused for the other rows with that face (saves a third of the
     evaluation time; stated in each row as ``oracle_from``).
Targets (issue 5): diffuse angular error < 1 deg, si-RMSE < 0.05.
Writes DIR/bench_fit_views.json and DIR/bench_fit_views.png.

    python scripts/bench_fit_views.py [--quick] [--size 256] [--face 32] [--out notebooks/results]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "envmaps" / "polyhaven_1k"
MAPS = ("rooitou_park", "st_fagans_interior", "potsdamer_platz")
FOV, FILL, SPP = 20.0, 0.85, 64
MODEL_ERROR = 0.02
# Photo 1's turn of the map in the world (degrees): yaw about +Y, then pitch about +X,
# then roll about +Z (the turn of tests/test_multiview.py's Mitsuba test).
TURN_DEG = (90.0, 7.0, -5.0)
# "two-known-huber": the known-rotation fit with a Huber loss instead of fit_probe's l2:
# what a robust loss costs where a sun is finer than a texel (it treats it as an outlier;
# fit_probe's docstring).
METHODS = ("single", "two-known", "two-est", "two-known-huber")


def load_truth(name: str, height: int) -> np.ndarray:
    """The Poly Haven map ``name`` area-averaged to ``height`` x ``2 height`` (to_latlong)."""
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_latlong

    return np.asarray(to_latlong(read_envmap(DATA / f"{name}_1k.hdr"), height).image, np.float64)


def _turn_transform(mi, turn_deg=TURN_DEG):
    """Mitsuba's transform yaw @ pitch @ roll (applied right to left to a direction)."""
    yaw, pitch, roll = turn_deg
    return (mi.ScalarTransform4f().rotate([0, 1, 0], yaw) @ mi.ScalarTransform4f().rotate([1, 0, 0], pitch)
            @ mi.ScalarTransform4f().rotate([0, 0, 1], roll))


def render_turned_photo(truth, size: int, turn_deg=TURN_DEG, spp: int = SPP, seed: int = 0):
    """An HDR photo (float64) of the Cr ball under ``truth`` turned by ``Q`` in the world
    (Mitsuba's envmap ``to_world``), the same scene as ``mitsuba_probe_photo`` otherwise,
    and ``Q`` (3, 3) read back from Mitsuba's matrix: the photo's camera-to-map rotation
    is ``Q^T`` (the ball shows ``L_world(d) = L(Q^T d)``)."""
    from envmap_jax import testing as E

    variant = E.mitsuba_variant()
    import mitsuba as mi

    mi.set_variant(variant)
    dist = E.probe_camera_distance(FOV, FILL)
    turn = _turn_transform(mi, turn_deg)
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {
            "type": "perspective", "fov": FOV, "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, dist], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "multijitter", "sample_count": spp},
        },
        "ball": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "bsdf": {"type": "conductor", "material": "Cr"}},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(E.mitsuba_envmap_image(np.asarray(truth, np.float32))),
                "to_world": turn},
    })
    img = np.array(mi.render(scene, spp=spp, seed=seed), np.float64)
    q = np.array(turn.matrix, np.float64)[:3, :3]
    return img, q


def _fit_summary(fit) -> dict:
    """The parts of a FitResult report worth keeping (JSON-safe)."""
    rep = fit.report
    out = {"face_size": rep["model"]["face_size"], "prior_weight": rep["prior_weight"]["value"],
           "prior_weight_rule": rep["prior_weight"]["rule"], "loss": rep["model"]["loss"],
           "chi2_per_datum": rep["residual"]["chi2_per_datum"], "iterations": rep["solve"]["iterations"],
           "fit_time_breakdown_s": rep["time_s"]}
    if "views_fit" in rep:
        vf = rep["views_fit"]
        out["views_fit_time_s"] = vf["time_s"]
        out["blind_spots_masked"] = vf.get("blind_spots_masked")
        out["per_view"] = [{k: v for k, v in pv.items() if k in ("rotation_source", "exposure_source", "rotation_angle_deg",
                                                                 "axis_angle_deg", "exposure", "residual", "stages")}
                           for pv in vf["per_view"]]
    return out


def run_method(method, photos, circle, rotation1, face, truth, camera, render_width, oracle_cache):
    """Fit one method and evaluate it; returns (row, images) or (row with "error", None)."""
    from envmap_jax import testing as E
    from envmap_jax.inverse import fit_probe
    from envmap_jax.inverse import rotation_angle_deg

    common = {"fov": FOV, "size": face, "ball": "chrome", "model_error": MODEL_ERROR}
    row = {"method": method}
    t0 = time.perf_counter()
    try:
        if method == "single":
            fit = fit_probe(photos[0], sphere=circle, **common)
        else:
            rots = None if method == "two-est" else [None, rotation1.T]
            loss = "huber" if method.endswith("-huber") else "auto"
            fit = fit_probe(list(photos), views=True, rotations=rots, sphere=[circle, circle], loss=loss, **common)
    except Exception as exc:  # noqa: BLE001 -- reported verbatim, not worked around
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc()
        return row, None
    row["fit_s"] = time.perf_counter() - t0
    row.update(_fit_summary(fit))
    if method != "single":
        r1 = np.asarray(fit.report["rotations"][1], np.float64)
        row["rotation_error_deg"] = rotation_angle_deg(r1, rotation1.T)
        row["exposure1_estimate"] = float(fit.report["exposures"]["scale"][1])
    key = int(row["face_size"])
    t1 = time.perf_counter()
    metrics, images, extra = E.evaluate_fit(fit, truth, camera, render_width, 4, oracle=key not in oracle_cache)
    row["evaluate_s"] = time.perf_counter() - t1
    if "spheres_oracle" in metrics:
        oracle_cache[key] = (method, metrics["spheres_oracle"])
    row["oracle_from"] = oracle_cache[key][0]
    metrics["spheres_oracle"] = oracle_cache[key][1]
    row.update(metrics)
    return row, {"fit": fit, "spheres": images, **extra}


def _print_header(mats):
    print(f"{'map':19s} {'method':12s} {'rot err':>7s} {'expo':>6s} {'fit s':>6s} {'eval s':>6s} {'obs':>5s} "
          f"{'PSNR':>5s} {'power':>5s} " + " ".join(f"{m[:10]:>17s}" for m in mats), flush=True)
    print(f"{'':79s}" + " ".join(f"{'si-RMSE / ang':>17s}" for _ in mats), flush=True)


def _print_row(row):
    if "error" in row:
        print(f"{row['map']:19s} {row['method']:12s} FAILED: {row['error']}", flush=True)
        return
    sp = row["spheres"]
    rot = f"{row['rotation_error_deg']:7.3f}" if "rotation_error_deg" in row else f"{'-':>7s}"
    exp_ = f"{row['exposure1_estimate']:6.4f}" if "exposure1_estimate" in row else f"{'-':>6s}"
    power = float(np.mean(row["power_ratio"]))
    print(f"{row['map']:19s} {row['method']:12s} {rot} {exp_} {row['fit_s']:6.1f} {row['evaluate_s']:6.1f} "
          f"{row['observed_fraction']:5.3f} {row['psnr_db']:5.1f} {power:5.3f} "
          + " ".join(f"{sp[m]['si_rmse']:8.4f}/{sp[m]['angular_deg']:7.3f}" for m in sp), flush=True)


def _print_oracle(name, orc):
    print(f"{name:19s} {'oracle':12s} {'':47s}" + " ".join(f"{orc[m]['si_rmse']:8.4f}/{orc[m]['angular_deg']:7.3f}" for m in orc),
          flush=True)


def figure(path, rows, targets):
    """Per map and method: diffuse angular error, si-RMSE of the GGX r0.3 and mirror
    spheres (oracle as a hatched bar, targets dashed), and the observed fraction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = list(dict.fromkeys(r["map"] for r in rows))
    ok = {(r["map"], r["method"]): r for r in rows if "error" not in r}
    panels = [("diffuse angular error (deg)", lambda s: s["diffuse"]["angular_deg"], targets["diffuse_angular_deg"], True),
              ("si-RMSE, GGX r 0.3", lambda s: s["ggx_r0.3"]["si_rmse"], targets["si_rmse"], True),
              ("si-RMSE, mirror sphere", lambda s: s["mirror"]["si_rmse"], targets["si_rmse"], True),
              ("observed fraction of texels", None, None, False)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    width = 0.16
    x = np.arange(len(maps))
    colours = {"single": "tab:blue", "two-known": "tab:green", "two-est": "tab:orange", "two-known-huber": "tab:purple",
               "oracle": "0.6"}
    for ax, (title, get, target, log) in zip(axes, panels):
        series = [m for m in METHODS if any(k[1] == m for k in ok)] + ([] if get is None else ["oracle"])
        for k, method in enumerate(series):
            vals = []
            for m in maps:
                if method == "oracle":
                    r = next((ok[(m, mm)] for mm in METHODS if (m, mm) in ok), None)
                    vals.append(np.nan if r is None else get(r["spheres_oracle"]))
                else:
                    r = ok.get((m, method))
                    vals.append(np.nan if r is None else (r["observed_fraction"] if get is None else get(r["spheres"])))
            ax.bar(x + (k - (len(series) - 1) / 2) * width, vals, width, label=method, color=colours[method],
                   hatch="//" if method == "oracle" else None)
        if target is not None:
            ax.axhline(target, ls="--", color="k", lw=1, label="target")
        if log:
            ax.set_yscale("log")
        ax.set_xticks(x, [m.replace("_", "\n") for m in maps], fontsize=8)
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 96 px photos, face 8, one map")
    ap.add_argument("--size", type=int, default=None, help="photo width = height in pixels (default 256; quick 96)")
    ap.add_argument("--face", type=int, default=None, help="cube face of every fit (default 32; quick 8)")
    ap.add_argument("--maps", default=None, help="comma-separated map names (default: all three; quick: the first)")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of " + ", ".join(METHODS))
    ap.add_argument("--exposure1", type=float, default=0.6, help="photo 1's exposure relative to photo 0")
    ap.add_argument("--render-width", type=int, default=64, help="evaluate_fit's three-sphere render width")
    ap.add_argument("--out", default=str(ROOT / "notebooks" / "results"))
    ap.add_argument("--tag", default="", help="suffix of the output names (e.g. _quick)")
    args = ap.parse_args(argv)
    from envmap_jax import testing as E
    from envmap_jax.render.camera import look_at

    try:
        variant = E.mitsuba_variant()
    except ImportError as exc:
        print(f"mitsuba is not available: {exc}", file=sys.stderr)
        return 2
    if not DATA.exists():
        print(f"real test data not available: {DATA}", file=sys.stderr)
        return 2
    size = args.size or (96 if args.quick else 256)
    face = args.face or (8 if args.quick else 32)
    maps = (args.maps.split(",") if args.maps else list(MAPS[:1] if args.quick else MAPS))
    map_height = max(64, size // 2)
    camera = look_at((0.0, 0.0, E.probe_camera_distance(FOV, FILL)), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), FOV)
    os.makedirs(args.out, exist_ok=True)
    rows, t_all = [], time.perf_counter()
    header_done = False
    for name in maps:
        truth = load_truth(name, map_height)
        t0 = time.perf_counter()
        hdr0, circle = E.mitsuba_probe_photo(truth, "chrome", size, FOV, FILL, SPP)
        hdr1, q = render_turned_photo(truth, size)
        t_render = time.perf_counter() - t0
        from envmap_jax.inverse import photo_from_array

        photos = [photo_from_array(hdr0.astype(np.float32), hdr=True, source=f"{name}_view0.exr"),
                  photo_from_array((args.exposure1 * hdr1).astype(np.float32), hdr=True, source=f"{name}_view1.exr")]
        oracle_cache: dict = {}
        for method in args.methods.split(","):
            row, _ = run_method(method, photos, circle, q, face, truth, camera, args.render_width, oracle_cache)
            row.update({"map": name, "map_size": [map_height, 2 * map_height], "photo_size": size,
                        "true_circle": list(circle), "mitsuba_render_s_both": t_render})
            if "error" not in row and not header_done:
                _print_header(list(row["spheres"]))
                header_done = True
            _print_row(row)
            if "traceback" in row:
                print(row["traceback"], flush=True)
            rows.append(row)
        got = next((r for r in rows if r["map"] == name and "error" not in r), None)
        if got is not None:
            _print_oracle(name, got["spheres_oracle"])
    targets = {"diffuse_angular_deg": 1.0, "si_rmse": 0.05}
    summary = {"variant": variant, "fov_deg": FOV, "fill": FILL, "spp": SPP, "quick": args.quick, "photo_size": size,
               "face": face, "model_error": MODEL_ERROR, "render_width": args.render_width,
               "turn_deg_yaw_pitch_roll": list(TURN_DEG), "q": q.tolist(), "exposure1_true": args.exposure1,
               "targets": targets, "wall_s": time.perf_counter() - t_all, "rows": rows}
    base = os.path.join(args.out, f"bench_fit_views{args.tag}")
    with open(base + ".json", "w") as fh:
        json.dump(summary, fh, indent=1, default=_json_default)
    figure(base + ".png", rows, targets)
    print(f"wrote {base}.json and {base}.png (wall {summary['wall_s']:.0f} s)", flush=True)
    return 0


def _json_default(v):
    """numpy scalars and arrays -> Python (the reports hold a few)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


if __name__ == "__main__":
    sys.exit(main())
