"""Resampling between map representations, rotations, and named lat-long conventions.

Every conversion evaluates the source's bilinear interpolant ``L(w)`` on the texel grid
of a ``k`` times finer target and averages each ``k x k`` block weighted by the exact
solid angles of the fine texels:

    T_i = sum_{j in i} Omega_j L(w_j) / sum_{j in i} Omega_j.

So every target texel holds the area mean of ``L`` over its footprint: downsampling is
area-correct and the energy ``integral L dOmega = sum_i Omega_i T_i`` is kept up to the
quadrature error of the sub-grid; upsampling (k = 1) is plain bilinear. ``k`` defaults to
four times the ratio of target to source texel spacing (1 when upsampling 2x or more).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import cubemap as _cube
from . import latlong as _ll
from . import probe_maps as _probe
from .cubemap import CubeMap, PaddedCube, pad_cube
from .latlong import LatLong, PaddedLatLong, pad_latlong
from .lookup import EnvMap, lookup
from .probe_maps import Angular, MirrorBall
from .sphere import rotate, rotation_matrix


def texel_spacing(env: EnvMap) -> float:
    """Angular spacing (radians) of the map's texels at their finest relevant place."""
    if isinstance(env, (CubeMap, PaddedCube)):
        return (math.pi / 2.0) / env.size
    if isinstance(env, (LatLong, PaddedLatLong)):
        return math.pi / env.height
    if isinstance(env, MirrorBall):
        # Near the centre a pixel of the ball spans 2 * (2 / N) radians of reflection.
        return 4.0 / env.image.shape[0]
    if isinstance(env, Angular):
        return 2.0 * math.pi / env.image.shape[0]
    raise TypeError(f"not an environment map: {type(env).__name__}")


def _auto_supersample(src: EnvMap, target_spacing: float) -> int:
    """Sub-samples per target texel side: 1 (bilinear) when upsampling by 2x or more, else
    4 per source texel spacing, which keeps a one-texel sun's energy to ~0.1 % (k = 2: ~0.4 %)."""
    ratio = target_spacing / texel_spacing(src)
    if ratio <= 0.5:
        return 1
    return int(min(16, max(2, math.ceil(4.0 * ratio - 1e-9))))


def _rotation_or_identity(rotation):
    """None stays None (the identity is made inside the jit: no host-to-device transfer)."""
    return None if rotation is None else jnp.asarray(rotation, jnp.float32)


def _rotate_back(rotation, d):
    """``R^T d``, or ``d`` for no rotation."""
    return d if rotation is None else rotate(rotation.T, d)


def prepare(env: EnvMap) -> EnvMap:
    """The form of ``env`` that many lookups share: the seamless border of a cube map and
    the pole rows of a lat-long map built once (:func:`pad_cube`, :func:`pad_latlong`)."""
    if isinstance(env, CubeMap):
        return pad_cube(env)
    if isinstance(env, LatLong):
        return pad_latlong(env)
    return env


# Fine samples per block of a blocked conversion: a block's working set (directions,
# values, weights; ~40 bytes a sample) stays in cache, ~2.6 MB, whatever the map sizes
# (blocks of 2^20 samples ran 2-4x slower per sample).
BLOCK_SAMPLES = 1 << 16


def _sum_blocks(x, k, axis):
    """Sum of each run of ``k`` consecutive entries along ``axis`` (negative), as explicit
    adds of strided slices: XLA's CPU reduction over a short inner axis of a reshape ran
    ~4x slower than the adds (it dominated the supersampled conversions)."""
    axis = axis % x.ndim
    n = x.shape[axis] // k
    x = x.reshape(x.shape[:axis] + (n, k) + x.shape[axis + 1:])
    take = lambda i: jax.lax.index_in_dim(x, i, axis + 1, keepdims=False)  # noqa: E731
    out = take(0)
    for i in range(1, k):
        out = out + take(i)
    return out


def _block_mean(vals, weights, k):
    """Solid-angle-weighted mean over k x k blocks of (..., A*k, B*k, C) fine samples."""
    v = _sum_blocks(_sum_blocks(vals * weights[..., None], k, -3), k, -2)
    w = _sum_blocks(_sum_blocks(weights, k, -2), k, -1)
    return v / jnp.where(w > 0, w, 1.0)[..., None]


