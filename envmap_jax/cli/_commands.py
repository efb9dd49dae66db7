"""``envmap-jax info | convert | render | irradiance | demo``: flags, checks and calls.

Every check (numbers, output paths, resource limits) comes before the first pixel is
read; the outputs are written as one :class:`OutputGroup`.
"""

from __future__ import annotations

import json
import os

from ..demo import run_demo
from ..errors import LayoutError
from ..inverse import detect_sphere
from ..io import FACE_NAMES, envmap_info, handle_nonfinite, read_envmap, read_header, read_image, write_envmap
from ..lighting.sh_export import irradiance_command, to_json
from ..maps import rotate_env
from ..maps.convert import latlong_from_convention
from ..maps.probe_maps import Angular, MirrorBall
from ..render.render import render_to_file
from ._common import (
    OutputGroup,
    UsageError,
    check_memory,
    check_sh_order,
    estimate_convert_bytes,
    estimate_irradiance_bytes,
    estimate_read_bytes,
    estimate_render_bytes,
    finite_float,
    finite_floats,
    nonnegative_int,
    positive_int,
)

NONFINITE_HELP = "error (default) or replace: NaN -> 0, +-Inf -> the largest/smallest finite value"


def cmd_info(args) -> int:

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


def input_texels(path: str) -> int:
    """Texels of an input map from its header(s), without reading its pixels."""
    if "{face}" in path:
        for names in (FACE_NAMES, ("posx", "negx", "posy", "negy", "posz", "negz")):
            first = path.replace("{face}", names[0])
            if os.path.exists(first):
                w, h, _ = read_header(first)
                return 6 * w * h
        return 0  # the reader names the missing faces
    w, h, _ = read_header(path)
    return w * h


def parse_sphere(text: str | None) -> tuple[float, float, float] | str | None:
    """``--sphere CX,CY,R`` (pixels, origin top-left, R > 0) or ``auto``."""
    if text is None or text == "auto":
        return text
    cx, cy, r = finite_floats(text, 3, "--sphere")
    if r <= 0:
        raise UsageError(f"--sphere: the radius must be > 0, got {text!r}")
    return cx, cy, r


def crop_probe(image, circle: tuple[float, float, float], path: str):
    """The square probe image (N, N, C), N = round(2 R), inside the ball's outline
    ``circle`` = (cx, cy, r) of a photo, resampled bilinearly at the probe's pixel centres."""
    import numpy as np
    from scipy.ndimage import map_coordinates

    img = np.asarray(image, np.float32)
    h, w = img.shape[:2]
    cx, cy, r = circle
    if cx - r < -0.5 or cy - r < -0.5 or cx + r > w + 0.5 or cy + r > h + 0.5:
        raise UsageError(f"--sphere {cx:g},{cy:g},{r:g} reaches past the {w} x {h} image {path!r}")
    n = max(1, int(round(2 * r)))
    t = (np.arange(n) + 0.5) / n * 2 * r
    yy, xx = np.meshgrid(cy - r + t - 0.5, cx - r + t - 0.5, indexing="ij")  # pixel centres at k + 0.5
    out = np.stack([map_coordinates(img[..., c], [yy, xx], order=1, mode="nearest") for c in range(img.shape[2])], -1)
    return out.astype(np.float32)


def _read_probe(args):
    """``convert --from mirrorball|angular [--sphere CX,CY,R|auto]``: the probe map."""
    import jax.numpy as jnp


    sphere = parse_sphere(args.sphere)
    image, _ = read_image(args.input)
    image = handle_nonfinite(image, args.nonfinite, repr(args.input))
    if sphere == "auto":

        c = detect_sphere(image).circle
        sphere = (float(c.cx), float(c.cy), float(c.r))
    if sphere is not None:
        image = crop_probe(image, sphere, args.input)
    elif image.shape[0] != image.shape[1]:
        raise LayoutError(f"a {args.from_layout} image must be square; {args.input!r} is "
                          f"{image.shape[1]} x {image.shape[0]}: give the ball's outline with --sphere CX,CY,R or --sphere auto")
    return (MirrorBall if args.from_layout == "mirrorball" else Angular)(jnp.asarray(image))


def check_convention(name: str | None, what: str) -> None:
    """A lat-long convention name that ``envmap_jax.maps.convert`` knows (UsageError else)."""
    if name is None:
        return
    import numpy as np


    try:
        latlong_from_convention(np.zeros((1, 2, 3), np.float32), name)
    except ValueError as e:
        raise UsageError(f"{what}: {e}") from None


