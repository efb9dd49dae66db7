#!/usr/bin/env python
"""Numerical stability on the hard cases: values and gradients, float32 against float64.

    .venv/bin/python scripts/stability_report.py [--quick] [--out results]

For each case it evaluates the function and its gradient (w.r.t. the map and w.r.t. the
directions or material parameter) in float32, counts NaN/Inf, and compares the float32
value with the same computation in float64 (jax x64) as the reference: the largest
relative error over the case's inputs. Prints a markdown table; writes
notebooks/results/stability.json.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envmap_jax as E  # noqa: E402
from envmap_jax.maps import cubemap as C  # noqa: E402


def _edge_corner_dirs() -> np.ndarray:
    pts = []
    for a, b in itertools.combinations(range(3), 2):
        c = 3 - a - b
        for sa, sb in itertools.product((-1.0, 1.0), repeat=2):
            for t in (-0.5, 0.0, 0.7):
                p = np.zeros(3)
                p[a], p[b], p[c] = sa, sb, t
                pts.append(p)
    pts += [np.array(s) for s in itertools.product((-1.0, 1.0), repeat=3)]
    return np.array(pts)


def _pole_seam_dirs() -> np.ndarray:
    return np.array([[0, 1, 0], [0, -1, 0], [0, 0, -1], [1e-7, 0.5, -1], [-1e-7, 0.5, -1], [1e-8, 1, 0], [0, 0, 1.0]])


def _sun_cube(size: int, dtype) -> E.CubeMap:
    faces = np.full((6, size, size, 3), 0.5)
    faces[4, size // 2, size // 2] = 3e5  # a one-texel sun of 3e5 on +Z
    return E.CubeMap(jnp.asarray(faces, dtype))


def _check(name, f, args, argnums=(0,)):
    """f(*args) -> array. float32 vs float64 value, NaN/Inf in value and gradient."""
    row = {"case": name}
    v32 = np.asarray(f(*args), np.float64)
    try:
        with jax.enable_x64(True):
            args64 = jax.tree_util.tree_map(
                lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, args)
            v64 = np.asarray(f(*args64), np.float64)
    except Exception as e:  # noqa: BLE001 - a stage that is float32-only is reported, not fatal
        v64 = None
        row["note"] = f"no float64 run: {type(e).__name__}"
    g = jax.grad(lambda *a: jnp.sum(f(*a)), argnums=argnums)(*args)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(g)]
    row["value_nonfinite"] = int((~np.isfinite(v32)).sum())
    row["grad_nonfinite"] = int(sum((~np.isfinite(x)).sum() for x in leaves))
    if v64 is not None:
        scale = np.maximum(np.abs(v64), 1e-6 * max(1.0, float(np.abs(v64).max())))
        row["max_rel_err_f32_vs_f64"] = float(np.max(np.abs(v32 - v64) / scale))
    row["n"] = int(v32.size)
    return row


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="notebooks/results")
    a = ap.parse_args()
    t0 = time.perf_counter()
    size = 8 if a.quick else 32
    rows = []
    rng = np.random.default_rng(0)
    cube = E.CubeMap(jnp.asarray(rng.uniform(0.1, 1.0, (6, size, size, 3)), jnp.float32))
    ll = E.LatLong(jnp.asarray(rng.uniform(0.1, 1.0, (size, 2 * size, 3)), jnp.float32))
    mip = E.mipmap(cube)
    ec = jnp.asarray(_edge_corner_dirs(), jnp.float32)
    ps = jnp.asarray(_pole_seam_dirs(), jnp.float32)
    zero = jnp.zeros((2, 3), jnp.float32)

    rows.append(_check("cube bilinear: 12 edges + 8 corners (map, dirs)", lambda c, d: E.lookup(c, d), (cube, ec), (0, 1)))
    rows.append(_check("cube nearest: edges + corners (map)", lambda c, d: E.lookup(c, d, "nearest"), (cube, ec)))
    rows.append(_check("cube lod 1.5: edges + corners (map, dirs)", lambda m, d: E.lookup_lod(m, d, 1.5), (mip, ec), (0, 1)))
    rows.append(_check("cube bilinear: zero vectors (map, dirs)", lambda c, d: E.lookup(c, d), (cube, zero), (0, 1)))
    rows.append(_check("lat-long: poles + seam (map, dirs)", lambda e, d: E.lookup(e, d), (ll, ps), (0, 1)))
    rows.append(_check("lat-long: zero vectors (map, dirs)", lambda e, d: E.lookup(e, d), (ll, zero), (0, 1)))
    # lengths 1e-30 (exact gradient, ~1e30) and float32 denormals (flushed to zero by XLA's CPU)
    tiny = jnp.asarray(np.array([[0.31, -0.47, 0.83], [0.9, 0.2, -0.35], [0, 1, 0]]) * 1e-30, jnp.float32)
    denormal = jnp.asarray(np.array([[1.0, 0, 0], [0, -1.0, 0], [0.3, 0.3, 0.3]]) * 1e-40, jnp.float32)
    for nm, env in (("cube", cube), ("lat-long", ll)):
        rows.append(_check(f"{nm} bilinear: |d| = 1e-30 (map, dirs)", lambda e, d: E.lookup(e, d), (env, tiny), (0, 1)))
        rows.append(_check(f"{nm} bilinear: denormal directions (map, dirs)", lambda e, d: E.lookup(e, d), (env, denormal), (0, 1)))
    mb = E.to_mirrorball(ll, 2 * size)
    rim = jnp.asarray([[0, 0, -1.0], [1e-4, 0, -1.0], [0.0, 1e-6, -1.0], [0, 0, 1.0]], jnp.float32)
    rows.append(_check("mirror-ball map: rim r = -Z (map, dirs)", lambda e, d: E.lookup(e, d), (mb, rim), (0, 1)))
    rows.append(_check("safe_normalize: zero and tiny vectors", lambda d: E.safe_normalize(d), (jnp.asarray([[0, 0, 0], [1e-30, 0, 0], [3, 4, 0.0]], jnp.float32),)))
    v = jnp.asarray([[0, 0, 1.0]], jnp.float32)
    rows.append(_check("reflect: r = -v (normal perpendicular to v)", lambda n: E.reflect(-v, n), (jnp.asarray([[1.0, 0, 0]], jnp.float32),)))

    sun = _sun_cube(size, jnp.float32)
    normals = jnp.asarray(E.maps.cubemap.texel_directions(4).reshape(-1, 3))
    try:
        from envmap_jax.lighting import irradiance, sh_project

        rows.append(_check("irradiance exact: 3e5 sun (map)", lambda c: irradiance(c, normals, method="exact"), (sun,)))
        rows.append(_check("irradiance SH order 2: 3e5 sun (map)", lambda c: irradiance(c, normals, method="sh", order=2), (sun,)))
        rows.append(_check("SH projection order 8: 3e5 sun (map)", lambda c: sh_project(c, 8), (sun,)))
    except ImportError as e:  # the lighting stage is optional for this report
        rows.append({"case": f"irradiance: not available ({e})"})
    try:
        from envmap_jax.render import look_at, render

        cam = look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0)
        n_px = 16 if a.quick else 48
        rows.append(_check("mirror sphere render incl. rim, 3e5 sun (map)",
                           lambda c: render(c, "sphere", "mirror", cam, n_px, n_px, 4), (sun,)))
        for r in (0.0, 1.0):
            rows.append(_check(f"GGX split-sum sphere, roughness {r:g} (map)",
                               lambda c, r=r: render(c, "sphere", f"ggx:{r}", cam, n_px, n_px, 1), (sun,)))
    except ImportError as e:
        rows.append({"case": f"render: not available ({e})"})

    lines = ["| case | inputs | NaN/Inf in value | NaN/Inf in gradient | max rel. error f32 vs f64 |", "|---|---|---|---|---|"]
    for r in rows:
        if "n" not in r:
            lines.append(f"| {r['case']} | | | | |")
            continue
        err = r.get("max_rel_err_f32_vs_f64")
        err = f"{err:.2e}" if err is not None else r.get("note", "")
        lines.append(f"| {r['case']} | {r['n']} | {r['value_nonfinite']} | {r['grad_nonfinite']} | {err} |")
    print("\n".join(lines))
    bad = [r for r in rows if r.get("value_nonfinite") or r.get("grad_nonfinite")]
    print(f"\n{len(rows)} cases, {len(bad)} with NaN/Inf; {time.perf_counter() - t0:.1f} s")
    out = ROOT / a.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "stability.json").write_text(json.dumps({"rows": rows, "quick": a.quick}, indent=2))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
