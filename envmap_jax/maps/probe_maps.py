"""Light-probe image formats: the mirror ball ("sphere") and Debevec's angular map.

Both are square images (N, N, C) addressed by normalised coordinates (a, b) in [-1, 1]^2,
a to the right, b up (row 0 is the top, b = 1 - 2 (i + 0.5) / N, a = 2 (j + 0.5) / N - 1).
The image centre is +Z (the direction back toward the camera that took the photo), +X
right, +Y up, the rim -Z (docs/conventions.md).

Mirror ball (orthographic view of a perfect mirror sphere, viewer at v = +Z):
    n = (a, b, sqrt(1 - a^2 - b^2)),   r = 2 (n . v) n - v,
inverse n = normalize(r + v), (a, b) = (n_x, n_y); every rim point maps to -Z.
dOmega = 4 dA: the unit disc (area pi) covers the whole sphere.

Angular map: theta = pi |(a, b)| is the angle from +Z and (a, b) points along (r_x, r_y):
    r = (sin(theta) a / rho, sin(theta) b / rho, cos(theta)),  rho = |(a, b)|.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .sphere import check_directions, rescale_directions, safe_atan2, safe_norm, safe_normalize, safe_sqrt


class MirrorBall(eqx.Module):
    """A mirror-ball probe image (N, N, C) in the convention of the module doc."""

    image: Float[Array, "N N C"]

    def __check_init__(self):
        s = getattr(self.image, "shape", None)
        if s is None or len(s) != 3 or s[0] != s[1]:
            raise ValueError(f"MirrorBall image must be square (N, N, C); got {s}")


class Angular(eqx.Module):
    """A Debevec angular-map probe image (N, N, C) in the convention of the module doc."""

    image: Float[Array, "N N C"]

    def __check_init__(self):
        s = getattr(self.image, "shape", None)
        if s is None or len(s) != 3 or s[0] != s[1]:
            raise ValueError(f"Angular image must be square (N, N, C); got {s}")


def mirrorball_ab_to_dir(a: Float[Array, "..."], b: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """Reflected direction for image position (a, b); positions outside the disc clamp to the rim."""
    nz = safe_sqrt(1.0 - a * a - b * b)
    return jnp.stack([2.0 * nz * a, 2.0 * nz * b, 2.0 * nz * nz - 1.0], axis=-1)


def mirrorball_dir_to_ab(dirs: Float[Array, "... 3"]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """Image position (a, b) of a direction on the mirror ball (r = -Z goes to the rim point (1, 0))."""
    r = safe_normalize(dirs)
    n = safe_normalize(r + jnp.array([0.0, 0.0, 1.0], r.dtype), fallback=(1.0, 0.0, 0.0))
    return n[..., 0], n[..., 1]


def angular_ab_to_dir(a: Float[Array, "..."], b: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """Direction for angular-map position (a, b); radii beyond 1 clamp to -Z."""
    rho = safe_norm(jnp.stack([a, b], axis=-1))
    theta = jnp.pi * jnp.minimum(rho, 1.0)
    # sin(theta)/rho -> pi as rho -> 0; keep the singular branch out of the gradient.
    small = rho < 1e-6
    k = jnp.where(small, jnp.pi, jnp.sin(theta) / jnp.where(small, 1.0, rho))
    return jnp.stack([k * a, k * b, jnp.cos(theta)], axis=-1)


def angular_dir_to_ab(dirs: Float[Array, "... 3"]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """Angular-map position of a direction."""
    r = safe_normalize(dirs)
    rxy = safe_norm(r[..., :2])
    theta = safe_atan2(rxy, r[..., 2])
    small = rxy < 1e-12
    k = jnp.where(small, 1.0 / jnp.pi, theta / (jnp.pi * jnp.where(small, 1.0, rxy)))
    # Exactly at -Z the azimuth is undefined: put it on the rim point (1, 0).
    a = jnp.where(small & (r[..., 2] < 0), 1.0, k * r[..., 0])
    return a, k * r[..., 1]


def pixel_ab(n: int, xp=np):
    """(a, b) of the pixel centres of an N x N probe image, each (N, N)."""
    c = (xp.arange(n) + 0.5) / n * 2.0 - 1.0
    a = xp.broadcast_to(c[None, :], (n, n))
    b = xp.broadcast_to(-c[:, None], (n, n))
    return a, b


def _bilinear_image(img, a, b):
    """Bilinear sample of an (N, N, C) image at (a, b), clamped at the border, over the
    disc only: each of the four taps counts where its pixel centre lies on the disc
    (``a^2 + b^2 <= 1``), and the weights are renormalised over those. Near the rim (for
    the mirror ball, every direction within ~30 degrees of -Z) a plain bilinear lookup
    would blend in the image's corners, which hold no direction (black, or whatever the
    photo shows there). A position with no tap on the disc falls back to the plain blend."""
    n, _, c = img.shape
    x = jnp.clip((a + 1.0) * 0.5 * n - 0.5, 0.0, n - 1.0)
    y = jnp.clip((1.0 - b) * 0.5 * n - 0.5, 0.0, n - 1.0)
    x0f = jnp.clip(jnp.floor(x), 0.0, max(n - 2, 0))
    y0f = jnp.clip(jnp.floor(y), 0.0, max(n - 2, 0))
    fx = (x - x0f)[..., None]
    fy = (y - y0f)[..., None]
    x0 = x0f.astype(jnp.int32)
    y0 = y0f.astype(jnp.int32)
    x1 = jnp.minimum(x0 + 1, n - 1)
    y1 = jnp.minimum(y0 + 1, n - 1)
    flat = img.reshape(-1, c)

    def on_disc(i, j):
        pa = 2.0 * (j.astype(img.dtype) + 0.5) / n - 1.0
        pb = 1.0 - 2.0 * (i.astype(img.dtype) + 0.5) / n
        return (pa * pa + pb * pb <= 1.0).astype(img.dtype)[..., None]

    taps = ((y0, x0, (1.0 - fx) * (1.0 - fy)), (y0, x1, fx * (1.0 - fy)),
            (y1, x0, (1.0 - fx) * fy), (y1, x1, fx * fy))
    plain = sum(w * flat[i * n + j] for i, j, w in taps)
    masked = sum(w * on_disc(i, j) * flat[i * n + j] for i, j, w in taps)
    total = sum(w * on_disc(i, j) for i, j, w in taps)
    ok = total > 1e-6
    return jnp.where(ok, masked / jnp.where(ok, total, 1.0), plain)


def _nearest_image(img, a, b):
    n, _, c = img.shape
    j = jnp.clip(jnp.floor((a + 1.0) * 0.5 * n), 0, n - 1).astype(jnp.int32)
    i = jnp.clip(jnp.floor((1.0 - b) * 0.5 * n), 0, n - 1).astype(jnp.int32)
    return img.reshape(-1, c)[i * n + j]


def lookup_probe(env: MirrorBall | Angular, dirs: Float[Array, "... 3"], filter: str = "bilinear"):
    """Radiance of a probe image looking along ``dirs``."""
    dirs = rescale_directions(check_directions(dirs))
    if isinstance(env, MirrorBall):
        a, b = mirrorball_dir_to_ab(dirs)
    else:
        a, b = angular_dir_to_ab(dirs)
    if filter == "nearest":
        return _nearest_image(env.image, a, b)
    if filter != "bilinear":
        raise ValueError(f"unknown filter {filter!r}; use 'bilinear' or 'nearest'")
    return _bilinear_image(env.image, a, b)


def probe_texel_directions(kind: str, n: int, dtype=jnp.float32):
    """Directions (N, N, 3) and the mask (N, N) of pixels whose centre lies on the disc."""
    a, b = pixel_ab(n)
    a, b = jnp.asarray(a, dtype), jnp.asarray(b, dtype)
    mask = a * a + b * b <= 1.0
    d = mirrorball_ab_to_dir(a, b) if kind == "mirrorball" else angular_ab_to_dir(a, b)
    return d, mask
