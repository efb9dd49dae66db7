"""Throughput of ``envmap-jax fit --batch`` against one ``envmap-jax fit`` call per photo.

N synthetic HDR photos of a chrome ball (the analytic procedural sky, a different sun
direction and noise per photo; one shape) are fitted twice: as N separate commands, each
in a fresh process, and as one ``fit --batch`` command. Both use the same persistent
compile cache, warmed by one untimed call first, so the difference is what one process
saves: JAX's import, the compilation that the cache does not cover, and the set-up.

Usage: ``python scripts/bench_fit_batch.py [--photos N] [--size PX] [--face S]``; writes
``notebooks/results/bench_fit_batch.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envmap_jax.io import write_image  # noqa: E402
from envmap_jax.maps.procedural import default_sky  # noqa: E402
from envmap_jax.testing.photos import analytic_probe_photo  # noqa: E402


def _cli(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "envmap_jax.cli", *args], env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"envmap-jax {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--photos", type=int, default=6)
    ap.add_argument("--size", type=int, default=128, help="photo size in pixels")
    ap.add_argument("--face", type=int, default=16)
    ap.add_argument("--out", default=str(ROOT / "notebooks" / "results"))
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = tmp / "photos"
        src.mkdir()
        circle = None
        for i in range(a.photos):
            sky = default_sky(sun_radiance=200.0, sun_elevation_deg=20.0 + 5.0 * i, sun_azimuth_deg=30.0 * i)
            photo, view = analytic_probe_photo(sky, a.size, 20.0, seed=i)
            write_image(str(src / f"ball{i:03d}.exr"), np.asarray(photo.linear))
            circle = view.circle
        env = dict(os.environ, XDG_CACHE_HOME=str(tmp / "cache"))
        flags = ["--size", str(a.face), "--fov", "20", "--sphere", ",".join(f"{v:.4f}" for v in circle)]
        warm = _cli(["fit", str(src / "ball000.exr"), "--out", str(tmp / "warm.exr"), *flags], env)
        separate = [_cli(["fit", str(src / f"ball{i:03d}.exr"), "--out", str(tmp / f"s{i}.exr"), *flags], env)
                    for i in range(a.photos)]
        batch = _cli(["fit", "--batch", str(src), "--out-dir", str(tmp / "batch"), *flags], env)
    total_sep = float(sum(separate))
    res = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "load_avg": os.getloadavg()},
        "photos": a.photos, "photo_px": a.size, "face": a.face,
        "warm_up_call_s": warm, "separate_calls_s": separate, "separate_total_s": total_sep,
        "batch_s": batch, "speedup": total_sep / batch,
    }
    print(f"{a.photos} photos of {a.size}^2, face {a.face} (compile cache warmed by one call: {warm:.1f} s)")
    print(f"  separate fit calls : {total_sep:7.1f} s  ({total_sep / a.photos:.1f} s/photo)")
    print(f"  one fit --batch    : {batch:7.1f} s  ({batch / a.photos:.1f} s/photo)")
    print(f"  speedup            : {total_sep / batch:7.2f}x")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_fit_batch.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'bench_fit_batch.json'}")


if __name__ == "__main__":
    main()
