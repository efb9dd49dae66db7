#!/usr/bin/env python
"""Benchmark of environment-map lookups and of the lat-long -> cube conversion.

Measures, in one run on this machine's CPU:

1. Lookups per second for random unit directions (fixed seed) on a cube map
   (6 x 256^2 RGB) and a lat-long map (1024 x 512 RGB), made from a real HDR map
   (``rooitou_park_1k.hdr``; the procedural sky when the data are absent):
   envmap_jax's nearest, seamless bilinear and level-of-detail lookups, forward and
   gradient (w.r.t. the map and w.r.t. the directions, separately), all jitted; beside
   them a plain vectorised numpy implementation (cube face selection + bilinear without
   seams; lat-long bilinear) and, when importable, drjit's LLVM ``Texture2f`` (lat-long
   lookup from directions and from ready-made uv). Times are the median of >= 5 repeats
   after a warm-up call; every timed call ends with ``block_until_ready`` (JAX) or
   ``dr.eval`` + ``dr.sync_thread`` (drjit) on the full result; JAX compile time is
   listed separately. Accuracy: max abs / max rel error against float64 numpy
   references of the same formulas (seamless padded faces for the cube, pole rows and
   longitude wrap for the lat-long).
   Rows marked "proposed" are faster formulations written here (not library code).
   In a full run the JAX rows are measured a second time in a child process with
   ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=`` (YNNPACK fusions off).

2. Lat-long 1024x512 -> cube 6x256^2: ``to_cube`` at supersample k = 1, 2, 4 and the
   default, py360convert.e2c (cv2.remap when OpenCV is present) and skylibs'
   ``EnvironmentMap.convertTo("cube")`` when installed: time, mean/max relative error
   and energy error against a float64 reference (area means of the source's bilinear
   interpolant over each target texel, k = 16 sub-texels per side, exact sub-texel solid
   angles; cached in ``results/``). The peers' cube faces are mapped onto ours from their
   own texel-direction formulas and checked on a smooth test map.

Usage: ``python scripts/bench_lookup.py [--quick] [--out results/]``. ``--quick`` (64k
directions, small maps, < 60 s) is the CI smoke test. Writes ``bench_lookup.json`` and
``bench_lookup.png`` into ``--out`` and prints markdown tables.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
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
DATA_MAP = REPO.parent / "shared" / "data" / "envmaps" / "polyhaven_1k" / "rooitou_park_1k.hdr"
YNN_OFF_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
SEED = 20240607

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from envmap_jax.maps import cubemap as _cube  # noqa: E402
from envmap_jax.maps.convert import _auto_supersample, to_cube  # noqa: E402
from envmap_jax.maps.cubemap import CubeMap, mipmap  # noqa: E402
from envmap_jax.maps.latlong import LatLong  # noqa: E402
from envmap_jax.maps.lookup import lookup  # noqa: E402
from envmap_jax.maps.cubemap import lookup_lod  # noqa: E402
from envmap_jax.maps.procedural import procedural_sky  # noqa: E402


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


# ======================================================================================
# float64 numpy references (independent of the JAX code paths they check)

# OpenGL cube-map face table (DESIGN.md): face -> (major axis, sign, sc, tc) with sc, tc
# given as (axis, sign) of the direction components.
_GL_TABLE = {
    0: (0, +1, (2, -1), (1, -1)),  # +X: sc = -z, tc = -y
    1: (0, -1, (2, +1), (1, -1)),  # -X: sc = +z, tc = -y
    2: (1, +1, (0, +1), (2, +1)),  # +Y: sc = +x, tc = +z
    3: (1, -1, (0, +1), (2, -1)),  # -Y: sc = +x, tc = -z
    4: (2, +1, (0, +1), (1, -1)),  # +Z: sc = +x, tc = -y
    5: (2, -1, (0, -1), (1, -1)),  # -Z: sc = -x, tc = -y
}


def np_face_coords(d, face):
    """(s, t) of directions ``d`` projected onto the plane of one given face (any dtype)."""
    axis, sign, (sa, ss), (ta, ts) = _GL_TABLE[face]
    ma = np.abs(d[..., axis])
    s = 0.5 * (ss * d[..., sa] / ma + 1.0)
    t = 0.5 * (ts * d[..., ta] / ma + 1.0)
    return s, t


def np_face_st(d):
    """Face index (largest |component|, ties X before Y before Z) and (s, t), in d's dtype."""
    a = np.abs(d)
    axis = np.argmax(a, axis=-1)  # first maximum: X before Y before Z
    positive = np.take_along_axis(d, axis[..., None], -1)[..., 0] >= 0
    face = 2 * axis + (~positive)
    s = np.empty(d.shape[:-1], d.dtype)
    t = np.empty(d.shape[:-1], d.dtype)
    for f in range(6):
        m = face == f
        s[m], t[m] = np_face_coords(d[m], f)
    return face, s, t


