"""The ``envmap-jax`` command: its stable contract (README.md; conventions in docs/conventions.md).

    envmap-jax info FILE [--json]
    envmap-jax convert IN OUT --to {latlong,cube,faces,cross-h,cross-v,strip,angular,mirrorball}
               [--from LAYOUT [--sphere CX,CY,R|auto]] [--size N] [--convention NAME]
               [--from-convention NAME] [--rotate YAW,PITCH,ROLL] [--nonfinite error|replace]
    envmap-jax render ENV OUT --object {sphere,MESH_FILE} --material SPEC [--size W,H] [--spp N]
               [--eye X,Y,Z] [--target X,Y,Z] [--up X,Y,Z] [--fov DEG | --orthographic]
    envmap-jax irradiance ENV OUT [--method {auto,sh,exact}] [--order L] [--size N] [--sh-json F]
               [--convention NAME] [--nonfinite error|replace]
    envmap-jax fit PHOTO [PHOTO ...] --out ENV [--size N|auto] [--sphere CX,CY,R|auto]
               [--fov DEG | --orthographic] [--ball SPEC] [--report F] [--exposures T1,T2,...]
               [--grey-ball CX,CY,R[,ALBEDO]] [--rotate YAW,PITCH,ROLL]
               [--roughness R|fit] [--model cube|sh] [--sh-order L|auto] [--lights K|auto]
               [--views [--rotations F.json]] [--loss ...] [--prior-weight ...]
               (also writes ENV's stem + .uncertainty and .residual.exr; several PHOTOs are
               exposure brackets of one view, or with --views separate views of the ball:
               then .residual.viewI.exr per view and CX,CY,R;CX,CY,R;... per view)
    envmap-jax fit --batch DIR --out-dir OUT [single-photo flags]
    envmap-jax demo [--out DIR]

Every command exits with status 2 and one line on stderr for bad input (usage errors
included), checked before any work: numbers (finite, in range), output paths (distinct,
not an input, in a writable folder) and resource limits (``$ENVMAP_JAX_MAX_MEMORY``,
``$ENVMAP_JAX_MAX_SH_ORDER``; see ``_common``). A command's outputs are written under
temporary names and renamed together at the end: all of them or none, never a partial
file, never an overwritten input. INT, TERM and HUP remove the temporaries and exit with
128 + the signal number; ``kill -9`` cannot be caught: it may leave hidden
``.NAME.*.partial.EXT`` files, but never a partial file under an output's name.
Warnings print as one line, ``envmap-jax CMD: warning: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import threading
import time
import warnings

from ..errors import EnvmapError
from ._commands import add_parsers
from ._fit import add_fit_parser

# Python keyword arguments of the library that a command's own options pass: an error
# that suggests the keyword is printed with the option instead (errors.Suggestion).
_OPTION_FOR_KEYWORD = {"nonfinite": "nonfinite", "layout": "from_layout"}


_OUT_OF_MEMORY = ("out of memory; lower the sizes, or $ENVMAP_JAX_MAX_MEMORY so that such requests are "
                  "refused up front")


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line (not the usage block) and status 2."""

    def error(self, message: str):  # noqa: D401 - argparse's API
        raise _UsageExit(f"{self.prog}: error: {message} (see {self.prog} --help)")


class _UsageExit(Exception):
    pass


