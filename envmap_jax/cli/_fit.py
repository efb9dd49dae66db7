"""``envmap-jax fit``: the flags, their checks, the :class:`~envmap_jax.inverse.FitConfig`
they describe, and the call into ``fit_probe``."""

from __future__ import annotations

import json
import math
import os

from ..errors import PhotoError
from ..inverse import FitConfig, fit_probe, use_program_cache
from ..io import write_envmap, write_image
from ..maps.convert import rotate_env
from ..maps.sphere import rotation_matrix
from ._batch import plan_batch, run_batch, summary_table
from ._common import OutputGroup, UsageError, check_memory, estimate_fit_bytes, finite_float, finite_floats, floats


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
        raise UsageError(f"{name} must be 'auto' or an integer in [{low}, {high}]; got {text!r}") from None
    if not (low <= v <= high):
        raise UsageError(f"{name} must be 'auto' or an integer in [{low}, {high}]; got {text!r}")
    return v


def _read_rotations(path: str, n: int) -> list:
    """``--rotations F.json``: a list of ``n`` entries, each a 3x3 camera-to-map rotation
    (nested lists) or null (estimated)."""
    import numpy as np

    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise UsageError(f"--rotations: no such file {path!r}") from None
    except (OSError, ValueError) as e:
        raise UsageError(f"--rotations: {path!r} is not readable JSON ({e})") from None
    if not isinstance(data, list) or len(data) != n:
        raise UsageError(f"--rotations: {path!r} must hold a list of {n} entries (a 3x3 rotation or null per view)")
    out = []
    for i, r in enumerate(data):
        if r is None:
            out.append(None)
            continue
        a = np.asarray(r, dtype=float) if isinstance(r, list) else None
        if a is None or a.shape != (3, 3):
            raise UsageError(f"--rotations: entry {i} of {path!r} is not a 3x3 matrix or null")
        out.append(a)
    return out


def enable_compile_cache() -> str | None:
    """Keep XLA's compiled programs between runs in the user's cache folder,
    ``$XDG_CACHE_HOME/envmap_jax/xla`` (default ``~/.cache/envmap_jax/xla``), so a second
    ``fit`` of a photo of the same size skips compilation, and the traced solve programs
    in ``.../envmap_jax/programs`` (:mod:`~envmap_jax.inverse.programs`), so it skips
    tracing them too. ``ENVMAP_JAX_COMPILE_CACHE=0`` switches both off; a
    ``JAX_COMPILATION_CACHE_DIR`` already set wins for XLA's (the traced programs then
    stay in the user's folder). Returns XLA's folder (None: off, or not creatable)."""
    import jax

    if os.environ.get("ENVMAP_JAX_COMPILE_CACHE", "1").strip().lower() in ("0", "off", "no", "false"):
        return None
    root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "envmap_jax")
    try:
        use_program_cache(os.path.join(root, "programs"))
    except OSError:
        pass  # not creatable: the solves are traced each run
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    path = os.path.join(root, "xla")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    # Every program, however quick to compile: a fit runs hundreds of small ones.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def _positive_floats(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise UsageError(f"{what} must be positive finite numbers, got {text!r}")
    return vals


