"""Benchmark: the shared real chrome-ball photos, as a user runs them.

Per photo (or bracket set) of ../shared/data/probes:
  detection   outline error against the reference circle (FrostKiwi: from the crop numbers
              in SOURCES.md; max radial distance of the fitted ellipse from it, in % of the
              radius), confidence, time;
  noise       the photo's noise model (envmap_jax.inverse.noise.estimate_photo_noise):
              JPEG quality, sensor read noise, median per-pixel sigma (code units);
  clipping    the lower bound on the brightest clipped light's power
              (envmap_jax.inverse.photo.clipped_light_bound, reflectance 1: valid for any ball);
  brackets    the exposure times used and how (EXIF / measured), the response's exponent;
  fit         one whole ``envmap-jax fit`` call in a fresh process (so the benchmark follows
              the pipeline whatever its Python signature): exit code, the face and the final
              fit's chi2/N from its report,
              the brightest light's power in the fitted map (luminance x sr over the texels
              within half of its peak), wall time and peak memory (VmHWM of the child,
              sampled every 50 ms).

Writes notebooks/results/bench_fit_real.{json,png} and prints a Markdown table.

    python scripts/bench_fit_real.py [--quick] [--no-fit] [--timeout 600] [--fit-args '...' --tag T]

``--quick``: tokyo, the olapietka crops (rec1-3, measured exposures) and two everett crops.
The full run then fits every other image under probes/ alone, with no hints (``--no-sweep``
skips it): exit status, time, and the command's last line on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "probes"
OUT = ROOT / "notebooks" / "results"

CROPS = {"tokyo": (32, 39, 63, 17, 2960), "lamp": (151, 110, 145, 119, 4096),
         "room": (71, 62, 62, 74, 4096), "tisch": (84, 150, 116, 118, 4000)}


def cases(quick: bool):
    fk = ["tokyo"] if quick else ["tokyo", "lamp", "room", "tisch"]
    out = [{"name": f"frostkiwi/{n}", "files": [DATA / "frostkiwi_mirrorball" / f"{n}.jpg"], "ref": n} for n in fk]
    out.append({"name": "olapietka/rec1-3", "files": [DATA / "olapietka_multiexposure" / f"rec{i}.jpg" for i in (1, 2, 3)]})
    if not quick:
        out.append({"name": "olapietka/raw1-3", "files": [DATA / "olapietka_multiexposure" / f"raw{i}.jpg" for i in (1, 2, 3)]})
    for i in ((0, 12) if quick else (0, 6, 12, 18, 24)):
        out.append({"name": f"everett/dir_{i}", "files": [DATA / "multi_illumination_everett_kitchen2" / "probes" /
                                                          f"dir_{i}_chrome32.jpg"]})
    return out


def sweep_files(covered) -> list[Path]:
    """Every image under ../shared/data/probes that no case above fits (the other everett
    crops and scene photos, the thumbnail, the label map, the olapietka background plate):
    the done-when's "every photo, no hints"."""
    done = {Path(f).resolve() for c in covered for f in c["files"]}
    exts = {".jpg", ".jpeg", ".png", ".exr", ".hdr", ".tif", ".tiff"}
    return sorted(p for p in DATA.rglob("*") if p.suffix.lower() in exts and p.resolve() not in done)


def reference(name):
    t, b, l, r, n = CROPS[name]
    return (l + n - r) / 2, (t + n - b) / 2, ((n - r - l) + (n - b - t)) / 4


