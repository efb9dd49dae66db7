# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 · Speed against error
#
# Every method in the library trades time for accuracy: SH order against exact irradiance,
# nearest against bilinear lookups, samples per pixel, solver steps. A method is on the
# **Pareto front** when no other method is both faster and more accurate; the plots below
# mark the front with a line.
#
# The numbers come from the benchmark scripts (`scripts/bench.py` runs
# `scripts/bench_{lookup,irradiance,render,fit}.py` at stated sizes and writes
# `notebooks/results/bench_*.json`; times are medians of repeats after compilation, errors
# are against the float64 or converged references each script names). When a file is not
# there (or cannot be read), this notebook measures a small version of the same benchmark
# itself, so it always shows real numbers, and says which it did. Benchmarks on a shared CPU
# are noisy: compare points of one run, not across runs.

# %%
import sys

sys.dont_write_bytecode = True  # keep __pycache__ out of the notebooks folder

import datetime
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import envmap_jax as ej
from nbtools import block, machine_load, print_table, timed

print("jax", jax.__version__, jax.default_backend(), "|", machine_load())
T_START = time.perf_counter()

# The lead's scripts write notebooks/results; older runs wrote the repo's results/ folder.
# ENVMAP_NB_MEASURE=1 ignores both and measures everything here (the test runs that too).
SEARCH = [] if os.environ.get("ENVMAP_NB_MEASURE") == "1" else [Path("results"), Path("..") / "results"]


def load_result(name: str):
    """(data, source description) of ``name``.json from the first results folder holding it."""
    for folder in SEARCH:
        p = folder / f"{name}.json"
        if p.is_file():
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError) as exc:
                print(f"{p}: unreadable ({exc}); measuring instead")
                return None, None
            when = datetime.datetime.fromtimestamp(p.stat().st_mtime).strftime("%Y-%m-%d %H:%M")
            return data, f"{p} (written {when})"
    return None, None


def pareto(times, errors):
    """Indices of the non-dominated points (no other point is both faster and more accurate), by time."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    ok = np.isfinite(t) & np.isfinite(e) & (t > 0) & (e > 0)
    front, best = [], np.inf
    for i in sorted(np.nonzero(ok)[0], key=lambda i: (t[i], e[i])):
        if e[i] < best:
            front.append(i)
            best = e[i]
    return front


def plot_front(ax, times, errors, labels, colour="k", annotate="front"):
    """Draw the Pareto front as a line; label its points (or ``annotate="all"`` points),
    alternating the label offsets so neighbours do not overprint."""
    from matplotlib.ticker import NullFormatter

    front = pareto(times, errors)
    if front:
        ax.plot(np.asarray(times)[front], np.asarray(errors)[front], "-", color=colour, lw=1.2, alpha=0.7, zorder=1)
    shown = front if annotate == "front" else [i for i in range(len(times)) if np.isfinite(errors[i]) and errors[i] > 0]
    seen = set()
    for k, i in enumerate(sorted(shown, key=lambda i: times[i])):
        key = (round(float(np.log10(times[i])), 2), round(float(np.log10(errors[i])), 2))
        if key in seen:  # an identical point (e.g. a default that is one of the listed options)
            continue
        seen.add(key)
        ax.annotate(labels[i], (times[i], errors[i]), fontsize=6.5, xytext=(4, 4 if k % 2 == 0 else -9),
                    textcoords="offset points")
    ax.xaxis.set_minor_formatter(NullFormatter())
    return front


def short(impl: str, method: str = "", where: str = "") -> str:
    """A compact point label: ``ours`` for this library, the first word of a peer's name."""
    who = "ours" + (" (ynn off)" if "ynn off" in impl else "") if impl.startswith("envmap_jax") else impl.split()[0]
    method = method.replace("proposed: ", "proposed ").replace("(seamless)", "").replace("(trilinear, mip chain)", "")
    return f"{who}: {method.strip()[:28]}" + (f" [{where}]" if where else "")


