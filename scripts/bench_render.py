"""Benchmark: render speed against error, ours vs Mitsuba 3 in the same run.

- 512x512 mirror sphere and GGX (roughness 0.2, i.e. alpha 0.04) sphere at 1, 4, 16, 64 spp:
  our time (after warm-up) and error, Mitsuba's time and error, both against a converged
  Mitsuba reference (multijitter, high spp). GGX: ours = split-sum fast path (prefilter
  timed separately) and the importance-sampled reference path.
- 256x256 mirror sphere at 16 spp (the issue's Mitsuba llvm_ad_rgb reference point).
- Mesh G-buffer time with embree for the 69k-triangle Stanford bunny.

Sun section (``--sun``; issue 13): glossy 64^2 spheres under maps with a sun
(tests/sun_scenes.py: procedural 1e5 sun and rooitou_park, sun in front / beside / behind,
roughness 0.1 / 0.3 / 0.6) against cached Mitsuba references (4096 spp x 2): error (mean,
p99 on the sphere) and time of the lights + residual fast path (residual by filtered
importance sampling with the default samples, residual_sample_count, and with 64 and 256,
or by the split sum), the previous split-sum path, the reference path (512 samples) and
Mitsuba itself at increasing spp (equal error); the first ``render`` in a fresh process
from the 1k rooitou map (prefiltering and compilation included), and a 512^2 frame once
prepared.

Writes results/bench_render.json and results/bench_render.png and prints a table.
Usage: .venv/bin/python scripts/bench_render.py [--quick] [--sun]
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

_LLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
if os.path.exists(_LLVM19):
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", _LLVM19)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import test_render_mitsuba as mt  # noqa: E402  (shared Mitsuba scene helpers)
from envmap_jax.maps.latlong import LatLong  # noqa: E402
from envmap_jax.render import camera as cam  # noqa: E402
from envmap_jax.render import geometry as geo  # noqa: E402
from envmap_jax.render import shading as sh  # noqa: E402
from envmap_jax.render.render import render  # noqa: E402


def _timed(fn, repeats=3):
    out = fn()
    jax.block_until_ready(out)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return best, np.asarray(out, np.float64)


def _err(img, ref, mask):
    return mt._mean_rel(img, ref, mask), mt.psnr(img, ref)


def main(quick: bool = False, out: str | None = None):
    size = 256 if quick else 512
    spps = [1, 4, 16] if quick else [1, 4, 16, 64]
    ref_spp = 256 if quick else 1024
    env_np = mt.read_latlong("potsdamer_platz_1k.hdr", 128)
    env = LatLong(jnp.asarray(env_np, jnp.float32))
    camera = cam.look_at()
    mask = np.ones((size, size), bool)
    results = {"variant": mt.VARIANT, "size": size, "device": jax.devices()[0].device_kind, "cases": {}}

    for name, spec, bsdf in [
        ("mirror", "mirror", {"type": "conductor", "material": "none"}),
        ("ggx0.2", "ggx:0.2", {"type": "roughconductor", "material": "none", "distribution": "ggx",
                               "alpha": 0.04, "sample_visible": True}),
    ]:
        ref_scene = mt.mitsuba_scene(env_np, mt.sphere_shape(bsdf), mt.EYE, mt.TARGET, mt.UP, mt.FOV, size, size, ref_spp)
        t0 = time.perf_counter()
        ref = mt.mitsuba_render(ref_scene, ref_spp)
        t_ref = time.perf_counter() - t0
        case = {"reference": {"mitsuba_spp": ref_spp, "sampler": "multijitter", "seconds": t_ref}, "rows": []}
        prefiltered = None
        if spec != "mirror":
            t0 = time.perf_counter()
            prefiltered = sh.prefilter_for_split_sum(env)
            jax.block_until_ready(prefiltered)
            case["prefilter_seconds"] = time.perf_counter() - t0  # includes its one compilation
            case["prefilter_levels"] = {"roughness": list(prefiltered.roughness),
                                        "face_sizes": [lv.size for lv in prefiltered.levels]}
        for spp in spps:
            row = {"spp": spp}
            t, img = _timed(lambda: render(env, "sphere", spec, camera, size, size, spp, prefiltered=prefiltered))
            row["ours_s"], (row["ours_err"], row["ours_psnr"]) = t, _err(img, ref, mask)
            if spec != "mirror":
                t, img = _timed(lambda: render(env, "sphere", spec, camera, size, size, spp, method="reference",
                                               num_samples=16), repeats=1)
                row["ours_ref16_s"], (row["ours_ref16_err"], row["ours_ref16_psnr"]) = t, _err(img, ref, mask)
            sc = mt.mitsuba_scene(env_np, mt.sphere_shape(bsdf), mt.EYE, mt.TARGET, mt.UP, mt.FOV, size, size, spp,
                                  sampler="independent")
            mt.mitsuba_render(sc, spp)  # warm-up (kernel compilation)
            t0 = time.perf_counter()
            img = mt.mitsuba_render(sc, spp, seed=1)
            row["mitsuba_s"] = time.perf_counter() - t0
            row["mitsuba_err"], row["mitsuba_psnr"] = _err(img, ref, mask)
            case["rows"].append(row)
            print(name, row, flush=True)
        results["cases"][name] = case

    # The reference point: 256^2 mirror sphere at 16 spp.
    sc = mt.mitsuba_scene(env_np, mt.sphere_shape({"type": "conductor", "material": "none"}), mt.EYE, mt.TARGET,
                          mt.UP, mt.FOV, 256, 256, 16, sampler="independent")
    mt.mitsuba_render(sc, 16)
    t0 = time.perf_counter()
    mt.mitsuba_render(sc, 16, seed=3)
    t_mi = time.perf_counter() - t0
    t_ours, _ = _timed(lambda: render(env, "sphere", "mirror", camera, 256, 256, 16))
    results["mirror_256_16spp"] = {"ours_s": t_ours, "mitsuba_s": t_mi}
    print("256^2 mirror, 16 spp:", results["mirror_256_16spp"], flush=True)

    bunny = ROOT.parent / "shared" / "data" / "meshes" / "stanford-bunny.obj"
    if bunny.exists():
        mesh = geo.load_mesh(bunny)
        bcam = cam.look_at((0.05, 0.14, 0.42), (-0.017, 0.11, 0.0), (0, 1, 0), 30.0)
        o, d = cam.generate_rays(bcam, 512, 512, 1)
        o, d = np.asarray(o), np.asarray(d)
        geo.mesh_hits(mesh, o[:8], d[:8])  # builds the embree scene
        t0 = time.perf_counter()
        face, _ = geo.mesh_hits(mesh, o, d)
        t_vis = time.perf_counter() - t0
        t0 = time.perf_counter()
        g = geo.raycast_mesh(mesh, o, d)
        jax.block_until_ready(g)
        t_all = time.perf_counter() - t0
        results["bunny_gbuffer"] = {"triangles": mesh.num_faces, "rays": int(o.shape[0] * o.shape[1]),
                                    "embree_visibility_s": t_vis, "gbuffer_total_s": t_all,
                                    "mrays_per_s": o.shape[0] * o.shape[1] / t_vis / 1e6,
                                    "hit_fraction": float((face >= 0).mean())}
        print("bunny G-buffer:", results["bunny_gbuffer"], flush=True)

    out = Path(out) if out else ROOT / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_render.json").write_text(json.dumps(results, indent=2))
    _plot(results, out / "bench_render.png")
    print(f"wrote {out / 'bench_render.json'} and bench_render.png")


def _plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results["cases"]), figsize=(6 * len(results["cases"]), 4.5))
    for ax, (name, case) in zip(np.atleast_1d(axes), results["cases"].items()):
        rows = case["rows"]
        for key, label in [("ours", "ours"), ("ours_ref16", "ours, reference path (16 samples)"),
                           ("mitsuba", f"Mitsuba {results['variant']}")]:
            if f"{key}_s" in rows[0]:
                ax.loglog([r[f"{key}_s"] for r in rows], [r[f"{key}_err"] for r in rows], "o-", label=label)
                for r in rows:
                    ax.annotate(f"{r['spp']}", (r[f"{key}_s"], r[f"{key}_err"]), fontsize=7)
        ax.set_xlabel("seconds per image")
        ax.set_ylabel("mean relative error vs converged Mitsuba")
        ax.set_title(f"{name} sphere {results['size']}^2 (labels = spp)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def bench_sun(quick: bool = False, out: str | None = None):
    import subprocess

    import sun_scenes as ss
    from envmap_jax.lighting.split_specular import prefilter_split

    cases = [("procedural", "behind", 0.6), ("rooitou", "front", 0.3), ("rooitou", "beside", 0.1)] if quick else [
        (s, p, r) for s in ("procedural", "rooitou") for p in ss.SUN_PLACES for r in (0.1, 0.3, 0.6)]
    mask = mt._sphere_interior(64, 64)
    camera = cam.look_at(mt.EYE, mt.TARGET, mt.UP, mt.FOV)
    rows = []
    for scene, place, r in cases:
        env_np = ss.sun_map(scene, place)
        if env_np is None:
            continue
        ref = ss.mitsuba_reference(env_np, r)
        env = LatLong(jnp.asarray(env_np, jnp.float32))
        row = {"scene": scene, "sun": place, "roughness": r}
        variants = {
            "split_default": dict(residual="fis"),  # residual_sample_count(r) samples
            "split_fis64": dict(residual="fis", samples=64),
            "split_fis256": dict(residual="fis", samples=256),
            "split_splitsum": dict(residual="split_sum"),
        }
        for name, kw in variants.items():
            t0 = time.perf_counter()
            pre = prefilter_split(env, r, **kw)
            jax.block_until_ready(pre)
            t_pre = time.perf_counter() - t0
            t, img = _timed(lambda: render(env, "sphere", f"ggx:{r}", camera, 64, 64, 4, prefiltered=pre), repeats=1)
            row[name] = dict(zip(("mean", "p99"), ss.sphere_errors(img, ref, mask)), prepare_s=t_pre, render_s=t,
                             lights=pre.describe()["num_lights"], samples=pre.num_samples)
        t0 = time.perf_counter()
        old = sh.prefilter_for_split_sum(env)
        jax.block_until_ready(old)
        t_pre = time.perf_counter() - t0
        t, img = _timed(lambda: render(env, "sphere", f"ggx:{r}", camera, 64, 64, 4, prefiltered=old), repeats=1)
        row["old_split_sum"] = dict(zip(("mean", "p99"), ss.sphere_errors(img, ref, mask)), prepare_s=t_pre, render_s=t)
        t, img = _timed(lambda: render(env, "sphere", f"ggx:{r}", camera, 64, 64, 4, method="reference",
                                       num_samples=512), repeats=1)
        row["reference_512"] = dict(zip(("mean", "p99"), ss.sphere_errors(img, ref, mask)), render_s=t)
        bsdf = {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": r * r,
                "sample_visible": True}
        row["mitsuba"] = []
        for spp in (16, 64, 256, 1024):
            scn = mt.mitsuba_scene(env_np, mt.sphere_shape(bsdf), mt.EYE, mt.TARGET, mt.UP, mt.FOV, 64, 64, spp,
                                   sampler="independent")
            mt.mitsuba_render(scn, spp)
            t0 = time.perf_counter()
            img = mt.mitsuba_render(scn, spp, seed=11)
            row["mitsuba"].append(dict(zip(("mean", "p99"), ss.sphere_errors(img, ref, mask)), spp=spp,
                                       render_s=time.perf_counter() - t0))
        rows.append(row)
        print(json.dumps(row), flush=True)

    # First render in a fresh process: 1k rooitou, 256^2 glossy sphere, 4 spp.
    first = []
    code = ("import time; t=time.perf_counter(); import jax, numpy as np, OpenImageIO as oiio; "
            "from envmap_jax.maps.latlong import LatLong; from envmap_jax.render import render; "
            "p='{p}'; img=oiio.ImageBuf(p).get_pixels(oiio.FLOAT)[..., :3]; "
            "im=render(LatLong(jax.numpy.asarray(img)), 'sphere', 'ggx:{r}', width=256, height=256, spp=4); "
            "jax.block_until_ready(im); print(time.perf_counter()-t)")
    hdr = ROOT.parent / "shared" / "data" / "envmaps" / "polyhaven_1k" / "rooitou_park_1k.hdr"
    if hdr.exists():
        for r in (0.1, 0.3, 0.6):
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", code.format(p=hdr, r=r)], capture_output=True, text=True,
                                 cwd=str(ROOT), env={**os.environ, "JAX_COMPILATION_CACHE_DIR": ""})
            wall = time.perf_counter() - t0
            inner = float(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else None
            first.append({"roughness": r, "process_wall_s": wall, "in_process_s": inner, "rc": res.returncode})
            print("first render 1k rooitou", first[-1], flush=True)
        # 512^2 frame once prepared.
        import OpenImageIO as oiio

        env = LatLong(jnp.asarray(oiio.ImageBuf(str(hdr)).get_pixels(oiio.FLOAT)[..., :3]))
        for r in (0.1, 0.3, 0.6):
            pre = prefilter_split(env, r)
            for spp in ((1, 4) if r == 0.3 else (1,)):
                t, _ = _timed(lambda: render(env, "sphere", f"ggx:{r}", cam.look_at(), 512, 512, spp,
                                             prefiltered=pre), repeats=2)
                first.append({"frame_512": True, "roughness": r, "spp": spp, "seconds": t})
                print("512^2 frame", first[-1], flush=True)
    outd = Path(out) if out else ROOT / "results"
    outd.mkdir(parents=True, exist_ok=True)
    (outd / "bench_render_sun.json").write_text(json.dumps({"cases": rows, "timings": first}, indent=2))
    print(f"wrote {outd / 'bench_render_sun.json'}")
    _sun_table(rows)
    for t in first:
        if t.get("frame_512"):
            print(f"512^2 frame, r = {t['roughness']}, {t['spp']} spp: {t['seconds']:.2f} s (target 0.3 s)")
        else:
            print(f"first 256^2 render of the 1k map, r = {t['roughness']}, fresh process: "
                  f"{t['process_wall_s']:.1f} s (target 10 s)")


def _sun_table(rows):
    print("| scene | sun | r | fast, default samples: mean/p99 (samples, render s) | fast FIS64 mean/p99 | fast FIS256 |"
          " split-sum residual | old split-sum | reference 512 | Mitsuba 16/64/256/1024 spp mean |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        f = lambda d: f"{100 * d['mean']:.2f}/{100 * d['p99']:.1f}%"
        mi = "/".join(f"{100 * m['mean']:.2f}" for m in r["mitsuba"])
        dflt = r["split_default"]
        print(f"| {r['scene']} | {r['sun']} | {r['roughness']} | {f(dflt)} ({dflt['samples']}, {dflt['render_s']:.2f} s) | "
              f"{f(r['split_fis64'])} | {f(r['split_fis256'])} | "
              f"{f(r['split_splitsum'])} | {f(r['old_split_sum'])} | {f(r['reference_512'])} | {mi} |")



if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="256^2, fewer spp")
    ap.add_argument("--out", default=None, help="folder for bench_render.json / .png (default results/)")
    ap.add_argument("--sun", action="store_true", help="only the sun section (issue 13)")
    a = ap.parse_args()
    if a.sun:
        bench_sun(quick=a.quick, out=a.out)
    else:
        main(quick=a.quick, out=a.out)