def cmd_convert(args) -> int:

    if "{face}" in args.output and args.to != "faces":
        raise UsageError(f"an output holding '{{face}}' names six face files: use --to faces (got --to {args.to})")
    group = OutputGroup([args.input], [args.output])
    rotate = finite_floats(args.rotate, 3, "--rotate") if args.rotate else None
    probe_in = args.from_layout in ("mirrorball", "angular")
    if args.sphere is not None and not probe_in:
        raise UsageError("--sphere applies to --from mirrorball or --from angular")
    parse_sphere(args.sphere)
    check_convention(args.convention, "--convention")
    check_convention(args.from_convention, "--from-convention")
    # The memory estimate, from the output's size or (default size) the input's header.
    texels_in = input_texels(args.input)
    need = max(estimate_convert_bytes(args.to, args.size) if args.size else 0,
               estimate_read_bytes(texels_in))
    check_memory(f"convert to {args.to}" + (f" at --size {args.size}" if args.size else ""), need)
    # --convention names the convention of the lat-long side: the output when writing
    # lat-long, otherwise the input (it only affects lat-long files).
    to_latlong = args.to == "latlong"
    in_conv = args.from_convention or (args.convention if args.convention and not to_latlong else "openexr")
    out_conv = (args.convention or "openexr") if to_latlong else "openexr"
    with group:
        if probe_in:
            env = _read_probe(args)
        else:
            env = read_envmap(args.input, layout=args.from_layout, convention=in_conv, nonfinite=args.nonfinite)
        if rotate:
            yaw, pitch, roll = rotate
            env = rotate_env(env, yaw=yaw, pitch=pitch, roll=roll)
        write_envmap(group.temp(args.output), env, layout=args.to, size=args.size, protect=[args.input],
                     convention=out_conv)
        group.commit()
    print(f"wrote {args.output} ({args.to})")
    return 0


def parse_image_size(text: str) -> tuple[int, int]:
    """``--size W,H`` (or ``N`` for N x N): positive integers."""
    parts = str(text).lower().replace("x", ",").split(",")
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        raise UsageError(f"--size must be W,H (or one number N for N x N), got {text!r}") from None
    if len(vals) == 1:
        vals *= 2
    if len(vals) != 2 or min(vals) < 1:
        raise UsageError(f"--size must be two positive integers W,H, got {text!r}")
    return vals[0], vals[1]


def cmd_render(args) -> int:

    is_mesh = args.object != "sphere"
    if "{face}" in args.output:
        raise UsageError("render writes one image: its output cannot be a '{face}' pattern")
    group = OutputGroup([args.env] + ([args.object] if is_mesh else []), [args.output])
    width, height = parse_image_size(args.size)
    eye, target, up = (finite_floats(getattr(args, k), 3, f"--{k}") for k in ("eye", "target", "up"))
    if not args.orthographic and not (0.0 < args.fov < 180.0):
        raise UsageError(f"--fov must be in (0, 180) degrees, got {args.fov:g}")
    check_memory(f"render at {width} x {height}, {args.spp} spp", estimate_render_bytes(width, height, args.spp))
    check_memory(f"reading {args.env!r}", estimate_read_bytes(input_texels(args.env)))
    with group:
        summary = render_to_file(
            args.env,
            group.temp(args.output),
            object=args.object,
            material=args.material,
            size=(width, height),
            spp=args.spp,
            eye=eye,
            target=target,
            up=up,
            fov=args.fov,
            orthographic=args.orthographic,
            exposure=args.exposure,
            method=args.method,
        )
        group.commit()
    extra = ", ".join(f"{k} {v}" for k, v in summary.items() if k in ("seconds", "coverage", "method"))
    print(f"wrote {args.output}" + (f" ({extra})" if extra else ""))
    return 0


def cmd_irradiance(args) -> int:

    group = OutputGroup([args.env], [args.output], texts=[args.sh_json])
    if args.order is not None:
        check_sh_order(args.order)
    check_convention(args.convention, "--convention")
    check_memory(f"an irradiance map at --size {args.size}", estimate_irradiance_bytes(args.size, args.order))
    check_memory(f"reading {args.env!r}", estimate_read_bytes(input_texels(args.env)))
    with group:
        env = read_envmap(args.env, nonfinite=args.nonfinite)
        cube, report = irradiance_command(env, method=args.method, order=args.order, size=args.size,
                                          convention=args.convention)
        write_envmap(group.temp(args.output), cube, protect=[args.env])
        if args.sh_json:
            group.write_text(args.sh_json, to_json(report))
        group.commit()
    if "family" in report:
        choice = (f"{report['family']} model, {report['num_lights_total']} lights + SH order {report['order']}, "
                  f"estimated mean/max error {100 * report['est_mean']:.2f}%/{100 * report['est_max']:.2f}%")
    else:
        choice = f"order {report.get('order', '')}".strip()
    print(f"wrote {args.output} (method {args.method}: {choice})")
    return 0


