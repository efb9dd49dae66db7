"""Lat-long (equirectangular) maps and their lookup; named conventions of other systems.

Our convention (docs/conventions.md) is OpenEXR's and Mitsuba 3's: row 0 is +Y, the centre column
looks along +Z, +X sits at u = 0.25, longitude decreases left to right,

    u = atan2(x, -z) / (2 pi)  (mod 1),     v = acos(y) / pi,

texel ``(i, j)`` centred at ``((j + 0.5) / W, (i + 0.5) / H)``. Inverse:
``x = sin(pi v) sin(2 pi u)``, ``y = cos(pi v)``, ``z = -sin(pi v) cos(2 pi u)``.

Bilinear lookup wraps in longitude. Between the first row's centres and the pole it blends
linearly toward the pole value, the mean of that row (likewise at the bottom), so the
lookup is continuous *at* the pole (where longitude is undefined). There the lookup is
a cone, ``L = P + (theta / theta_0) (R(phi) - P)`` (``R`` the first row's interpolant,
``theta_0 = pi / 2H``), which has no gradient exactly at the pole; the gradient with
respect to the (unnormalised) direction is defined there as the limit of central
differences, ``dL/dx = (R(+x) - R(-x)) / (2 theta_0 |y|)`` (likewise z; 0 along y).
Other systems' lat-long conventions are converted in :mod:`envmap_jax.maps.convert`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .cubemap import bilinear4, gather_rows, materialize
from .sphere import TINY, check_directions, rescale_directions, safe_atan2, safe_sqrt


class LatLong(eqx.Module):
    """An equirectangular environment map, ``image`` (H, W, C), OpenEXR/Mitsuba orientation."""

    image: Float[Array, "H W C"]

    def __check_init__(self):
        shape = getattr(self.image, "shape", None)
        if shape is None or len(shape) != 3 or shape[0] < 1 or shape[1] < 1:
            raise ValueError(f"LatLong image must have shape (H, W, C); got {shape}")

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def channels(self) -> int:
        return int(self.image.shape[2])


def dir_to_uv(dirs: Float[Array, "... 3"]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """``(u, v)`` in [0, 1) x [0, 1] for directions of any length (zero -> (0, 0))."""
    u, v, _ = _uv(rescale_directions(check_directions(dirs)))
    return u, v


def _uv(dirs):
    """(u, v) and the pole mask for rescaled directions. Within 1e-15 of the axis (where
    ``safe_sqrt`` gives rho = 0) the longitude is set to 0 with a zero gradient: the
    value there is the pole's whatever the longitude, and 1 / rho^2 would overflow."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    rho2 = x * x + z * z
    pole = rho2 <= TINY
    u = safe_atan2(jnp.where(pole, 0.0, x), jnp.where(pole, 0.0, -z)) * (0.5 / np.pi)
    u = jnp.where(u < 0, u + 1.0, u)
    rho = safe_sqrt(rho2)
    v = safe_atan2(rho, y) * (1.0 / np.pi)
    return u, v, pole


def uv_to_dir(u: Float[Array, "..."], v: Float[Array, "..."], xp=jnp) -> Float[Array, "... 3"]:
    """Unit direction for lat-long coordinates (the inverse of :func:`dir_to_uv`)."""
    theta, phi = np.pi * v, 2.0 * np.pi * u
    st = xp.sin(theta)
    return xp.stack([st * xp.sin(phi), xp.cos(theta), -st * xp.cos(phi)], axis=-1)


@functools.lru_cache(maxsize=32)
def _texel_grid_np(height: int, width: int) -> np.ndarray:
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return uv_to_dir(uu, vv, xp=np)


def texel_grid64(height: int, width: int) -> np.ndarray:
    """float64 unit directions of the texel centres, (H, W, 3) (cached; read-only use)."""
    return _texel_grid_np(height, width)


def texel_directions(height: int, width: int | None = None, dtype=jnp.float32) -> Float[Array, "H W 3"]:
    """Unit directions of texel centres of an H x W lat-long map (W defaults to 2H)."""
    width = 2 * height if width is None else width
    return jnp.asarray(_texel_grid_np(height, width), dtype=dtype)


