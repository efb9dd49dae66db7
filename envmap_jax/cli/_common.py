"""Helpers shared by the ``envmap-jax`` subcommands: parsing numbers, checking output paths,
writing text atomically."""

from __future__ import annotations

import os

from ..errors import EnvmapError, ImageWriteError


class UsageError(EnvmapError):
    """A command-line value that cannot be parsed."""


def floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise UsageError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def check_distinct(inputs: list[str], outputs: list[str]) -> None:
    for out in outputs:
        for inp in inputs:
            if os.path.exists(inp) and os.path.exists(out) and os.path.samefile(inp, out):
                raise ImageWriteError(f"output {out} is the input {inp}; refusing to overwrite an input")
            if os.path.abspath(inp) == os.path.abspath(out):
                raise ImageWriteError(f"output {out} is the input {inp}; refusing to overwrite an input")


def write_text_atomic(path: str, text: str) -> None:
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


