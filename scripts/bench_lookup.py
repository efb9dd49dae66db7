#!/usr/bin/env python
"""Benchmark of environment-map lookups.

Measures, in one run on this machine's CPU (its model and SIMD flags are recorded):
lookups per second for random unit directions (fixed seed) on a cube map (6 x 256^2
RGB) and a lat-long map (1024 x 512 RGB), made from a real HDR map
(``rooitou_park_1k.hdr``; the procedural sky when the data are absent): envmap_jax's
nearest, seamless bilinear and level-of-detail lookups, forward and gradient (w.r.t. the
map and w.r.t. the directions, separately), all jitted, on the plain maps and on their
prepared forms (``PaddedCube``, ``PaddedLatLong``: the border built once); beside them a
plain vectorised numpy implementation (cube face selection + bilinear without seams;
lat-long bilinear) and, when importable, drjit's LLVM ``Texture2f`` (lat-long lookup from
directions and from ready-made uv). Times are the median of >= 5 repeats after a warm-up
call; every timed call ends with ``block_until_ready`` (JAX) or ``dr.eval`` +
``dr.sync_thread`` (drjit) on the full result; JAX compile time is listed separately.
Accuracy: max abs / max rel error against the float64 numpy references of
``tests/helpers.py`` (seamless padded faces for the cube, pole rows and longitude wrap for
the lat-long). In a full run the JAX rows are measured a second time in a child process
with ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=`` (YNNPACK fusions off).

Conversions are benchmarked in ``scripts/bench_convert.py``.

Usage: ``python scripts/bench_lookup.py [--quick] [--out notebooks/results/]``. ``--quick``
(64k directions, small maps, < 60 s) is the CI smoke test. Writes ``bench_lookup.json``
and ``bench_lookup.png`` into ``--out`` and prints markdown tables.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
DATA_MAP = REPO.parent / "shared" / "data" / "envmaps" / "polyhaven_1k" / "rooitou_park_1k.hdr"
YNN_OFF_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
SEED = 20240607

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from envmap_jax.maps import (  # noqa: E402
    CubeMap, LatLong, lookup, lookup_lod, mipmap, pad_cube, pad_latlong, procedural_sky, to_cube,
)
from helpers import (  # noqa: E402  (tests/helpers.py: float64 references shared with the tests)
    np_cube_bilinear64, np_face_st, np_latlong_bilinear64, np_latlong_uv, np_padded_faces64,
)


# ======================================================================================
# Timing


def _median_times(call, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), [float(t) for t in times]


def time_jax(fn, args, repeats):
    """Compile ``jax.jit(fn)`` for ``args`` (timed apart), warm up, then time ``repeats`` calls."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up
    median, times = _median_times(lambda: jax.block_until_ready(compiled(*args)), repeats)
    return {"compile_s": compile_s, "median_s": median, "times_s": times}, out