def generic_points(data):
    """Fallback for a file of unknown layout: every list of dicts with a time-like and an
    error-like number becomes (time, error, label) points."""
    pts = []

    def walk(obj, path):
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, path + [str(k)])
        elif isinstance(obj, list):
            for k, v in enumerate(obj):
                if isinstance(v, dict):
                    tk = next((k2 for k2, x in v.items() if isinstance(x, (int, float)) and
                               (k2.endswith("_s") or "time" in k2 or "seconds" in k2) and "compile" not in k2), None)
                    ek = next((k2 for k2, x in v.items() if isinstance(x, (int, float)) and "err" in k2), None)
                    if tk and ek:
                        label = " ".join(str(v[k2]) for k2 in v if isinstance(v[k2], str))[:40] or "/".join(path)
                        pts.append((float(v[tk]), float(v[ek]), label))
                walk(v, path + [str(k)])

    walk(data, [])
    return pts


def show_generic(data, title):
    pts = generic_points(data)
    if not pts:
        print(f"{title}: no (time, error) pairs recognised in the file")
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    t, e, lab = zip(*pts)
    ax.loglog(t, e, "o", alpha=0.6)
    plot_front(ax, t, e, lab)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error")
    ax.set_title(f"{title} (generic reading of the file)")
    ax.grid(True, which="both", alpha=0.3)
    plt.show()


def present(name, measure, plot):
    """Plot ``name``.json with ``plot``; measure it with ``measure`` when absent; fall back to
    the generic reading when the file's layout is not the expected one."""
    data, source = load_result(name)
    if data is None:
        print(f"{name}.json not found in {', '.join(map(str, SEARCH)) or '(search disabled)'}: measuring a small version here")
        t0 = time.perf_counter()
        data, source = measure(), f"measured in this notebook ({time.perf_counter() - t0:.0f} s, {machine_load()})"
    print(f"{name}: {source}")
    try:
        plot(data)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        print(f"{name}: unexpected layout ({type(exc).__name__}: {exc}); showing every (time, error) pair found")
        show_generic(data, name)
    return data


def print_targets(data):
    """The file's ``targets`` (a list of {target, measured, met} or a dict of name -> numbers)."""
    targets = data.get("targets") if isinstance(data, dict) else None
    if not targets:
        return
    items = list(targets.items()) if isinstance(targets, dict) else [(t.get("target", "?"), t) for t in targets]
    rows = []
    for name, v in items:
        if not isinstance(v, dict):
            rows.append((str(name)[:70], str(v)[:60], "", ""))
            continue
        goal = v.get("target_s", v.get("target", "")) if v.get("target") != name else ""
        rest = {k: x for k, x in v.items() if k not in ("target", "target_s", "met")}
        measured = rest["measured"] if list(rest) == ["measured"] else ", ".join(
            f"{k}={x:.3g}" if isinstance(x, float) else f"{k}={x}" for k, x in rest.items())
        rows.append((str(name)[:70], str(measured)[:70], goal, {True: "yes", False: "no"}.get(v.get("met"), "")))
    print("targets:")
    print_table(rows, ["target", "measured", "goal", "met"])

# %% [markdown]
# ## Irradiance: exact, SH and `auto`
#
# Time to compute the irradiance at a set of normals from a map (projection + evaluation for
# SH; the choice of structure is not timed for `auto`), against the relative error
# `|E − E_ref| / max(E_ref, 0.01 mean E_ref)`, mean and max over normals and channels. Faint
# points are single maps, bold points the median over maps of each method.

