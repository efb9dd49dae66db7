#!/usr/bin/env python
"""Benchmark of map conversions: speed and error against a float64 reference, and the
peak memory of converting an 8192 x 4096 lat-long map.

1. Lat-long 1024x512 -> cube 6x256^2 (``rooitou_park_1k.hdr`` when ../shared/data is
   present, and the procedural sky): ``to_cube`` at supersample k = 1, 2, 4 and the
   default, py360convert.e2c (cv2.remap when OpenCV is present) and skylibs'
   ``EnvironmentMap.convertTo("cube")`` when installed: time (median of repeats; the first
   call, with the jit compile, listed apart), mean/max relative error and energy error
   against a float64 reference (area means of the source's bilinear interpolant over each
   target texel, k = 16 sub-texels per side, exact sub-texel solid angles; cached in
   ``--out``). The peers' cube faces are mapped onto ours from their own texel-direction
   formulas and checked on a smooth test map.
2. Bounded memory: in a fresh child process per case, an H x 2H lat-long map (8192 x 4096
   in a full run, 2048 x 1024 with ``--quick``) is made in memory and converted with
   ``to_cube`` and ``to_latlong`` (blocked: ``maps.convert.BLOCK_SAMPLES`` fine samples at a
   time); the child's peak resident memory (``resource.getrusage``, ru_maxrss) is recorded
   beside the bytes of the input and output, with the wall time.

Usage: ``python scripts/bench_convert.py [--quick] [--out notebooks/results/]``. Writes
``bench_convert.json`` and ``bench_convert.png`` and prints markdown tables.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "scripts"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench_lookup import cpu_info, load_maps, time_py  # noqa: E402
from envmap_jax.maps import LatLong, to_cube  # noqa: E402
from envmap_jax.maps import cubemap as _cube  # noqa: E402
from envmap_jax.maps.convert import _auto_supersample  # noqa: E402
from helpers import (  # noqa: E402  (float64 references shared with the tests)
    np_cube_solid_angles, np_face_coords, np_face_dirs, np_face_st, np_latlong_bilinear64, np_uv_to_dir,
)

MEM_LIMIT_BYTES = 4 * 1024**3  # the target: 8k conversions within 4 GB peak


# ======================================================================================
# Lat-long -> cube conversion: time and error


def reference_cube(img, size, k, cache_dir):
    """float64 area means of the bilinear interpolant over each cube texel (k x k sub-texels
    weighted by their exact solid angles), (6, S, S, C); cached by image hash."""
    key = hashlib.sha1(np.ascontiguousarray(img, np.float32).tobytes()).hexdigest()[:16]
    path = Path(cache_dir) / f"bench_convert_ref_{key}_{size}_k{k}.npy"
    if path.exists():
        return np.load(path), True
    img64 = np.asarray(img, np.float64)
    fine = size * k
    omega = np_cube_solid_angles(fine)
    out = np.zeros((6, size, size, img.shape[2]))
    rows = max(1, min(size, (1 << 20) // (fine * k)))  # target rows per chunk (~1M samples)
    for f in range(6):
        dirs = np_face_dirs(fine, f)
        for r0 in range(0, size, rows):
            r1 = min(size, r0 + rows)
            sl = slice(r0 * k, r1 * k)
            vals = np_latlong_bilinear64(img64, dirs[sl].reshape(-1, 3)).reshape((r1 - r0) * k, fine, -1)
            wgt = omega[sl]
            num = (vals * wgt[..., None]).reshape(r1 - r0, k, size, k, -1).sum(axis=(1, 3))
            den = wgt.reshape(r1 - r0, k, size, k).sum(axis=(1, 3))
            out[f, r0:r1] = num / den[..., None]
    np.save(path, out)
    return out, False


def _face_transform(ext_dirs):
    """Our face and the (transpose, flip rows, flip cols) that map an external face image,
    whose texels show directions ``ext_dirs`` (S, S, 3) in our frame, onto it."""
    s_size = ext_dirs.shape[0]
    centre = ext_dirs.reshape(-1, 3).mean(axis=0)
    face = int(np_face_st(centre[None])[0][0])
    s, t = np_face_coords(ext_dirs.astype(np.float64), face)
    # Our column index follows s, our row index follows t; find which external axis
    # each one runs along and in which sense.
    ds_col, ds_row = np.mean(np.diff(s, axis=1)), np.mean(np.diff(s, axis=0))
    transpose = abs(ds_row) > abs(ds_col)
    if transpose:
        s, t = s.T, t.T
    flip_cols = bool(np.mean(np.diff(s, axis=1)) < 0)
    flip_rows = bool(np.mean(np.diff(t, axis=0)) < 0)
    if flip_cols:
        s, t = s[:, ::-1], t[:, ::-1]
    if flip_rows:
        s, t = s[::-1], t[::-1]
    j = np.clip(np.floor(s * s_size), 0, s_size - 1)
    i = np.clip(np.floor(t * s_size), 0, s_size - 1)
    ii, jj = np.meshgrid(np.arange(s_size), np.arange(s_size), indexing="ij")
    match = float(np.mean((i == ii) & (j == jj)))
    return {"face": face, "transpose": bool(transpose), "flip_rows": flip_rows, "flip_cols": flip_cols,
            "texel_match": match}


def _apply_transform(face_img, tr):
    a = np.swapaxes(face_img, 0, 1) if tr["transpose"] else face_img
    if tr["flip_cols"]:
        a = a[:, ::-1]
    if tr["flip_rows"]:
        a = a[::-1]
    return a


def _to_ours(ext_faces, transforms):
    out = [None] * 6
    for img, tr in zip(ext_faces, transforms):
        out[tr["face"]] = _apply_transform(np.asarray(img, np.float64), tr)
    if any(o is None for o in out):
        raise RuntimeError("external faces do not cover all six of ours")
    return np.stack(out)


def py360_faces_dirs(size, h, w):
    """Directions (our frame) that py360convert.e2c's faces F R B L U D show, read from its
    own formulas (xyzcube -> xyz2uv -> uv2coor) and our lat-long convention for the image."""
    from py360convert.utils import uv2coor, xyz2uv, xyzcube

    xyz = xyzcube(size).astype(np.float64)  # (S, 6S, 3): faces side by side
    u, v = xyz2uv(xyz)
    cx, cy = uv2coor(u[..., 0], v[..., 0], h, w)
    d = np_uv_to_dir((cx + 0.5) / w, (cy + 0.5) / h)
    return [d[:, f * size:(f + 1) * size] for f in range(6)]


_SKYLIBS_BLOCKS = (("up", 0, 1), ("left", 1, 0), ("forward", 1, 1), ("right", 1, 2), ("down", 2, 1), ("back", 3, 1))


def skylibs_faces_dirs(size):
    """Directions (our frame) that skylibs' cube cross blocks show: its cube texel directions
    (cube2world), the lat-long (u, v) it samples there (world2latlong), read in our convention."""
    import envmap
    from envmap.projections import world2latlong

    x, y, z, _ = envmap.EnvironmentMap(4 * size, "cube").worldCoordinates()
    u, v = world2latlong(x.astype(np.float64), y.astype(np.float64), z.astype(np.float64))
    d = np_uv_to_dir(u, v)
    return [d[r * size:(r + 1) * size, c * size:(c + 1) * size] for _, r, c in _SKYLIBS_BLOCKS]


def _smooth_map(dirs):
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    return np.stack([1 + 0.5 * x + 0.2 * x * y, 1 + 0.5 * y + 0.2 * y * z, 1 + 0.5 * z + 0.2 * z * x], -1)


def _conv_errors(got, ref, omega):
    got = np.asarray(got, np.float64)
    err = np.abs(got - ref)
    floor = 1e-3 * np.mean(np.abs(ref))
    rel = err / np.maximum(np.abs(ref), floor)
    e_ref = np.einsum("fij,fijc->c", omega, ref)
    e_got = np.einsum("fij,fijc->c", omega, got)
    return {"mean_rel_err": float(rel.mean()), "max_rel_err": float(rel.max()),
            "energy_rel_err": float(np.max(np.abs(e_got - e_ref) / np.abs(e_ref)))}


def bench_conversion(maps, size, k_ref, repeats, cache_dir, quick):
    rows, mappings, notes = [], {}, []
    omega = np.broadcast_to(np_cube_solid_angles(size), (6, size, size))
    ours_dirs = np.stack([np_face_dirs(size, f) for f in range(6)])
    try:
        import py360convert
        from py360convert import utils as p3u

        p360 = f"py360convert {getattr(py360convert, '__version__', '?')}" + (" (cv2.remap)" if p3u.cv2 is not None else " (scipy)")
    except Exception as exc:  # noqa: BLE001
        py360convert, p360 = None, None
        notes.append(f"py360convert unavailable: {exc}")
    try:
        import envmap  # skylibs
    except Exception as exc:  # noqa: BLE001
        envmap = None
        notes.append(f"skylibs unavailable: {exc}")

    for name, img in maps.items():
        h, w = img.shape[:2]
        t0 = time.perf_counter()
        ref, cached = reference_cube(img, size, k_ref, cache_dir)
        print(f"  reference {name} {w}x{h} -> 6x{size}^2 (k={k_ref}): "
              f"{'cached' if cached else f'{time.perf_counter() - t0:.1f} s'}", flush=True)
        env = LatLong(jnp.asarray(img))
        k_auto = _auto_supersample(env, (math.pi / 2.0) / size)
        done = {}
        for k in (1, 2, 4, None):
            kk = k or k_auto
            label = f"to_cube k={kk}" if k else f"to_cube default (k={kk})"
            if kk in done:
                row = dict(done[kk], method=label, note=f"same call as k={kk}")
                rows.append(row)
                continue
            timing, out = time_py(lambda kk=kk: jax.block_until_ready(to_cube(env, size, supersample=kk).faces), repeats)
            row = {"map": name, "impl": "envmap_jax", "method": label, **timing,
                   "note": "first call includes jit compile (a later map of the same shape reuses it)", **_conv_errors(out, ref, omega)}
            done[kk] = row
            rows.append(row)
            print(f"    {label:28s} {timing['median_s'] * 1e3:9.1f} ms  mean rel {row['mean_rel_err']:.2e}", flush=True)

        if py360convert is not None:
            p_dirs = py360_faces_dirs(size, h, w)
            tr = [_face_transform(dd) for dd in p_dirs]
            smooth_src = _smooth_map(np_uv_to_dir(*np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)))
            check = _to_ours(py360convert.e2c(smooth_src.astype(np.float32), face_w=size, mode="bilinear",
                                              cube_format="list"), tr)
            mappings["py360convert"] = {"faces": dict(zip("FRBLUD", tr)),
                                        "smooth_map_max_abs_err": float(np.abs(check - _smooth_map(ours_dirs)).max())}
            timing, out = time_py(lambda: py360convert.e2c(img, face_w=size, mode="bilinear", cube_format="list"), repeats)
            got = _to_ours(out, tr)
            row = {"map": name, "impl": p360, "method": "e2c bilinear", **timing,
                   "note": "point samples at corner-aligned texel positions (linspace); first call builds its remap tables",
                   **_conv_errors(got, ref, omega)}
            rows.append(row)
            print(f"    {'py360convert e2c':28s} {timing['median_s'] * 1e3:9.1f} ms  mean rel {row['mean_rel_err']:.2e}", flush=True)

        if envmap is not None:
            try:
                s_dirs = skylibs_faces_dirs(size)
                tr = [_face_transform(dd) for dd in s_dirs]

                def skylibs_cube(src):
                    e = envmap.EnvironmentMap(src, "latlong").convertTo("cube", 4 * size)
                    return [e.data[r * size:(r + 1) * size, c * size:(c + 1) * size] for _, r, c in _SKYLIBS_BLOCKS]

                if "skylibs" not in mappings:
                    smooth_src = _smooth_map(np_uv_to_dir(*np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)))
                    check = _to_ours(skylibs_cube(smooth_src), tr)
                    mappings["skylibs"] = {"faces": dict(zip([b[0] for b in _SKYLIBS_BLOCKS], tr)),
                                           "smooth_map_max_abs_err": float(np.abs(check - _smooth_map(ours_dirs)).max())}
                timing, out = time_py(lambda: skylibs_cube(img), max(3, repeats - 2))
                row = {"map": name, "impl": "skylibs", "method": "convertTo('cube') order=1", **timing,
                       "note": "scipy map_coordinates in float64, one thread", **_conv_errors(_to_ours(out, tr), ref, omega)}
                rows.append(row)
                print(f"    {'skylibs convertTo':28s} {timing['median_s'] * 1e3:9.1f} ms  mean rel {row['mean_rel_err']:.2e}", flush=True)
            except Exception as exc:  # noqa: BLE001
                notes.append(f"skylibs failed: {type(exc).__name__}: {exc}")
                envmap = None
    return rows, mappings, notes


def conversion_table(rows):
    out = ["| source | impl | method | median s | first call s | mean rel err | max rel err | energy err | note |",
           "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        out.append(f"| {r['map']} | {r['impl']} | {r['method']} | {r['median_s']:.3f} | {r['first_call_s']:.2f} | "
                   f"{r['mean_rel_err']:.2e} | {r['max_rel_err']:.2e} | {r['energy_rel_err']:.2e} | {r.get('note', '')} |")
    return "\n".join(out)


# ======================================================================================
# Bounded memory


def _synthetic_latlong(height):
    """A float32 H x 2H x 3 map with detail at every scale and a small sun, built row-band
    by row-band so the only large allocation is the map itself."""
    w = 2 * height
    img = np.empty((height, w, 3), np.float32)
    u = (np.arange(w) + 0.5) / w
    for r0 in range(0, height, 256):
        v = ((np.arange(r0, min(height, r0 + 256)) + 0.5) / height)[:, None]
        base = 1.0 + 0.5 * np.sin(2 * np.pi * 7 * u)[None, :] * np.cos(np.pi * 5 * v) + 0.3 * np.sin(2 * np.pi * 97 * u)[None, :]
        band = np.stack([base, base * 0.8 + 0.1 * v, base * 0.6 + 0.2 * (1 - v)], axis=-1)
        img[r0:r0 + band.shape[0]] = band
    img[height // 4: height // 4 + 2, w // 3: w // 3 + 2] = 3e5  # a sun of 2 x 2 texels
    return img


def memory_child(case, height):
    """Run one conversion in this (fresh) process; print one JSON line."""
    import resource

    import envmap_jax.maps as M

    img = _synthetic_latlong(height)
    env = M.LatLong(jnp.asarray(img))
    del img
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    if case.startswith("to_cube"):
        size = int(case.split(":")[1])
        k = _auto_supersample(env, (math.pi / 2) / size)
        out = jax.block_until_ready(M.to_cube(env, size).faces)
    else:
        h2 = int(case.split(":")[1])
        k = _auto_supersample(env, math.pi / h2)
        out = jax.block_until_ready(M.to_latlong(env, h2).image)
    wall = time.perf_counter() - t0
    sun = float(np.asarray(out).max())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"case": case, "input_shape": [height, 2 * height, 3], "input_bytes": height * 2 * height * 12,
                      "output_shape": list(out.shape), "output_bytes": int(np.prod(out.shape)) * 4, "k": k,
                      "peak_rss_bytes": peak, "rss_after_input_bytes": base_rss, "wall_s": wall,
                      "output_max": sun, "block_samples": sys.modules["envmap_jax.maps.convert"].BLOCK_SAMPLES}))


def bench_memory(quick):
    height = 1024 if quick else 4096
    cases = ["to_cube:256", "to_latlong:256"] if quick else ["to_cube:1024", "to_latlong:1024"]
    rows = []
    for case in cases:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_mem-child", case, "--_mem-height", str(height)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        total = time.perf_counter() - t0
        if proc.returncode != 0:
            rows.append({"case": case, "error": (proc.stderr.strip().splitlines() or ["?"])[-1]})
            print(f"  {case}: failed: {rows[-1]['error']}", flush=True)
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["process_wall_s"] = total
        row["within_limit"] = row["peak_rss_bytes"] <= MEM_LIMIT_BYTES
        rows.append(row)
        print(f"  {case} from {height * 2}x{height}: peak RSS {row['peak_rss_bytes'] / 2**30:.2f} GiB, "
              f"{row['wall_s']:.1f} s (k={row['k']})", flush=True)
    return rows


def memory_table(rows):
    out = ["| conversion | input | output | k | peak RSS GiB | input GiB | conversion s | whole process s | <= 4 GB |",
           "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['case']} | — | — | — | — | — | — | — | failed: {r['error']} |")
            continue
        out.append(f"| {r['case']} | {r['input_shape'][1]}x{r['input_shape'][0]} | {'x'.join(map(str, r['output_shape']))} | "
                   f"{r['k']} | {r['peak_rss_bytes'] / 2**30:.2f} | {r['input_bytes'] / 2**30:.2f} | {r['wall_s']:.1f} | "
                   f"{r['process_wall_s']:.1f} | {'yes' if r['within_limit'] else 'NO'} |")
    return "\n".join(out)


def plot(crows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1, figsize=(8, 6))
    for r in crows:
        ax.scatter(r["median_s"], r["mean_rel_err"], marker="o" if r["map"] == "rooitou_park" else "s")
        ax.annotate(f"{r['impl'].split(' ')[0]} {r['method'].replace('to_cube ', '')}\n({r['map']})",
                    (r["median_s"], r["mean_rel_err"]), fontsize=6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per conversion (s, log)")
    ax.set_ylabel("mean relative error vs float64 k=16 area means")
    ax.set_title("Lat-long -> cube conversion")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI smoke run)")
    ap.add_argument("--out", default=str(REPO / "notebooks" / "results"), help="output folder")
    ap.add_argument("--_mem-child", dest="mem_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_mem-height", dest="mem_height", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.mem_child:
        memory_child(args.mem_child, args.mem_height)
        return 0
    t_start = time.perf_counter()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    cube_size = 32 if args.quick else 256
    repeats = 3 if args.quick else 5
    load_start = os.getloadavg()
    maps, notes = load_maps(args.quick)
    cpu = cpu_info()
    print(f"# bench_convert ({'quick' if args.quick else 'full'}): {cpu['model']}, {os.cpu_count()} CPUs, "
          f"load avg {load_start[0]:.1f}", flush=True)
    crows, mappings, cnotes = bench_conversion(maps, cube_size, 16, repeats, out_dir, args.quick)
    notes += cnotes
    print("# memory", flush=True)
    mrows = bench_memory(args.quick)
    targets = []
    for src in sorted({r["map"] for r in crows}):
        peer = next((r for r in crows if r["map"] == src and str(r["impl"]).startswith("py360convert")), None)
        for ours in (r for r in crows if r["map"] == src and r["impl"] == "envmap_jax" and "same call" not in r.get("note", "")):
            if peer:
                targets.append({"target": f"{ours['method']} faster than py360convert at lower error ({src})",
                                "measured": f"{ours['median_s']:.3f} s vs {peer['median_s']:.3f} s; mean rel err "
                                            f"{ours['mean_rel_err']:.2e} vs {peer['mean_rel_err']:.2e}",
                                "met": ours["median_s"] <= peer["median_s"] and ours["mean_rel_err"] < peer["mean_rel_err"]})
    for r in mrows:
        if "error" not in r:
            targets.append({"target": f"{r['case']} of a {r['input_shape'][1]}x{r['input_shape'][0]} map within 4 GB peak",
                            "measured": f"{r['peak_rss_bytes'] / 2**30:.2f} GiB", "met": r["within_limit"]})
    print("\n## Lat-long -> cube conversion\n\n" + conversion_table(crows))
    print("\n## Face mappings (external face -> our face index +X,-X,+Y,-Y,+Z,-Z = 0..5)")
    for lib, m in mappings.items():
        desc = ", ".join(f"{k}->{_cube.FACE_NAMES[v['face']]}"
                         f"{' T' if v['transpose'] else ''}{' flipR' if v['flip_rows'] else ''}"
                         f"{' flipC' if v['flip_cols'] else ''} (match {v['texel_match']:.3f})"
                         for k, v in m["faces"].items())
        print(f"- {lib}: {desc}; smooth-map check max abs err {m['smooth_map_max_abs_err']:.2e}")
    print("\n## Peak memory of blocked conversions (fresh process each)\n\n" + memory_table(mrows))
    print("\n## Targets\n")
    for t in targets:
        print(f"- [{'x' if t['met'] else ' '}] {t['target']}: {t['measured']}")
    for note in notes:
        print(f"- {note}")
    load_end = os.getloadavg()
    meta = {"mode": "quick" if args.quick else "full", "cpu": cpu["model"], "cpu_simd_flags": cpu["simd_flags"],
            "cpu_count": os.cpu_count(), "load_avg_start": load_start, "load_avg_end": load_end,
            "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "cube_size": cube_size, "k_ref": 16,
            "notes": notes, "wall_s": time.perf_counter() - t_start,
            "conversion_error_definition": "per texel and channel |x - ref| / max(|ref|, 1e-3 mean|ref|); energy: "
                                           "max over channels |sum Omega x - sum Omega ref| / sum Omega ref"}
    result = {"meta": meta, "conversion": crows, "face_mappings": mappings, "memory": mrows, "targets": targets}
    (out_dir / "bench_convert.json").write_text(json.dumps(result, indent=1))
    plot(crows, out_dir / "bench_convert.png")
    print(f"\nwrote {out_dir / 'bench_convert.json'} and {out_dir / 'bench_convert.png'} "
          f"({time.perf_counter() - t_start:.0f} s; load avg {load_end[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