def time_py(fn, repeats):
    """First call (timed apart as 'setup'), then the median of ``repeats`` calls."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    median, times = _median_times(fn, repeats)
    return {"first_call_s": first, "median_s": median, "times_s": times}, out


# float64 references: tests/helpers.py (shared with the tests)

def np_lod64(levels64, d, lod):
    """Trilinear (seamless bilinear per level, linear between levels) reference, float64."""
    d = np.asarray(d, np.float64)
    face, s, t = np_face_st(d)
    nl = len(levels64)
    lod = np.clip(np.asarray(lod, np.float64), 0.0, nl - 1.0)
    l0 = np.clip(np.floor(lod), 0, max(nl - 2, 0)).astype(np.int64)
    l1 = np.minimum(l0 + 1, nl - 1)
    frac = (lod - l0)[..., None]
    out = np.zeros(d.shape[:-1] + (levels64[0][1],), np.float64)
    for lv, (flat, _c, size) in enumerate(levels64):
        for sel, wgt in ((l0 == lv, 1.0 - frac), (l1 == lv, frac)):
            if sel.any():
                out[sel] += wgt[sel] * np_cube_bilinear64(flat, size, face[sel], s[sel], t[sel])
    return out



# ======================================================================================
# Plain numpy float32 lookups (the "numpy" peer: no seams, no pole handling)


def numpy_cube_bilinear(faces, d):
    """Face selection + bilinear clamped inside the face (no seams), float32 numpy."""
    size, chans = faces.shape[1], faces.shape[3]
    face, s, t = np_face_st(d)
    x = s * np.float32(size) - np.float32(0.5)
    y = t * np.float32(size) - np.float32(0.5)
    x0f, y0f = np.floor(x), np.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0 = np.clip(x0f.astype(np.int64), 0, size - 1)
    y0 = np.clip(y0f.astype(np.int64), 0, size - 1)
    x1 = np.minimum(x0 + 1, size - 1)
    y1 = np.minimum(y0 + 1, size - 1)
    flat = faces.reshape(-1, chans)
    row0, row1 = (face * size + y0) * size, (face * size + y1) * size
    top = flat[row0 + x0] * (1 - fx) + flat[row0 + x1] * fx
    bot = flat[row1 + x0] * (1 - fx) + flat[row1 + x1] * fx
    return top * (1 - fy) + bot * fy


def numpy_latlong_bilinear(img, d):
    """Lat-long bilinear, wrap in longitude, rows clamped (no pole handling), float32 numpy."""
    h, w, c = img.shape
    u = np.arctan2(d[:, 0], -d[:, 2]) * np.float32(0.5 / np.pi)
    u = np.where(u < 0, u + np.float32(1.0), u)
    v = np.arccos(np.clip(d[:, 1], -1, 1)) * np.float32(1.0 / np.pi)
    x = u * np.float32(w) - np.float32(0.5)
    y = v * np.float32(h) - np.float32(0.5)
    x0f, y0f = np.floor(x), np.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0 = x0f.astype(np.int64) % w
    x1 = (x0 + 1) % w
    y0 = np.clip(y0f.astype(np.int64), 0, h - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    flat = img.reshape(-1, c)
    top = flat[y0 * w + x0] * (1 - fx) + flat[y0 * w + x1] * fx
    bot = flat[y1 * w + x0] * (1 - fx) + flat[y1 * w + x1] * fx
    return top * (1 - fy) + bot * fy


# ======================================================================================
# Data


def _latlong_area_downsample(img, factor):
    """Solid-angle-weighted block mean of a lat-long image (exact for the row weights)."""
    h, w, c = img.shape
    cth = np.cos(np.pi * np.arange(h + 1) / h)
    wr = (cth[:-1] - cth[1:])[:, None, None]
    num = (img * wr).reshape(h // factor, factor, w // factor, factor, c).sum(axis=(1, 3))
    den = np.broadcast_to(wr, (h, w, 1)).reshape(h // factor, factor, w // factor, factor, 1).sum(axis=(1, 3))
    return (num / den).astype(np.float32)


def load_maps(quick):
    """Source lat-long maps {name: float32 (H, W, 3)}: the real map (if present) and the sky."""
    height = 128 if quick else 512
    maps, notes = {}, []
    if DATA_MAP.exists():
        from envmap_jax.io import read_envmap

        img = np.asarray(read_envmap(DATA_MAP).image, np.float32)[..., :3]
        if img.shape[0] != height:
            img = _latlong_area_downsample(img, img.shape[0] // height)
        maps["rooitou_park"] = img
    else:
        notes.append(f"real map absent ({DATA_MAP}); only the procedural sky is used")
    maps["procedural_sky"] = np.asarray(procedural_sky(height, kind="latlong").image, np.float32)
    return maps, notes


def random_inputs(n, num_levels):
    rng = np.random.default_rng(SEED)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    lod = rng.uniform(0.0, num_levels - 1.0, size=n).astype(np.float32)
    cot = rng.uniform(0.0, 1.0, size=(n, 3)).astype(np.float32)
    return d, lod, cot


def _errors(got, ref, scale):
    """max |err| and max |err| / max(|ref|, 1e-3 * mean|map|) over all lookups and channels."""
    err = np.abs(np.asarray(got, np.float64) - ref)
    rel = err / np.maximum(np.abs(ref), 1e-3 * scale)
    return {"max_abs_err": float(err.max()), "max_rel_err": float(rel.max())}


# ======================================================================================
# Part 1: lookups


def bench_jax_lookups(lat_img, cube_faces, d_np, lod_np, cot_np, repeats, refs, scales, tag=""):
    """All jitted JAX rows. ``refs``: float64 references by key (None: no accuracy)."""
    rows = []
    n = d_np.shape[0]
    d, lod, cot = jnp.asarray(d_np), jnp.asarray(lod_np), jnp.asarray(cot_np)
    cube = CubeMap(jnp.asarray(cube_faces))
    ll = LatLong(jnp.asarray(lat_img))
    mip = mipmap(cube)
    size = cube.size

    def loss(f):
        return lambda env, dirs, c: jnp.vdot(f(env, dirs), c)

    def add(mapname, method, kind, fn, args, ref_key=None, note=""):
        timing, out = time_jax(fn, args, repeats)
        row = {"map": mapname, "impl": "envmap_jax" + tag, "method": method, "kind": kind,
               "n": n, **timing, "mlookups_per_s": n / timing["median_s"] / 1e6, "note": note}
        if ref_key is not None and refs is not None and kind == "forward":
            row.update(_errors(out, refs[ref_key], scales[mapname]))
            if method == "nearest":
                row["texel_mismatches"] = int(np.any(np.asarray(out) != refs[ref_key], axis=-1).sum())
        rows.append(row)
        print(f"  {row['impl']:>24s} {mapname:8s} {method:28s} {kind:10s} "
              f"{row['mlookups_per_s']:8.2f} M/s  (compile {row['compile_s']:.2f} s)", flush=True)
        return row

    lk = {f: (lambda env, dirs, f=f: lookup(env, dirs, filter=f)) for f in ("nearest", "bilinear")}
    lod_fn = lambda m, dirs: lookup_lod(m, dirs, lod)  # noqa: E731
    cm = f"cube 6x{size}^2"
    lm = f"latlong {ll.width}x{ll.height}"
    add(cm, "nearest", "forward", lk["nearest"], (cube, d), "cube_nearest")
    add(cm, "nearest", "grad map", jax.grad(loss(lk["nearest"])), (cube, d, cot))
    add(cm, "bilinear (seamless)", "forward", lk["bilinear"], (cube, d), "cube_bilinear")
    add(cm, "bilinear (seamless)", "grad map", jax.grad(loss(lk["bilinear"])), (cube, d, cot))
    add(cm, "bilinear (seamless)", "grad dirs", jax.grad(loss(lk["bilinear"]), argnums=1), (cube, d, cot))
    add(cm, "lod (trilinear, mip chain)", "forward", lod_fn, (mip, d), "cube_lod")
    add(cm, "lod (trilinear, mip chain)", "grad map", jax.grad(loss(lod_fn)), (mip, d, cot),
        note="w.r.t. all mip levels")
    add(cm, "lod (trilinear, mip chain)", "grad dirs", jax.grad(loss(lod_fn), argnums=1), (mip, d, cot))
    add(lm, "nearest", "forward", lk["nearest"], (ll, d), "ll_nearest")
    add(lm, "nearest", "grad map", jax.grad(loss(lk["nearest"])), (ll, d, cot))
    add(lm, "bilinear (seamless)", "forward", lk["bilinear"], (ll, d), "ll_bilinear")
    add(lm, "bilinear (seamless)", "grad map", jax.grad(loss(lk["bilinear"])), (ll, d, cot))
    add(lm, "bilinear (seamless)", "grad dirs", jax.grad(loss(lk["bilinear"]), argnums=1), (ll, d, cot))

    pc, pl = pad_cube(cube), pad_latlong(ll)
    add(cm, "bilinear, PaddedCube", "forward", lk["bilinear"], (pc, d), "cube_bilinear",
        note="border built once (pad_cube), outside the timed call")
    add(cm, "bilinear, PaddedCube", "grad map", jax.grad(loss(lk["bilinear"])), (pc, d, cot),
        note="w.r.t. the padded faces")
    add(cm, "bilinear, PaddedCube", "grad dirs", jax.grad(loss(lk["bilinear"]), argnums=1), (pc, d, cot))
    add(lm, "bilinear, PaddedLatLong", "forward", lk["bilinear"], (pl, d), "ll_bilinear",
        note="pole rows built once (pad_latlong), outside the timed call")
    add(lm, "bilinear, PaddedLatLong", "grad dirs", jax.grad(loss(lk["bilinear"]), argnums=1), (pl, d, cot))
    return rows


def bench_numpy(lat_img, cube_faces, d, repeats, refs, scales):
    rows = []
    n = d.shape[0]
    size = cube_faces.shape[1]
    h, w = lat_img.shape[:2]
    for mapname, fn, key in (
        (f"cube 6x{size}^2", lambda: numpy_cube_bilinear(cube_faces, d), "cube_bilinear"),
        (f"latlong {w}x{h}", lambda: numpy_latlong_bilinear(lat_img, d), "ll_bilinear"),
    ):
        timing, out = time_py(fn, repeats)
        row = {"map": mapname, "impl": "numpy", "method": "bilinear (no seams/poles)", "kind": "forward",
               "n": n, **timing, "mlookups_per_s": n / timing["median_s"] / 1e6,
               "note": "single thread; error = seams (cube) / poles (lat-long) by design",
               **_errors(out, refs[key], scales[mapname])}
        rows.append(row)
        print(f"  {'numpy':>24s} {mapname:8s} {row['method']:28s} forward    {row['mlookups_per_s']:8.2f} M/s", flush=True)
    return rows


def bench_drjit(lat_img, d, repeats, refs, scales):
    """drjit LLVM Texture2f lat-long lookups; returns (rows, status string)."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        for cand in ("/usr/lib/llvm-19/lib/libLLVM.so.1", "/usr/lib/llvm-19/lib/libLLVM.so"):
            if os.path.exists(cand):
                os.environ["DRJIT_LIBLLVM_PATH"] = cand
                break
    try:
        import drjit as dr
        from drjit.llvm import Array2f, Float, TensorXf, Texture2f

        tex = Texture2f(TensorXf(np.ascontiguousarray(lat_img)), filter_mode=dr.FilterMode.Linear,
                        wrap_mode=dr.WrapMode.Repeat)
        x, y, z = Float(d[:, 0]), Float(d[:, 1]), Float(d[:, 2])
        u_np, v_np = np_latlong_uv(d.astype(np.float64))
        uu, vv = Float(u_np.astype(np.float32)), Float(v_np.astype(np.float32))
        dr.eval(x, y, z, uu, vv)
        dr.sync_thread()

        def from_dirs():
            u = dr.atan2(x, -z) * (0.5 / dr.pi)
            u = dr.select(u < 0, u + 1.0, u)
            v = dr.acos(dr.clip(y, -1.0, 1.0)) * (1.0 / dr.pi)
            out = tex.eval(Array2f(u, v))
            dr.eval(out)  # all three channels
            dr.sync_thread()
            return out

        def from_uv():
            out = tex.eval(Array2f(uu, vv))
            dr.eval(out)
            dr.sync_thread()
            return out

        status = f"drjit {dr.__version__} LLVM backend, {dr.thread_count()} threads"
    except Exception as exc:  # noqa: BLE001 - report any failure instead of failing the run
        return [], f"drjit unavailable: {type(exc).__name__}: {exc}"
    rows = []
    h, w = lat_img.shape[:2]
    mapname = f"latlong {w}x{h}"
    for method, fn in (("Texture2f from dirs", from_dirs), ("Texture2f from uv", from_uv)):
        try:
            timing, out = time_py(fn, repeats)
        except Exception as exc:  # noqa: BLE001
            return rows, f"drjit failed while running: {type(exc).__name__}: {exc}"
        got = np.stack([np.asarray(c) for c in out], axis=-1)
        row = {"map": mapname, "impl": "drjit", "method": method, "kind": "forward", "n": d.shape[0],
               **timing, "mlookups_per_s": d.shape[0] / timing["median_s"] / 1e6,
               "note": "wrap=Repeat in u and v (so no pole blending); first call = kernel compile",
               **_errors(got, refs["ll_bilinear"], scales[mapname])}
        rows.append(row)
        print(f"  {'drjit':>24s} {mapname:8s} {method:28s} forward    {row['mlookups_per_s']:8.2f} M/s", flush=True)
    return rows, status