@functools.lru_cache(maxsize=32)
def _solid_angles_np(height: int, width: int) -> np.ndarray:
    c = np.cos(np.pi * np.arange(height + 1) / height)
    row = (c[:-1] - c[1:]) * (2.0 * np.pi / width)
    return np.broadcast_to(row[:, None], (height, width)).copy()


def solid_angles64(height: int, width: int) -> np.ndarray:
    """float64 exact solid angles of the texels, (H, W) (cached; read-only use)."""
    return _solid_angles_np(height, width)


def texel_solid_angles(height: int, width: int | None = None, dtype=jnp.float32) -> Float[Array, "H W"]:
    """Exact solid angle of each texel, ``(2 pi / W)(cos theta_i - cos theta_{i+1})``; sums to 4 pi."""
    width = 2 * height if width is None else width
    return jnp.asarray(_solid_angles_np(height, width), dtype=dtype)


def _row_at(row, u):
    """Row ``row`` (W, C) linearly interpolated in u (wrapping), at a static u."""
    w = row.shape[0]
    x = (u * w - 0.5) % w
    j0 = int(np.floor(x))
    f = x - j0
    return (1.0 - f) * row[j0] + f * row[(j0 + 1) % w]


def _pole_slopes(img):
    """Central-difference slopes across each pole, ``(gx, gz)``, each (2, C): north, south.

    ``gx = (R(u(+x)) - R(u(-x))) / (2 theta_0)`` with ``u(+x) = 1/4, u(-x) = 3/4,
    u(+z) = 1/2, u(-z) = 0`` on the first row (north) or the last (south).
    """
    inv_2theta0 = img.shape[0] / np.pi  # theta_0 = pi / (2 H)
    rows = (img[0], img[-1])
    gx = jnp.stack([(_row_at(r, 0.25) - _row_at(r, 0.75)) * inv_2theta0 for r in rows])
    gz = jnp.stack([(_row_at(r, 0.5) - _row_at(r, 0.0)) * inv_2theta0 for r in rows])
    return gx, gz


@jax.custom_jvp
def _with_pole_gradient(out, dirs, at_pole, gx, gz):
    """``out`` unchanged; its JVP adds, at the poles, the slope ``(dx gx + dz gz) / |y|``
    (module doc). Free in a forward pass. No tangent in ``gx, gz``: the added term is zero."""
    return out


@_with_pole_gradient.defjvp
def _with_pole_gradient_jvp(primals, tangents):
    out, dirs, at_pole, gx, gz = primals
    d_out, d_dirs = tangents[0], tangents[1]
    y = dirs[..., 1]
    ay = jnp.abs(y)
    on = at_pole & (ay > 0)  # not the zero vector
    inv_y = jnp.where(on, 1.0 / jnp.where(on, ay, 1.0), 0.0)[..., None]
    north = (y > 0)[..., None]
    slope = d_dirs[..., 0:1] * jnp.where(north, gx[0], gx[1]) + d_dirs[..., 2:3] * jnp.where(north, gz[0], gz[1])
    return out, d_out + slope * inv_y