def np_face_dirs(size, face, dtype=np.float64):
    """Unit directions of the cell-centred texel grid of one face, (size, size, 3)."""
    c = (np.arange(size, dtype=dtype) + 0.5) / size * 2.0 - 1.0
    tc, sc = np.meshgrid(c, c, indexing="ij")
    axis, sign, (sa, ss), (ta, ts) = _GL_TABLE[face]
    d = np.zeros((size, size, 3), dtype)
    d[..., axis] = sign
    d[..., sa] = ss * sc
    d[..., ta] = ts * tc
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def np_cube_solid_angles(size):
    """Exact solid angles of the texels of one face (size, size), float64."""
    e = np.linspace(-1.0, 1.0, size + 1)

    def area(x, y):
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    x0, x1, y0, y1 = e[None, :-1], e[None, 1:], e[:-1, None], e[1:, None]
    return area(x1, y1) - area(x0, y1) - area(x1, y0) + area(x0, y0)


def np_padded_faces64(faces):
    """Seamless padded faces in float64, from the library's padding tables (same definition)."""
    size, chans = faces.shape[1], faces.shape[3]
    src, corners, corner_pos = _cube._pad_tables(size)
    flat = np.asarray(faces, np.float64).reshape(-1, chans)[src.reshape(-1)]
    flat[corner_pos] = flat[corners].mean(axis=1)
    return flat  # (6 (S+2)^2, C)