def lookup_references(lat_img, cube_faces, mip, d, lod):
    d64 = d.astype(np.float64)
    size = cube_faces.shape[1]
    face, s, t = np_face_st(d64)
    flat_faces = np.asarray(cube_faces, np.float64).reshape(-1, cube_faces.shape[3])
    i = np.clip(np.floor(t * size), 0, size - 1).astype(np.int64)
    j = np.clip(np.floor(s * size), 0, size - 1).astype(np.int64)
    h, w = lat_img.shape[:2]
    u, v = np_latlong_uv(d64)
    li = np.clip(np.floor(v * h), 0, h - 1).astype(np.int64)
    lj = np.clip(np.floor(u * w), 0, w - 1).astype(np.int64)
    levels64 = []
    for lv in mip.levels:
        flat = np_padded_faces64(np.asarray(lv.faces))
        levels64.append((flat, flat.shape[1], lv.size))
    return {
        "cube_nearest": flat_faces[(face * size + i) * size + j],
        "cube_bilinear": np_cube_bilinear64(np_padded_faces64(cube_faces), size, face, s, t),
        "cube_lod": np_lod64(levels64, d64, lod),
        "ll_nearest": np.asarray(lat_img, np.float64)[li, lj],
        "ll_bilinear": np_latlong_bilinear64(np.asarray(lat_img, np.float64), d64),
    }


