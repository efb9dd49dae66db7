#!/usr/bin/env python
"""Benchmark: irradiance speed against error (issue 4).

For each Poly Haven map (``../shared/data/envmaps/polyhaven_1k``; the procedural sky when
absent): ``exact`` on cube resamplings of several sizes, ``sh`` at L = 1..8 with and
without a Hann window, and ``auto``, all on the 1024 x 512 lat-long map unless marked,
evaluated at the 6 x 16^2 texel normals. Times are medians of repeats after a warm-up
call (compile time listed separately), every call ends in ``block_until_ready``.
Error: per normal and channel ``|E - E_ref| / max(E_ref, 0.01 mean E_ref)`` (mean, max),
E_ref a float64 numpy sum over the full-resolution map (the 4096 brightest texels exact,
the rest in 4 x 4 area-correct blocks: <= 0.08 % from the full sum). skylibs / pyshtools
projections are timed when importable (neither is installed here).

Targets: order-2 projection of a 6 x 128^2 map plus evaluation at 6 x 32^2 normals in
<= 1 ms; exact 6 x 64^2 -> 6 x 32^2 in <= 2 s with peak memory < 2 GB.

``--protocol``: the set-up of issue 13's diffuse target instead: every map area-averaged
to 128 x 256 (and the procedural sky with suns of 1e5 and 3e5), 3000 Fibonacci normals,
``auto``'s structure chosen outside jit and its fit + evaluation jitted with the map as
the argument and the 3000 normals fixed (constants of the program, as the structure is),
beside order-2 SH jitted the same way (``sh_project``, which projects a
lat-long map separably: a row DFT, then sums over the rows), and beside order-2 SH as the
dense texel sum of earlier rounds (a (T, 9) constant times the map). Target: <= 0.5 %
mean, <= 2 % max error at <= 3x the time of order-2 SH (the separable one). Also records
the time ``irradiance_auto`` takes to choose (numpy, outside jit), the first call
(compilation included), and both again with the normals as an argument of the program
(``normals_as_argument``: nothing about them known when it is built). Writes
bench_irradiance_protocol.json.

Usage: ``python scripts/bench_irradiance.py [--maps N] [--quick] [--protocol] [--out results/]``.
Writes bench_irradiance.json and bench_irradiance.png and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envmap_jax.lighting as lt  # noqa: E402
from envmap_jax.maps import CubeMap, LatLong, procedural_sky  # noqa: E402
from envmap_jax.maps import cubemap as cm  # noqa: E402
from envmap_jax.lighting.sh import sh_eval64  # noqa: E402
from envmap_jax.maps import latlong as ll  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "envmaps" / "polyhaven_1k"


def read_hdr(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    img = inp.read_image("float")
    inp.close()
    return np.asarray(img, np.float32)[..., :3]


def reference_latlong(img: np.ndarray, normals: np.ndarray, factor: int = 4, keep: int = 4096) -> np.ndarray:
    img = img.astype(np.float64)
    h, w, c = img.shape
    dirs = ll.texel_grid64(h, w)
    power = img * ll.solid_angles64(h, w)[..., None]
    lum = (img @ [0.2126, 0.7152, 0.0722]).reshape(-1)
    bright = np.zeros(h * w, bool)
    bright[np.argsort(-lum)[:keep]] = True
    bright = bright.reshape(h, w)
    rest = np.where(bright[..., None], 0.0, power).reshape(h // factor, factor, w // factor, factor, c).sum(axis=(1, 3))
    d = np.concatenate([dirs[bright], ll.texel_grid64(h // factor, w // factor).reshape(-1, 3)])
    p = np.concatenate([power[bright], rest.reshape(-1, c)])
    out = np.zeros((normals.shape[0], c))
    for s in range(0, d.shape[0], 8192):
        out += np.maximum(normals @ d[s : s + 8192].T, 0.0) @ p[s : s + 8192]
    return out


def reference_cube(faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    size = faces.shape[1]
    d = cm.texel_grid64(size).reshape(-1, 3)
    p = faces.reshape(-1, faces.shape[-1]).astype(np.float64) * cm.solid_angles64(size).reshape(-1, 1)
    out = np.zeros((normals.shape[0], p.shape[1]))
    for s in range(0, d.shape[0], 8192):
        out += np.maximum(normals @ d[s : s + 8192].T, 0.0) @ p[s : s + 8192]
    return out


def errors(e, ref):
    rel = np.abs(np.asarray(e, np.float64) - ref) / np.maximum(ref, 0.01 * ref.mean(axis=0, keepdims=True))
    return float(rel.mean()), float(rel.max())


def timed(fn, *args, repeats=5):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return out, med, max(first - med, 0.0)


def to_cube(env, size):
    from envmap_jax.maps.convert import to_cube as _to_cube

    return _to_cube(env, size)


def bench_map(name, env, img, normals_np, quick):
    rows = []
    normals = jnp.asarray(normals_np, jnp.float32)
    ref = reference_latlong(img, normals_np) if img is not None else reference_cube(np.asarray(env.faces), normals_np)

    def add(method, detail, fn, *args, repeats=5, extra=None):
        out, t, c = timed(fn, *args, repeats=repeats)
        m, x = errors(out, ref)
        row = {"map": name, "method": method, "detail": detail, "time_s": t, "compile_s": c, "err_mean": m, "err_max": x}
        row.update(extra or {})
        rows.append(row)
        print(f"| {name} | {method} | {detail} | {t * 1e3:.2f} | {c:.2f} | {m * 100:.3f} | {x * 100:.2f} |", flush=True)

    for size in (16, 32) if quick else (16, 32, 64):
        cube = to_cube(env, size)
        add("exact", f"cube 6x{size}^2", jax.jit(lambda f: lt.irradiance_exact(CubeMap(f), normals)), cube.faces, repeats=3)
    for order in range(1, 9):
        for window in (None, "hann"):
            fn = jax.jit(lambda im, o=order, w=window: lt.sh_irradiance(lt.sh_project(type(env)(im), o), normals, w))
            add("sh", f"L={order}" + (" hann" if window else ""), fn, _data(env))
    t0 = time.perf_counter()
    model = lt.irradiance_auto(env, num_normals=normals_np.shape[0])
    fit_choice = time.perf_counter() - t0
    d = model.describe()
    k, order, grid = d["num_texel_lights"], d["order"], d["grid_face_size"]
    # The structure chosen outside jit (texel lights, grid, or the split's clusters) is reused under jit.
    fn = jax.jit(lambda im: lt.fit_irradiance_model(type(env)(im), k, max(order, 0), None, grid,
                                                     clusters=model.clusters, light_texels=model.light_texels)(normals))
    label = (f"split {model.num_lights} disc lights L={order}" if model.clusters is not None
             else f"{d['family']} K={k} b={d['light_block']} " + (f"grid={grid}" if grid else f"L={order}"))
    add(
        "auto",
        label,
        fn,
        _data(env),
        extra={"choice_s": fit_choice, "est_mean": d["est_mean"], "est_max": d["est_max"], "cost_model_ratio": d["cost_ratio_vs_sh2"], "status": d["status"]},
    )
    sh2 = next(r for r in rows if r["method"] == "sh" and r["detail"] == "L=2")
    rows[-1]["time_ratio_vs_sh2"] = rows[-1]["time_s"] / sh2["time_s"]
    return rows


def _data(env):
    return env.image if isinstance(env, LatLong) else env.faces


def targets():
    out = {}
    sky = procedural_sky(128)
    n32 = cm.texel_directions(32)
    fn = jax.jit(lambda f: lt.sh_irradiance(lt.sh_project(CubeMap(f), 2), n32))
    _, t, c = timed(fn, sky.faces, repeats=20)
    out["sh2_project_6x128_eval_6x32"] = {"time_s": t, "compile_s": c, "target_s": 1e-3, "met": t <= 1e-3}
    sky64 = procedural_sky(64)
    fn = jax.jit(lambda f: lt.irradiance_exact(CubeMap(f), n32))
    _, t, c = timed(fn, sky64.faces, repeats=3)
    mem = fn.lower(sky64.faces).compile().memory_analysis()
    peak = None
    if mem is not None:
        peak = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
    out["exact_6x64_to_6x32"] = {"time_s": t, "compile_s": c, "target_s": 2.0, "xla_peak_bytes": peak, "target_bytes": 2 << 30, "met": t <= 2.0 and (peak is None or peak < 2 << 30)}
    for k, v in out.items():
        print(f"target {k}: {v}")
    return out


def bench_protocol(out: Path, repeats: int = 15) -> list:
    """Issue 13's diffuse set-up (module doc, ``--protocol``)."""
    sys.path.insert(0, str(ROOT / "tests"))
    import sun_scenes as ss

    import envmap_jax.maps.procedural as pr
    from envmap_jax.maps.sphere import fibonacci_sphere

    normals_np = np.asarray(fibonacci_sphere(3000), np.float64)
    nj = jnp.asarray(normals_np, jnp.float32)
    maps = {p.stem: ss.area_average(read_hdr(p).astype(np.float64), 128) for p in sorted(DATA.glob("*.hdr"))}
    for sun in (1e5, 3e5):
        sky = pr.default_sky(sun_radiance=sun, sun_elevation_deg=20.0, sun_azimuth_deg=40.0)
        maps[f"procedural_sun_{sun:.0e}"] = np.asarray(pr.procedural_sky(128, "latlong", sky=sky).image, np.float64)
    rows = []
    print("| map | auto chose | lights | order-2 SH (ms) | order-2 SH, dense texel sum (ms) | auto (ms) | ratio | "
          "auto mean / max err (%) | SH2 mean / max err (%) | choice (s) | auto first call (s) | "
          "normals as an argument: SH2 / auto (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, img in maps.items():
        ref = reference_latlong(img, normals_np, factor=1, keep=0)
        image = jnp.asarray(img, jnp.float32)
        sh2 = jax.jit(lambda im: lt.sh_irradiance(lt.sh_project(LatLong(im), 2), nj))
        e2, t2, _ = timed(sh2, image, repeats=repeats)
        # Last round's order-2 SH: the same sum over texels as a (T, 9) constant times the map.
        dirs, omega = lt.texel_geometry("latlong", image.shape[:2])
        w_dense = jnp.asarray(sh_eval64(2, dirs) * omega[:, None], jnp.float32)
        sh2_dense = jax.jit(lambda im: lt.sh_irradiance(lt.blocked_weighted_sum(w_dense, im.reshape(-1, 3)), nj))
        _, t2d, _ = timed(sh2_dense, image, repeats=repeats)
        t0 = time.perf_counter()
        model = lt.irradiance_auto(LatLong(image), num_normals=normals_np.shape[0])
        choice_s = time.perf_counter() - t0
        d = model.describe()
        fn = jax.jit(lambda im: lt.fit_irradiance_model(LatLong(im), d["num_texel_lights"], max(d["order"], 0), None,
                                                         d["grid_face_size"], clusters=model.clusters,
                                                         light_texels=model.light_texels)(nj))
        ea, ta, ca = timed(fn, image, repeats=repeats)
        # The same with the normals as an argument (not known when the program is built).
        fn_arg = jax.jit(lambda im, n: lt.fit_irradiance_model(LatLong(im), d["num_texel_lights"], max(d["order"], 0),
                                                               None, d["grid_face_size"], clusters=model.clusters,
                                                               light_texels=model.light_texels)(n))
        sh2_arg = jax.jit(lambda im, n: lt.sh_irradiance(lt.sh_project(LatLong(im), 2), n))
        _, ta_arg, ca_arg = timed(fn_arg, image, nj, repeats=repeats)
        _, t2_arg, _ = timed(sh2_arg, image, nj, repeats=repeats)
        (m2, x2), (ma, xa) = errors(e2, ref), errors(ea, ref)
        chose = (f"{d['family']} K={d['num_texel_lights']} b={d['light_block']} "
                 + (f"grid {d['grid_face_size']}" if d["grid_face_size"] else f"L={d['order']}"))
        row = {"map": name, "family": d["family"], "num_texel_lights": d["num_texel_lights"],
               "light_block": d["light_block"], "order": d["order"],
               "grid_face_size": d["grid_face_size"], "num_lights": int(model.num_lights), "sh2_s": t2, "auto_s": ta,
               "sh2_dense_s": t2d, "time_ratio_vs_sh2": ta / t2, "time_ratio_vs_sh2_dense": ta / t2d,
               "err_mean": ma, "err_max": xa, "sh2_err_mean": m2, "sh2_err_max": x2,
               "cost_model_ratio": d["cost_ratio_vs_sh2"], "est_max": d["est_max"], "status": d["status"],
               "choice_s": choice_s, "auto_first_call_s": ca, "normals_as_argument": {
                   "sh2_s": t2_arg, "auto_s": ta_arg, "time_ratio_vs_sh2": ta_arg / t2_arg, "auto_first_call_s": ca_arg}}
        rows.append(row)
        print(f"| {name} | {chose} | {model.num_lights} | {t2 * 1e3:.3f} | {t2d * 1e3:.3f} | {ta * 1e3:.3f} | "
              f"{ta / t2:.2f} | {ma * 100:.3f} / {xa * 100:.2f} | {m2 * 100:.2f} / {x2 * 100:.1f} | {choice_s:.2f} | "
              f"{ca:.2f} | {t2_arg * 1e3:.3f} / {ta_arg * 1e3:.3f} ({ta_arg / t2_arg:.1f}x) |", flush=True)
    met_arg = sum(r["normals_as_argument"]["time_ratio_vs_sh2"] <= 3.0 for r in rows)
    print(f"normals as an argument: within 3x order-2 SH on {met_arg} of {len(rows)}, ratio "
          f"{min(r['normals_as_argument']['time_ratio_vs_sh2'] for r in rows):.1f}-"
          f"{max(r['normals_as_argument']['time_ratio_vs_sh2'] for r in rows):.1f}")
    met = [r for r in rows if r["err_mean"] <= 0.005 and r["err_max"] <= 0.02 and r["time_ratio_vs_sh2"] <= 3.0]
    print(f"\naccuracy met on {sum(r['err_mean'] <= 0.005 and r['err_max'] <= 0.02 for r in rows)} of {len(rows)}; "
          f"accuracy and <= 3x order-2 SH on {len(met)} of {len(rows)}; time ratio "
          f"{min(r['time_ratio_vs_sh2'] for r in rows):.2f}-{max(r['time_ratio_vs_sh2'] for r in rows):.2f}")
    (out / "bench_irradiance_protocol.json").write_text(json.dumps({
        "device": jax.devices()[0].device_kind, "jax": jax.__version__, "normals": "3000 Fibonacci",
        "maps": "128 x 256 lat-long (area-averaged)", "error_definition": "|E - E_ref| / max(E_ref, 0.01 mean E_ref), "
        "E_ref the float64 sum over every texel", "targets": {"err_mean": 0.005, "err_max": 0.02, "time_ratio_vs_sh2": 3.0},
        "rows": rows}, indent=2))
    return rows


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    colours = {"exact": "k", "sh": "tab:blue", "auto": "tab:red"}
    for ax, key in zip(axes, ("err_mean", "err_max")):
        for r in rows:
            marker = "s" if "hann" in r["detail"] else "o"
            ax.scatter(r["time_s"] * 1e3, max(r[key], 1e-6) * 100, c=colours[r["method"]], marker=marker, s=14, alpha=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time per call (ms, CPU)")
        ax.set_ylabel(("mean" if key == "err_mean" else "max") + " relative error (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.axhline(0.5 if key == "err_mean" else 2.0, color="tab:red", lw=0.8, ls="--")
    for m, c in colours.items():
        axes[0].scatter([], [], c=c, label=m)
    axes[0].scatter([], [], c="gray", marker="s", label="hann window")
    axes[0].legend()
    fig.suptitle("irradiance: time vs error (all maps; auto targets dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--maps", type=int, default=10)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--protocol", action="store_true", help="issue 13's diffuse set-up only (module doc)")
    ap.add_argument("--out", default=str(ROOT / "results"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.protocol:
        bench_protocol(out)
        return
    normals_np = cm.texel_grid64(16).reshape(-1, 3)
    print("| map | method | detail | time (ms) | compile (s) | mean err (%) | max err (%) |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    maps = sorted(DATA.glob("*.hdr"))[: args.maps]
    if maps:
        for p in maps:
            img = read_hdr(p)
            rows += bench_map(p.stem, LatLong(jnp.asarray(img)), img, normals_np, args.quick)
    else:
        rows += bench_map("procedural_sky", procedural_sky(128), None, normals_np, args.quick)
    peers = {}
    for mod in ("envmap", "pyshtools"):
        try:
            __import__(mod)
            peers[mod] = "installed (not yet timed here)"
        except ImportError:
            peers[mod] = "not installed"
    result = {
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "normals": "6x16^2 cube texel centres",
        "error_definition": "|E - E_ref| / max(E_ref, 0.01 mean E_ref) per normal and channel",
        "targets": targets(),
        "peers": peers,
        "rows": rows,
    }
    (out / "bench_irradiance.json").write_text(json.dumps(result, indent=2))
    plot(rows, out / "bench_irradiance.png")
    autos = [r for r in rows if r["method"] == "auto"]
    if autos:
        print("\nauto summary: max mean err %.3f%%, max max err %.2f%%, time ratio vs sh2: median %.2f, max %.2f" % (
            100 * max(r["err_mean"] for r in autos), 100 * max(r["err_max"] for r in autos),
            statistics.median(r["time_ratio_vs_sh2"] for r in autos), max(r["time_ratio_vs_sh2"] for r in autos)))


if __name__ == "__main__":
    main()
