"""Benchmark: fitting a cube map to a chrome-ball photo, speed against error.

Same-model problem (the photo rendered from the map it is fitted with, noise-free, weighted
as sigma = 1e-3 relative): a W^2 orthographic photo, a 6 x S^2 x 3 map. Solvers:
  gn / lm          optimistix GaussNewton / LevenbergMarquardt, matrix-free
                   (lineax.Normal(RelativeCG)), our default;
  gn-lineaxcg      GaussNewton with lineax.Normal(lineax.CG) (truncated, fixed steps);
  lm-dense         LevenbergMarquardt with dense QR (materialised Jacobian; small only);
  lbfgs            optimistix LBFGS on the scalar loss;
  adam             optax Adam (the peers' method), lr tuned over a small grid.
Every solver sees the same Jacobi-scaled variables. Reported: compile time, time after
compilation to reach each relative error level (over observed texels), final error.
Writes results/bench_fit.json and results/bench_fit.png.

What a user runs (``--cli``, or ``--cli-only``): whole ``envmap-jax fit`` calls, each in a
fresh process, on a photo of a chrome ball under the analytic procedural sky (HDR EXR,
perspective, outline given): the first call with an empty compile cache, the second
with the cache it left, and one call per face size (``--size S``, cache warm) scored
against the analytic sky rasterised at that face: time against the median relative
radiance error over the texels the photo determines (a Pareto plot,
results/bench_fit_cli.png; JSON results/bench_fit_cli.json), beside the default
(``--size auto``) call's choice.

    python scripts/bench_fit.py [--photo 512] [--size 64] [--quick] [--cli] [--cli-only] [--uncertainty]
                                [--cli-photo 256] [--cli-sizes 8,16,32,64]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from envmap_jax import inverse as F
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball, render_samples
from envmap_jax.inverse import problem as P
from envmap_jax.inverse import solve as S
from envmap_jax.maps.procedural import procedural_sky

LEVELS = (1e-1, 1e-2, 1e-3, 1e-4)


def problem(w, s):
    truth = procedural_sky(s)
    view = ProbeView(w, w, SphereCircle(w / 2, w / 2, w / 2 - 1))
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = render_samples(truth, smp)
    sig = jnp.full_like(y, 1e-3) * jnp.median(y)
    prob = F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), s)
    h = np.asarray(prob.h_data)
    obs = h > 0.05 * np.median(h[h > 0])
    xt = np.asarray(truth.faces)

    def err(x):
        x = np.asarray(x)
        return float(np.linalg.norm((x - xt)[obs]) / np.linalg.norm(xt[obs]))

    return prob, err


def run_optx(prob, err, solver, linear, steps_list, lam=1e-6, cg_steps=100):
    """Time (after compilation) and error after k outer steps, for k in steps_list."""
    cfg = P.SolveConfig(solver=solver, loss="l2", positivity=False, linear=linear, cg_steps=cg_steps)
    args = prob.args(lam)
    x0 = jnp.full((6, prob.size, prob.size, 3), prob.map_scale)
    traj, compile_s = [], None
    for k in steps_list:
        c = cfg._replace(max_steps=k)
        t = time.perf_counter()
        x, st = S._solve_jit(x0, args, c)
        jax.block_until_ready(x)
        tc = time.perf_counter() - t
        t = time.perf_counter()
        x, st = S._solve_jit(x0, args, c)
        jax.block_until_ready(x)
        dt = time.perf_counter() - t
        compile_s = max(compile_s or 0.0, tc - dt)
        traj.append((dt, err(x), int(st.steps)))
        if int(st.steps) < k:
            break  # converged before k steps: more steps change nothing
    return traj, compile_s


def run_first_order(prob, err, kind, iters, lr=None, lam=1e-6, every=10):
    cfg = P.SolveConfig(loss="l2", positivity=False)
    args = prob.args(lam)
    z0 = P.z_from_x(jnp.full((6, prob.size, prob.size, 3), prob.map_scale), args, cfg)
    loss = lambda z: S._loss(z, args, cfg)  # noqa: E731
    traj = []
    if kind == "adam":
        import optax

        opt = optax.adam(lr)
        state = opt.init(z0)

        @jax.jit
        def step(z, s):
            for _ in range(every):
                g = jax.grad(loss)(z)
                u, s = opt.update(g, s)
                z = optax.apply_updates(z, u)
            return z, s

        t = time.perf_counter()
        jax.block_until_ready(step(z0, state))
        compile_s = time.perf_counter() - t
        z, s, elapsed = z0, state, 0.0
        for i in range(iters // every):
            t = time.perf_counter()
            z, s = step(z, s)
            jax.block_until_ready(z)
            elapsed += time.perf_counter() - t
            traj.append((elapsed, err(P.map_from_z(z, args, cfg)), (i + 1) * every))
        return traj, compile_s
    # LBFGS through optimistix: rerun with growing max_steps
    compile_s = None
    for k in iters:
        solver = optx.LBFGS(rtol=1e-8, atol=1e-8)
        fn = jax.jit(lambda z0: optx.minimise(lambda z, _: loss(z), solver, z0, max_steps=k, throw=False).value)
        t = time.perf_counter()
        jax.block_until_ready(fn(z0))
        tc = time.perf_counter() - t
        t = time.perf_counter()
        z = fn(z0)
        jax.block_until_ready(z)
        dt = time.perf_counter() - t
        compile_s = max(compile_s or 0.0, tc - dt)
        traj.append((dt, err(P.map_from_z(z, args, cfg)), k))
    return traj, compile_s


def time_to(traj, level):
    for t, e, _ in traj:
        if e <= level:
            return t
    return None


def _cli_photo(path: str, size: int, fov: float = 20.0):
    """An HDR EXR photo of a chrome ball under the analytic sky, and its outline."""
    from envmap_jax import io
    from envmap_jax.maps.procedural import default_sky
    from envmap_jax.testing import analytic_probe_photo

    # 4x4 sub-pixel samples up to 1k; one per pixel above (a 4096^2 photo at 16 samples
    # would hold 270 M float64 directions).
    photo, view = analytic_probe_photo(default_sky(), size, fov, noise=0.003, supersample=4 if size <= 1024 else 1)
    io.write_image(path, np.asarray(photo.linear), bit_depth=32)
    return view.circle, float(np.median(np.asarray(photo.linear)))


def _cli_call(args: list[str], env: dict) -> tuple[float, int, str]:
    """Wall time of one ``envmap-jax`` call in a fresh process (interpreter start-up and
    imports included), its exit status and stderr."""
    import subprocess
    import sys

    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "envmap_jax.cli", *args], env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, r.returncode, r.stderr.strip()


def _peak_rss_children_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def bench_cli(out_dir: str, photo_size: int, sizes: list[int], fov: float = 20.0) -> dict:
    """Whole ``fit`` calls in fresh processes (module doc)."""
    import tempfile

    from envmap_jax import io
    from envmap_jax.maps.procedural import default_sky

    work = tempfile.mkdtemp(prefix="bench_fit_cli_")
    photo_path = os.path.join(work, "ball.exr")
    circle, _ = _cli_photo(photo_path, photo_size, fov)
    env = dict(os.environ, XDG_CACHE_HOME=os.path.join(work, "cache"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    base = ["fit", photo_path, "--sphere", f"{circle.cx},{circle.cy},{circle.r}", "--fov", f"{fov:g}"]
    calls = {}
    for label in ("first call (empty compile cache)", "second call (compiled)"):
        rep = os.path.join(work, "rep.json")
        t, code, err = _cli_call(base + ["--out", os.path.join(work, "auto.exr"), "--report", rep], env)
        with open(rep) as f:
            report = json.load(f)
        calls[label] = {"wall_s": t, "exit": code, "face_size": report["face"]["size"],
                        "fit_total_s": report["time_s"]["total"], "solve_s": report["time_s"]["solve"],
                        "prior_weight": report["prior_weight"], "face_levels": report["face"]["levels"],
                        "stderr": err[-300:]}
        print(f"  {label}: {t:.1f} s (fit {report['time_s']['total']:.1f} s, face {report['face']['size']})")
    from envmap_jax.maps.procedural import procedural_sky

    pareto = []
    for s in sizes:
        rep = os.path.join(work, f"rep{s}.exr.json")
        outp = os.path.join(work, f"map{s}.exr")
        _cli_call(base + ["--out", outp, "--size", str(s), "--report", rep], env)  # compile for this face
        t, code, err = _cli_call(base + ["--out", outp, "--size", str(s), "--report", rep], env)
        if code != 0:
            pareto.append({"size": s, "error": err[-300:]})
            continue
        est = np.asarray(io.read_envmap(outp).faces, np.float64)
        std = np.asarray(io.read_envmap(os.path.join(work, f"map{s}.uncertainty.exr")).faces, np.float64)
        truth = np.asarray(procedural_sky(s, sky=default_sky(), supersample=8).faces, np.float64)
        scale = float(np.exp(np.median(np.log(np.maximum(truth, 1e-12)) - np.log(np.maximum(est, 1e-12)))))
        seen = std.mean(-1) < 0.1 * np.median(est)
        bright = truth.max(-1) < np.percentile(truth, 99.5)  # the sun's texels: its power, not its radiance
        m = seen[..., None] & bright[..., None]
        rel = np.abs(scale * est - truth)[np.broadcast_to(m, est.shape)] / truth[np.broadcast_to(m, est.shape)]
        with open(rep) as f:
            report = json.load(f)
        pareto.append({"size": s, "wall_s": t, "fit_total_s": report["time_s"]["total"],
                       "median_relative_error": float(np.median(rel)), "observed_fraction": float(seen.mean())})
        print(f"  face {s}: {t:.1f} s, median relative error {np.median(rel):.3%}")
    out = {"photo": photo_size, "fov": fov, "calls": calls, "pareto": pareto, "peak_rss_children_mb": _peak_rss_children_mb(),
           "targets": {"first_call_s": {"target": 10.0, "measured": calls["first call (empty compile cache)"]["wall_s"]},
                       "second_call_s": {"target": 5.0, "measured": calls["second call (compiled)"]["wall_s"]}}}
    os.makedirs(out_dir, exist_ok=True)
    name = "bench_fit_cli" if photo_size == 256 else f"bench_fit_cli_{photo_size}"
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
        json.dump(out, f, indent=1)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ok = [p for p in pareto if "wall_s" in p]
        fig, ax = plt.subplots(figsize=(5.5, 4))
        ax.plot([p["wall_s"] for p in ok], [p["median_relative_error"] for p in ok], "o-")
        for p in ok:
            ax.annotate(f"face {p['size']}", (p["wall_s"], p["median_relative_error"]))
        auto = calls["second call (compiled)"]
        ax.axvline(auto["wall_s"], color="grey", ls=":", label=f"--size auto (face {auto['face_size']})")
        ax.set_xlabel("whole fit call, compiled (s)")
        ax.set_ylabel("median relative radiance error")
        ax.set_yscale("log")
        ax.set_title(f"{photo_size}^2 photo: time vs error over face sizes")
        ax.legend()
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, name + ".png"), dpi=110)
    except Exception as exc:  # the plot is a convenience
        print("plot skipped:", exc)
    shutil.rmtree(work, ignore_errors=True)
    return out


def bench_uncertainty(out_dir: str, photo_size: int = 256, fov: float = 20.0) -> dict:
    """The coarse posterior std (``coarse_posterior_std``, used above ``uncertainty_max_face``)
    against the exact one: the photo's auto fit (face 64) with its std computed exactly and
    estimated from face 32; the ratio over the texels the exact std calls observed."""
    import dataclasses
    import tempfile

    from envmap_jax.inverse import FitConfig, fit_probe
    from envmap_jax.inverse.uncertainty import observed_texels

    path = os.path.join(tempfile.mkdtemp(prefix="bench_fit_unc_"), "ball.exr")
    circle, _ = _cli_photo(path, photo_size, fov)
    sphere = (circle.cx, circle.cy, circle.r)
    exact = fit_probe(path, sphere=sphere, fov=fov)
    face = exact.report.to_dict()["face"]["size"]
    t0 = time.perf_counter()
    coarse = fit_probe(path, dataclasses.replace(FitConfig(), uncertainty_max_face=face // 2), sphere=sphere, fov=fov)
    e = np.asarray(exact.uncertainty.faces, np.float64).mean(-1)
    c = np.asarray(coarse.uncertainty.faces, np.float64).mean(-1)
    seen = observed_texels(np.asarray(exact.uncertainty.faces), exact.map.faces)
    ratio = c[seen] / e[seen]
    out = {"photo": photo_size, "face": face, "coarse_face": face // 2,
           "methods": [exact.report.to_dict()["uncertainty"], coarse.report.to_dict()["uncertainty"]],
           "uncertainty_s": {"exact": exact.report.time_s["uncertainty"], "coarse": coarse.report.time_s["uncertainty"]},
           "observed_fraction": float(seen.mean()),
           "ratio_coarse_over_exact": {"p10": float(np.percentile(ratio, 10)), "median": float(np.median(ratio)),
                                       "p90": float(np.percentile(ratio, 90))},
           "unobserved_median_ratio": float(np.median(c[~seen] / e[~seen])) if (~seen).any() else None,
           "wall_s": time.perf_counter() - t0}
    print(f"  coarse / exact std on observed texels: median {out['ratio_coarse_over_exact']['median']:.3f}, "
          f"10-90 % {out['ratio_coarse_over_exact']['p10']:.3f}-{out['ratio_coarse_over_exact']['p90']:.3f}")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "bench_fit_uncertainty.json"), "w") as f:
        json.dump(out, f, indent=1)
    shutil.rmtree(os.path.dirname(path), ignore_errors=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--photo", type=int, default=512)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--quick", action="store_true", help="fewer Adam iterations / solvers")
    ap.add_argument("--out", default="results", help="folder for bench_fit.json / .png")
    ap.add_argument("--cli", action="store_true", help="also time whole `envmap-jax fit` calls (fresh processes)")
    ap.add_argument("--cli-only", action="store_true", help="only the whole-call timings")
    ap.add_argument("--uncertainty", action="store_true", help="only the coarse-vs-exact posterior std check")
    ap.add_argument("--cli-photo", type=int, default=256)
    ap.add_argument("--cli-sizes", default="8,16,32,64")
    a = ap.parse_args()
    if a.uncertainty:
        print("posterior std, coarse against exact:")
        bench_uncertainty(a.out)
        return
    if a.cli or a.cli_only:
        print(f"whole fit calls, {a.cli_photo}^2 photo:")
        bench_cli(a.out, a.cli_photo, [int(v) for v in a.cli_sizes.split(",") if v])
        if a.cli_only:
            return
    results = {"device": str(jax.devices()[0]), "cores": os.cpu_count(), "problems": []}

    rows = []
    configs = [(a.photo, a.size), (128, 8)]
    for w, s in configs:
        prob, err = problem(w, s)
        entry = {"photo": w, "face": s, "unknowns": 6 * s * s * 3, "pixels": prob.op.num_pixels, "solvers": {}}
        methods = [("gn", "gn", "relcg"), ("lm", "lm", "relcg"), ("gn-lineaxcg", "gn", "cg")]
        if s <= 8:
            methods.append(("lm-dense", "lm", "qr"))
        for name, solver, linear in methods:
            steps = [1, 2, 3, 4, 6, 10] if linear != "qr" else [1, 2, 4, 8, 16]
            traj, comp = run_optx(prob, err, solver, linear, steps, cg_steps=30 if linear == "cg" else 100)
            entry["solvers"][name] = {"trajectory": traj, "compile_s": comp}
        lb_iters = [10, 30, 100] if a.quick else [10, 30, 100, 300]
        traj, comp = run_first_order(prob, err, "lbfgs", lb_iters)
        entry["solvers"]["lbfgs"] = {"trajectory": traj, "compile_s": comp}
        best = None
        for lr in ([3e-1] if a.quick else [3e-2, 3e-1, 3.0]):
            traj, comp = run_first_order(prob, err, "adam", 300 if a.quick else 1000, lr=lr)
            if best is None or traj[-1][1] < best[0][-1][1]:
                best = (traj, comp, lr)
        entry["solvers"]["adam"] = {"trajectory": best[0], "compile_s": best[1], "lr": best[2]}
        for name, v in entry["solvers"].items():
            tr = v["trajectory"]
            v["final_error"] = tr[-1][1]
            v["final_time_s"] = tr[-1][0]
            v["time_to"] = {f"{lv:g}": time_to(tr, lv) for lv in LEVELS}
            rows.append((w, s, name, v["compile_s"], v["final_time_s"], v["final_error"], v["time_to"]))
        results["problems"].append(entry)

    print(f"{'photo':>5} {'face':>4} {'solver':<12} {'compile s':>9} {'time s':>8} {'final err':>10}  time to 1e-1/1e-2/1e-3/1e-4")
    for w, s, name, c, t, e, tt in rows:
        ts = " / ".join("-" if tt[k] is None else f"{tt[k]:.2f}" for k in tt)
        print(f"{w:>5} {s:>4} {name:<12} {c or 0:>9.1f} {t:>8.2f} {e:>10.2e}  {ts}")
    big = results["problems"][0]["solvers"]
    gn_t = big["gn"]["time_to"]
    adam_t = big["adam"]["time_to"]
    lv = min((k for k in gn_t if gn_t[k] is not None and adam_t[k] is not None), key=float, default=None)
    speedup = (adam_t[lv] / gn_t[lv]) if lv else None
    bound = None
    if speedup is None and gn_t.get("0.1") is not None:
        # Adam never reached even 10 % error: its whole run over GN's time to 10 % is a lower bound.
        bound = big["adam"]["final_time_s"] / gn_t["0.1"]
    results["targets"] = {
        "solve_time_s": {"target": 3.0, "measured_gn": big["gn"]["final_time_s"]},
        "speedup_vs_adam": {"target": 10.0, "measured": speedup, "at_error": lv, "lower_bound_if_adam_never_reached_1e-1": bound,
                            "adam_final_error": big["adam"]["final_error"], "gn_final_error": big["gn"]["final_error"]},
        "compile_s": {"target": 20.0, "measured_gn": big["gn"]["compile_s"]},
    }
    print("targets:", json.dumps(results["targets"]))
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "bench_fit.json"), "w") as f:
        json.dump(results, f, indent=1)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(results["problems"]), figsize=(6 * len(results["problems"]), 4.5))
        for ax, entry in zip(np.atleast_1d(axes), results["problems"]):
            for name, v in entry["solvers"].items():
                tr = np.asarray([(max(t, 1e-4), e) for t, e, _ in v["trajectory"]])
                ax.loglog(tr[:, 0], tr[:, 1], "o-", label=name)
            ax.set_xlabel("time after compilation (s)")
            ax.set_ylabel("relative error (observed texels)")
            ax.set_title(f"{entry['photo']}^2 photo -> 6x{entry['face']}^2 map")
            ax.legend()
        fig.tight_layout()
        fig.savefig(os.path.join(a.out, "bench_fit.png"), dpi=110)
    except Exception as exc:  # the plot is a convenience
        print("plot skipped:", exc)


if __name__ == "__main__":
    main()