def run_child_ynn_off(args):
    """Measure the JAX rows again in a child process with YNNPACK fusions off."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "child.json"
        env = dict(os.environ)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + YNN_OFF_FLAG).strip()
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_child-json", str(out)]
        if args.quick:
            cmd.append("--quick")
        print(f"  child process with XLA_FLAGS={env['XLA_FLAGS']!r} ...", flush=True)
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0 or not out.exists():
            return [], f"child failed (rc {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}"
        sys.stdout.write(proc.stdout)
        return json.loads(out.read_text()), "ok"


# ======================================================================================
# Report


def _fmt(x, spec):
    return "—" if x is None else format(x, spec)


def lookup_table(rows):
    out = ["| map | impl | method | kind | M lookups/s | median ms | compile s | max abs err | max rel err | note |",
           "|---|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        note = r.get("note", "")
        if "texel_mismatches" in r:
            note = (note + "; " if note else "") + f"{r['texel_mismatches']} texel picks differ from float64"
        out.append(f"| {r['map']} | {r['impl']} | {r['method']} | {r['kind']} | {r['mlookups_per_s']:.2f} | "
                   f"{r['median_s'] * 1e3:.1f} | {_fmt(r.get('compile_s'), '.2f')} | {_fmt(r.get('max_abs_err'), '.2e')} | "
                   f"{_fmt(r.get('max_rel_err'), '.2e')} | {note} |")
    return "\n".join(out)


def _find(rows, **kw):
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def evaluate_targets(lrows, cube_name, ll_name):
    t = []
    dj = _find(lrows, impl="drjit", method="Texture2f from dirs")
    for mapname, prepared in ((cube_name, "bilinear, PaddedCube"), (ll_name, "bilinear, PaddedLatLong")):
        for method in ("bilinear (seamless)", prepared):
            ours = _find(lrows, impl="envmap_jax", map=mapname, method=method, kind="forward")
            if ours and dj:
                t.append({"target": f"{method} on {mapname} >= drjit lat-long from dirs",
                          "measured": f"{ours['mlookups_per_s']:.1f} vs {dj['mlookups_per_s']:.1f} M/s",
                          "met": ours["mlookups_per_s"] >= dj["mlookups_per_s"]})
        for kind in ("grad map", "grad dirs"):
            for method in ("bilinear (seamless)", "lod (trilinear, mip chain)", prepared):
                fwd = _find(lrows, impl="envmap_jax", map=mapname, method=method, kind="forward")
                grd = _find(lrows, impl="envmap_jax", map=mapname, method=method, kind=kind)
                if fwd and grd:
                    ratio = grd["median_s"] / fwd["median_s"]
                    t.append({"target": f"{method} {kind} <= 2x forward ({mapname})",
                              "measured": f"{ratio:.2f}x", "met": ratio <= 2.0})
    return t


def cpu_info():
    """CPU model and the SIMD flags that matter for gathers and vector maths (/proc/cpuinfo)."""
    model, flags = platform.processor() or platform.machine(), []
    try:
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            if line.startswith("model name") and model in ("", platform.machine(), platform.processor()):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                flags = [f for f in ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512vl", "avx512bw",
                                     "avx512_vnni", "avx512_bf16", "amx_tile") if f in have]
                break
    except OSError:
        pass
    return {"model": model, "simd_flags": flags}


def plot(lrows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1, figsize=(10, 8))
    fw = [r for r in lrows if r["kind"] == "forward" or "grad" in r["kind"]]
    labels = [f"{r['impl']} | {r['map'].split()[0]} | {r['method']} | {r['kind']}" for r in fw]
    colours = {"envmap_jax": "tab:blue", "numpy": "tab:gray", "drjit": "tab:red"}
    ax.barh(range(len(fw)), [r["mlookups_per_s"] for r in fw],
            color=[colours.get(r["impl"].split(" ")[0], "tab:cyan") for r in fw])
    ax.set_yticks(range(len(fw)), labels, fontsize=6)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("million lookups / s (log)")
    ax.set_title("Lookups (1 CPU run, median of repeats)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ======================================================================================


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small CI smoke run (64k directions, small maps, < 60 s)")
    ap.add_argument("--out", default=str(REPO / "notebooks" / "results"), help="output folder (default notebooks/results/)")
    ap.add_argument("--no-ynn-child", action="store_true", help="skip the YNNPACK-off child measurement")
    ap.add_argument("--_child-json", dest="child_json", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = (1 << 16) if args.quick else (1 << 20)
    repeats = 5 if args.quick else 7
    cube_size = 32 if args.quick else 256
    load_start = os.getloadavg()

    maps, notes = load_maps(args.quick)
    name = "rooitou_park" if "rooitou_park" in maps else "procedural_sky"
    lat_img = maps[name]
    cube_faces = np.asarray(to_cube(LatLong(jnp.asarray(lat_img)), cube_size).faces)
    mip = mipmap(CubeMap(jnp.asarray(cube_faces)))
    d, lod, cot = random_inputs(n, mip.num_levels)
    cube_name = f"cube 6x{cube_size}^2"
    ll_name = f"latlong {lat_img.shape[1]}x{lat_img.shape[0]}"

    if args.child_json:  # child: JAX rows only, no accuracy
        rows = bench_jax_lookups(lat_img, cube_faces, d, lod, cot, repeats, None, None, tag=" [ynn off]")
        Path(args.child_json).write_text(json.dumps(rows))
        return 0

    print(f"# bench_lookup ({'quick' if args.quick else 'full'}): {n} directions, map '{name}', "
          f"{os.cpu_count()} CPUs, load avg {load_start[0]:.1f}", flush=True)
    scales = {cube_name: float(np.mean(np.abs(cube_faces))), ll_name: float(np.mean(np.abs(lat_img)))}
    t0 = time.perf_counter()
    refs = lookup_references(lat_img, cube_faces, mip, d, lod)
    print(f"  float64 references: {time.perf_counter() - t0:.1f} s", flush=True)

    lrows = bench_jax_lookups(lat_img, cube_faces, d, lod, cot, repeats, refs, scales)
    lrows += bench_numpy(lat_img, cube_faces, d, repeats, refs, scales)
    drows, drjit_status = bench_drjit(lat_img, d, repeats, refs, scales)
    lrows += drows
    print(f"  {drjit_status}", flush=True)
    ynn_status = "skipped"
    if not args.quick and not args.no_ynn_child:
        crow, ynn_status = run_child_ynn_off(args)
        lrows += crow

    targets = evaluate_targets(lrows, cube_name, ll_name)
    cpu = cpu_info()
    print(f"\n## Lookups ({cpu['model']}; SIMD {' '.join(cpu['simd_flags'])})\n\n" + lookup_table(lrows))
    print("\n## Targets\n")
    for t in targets:
        print(f"- [{'x' if t['met'] else ' '}] {t['target']}: {t['measured']}")
    print(f"\n- {drjit_status}\n- ynn-off child: {ynn_status}")
    for note in notes:
        print(f"- {note}")

    load_end = os.getloadavg()
    meta = {
        "mode": "quick" if args.quick else "full", "n_directions": n, "repeats": repeats, "seed": SEED,
        "lookup_map": name, "cube_size": cube_size, "latlong_shape": list(lat_img.shape),
        "cpu": cpu["model"], "cpu_simd_flags": cpu["simd_flags"], "cpu_count": os.cpu_count(),
        "load_avg_start": load_start, "load_avg_end": load_end, "python": sys.version.split()[0],
        "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "drjit": drjit_status,
        "ynn_off_child": ynn_status, "notes": notes, "wall_s": time.perf_counter() - t_start,
        "accuracy_definition": "max |ours - float64 ref| and max of that / max(|ref|, 1e-3 mean|map|)",
    }
    result = {"meta": meta, "lookups": lrows, "targets": targets}
    (out_dir / "bench_lookup.json").write_text(json.dumps(result, indent=1))
    plot(lrows, out_dir / "bench_lookup.png")
    print(f"\nwrote {out_dir / 'bench_lookup.json'} and {out_dir / 'bench_lookup.png'} "
          f"({time.perf_counter() - t_start:.0f} s; load avg {load_end[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
