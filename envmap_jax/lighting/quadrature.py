"""Shared quadrature over the texels of a map: directions, exact solid angles, accurate sums.

A ``CubeMap`` or ``LatLong`` is read as piecewise constant over its texels; integrals over
the sphere become sums ``sum_t f(w_t) L_t Omega_t`` over texel centres ``w_t`` with exact
texel solid angles ``Omega_t`` (summing to 4 pi). Every lighting module (SH projection,
irradiance, light extraction, specular) takes its texels from here, and adds them with the
blocked + pairwise sums below, so float32 sums over maps with 3e5 suns keep ~1e-7.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps import cubemap as _cube
from ..maps import latlong as _ll
from ..maps.cubemap import CubeMap, CubeMip
from ..maps.latlong import LatLong

__all__ = [
    "texel_geometry",
    "map_layout",
    "env_texels",
    "texel_angular_size",
    "tree_sum",
    "blocked_weighted_sum",
    "map_blocks",
]


@functools.lru_cache(maxsize=16)
def texel_geometry(kind: str, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """float64 (T, 3) unit texel directions and (T,) exact solid angles of a map layout.

    ``kind``: ``"cube"`` (``shape = (S,)``, faces in OpenGL order, rows top first) or
    ``"latlong"`` (``shape = (H, W)``). Cached: the layout, not the map, decides them.
    """
    if kind == "cube":
        size = shape[0]
        return _cube.texel_grid64(size).reshape(-1, 3), _cube.solid_angles64(size).reshape(-1)
    h, w = shape
    return _ll.texel_grid64(h, w).reshape(-1, 3), _ll.solid_angles64(h, w).reshape(-1)


def map_layout(env) -> tuple[str, tuple[int, ...], Float[Array, "T C"]]:
    """Layout key (``"cube"``/``"latlong"``), its shape and the flattened (T, C) radiance."""
    if isinstance(env, CubeMip):
        env = env.levels[0]
    if isinstance(env, CubeMap):
        return "cube", (env.faces.shape[1],), env.faces.reshape(-1, env.faces.shape[-1])
    if isinstance(env, LatLong):
        h, w, c = env.image.shape
        return "latlong", (h, w), env.image.reshape(-1, c)
    raise TypeError(
        f"expected a CubeMap or LatLong map, not {type(env).__name__}; resample it with "
        "envmap_jax.maps.convert.to_cube first"
    )


def env_texels(env) -> tuple[np.ndarray, np.ndarray, Float[Array, "T C"]]:
    """Texel directions (T, 3) and exact solid angles (T,) (float64 numpy) and radiance (T, C)."""
    kind, shape, values = map_layout(env)
    dirs, omega = texel_geometry(kind, shape)
    return dirs, omega, values


@functools.lru_cache(maxsize=16)
def texel_angular_size(kind: str, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Angular extents (radians) of every texel along its two grid axes, (T,) each.

    Lat-long: ``(2 pi / W) sin(theta)`` across and ``pi / H`` down. Cube: ``sqrt(Omega_t)``
    for both (texels of a cube face are nearly square in angle).
    """
    dirs, omega = texel_geometry(kind, shape)
    if kind == "latlong":
        h, w = shape
        sin_t = np.sqrt(np.maximum(0.0, 1.0 - dirs[:, 1] ** 2))
        return 2.0 * np.pi / w * sin_t, np.full(dirs.shape[0], np.pi / h)
    side = np.sqrt(omega)
    return side, side


def tree_sum(x: Float[Array, "N ..."]) -> Float[Array, "..."]:
    """Sum over axis 0 by a pairwise tree (error ~ log2(N) eps instead of ~N eps)."""
    while x.shape[0] > 1:
        if x.shape[0] % 2:
            x = jnp.concatenate([x, jnp.zeros_like(x[:1])], axis=0)
        x = x[0::2] + x[1::2]
    return x[0]


def block_rows(n: int, block: int) -> tuple[int, int]:
    """Number of blocks and padded length for splitting ``n`` rows into ``block``-sized blocks."""
    nb = max(1, -(-n // block))
    return nb, nb * block


def blocked_weighted_sum(
    weights: Float[Array, "T K"], values: Float[Array, "T C"], block: int = 512
) -> Float[Array, "K C"]:
    """``weights^T @ values`` summed in blocks of ``block`` rows, blocks added pairwise.

    Each block is one small matmul (error ~ block * eps at worst); the block results are
    added by :func:`tree_sum`, so the total error grows like ``log2(T / block)``, not ``T``.
    """
    t = weights.shape[0]
    nb, tp = block_rows(t, block)
    if tp != t:
        weights = jnp.concatenate([weights, jnp.zeros((tp - t,) + weights.shape[1:], weights.dtype)])
        values = jnp.concatenate([values, jnp.zeros((tp - t,) + values.shape[1:], values.dtype)])
    wb = weights.reshape(nb, block, -1)
    vb = values.reshape(nb, block, -1)
    partial = jnp.einsum("btk,btc->bkc", wb, vb, precision=jax.lax.Precision.HIGHEST)
    return tree_sum(partial)


def map_blocks(fn, rows: Float[Array, "N D"], block: int):
    """``fn`` applied to row blocks of ``rows`` (lax.map, padded), concatenated back to N rows."""
    n = rows.shape[0]
    if n <= block:
        return fn(rows)
    nb = -(-n // block)
    pad = nb * block - n
    padded = jnp.concatenate([rows, jnp.broadcast_to(rows[:1], (pad,) + rows.shape[1:])]) if pad else rows
    out = jax.lax.map(fn, padded.reshape((nb, block) + rows.shape[1:]))
    return out.reshape((nb * block,) + out.shape[2:])[:n]
