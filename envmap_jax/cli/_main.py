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
import os
import sys
import time

from ..errors import EnvmapError
from ._commands import add_parsers
from ._fit import add_fit_parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="envmap-jax", description="Differentiable environment lighting in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    add_parsers(sub)
    add_fit_parser(sub)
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