def fit_config_from_args(args):
    """The :class:`~envmap_jax.inverse.FitConfig` the flags describe (UsageError for a
    value that cannot be one)."""

    if args.size == "auto":
        size = "auto"
    else:
        try:
            size = int(args.size)
        except ValueError:
            raise UsageError(f"--size must be a positive integer or 'auto', got {args.size!r}") from None
        if size < 1:
            raise UsageError(f"--size must be a positive integer or 'auto', got {args.size!r}")
        check_memory(f"fit at --size {size}", estimate_fit_bytes(size))
    prior_weight = args.prior_weight
    if prior_weight not in ("auto", "discrepancy", "model_error", "gcv", "misfit"):
        prior_weight = floats(prior_weight, 1, "--prior-weight")[0]
        if not (prior_weight >= 0 and math.isfinite(prior_weight)):
            raise UsageError("--prior-weight must be auto, discrepancy, model_error, gcv, misfit or a number >= 0; "
                             f"got {args.prior_weight!r}")
    model_error = args.model_error
    if model_error not in ("auto", "photo"):
        model_error = floats(model_error, 1, "--model-error")[0]
        if not (model_error >= 0 and math.isfinite(model_error)):
            raise UsageError(f"--model-error must be photo, auto or a number >= 0; got {args.model_error!r}")
    roughness = None
    if args.roughness is not None:
        roughness = "fit" if args.roughness == "fit" else floats(args.roughness, 1, "--roughness")[0]
        if roughness != "fit" and not (0.0 <= roughness <= 1.0):
            raise UsageError(f"--roughness must be a number in [0, 1] or 'fit'; got {args.roughness!r}")
    sh_order = _auto_or_int(args.sh_order, "--sh-order", 0, 8)
    lights = _auto_or_int(args.lights, "--lights", 0, 8)
    if args.model != "sh" and (args.sh_order != "auto" or args.lights != "auto"):
        raise UsageError("--sh-order and --lights apply to --model sh")
    try:
        return FitConfig(ball=args.ball, roughness=roughness, model=args.model, sh_order=sh_order, num_lights=lights,
                         size=size, orthographic=True if args.orthographic else None, model_error=model_error,
                         loss=args.loss, prior_weight=prior_weight, progress=args.progress)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _fit_job(args, photo_paths: list[str], out: str, report_path: str | None, *, quiet: bool = False) -> str:
    """One ``fit``: the photos (brackets, or views with ``--views``) to ``out`` and its side
    outputs (and ``report_path``), all checked before any work and written as one group.
    Returns the summary line."""
    import numpy as np

    n_views = len(photo_paths) if args.views else 1
    std_path, resid_paths = _fit_side_paths(out, n_views)
    # Every output (derived ones included) checked before any work, written as one group.
    group = OutputGroup(list(photo_paths), [out, std_path, *resid_paths], texts=[report_path])
    if args.fov is not None and not (0.0 < args.fov < 180.0):
        raise UsageError(f"--fov must be in (0, 180) degrees, got {args.fov:g}")
    if args.rotations and not args.views:
        raise UsageError("--rotations describes separate views: add --views")
    if args.sphere == "auto":
        sphere = "auto"
    elif args.views:
        parts = args.sphere.split(";")
        if len(parts) != n_views:
            raise UsageError(f"--sphere with --views needs one CX,CY,R per photo separated by ';' ({n_views}), or auto")
        sphere = [tuple(floats(p, 3, "--sphere")) for p in parts]
    else:
        sphere = floats(args.sphere, 3, "--sphere")
    exposure_times = None
    if args.exposures is not None:
        if args.views:
            raise UsageError("--exposures gives the exposure times of brackets of one view; --views estimates each "
                             "view's exposure")
        exposure_times = _positive_floats(args.exposures, "--exposures")
        if len(exposure_times) != len(photo_paths):
            raise UsageError(f"--exposures needs one time (seconds) per photo: {len(exposure_times)} for "
                             f"{len(photo_paths)} photos")
    grey_ball = None
    if args.grey_ball is not None:
        if args.views or args.model != "cube":
            raise UsageError("--grey-ball goes with one view (brackets or a single photo) and --model cube")
        grey_ball = finite_floats(args.grey_ball, len(args.grey_ball.split(",")), "--grey-ball")
        if len(grey_ball) not in (3, 4) or grey_ball[2] <= 0 or (len(grey_ball) == 4 and not 0 < grey_ball[3] <= 1):
            raise UsageError(f"--grey-ball must be CX,CY,R or CX,CY,R,ALBEDO (R > 0, 0 < ALBEDO <= 1); got {args.grey_ball!r}")
    rotate = None
    if args.rotate is not None:
        rotate = finite_floats(args.rotate, 3, "--rotate")
    config = fit_config_from_args(args)
    rotations = _read_rotations(args.rotations, n_views) if args.rotations else None
    photos = photo_paths[0] if len(photo_paths) == 1 else list(photo_paths)
    enable_compile_cache()


    result = fit_probe(photos, config, sphere=sphere, fov=args.fov, exposure_times=exposure_times, views=args.views,
                       rotations=rotations, grey_ball=grey_ball)
    env, std = result.map, result.uncertainty
    report = result.report.to_dict()
    if rotate is not None:
        # The camera's orientation in the world (camera-to-world, docs/conventions.md):
        # the map rotated by it, L_world(w) = L_camera(R^T w).
        r = np.asarray(rotation_matrix(*rotate), np.float64)
        env = rotate_env(env, r)
        std = None if std is None else rotate_env(std, r)
        report["model"]["frame"] = (f"world: the camera frame rotated by --rotate {','.join(f'{v:g}' for v in rotate)} "
                                    "(yaw, pitch, roll in degrees; camera-to-world)")
        report["rotate"] = {"yaw_pitch_roll_deg": list(rotate), "matrix": r.tolist()}
    with group:
        write_envmap(group.temp(out), env, protect=photo_paths)
        written = {"map": out}
        if std is not None:
            write_envmap(group.temp(std_path), std, protect=photo_paths)
            written["uncertainty"] = std_path
        else:
            group.drop(std_path)
        residuals = result.residual if isinstance(result.residual, list) else [result.residual]
        for path, img in zip(resid_paths, residuals):
            write_image(group.temp(path), np.nan_to_num(np.asarray(img), nan=0.0), protect=photo_paths)
        written["residual"] = resid_paths if args.views else resid_paths[0]
        report["outputs"] = written
        if report_path:
            group.write_text(report_path, json.dumps(report, indent=2, default=str))
        group.commit()
    sph = report.get("sphere", {})
    extra = "" if std is not None else f" (no uncertainty map: {report['uncertainty']['method']})"
    line = (f"wrote {out} (face {env.size}), " + ", ".join(p for p in [written.get("uncertainty")] + resid_paths if p)
            + extra + (f"; sphere {sph}" if sph else ""))
    if not quiet:
        print(line)
    return f"face {env.size}"