def downsample_latlong(env: LatLong, factor: int) -> LatLong:
    """Exact area-weighted ``factor x factor`` reduction: each parent texel is the
    solid-angle-weighted mean of its children (rows weighted by ``cos theta_i -
    cos theta_{i+1}``), so the integral of L over the sphere is kept exactly (up to
    rounding). A cheap first step for very large maps (8k panoramas) before irradiance
    or prefiltering; H and W must be multiples of ``factor``.
    """
    img = env.image
    h, w, c = img.shape
    if factor < 1 or h % factor or w % factor:
        raise ValueError(f"cannot reduce a {w}x{h} lat-long map by {factor}: both sides must be multiples of it")
    if factor == 1:
        return env
    edges = jnp.cos(jnp.pi * jnp.arange(h + 1, dtype=jnp.float32) / h)
    wr = (edges[:-1] - edges[1:]).astype(img.dtype)  # (H,): row solid angle / (2 pi / W)
    num = (img * wr[:, None, None]).reshape(h // factor, factor, w // factor, factor, c).sum(axis=(1, 3))
    den = wr.reshape(h // factor, factor).sum(axis=1) * factor
    return LatLong(num / den[:, None, None])


class PaddedLatLong(eqx.Module):
    """A lat-long map with its lookup border built once (see :func:`pad_latlong`).

    ``padded``: (H+2, W+1, C): the pole values (row means) above and below, and column 0
    repeated at the right, so the longitude wrap needs no integer modulo (slow on XLA's
    CPU backend). ``slope_x``, ``slope_z``: (2, C) central-difference slopes across the
    north and south poles (module doc). Pays when one map serves many lookup calls
    (conversions, rendering loops).
    """

    padded: Float[Array, "H+2 W+1 C"]
    slope_x: Float[Array, "2 C"]
    slope_z: Float[Array, "2 C"]

    @property
    def height(self) -> int:
        return int(self.padded.shape[0]) - 2

    @property
    def width(self) -> int:
        return int(self.padded.shape[1]) - 1

    @property
    def channels(self) -> int:
        return int(self.padded.shape[2])

    @property
    def image(self) -> Float[Array, "H W C"]:
        return self.padded[1:-1, :-1]


def pad_latlong(env: LatLong) -> PaddedLatLong:
    """Build the lookup border once; differentiable (row means and a copied column)."""
    img = env.image
    h, w, c = img.shape
    top = jnp.broadcast_to(img[:1].mean(axis=1, keepdims=True), (1, w, c))
    bot = jnp.broadcast_to(img[-1:].mean(axis=1, keepdims=True), (1, w, c))
    padded = jnp.concatenate([top, img, bot], axis=0)
    padded = jnp.concatenate([padded, padded[:, :1]], axis=1)
    gx, gz = _pole_slopes(img)
    return PaddedLatLong(padded, gx, gz)


def lookup_latlong(
    env: LatLong | PaddedLatLong, dirs: Float[Array, "... 3"], filter: str = "bilinear"
) -> Float[Array, "... C"]:
    """Radiance of a lat-long map looking along ``dirs``; bilinear (seamless) or nearest.

    Gradients with respect to ``dirs`` are exact everywhere off the poles and the
    central-difference limit on them (module doc).
    """
    if filter not in ("bilinear", "nearest"):
        raise ValueError(f"unknown filter {filter!r}; use 'bilinear' or 'nearest'")
    dirs = rescale_directions(check_directions(dirs))
    u, v, at_pole = _uv(dirs)
    h, w, c = env.height, env.width, env.channels
    if filter == "nearest":
        j = jnp.clip(jnp.floor(u * w), 0, w - 1).astype(jnp.int32)
        i = jnp.clip(jnp.floor(v * h), 0, h - 1).astype(jnp.int32)
        if isinstance(env, PaddedLatLong):
            return gather_rows(env.padded.reshape(-1, c), (i + 1) * (w + 1) + j)
        return gather_rows(env.image.reshape(-1, c), i * w + j)
    padded = env if isinstance(env, PaddedLatLong) else pad_latlong(env)
    wp = w + 1
    flat = padded.padded.reshape(-1, c)
    x = u * w - 0.5
    x = jnp.where(x < 0.0, x + w, x)
    # Row coordinate in the padded image, whose first and last rows hold the pole values.
    # The poles sit half a texel beyond the outer texel centres, so that half texel is
    # stretched over a full padded row: the pole value is reached exactly at v = 0 and 1.
    yr = v * h - 0.5
    y = jnp.where(yr < 0.0, 1.0 + 2.0 * yr, jnp.where(yr > h - 1.0, h + 2.0 * (yr - (h - 1.0)), yr + 1.0))
    x0f = jnp.clip(jnp.floor(x), 0.0, w - 1.0)
    y0f = jnp.clip(jnp.floor(y), 0.0, float(h))
    fx = jnp.clip(x - x0f, 0.0, 1.0)
    fy = jnp.clip(y - y0f, 0.0, 1.0)
    base = y0f.astype(jnp.int32) * wp + x0f.astype(jnp.int32)
    base, fx, fy = materialize(base, fx, fy)
    out = bilinear4(flat, base, base + 1, base + wp, base + wp + 1, fx, fy)
    return _with_pole_gradient(out, dirs, at_pole, padded.slope_x, padded.slope_z)