# %%
def measure_irradiance():
    """bench_irradiance.json's layout, at small sizes: the procedural sky as a 6×16² cube,
    normals at the 6×16² texel centres, reference = the exact sum."""
    from envmap_jax.maps.cubemap import texel_directions

    env = ej.procedural_sky(16, kind="cube")
    normals = texel_directions(16)
    ref = None
    rows = []
    # Normals are an argument, not a closed-over constant (XLA would fold the basis at compile time).
    cases = [("exact", "cube 6x16^2", jax.jit(lambda f, n: ej.irradiance_exact(ej.CubeMap(f), n)))]
    for order in (1, 2, 4, 6, 8):  # (odd orders above 1 repeat the even ones: A_l = 0)
        for window in (None, "hann"):
            cases.append(("sh", f"L={order}" + (f" {window}" if window else ""),
                          jax.jit(lambda f, n, o=order, w=window: ej.sh_irradiance(ej.sh_project(ej.CubeMap(f), o), n, w))))
    auto = ej.irradiance_auto(env)
    d = auto.describe()
    k, order, grid = d["num_texel_lights"], max(d["order"], 0), d["grid_face_size"]
    cases.append(("auto", f"K={k} " + (f"grid={grid}" if grid else f"L={order}"),
                  jax.jit(lambda f, n: ej.fit_irradiance_model(ej.CubeMap(f), k, order, None, grid,
                                                               light_texels=auto.light_texels)(n))))
    for method, detail, fn in cases:
        e, first, med = timed(fn, env.faces, normals, repeats=3)
        e = np.asarray(e, np.float64)
        ref = e if ref is None else ref
        err = np.abs(e - ref) / np.maximum(ref, 0.01 * ref.mean(axis=(0, 1, 2)))
        rows.append(dict(map="procedural_sky", method=method, detail=detail, time_s=med, compile_s=first - med,
                         err_mean=float(err.mean()), err_max=float(err.max())))
    return {"normals": "6x16^2 cube texel centres", "rows": rows,
            "error_definition": "|E - E_ref| / max(E_ref, 0.01 mean E_ref) per normal and channel"}


def plot_irradiance(data):
    rows = data["rows"]
    print("normals:", data.get("normals", "?"), "| error:", data.get("error_definition", "?"))
    groups = {}
    for r in rows:
        groups.setdefault((r["method"], r["detail"]), []).append(r)
    colours = {"exact": "C3", "sh": "C0", "auto": "C2"}
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    table = []
    for ax, key in zip(axes, ("err_mean", "err_max")):
        t_med, e_med, labels = [], [], []
        for (method, detail), rs in groups.items():
            c = colours.get(method, "C7")
            ts = [r["time_s"] for r in rs]
            es = [r[key] for r in rs]
            if max(es) <= 0:  # the reference itself (error 0 by definition): its cost as a line
                ax.axvline(float(np.median(ts)), color=c, ls="--", lw=1)
                ax.annotate(f"{method} {detail} (the reference)", (float(np.median(ts)), 0.5), xycoords=("data", "axes fraction"),
                            rotation=90, fontsize=7, ha="right", va="center")
                continue
            ax.loglog(ts, es, ".", color=c, alpha=0.15)
            t_med.append(float(np.median(ts)))
            e_med.append(float(np.median(es)))
            labels.append(f"{method} {detail}")
            ax.loglog(t_med[-1], e_med[-1], "o", color=c, ms=6, mec="k", mew=0.5)
        front = plot_front(ax, t_med, e_med, labels)
        ax.set_xlabel("time per call, median (s)")
        ax.set_ylabel(f"relative error ({key.split('_')[1]} over normals)")
        ax.set_title(f"irradiance: {key.split('_')[1]} error ({len(set(r['map'] for r in rows))} maps)")
        ax.grid(True, which="both", alpha=0.3)
        for m, c in colours.items():
            ax.plot([], [], "o", color=c, label=m)
        ax.legend(fontsize=8)
        if key == "err_mean":
            table = [(labels[i], t_med[i] * 1e3, e_med[i]) for i in front]
    plt.show()
    print("Pareto front (mean error), medians over maps:")
    print_table(table, ["method", "time ms", "mean error"])
    print_targets(data)


irr = present("bench_irradiance", measure_irradiance, plot_irradiance)

# %% [markdown]
# ## Lookups
#
# Time per lookup against the lookup's error. The benchmark's error is the largest
# deviation from a float64 reference of the *same* filter (implementation accuracy, plus
# seam and pole handling for the peers); the in-notebook fallback instead measures the error
# of reading the procedural sky through maps of several resolutions against the analytic
# scene, so there resolution and filter trade off (the median relative error over
# directions).

