"""Typed exceptions. Every bad input raises one of these with one clear sentence; the
command line prints that sentence on stderr and exits non-zero."""


class EnvmapError(Exception):
    """Base class of every error the library raises on purpose."""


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
