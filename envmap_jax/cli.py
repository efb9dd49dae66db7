"""The ``envmap-jax`` command (DESIGN.md's stable contract).

    envmap-jax info FILE [--json]
    envmap-jax convert IN OUT --to {latlong,cube,faces,cross-h,cross-v,strip,angular,mirrorball}
               [--size N] [--convention NAME] [--from-convention NAME] [--rotate YAW,PITCH,ROLL]
    envmap-jax render ENV OUT --object {sphere,MESH_FILE} --material SPEC [--size W,H] [--spp N]
               [--eye X,Y,Z] [--target X,Y,Z] [--up X,Y,Z] [--fov DEG | --orthographic]
    envmap-jax irradiance ENV OUT [--method {auto,sh,exact}] [--order L] [--size N] [--sh-json F]
    envmap-jax fit PHOTO [PHOTO ...] --out ENV [--size N|auto] [--sphere CX,CY,R|auto]
               [--fov DEG | --orthographic] [--ball SPEC] [--report F]
               [--roughness R|fit] [--model cube|sh] [--sh-order L|auto] [--lights K|auto]
               [--views [--rotations F.json]] [--loss ...] [--prior-weight ...]
               (also writes ENV's stem + .uncertainty and .residual.exr; several PHOTOs are
               exposure brackets of one view, or with --views separate views of the ball:
               then .residual.viewI.exr per view and CX,CY,R;CX,CY,R;... per view)
    envmap-jax demo [--out DIR]

Every command exits with status 2 and one line on stderr for bad input, never writes a
partial output file (outputs are written to a temporary name, then renamed) and never
overwrites an input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from .errors import EnvmapError, ImageWriteError


class _UsageError(EnvmapError):
    """A command-line value that cannot be parsed."""


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise _UsageError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def _check_distinct(inputs: list[str], outputs: list[str]) -> None:
    for out in outputs:
        for inp in inputs:
            if os.path.exists(inp) and os.path.exists(out) and os.path.samefile(inp, out):
                raise ImageWriteError(f"output {out} is the input {inp}; refusing to overwrite an input")
            if os.path.abspath(inp) == os.path.abspath(out):
                raise ImageWriteError(f"output {out} is the input {inp}; refusing to overwrite an input")


def _write_text_atomic(path: str, text: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ImageWriteError(f"cannot write {path}: folder {folder} does not exist")
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise ImageWriteError(f"cannot write {path}: {e.strerror or e}") from None


# ------------------------------------------------------------------------------ commands


def _cmd_info(args) -> int:
    from .io import envmap_info

    info = envmap_info(args.file)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    for key, val in info.items():
        if isinstance(val, float):
            val = f"{val:.6g}"
        elif isinstance(val, (list, tuple)) and val and isinstance(val[0], float):
            val = ", ".join(f"{v:.6g}" for v in val)
        print(f"{key:>16}: {val}")
    return 0


def _cmd_convert(args) -> int:
    from .io import read_envmap, write_envmap
    from .maps import rotate_env

    _check_distinct([args.input], [args.output])
    # --convention names the convention of the lat-long side: the output when writing
    # lat-long, otherwise the input (it only affects lat-long files).
    to_latlong = args.to == "latlong"
    in_conv = args.from_convention or (args.convention if args.convention and not to_latlong else "openexr")
    out_conv = (args.convention or "openexr") if to_latlong else "openexr"
    env = read_envmap(args.input, convention=in_conv)
    if args.rotate:
        yaw, pitch, roll = _floats(args.rotate, 3, "--rotate")
        env = rotate_env(env, yaw=yaw, pitch=pitch, roll=roll)
    layout = {"cube": "cube"}.get(args.to, args.to)
    write_envmap(args.output, env, layout=layout, size=args.size, protect=[args.input], convention=out_conv)
    print(f"wrote {args.output} ({args.to})")
    return 0


def _cmd_render(args) -> int:
    from .render.render import render_to_file

    _check_distinct([args.env] + ([args.object] if args.object != "sphere" else []), [args.output])
    summary = render_to_file(
        args.env,
        args.output,
        object=args.object,
        material=args.material,
        size=args.size,
        spp=args.spp,
        eye=args.eye,
        target=args.target,
        up=args.up,
        fov=args.fov,
        orthographic=args.orthographic,
        exposure=args.exposure,
        method=args.method,
    )
    extra = ", ".join(f"{k} {v}" for k, v in summary.items() if k in ("seconds", "coverage", "method"))
    print(f"wrote {args.output}" + (f" ({extra})" if extra else ""))
    return 0


def _cmd_irradiance(args) -> int:
    from .io import read_envmap, write_envmap
    from .lighting.sh_export import irradiance_command, to_json

    outs = [args.output] + ([args.sh_json] if args.sh_json else [])
    _check_distinct([args.env], outs)
    if args.size < 1:
        raise _UsageError(f"--size must be a positive integer, got {args.size}")
    if args.order is not None and args.order < 0:
        raise _UsageError(f"--order must be >= 0, got {args.order}")
    env = read_envmap(args.env)
    cube, report = irradiance_command(env, method=args.method, order=args.order, size=args.size)
    write_envmap(args.output, cube, protect=[args.env])
    if args.sh_json:
        _write_text_atomic(args.sh_json, to_json(report))
    if "family" in report:
        choice = (f"{report['family']} model, {report['num_lights_total']} lights + SH order {report['order']}, "
                  f"estimated mean/max error {100 * report['est_mean']:.2f}%/{100 * report['est_max']:.2f}%")
    else:
        choice = f"order {report.get('order', '')}".strip()
    print(f"wrote {args.output} (method {args.method}: {choice})")
    return 0


def _fit_side_paths(out: str, views: int = 1) -> tuple[str, list[str]]:
    """Where ``fit`` writes the uncertainty map and the residual image(s), beside OUT."""
    root, ext = os.path.splitext(out)
    resid = [f"{root}.residual.exr"] if views <= 1 else [f"{root}.residual.view{i}.exr" for i in range(views)]
    return f"{root}.uncertainty{ext or '.exr'}", resid


def _auto_or_int(text: str, name: str, low: int, high: int):
    if text == "auto":
        return "auto"
    try:
        v = int(text)
    except ValueError:
        raise _UsageError(f"{name} must be 'auto' or an integer in [{low}, {high}]; got {text!r}") from None
    if not (low <= v <= high):
        raise _UsageError(f"{name} must be 'auto' or an integer in [{low}, {high}]; got {text!r}")
    return v


def _read_rotations(path: str, n: int) -> list:
    """``--rotations F.json``: a list of ``n`` entries, each a 3x3 camera-to-map rotation
    (nested lists) or null (estimated)."""
    import numpy as np

    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise _UsageError(f"--rotations: no such file {path!r}") from None
    except (OSError, ValueError) as e:
        raise _UsageError(f"--rotations: {path!r} is not readable JSON ({e})") from None
    if not isinstance(data, list) or len(data) != n:
        raise _UsageError(f"--rotations: {path!r} must hold a list of {n} entries (a 3x3 rotation or null per view)")
    out = []
    for i, r in enumerate(data):
        if r is None:
            out.append(None)
            continue
        a = np.asarray(r, dtype=float) if isinstance(r, list) else None
        if a is None or a.shape != (3, 3):
            raise _UsageError(f"--rotations: entry {i} of {path!r} is not a 3x3 matrix or null")
        out.append(a)
    return out


def _cmd_fit(args) -> int:
    import numpy as np

    from .inverse import fit_probe
    from .io import write_envmap, write_image

    n_views = len(args.photos) if args.views else 1
    std_path, resid_paths = _fit_side_paths(args.out, n_views)
    outs = [args.out, std_path, *resid_paths] + ([args.report] if args.report else [])
    _check_distinct(list(args.photos), outs)
    if args.rotations and not args.views:
        raise _UsageError("--rotations describes separate views: add --views")
    if args.sphere == "auto":
        sphere = "auto"
    elif args.views:
        parts = args.sphere.split(";")
        if len(parts) != n_views:
            raise _UsageError(f"--sphere with --views needs one CX,CY,R per photo separated by ';' ({n_views}), or auto")
        sphere = [tuple(_floats(p, 3, "--sphere")) for p in parts]
    else:
        sphere = _floats(args.sphere, 3, "--sphere")
    if args.size == "auto":
        size = "auto"
    else:
        try:
            size = int(args.size)
        except ValueError:
            raise _UsageError(f"--size must be a positive integer or 'auto', got {args.size!r}") from None
        if size < 1:
            raise _UsageError(f"--size must be a positive integer or 'auto', got {args.size!r}")
    photos = args.photos[0] if len(args.photos) == 1 else list(args.photos)
    prior_weight = args.prior_weight
    if prior_weight not in ("auto", "discrepancy", "gcv", "misfit"):
        prior_weight = _floats(prior_weight, 1, "--prior-weight")[0]
        if not (prior_weight >= 0 and math.isfinite(prior_weight)):
            raise _UsageError(f"--prior-weight must be auto, discrepancy, gcv, misfit or a number >= 0; got {args.prior_weight!r}")
    if not (args.model_error >= 0 and math.isfinite(args.model_error)):
        raise _UsageError(f"--model-error must be a number >= 0; got {args.model_error}")
    roughness = None
    if args.roughness is not None:
        roughness = "fit" if args.roughness == "fit" else _floats(args.roughness, 1, "--roughness")[0]
        if roughness != "fit" and not (0.0 <= roughness <= 1.0):
            raise _UsageError(f"--roughness must be a number in [0, 1] or 'fit'; got {args.roughness!r}")
    sh_order = _auto_or_int(args.sh_order, "--sh-order", 0, 8)
    lights = _auto_or_int(args.lights, "--lights", 0, 8)
    if args.model != "sh" and (args.sh_order != "auto" or args.lights != "auto"):
        raise _UsageError("--sh-order and --lights apply to --model sh")
    rotations = _read_rotations(args.rotations, n_views) if args.rotations else None
    result = fit_probe(photos, size=size, sphere=sphere, fov=args.fov, orthographic=args.orthographic or None,
                       ball=args.ball, model_error=args.model_error, progress=args.progress, loss=args.loss,
                       prior_weight=prior_weight, roughness=roughness, model=args.model, sh_order=sh_order,
                       num_lights=lights, views=args.views, rotations=rotations)
    write_envmap(args.out, result.map, protect=args.photos)
    written = {"map": args.out}
    if result.uncertainty is not None:
        write_envmap(std_path, result.uncertainty, protect=args.photos)
        written["uncertainty"] = std_path
    residuals = result.residual if isinstance(result.residual, list) else [result.residual]
    for path, img in zip(resid_paths, residuals):
        write_image(path, np.nan_to_num(np.asarray(img), nan=0.0), protect=args.photos)
    written["residual"] = resid_paths if args.views else resid_paths[0]
    report = dict(result.report, outputs=written)
    if args.report:
        _write_text_atomic(args.report, json.dumps(report, indent=2, default=str))
    sph = report.get("sphere", {})
    extra = "" if result.uncertainty is not None else f" (no uncertainty map: {report['uncertainty']['method']})"
    print(f"wrote {args.out} (face {result.map.size}), "
          + ", ".join(p for p in [written.get("uncertainty")] + resid_paths if p) + extra
          + (f"; sphere {sph}" if sph else ""))
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.out)
    return 0


# ------------------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="envmap-jax", description="Differentiable environment lighting in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="format, layout, size and radiance statistics of a map")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("convert", help="convert between layouts, conventions and orientations")
    s.add_argument("input")
    s.add_argument("output")
    s.add_argument("--to", required=True, choices=["latlong", "cube", "faces", "cross-h", "cross-v", "strip", "angular", "mirrorball"])
    s.add_argument("--size", type=int, default=None, help="lat-long height, cube face size or probe width")
    s.add_argument("--convention", default=None,
                   help="lat-long convention of the output when --to latlong, else of a lat-long input "
                        "(openexr = mitsuba, skylibs = nvdiffrec = usc, threejs, blender, py360convert)")
    s.add_argument("--from-convention", default=None, help="lat-long convention of the input")
    s.add_argument("--rotate", default=None, metavar="YAW,PITCH,ROLL", help="rotate the map (degrees)")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("render", help="render a sphere or a mesh under a map")
    s.add_argument("env")
    s.add_argument("output")
    s.add_argument("--object", required=True, help="'sphere' or a mesh file (OBJ, PLY, STL, GLB)")
    s.add_argument("--material", required=True, help="mirror, chrome, conductor:gold, ggx:0.2, diffuse:0.8, plastic:0.5,0.1, ...")
    s.add_argument("--size", default="512,512", metavar="W,H")
    s.add_argument("--spp", type=int, default=4)
    s.add_argument("--eye", default="0,0,4")
    s.add_argument("--target", default="0,0,0")
    s.add_argument("--up", default="0,1,0")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--fov", type=float, default=30.0, help="vertical field of view in degrees")
    g.add_argument("--orthographic", action="store_true")
    s.add_argument("--exposure", type=float, default=0.0, help="stops, for .png/.jpg output")
    s.add_argument("--method", default="fast", choices=["fast", "reference"],
                   help="GGX shading: split-sum prefiltered map, or importance-sampled reference")
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("irradiance", help="diffuse irradiance map (and SH coefficients)")
    s.add_argument("env")
    s.add_argument("output")
    s.add_argument("--method", default="auto", choices=["auto", "sh", "exact"])
    s.add_argument("--order", type=int, default=None)
    s.add_argument("--size", type=int, default=32)
    s.add_argument("--sh-json", default=None, metavar="F")
    s.set_defaults(func=_cmd_irradiance)

    s = sub.add_parser("fit", help="recover an HDR map from photos of a shiny sphere")
    s.add_argument("photos", nargs="+")
    s.add_argument("--out", required=True)
    s.add_argument("--size", default="auto")
    s.add_argument("--sphere", default="auto", metavar="CX,CY,R")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--fov", type=float, default=None, help="the photo's vertical field of view in degrees (default: from EXIF, else orthographic)")
    g.add_argument("--orthographic", action="store_true")
    s.add_argument("--ball", default="chrome",
                   help="chrome (default), mirror, another conductor, NAME*SCALE, or a rough ball: chrome:0.3, ggx:0.2")
    s.add_argument("--roughness", default=None, metavar="R|fit",
                   help="the ball's GGX roughness (perceptual, alpha = r^2), or fit: the roughest ball that fits the photo")
    s.add_argument("--model", default="cube", choices=["cube", "sh"],
                   help="cube texels (default) or SH plus spherical-Gaussian lights (smooth balls)")
    s.add_argument("--sh-order", default="auto", metavar="L|auto", help="with --model sh: SH order (auto: BIC)")
    s.add_argument("--lights", default="auto", metavar="K|auto",
                   help="with --model sh: number of lights (auto: BIC; with --sh-order auto, a given K is the most)")
    s.add_argument("--views", action="store_true",
                   help="the PHOTOs are separate views of the ball (rotations and exposures estimated), not brackets")
    s.add_argument("--rotations", default=None, metavar="F.json",
                   help="with --views: JSON list, per view a 3x3 camera-to-map rotation or null (estimated)")
    s.add_argument("--report", default=None, metavar="F", help="JSON report of the fit")
    s.add_argument("--model-error", type=float, default=0.02,
                   help="model error relative to the local maximum, added to the noise (default 0.02)")
    s.add_argument("--loss", default="auto", choices=["auto", "l2", "huber", "cauchy"],
                   help="data loss (auto: l2; a robust loss drops a sun's energy, and several views' photographers are masked)")
    s.add_argument("--prior-weight", default="auto", metavar="W",
                   help="smoothness weight: auto (discrepancy principle; the smallest weight where it cannot be met), discrepancy, gcv, misfit, or a number")
    s.add_argument("--progress", action="store_true", help="print the solver's progress")
    s.set_defaults(func=_cmd_fit)

    s = sub.add_parser("demo", help="the whole pipeline on the built-in procedural scene")
    s.add_argument("--out", default="demo_out")
    s.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    try:
        code = args.func(args)
    except (EnvmapError, ValueError, FileNotFoundError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"envmap-jax {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and friends
        return 0
    except KeyboardInterrupt:
        print(f"envmap-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line, not a JAX traceback, for the user
        if os.environ.get("ENVMAP_JAX_DEBUG"):
            raise
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"envmap-jax {args.command}: internal error ({type(e).__name__}: {msg}); "
              "set ENVMAP_JAX_DEBUG=1 for the traceback", file=sys.stderr)
        return 1
    if os.environ.get("ENVMAP_JAX_VERBOSE"):
        print(f"({time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