def np_cube_bilinear64(padded_flat, size, face, s, t):
    """Bilinear sample of padded flattened faces (as the library defines it), float64."""
    p = size + 2
    x = s * size + 0.5
    y = t * size + 0.5
    x0 = np.clip(np.floor(x), 0, size)
    y0 = np.clip(np.floor(y), 0, size)
    fx = np.clip(x - x0, 0.0, 1.0)[..., None]
    fy = np.clip(y - y0, 0.0, 1.0)[..., None]
    base = (face * p + y0.astype(np.int64)) * p + x0.astype(np.int64)
    v00, v01 = padded_flat[base], padded_flat[base + 1]
    v10, v11 = padded_flat[base + p], padded_flat[base + p + 1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    return top + fy * (bot - top)


def np_latlong_uv(d):
    """Our lat-long (u, v): u = atan2(x, -z) / 2pi mod 1, v = acos(y / |d|) / pi."""
    u = np.arctan2(d[..., 0], -d[..., 2]) / (2.0 * np.pi)
    u = np.where(u < 0, u + 1.0, u)
    v = np.arctan2(np.hypot(d[..., 0], d[..., 2]), d[..., 1]) / np.pi
    return u, v


def np_uv_to_dir(u, v):
    th, ph = np.pi * v, 2.0 * np.pi * u
    return np.stack([np.sin(th) * np.sin(ph), np.cos(th), -np.sin(th) * np.cos(ph)], axis=-1)


def np_latlong_bilinear64(img, d):
    """Bilinear lat-long lookup in float64: wraps in longitude; between the outer row
    centres and the poles it blends toward the pole value (the mean of the outer row)."""
    h, w, c = img.shape
    u, v = np_latlong_uv(np.asarray(d, np.float64))
    x = u * w - 0.5
    yr = v * h - 0.5
    y = np.where(yr < 0, 1.0 + 2.0 * yr, np.where(yr > h - 1, h + 2.0 * (yr - (h - 1)), yr + 1.0))
    x0 = np.floor(x)
    y0 = np.clip(np.floor(y), 0, h)
    fx = (x - x0)[..., None]
    fy = np.clip(y - y0, 0.0, 1.0)[..., None]
    x0 = x0.astype(np.int64) % w
    x1 = (x0 + 1) % w
    y0 = y0.astype(np.int64)
    y1 = np.minimum(y0 + 1, h + 1)
    padded = np.concatenate([img[:1].mean(axis=1, keepdims=True).repeat(w, 1), img,
                             img[-1:].mean(axis=1, keepdims=True).repeat(w, 1)], axis=0)
    a = padded[y0, x0] + fx * (padded[y0, x1] - padded[y0, x0])
    b = padded[y1, x0] + fx * (padded[y1, x1] - padded[y1, x0])
    return a + fy * (b - a)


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
# Proposed faster JAX formulations (measured here; not library code)


@jax.custom_jvp
def fast_atan2(y, x):
    """atan2 by octant reduction and the Cephes atanf polynomial (max error ~3e-7 rad).

    XLA's CPU atan2 is ~10x slower than this vectorisable form. Defined as 0 at (0, 0);
    the custom JVP is the exact derivative (x dy - y dx) / (x^2 + y^2), 0 at the origin.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    mx, mn = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    big = mn > 0.41421356237309503 * mx  # tan(pi/8): reduce by pi/4
    num = jnp.where(big, mn - mx, mn)
    den = jnp.where(big, mn + mx, mx)
    t = num / jnp.where(den > 0, den, 1.0)
    z = t * t
    p = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * t + t
    r = jnp.where(big, p + 0.7853981633974483, p)
    r = jnp.where(ay > ax, 1.5707963267948966 - r, r)
    r = jnp.where(x < 0, 3.141592653589793 - r, r)
    return jnp.where(y < 0, -r, r)


@fast_atan2.defjvp
def _fast_atan2_jvp(primals, tangents):
    y, x = primals
    dy, dx = tangents
    r2 = x * x + y * y
    ok = r2 > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, r2, 1.0), 0.0)
    return fast_atan2(y, x), (x * dy - y * dx) * inv


def proposed_latlong_bilinear(img, dirs):
    """Same result as ``lookup_latlong`` (bilinear), with the polynomial atan2 and a padded
    image that also repeats column 0 at the end, so that the lookup needs no modulo."""
    h, w, c = img.shape
    top = jnp.broadcast_to(img[:1].mean(axis=1, keepdims=True), (1, w, c))
    bot = jnp.broadcast_to(img[-1:].mean(axis=1, keepdims=True), (1, w, c))
    padded = jnp.concatenate([top, img, bot], axis=0)
    padded = jnp.concatenate([padded, padded[:, :1]], axis=1)  # (h + 2, w + 1, c)
    wp = w + 1
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    u = fast_atan2(x, -z) * (0.5 / np.pi)
    u = jnp.where(u < 0, u + 1.0, u)
    rho2 = x * x + z * z
    rho = jnp.where(rho2 > 0, jnp.sqrt(jnp.where(rho2 > 0, rho2, 1.0)), 0.0)
    v = fast_atan2(rho, y) * (1.0 / np.pi)
    xx = u * w - 0.5
    xx = jnp.where(xx < 0, xx + w, xx)
    yr = v * h - 0.5
    yy = jnp.where(yr < 0.0, 1.0 + 2.0 * yr, jnp.where(yr > h - 1.0, h + 2.0 * (yr - (h - 1.0)), yr + 1.0))
    x0f = jnp.clip(jnp.floor(xx), 0.0, w - 1.0)
    y0f = jnp.clip(jnp.floor(yy), 0.0, float(h))
    fx = jnp.clip(xx - x0f, 0.0, 1.0)[..., None]
    fy = jnp.clip(yy - y0f, 0.0, 1.0)[..., None]
    flat = padded.reshape(-1, c)
    base = y0f.astype(jnp.int32) * wp + x0f.astype(jnp.int32)

    def texel(i):
        return flat.at[i].get(mode="promise_in_bounds")

    v00, v01, v10, v11 = texel(base), texel(base + 1), texel(base + wp), texel(base + wp + 1)
    a = v00 + fx * (v01 - v00)
    b = v10 + fx * (v11 - v10)
    return a + fy * (b - a)


def proposed_cube_prepadded(padded_flat, dirs, size):
    """Seamless bilinear cube lookup on faces padded once, outside the lookup."""
    face, s, t = _cube.face_st(dirs)
    return _cube._bilinear_flat(padded_flat, face, s, t, size, 0)


def _exact_face_weights(fine):
    """Exact solid angles of the fine texels of one face (the same for all six), in-jit."""
    e = jnp.linspace(-1.0, 1.0, fine + 1, dtype=jnp.float32)
    x, y = e[None, :], e[:, None]
    a = fast_atan2(x * y, jnp.sqrt(x * x + y * y + 1.0))
    return a[1:, 1:] - a[1:, :-1] - a[:-1, 1:] + a[:-1, :-1]


def proposed_to_cube(img, size, k):
    """Lat-long -> cube in ONE jitted call: fine texel directions built from iota inside the
    jit (no host-to-device copy of a (6, kS, kS, 3) table per call), the proposed lat-long
    lookup, solid-angle weighted k x k block means. Same definition as ``to_cube``."""
    fine = size * k
    c = (jnp.arange(fine, dtype=jnp.float32) + 0.5) / fine * 2.0 - 1.0
    tc, sc = jnp.meshgrid(c, c, indexing="ij")
    one = jnp.ones_like(sc)
    table = ((one, -tc, -sc), (-one, -tc, sc), (sc, one, tc), (sc, -one, -tc), (sc, -tc, one), (-sc, -tc, -one))
    pts = jnp.stack([jnp.stack(t, axis=-1) for t in table])  # (6, F, F, 3), any length is fine
    vals = proposed_latlong_bilinear(img, pts)
    if k == 1:
        return vals
    w = _exact_face_weights(fine)
    num = (vals * w[None, :, :, None]).reshape(6, size, k, size, k, -1).sum(axis=(2, 4))
    den = w.reshape(size, k, size, k).sum(axis=(1, 3))
    return num / den[None, :, :, None]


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

    # Proposed formulations (same results, faster): see the report.
    pll = lambda img, dirs: proposed_latlong_bilinear(img, dirs)  # noqa: E731
    img = jnp.asarray(lat_img)
    add(lm, "proposed: bilinear, poly atan2", "forward", pll, (img, d), "ll_bilinear")
    add(lm, "proposed: bilinear, poly atan2", "grad map", jax.grad(loss(pll)), (img, d, cot))
    add(lm, "proposed: bilinear, poly atan2", "grad dirs", jax.grad(loss(pll), argnums=1), (img, d, cot))
    flat = _cube.padded_faces(cube.faces).reshape(-1, cube.channels)
    pcu = lambda fl, dirs: proposed_cube_prepadded(fl, dirs, size)  # noqa: E731
    add(cm, "proposed: bilinear, pre-padded", "forward", pcu, (flat, d), "cube_bilinear",
        note="faces padded once outside the lookup")
    add(cm, "proposed: bilinear, pre-padded", "grad dirs", jax.grad(loss(pcu), argnums=1), (flat, d, cot))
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
# Part 2: lat-long -> cube conversion


def reference_cube(img, size, k, cache_dir):
    """float64 area means of the bilinear interpolant over each cube texel (k x k sub-texels
    weighted by their exact solid angles), (6, S, S, C); cached by image hash."""
    key = hashlib.sha1(np.ascontiguousarray(img, np.float32).tobytes()).hexdigest()[:16]
    path = Path(cache_dir) / f"bench_lookup_ref_{key}_{size}_k{k}.npy"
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

        for kk in (1, 2, k_auto):
            fn = jax.jit(lambda im, kk=kk: proposed_to_cube(im, size, kk))
            timing, out = time_py(lambda: jax.block_until_ready(fn(env.image)), repeats)
            row = {"map": name, "impl": "envmap_jax", "method": f"proposed: one-jit to_cube k={kk}", **timing,
                   "note": "not library code (see report); first call includes jit compile",
                   **_conv_errors(out, ref, omega)}
            rows.append(row)
            print(f"    {row['method']:28s} {timing['median_s'] * 1e3:9.1f} ms  mean rel {row['mean_rel_err']:.2e}", flush=True)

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


def conversion_table(rows):
    out = ["| source | impl | method | median s | first call s | mean rel err | max rel err | energy err | note |",
           "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        out.append(f"| {r['map']} | {r['impl']} | {r['method']} | {r['median_s']:.3f} | {r['first_call_s']:.2f} | "
                   f"{r['mean_rel_err']:.2e} | {r['max_rel_err']:.2e} | {r['energy_rel_err']:.2e} | {r.get('note', '')} |")
    return "\n".join(out)


def _find(rows, **kw):
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def evaluate_targets(lrows, crows, cube_name, ll_name):
    t = []
    dj = _find(lrows, impl="drjit", method="Texture2f from dirs")
    for mapname in (cube_name, ll_name):
        ours = _find(lrows, impl="envmap_jax", map=mapname, method="bilinear (seamless)", kind="forward")
        if ours and dj:
            t.append({"target": f"seamless bilinear on {mapname} >= drjit lat-long from dirs",
                      "measured": f"{ours['mlookups_per_s']:.1f} vs {dj['mlookups_per_s']:.1f} M/s",
                      "met": ours["mlookups_per_s"] >= dj["mlookups_per_s"]})
        for kind in ("grad map", "grad dirs"):
            for method in ("bilinear (seamless)", "lod (trilinear, mip chain)"):
                fwd = _find(lrows, impl="envmap_jax", map=mapname, method=method, kind="forward")
                grd = _find(lrows, impl="envmap_jax", map=mapname, method=method, kind=kind)
                if fwd and grd:
                    ratio = grd["median_s"] / fwd["median_s"]
                    t.append({"target": f"{method} {kind} <= 2x forward ({mapname})",
                              "measured": f"{ratio:.2f}x", "met": ratio <= 2.0})
    for src in sorted({r["map"] for r in crows}):
        ours = next((r for r in crows if r["map"] == src and r["method"].startswith("to_cube default")), None)
        peer = next((r for r in crows if r["map"] == src and str(r["impl"]).startswith("py360convert")), None)
        if ours and peer:
            t.append({"target": f"to_cube default no slower than py360convert, lower error ({src})",
                      "measured": f"{ours['median_s']:.3f} s vs {peer['median_s']:.3f} s; mean rel err "
                                  f"{ours['mean_rel_err']:.2e} vs {peer['mean_rel_err']:.2e}",
                      "met": ours["median_s"] <= peer["median_s"] and ours["mean_rel_err"] < peer["mean_rel_err"]})
    return t


def plot(lrows, crows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(15, 7), gridspec_kw={"width_ratios": [1.4, 1]})
    fw = [r for r in lrows if r["kind"] == "forward" or "grad" in r["kind"]]
    labels = [f"{r['impl']} | {r['map'].split()[0]} | {r['method']} | {r['kind']}" for r in fw]
    colours = {"envmap_jax": "tab:blue", "numpy": "tab:gray", "drjit": "tab:red"}
    ax = axes[0]
    ax.barh(range(len(fw)), [r["mlookups_per_s"] for r in fw],
            color=[colours.get(r["impl"].split(" ")[0], "tab:cyan") for r in fw])
    ax.set_yticks(range(len(fw)), labels, fontsize=6)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("million lookups / s (log)")
    ax.set_title("Lookups (1 CPU run, median of repeats)")
    ax = axes[1]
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


# ======================================================================================


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small CI smoke run (64k directions, small maps, < 60 s)")
    ap.add_argument("--out", default=str(REPO / "results"), help="output folder (default results/)")
    ap.add_argument("--no-ynn-child", action="store_true", help="skip the YNNPACK-off child measurement")
    ap.add_argument("--_child-json", dest="child_json", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = (1 << 16) if args.quick else (1 << 20)
    repeats = 5 if args.quick else 7
    cube_size = 32 if args.quick else 256
    k_ref = 16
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

    print("# conversion", flush=True)
    crows, mappings, cnotes = bench_conversion(maps, cube_size, k_ref, max(3, repeats - 2), out_dir, args.quick)
    notes += cnotes
    targets = evaluate_targets(lrows, crows, cube_name, ll_name)

    lt, ct = lookup_table(lrows), conversion_table(crows)
    print("\n## Lookups\n\n" + lt + "\n\n## Lat-long -> cube conversion\n\n" + ct)
    print("\n## Face mappings (external face -> our face index +X,-X,+Y,-Y,+Z,-Z = 0..5)")
    for lib, m in mappings.items():
        desc = ", ".join(f"{k}->{_cube.FACE_NAMES[v['face']]}"
                         f"{' T' if v['transpose'] else ''}{' flipR' if v['flip_rows'] else ''}"
                         f"{' flipC' if v['flip_cols'] else ''} (match {v['texel_match']:.3f})"
                         for k, v in m["faces"].items())
        print(f"- {lib}: {desc}; smooth-map check max abs err {m['smooth_map_max_abs_err']:.2e}")
    print("\n## Targets\n")
    for t in targets:
        print(f"- [{'x' if t['met'] else ' '}] {t['target']}: {t['measured']}")
    print(f"\n- {drjit_status}\n- ynn-off child: {ynn_status}")
    for note in notes:
        print(f"- {note}")

    load_end = os.getloadavg()
    meta = {
        "mode": "quick" if args.quick else "full", "n_directions": n, "repeats": repeats, "seed": SEED,
        "lookup_map": name, "cube_size": cube_size, "latlong_shape": list(lat_img.shape), "k_ref": k_ref,
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "load_avg_start": load_start, "load_avg_end": load_end, "python": sys.version.split()[0],
        "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "drjit": drjit_status,
        "ynn_off_child": ynn_status, "notes": notes, "wall_s": time.perf_counter() - t_start,
        "accuracy_definition": "max |ours - float64 ref| and max of that / max(|ref|, 1e-3 mean|map|)",
        "conversion_error_definition": "per texel and channel |x - ref| / max(|ref|, 1e-3 mean|ref|); energy: "
                                       "max over channels |sum Omega x - sum Omega ref| / sum Omega ref",
    }
    result = {"meta": meta, "lookups": lrows, "conversion": crows, "face_mappings": mappings, "targets": targets}
    (out_dir / "bench_lookup.json").write_text(json.dumps(result, indent=1))
    plot(lrows, crows, out_dir / "bench_lookup.png")
    print(f"\nwrote {out_dir / 'bench_lookup.json'} and {out_dir / 'bench_lookup.png'} "
          f"({time.perf_counter() - t_start:.0f} s; load avg {load_end[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
