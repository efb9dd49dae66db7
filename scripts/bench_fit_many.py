"""Throughput of ``fit_probes`` (one compiled program per group, vmapped) against one
``fit_probe`` call per photo, both in one process.

N synthetic HDR photos of a chrome ball seen orthographically (the analytic procedural sky
with a broad lamp whose direction changes per photo; balls of slightly different sizes and
places, all on one canonical radius) are fitted four ways:

* ``fixed``: face and prior weight given -- ``fit_probes`` against N ``fit_probe`` calls at
  the same face and weight (what one program buys: a vmapped solve instead of N solves);
* ``auto``: both chosen from the data -- ``fit_probes`` (chosen on ``--choose-from``
  representatives, module doc of ``envmap_jax.inverse.batch``) against N ``fit_probe``
  calls (each its own GCV face search and discrepancy weight).

Each is timed twice in the same process: ``first`` includes the compilations (no
persistent compile cache), ``again`` reuses them. ``fit_probe`` runs with
``uncertainty=False`` (``fit_probes`` computes none).

Usage: ``python scripts/bench_fit_many.py [--photos N] [--size PX] [--face S] [--mesh]``;
writes ``notebooks/results/bench_fit_many.json`` and prints a table. ``--mesh`` shards
``fit_probes`` over every JAX device (``batch_mesh()``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import jax  # noqa: E402

from envmap_jax.inverse import batch_mesh, fit_probe, fit_probes  # noqa: E402
from envmap_jax.maps.procedural import DiscLight, ProceduralSky  # noqa: E402
from helpers import orthographic_probe_photo  # noqa: E402


def scene(i: int) -> ProceduralSky:
    d = np.array([np.sin(0.5 * i), 0.6, np.cos(0.5 * i)])
    return ProceduralSky(np.array([0.3, 0.5, 1.0]), np.array([1.0, 1.05, 1.1]), np.array([0.25, 0.2, 0.15]),
                         (DiscLight(d / np.linalg.norm(d), 20.0, np.array([3.0, 2.5, 2.0])),))


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--photos", type=int, default=8)
    ap.add_argument("--size", type=int, default=96, help="photo size in pixels")
    ap.add_argument("--face", type=int, default=16, help="the face of the fixed comparison")
    ap.add_argument("--prior-weight", type=float, default=1.0, help="the weight of the fixed comparison")
    ap.add_argument("--choose-from", type=int, default=3)
    ap.add_argument("--mesh", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "notebooks" / "results"))
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    half = a.size / 2.0
    circles = [(half + rng.uniform(-1.5, 1.5), half + rng.uniform(-1.5, 1.5), half - 2.0 - rng.uniform(0.0, 1.0))
               for _ in range(a.photos)]
    photos = [orthographic_probe_photo(scene(i), a.size, a.size, c, seed=i) for i, c in enumerate(circles)]
    mesh = batch_mesh() if a.mesh else None
    warnings.simplefilter("ignore")

    def many(**kw):
        return fit_probes(photos, spheres=circles, mesh=mesh, choose_from=a.choose_from, **kw)

    def loop(**kw):
        return [fit_probe(p, sphere=c, orthographic=True, uncertainty=False, **kw) for p, c in zip(photos, circles)]

    fixed = {"size": a.face, "prior_weight": a.prior_weight}
    rows = {}
    for name, kw in (("fixed", fixed), ("auto", {})):
        t_many1, fit = timed(lambda: many(**kw))
        t_many2, fit2 = timed(lambda: many(**kw))
        t_loop1, res = timed(lambda: loop(**kw))
        t_loop2, _ = timed(lambda: loop(**kw))
        g = fit.groups[0]
        rows[name] = {
            "fit_probes_first_s": t_many1, "fit_probes_again_s": t_many2,
            "fit_probe_loop_first_s": t_loop1, "fit_probe_loop_again_s": t_loop2,
            "speedup_again": t_loop2 / t_many2,
            "groups": len(fit.groups), "group_face": g.face.size, "group_prior_weight": g.prior_weight.value,
            "group_time_s_first": g.time_s, "group_time_s_again": fit2.groups[0].time_s,
            "fit_probes_chi2_per_datum": fit.chi2_per_datum.tolist(),
            "fit_probe_faces": [r.report.face.size for r in res],
            "fit_probe_prior_weights": [r.report.prior_weight.value for r in res],
            "fit_probe_chi2_per_datum": [r.report.residual.chi2_per_datum for r in res],
        }
    res = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "load_avg": os.getloadavg(), "devices": [str(d) for d in jax.devices()], "mesh": bool(a.mesh)},
        "photos": a.photos, "photo_px": a.size, "canonical_radius": fit.groups[0].radius,
        "choose_from": a.choose_from, "fixed": fixed, "results": rows,
    }
    print(f"{a.photos} photos of {a.size}^2 (canonical ball radius {fit.groups[0].radius} px), one process")
    print(f"{'':26s} {'first (compile)':>16s} {'again':>10s} {'per photo':>10s}")
    for name, r in rows.items():
        label = f"face {a.face}, weight {a.prior_weight:g}" if name == "fixed" else (
            f"chosen (face {r['group_face']}, weight {r['group_prior_weight']:.3g})")
        print(f"{name}: {label}")
        for who, k in (("fit_probes", "fit_probes"), (f"{a.photos} x fit_probe", "fit_probe_loop")):
            t1, t2 = r[f"{k}_first_s"], r[f"{k}_again_s"]
            print(f"  {who:24s} {t1:14.1f} s {t2:8.1f} s {t2 / a.photos:8.2f} s")
        print(f"  {'speedup (again)':24s} {r['speedup_again']:25.2f}x")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_fit_many.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'bench_fit_many.json'}")


if __name__ == "__main__":
    main()
