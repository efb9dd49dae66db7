"""Benchmark: render speed against error, ours vs Mitsuba 3 in the same run.

- 512x512 mirror sphere and GGX (roughness 0.2, i.e. alpha 0.04) sphere at 1, 4, 16, 64 spp:
  our time (after warm-up) and error, Mitsuba's time and error, both against a converged
  Mitsuba reference (multijitter, high spp). GGX: ours = split-sum fast path (prefilter
  timed separately) and the importance-sampled reference path.
- 256x256 mirror sphere at 16 spp (the issue's Mitsuba llvm_ad_rgb reference point).
- Mesh G-buffer time with embree for the 69k-triangle Stanford bunny.

Writes results/bench_render.json and results/bench_render.png and prints a table.
Usage: .venv/bin/python scripts/bench_render.py [--quick]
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


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="256^2, fewer spp")
    ap.add_argument("--out", default=None, help="folder for bench_render.json / .png (default results/)")
    a = ap.parse_args()
    main(quick=a.quick, out=a.out)