# %%
def measure_lookup():
    """256k random directions; nearest vs bilinear on procedural-sky cubes of 16..128."""
    from envmap_jax.maps.procedural import default_sky, sky_radiance

    n = 1 << 18
    dirs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (n, 3)), np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    truth = sky_radiance(default_sky(), dirs)
    d32 = jnp.asarray(dirs, jnp.float32)
    rows = []
    for size in (16, 32, 64, 128):
        env = ej.procedural_sky(size, kind="cube")
        for method in ("nearest", "bilinear"):
            # Directions are an argument, not a constant: XLA would fold the face selection.
            fn = jax.jit(lambda f, d, m=method: ej.lookup(ej.CubeMap(f), d, filter=m))
            out, first, med = timed(fn, env.faces, d32, repeats=5)
            rel = np.abs(np.asarray(out, np.float64) - truth) / np.maximum(truth, 1e-3 * truth.mean())
            rows.append(dict(map=f"cube 6x{size}^2", impl="envmap_jax", method=method, kind="forward", n=n,
                             median_s=med, compile_s=first - med, max_rel_err=float(np.median(rel)),
                             error="median relative error vs the analytic scene"))
    return {"meta": {"n_directions": n, "accuracy_definition": "median |lookup - analytic scene| / scene"},
            "lookups": rows}