def cmd_demo(args) -> int:

    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UsageError(f"--out {args.out!r} is a file, not a folder")
    parent = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {args.out!r}: the folder {parent!r} does not exist or is not writable")
    run_demo(args.out)
    return 0


LAYOUT_CHOICES = ["latlong", "cube", "faces", "cross-h", "cross-v", "strip", "angular", "mirrorball"]


def add_parsers(sub) -> None:
    s = sub.add_parser("info", help="format, layout, size and radiance statistics of a map")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("convert", help="convert between layouts, conventions and orientations")
    s.add_argument("input")
    s.add_argument("output")
    s.add_argument("--to", required=True, choices=LAYOUT_CHOICES)
    s.add_argument("--from", dest="from_layout", default="auto", choices=["auto"] + LAYOUT_CHOICES,
                   help="layout of the input (auto: the EXR envmap attribute, else the aspect ratio; "
                        "a square mirror ball or angular map must be named)")
    s.add_argument("--sphere", default=None, metavar="CX,CY,R|auto",
                   help="with --from mirrorball|angular: the ball's outline in a photo (pixels, origin top-left), "
                        "or auto to detect it; the probe is cropped from the photo")
    s.add_argument("--size", type=positive_int, default=None,
                   help="lat-long height, cube face size or probe width (default: about the input's resolution)")
    s.add_argument("--convention", default=None,
                   help="lat-long convention of the output when --to latlong, else of a lat-long input "
                        "(openexr = mitsuba, skylibs = nvdiffrec = usc, threejs, blender, py360convert)")
    s.add_argument("--from-convention", default=None, help="lat-long convention of the input")
    s.add_argument("--rotate", default=None, metavar="YAW,PITCH,ROLL", help="rotate the map (degrees)")
    s.add_argument("--nonfinite", default="error", choices=["error", "replace"], help=NONFINITE_HELP)
    s.set_defaults(func=cmd_convert)

    s = sub.add_parser("render", help="render a sphere or a mesh under a map")
    s.add_argument("env")
    s.add_argument("output")
    s.add_argument("--object", required=True, help="'sphere' or a mesh file (OBJ, PLY, STL, GLB)")
    s.add_argument("--material", required=True, help="mirror, chrome, conductor:gold, ggx:0.2, diffuse:0.8, plastic:0.5,0.1, ...")
    s.add_argument("--size", default="512,512", metavar="W,H")
    s.add_argument("--spp", type=positive_int, default=4)
    s.add_argument("--eye", default="0,0,4")
    s.add_argument("--target", default="0,0,0")
    s.add_argument("--up", default="0,1,0")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--fov", type=finite_float, default=30.0, help="vertical field of view in degrees")
    g.add_argument("--orthographic", action="store_true")
    s.add_argument("--exposure", type=finite_float, default=0.0, help="stops, for .png/.jpg output")
    s.add_argument("--method", default="fast", choices=["fast", "reference"],
                   help="GGX shading: split-sum prefiltered map, or importance-sampled reference")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("irradiance", help="diffuse irradiance map (and SH coefficients)")
    s.add_argument("env")
    s.add_argument("output")
    s.add_argument("--method", default="auto", choices=["auto", "sh", "exact"])
    s.add_argument("--order", type=nonnegative_int, default=None,
                   help="SH order (at most $ENVMAP_JAX_MAX_SH_ORDER, default 16)")
    s.add_argument("--size", type=positive_int, default=32)
    s.add_argument("--sh-json", default=None, metavar="F")
    s.add_argument("--convention", default=None,
                   help="lat-long convention the input is stored in (threejs: as a three.js scene reads the file; "
                        "default openexr, ours), as convert --from-convention")
    s.add_argument("--nonfinite", default="error", choices=["error", "replace"], help=NONFINITE_HELP)
    s.set_defaults(func=cmd_irradiance)

    s = sub.add_parser("demo", help="the whole pipeline on the built-in procedural scene")
    s.add_argument("--out", default="demo_out")
    s.set_defaults(func=cmd_demo)
