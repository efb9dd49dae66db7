"""Image and environment-map I/O through OpenImageIO: formats, cube layouts, bad input.

Formats (by extension): ``.exr`` (half or float; scanline or tiled, mip-mapped files are
read at level 0), ``.hdr`` (Radiance RGBE), ``.png`` (8/16-bit), ``.jpg``/``.jpeg``
(8-bit), ``.tif``/``.tiff`` (float, or 8/16-bit).

Colour: float data (EXR, HDR, float TIFF) are linear radiance and kept as stored.
Integer data (PNG, JPEG, 8/16-bit TIFF) are display-referred sRGB: ``read_image`` decodes
them with the sRGB EOTF (IEC 61966-2-1) to linear values in [0, 1] unless
``linearize="none"``; ``write_image`` scales by ``2**exposure``, sRGB-encodes, clips to
[0, 1] and rounds to 8 or 16 bits.

Environment-map layouts (``read_envmap`` / ``write_envmap``); ``S`` is the face size, faces
are named as in the OpenGL order +X, -X, +Y, -Y, +Z, -Z (``CubeMap`` convention of
``envmap_jax.maps.cubemap``: column ~ s, row ~ t):

``latlong``   W x H = 2:1 equirectangular, OpenEXR/Mitsuba orientation (row 0 = +Y, centre
              column +Z, +X at u = 0.25). Texels are taken as cell-centred.
``cube``      OpenEXR cube (``envmap = cube`` header attribute, ImfEnvmap): S x 6S, the six
              faces stacked top to bottom in the order +X, -X, +Y, -Y, +Z, -Z, each in
              OpenEXR's own in-face orientation. From ImfEnvmap.cpp
              (``CubeMap::pixelPosition``/``direction``) a face's image column runs along
              +z (+X face), -z (-X), -x (+Z), +x (-Z) and its rows along -y; on the Y faces
              columns run along +x and rows along -z (+Y) or +z (-Y). Against ours that is a
              left-right mirror of the X and Z faces and a top-bottom mirror of the Y
              faces, which is what this module applies (checked against
              OrientationCube.exr / OrientationLatLong.exr and KernerEnvCube/LatLong.exr
              in tests/test_io.py). ImfEnvmap puts the outermost pixel centres *on* the
              face edges (and lat-long pixel centres on the poles and the +-pi seam).
              By default (``pixel_centres="cell"``) every layout's texels are taken as
              cell-centred: the file's texels are kept bit-exact and that shift (at most
              half a texel) is ignored; ``pixel_centres="imfenvmap"`` resamples to and
              from ImfEnvmap's positions instead (for files made by OpenEXR's tools).
``faces``     six files named by a pattern holding ``{face}``, replaced by px, nx, py, ny,
              pz, nz (on read, posx, negx, ... are accepted too); each face in our
              orientation (as an OpenGL ``glTexImage2D`` upload takes it).
``cross-h``   4S x 3S horizontal cross: middle row -X, +Z, +X, -Z (left to right), +Y above
              and -Y below +Z; every face in our orientation, so the cross is the cube
              unfolded around +Z as seen from inside. Unused blocks are black.
``cross-v``   3S x 4S vertical cross: +Y on top, middle row -X, +Z, +X, then -Y, then -Z at
              the bottom rotated by 180 degrees (so that it continues below -Y). Unused
              blocks are black.
``strip``     6S x S horizontal strip: +X, -X, +Y, -Y, +Z, -Z left to right, our
              orientation.
``mirrorball``, ``angular``  square probe images (``envmap_jax.maps.probe_maps``); a
              square image is ambiguous, so these are only read when asked for.

Layout detection (``layout="auto"``): the EXR ``envmap`` attribute first (``latlong`` or
``cube``), then the aspect ratio: 2:1 latlong, 1:6 cube, 6:1 strip, 4:3 cross-h, 3:4
cross-v; square images need an explicit ``layout``.

Bad input raises the typed exceptions of ``envmap_jax.errors`` with one sentence:
``ImageReadError`` (missing, unreadable, corrupt, truncated, unknown extension, not a
regular file: a FIFO is refused rather than read), ``LimitError`` (a header whose pixels
would need more than :func:`memory_limit`, checked before they are read),
``ChannelError`` (2 channels; >4 channels without R, G, B names), ``LayoutError``
(aspect ratio of no layout, faces not square), ``NonFiniteError`` (NaN/Inf pixels, unless
``nonfinite="replace"``), ``ImageWriteError`` (unwritable folder, output equal to a
protected input, value range the format cannot hold). Writes are atomic: the image goes to
a temporary file in the output folder, is checked by reopening it, and is renamed over the
output with ``os.replace``; on any error the temporary file is removed, so no partial file
is ever left.
"""

from __future__ import annotations

import math
import os
import secrets
import warnings
from collections.abc import Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio

from .errors import (
    ChannelError,
    ImageReadError,
    ImageWriteError,
    LayoutError,
    LimitError,
    NonFiniteError,
    ShapeError,
    Suggestion,
)
from .maps.convert import convert, latlong_from_convention, latlong_to_convention
from .maps.cubemap import CubeMap, face_st_to_dir
from .maps.cubemap import texel_solid_angles as cube_solid_angles
from .maps.latlong import LatLong, uv_to_dir
from .maps.latlong import texel_solid_angles as latlong_solid_angles
from .maps.lookup import lookup
from .maps.probe_maps import Angular, MirrorBall

# Extension -> OpenImageIO format name.
FORMATS = {
    ".exr": "openexr",
    ".hdr": "hdr",
    ".png": "png",
    ".jpg": "jpeg",
    ".jpeg": "jpeg",
    ".tif": "tiff",
    ".tiff": "tiff",
}
LAYOUTS = ("latlong", "cube", "faces", "cross-h", "cross-v", "strip", "mirrorball", "angular")
CUBE_LAYOUTS = ("cube", "faces", "cross-h", "cross-v", "strip")
FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
_FACE_NAME_SETS = (FACE_NAMES, ("posx", "negx", "posy", "negy", "posz", "negz"))
_LAYOUT_RATIOS = (
    "latlong 2:1 (W:H)",
    "cube 1:6 (OpenEXR vertical stack)",
    "strip 6:1",
    "cross-h 4:3",
    "cross-v 3:4",
    "mirrorball or angular 1:1 (only when named)",
    "faces (a path holding '{face}')",
)
_HALF_MAX = 65504.0

# OpenImageIO spells the EXR `envmap` attribute as `textureformat`.
_TEXTUREFORMAT_TO_ENVMAP = {"LatLong Environment": "latlong", "CubeFace Environment": "cube"}
_ENVMAP_TO_TEXTUREFORMAT = {v: k for k, v in _TEXTUREFORMAT_TO_ENVMAP.items()}