def plot_lookup(data):
    meta = data.get("meta", {})
    print("accuracy:", meta.get("accuracy_definition", "?"))
    fwd = [r for r in data["lookups"] if r.get("kind") == "forward" and "max_rel_err" in r]
    fig, axes = plt.subplots(1, 2 if data.get("conversion") else 1, figsize=(13 if data.get("conversion") else 7, 4.6),
                             squeeze=False)
    ax = axes[0, 0]
    t = [r["median_s"] / r["n"] * 1e9 for r in fwd]
    e = [max(r["max_rel_err"], 1e-9) for r in fwd]
    labels = [short(r["impl"], r["method"], "cube" if "cube" in r["map"] else "lat-long") for r in fwd]
    impls = sorted(set(r["impl"] for r in fwd))
    for k, impl in enumerate(impls):
        idx = [i for i, r in enumerate(fwd) if r["impl"] == impl]
        ax.loglog([t[i] for i in idx], [e[i] for i in idx], "o", color=f"C{k}", label=impl)
    plot_front(ax, t, e, labels, annotate="all")
    ax.set_xlabel("time per lookup (ns), median")
    ax.set_ylabel("relative error")
    ax.set_title(f"lookups ({meta.get('n_directions', fwd[0]['n'])} directions)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    conv = data.get("conversion")
    if conv:
        ax = axes[0, 1]
        t = [r["median_s"] for r in conv]
        e = [max(r["mean_rel_err"], 1e-9) for r in conv]
        labels = [short(r["impl"], r["method"]) for r in conv]
        maps = sorted(set(r["map"] for r in conv))
        for k, m in enumerate(maps):
            idx = [i for i, r in enumerate(conv) if r["map"] == m]
            ax.loglog([t[i] for i in idx], [e[i] for i in idx], "s", color=f"C{k}", label=m)
            plot_front(ax, [t[i] for i in idx], [e[i] for i in idx], [labels[i] for i in idx], colour=f"C{k}")
        ax.set_xlabel("time (s), median")
        ax.set_ylabel("mean relative error per texel")
        ax.set_title("lat-long → cube conversion")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    plt.show()
    print_table(sorted(((r["impl"], r["map"], r["method"], r["median_s"] / r["n"] * 1e9, r["max_rel_err"]) for r in fwd),
                       key=lambda r: r[3]), ["impl", "map", "method", "ns / lookup", "error"])
    grads = {}
    for r in data["lookups"]:
        grads.setdefault((r["impl"], r["map"], r["method"]), {})[r.get("kind")] = r["median_s"] / r["n"] * 1e9
    rows = [(*k, v.get("forward"), v.get("grad map"), v.get("grad dirs")) for k, v in grads.items() if len(v) > 1]
    if rows:
        print("ns per lookup: forward and its gradients")
        print_table(rows, ["impl", "map", "method", "forward", "grad map", "grad dirs"])
    print_targets(data)


lookup_data = present("bench_lookup", measure_lookup, plot_lookup)

# %% [markdown]
# ## Rendering
#
# Time to render an image against its error, as samples per pixel grow: ours (split-sum
# GGX, exact mirror lookups) and, in the benchmark, Mitsuba 3 on the same scene, both against
# a high-sample Mitsuba reference. The in-notebook fallback renders a 128×128 mirror sphere
# under the procedural sky and compares with our own 64-spp render (so it measures
# convergence in spp only).

# %%
def measure_render():
    # The procedural scene with a dimmer sun (radiance 50, not 1e5): with the full sun a few
    # sun pixels would be the whole error.
    from envmap_jax.maps.procedural import default_sky

    env = ej.procedural_sky(32, kind="cube", sky=default_sky(sun_radiance=50.0))
    cam = ej.look_at()
    ref = np.asarray(block(ej.render(env, "sphere", "mirror", cam, 128, 128, 64)), np.float64)
    rows = []
    for spp in (1, 4, 16):
        img, first, med = timed(lambda s=spp: ej.render(env, "sphere", "mirror", cam, 128, 128, s), repeats=5)
        err = float(np.sqrt(np.mean((np.asarray(img, np.float64) - ref) ** 2)) / np.mean(ref))
        rows.append(dict(spp=spp, ours_s=med, ours_err=err))
    return {"size": 128, "cases": {"mirror": {"reference": {"ours_spp": 64}, "rows": rows}},
            "error_definition": "RMS / mean of the 64-spp render"}


def plot_render(data):
    cases = data["cases"]
    fig, axes = plt.subplots(1, len(cases), figsize=(6.2 * len(cases), 4.4), squeeze=False)
    table = []
    for ax, (case, c) in zip(axes[0], cases.items()):
        rows = c["rows"]
        series = sorted({k[:-2] for r in rows for k in r if k.endswith("_s")})
        for k, s in enumerate(series):
            pts = [(r[f"{s}_s"], r[f"{s}_err"], r["spp"]) for r in rows if f"{s}_s" in r and f"{s}_err" in r]
            if not pts:
                continue
            ts, es, spps = zip(*pts)
            ax.loglog(ts, es, "o-", color=f"C{k}", label=s.replace("_", " "))
            for tt, ee, sp in pts:
                ax.annotate(f"{sp}", (tt, ee), fontsize=7, xytext=(3, 3), textcoords="offset points")
                table.append((case, s, sp, tt, ee))
        ref = c.get("reference", {})
        ref_text = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in ref.items())
        print(f"{case}: reference {ref_text or '?'}")
        ax.set_title(f"{case}, {data.get('size', '?')}² px", fontsize=9)
        ax.set_xlabel("render time (s), median")
        ax.set_ylabel("error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    plt.show()
    print("labels on the points are samples per pixel")
    print_table(table, ["case", "renderer", "spp", "time s", "error"])
    for key in ("mirror_256_16spp", "bunny_gbuffer"):
        if isinstance(data.get(key), dict):
            print(key, json.dumps(data[key]))


render_data = present("bench_render", measure_render, plot_render)

# %% [markdown]
# ## Fitting
#
# Error of the fitted map against time as the solver runs (each point a number of steps),
# for Gauss–Newton and Levenberg–Marquardt with the matrix-free CG, and the first-order
# baselines (L-BFGS, Adam) where the benchmark ran them. The in-notebook fallback fits a
# small synthetic chrome-ball photo with each solver once (one point per solver).

# %%
def measure_fit():
    """A 64² 8-bit photo of a chrome ball (noisy, clipped) of the procedural sky, fitted at
    6×8² by each solver with a fixed prior weight (one solve, no λ search)."""
    from envmap_jax.inverse import ProbeView, SphereCircle, fit_probe, photo_from_array, render_probe
    from envmap_jax.maps.cubemap import texel_directions
    from nbtools import srgb_encode

    truth = ej.procedural_sky(32, kind="cube")
    n, fov, face = 64, 20.0, 8
    view = ProbeView(n, n, SphereCircle(n / 2, n / 2, 0.42 * n), fov)
    radiance = np.asarray(render_probe(truth, view, "chrome", spp=2, background=0.05), np.float64)
    exposure = 0.25 / float(np.median(radiance[radiance > 0.06]))
    rng = np.random.default_rng(0)
    code = np.clip(np.round((srgb_encode(radiance * exposure) + 0.01 * rng.standard_normal(radiance.shape)) * 255) / 255, 0, 1)
    photo = photo_from_array(code, hdr=False, source="synthetic")
    truth8 = np.asarray(ej.to_cube(truth, face).faces, np.float64) * exposure
    # Texels the ball sees well (not behind it) and not saturated in the photo.
    good = (np.asarray(texel_directions(face))[..., 2] > -0.3)[..., None] & (truth8 < 0.9)
    solvers = {}
    for solver in ("gn", "lm"):
        kw = dict(sphere=tuple(view.circle), fov=fov, size=face, ball="chrome", solver=solver, prior_weight=0.1,
                  uncertainty=False, model_error=0.02)
        t0 = time.perf_counter()
        fit_probe(photo, **kw)  # compiles; the second call reuses it
        compile_s = time.perf_counter() - t0
        res = fit_probe(photo, **kw)
        total = time.perf_counter() - t0 - compile_s
        est = np.asarray(res.map.faces, np.float64)
        err = float(np.median(np.abs(est - truth8)[good] / truth8[good]))
        solvers[solver] = {"trajectory": [(res.report["time_s"]["solve"], err, res.report["solve"]["iterations"])],
                           "compile_s": compile_s - total, "total_s": total}
    return {"problems": [{"photo": n, "face": face, "unknowns": 6 * face * face * 3, "solvers": solvers}],
            "error_definition": "median relative error of front-facing, unsaturated texels vs the area-correct truth "
                                "(one point per solver: the converged fit; compile s = first call minus second)"}


def plot_fit(data):
    probs = data["problems"]
    fig, axes = plt.subplots(1, len(probs), figsize=(6.2 * len(probs), 4.4), squeeze=False)
    rows = []
    names = sorted({name for p in probs for name in p["solvers"]})
    colour = {name: f"C{k}" for k, name in enumerate(names)}  # one colour per solver in every panel
    for ax, p in zip(axes[0], probs):
        for name, s in p["solvers"].items():
            tr = np.asarray([(max(t, 1e-4), e) for t, e, *_ in s["trajectory"]], float)
            ax.loglog(tr[:, 0], tr[:, 1], "o-", ms=3, color=colour[name], label=name)
            rows.append((f"{p['photo']}² → 6×{p['face']}²", name, s.get("compile_s"), tr[-1, 0], tr[-1, 1]))
        lo, hi = ax.get_ylim()
        if hi / lo < 10:  # nearly equal errors: show a decade so the axis is readable
            mid = np.sqrt(lo * hi)
            ax.set_ylim(mid / 4, mid * 4)
        ax.set_title(f"{p['photo']}² photo → 6×{p['face']}² map ({p.get('unknowns', '?')} unknowns)", fontsize=9)
        ax.set_xlabel("solve time after compilation (s)")
        ax.set_ylabel("map error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    plt.show()
    if "error_definition" in data:
        print("error:", data["error_definition"])
    print_table(rows, ["problem", "solver", "compile s", "final time s", "final error"])
    print_targets(data)


fit_data = present("bench_fit", measure_fit, plot_fit)

# %%
print(f"notebook wall time: {time.perf_counter() - T_START:.0f} s")
