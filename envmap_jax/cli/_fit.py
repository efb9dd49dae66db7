"""``envmap-jax fit``: the flags, their checks, and the call into ``fit_probe``."""

from __future__ import annotations

import json
import math
import os

from ._common import OutputGroup, UsageError, check_memory, estimate_fit_bytes, finite_float, floats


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


def cmd_fit(args) -> int:
    import numpy as np

    from ..inverse import fit_probe
    from ..io import write_envmap, write_image

    n_views = len(args.photos) if args.views else 1
    std_path, resid_paths = _fit_side_paths(args.out, n_views)
    # Every output (derived ones included) checked before any work, written as one group.
    group = OutputGroup(list(args.photos), [args.out, std_path, *resid_paths], texts=[args.report])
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
    photos = args.photos[0] if len(args.photos) == 1 else list(args.photos)
    prior_weight = args.prior_weight
    if prior_weight not in ("auto", "discrepancy", "gcv", "misfit"):
        prior_weight = floats(prior_weight, 1, "--prior-weight")[0]
        if not (prior_weight >= 0 and math.isfinite(prior_weight)):
            raise UsageError(f"--prior-weight must be auto, discrepancy, gcv, misfit or a number >= 0; got {args.prior_weight!r}")
    if not (args.model_error >= 0 and math.isfinite(args.model_error)):
        raise UsageError(f"--model-error must be a number >= 0; got {args.model_error}")
    roughness = None
    if args.roughness is not None:
        roughness = "fit" if args.roughness == "fit" else floats(args.roughness, 1, "--roughness")[0]
        if roughness != "fit" and not (0.0 <= roughness <= 1.0):
            raise UsageError(f"--roughness must be a number in [0, 1] or 'fit'; got {args.roughness!r}")
    sh_order = _auto_or_int(args.sh_order, "--sh-order", 0, 8)
    lights = _auto_or_int(args.lights, "--lights", 0, 8)
    if args.model != "sh" and (args.sh_order != "auto" or args.lights != "auto"):
        raise UsageError("--sh-order and --lights apply to --model sh")
    rotations = _read_rotations(args.rotations, n_views) if args.rotations else None
    result = fit_probe(photos, size=size, sphere=sphere, fov=args.fov, orthographic=args.orthographic or None,
                       ball=args.ball, model_error=args.model_error, progress=args.progress, loss=args.loss,
                       prior_weight=prior_weight, roughness=roughness, model=args.model, sh_order=sh_order,
                       num_lights=lights, views=args.views, rotations=rotations)
    with group:
        write_envmap(group.temp(args.out), result.map, protect=args.photos)
        written = {"map": args.out}
        if result.uncertainty is not None:
            write_envmap(group.temp(std_path), result.uncertainty, protect=args.photos)
            written["uncertainty"] = std_path
        else:
            group.drop(std_path)
        residuals = result.residual if isinstance(result.residual, list) else [result.residual]
        for path, img in zip(resid_paths, residuals):
            write_image(group.temp(path), np.nan_to_num(np.asarray(img), nan=0.0), protect=args.photos)
        written["residual"] = resid_paths if args.views else resid_paths[0]
        report = dict(result.report, outputs=written)
        if args.report:
            group.write_text(args.report, json.dumps(report, indent=2, default=str))
        group.commit()
    sph = report.get("sphere", {})
    extra = "" if result.uncertainty is not None else f" (no uncertainty map: {report['uncertainty']['method']})"
    print(f"wrote {args.out} (face {result.map.size}), "
          + ", ".join(p for p in [written.get("uncertainty")] + resid_paths if p) + extra
          + (f"; sphere {sph}" if sph else ""))
    return 0


def add_fit_parser(sub) -> None:
    s = sub.add_parser("fit", help="recover an HDR map from photos of a shiny sphere")
    s.add_argument("photos", nargs="+")
    s.add_argument("--out", required=True)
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
    s.add_argument("--report", default=None, metavar="F", help="JSON report of the fit")
    s.add_argument("--model-error", type=finite_float, default=0.02,
                   help="model error relative to the local maximum, added to the noise (default 0.02)")
    s.add_argument("--loss", default="auto", choices=["auto", "l2", "huber", "cauchy"],
                   help="data loss (auto: l2; a robust loss drops a sun's energy, and several views' photographers are masked)")
    s.add_argument("--prior-weight", default="auto", metavar="W",
                   help="smoothness weight: auto (discrepancy principle; the smallest weight where it cannot be met), discrepancy, gcv, misfit, or a number")
    s.add_argument("--progress", action="store_true", help="print the solver's progress")
    s.set_defaults(func=cmd_fit)
