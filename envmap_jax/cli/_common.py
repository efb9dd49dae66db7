"""Checks shared by the ``envmap-jax`` subcommands, all made before any work: numbers
(finite, in range), output paths (distinct, not an input, writable), resource limits; and
:class:`OutputGroup`, which writes a command's outputs all together or not at all.

Limits (documented in the README, overridable):

- memory: every request is estimated before anything is allocated and refused above
  ``envmap_jax.io.memory_limit()`` (``$ENVMAP_JAX_MAX_MEMORY``, default half the
  physical memory);
- SH order: at most :data:`MAX_SH_ORDER` (``$ENVMAP_JAX_MAX_SH_ORDER``); the work grows
  as ``(L + 1)^2`` per texel and irradiance needs no more than order 2 to 4.
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import secrets
import signal
from collections.abc import Iterable, Sequence

from ..errors import EnvmapError, ImageWriteError, LimitError
from ..io import FACE_NAMES, FORMATS, check_memory, format_bytes, memory_limit

__all__ = [
    "MAX_SH_ORDER", "MAX_SH_ORDER_ENV", "OutputGroup", "UsageError", "check_memory", "check_outputs",
    "check_sh_order", "estimate_convert_bytes", "estimate_fit_bytes", "estimate_irradiance_bytes",
    "estimate_read_bytes", "estimate_render_bytes", "finite_float", "finite_floats", "floats", "format_bytes", "memory_limit",
    "nonnegative_int", "positive_int", "write_text_atomic",
]


class UsageError(EnvmapError):
    """A command-line value that cannot be parsed or is out of range."""


# --------------------------------------------------------------------------------------
# Numbers


def finite_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0): exactly ``n`` comma-separated finite numbers, else
    ``UsageError`` naming ``what`` (NaN and Inf are refused: they would give a silent,
    meaningless result)."""
    try:
        vals = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise UsageError(f"{what} must be {n} comma-separated number{'s' if n > 1 else ''}, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{what} must be finite numbers, got {text!r}")
    return vals


floats = finite_floats