class _Terminated(KeyboardInterrupt):
    """TERM or HUP, raised like Ctrl-C so that every cleanup path runs."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="envmap-jax", description="Differentiable environment lighting in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_parsers(sub)
    add_fit_parser(sub)
    return p


def _subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(command)
    return None


def _message(e: BaseException, parser, command: str) -> str:
    """The one line for an error: its first line, with a suggested keyword argument
    given as this command's option (or, if it has none, as the command that has one)."""
    sugg = getattr(e, "suggestion", None)
    text = str(e).strip()
    if sugg is not None:
        sp = _subparser(parser, command)
        dest = _OPTION_FOR_KEYWORD.get(sugg.keyword, sugg.keyword)
        flag = next((a.option_strings[0] for a in (sp._actions if sp else []) if a.dest == dest and a.option_strings), None)
        reason = e.reason.strip()
        if flag is not None:
            text = f"{reason}; {sugg.option(flag)}"
        else:
            conv = _convert_hint(sugg)
            text = f"{reason}; {conv}" if conv else reason
    else:
        # An untyped suggestion (``use model='cube'``) of a keyword this command has as
        # an option is given as the option.
        sp = _subparser(parser, command)
        flags = {a.dest: a.option_strings[0] for a in (sp._actions if sp else []) if a.option_strings}

        def as_flag(m):
            flag = flags.get(_OPTION_FOR_KEYWORD.get(m.group(1), m.group(1)))
            return f"{flag} {m.group(3)}" if flag else m.group(0)

        text = re.sub(r"\b([a-z_]+)=(['\"]?)([\w.:,-]+)\2", as_flag, text)
    return text.splitlines()[0] if text else type(e).__name__


def _convert_hint(sugg) -> str:
    """The ``convert`` call that turns a file into one the other commands read."""
    flag = {"nonfinite": "--nonfinite", "layout": "--from"}.get(sugg.keyword)
    if flag is None:
        return ""
    alts = " or ".join(f"{flag} {v}" for v in sugg.values)
    return f"make a readable copy with `envmap-jax convert IN OUT --to latlong {alts}`"


@contextlib.contextmanager
def _signals_as_exceptions():
    """TERM and HUP raise like INT while a command runs (main thread only), so that
    temporaries are removed; the previous handlers come back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    raised = []

    def handler(signum, frame):
        if not raised:  # once: a second signal must not interrupt the cleanup of the first
            raised.append(signum)
            raise _Terminated(signum)

    old = {}
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            sig = getattr(signal, name)
            old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


@contextlib.contextmanager
def _one_line_warnings(command: str):
    """Warnings as ``envmap-jax CMD: warning: MESSAGE`` (no source path, no code line)."""
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
        if text not in seen:
            seen.add(text)
            print(f"envmap-jax {command}: warning: {text}", file=sys.stderr)

    with warnings.catch_warnings():  # the filters stay Python's (library deprecations hidden)
        warnings.showwarning = show
        yield


def main(argv: list[str] | None = None) -> int:
    """Run ``envmap-jax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status:
    0 done, 2 bad input (one line on stderr), 1 internal error, 128 + N on signal N."""
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # argparse would name the top-level parser: name the command
            raise _UsageExit(f"envmap-jax {args.command}: error: unrecognized arguments: {' '.join(extra)} "
                             f"(see envmap-jax {args.command} --help)")
    except _UsageExit as e:
        print(str(e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0
    t0 = time.perf_counter()
    try:
        with _signals_as_exceptions(), _one_line_warnings(args.command):
            code = args.func(args)
    except (EnvmapError, ValueError, FileNotFoundError) as e:
        print(f"envmap-jax {args.command}: error: {_message(e, parser, args.command)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and friends
        return 0
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"envmap-jax {args.command}: interrupted ({signal.Signals(signum).name})",
              file=sys.stderr)
        return 128 + int(signum)
    except MemoryError:
        print(f"envmap-jax {args.command}: error: {_OUT_OF_MEMORY}", file=sys.stderr)
        return 2
    except OSError as e:  # the system refused (disk full, permissions, a file in the way)
        where = f": {e.filename}" if getattr(e, "filename", None) else ""
        print(f"envmap-jax {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - one line, not a JAX traceback, for the user
        if os.environ.get("ENVMAP_JAX_DEBUG"):
            raise
        if "RESOURCE_EXHAUSTED" in str(e):  # XLA's allocation failure
            print(f"envmap-jax {args.command}: error: {_OUT_OF_MEMORY}", file=sys.stderr)
            return 2
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"envmap-jax {args.command}: internal error ({type(e).__name__}: {msg}); "
              "set ENVMAP_JAX_DEBUG=1 for the traceback", file=sys.stderr)
        return 1
    if os.environ.get("ENVMAP_JAX_VERBOSE"):
        print(f"({time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return code