# Cube layouts as data: (block rows, block cols) of the image, and per face (OpenGL order)
# the block (row, col) it occupies and the transform from our face to the stored block.
_CUBE_PLACEMENT = {
    "cube": ((6, 1), [(0, 0, "flip_h"), (1, 0, "flip_h"), (2, 0, "flip_v"),
                      (3, 0, "flip_v"), (4, 0, "flip_h"), (5, 0, "flip_h")]),
    "strip": ((1, 6), [(0, k, "none") for k in range(6)]),
    "cross-h": ((3, 4), [(1, 2, "none"), (1, 0, "none"), (0, 1, "none"),
                         (2, 1, "none"), (1, 1, "none"), (1, 3, "none")]),
    "cross-v": ((4, 3), [(1, 2, "none"), (1, 0, "none"), (0, 1, "none"),
                         (2, 1, "none"), (1, 1, "none"), (3, 1, "rot180")]),
}


# --------------------------------------------------------------------------------------
# sRGB transfer functions (IEC 61966-2-1)


def srgb_to_linear(code: np.ndarray) -> np.ndarray:
    """sRGB EOTF: ``c / 12.92`` for ``c <= 0.04045``, else ``((c + 0.055) / 1.055) ** 2.4``.

    ``code`` in [0, 1] (8-bit codes / 255); returns linear values in [0, 1].
    """
    c = np.asarray(code, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Inverse sRGB EOTF: ``12.92 l`` for ``l <= 0.0031308``, else ``1.055 l**(1/2.4) - 0.055``.

    Not clipped: values above 1 map above 1 (callers clip before quantising).
    """
    x = np.asarray(linear, dtype=np.float32)
    return np.where(
        x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1.0 / 2.4) - 0.055
    ).astype(np.float32)


# --------------------------------------------------------------------------------------
# Resource limits

MEMORY_LIMIT_ENV = "ENVMAP_JAX_MAX_MEMORY"
_BYTE_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text: str) -> int | None:
    """``"8G"``, ``"512M"``, ``"1.5T"``, ``"4e9"`` -> bytes (binary units, an optional
    trailing ``B`` or ``iB``); ``"none"`` -> None (no limit). Raises ``ValueError``."""
    t = str(text).strip().upper()
    if t in ("NONE", "OFF", "UNLIMITED"):
        return None
    for suffix in ("IB", "B"):
        if t.endswith(suffix) and len(t) > len(suffix) and t[-len(suffix) - 1] in "KMGT":
            t = t[: -len(suffix)]
            break
    unit = t[-1:] if t[-1:] in "KMGT" else ""
    try:
        value = float(t[: len(t) - len(unit)])
    except ValueError:
        raise ValueError(f"not a size in bytes: {text!r} (examples: 8G, 512M, 4e9, none)") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"not a size in bytes: {text!r} (a positive number, or none)")
    return int(value * _BYTE_UNITS[unit])


def physical_memory() -> int | None:
    """Bytes of physical memory (None where the system does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_limit() -> int | None:
    """The most memory one request may need, in bytes (None: no limit).

    ``$ENVMAP_JAX_MAX_MEMORY`` when set (``8G``, ``512M``, ``4e9`` or ``none``), else half
    the physical memory (8 GiB where that is unknown). Requests are refused *before*
    anything is allocated, from an estimate of what they need (:func:`check_memory`).
    """
    text = os.environ.get(MEMORY_LIMIT_ENV)
    if text is not None and text.strip():
        try:
            return parse_bytes(text)
        except ValueError as e:
            raise LimitError(f"${MEMORY_LIMIT_ENV}: {e}") from None
    phys = physical_memory()
    return phys // 2 if phys else 8 << 30


def format_bytes(n: float) -> str:
    """``1536 -> "1.5 KiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError


def check_memory(what: str, nbytes: float) -> None:
    """Raise ``LimitError`` if ``what`` needs more than :func:`memory_limit` bytes."""
    limit = memory_limit()
    if limit is not None and nbytes > limit:
        raise LimitError(
            f"{what} needs about {format_bytes(nbytes)}, over the memory limit of {format_bytes(limit)} "
            f"(set ${MEMORY_LIMIT_ENV}, e.g. {MEMORY_LIMIT_ENV}=64G, to raise it)"
        )


# --------------------------------------------------------------------------------------
# Small helpers


def _ext(path: str) -> str:
    return os.path.splitext(path)[1].lower()


def _format_of(path: str, error) -> str:
    ext = _ext(path)
    if ext not in FORMATS:
        raise error(
            f"{path!r} has the unsupported extension {ext or '(none)'!r}; "
            f"supported: {', '.join(sorted(FORMATS))}"
        )
    return FORMATS[ext]


def _reason(message: str) -> str:
    """First line of an OpenImageIO error, without its 'EXR Error (path):' prefix."""
    line = (message or "").strip().splitlines()[0] if (message or "").strip() else "unknown error"
    if line.startswith("EXR Error") and "): " in line:
        line = line.split("): ", 1)[1]
    return line.rstrip(".")


def _geterror(source) -> str:
    """``source.geterror()`` (OpenImageIO module, ImageInput or ImageBuf), also when the
    message holds bytes of a corrupt file that are not UTF-8 (the binding raises then)."""
    try:
        return source.geterror() or ""
    except UnicodeDecodeError:
        return "(an error message that is not text: the file is corrupt)"


def _clear_oiio_errors() -> None:
    # OpenImageIO prints pending global errors at exit; we report them ourselves.
    _geterror(oiio)


def _bit_depth(fmt: oiio.TypeDesc) -> int:
    return int(fmt.size()) * 8


def count_nonfinite(image: np.ndarray) -> int:
    """Number of NaN or +-Inf values in ``image``."""
    return int(np.size(image) - np.count_nonzero(np.isfinite(image)))


def replace_nonfinite(image: np.ndarray) -> np.ndarray:
    """NaN -> 0, +Inf -> the largest finite value of the image, -Inf -> the smallest
    finite value (0 when nothing is finite). Returns a float32 copy."""
    x = np.array(image, dtype=np.float32, copy=True)
    finite = np.isfinite(x)
    hi = float(x[finite].max()) if finite.any() else 0.0
    lo = float(x[finite].min()) if finite.any() else 0.0
    return np.nan_to_num(x, nan=0.0, posinf=hi, neginf=lo)


def handle_nonfinite(image: np.ndarray, nonfinite: str, what: str) -> np.ndarray:
    """``image`` if it is finite; else ``NonFiniteError`` (``nonfinite="error"``, naming
    ``what`` and the count) or :func:`replace_nonfinite` of it (``"replace"``)."""
    if nonfinite not in ("error", "replace"):
        raise ValueError(f"nonfinite must be 'error' or 'replace', not {nonfinite!r}")
    n = count_nonfinite(image)
    if n == 0:
        return image
    if nonfinite == "error":
        raise NonFiniteError(
            f"{what} holds {n} NaN/Inf value(s)",
            suggest=Suggestion("nonfinite", ("replace",),
                               "to replace NaN by 0 and +-Inf by the largest/smallest finite value"),
        )
    return replace_nonfinite(image)


_handle_nonfinite = handle_nonfinite


# --------------------------------------------------------------------------------------
# Channels


def _to_rgb(pixels: np.ndarray, names: tuple[str, ...], path: str, notes: list[str]) -> np.ndarray:
    """(H, W, C) in file order -> (H, W, 3) R, G, B by channel name (see read_image)."""
    nch = pixels.shape[-1]
    upper = [n.upper() for n in names]
    base = [n.split(".")[-1] for n in upper]

    def index_of(letter):
        if letter in upper:  # an unprefixed channel wins over layer channels
            return upper.index(letter)
        hits = [i for i, b in enumerate(base) if b == letter]
        return hits[0] if len(hits) == 1 else None

    rgb = [index_of(c) for c in "RGB"]
    alpha = index_of("A")
    if nch == 1:
        notes.append(f"1 channel ({names[0]}) replicated to R, G, B")
        warnings.warn(f"{path}: single-channel image replicated to R, G, B", stacklevel=3)
        return np.repeat(pixels, 3, axis=-1)
    if nch == 2:
        raise ChannelError(
            f"{path!r} has 2 channels ({', '.join(names)}); an environment map needs "
            "1 (grey), 3 (RGB) or 4 (RGBA) channels"
        )
    if None in rgb:
        if nch in (3, 4):
            rgb = [0, 1, 2]
            alpha = 3 if nch == 4 else None
            notes.append(f"channels {', '.join(names)} are not named R, G, B: taken in stored order")
        else:
            raise ChannelError(
                f"{path!r} has {nch} channels ({', '.join(names)}) and no unambiguous R, G, B "
                "channels to keep"
            )
    if names and tuple(rgb) != (0, 1, 2):
        notes.append(f"channels reordered from {', '.join(names)} to R, G, B")
    out = pixels[..., rgb]
    if alpha is not None:
        a = pixels[..., alpha]
        lo, hi = float(np.nanmin(a)), float(np.nanmax(a))
        if lo >= 1.0 - 1e-3 and hi <= 1.0 + 1e-3:
            notes.append("alpha channel (all 1) dropped")
        else:
            notes.append(f"alpha channel (range {lo:.4g}..{hi:.4g}, not all 1) dropped; colours kept as stored")
            warnings.warn(
                f"{path}: alpha channel is not 1 everywhere (range {lo:.4g}..{hi:.4g}); it was "
                "dropped and the colours used as stored",
                stacklevel=3,
            )
    dropped = [names[i] for i in range(nch) if i not in rgb and i != alpha]
    if dropped:
        notes.append(f"extra channels dropped: {', '.join(dropped)}")
    return out


# --------------------------------------------------------------------------------------
# Reading images


def _check_readable(path: str, fmt_name: str) -> None:
    if not os.path.exists(path):
        raise ImageReadError(f"cannot read {path!r}: no such file")
    if os.path.isdir(path):
        raise ImageReadError(f"cannot read {path!r}: it is a folder, not an image file")
    if not os.path.isfile(path):
        # A FIFO, socket or device would block the reader or never end.
        raise ImageReadError(f"cannot read {path!r}: not a regular file (a pipe, socket or device)")


def read_header(path) -> tuple[int, int, int]:
    """(width, height, channels) of an image file from its header, without its pixels
    (for estimating what a request needs before it is made). Errors as :func:`read_image`."""
    path = os.fspath(path)
    fmt_name = _format_of(path, ImageReadError)
    _check_readable(path, fmt_name)
    inp = oiio.ImageInput.open(path)
    if inp is None:
        reason = _reason(_geterror(oiio))
        _clear_oiio_errors()
        raise ImageReadError(f"cannot read {path!r} as {fmt_name}: {reason}")
    try:
        spec = inp.spec()
        return int(spec.width), int(spec.height), int(spec.nchannels)
    finally:
        inp.close()
        _clear_oiio_errors()


def read_image(
    path, *, subimage: int = 0, miplevel: int = 0, linearize: str = "auto"
) -> tuple[np.ndarray, dict]:
    """Read an image as float32 (H, W, 3) R, G, B and a metadata dict.

    Channels are matched by name (OpenEXR stores them alphabetically, A, B, G, R):
    1 channel is replicated to R, G, B (a warning, and a note in ``meta["notes"]``);
    2 channels raise ``ChannelError``; an alpha channel is dropped (a warning if it is not
    1 everywhere); with more than 4 channels R, G, B are kept by name, else
    ``ChannelError``. Tiled, mip-mapped files give level ``miplevel`` (0, the full
    resolution, by default).

    ``linearize``: ``"auto"`` decodes integer (8/16-bit) data with the sRGB EOTF unless
    the file says it is linear; ``"srgb"`` always decodes; ``"none"`` keeps code / max.

    Metadata keys: path, format (OpenImageIO's name), width, height, channels (count in
    the file), channel_names, sample_type, bit_depth, envmap ("latlong", "cube" or None),
    exposure_time, f_number, iso, focal_length_mm, focal_length_35mm, exif_pixel_size
    (EXIF, None if absent), miplevels, subimages, tiled,
    color_space, linearized, notes.
    """
    path = os.fspath(path)
    if linearize not in ("auto", "srgb", "none"):
        raise ValueError(f"linearize must be 'auto', 'srgb' or 'none', not {linearize!r}")
    fmt_name = _format_of(path, ImageReadError)
    _check_readable(path, fmt_name)
    inp = oiio.ImageInput.open(path)
    if inp is None:
        reason = _reason(_geterror(oiio))
        raise ImageReadError(f"cannot read {path!r} as {fmt_name}: {reason}")
    try:
        if (subimage, miplevel) != (0, 0) and not inp.seek_subimage(subimage, miplevel):
            _geterror(inp)
            raise ImageReadError(f"{path!r} has no subimage {subimage} at mip level {miplevel}")
        spec = inp.spec()
        if spec.deep or spec.depth > 1:
            raise ImageReadError(f"cannot read {path!r}: deep or volume images are not supported")
        if spec.width < 1 or spec.height < 1 or spec.nchannels < 1:
            raise ImageReadError(f"cannot read {path!r}: its header gives an empty image "
                                 f"({spec.width} x {spec.height}, {spec.nchannels} channels)")
        # The float pixels as read, their R, G, B copy and one working copy, before reading
        # a header's claim (a corrupt or hostile header can claim any size).
        check_memory(f"reading {path!r} ({spec.width} x {spec.height}, {spec.nchannels} channels)",
                     4 * int(spec.width) * int(spec.height) * (int(spec.nchannels) + 6))
        pixels = inp.read_image(subimage, miplevel, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None or inp.has_error:
            reason = _reason(_geterror(inp))
            raise ImageReadError(f"cannot read {path!r}: the file is truncated or corrupt ({reason})")
        miplevels = 1
        while inp.seek_subimage(subimage, miplevels):
            miplevels += 1
        _geterror(inp)
        file_format = inp.format_name()
    finally:
        inp.close()
        _clear_oiio_errors()

    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    names = tuple(spec.channelnames)
    notes: list[str] = []
    rgb = _to_rgb(pixels, names, path, notes)

    sample_type = str(spec.format)
    bit_depth = _bit_depth(spec.format)
    if file_format == "hdr":
        sample_type, bit_depth = "rgbe", 8  # 8-bit mantissas with a shared exponent
    is_integer = sample_type.startswith(("uint", "int"))
    color_space = spec.get_string_attribute("oiio:ColorSpace", "") or None
    says_linear = color_space is not None and color_space.lower().startswith("lin")
    decode = linearize == "srgb" or (linearize == "auto" and is_integer and not says_linear)
    if decode:
        rgb = srgb_to_linear(rgb)
        notes.append("sRGB-decoded to linear")

    envmap = _TEXTUREFORMAT_TO_ENVMAP.get(spec.get_string_attribute("textureformat", ""))
    raw_envmap = spec.getattribute("envmap")
    if envmap is None and raw_envmap is not None:
        envmap = {0: "latlong", 1: "cube", "latlong": "latlong", "cube": "cube"}.get(raw_envmap)

    def optional_float(name):
        v = spec.getattribute(name)
        return float(v) if isinstance(v, (int, float)) else None

    meta = {
        "path": path,
        "format": file_format,
        "width": int(spec.width),
        "height": int(spec.height),
        "channels": int(spec.nchannels),
        "channel_names": names,
        "sample_type": sample_type,
        "bit_depth": bit_depth,
        "envmap": envmap,
        "exposure_time": optional_float("ExposureTime"),
        "f_number": optional_float("FNumber"),
        "iso": optional_float("Exif:PhotographicSensitivity") or optional_float("Exif:ISOSpeedRatings"),
        "focal_length_mm": optional_float("Exif:FocalLength"),
        "focal_length_35mm": optional_float("Exif:FocalLengthIn35mmFilm"),
        "exif_pixel_size": [optional_float("Exif:PixelXDimension"), optional_float("Exif:PixelYDimension")],
        "miplevels": miplevels,
        "subimages": int(spec.get_int_attribute("oiio:subimages", 1)),
        "tiled": bool(spec.tile_width > 0),
        "color_space": color_space,
        "linearized": bool(decode),
        "notes": notes,
    }
    return np.ascontiguousarray(rgb, dtype=np.float32), meta


# --------------------------------------------------------------------------------------
# Writing images


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_output(path: str, protect: Iterable) -> str:
    """Refuse protected outputs and unusable folders; returns the output folder."""
    for p in protect or ():
        if p is not None and _same_file(path, os.fspath(p)):
            raise ImageWriteError(f"refusing to overwrite the input {os.fspath(p)!r} with an output")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ImageWriteError(f"cannot write {path!r}: the folder {folder!r} does not exist or is not a folder")
    if not os.access(folder, os.W_OK):
        raise ImageWriteError(f"cannot write {path!r}: the folder {folder!r} is not writable")
    if os.path.isdir(path):
        raise ImageWriteError(f"cannot write {path!r}: it is an existing folder")
    return folder


def _encode(image: np.ndarray, fmt_name: str, bit_depth, path: str, notes: list[str]):
    """Pixels and OpenImageIO type for the file (see write_image)."""
    def refuse(allowed):
        raise ImageWriteError(f"cannot write {path!r}: {fmt_name} takes bit_depth {allowed}, not {bit_depth}")

    def clip_negative(x):
        n = int(np.count_nonzero(x < 0))
        if n:
            notes.append(f"{n} negative value(s) clipped to 0")
            warnings.warn(f"{path}: {n} negative value(s) clipped to 0 ({fmt_name} cannot store them)", stacklevel=4)
        return np.maximum(x, 0.0)

    def quantise(x, bits):
        code_max = (1 << bits) - 1
        enc = np.clip(linear_to_srgb(x), 0.0, 1.0)
        dtype = np.uint8 if bits == 8 else np.uint16
        return np.round(enc * code_max).astype(dtype), (oiio.UINT8 if bits == 8 else oiio.UINT16)

    if fmt_name == "openexr":
        peak = float(np.max(np.abs(image))) if image.size else 0.0
        if bit_depth is None:
            if peak > _HALF_MAX:
                notes.append(f"written as float: peak {peak:.6g} exceeds half's range {_HALF_MAX:g}")
                return image, oiio.FLOAT
            return image, oiio.HALF
        if bit_depth == 16:
            if peak > _HALF_MAX:
                raise ImageWriteError(
                    f"cannot write {path!r} as half: peak value {peak:.6g} exceeds half's range "
                    f"{_HALF_MAX:g}; use bit_depth=32"
                )
            return image, oiio.HALF
        if bit_depth == 32:
            return image, oiio.FLOAT
        refuse("16 (half, default) or 32 (float)")
    if fmt_name == "hdr":
        if bit_depth not in (None, 32):
            refuse("None (RGBE)")
        return clip_negative(image), oiio.FLOAT
    if fmt_name == "png":
        if bit_depth not in (None, 8, 16):
            refuse("8 (default) or 16")
        return quantise(image, bit_depth or 8)
    if fmt_name == "jpeg":
        if bit_depth not in (None, 8):
            refuse("8")
        return quantise(image, 8)
    if fmt_name == "tiff":
        if bit_depth in (None, 32):
            return image, oiio.FLOAT
        if bit_depth in (8, 16):
            return quantise(image, bit_depth)
        refuse("32 (float, default), 8 or 16 (sRGB-encoded)")
    raise AssertionError(fmt_name)


def _prepare_pixels(image, path: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 3, 4) or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ShapeError(f"cannot write {path!r}: the image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); got {arr.shape}")
    return np.asarray(arr, dtype=np.float32)


def _temp_path(folder: str, path: str) -> str:
    # The real extension stays last so every tool sees the right format; the leading dot
    # hides it while it exists. O_EXCL: never clobber anything.
    base = os.path.basename(path)
    ext = os.path.splitext(base)[1]
    for _ in range(100):
        tmp = os.path.join(folder, f".{base}.{secrets.token_hex(4)}.partial{ext}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as e:
            raise ImageWriteError(f"cannot write {path!r}: {e.strerror or e}") from None
        os.close(fd)
        return tmp
    raise ImageWriteError(f"cannot write {path!r}: no free temporary name in {folder!r}")


def _remove_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _write_to_temp(path: str, folder: str, arr: np.ndarray, *, exposure: float, bit_depth,
                   attrs: Mapping | None, envmap: str | None, nonfinite: str) -> tuple[str, list[str]]:
    """Encode and write ``arr`` to a checked temporary file next to ``path``; returns its name."""
    fmt_name = _format_of(path, ImageWriteError)
    arr = _handle_nonfinite(arr, nonfinite, f"the image for {path!r}")
    if exposure:
        arr = (arr.astype(np.float64) * 2.0 ** float(exposure)).astype(np.float32)
        if count_nonfinite(arr):
            raise NonFiniteError(f"exposure {exposure} overflows float32 for {path!r}")
    notes: list[str] = []
    if fmt_name in ("hdr", "jpeg") and arr.shape[-1] == 4:
        arr = arr[..., :3]
        notes.append("alpha dropped (format has no alpha)")
    pixels, dtype = _encode(arr, fmt_name, bit_depth, path, notes)

    buf = oiio.ImageBuf(np.ascontiguousarray(pixels))
    spec = buf.specmod()
    if fmt_name == "jpeg":
        spec.attribute("Compression", "jpeg:95")
        spec.attribute("jpeg:subsampling", "4:4:4")
    attrs = dict(attrs or {})
    envmap = attrs.pop("envmap", envmap)
    if envmap is not None:
        if envmap not in _ENVMAP_TO_TEXTUREFORMAT:
            raise ValueError(f"envmap attribute must be 'latlong' or 'cube', not {envmap!r}")
        if fmt_name == "openexr":
            spec.attribute("textureformat", _ENVMAP_TO_TEXTUREFORMAT[envmap])
    for key, value in attrs.items():
        spec.attribute(str(key), value)

    tmp = _temp_path(folder, path)
    try:
        ok = buf.write(tmp, dtype, fmt_name)
        if not ok:
            raise ImageWriteError(f"cannot write {path!r}: {_reason(_geterror(buf))}")
        # Reopen the header: OpenImageIO can report success for a file it did not write.
        check = oiio.ImageInput.open(tmp)
        if check is None:
            raise ImageWriteError(f"cannot write {path!r}: the written file does not read back ({_reason(_geterror(oiio))})")
        good = (check.spec().width, check.spec().height) == (pixels.shape[1], pixels.shape[0])
        check.close()
        if not good:
            raise ImageWriteError(f"cannot write {path!r}: the written file has the wrong size")
    except BaseException:
        _remove_quietly(tmp)
        raise
    finally:
        _clear_oiio_errors()
    return tmp, notes


def write_image(
    path,
    image,
    *,
    exposure: float = 0.0,
    bit_depth: int | None = None,
    attrs: Mapping | None = None,
    envmap: str | None = None,
    nonfinite: str = "error",
    protect: Iterable = (),
) -> dict:
    """Write a linear float image (H, W[, 1|3|4]) atomically; returns {"path", "notes"}.

    The pixels are scaled by ``2**exposure`` first. Per format:
    ``.exr``  half by default (float when a value exceeds half's 65504, with a note);
              ``bit_depth=16`` half (error if out of range), ``32`` float. ``envmap``
              ("latlong" or "cube", or ``attrs["envmap"]``) writes the OpenEXR header
              attribute.
    ``.hdr``  RGBE; negative values are clipped to 0 (a warning).
    ``.png``  sRGB-encoded, clipped to [0, 1], rounded to 8 (default) or 16 bits.
    ``.jpg``  the same, 8 bits, quality 95, no chroma subsampling.
    ``.tif``  float (default, ``bit_depth=32``) linear, or 8/16-bit sRGB-encoded like PNG.
    ``attrs``: extra OpenImageIO attributes (name -> value).

    NaN/Inf raise ``NonFiniteError`` with the count unless ``nonfinite="replace"`` (NaN ->
    0, +-Inf -> the largest/smallest finite value). ``protect``: paths (the inputs) that
    must not be overwritten -> ``ImageWriteError``. The image is written to a hidden
    temporary file in the same folder, reopened as a check and renamed over ``path``
    (``os.replace``); on any error the temporary file is removed and ``path`` is untouched.
    """
    path = os.fspath(path)
    _format_of(path, ImageWriteError)
    folder = _check_output(path, protect)
    arr = _prepare_pixels(image, path)
    tmp, notes = _write_to_temp(path, folder, arr, exposure=exposure, bit_depth=bit_depth,
                                attrs=attrs, envmap=envmap, nonfinite=nonfinite)
    try:
        os.replace(tmp, path)
    except OSError as e:
        _remove_quietly(tmp)
        raise ImageWriteError(f"cannot write {path!r}: {e.strerror or e}") from None
    return {"path": path, "notes": notes}


# --------------------------------------------------------------------------------------
# Cube layouts


def _apply(block: np.ndarray, transform: str) -> np.ndarray:
    # Every transform used is an involution: the same call packs and unpacks a face.
    if transform == "none":
        return block
    if transform == "flip_h":
        return block[:, ::-1]
    if transform == "flip_v":
        return block[::-1, :]
    if transform == "rot180":
        return block[::-1, ::-1]
    raise AssertionError(transform)


def _layout_shape_error(layout: str, w: int, h: int) -> LayoutError:
    (br, bc), _ = _CUBE_PLACEMENT[layout]
    return LayoutError(
        f"a {layout} cube image must be {bc}S x {br}S pixels with square S x S faces; "
        f"got {w} x {h} (W x H)"
    )


def unpack_cube(image: np.ndarray, layout: str) -> np.ndarray:
    """Faces (6, S, S, C) in our orientation from a single-image cube layout.

    ``layout``: "cube" (OpenEXR stack), "strip", "cross-h" or "cross-v" (module doc).
    """
    if layout not in _CUBE_PLACEMENT:
        raise ValueError(f"unpack_cube takes one of {', '.join(_CUBE_PLACEMENT)}, not {layout!r}")
    img = np.asarray(image)
    h, w = img.shape[:2]
    (br, bc), placement = _CUBE_PLACEMENT[layout]
    size = w // bc
    if size < 1 or w != bc * size or h != br * size:
        raise _layout_shape_error(layout, w, h)
    faces = [
        _apply(img[r * size:(r + 1) * size, c * size:(c + 1) * size], t)
        for (r, c, t) in placement
    ]
    return np.ascontiguousarray(np.stack(faces))


def pack_cube(faces: np.ndarray, layout: str) -> np.ndarray:
    """The inverse of :func:`unpack_cube`: one image holding the six faces; unused blocks are 0."""
    if layout not in _CUBE_PLACEMENT:
        raise ValueError(f"pack_cube takes one of {', '.join(_CUBE_PLACEMENT)}, not {layout!r}")
    f = np.asarray(faces)
    if f.ndim != 4 or f.shape[0] != 6 or f.shape[1] != f.shape[2]:
        raise ShapeError(f"cube faces must be (6, S, S, C); got {f.shape}")
    size = f.shape[1]
    (br, bc), placement = _CUBE_PLACEMENT[layout]
    out = np.zeros((br * size, bc * size, f.shape[3]), dtype=f.dtype)
    for k, (r, c, t) in enumerate(placement):
        out[r * size:(r + 1) * size, c * size:(c + 1) * size] = _apply(f[k], t)
    return out


def _face_paths(pattern: str, names=FACE_NAMES) -> list[str]:
    return [pattern.replace("{face}", n) for n in names]


def _read_faces(pattern: str) -> tuple[np.ndarray, list[dict]]:
    """The six face images (6, S, S, 3) of a "{face}" pattern, as stored, and their metadata."""
    for names in _FACE_NAME_SETS:
        paths = _face_paths(pattern, names)
        if all(os.path.exists(p) for p in paths):
            break
    else:
        missing = [p for p in _face_paths(pattern) if not os.path.exists(p)]
        raise ImageReadError(
            f"cannot read the cube faces {pattern!r}: missing {', '.join(repr(p) for p in missing)} "
            f"(face names {', '.join(FACE_NAMES)} or posx, negx, ...)"
        )
    images, metas = [], []
    for p in paths:
        img, meta = read_image(p)
        if img.shape[0] != img.shape[1]:
            raise LayoutError(f"cube face {p!r} is not square ({img.shape[1]} x {img.shape[0]})")
        images.append(img)
        metas.append(meta)
    sizes = {im.shape[0] for im in images}
    if len(sizes) != 1:
        raise LayoutError(f"the cube faces {pattern!r} have different sizes: {sorted(sizes)}")
    return np.stack(images), metas


# --------------------------------------------------------------------------------------
# Layout detection


def detect_layout(width: int, height: int, envmap: str | None = None) -> str:
    """Layout of a single image from the EXR ``envmap`` attribute, else its aspect ratio.

    Raises ``LayoutError`` (listing the supported layouts) for square images (mirror ball
    and angular maps cannot be told apart) and for ratios of no layout.
    """
    w, h = int(width), int(height)
    if envmap == "latlong":
        return "latlong"
    if envmap == "cube":
        return "cube"
    if w == 2 * h:
        return "latlong"
    if h == 6 * w:
        return "cube"
    if w == 6 * h:
        return "strip"
    if 3 * w == 4 * h:
        return "cross-h"
    if 4 * w == 3 * h:
        return "cross-v"
    if w == h:
        raise LayoutError(
            f"a square {w} x {h} image may be a mirror ball or an angular map",
            suggest=Suggestion("layout", ("mirrorball", "angular")),
        )
    raise LayoutError(
        f"a {w} x {h} (W x H) image fits no environment-map layout; supported: "
        + "; ".join(_LAYOUT_RATIOS)
    )


def _is_ours(convention: str) -> bool:
    return convention.lower() in ("openexr", "mitsuba")


PIXEL_CENTRES = ("cell", "imfenvmap")


def _check_pixel_centres(pixel_centres: str, layout: str) -> None:
    if pixel_centres not in PIXEL_CENTRES:
        raise ValueError(f"pixel_centres must be 'cell' or 'imfenvmap', not {pixel_centres!r}")
    if pixel_centres == "imfenvmap" and layout not in ("latlong", "cube"):
        raise ValueError(f"pixel_centres='imfenvmap' applies to the latlong and cube layouts, not {layout!r}")


def _imf_to_cell(img: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """Resample from ImfEnvmap sample positions to cell centres along ``axes``.

    ImfEnvmap puts sample k of n at k / (n - 1) of the span (the first and last on the
    span's ends: poles, the +-pi seam, cube edges); a cell-centred texel j sits at
    (j + 0.5) / n, i.e. at the fractional ImfEnvmap index (j + 0.5)(n - 1) / n, always
    between two samples, so this is linear interpolation (no extrapolation). The
    positions are symmetric under j -> n - 1 - j, so it commutes with the face flips.
    """
    out = np.asarray(img, np.float64)
    for axis in axes:
        n = out.shape[axis]
        if n < 2:
            continue
        pos = (np.arange(n) + 0.5) * (n - 1) / n
        k0 = np.clip(np.floor(pos).astype(np.int64), 0, n - 2)
        shape = [1] * out.ndim
        shape[axis] = n
        frac = (pos - k0).reshape(shape)
        out = np.take(out, k0, axis=axis) * (1.0 - frac) + np.take(out, k0 + 1, axis=axis) * frac
    return out.astype(np.float32)


def _cell_to_imf(env) -> np.ndarray:
    """Values at ImfEnvmap's sample positions from a cell-centred map (seamless bilinear
    lookup at those directions); lat-long image (H, W, C) or cube faces (6, S, S, C)."""
    if isinstance(env, CubeMap):
        n = env.size
        k = np.arange(n) / max(n - 1, 1) if n > 1 else np.array([0.5])
        t, s = np.meshgrid(k, k, indexing="ij")
        face = np.broadcast_to(np.arange(6)[:, None, None], (6, n, n))
        dirs = face_st_to_dir(jnp.asarray(face), jnp.asarray(np.broadcast_to(s, face.shape), jnp.float32),
                              jnp.asarray(np.broadcast_to(t, face.shape), jnp.float32))
        return np.asarray(lookup(CubeMap(jnp.asarray(env.faces)), dirs))
    h, w = env.image.shape[:2]
    v = np.arange(h) / max(h - 1, 1) if h > 1 else np.array([0.5])
    u = np.arange(w) / max(w - 1, 1) if w > 1 else np.array([0.5])
    vv, uu = np.meshgrid(v, u, indexing="ij")
    dirs = uv_to_dir(jnp.asarray(uu, jnp.float32), jnp.asarray(vv, jnp.float32))
    return np.asarray(lookup(type(env)(jnp.asarray(env.image)), dirs))


def _from_layout(img: np.ndarray, layout: str, path: str, convention: str = "openexr",
                 pixel_centres: str = "cell"):
    h, w = img.shape[:2]
    _check_pixel_centres(pixel_centres, layout)
    if layout == "latlong":
        if pixel_centres == "imfenvmap":
            img = _imf_to_cell(img, (0, 1))
        if _is_ours(convention):
            return LatLong(jnp.asarray(img))
        return latlong_from_convention(jnp.asarray(img), convention)
    if not _is_ours(convention):
        raise ValueError(f"convention {convention!r} applies to lat-long maps only, not to a {layout} map")
    if layout in _CUBE_PLACEMENT:
        if layout == "cube" and h != 6 * w:
            raise LayoutError(
                f"{path!r} is an OpenEXR cube map with non-square faces: it must be S x 6S "
                f"pixels, got {w} x {h} (W x H)"
            )
        faces = unpack_cube(img, layout)
        if pixel_centres == "imfenvmap":
            faces = _imf_to_cell(faces, (1, 2))
        return CubeMap(jnp.asarray(faces))
    if layout in ("mirrorball", "angular"):
        if w != h:
            raise LayoutError(f"a {layout} image must be square; {path!r} is {w} x {h} (W x H)")
        return (MirrorBall if layout == "mirrorball" else Angular)(jnp.asarray(img))
    raise ValueError(f"unknown layout {layout!r}; use one of auto, {', '.join(LAYOUTS)}")


def read_envmap(path, *, layout: str = "auto", nonfinite: str = "error", convention: str = "openexr",
                pixel_centres: str = "cell"):
    """Read an environment map -> ``CubeMap`` | ``LatLong`` | ``MirrorBall`` | ``Angular``.

    ``layout``: "auto" (EXR ``envmap`` attribute, then the aspect ratio; a path holding
    "{face}" reads six face files) or one of ``LAYOUTS`` (module doc for each layout's face
    placement and orientation). ``nonfinite``: "error" (default) raises
    ``NonFiniteError`` with the count of NaN/Inf values; "replace" turns NaN into 0 and
    +-Inf into the image's largest/smallest finite value. ``convention``: the lat-long
    convention the file is stored in ("openexr" = "mitsuba" = ours, or any name of
    ``envmap_jax.maps.convert.latlong_from_convention``: skylibs, threejs, blender, ...).
    ``pixel_centres`` (latlong and cube layouts): "cell" (default) keeps the file's texels
    bit-exact as cell-centred texels; "imfenvmap" takes them where OpenEXR's ImfEnvmap
    defines them (outermost samples on the poles, the +-pi seam and the cube-face edges)
    and linearly resamples them to our cell centres (a shift of at most half a texel, and
    a slight blur); use it for files made by OpenEXR's own tools (exrenvmap), such as
    the openexr-images maps: it lowers the disagreement between their cube and lat-long
    versions about 3-fold (tests/test_io.py).
    Arrays are float32 ``jax.numpy`` arrays, channels R, G, B (see ``read_image``).
    """
    path = os.fspath(path)
    if layout != "auto" and layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; use one of auto, {', '.join(LAYOUTS)}")
    if "{face}" in path or layout == "faces":
        if "{face}" not in path:
            raise LayoutError(f"layout='faces' needs a path pattern holding '{{face}}', got {path!r}")
        if layout not in ("auto", "faces"):
            raise LayoutError(f"a '{{face}}' pattern reads six face files; layout {layout!r} does not apply")
        if not _is_ours(convention):
            raise ValueError(f"convention {convention!r} applies to lat-long maps only, not to cube faces")
        faces, _ = _read_faces(path)
        return CubeMap(jnp.asarray(_handle_nonfinite(faces, nonfinite, repr(path))))
    img, meta = read_image(path)
    h, w = img.shape[:2]
    if layout == "auto":
        layout = detect_layout(w, h, meta["envmap"])
    img = _handle_nonfinite(img, nonfinite, repr(path))
    return _from_layout(img, layout, path, convention, pixel_centres)


# --------------------------------------------------------------------------------------
# Writing environment maps


def _default_layout(env, path: str) -> str:

    if "{face}" in path:
        return "faces"
    if isinstance(env, LatLong):
        return "latlong"
    if isinstance(env, CubeMap):
        return "cube" if _ext(path) == ".exr" else "cross-h"
    if isinstance(env, MirrorBall):
        return "mirrorball"
    if isinstance(env, Angular):
        return "angular"
    raise TypeError(f"write_envmap needs a CubeMap, LatLong, MirrorBall or Angular map, not {type(env).__name__}")


def _env_size(env) -> int:
    """A representative resolution: lat-long height, cube face size or probe width."""
    if isinstance(env, CubeMap):
        return env.size
    if isinstance(env, LatLong):
        return env.height
    return int(env.image.shape[0])


def _convert_for(env, layout: str, size: int | None):
    """``env`` as the map type ``layout`` stores, resampled by ``maps.convert.convert`` if
    its type differs or ``size`` asks for another resolution (default size: convert's,
    about the same angular texel spacing)."""
    target = {"latlong": "latlong", "mirrorball": "mirrorball", "angular": "angular"}.get(layout, "cube")
    want = {"latlong": LatLong, "mirrorball": MirrorBall, "angular": Angular, "cube": CubeMap}[target]
    if isinstance(env, want) and (size is None or size == _env_size(env)):
        return env

    # The resamplers index with jax (``.at``); maps built on numpy arrays need converting.
    return convert(jax.tree_util.tree_map(jnp.asarray, env), target, size)


def write_envmap(
    path,
    env,
    *,
    layout: str = "auto",
    size: int | None = None,
    exposure: float = 0.0,
    bit_depth: int | None = None,
    nonfinite: str = "error",
    protect: Iterable = (),
    convention: str = "openexr",
    pixel_centres: str = "cell",
    attrs: Mapping | None = None,
) -> dict:
    """Write an environment map in ``layout``; the inverse of :func:`read_envmap`.

    ``layout``: "auto" (LatLong -> latlong; CubeMap -> "cube" for .exr, "cross-h"
    otherwise, or "faces" when ``path`` holds "{face}"; probes as themselves) or one of
    ``LAYOUTS``. A map of another type (e.g. a CubeMap written as latlong) is resampled
    with ``envmap_jax.maps.convert`` at ``size`` (lat-long height, cube face size or probe
    width; default: about the same angular resolution). EXR output carries the ``envmap``
    attribute ("latlong" or "cube") for those two layouts. Exposure, bit depth,
    non-finite values and ``protect`` as in :func:`write_image`; all files of the "faces"
    layout are written to temporary files first and renamed only when all six succeeded.
    ``convention``: the lat-long convention to store a latlong layout in (default ours).
    ``pixel_centres="imfenvmap"`` (latlong and cube layouts) stores the map's values at
    ImfEnvmap's sample positions (seamless bilinear lookups), the inverse of reading
    with that option up to the resampling blur.
    Returns {"path" (or "paths"), "layout", "notes"}.
    """
    path = os.fspath(path)
    if layout == "auto":
        layout = _default_layout(env, path)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; use one of auto, {', '.join(LAYOUTS)}")
    if not _is_ours(convention) and layout != "latlong":
        raise ValueError(f"convention {convention!r} applies to lat-long maps only, not to a {layout} map")
    _check_pixel_centres(pixel_centres, layout)
    if layout != "faces":  # fail on a bad output before any resampling
        _format_of(path, ImageWriteError)
        _check_output(path, protect)
    env = _convert_for(env, layout, size)
    common = dict(exposure=exposure, bit_depth=bit_depth, nonfinite=nonfinite)

    if layout == "faces":
        if "{face}" not in path:
            raise LayoutError(f"layout='faces' needs a path pattern holding '{{face}}', got {path!r}")
        faces = np.asarray(env.faces, dtype=np.float32)
        paths = _face_paths(path)
        for p in paths:
            _format_of(p, ImageWriteError)
        folders = [_check_output(p, protect) for p in paths]
        temps: list[str] = []
        notes: list[str] = []
        try:
            for p, folder, face in zip(paths, folders, faces):
                tmp, n = _write_to_temp(p, folder, _prepare_pixels(face, p), attrs=attrs, envmap=None, **common)
                temps.append(tmp)
                notes += n
            for tmp, p in zip(temps, paths):
                os.replace(tmp, p)
        except OSError as e:
            raise ImageWriteError(f"cannot write {path!r}: {e.strerror or e}") from None
        finally:
            for tmp in temps:
                _remove_quietly(tmp)
        return {"paths": paths, "layout": layout, "notes": notes}

    if layout == "latlong":
        image, envmap = np.asarray(env.image), "latlong"
        if not _is_ours(convention):

            image = np.asarray(latlong_to_convention(env, convention))
        if pixel_centres == "imfenvmap":

            image = _cell_to_imf(LatLong(image))
    elif layout in _CUBE_PLACEMENT:
        faces = _cell_to_imf(env) if pixel_centres == "imfenvmap" else np.asarray(env.faces)
        image, envmap = pack_cube(faces, layout), ("cube" if layout == "cube" else None)
    else:
        image, envmap = np.asarray(env.image), None
    out = write_image(path, image, attrs=attrs, envmap=envmap, protect=protect, **common)
    return {"path": path, "layout": layout, "notes": out["notes"]}


# --------------------------------------------------------------------------------------
# Info


def envmap_info(path, *, layout: str = "auto") -> dict:
    """Facts about an environment-map file (for ``envmap-jax info``).

    Keys: path, format, layout (None with ``layout_note`` when it cannot be told, e.g. a
    square image), width, height, face_size (cube layouts), channels, channel_names,
    sample_type, bit_depth, envmap attribute, min / max / mean per channel (R, G, B, over
    finite texels), mean_over_sphere (solid-angle-weighted mean radiance, lat-long and
    cube layouts), nonfinite (count of NaN/Inf values), miplevels, tiled, notes.
    Read errors raise as in :func:`read_image`; an unknown layout does not.
    """
    path = os.fspath(path)
    if "{face}" in path:
        face_faces, metas = _read_faces(path)
        meta = metas[0]
        image, found, note = face_faces.reshape(-1, face_faces.shape[2], 3), "faces", None
        nonfinite = count_nonfinite(face_faces)
    else:
        image, meta = read_image(path)
        nonfinite = count_nonfinite(image)
        found, note, face_faces = None, None, None
        h, w = image.shape[:2]
        try:
            found = detect_layout(w, h, meta["envmap"]) if layout == "auto" else layout
            if found in _CUBE_PLACEMENT:
                face_faces = unpack_cube(image, found)
        except LayoutError as e:
            found, note = None, str(e)

    finite = np.isfinite(image).all(axis=-1)
    vals = image[finite]
    stats = {
        "min": vals.min(axis=0).tolist() if vals.size else None,
        "max": vals.max(axis=0).tolist() if vals.size else None,
        "mean": vals.astype(np.float64).mean(axis=0).tolist() if vals.size else None,
    }
    mean_sphere = None
    if found == "latlong":

        wts = np.asarray(latlong_solid_angles(image.shape[0], image.shape[1]), np.float64)
        mean_sphere = _weighted_mean(image, wts)
    elif face_faces is not None:

        wts = np.asarray(cube_solid_angles(face_faces.shape[1]), np.float64)
        mean_sphere = _weighted_mean(face_faces, wts)
    return {
        "path": path,
        "format": meta["format"],
        "layout": found,
        "layout_note": note,
        "width": meta["width"],
        "height": meta["height"],
        "face_size": int(face_faces.shape[1]) if face_faces is not None else None,
        "channels": meta["channels"],
        "channel_names": list(meta["channel_names"]),
        "sample_type": meta["sample_type"],
        "bit_depth": meta["bit_depth"],
        "envmap": meta["envmap"],
        **stats,
        "mean_over_sphere": mean_sphere,
        "nonfinite": int(nonfinite),
        "miplevels": meta["miplevels"],
        "tiled": meta["tiled"],
        "notes": list(meta["notes"]),
    }


def _weighted_mean(image: np.ndarray, weights: np.ndarray) -> list[float]:
    """Solid-angle-weighted mean over finite texels, in float64 (suns of 3e5 stay exact)."""
    finite = np.isfinite(image).all(axis=-1)
    w = np.where(finite, weights, 0.0)[..., None]
    total = float(w.sum())
    if total <= 0:
        return [math.nan] * image.shape[-1]
    weighted = np.where(finite[..., None], image, 0.0).astype(np.float64) * w
    return (weighted.reshape(-1, image.shape[-1]).sum(axis=0) / total).tolist()