def cmd_fit(args) -> int:
    if args.batch is None:
        if not args.photos or args.out is None:
            raise UsageError("fit needs PHOTO [PHOTO ...] --out ENV, or --batch DIR --out-dir OUT")
        if args.out_dir is not None:
            raise UsageError("--out-dir goes with --batch DIR")
        _fit_job(args, list(args.photos), args.out, args.report)
        return 0
    # --batch: every photo of a folder, one fit each, in this one process.
    if args.photos or args.out is not None or args.report is not None:
        raise UsageError("--batch DIR takes no PHOTO, --out or --report: each photo's map and report go to --out-dir")
    if args.out_dir is None:
        raise UsageError("--batch DIR needs --out-dir OUT")
    if args.views or args.exposures is not None or args.rotations is not None:
        raise UsageError("--batch fits each photo on its own: --views, --exposures and --rotations do not apply")
    items = plan_batch(args.batch, args.out_dir)
    fit_config_from_args(args)  # the flags checked once, before the first photo
    outcomes = run_batch(items, lambda it: _fit_job(args, [str(it.photo)], str(it.out), str(it.report), quiet=True))
    print(summary_table(outcomes))
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        raise PhotoError(f"{len(failed)} of {len(outcomes)} photos failed (see the table above); the others were fitted")
    return 0


def add_fit_parser(sub) -> None:
    s = sub.add_parser("fit", help="recover an HDR map from photos of a shiny sphere",
                       epilog="Compiled programs are kept in $XDG_CACHE_HOME/envmap_jax/xla (default "
                              "~/.cache/envmap_jax/xla) so later calls skip compilation; "
                              "ENVMAP_JAX_COMPILE_CACHE=0 switches that off.")
    s.add_argument("photos", nargs="*", metavar="PHOTO")
    s.add_argument("--out", default=None, metavar="ENV", help="the map (required unless --batch)")
    s.add_argument("--batch", default=None, metavar="DIR",
                   help="fit every photo in DIR (one view each) in this one process: OUT/<name>.exr and .json; "
                        "resumable (finished photos are skipped), a bad photo is reported and skipped")
    s.add_argument("--out-dir", default=None, metavar="OUT", help="with --batch: the folder of the outputs")
    s.add_argument("--grey-ball", default=None, metavar="CX,CY,R[,ALBEDO]",
                   help="a diffuse ball in the same photo (albedo 0.18 unless given): the power of the lights the "
                        "chrome ball clips is solved from its shading")
    s.add_argument("--size", default="auto")
    s.add_argument("--sphere", default="auto", metavar="CX,CY,R")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--fov", type=finite_float, default=None, help="the photo's vertical field of view in degrees (default: from EXIF, else orthographic)")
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
    s.add_argument("--exposures", default=None, metavar="T1,T2,...",
                   help="exposure times in seconds of bracketed PHOTOs that carry no EXIF (one per photo)")
    s.add_argument("--rotate", default=None, metavar="YAW,PITCH,ROLL",
                   help="put the map in the world frame: the camera's orientation in degrees (R_y R_x R_z, "
                        "camera-to-world; a camera looking straight up is 0,90,0; docs/conventions.md)")
    s.add_argument("--report", default=None, metavar="F", help="JSON report of the fit")
    s.add_argument("--model-error", default="0.02",
                   help="model error relative to the local maximum, added to the noise: a number (default 0.02), "
                        "auto (estimated from the least-smoothed fit; the report says what and whether it was used) "
                        "or photo (auto for an 8-bit photo, 0.02 for a linear HDR one)")
    s.add_argument("--loss", default="auto", choices=["auto", "l2", "huber", "cauchy"],
                   help="data loss (auto: l2; a robust loss drops a sun's energy, and several views' photographers are masked)")
    s.add_argument("--prior-weight", default="auto", metavar="W",
                   help="smoothness weight: auto (discrepancy principle chi2 = N, the smallest weight with a warning where that is out of reach; with --model-error auto, chi2 = chi2_0 + dof on the estimated noise), discrepancy, model_error (discrepancy with the model error estimated from the least-smoothed fit), gcv, misfit, or a number")
    s.add_argument("--progress", action="store_true", help="print the solver's progress")
    s.set_defaults(func=cmd_fit)