def brightest_light_power(path: Path) -> float | None:
    """Luminance x sr of the fitted map's brightest light: the texels within half of the
    peak luminance, connected or not (the map is small)."""
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_cube

    env = read_envmap(path)
    cube = env if hasattr(env, "faces") else to_cube(env, 64)
    faces = np.asarray(cube.faces, np.float64)
    lum = faces[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    from envmap_jax.maps.cubemap import solid_angles64

    omega = solid_angles64(faces.shape[1])
    sel = lum >= 0.5 * lum.max()
    return float((lum * omega)[sel].sum())


def run_fit(files, workdir: Path, timeout: int, extra: list[str]):
    out = workdir / "map.exr"
    rep = workdir / "report.json"
    cmd = [sys.executable, "-m", "envmap_jax.cli", "fit", *map(str, files), "--out", str(out), "--report", str(rep), *extra]
    t0 = time.perf_counter()
    with open(workdir / "stdout", "w") as so, open(workdir / "stderr", "w") as se:
        proc = subprocess.Popen(cmd, stdout=so, stderr=se, text=True)
        deadline = t0 + timeout
        hwm = 0
        while True:
            # the child's peak RSS: VmHWM of its own address space (rusage's maxrss would
            # also count the pre-exec copy of this, much larger, benchmark process)
            try:
                with open(f"/proc/{proc.pid}/status") as fh:
                    hwm = max(hwm, next(int(ln.split()[1]) for ln in fh if ln.startswith("VmHWM")))
            except (OSError, StopIteration):
                pass
            pid, status, _ = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                os.wait4(proc.pid, 0)
                return {"exit": "timeout", "time_s": float(timeout)}
            time.sleep(0.05)
    dt = time.perf_counter() - t0
    err = (workdir / "stderr").read_text().strip()
    res = {"exit": os.waitstatus_to_exitcode(status), "time_s": dt, "peak_rss_mib": hwm / 1024.0 if hwm else None,
           "stderr": err.splitlines()[-3:] if err else []}
    if rep.exists():
        report = json.loads(rep.read_text())
        # The final fit's misfit (the report also holds each face level's least-smoothed
        # misfit under face.levels, which a search for the first such key would return).
        res["chi2_per_datum"] = (report.get("residual") or {}).get("chi2_per_datum")
        res["face"] = (report.get("face") or {}).get("size")
        res["prior_weight"] = report.get("prior_weight")
        noise = report.get("noise_estimate") or {}
        res["model_error"] = noise.get("model_error")
        res["model_error_rule"] = noise.get("model_error_rule")
    if out.exists():
        try:
            res["light_power"] = brightest_light_power(out)
        except Exception as exc:  # noqa: BLE001  (report, do not stop the benchmark)
            res["light_power_error"] = str(exc)
    return res


def analyse(case, fit: bool, timeout: int, extra: list[str]):
    from envmap_jax.errors import EnvmapError
    from envmap_jax.inverse.detect import detect_sphere
    from envmap_jax.inverse.noise import estimate_photo_noise
    from envmap_jax.inverse.photo import clipped_light_bound, load_photo, merge_exposures
    from envmap_jax.inverse.response import srgb_oetf

    row = {"name": case["name"], "files": [str(f.relative_to(DATA)) for f in case["files"]]}
    photos = [load_photo(f) for f in case["files"]]
    code = srgb_oetf(np.asarray(photos[0].linear, np.float64))
    row["size"] = [photos[0].width, photos[0].height]
    t0 = time.perf_counter()
    noise = estimate_photo_noise(code)
    row["noise"] = {"time_s": time.perf_counter() - t0, "jpeg_quality": noise.jpeg_quality,
                    "read_noise": [round(v, 5) for v in noise.read], "sigma_median": float(np.median(noise.sigma))}
    photo = photos[0]
    if len(photos) > 1:
        t0 = time.perf_counter()
        m = merge_exposures(photos)
        photo = m.photo
        row["brackets"] = {"time_s": time.perf_counter() - t0, "exposure_times": list(m.exposure_times),
                           "source": m.response.exposure_source, "gamma": [float(g) for g in m.response.gamma()],
                           "notes": list(m.notes)}
    t0 = time.perf_counter()
    try:
        det = detect_sphere(np.asarray(photo.linear), linear=True)
        row["detect"] = {"time_s": time.perf_counter() - t0, **det.to_dict()}
        if "ref" in case:
            cx, cy, r = reference(case["ref"])
            phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
            ref_pts = np.stack([cx + r * np.cos(phi), cy + r * np.sin(phi)], -1)
            row["detect"]["outline_error_pct"] = 100.0 * float(np.abs(det.ellipse.radial_distance(ref_pts)).max()) / r
        bound = clipped_light_bound(photo, det.circle)
        row["clipped"] = None if bound is None else bound.to_dict()
    except EnvmapError as exc:
        row["detect"] = {"time_s": time.perf_counter() - t0, "error": str(exc)}
    if fit:
        with tempfile.TemporaryDirectory() as tmp:
            row["fit"] = run_fit(case["files"], Path(tmp), timeout, extra)
    return row


def fmt(v, spec=".3g"):
    return "-" if v is None else (format(v, spec) if isinstance(v, (int, float)) else str(v))


def _weight(pw) -> str:
    """The prior weight's value, with the bound it sits at (a warning in the report)."""
    if not isinstance(pw, dict) or pw.get("value") is None:
        return "-"
    tag = " (floor)" if pw.get("at_floor") else " (ceiling)" if pw.get("at_ceiling") else ""
    return f"{pw['value']:.3g}{tag}"


def table(rows) -> str:
    head = ("| photo | size | outline err % | conf | JPEG q | sigma (code) | clipped bound | exposures | "
            "fit exit | face | chi2/N | model error k | prior weight | light power | time s | peak MiB |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        d, f, b = r.get("detect", {}), r.get("fit", {}), r.get("brackets")
        cl = r.get("clipped")
        lines.append("| " + " | ".join([
            r["name"], f"{r['size'][0]}x{r['size'][1]}", fmt(d.get("outline_error_pct"), ".2f"),
            fmt(d.get("confidence"), ".2f") if "error" not in d else "not found",
            fmt(r["noise"]["jpeg_quality"]), fmt(r["noise"]["sigma_median"], ".4f"),
            "-" if not cl else f">= {cl['luminance_power_lower_bound']:.3g}",
            "-" if not b else f"{b['source']} " + ",".join(f"{t:.3g}" for t in b["exposure_times"]),
            fmt(f.get("exit")), fmt(f.get("face")), fmt(f.get("chi2_per_datum"), ".3g"), fmt(f.get("model_error"), ".3g"),
            _weight(f.get("prior_weight")), fmt(f.get("light_power"), ".3g"),
            fmt(f.get("time_s"), ".1f"), fmt(f.get("peak_rss_mib"), ".0f")]) + " |")
    return "\n".join(lines)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    names = [r["name"] for r in rows]
    x = np.arange(len(rows))
    ax[0].bar(x, [r.get("detect", {}).get("confidence", 0) for r in rows])
    ax[0].set_title("detection confidence")
    ax[1].bar(x, [r["noise"]["sigma_median"] for r in rows])
    ax[1].set_title("median noise sigma (code units)")
    chi = [r.get("fit", {}).get("chi2_per_datum") for r in rows]
    ax[2].bar(x, [c if isinstance(c, (int, float)) else 0 for c in chi])
    ax[2].axhline(1.0, color="k", lw=0.8)
    ax[2].set_yscale("log")
    ax[2].set_title("fit chi2/N (envmap-jax fit)")
    for a in ax:
        a.set_xticks(x)
        a.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-fit", action="store_true", help="detection, noise and bounds only")
    ap.add_argument("--timeout", type=int, default=600, help="seconds per envmap-jax fit call")
    ap.add_argument("--fit-args", default="", help="extra `envmap-jax fit` flags, e.g. '--model-error auto' "
                    "(the results then go to bench_fit_real_<tag>.json, --tag)")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--no-sweep", action="store_true",
                    help="skip the sweep: every other image under probes/ fitted alone, with no hints (full run only)")
    ap.add_argument("--sweep-only", action="store_true", help="only the sweep (to bench_fit_real_sweep.json)")
    args = ap.parse_args(argv)
    extra = args.fit_args.split()
    if not DATA.exists():
        print(f"real data not found at {DATA}", file=sys.stderr)
        return 2
    rows = []
    for case in ([] if args.sweep_only else cases(args.quick)):
        t0 = time.perf_counter()
        row = analyse(case, not args.no_fit, args.timeout, extra)
        rows.append(row)
        print(f"{case['name']}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    sweep = []
    if not args.quick and not args.no_sweep and not args.no_fit:
        for f in sweep_files(cases(False)):
            with tempfile.TemporaryDirectory() as tmp:
                res = run_fit([f], Path(tmp), args.timeout, extra)
            sweep.append({"file": str(f.relative_to(DATA)), **res})
            print(f"sweep {f.name}: exit {res['exit']} in {res['time_s']:.1f} s", file=sys.stderr, flush=True)
    import platform

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), platform.processor())
    OUT.mkdir(parents=True, exist_ok=True)
    suffix = ("_quick" if args.quick else "_sweep" if args.sweep_only else "") + (f"_{args.tag}" if args.tag else "")
    (OUT / f"bench_fit_real{suffix}.json").write_text(json.dumps({"cpu": cpu, "quick": args.quick, "fit_args": extra,
                                                                 "rows": rows, "sweep": sweep}, indent=1,
                                                                 default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    if rows:
        plot(rows, OUT / f"bench_fit_real{suffix}.png")
    print(f"CPU: {cpu}\n")
    print(table(rows))
    if sweep:
        print("\n| file (fitted alone, no hints) | exit | time s | what the command said |\n|---|---|---|---|")
        for r in sweep:
            said = r["stderr"][-1] if r.get("stderr") else ""
            print(f"| {r['file']} | {r['exit']} | {r['time_s']:.1f} | {said[:160]} |")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