def _blocked_rows(rows: int, fine_per_row: int, k: int) -> tuple[int, int]:
    """Target rows per block and the number of blocks (the last may overrun, then is cut)."""
    per_block = max(1, min(rows, BLOCK_SAMPLES // max(1, fine_per_row * k)))
    return per_block, -(-rows // per_block)


@functools.partial(jax.jit, static_argnames=("size", "k"))
def _to_cube_jit(env, rotation, size, k):
    src = prepare(env)
    fine = size * k
    rb, nb = _blocked_rows(size, fine, k)
    col = (jnp.arange(fine, dtype=jnp.float32) + 0.5) / fine * 2.0 - 1.0

    def block(key):
        face, b = key[0], key[1]
        row = (b * (rb * k) + jnp.arange(rb * k)).astype(jnp.float32)
        tc, sc = jnp.meshgrid((row + 0.5) / fine * 2.0 - 1.0, col, indexing="ij")
        # dOmega/dA at the fine texel centre (midpoint rule; only ratios within a block
        # matter, exact to O(1/fine^2)).
        w = (1.0 + sc * sc + tc * tc) ** -1.5
        d = _cube.face_point(face, sc, tc, jnp)
        return _block_mean(lookup(src, _rotate_back(rotation, d)), w, k)

    keys = jnp.stack([jnp.repeat(jnp.arange(6), nb), jnp.tile(jnp.arange(nb), 6)], axis=-1)
    out = jax.lax.map(block, keys)  # (6 nb, rb, S, C)
    return out.reshape(6, nb * rb, size, -1)[:, :size]


@functools.partial(jax.jit, static_argnames=("height", "width", "k"))
def _to_latlong_jit(env, rotation, height, width, k):
    src = prepare(env)
    fw = width * k
    rb, nb = _blocked_rows(height, fw, k)
    u = (jnp.arange(fw, dtype=jnp.float32) + 0.5) / fw

    def block(b):
        row = (b * (rb * k) + jnp.arange(rb * k)).astype(jnp.float32)
        vv, uu = jnp.meshgrid((row + 0.5) / (height * k), u, indexing="ij")
        d = _ll.uv_to_dir(uu, vv)
        # a lat-long texel's solid angle is exactly proportional to sin(theta) at its
        # centre; rows past the last (v > 1, cut below) get |sin| so no mean divides by 0
        w = jnp.abs(jnp.sin(jnp.pi * vv))
        return _block_mean(lookup(src, _rotate_back(rotation, d)), w, k)

    out = jax.lax.map(block, jnp.arange(nb))  # (nb, rb, W, C)
    return out.reshape(nb * rb, width, -1)[:height]


def to_cube(env: EnvMap, size: int, supersample: int | None = None, rotation=None) -> CubeMap:
    """Resample any map to a ``CubeMap`` of face size ``size`` (area-correct, see module doc).

    ``rotation``: optional 3x3 matrix R; the result is the map rotated by R,
    ``L_out(w) = L_in(R^T w)``. Blocked: the memory beyond the input and the output is
    bounded (:data:`BLOCK_SAMPLES` fine samples at a time), whatever the sizes.
    """
    if size < 1:
        raise ValueError(f"cube face size must be positive, got {size}")
    k = supersample or _auto_supersample(env, (math.pi / 2.0) / size)
    return CubeMap(_to_cube_jit(env, _rotation_or_identity(rotation), int(size), int(k)))


def to_latlong(
    env: EnvMap,
    height: int,
    width: int | None = None,
    supersample: int | None = None,
    rotation=None,
) -> LatLong:
    """Resample any map to a ``LatLong`` of ``height`` x ``width`` (default 2 * height).

    Blocked like :func:`to_cube`.
    """
    width = 2 * height if width is None else width
    if height < 1 or width < 1:
        raise ValueError(f"lat-long size must be positive, got {height}x{width}")
    k = supersample or _auto_supersample(env, math.pi / height)
    return LatLong(_to_latlong_jit(env, _rotation_or_identity(rotation), int(height), int(width), int(k)))


def _probe_weights(kind: str, n: int) -> np.ndarray:
    """Solid angle per pixel (N, N) of a probe image; 0 outside the disc (float64 numpy,
    for tests and references; the conversion computes the same in-jit)."""
    a, b = _probe.pixel_ab(n)
    return np.asarray(_probe_weight_ab(kind, a, b, np, 2.0 / n))


def _probe_weight_ab(kind, a, b, xp, pixel):
    rho = xp.sqrt(a * a + b * b)
    da = pixel * pixel
    if kind == "mirrorball":
        w = xp.full_like(a, 4.0 * da)
    else:
        theta = np.pi * xp.minimum(rho, 1.0)
        small = rho <= 1e-12
        w = np.pi**2 * xp.where(small, 1.0, xp.sin(theta) / xp.where(small, 1.0, theta)) * da
    return xp.where(rho <= 1.0, w, 0.0)


@functools.partial(jax.jit, static_argnames=("size", "kind", "k"))
def _to_probe_jit(env, rotation, size, kind, k):
    src = prepare(env)
    fine = size * k
    rb, nb = _blocked_rows(size, fine, k)
    a = (jnp.arange(fine, dtype=jnp.float32) + 0.5) / fine * 2.0 - 1.0

    def block(bi):
        row = (bi * (rb * k) + jnp.arange(rb * k)).astype(jnp.float32)
        bb, aa = jnp.meshgrid(1.0 - (row + 0.5) / fine * 2.0, a, indexing="ij")
        w = _probe_weight_ab(kind, aa, bb, jnp, 2.0 / fine)
        d = _probe.mirrorball_ab_to_dir(aa, bb) if kind == "mirrorball" else _probe.angular_ab_to_dir(aa, bb)
        return _block_mean(lookup(src, _rotate_back(rotation, d)), w, k)

    out = jax.lax.map(block, jnp.arange(nb))
    return out.reshape(nb * rb, size, -1)[:size]


def _to_probe(env: EnvMap, size: int, kind: str, supersample: int | None, rotation) -> jnp.ndarray:
    if size < 1:
        raise ValueError(f"probe size must be positive, got {size}")
    spacing = (4.0 if kind == "mirrorball" else 2.0 * math.pi) / size
    k = supersample or _auto_supersample(env, spacing)
    return _to_probe_jit(env, _rotation_or_identity(rotation), int(size), kind, int(k))


def to_mirrorball(env: EnvMap, size: int, supersample: int | None = None, rotation=None) -> MirrorBall:
    """Render the map as a mirror-ball probe image (N, N, C); black outside the disc."""
    return MirrorBall(_to_probe(env, size, "mirrorball", supersample, rotation))


def to_angular(env: EnvMap, size: int, supersample: int | None = None, rotation=None) -> Angular:
    """Render the map as a Debevec angular map (N, N, C); black outside the disc."""
    return Angular(_to_probe(env, size, "angular", supersample, rotation))


def rotate_env(env: EnvMap, rotation=None, *, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0,
               degrees: bool = True, supersample: int | None = None) -> EnvMap:
    """The map rotated by ``rotation`` (3x3) or by yaw/pitch/roll: ``L_out(w) = L_in(R^T w)``.

    The result has the input's type and resolution. Angles follow
    :func:`envmap_jax.maps.sphere.rotation_matrix`.
    """
    r = rotation if rotation is not None else rotation_matrix(yaw, pitch, roll, degrees=degrees)
    k = supersample or _auto_supersample(env, texel_spacing(env))
    if isinstance(env, (CubeMap, PaddedCube)):
        return to_cube(env, env.size, k, rotation=r)
    if isinstance(env, (LatLong, PaddedLatLong)):
        return to_latlong(env, env.height, env.width, k, rotation=r)
    if isinstance(env, MirrorBall):
        return to_mirrorball(env, env.image.shape[0], k, rotation=r)
    if isinstance(env, Angular):
        return to_angular(env, env.image.shape[0], k, rotation=r)
    raise TypeError(f"not an environment map: {type(env).__name__}")


# --------------------------------------------------------------------------------------
# Named lat-long conventions.
#
# Each system addresses a lat-long image by (u, v), u left to right in [0, 1), v top to
# bottom, all with the top row looking up and cell-centred texels. They differ in which
# longitude sits where. In our world frame (+Y up) every one is u_sys = s * u_ours + c
# (mod 1), derived from the system's own formula:
#   openexr / mitsuba : u = atan2(x, -z) / 2pi                       -> s = +1, c = 0
#   skylibs / nvdiffrec / usc: u = 1/2 + atan2(x, -z) / 2pi (centre -Z) -> s = +1, c = 1/2
#   threejs  (equirectUv): u = atan(dir.z, dir.x) / 2pi + 1/2 (centre +X) -> s = +1, c = 1/4
#   blender  (Cycles direction_to_equirectangular, z-up; Blender (x, y, z) = ours (x, -z, y)):
#            u = 1/2 - atan2(y_b, x_b) / 2pi (centre +X)              -> s = +1, c = 1/4
#   py360convert (xyz2uv, its x, y, z taken as ours): u = atan2(x, z) / 2pi + 1/2 -> s = -1, c = 0
#            (py360convert's frame is left-handed: its +x is a viewer's right when looking
#            along +z, so read literally its panoramas are our mirror image.)

_CONVENTION_MAP = {
    "openexr": (1, 0.0),
    "mitsuba": (1, 0.0),
    "skylibs": (1, 0.5),
    "nvdiffrec": (1, 0.5),
    "usc": (1, 0.5),
    "threejs": (1, 0.25),
    "blender": (1, 0.25),
    "py360convert": (-1, 0.0),
}


def convention_uv(name: str, dirs: Float[Array, "... 3"]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """(u, v) at which a lat-long image stored in convention ``name`` shows direction ``dirs``."""
    s, c = _convention(name)
    u, v = _ll.dir_to_uv(jnp.asarray(dirs))
    return jnp.mod(s * u + c, 1.0), v


def _convention(name: str) -> tuple[int, float]:
    key = name.lower().replace("-", "").replace("_", "").replace(".", "")
    if key not in _CONVENTION_MAP:
        raise ValueError(f"unknown lat-long convention {name!r}; known: {', '.join(_CONVENTION_MAP)}")
    return _CONVENTION_MAP[key]


def _remap_columns(image, sign: int, offset: float, inverse: bool):
    """Resample columns so that column u_out shows what column (sign*u + offset) showed.

    Exact (a roll and/or flip) whenever ``offset * W`` is an integer; otherwise linear in u.
    """
    w = image.shape[1]
    j = np.arange(w) + 0.5
    if inverse:  # u_src = (u_out - offset) * sign
        src = (j / w - offset) * sign
    else:
        src = sign * j / w + offset
    x = np.mod(src * w - 0.5, w)
    x0 = np.floor(x + 1e-9)
    f = x - x0
    f = np.where(np.abs(f) < 1e-9, 0.0, f)
    x0 = x0.astype(np.int64) % w
    x1 = (x0 + 1) % w
    img = jnp.asarray(image)
    if np.all(f == 0.0):
        return img[:, x0]
    fj = jnp.asarray(f, img.dtype)[None, :, None]
    return img[:, x0] * (1.0 - fj) + img[:, x1] * fj


def latlong_from_convention(image: Float[Array, "H W C"], name: str) -> LatLong:
    """Interpret a lat-long image stored in convention ``name`` as our ``LatLong``."""
    s, c = _convention(name)
    return LatLong(_remap_columns(image, s, c, inverse=False))


def latlong_to_convention(env: LatLong, name: str) -> Float[Array, "H W C"]:
    """The image of our ``LatLong`` as stored in convention ``name``."""
    s, c = _convention(name)
    return _remap_columns(env.image, s, c, inverse=True)


def latlong_for_mitsuba(image: Float[Array, "H W C"]) -> np.ndarray:
    """The (2H + 1, W, C) image whose Mitsuba 3 ``envmap`` interpolation equals our lookup.

    Mitsuba puts row k of an H'-row bitmap at ``v = k / (H' - 1)`` (first and last rows on
    the poles; src/emitters/envmap.cpp). With ``H' = 2H + 1`` its odd rows sit on our
    cell-centred texels, its even rows halfway between them (the mean of the two rows,
    which is our bilinear value there) and on the poles (the mean of the edge row, where
    our lookup ends). Checked texel by texel in tests/test_render_mitsuba.py.
    """
    image = np.asarray(image)
    h, w, c = image.shape
    out = np.empty((2 * h + 1, w, c), image.dtype)
    out[1::2] = image
    out[2:-1:2] = 0.5 * (image[:-1] + image[1:])
    out[0] = image[0].mean(axis=0)
    out[-1] = image[-1].mean(axis=0)
    return out


def convert(env: EnvMap, to: str, size: int | None = None) -> EnvMap:
    """Convert to ``to`` in {"cube", "latlong", "mirrorball", "angular"} (size: face/height/N)."""
    default = {
        "cube": lambda e: max(1, int(round((math.pi / 2) / texel_spacing(e)))),
        "latlong": lambda e: max(1, int(round(math.pi / texel_spacing(e)))),
        "mirrorball": lambda e: max(1, int(round(4.0 / texel_spacing(e)))),
        "angular": lambda e: max(1, int(round(2 * math.pi / texel_spacing(e)))),
    }
    if to not in default:
        raise ValueError(f"unknown target {to!r}; use one of {', '.join(default)}")
    size = size or default[to](env)
    return {"cube": to_cube, "latlong": to_latlong, "mirrorball": to_mirrorball, "angular": to_angular}[to](env, size)
