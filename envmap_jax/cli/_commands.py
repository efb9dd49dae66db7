"""``envmap-jax info | convert | render | irradiance | demo``: flags, checks and calls."""

from __future__ import annotations

import json

from ._common import UsageError, check_distinct, floats, write_text_atomic


def cmd_info(args) -> int:
    from ..io import envmap_info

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


def cmd_convert(args) -> int:
    from ..io import read_envmap, write_envmap
    from ..maps import rotate_env

    check_distinct([args.input], [args.output])
    # --convention names the convention of the lat-long side: the output when writing
    # lat-long, otherwise the input (it only affects lat-long files).
    to_latlong = args.to == "latlong"
    in_conv = args.from_convention or (args.convention if args.convention and not to_latlong else "openexr")
    out_conv = (args.convention or "openexr") if to_latlong else "openexr"
    env = read_envmap(args.input, convention=in_conv)
    if args.rotate:
        yaw, pitch, roll = floats(args.rotate, 3, "--rotate")
        env = rotate_env(env, yaw=yaw, pitch=pitch, roll=roll)
    layout = {"cube": "cube"}.get(args.to, args.to)
    write_envmap(args.output, env, layout=layout, size=args.size, protect=[args.input], convention=out_conv)
    print(f"wrote {args.output} ({args.to})")
    return 0


def cmd_render(args) -> int:
    from ..render.render import render_to_file

    check_distinct([args.env] + ([args.object] if args.object != "sphere" else []), [args.output])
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


def cmd_irradiance(args) -> int:
    from ..io import read_envmap, write_envmap
    from ..lighting.sh_export import irradiance_command, to_json

    outs = [args.output] + ([args.sh_json] if args.sh_json else [])
    check_distinct([args.env], outs)
    if args.size < 1:
        raise UsageError(f"--size must be a positive integer, got {args.size}")
    if args.order is not None and args.order < 0:
        raise UsageError(f"--order must be >= 0, got {args.order}")
    env = read_envmap(args.env)
    cube, report = irradiance_command(env, method=args.method, order=args.order, size=args.size)
    write_envmap(args.output, cube, protect=[args.env])
    if args.sh_json:
        write_text_atomic(args.sh_json, to_json(report))
    if "family" in report:
        choice = (f"{report['family']} model, {report['num_lights_total']} lights + SH order {report['order']}, "
                  f"estimated mean/max error {100 * report['est_mean']:.2f}%/{100 * report['est_max']:.2f}%")
    else:
        choice = f"order {report.get('order', '')}".strip()
    print(f"wrote {args.output} (method {args.method}: {choice})")
    return 0


def cmd_demo(args) -> int:
    from ..demo import run_demo

    run_demo(args.out)
    return 0



def add_parsers(sub) -> None:
    s = sub.add_parser("info", help="format, layout, size and radiance statistics of a map")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=cmd_info)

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
    s.set_defaults(func=cmd_convert)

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
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("irradiance", help="diffuse irradiance map (and SH coefficients)")
    s.add_argument("env")
    s.add_argument("output")
    s.add_argument("--method", default="auto", choices=["auto", "sh", "exact"])
    s.add_argument("--order", type=int, default=None)
    s.add_argument("--size", type=int, default=32)
    s.add_argument("--sh-json", default=None, metavar="F")
    s.set_defaults(func=cmd_irradiance)

    s = sub.add_parser("demo", help="the whole pipeline on the built-in procedural scene")
    s.add_argument("--out", default="demo_out")
    s.set_defaults(func=cmd_demo)
