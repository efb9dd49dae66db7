"""Typed exceptions. Every bad input raises one of these with one clear sentence; the
command line prints that sentence on stderr and exits with status 2.

An error that a keyword argument would fix (``nonfinite='replace'``, ``layout='angular'``)
carries it as a :class:`Suggestion`, so that a front end can name its own option for it
(the command line says ``--nonfinite replace``, and never suggests an option the
command does not have).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "CameraError", "ChannelError", "ConvergenceError", "EnvmapError", "ImageReadError", "ImageWriteError",
    "LayoutError", "LimitError", "MaterialError", "MeshError", "NonFiniteError", "PhotoError", "ShapeError",
    "SphereNotFoundError", "Suggestion",
]


@dataclass(frozen=True)
class Suggestion:
    """A keyword argument that would accept the input an error refused.

    Arguments:
        keyword: the Python keyword argument, e.g. ``"nonfinite"``.
        values: the values that would do, e.g. ``("replace",)``; several are alternatives.
        effect: what passing it does, appended to the suggestion (may be empty).
    """

    keyword: str
    values: tuple[str, ...]
    effect: str = ""

    def python(self) -> str:
        """``"pass layout='mirrorball' or layout='angular'"`` (plus the effect)."""
        alts = " or ".join(f"{self.keyword}={v!r}" for v in self.values)
        return f"pass {alts}" + (f" {self.effect}" if self.effect else "")

    def option(self, flag: str) -> str:
        """The same suggestion for a command-line flag: ``"pass --from mirrorball or --from angular"``."""
        alts = " or ".join(f"{flag} {v}" for v in self.values)
        return f"pass {alts}" + (f" {self.effect}" if self.effect else "")


class EnvmapError(Exception):
    """Base class of every error the library raises on purpose.

    ``str(error)`` is the whole sentence; ``error.reason`` is the sentence without the
    suggestion, and ``error.suggestion`` the :class:`Suggestion` (or None).
    """

    def __init__(self, *args, suggest: Suggestion | None = None):
        self.reason = str(args[0]) if args else ""
        self.suggestion = suggest
        if suggest is not None and args:
            args = (f"{args[0]}; {suggest.python()}",) + tuple(args[1:])
        super().__init__(*args)


class ImageReadError(EnvmapError):
    """A file is missing, unreadable, corrupt or of an unsupported format."""


class ImageWriteError(EnvmapError):
    """An output cannot be written (unwritable folder, output equals an input, ...)."""


class LayoutError(EnvmapError):
    """An image's shape fits no supported environment-map layout."""


class ChannelError(EnvmapError):
    """An image has a channel count the operation cannot use."""


class NonFiniteError(EnvmapError):
    """An image holds NaN or Inf values."""


class ShapeError(EnvmapError, ValueError):
    """An array argument has the wrong shape."""


class MaterialError(EnvmapError, ValueError):
    """A material specification string cannot be parsed."""


class CameraError(EnvmapError, ValueError):
    """A camera is degenerate (zero field of view, up parallel to the view, ...)."""


class MeshError(EnvmapError):
    """A mesh fails to load or has no faces."""


class SphereNotFoundError(EnvmapError):
    """No (or no unambiguous, or no complete) sphere could be found in a photo."""


class PhotoError(EnvmapError):
    """A photo cannot be used (all pixels clipped, inconsistent sizes or exposures, ...)."""


class ConvergenceError(EnvmapError):
    """A solver did not converge; the message states the residual it reached."""


class LimitError(EnvmapError):
    """A request (an image size, a map resolution, an SH order) would exceed a resource
    limit; the message names the limit or the bytes needed, and how to raise it."""