def finite_float(text: str) -> float:
    """An ``argparse`` type: a finite float (NaN and Inf are usage errors)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An ``argparse`` type: an integer >= 1 (0 and negative values are usage errors, so
    no size silently means "default")."""
    return _int_at_least(text, 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    """An ``argparse`` type: an integer >= 0."""
    return _int_at_least(text, 0, "an integer >= 0")


# --------------------------------------------------------------------------------------
# Resource limits

MAX_SH_ORDER_ENV = "ENVMAP_JAX_MAX_SH_ORDER"
MAX_SH_ORDER = 16


def check_sh_order(order: int, what: str = "--order") -> None:
    """Refuse SH orders above ``$ENVMAP_JAX_MAX_SH_ORDER`` (default :data:`MAX_SH_ORDER`)."""
    text = os.environ.get(MAX_SH_ORDER_ENV, "").strip()
    try:
        limit = int(text) if text else MAX_SH_ORDER
    except ValueError:
        raise LimitError(f"${MAX_SH_ORDER_ENV} must be an integer, got {text!r}") from None
    if order > limit:
        raise LimitError(
            f"{what} {order} is over the SH order limit {limit} (the work grows as (L + 1)^2 per texel, "
            f"and irradiance needs at most order 2 to 4); set ${MAX_SH_ORDER_ENV} to raise it"
        )


# Estimates of the peak memory of each command, in bytes, from the sizes it is asked for.
# They are deliberately simple (linear in the number of values made, times a factor that
# covers the float32 intermediates of the jitted resamplers and renderers) and only need
# to be right within a small factor: they refuse requests that cannot fit, before the
# first allocation, instead of an abort in C++ or an endless swap.
_F32 = 4
_CONVERT_FACTOR = 16  # output texels: supersampled directions, weights, values, the file copy (measured 7-13)
_RENDER_BYTES_PER_SAMPLE = 400  # rays, hits, normals, G-buffer and shading per sample (measured ~270)
_IRRADIANCE_FACTOR = 24  # measured ~24 at order 2


def estimate_convert_bytes(layout: str, size: int) -> int:
    """Peak bytes of writing a map in ``layout`` at ``size`` (lat-long height, cube face or
    probe width)."""
    size = int(size)
    texels = {"latlong": 2 * size * size, "mirrorball": size * size, "angular": size * size}.get(layout, 6 * size * size)
    return texels * 3 * _F32 * _CONVERT_FACTOR


def estimate_read_bytes(texels: int) -> int:
    """Peak bytes of reading and resampling an input map of ``texels`` texels (the file's
    pixels, their RGB float32 copy, the device copy and one resampled copy)."""
    return int(texels) * 3 * _F32 * 4


def estimate_render_bytes(width: int, height: int, spp: int) -> int:
    """Peak bytes of rendering a W x H image with ``spp`` samples per pixel."""
    return int(width) * int(height) * max(int(spp), 1) * _RENDER_BYTES_PER_SAMPLE


def estimate_irradiance_bytes(size: int, order: int | None = None) -> int:
    """Peak bytes of an irradiance cube map of face ``size`` (SH evaluation at ``order``)."""
    coeffs = (int(order) + 1) ** 2 if order is not None else 9
    return 6 * int(size) ** 2 * (3 + coeffs) * _F32 * _IRRADIANCE_FACTOR


def estimate_fit_bytes(size: int, photo_pixels: int = 0) -> int:
    """Peak bytes of fitting a cube map of face ``size`` (texels and their solver vectors,
    the operator's samples per photo pixel)."""
    unknowns = 6 * int(size) ** 2 * 3
    return unknowns * _F32 * 64 + int(photo_pixels) * 3 * _F32 * 32


# --------------------------------------------------------------------------------------
# Output paths


def _face_expand(path: str) -> list[str]:
    return [path.replace("{face}", n) for n in FACE_NAMES] if "{face}" in path else [path]


def _same(a: str, b: str) -> bool:
    """``a`` and ``b`` name the same file: equal paths, the same target through symlinks, or
    (both existing) the same inode through a hard link."""
    if os.path.abspath(a) == os.path.abspath(b) or os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(inputs: Iterable, outputs: Iterable, *, texts: Iterable = ()) -> list[str]:
    """Check every output path of a command, before any work; returns them (``{face}``
    patterns expanded to the six face files).

    Arguments:
        inputs: paths the command reads (``None`` entries skipped, ``{face}`` expanded).
        outputs: image paths it writes, derived ones included (``.uncertainty.exr``, ...):
            their extension must be a supported image format.
        texts: text (JSON) paths it writes.

    Raises ``ImageWriteError`` (or ``UsageError`` for a duplicate) when an output is an
    input (the same name, a symlink or a hard link to it), two outputs name the same file,
    an output is an existing folder, or its folder is missing or not writable.
    """
    ins = [p for raw in inputs if raw is not None for p in _face_expand(os.fspath(raw))]
    outs: list[tuple[str, bool]] = []
    for raw, is_image in [(o, True) for o in outputs] + [(t, False) for t in texts]:
        if raw is None:
            continue
        raw = os.fspath(raw)
        if is_image and os.path.splitext(raw)[1].lower() not in FORMATS:
            ext = os.path.splitext(raw)[1].lower() or "(none)"
            raise ImageWriteError(f"cannot write {raw!r}: unsupported extension {ext!r}; supported: "
                                  f"{', '.join(sorted(FORMATS))}")
        outs += [(p, is_image) for p in _face_expand(raw)]
    for i, (out, _) in enumerate(outs):
        for inp in ins:
            if _same(out, inp):
                raise ImageWriteError(f"output {out} is the input {inp}; refusing to overwrite an input")
        for other, _ in outs[:i]:
            if _same(out, other):
                raise UsageError(f"two outputs are the same file {out!r} (one would replace the other)")
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):
            raise ImageWriteError(f"cannot write {out!r}: the folder {folder!r} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ImageWriteError(f"cannot write {out!r}: the folder {folder!r} is not writable")
        if os.path.isdir(out):
            raise ImageWriteError(f"cannot write {out!r}: it is an existing folder")
    return [o for o, _ in outs]


def check_distinct(inputs: list[str], outputs: list[str]) -> None:
    """The older name of :func:`check_outputs` (kept for callers not yet moved)."""
    check_outputs(inputs, [], texts=outputs)


_HANDLED_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


class OutputGroup:
    """A command's outputs, written all together or not at all.

    Each output is written under a hidden temporary name in its own folder
    (:meth:`temp`, same extension, ``{face}`` kept), and :meth:`commit` renames them all
    at the end, with INT, TERM and HUP held off while it does; leaving the ``with`` block
    by an exception (a signal included: ``envmap-jax`` turns TERM and HUP into one)
    removes every temporary, so a failing run leaves no output. The paths are checked by
    :func:`check_outputs` when the group is made, before any work.
    """

    def __init__(self, inputs: Iterable, outputs: Iterable, *, texts: Iterable = ()):
        outputs, texts = list(outputs), list(texts)
        check_outputs(inputs, outputs, texts=texts)
        self._finals = [os.fspath(p) for p in outputs + texts if p is not None]
        self._temps: dict[str, str] = {}
        self._committed = False

    def temp(self, final) -> str:
        """The temporary name to write ``final`` (an output given to the group) to."""
        final = os.fspath(final)
        if final not in self._finals:
            raise ValueError(f"{final!r} is not an output of this group")
        if final not in self._temps:
            folder, base = os.path.split(os.path.abspath(final))
            stem, ext = os.path.splitext(base)
            self._temps[final] = os.path.join(folder, f".{stem}.{secrets.token_hex(6)}.partial{ext}")
        return self._temps[final]

    def drop(self, final) -> None:
        """``final`` will not be written after all (e.g. no uncertainty map for this fit)."""
        final = os.fspath(final)
        if final in self._temps:
            for tmp in _face_expand(self._temps.pop(final)):
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
        if final in self._finals:
            self._finals.remove(final)

    def write_text(self, final, text: str) -> None:
        """Write ``text`` to ``final``'s temporary name."""
        tmp = self.temp(final)
        try:
            with open(tmp, "x") as f:
                f.write(text)
        except OSError as e:
            raise ImageWriteError(f"cannot write {os.fspath(final)}: {e.strerror or e}") from None

    def _pairs(self) -> list[tuple[str, str]]:
        return [(t, f) for final, tmp in self._temps.items() for t, f in zip(_face_expand(tmp), _face_expand(final))]

    def discard(self) -> None:
        """Remove every temporary written so far (a ``{face}`` name both as the six face
        files and as itself: a writer that is not writing faces takes it literally)."""
        leftovers = [t for t, _ in self._pairs()] + [t for t in self._temps.values() if "{face}" in t]
        # A writer interrupted mid-file (a signal) leaves its own temporary next to ours:
        # io.write_image writes ``.<our name>.<token>.partial<ext>`` and renames it onto ours.
        nested = [n for t in leftovers for n in glob.glob(os.path.join(
            os.path.dirname(t), "." + glob.escape(os.path.basename(t)) + ".*.partial" + os.path.splitext(t)[1]))]
        for tmp in leftovers + nested:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        self._temps.clear()

    def commit(self) -> None:
        """Rename every temporary to its output (each rename is atomic; signals wait)."""
        missing = [f for f in self._finals if f not in self._temps]
        if missing:
            raise AssertionError(f"outputs never written: {missing}")
        blocked = hasattr(signal, "pthread_sigmask")
        if blocked:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, _HANDLED_SIGNALS)
        try:
            for tmp, final in self._pairs():
                if not os.path.exists(tmp):
                    raise ImageWriteError(f"cannot write {final}: its temporary file disappeared")
            for tmp, final in self._pairs():
                try:
                    os.replace(tmp, final)
                except OSError as e:
                    raise ImageWriteError(f"cannot write {final}: {e.strerror or e}") from None
            self._committed = True
        finally:
            if not self._committed:
                self.discard()
            if blocked:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def __enter__(self) -> OutputGroup:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._committed:
            self.discard()


def write_text_atomic(path: str, text: str) -> None:
    """Write one text file through a temporary name and a rename."""
    with OutputGroup([], [], texts=[path]) as group:
        group.write_text(path, text)
        group.commit()
