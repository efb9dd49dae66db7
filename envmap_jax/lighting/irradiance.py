"""Diffuse irradiance of an environment map, by three methods behind one interface.

    E(n) = integral over the sphere of L(w) max(0, n . w) dw          (NOT divided by pi)

A Lambertian surface of albedo ``rho`` with normal ``n`` has radiance ``rho E(n) / pi``.
The map is read as piecewise constant over its texels, with exact texel solid angles
``Omega_t``; so the reference ("exact") value is ``sum_t L_t Omega_t max(0, n . w_t)``.

Methods (``irradiance(env, normals, method=...)``):

- ``"exact"``: that sum, blocked over normals (``lax.map``) and texels (pairwise tree),
  so memory stays bounded (about ``max_elements`` floats) and float32 keeps ~1e-7.
- ``"sh"``: Ramamoorthi & Hanrahan 2001. ``E_lm = A_l L_lm`` with the clamped-cosine
  coefficients ``A_0 = pi, A_1 = 2 pi / 3, A_l = 0`` for odd ``l > 1`` and for even ``l``
  ``A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * l! / (2^l ((l/2)!)^2)``; any order,
  optional ringing window. At order 2 this is also the quadratic form
  ``E(n) = n~^T M n~`` with ``n~ = (x, y, z, 1)`` (:func:`irradiance_quadratic_form`,
  constants c1..c5 = 0.429043, 0.511664, 0.743125, 0.886227, 0.247708).
- ``"auto"``: the most powerful texels, or b x b blocks of texels (sun, lamps,
  softboxes), are kept as directional lights ``sum_j i_j max(0, d_j . n)`` (a texel's
  ``i_j = L_j Omega_j`` is exact; a block's light sits on its first moment, exact wherever
  the block is lit, :func:`block_lights`), and the rest of the map goes through SH (up to
  order 32 on lat-long maps, whose projection is separable, ``sh.project_latlong``). The
  light count, block size and order are chosen for a stated error target from a cheap
  estimate (see :func:`irradiance_auto`) and reported (``IrradianceModel.describe()``).

All three are linear in the map, hence differentiable with respect to it.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..maps import cubemap as _cube
from ..maps.cubemap import CubeMap
from ..maps.sphere import fibonacci_sphere, safe_normalize
from . import sh as _sh
from . import quadrature as _quad
from .lights import Lights, brightest_texel_lights, shade_lights
from .split import LightClusters, find_light_clusters, split_lights
from .quadrature import env_texels, map_blocks as _map_blocks, tree_sum
from .sh import (
    clamped_cosine_kernel,
    clamped_cosine_sh,
    sh_eval,
    sh_order_of,
    sh_project,
    sh_reconstruct,
    sh_window,
    zonal_kernel_coeffs,
)

__all__ = [
    "clamped_cosine_sh",
    "clamped_cosine_kernel",
    "RH_CONSTANTS",
    "irradiance_sh_coeffs",
    "sh_irradiance",
    "irradiance_quadratic_form",
    "eval_quadratic_form",
    "irradiance_exact",
    "IrradianceModel",
    "fit_irradiance_model",
    "irradiance_auto",
    "irradiance",
    "irradiance_map",
    "grid_lights",
    "block_lights",
    "texel_blocks",
    "eval_irradiance_model",
]


# --------------------------------------------------------------------------------------
# The clamped cosine in SH


def _a_per_coeff(order: int) -> np.ndarray:
    return zonal_kernel_coeffs(order)


def _rh_constants() -> tuple[float, float, float, float, float]:
    """c1..c5 of Ramamoorthi & Hanrahan (eq. 12), from A_l and the basis normalisations."""
    a0, a1, a2 = (clamped_cosine_sh(l) for l in range(3))
    k0 = 0.5 * math.sqrt(1.0 / math.pi)
    k1 = 0.5 * math.sqrt(3.0 / math.pi)
    k2a = 0.5 * math.sqrt(15.0 / math.pi)  # xy, yz, xz
    k20 = 0.25 * math.sqrt(5.0 / math.pi)  # 3z^2 - 1
    k22 = 0.25 * math.sqrt(15.0 / math.pi)  # x^2 - y^2
    c1 = a2 * k22
    c2 = a1 * k1 / 2.0
    c3 = a2 * k20 * 3.0
    c4 = a0 * k0
    c5 = a2 * k20
    assert abs(c1 - a2 * k2a / 2.0) < 1e-12
    return c1, c2, c3, c4, c5


RH_CONSTANTS = _rh_constants()
"""(c1, c2, c3, c4, c5) = (0.429043, 0.511664, 0.743125, 0.886227, 0.247708)."""


def irradiance_sh_coeffs(coeffs: Float[Array, "K C"], window: str | None = None) -> Float[Array, "K C"]:
    """Irradiance SH ``E_lm = A_l w_l L_lm`` from radiance SH ``L_lm`` (optional window)."""
    order = sh_order_of(coeffs.shape[0])
    scale = _a_per_coeff(order)
    if window:
        scale = scale * sh_window(order, window)
    return coeffs * jnp.asarray(scale, coeffs.dtype)[:, None]


def sh_irradiance(
    coeffs: Float[Array, "K C"], normals: Float[Array, "... 3"], window: str | None = None
) -> Float[Array, "... C"]:
    """``E(n) = sum_lm A_l w_l L_lm Y_lm(n)`` from radiance SH ``coeffs`` (Ramamoorthi-Hanrahan)."""
    e = irradiance_sh_coeffs(coeffs, window)
    order = sh_order_of(coeffs.shape[0])
    if order > _sh.UNROLLED_MAX_ORDER:
        return sh_reconstruct(e, normals)
    sel = _irradiance_bands(order)
    basis = sh_eval(order, normals).astype(coeffs.dtype)[..., sel]
    return jnp.einsum("...k,kc->...c", basis, e[sel])


def irradiance_quadratic_form(coeffs: Float[Array, "9 C"]) -> Float[Array, "C 4 4"]:
    """The symmetric 4x4 matrices ``M`` (one per channel) of R&H eq. 12: ``E(n) = n~^T M n~``.

    ``n~ = (x, y, z, 1)``; ``coeffs`` are the 9 radiance SH coefficients (order 2).
    """
    if coeffs.shape[0] != 9:
        raise ValueError(f"the quadratic form needs 9 (order-2) coefficients, got {coeffs.shape[0]}")
    c1, c2, c3, c4, c5 = RH_CONSTANTS
    L = [coeffs[i] for i in range(9)]  # (C,) each; index l*l + l + m
    l00, l1m1, l10, l11, l2m2, l2m1, l20, l21, l22 = L
    rows = [
        [c1 * l22, c1 * l2m2, c1 * l21, c2 * l11],
        [c1 * l2m2, -c1 * l22, c1 * l2m1, c2 * l1m1],
        [c1 * l21, c1 * l2m1, c3 * l20, c2 * l10],
        [c2 * l11, c2 * l1m1, c2 * l10, c4 * l00 - c5 * l20],
    ]
    m = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)  # (C, 4, 4)
    return m


def eval_quadratic_form(m: Float[Array, "C 4 4"], normals: Float[Array, "... 3"]) -> Float[Array, "... C"]:
    """``n~^T M_c n~`` for each channel ``c`` at unit normals."""
    n = jnp.concatenate([normals, jnp.ones_like(normals[..., :1])], axis=-1).astype(m.dtype)
    return jnp.einsum("...i,cij,...j->...c", n, m, n)


@functools.lru_cache(maxsize=64)
def _irradiance_bands(order: int) -> np.ndarray:
    """Flat indices of the bands with A_l != 0 (l = 0, 1 and even l) up to ``order``."""
    band = _sh.band_of_index(order)
    return np.nonzero((band <= 1) | (band % 2 == 0))[0]


# --------------------------------------------------------------------------------------
# Exact (brute force) convolution


def irradiance_exact(
    env,
    normals: Float[Array, "... 3"],
    max_elements: int = 1 << 24,
    texel_block: int = 2048,
) -> Float[Array, "... C"]:
    """``E(n) = sum_t L_t Omega_t max(0, n . w_t)`` over every texel (the reference).

    Normals go in blocks through ``lax.map`` so at most ~``max_elements`` cosines exist
    at a time; within a block the texel sum is split into ``texel_block`` pieces added by
    a pairwise tree (float32 error ~ log2(T) eps). Works for CubeMap and LatLong maps.
    """
    dirs_np, omega_np, values = env_texels(env)
    dtype = values.dtype
    normals = jnp.asarray(normals)
    batch = normals.shape[:-1]
    flat = normals.reshape(-1, 3).astype(dtype)
    t = values.shape[0]
    tb = min(texel_block, t)
    nbt, tp = _quad.block_rows(t, tb)
    power = values * jnp.asarray(omega_np, dtype)[:, None]
    dirs = jnp.asarray(dirs_np, dtype)
    if tp != t:
        power = jnp.concatenate([power, jnp.zeros((tp - t, power.shape[1]), dtype)])
        dirs = jnp.concatenate([dirs, jnp.zeros((tp - t, 3), dtype)])
    power_b = power.reshape(nbt, tb, -1)
    # The barrier keeps XLA from constant-folding the cosine matrix when the normals are
    # compile-time constants too (irradiance_map): that takes seconds and gigabytes.
    dirs_b, flat = jax.lax.optimization_barrier((dirs.reshape(nbt, tb, 3), flat))
    n_block = int(max(1, min(flat.shape[0], max_elements // tp)))

    def one_block(nb):
        cos = jnp.einsum("nd,btd->bnt", nb, dirs_b, precision=jax.lax.Precision.HIGHEST)
        part = jnp.einsum("bnt,btc->bnc", jnp.maximum(cos, 0.0), power_b, precision=jax.lax.Precision.HIGHEST)
        return tree_sum(part)

    out = _map_blocks(one_block, flat, n_block)
    return out.reshape(batch + (values.shape[-1],))


# --------------------------------------------------------------------------------------
# auto: exact bright texels + low-order SH of the rest


class IrradianceModel(eqx.Module):
    """A fitted irradiance model: exact directional lights plus a smooth remainder.

    ``E(n) = sum_j i_j max(0, d_j . n) + sum_lm E_lm Y_lm(n)``. The lights are the
    brightest texels (exact) or blocks of texels (:func:`block_lights`, whose texel indices
    ``light_texels`` (K, B) are part of the structure) and, for the ``grid`` family, one light per cell of a coarse
    cube grid carrying the rest of the map (first-moment exact, see
    :func:`grid_lights`); ``sh`` holds irradiance coefficients ``E_lm`` (already
    multiplied by ``A_l`` and the window; bands with ``A_l = 0`` are zero); ``order = -1``
    means no SH term. ``report`` (static) records the choice; see :meth:`describe`.
    """

    lights: Lights
    sh: Float[Array, "K C"]
    order: int = eqx.field(static=True)
    num_texel_lights: int = eqx.field(static=True, default=0)
    grid: int = eqx.field(static=True, default=0)
    report: tuple = eqx.field(static=True, default=())
    clusters: LightClusters | None = None
    light_texels: Int[Array, "K B"] | None = None

    def __call__(self, normals: Float[Array, "... 3"]) -> Float[Array, "... C"]:
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((self, normals))):
            return eval_irradiance_model(self, normals)  # inside a trace: fixed normals stay fixed
        # Eagerly, one compiled program (order 24's basis alone is ~2000 small operations,
        # each compiled on first use); the report is left out of its key.
        return _eval_compiled(dataclasses.replace(self, report=()), normals)

    @property
    def num_lights(self) -> int:
        return self.lights.num_lights

    def describe(self) -> dict:
        """A JSON-able dict: the structure (texel lights, grid, SH order) and the choice report."""
        out = {
            "method": "auto",
            "family": "split" if self.clusters is not None else ("grid" if self.grid else "sh"),
            "num_texel_lights": self.num_texel_lights,
            "light_block": 1 if self.light_texels is None else int(round(math.sqrt(self.light_texels.shape[1]))),
            "grid_face_size": self.grid,
            "num_lights_total": self.num_lights,
            "order": self.order,
        }
        if self.clusters is not None:
            out["lights"] = {
                "num_lights": self.num_lights,
                "directions": np.asarray(self.lights.directions).tolist(),
                "power": np.asarray(self.lights.intensities).tolist(),
                "angular_radius_deg": np.degrees(np.asarray(self.lights.angular_radius)).tolist(),
            }
            out.update({f"split_{k}": v for k, v in self.clusters.report})
        for k, v in self.report:
            out[k] = [dict(r) for r in v] if k == "candidates" else v
        return out


def eval_irradiance_model(model: IrradianceModel, normals: Float[Array, "... 3"]) -> Float[Array, "... C"]:
    """Evaluate an :class:`IrradianceModel` at unit normals (jit/grad-able)."""
    normals = jnp.asarray(normals)
    out = None
    if model.order > _sh.UNROLLED_MAX_ORDER and not _fixed_normals(normals, model.order):
        out = sh_reconstruct(model.sh, normals)
    elif model.order > _sh.UNROLLED_MAX_ORDER:
        out = jnp.einsum("...k,kc->...c", _fixed_basis(normals, model.order).astype(model.sh.dtype),
                         model.sh[_irradiance_bands(model.order)])
    elif model.order >= 0:
        sel = _irradiance_bands(model.order)
        basis = sh_eval(model.order, normals).astype(model.sh.dtype)[..., sel]
        out = jnp.einsum("...k,kc->...c", basis, model.sh[sel])
    if model.num_lights > 0:
        # Clustered lights are discs (the cap formula); texel and grid lights are directional.
        e_l = shade_lights(model.lights, normals, directional=model.clusters is None)
        out = e_l if out is None else out + e_l
    if out is None:
        out = jnp.zeros(normals.shape[:-1] + (model.sh.shape[-1],), model.sh.dtype)
    return out


_eval_compiled = jax.jit(eval_irradiance_model)

_FIXED_BASIS_MAX = 1 << 22
"""Floats of the largest basis at fixed normals that :func:`eval_irradiance_model` builds
in numpy (16 MB); above it, the band recurrence runs in the program."""


def _fixed_normals(normals, order: int) -> bool:
    """Normals known when the program is built (not traced: a constant of the program), few
    enough for their basis to be a constant of it."""
    return (not isinstance(normals, jax.core.Tracer)
            and int(np.prod(np.shape(normals)[:-1])) * len(_irradiance_bands(order)) <= _FIXED_BASIS_MAX)


def _fixed_basis(normals, order: int) -> np.ndarray:
    """The irradiance bands' basis at fixed normals, in float64 numpy (what XLA's constant
    folding would compute, in a fraction of its compile time), then float32: (..., bands)."""
    d = np.asarray(normals, np.float64)
    nrm = np.linalg.norm(d, axis=-1, keepdims=True)
    d = np.where(nrm > 0, d / np.where(nrm > 0, nrm, 1.0), np.array([0.0, 0.0, 1.0]))
    return np.asarray(_sh.sh_eval64(order, d)[..., _irradiance_bands(order)], np.float32)


@functools.lru_cache(maxsize=32)
def _cell_index_np(kind: str, shape: tuple, cells: int) -> np.ndarray:
    """Index of the cube-grid cell (face size ``cells``) containing each texel centre."""
    dirs, _ = _quad.texel_geometry(kind, shape)
    face, sc, tc, ma = _cube.face_select(dirs[:, 0], dirs[:, 1], dirs[:, 2], np)
    j = np.clip(np.floor((sc / ma + 1.0) * 0.5 * cells), 0, cells - 1).astype(np.int64)
    i = np.clip(np.floor((tc / ma + 1.0) * 0.5 * cells), 0, cells - 1).astype(np.int64)
    return ((face * cells + i) * cells + j).astype(np.int32)


def _grid_from_moments(moments, xp):
    """Directions and intensities of grid lights from cell moments ``V = sum P_t w_t`` (k, 3, C)."""
    c = moments.shape[-1]
    lw = np.asarray(_LUM if c == 3 else np.full(c, 1.0 / c))
    lum_v = moments @ (xp.asarray(lw, moments.dtype) if xp is jnp else lw)
    if xp is jnp:
        d = safe_normalize(lum_v)
    else:
        nrm = np.linalg.norm(lum_v, axis=-1, keepdims=True)
        d = np.where(nrm > 1e-300, lum_v / np.maximum(nrm, 1e-300), np.array([0.0, 0.0, 1.0]))
    inten = xp.einsum("kd,kdc->kc", d, moments)
    return d, inten


_LUM = (0.2126, 0.7152, 0.0722)


def grid_lights(env, cells: int, exclude=None) -> Lights:
    """One directional light per cell of a cube grid (face ``cells``) holding the map's texels.

    Cell ``k`` has moment ``V_k = sum_t L_t Omega_t w_t`` (3 x C); its light points along
    the luminance moment ``d_k = normalize(lum(V_k))`` with intensity ``i_k = d_k . V_k``.
    For every normal that sees the whole cell, ``i_k max(0, n . d_k) = sum_t L_t Omega_t
    (n . w_t)`` up to the colour spread of the cell, i.e. the light is exact except in a
    band of the cell's width around its horizon. ``exclude``: texel indices left out
    (those already represented as texel lights). Differentiable in the map.
    """
    dirs_np, omega_np, values = env_texels(env)
    kind, shape, _ = _quad.map_layout(env)
    idx = jnp.asarray(_cell_index_np(kind, shape, int(cells)))
    power = values * jnp.asarray(omega_np, values.dtype)[:, None]
    if exclude is not None:
        power = power.at[exclude].set(0.0)
    moments = jax.ops.segment_sum(
        power[:, None, :] * jnp.asarray(dirs_np, values.dtype)[:, :, None], idx, num_segments=6 * cells * cells
    )
    d, inten = _grid_from_moments(moments, jnp)
    return Lights(d, inten)


@functools.lru_cache(maxsize=32)
def texel_blocks(kind: str, shape: tuple, block: int) -> np.ndarray:
    """(num_blocks, block^2) flat texel indices of the map's ``block`` x ``block`` blocks.

    Lat-long blocks tile the (H, W) grid; cube blocks tile each face. Raises ValueError
    when ``block`` does not divide the grid.
    """
    b = int(block)
    if kind == "cube":
        (size,) = shape
        if size % b:
            raise ValueError(f"blocks of {b} texels do not tile a face of {size}")
        f, i, j = np.meshgrid(np.arange(6), np.arange(size), np.arange(size), indexing="ij")
        flat, key = (f * size + i) * size + j, (f * (size // b) + i // b) * (size // b) + j // b
    else:
        h, w = shape
        if h % b or w % b:
            raise ValueError(f"blocks of {b} texels do not tile a {h} x {w} map")
        i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        flat, key = i * w + j, (i // b) * (w // b) + j // b
    order = np.argsort(key.reshape(-1), kind="stable")
    return flat.reshape(-1)[order].reshape(-1, b * b).astype(np.int32)


def block_lights(env, texels: Int[Array, "K B"]) -> Lights:
    """One directional light per group of texels, exact wherever the whole group is lit.

    Group ``k`` has moment ``V_k = sum_t L_t Omega_t w_t`` (3 x C); its light points along
    ``d_k = normalize(lum(V_k))`` with intensity ``i_k = d_k . V_k``, so ``i_k max(0, n .
    d_k) = sum_t L_t Omega_t (n . w_t)`` for every normal above all its texels' horizon (up
    to the group's colour spread): the error sits in a band of the group's width around
    its horizon. A group of one texel is that texel's exact light. Differentiable in the map.
    """
    dirs_np, omega_np, values = env_texels(env)
    idx = jnp.asarray(texels)
    power = values[idx] * jnp.asarray(omega_np, values.dtype)[idx][..., None]  # (K, B, C)
    moments = jnp.einsum("kbd,kbc->kdc", jnp.asarray(dirs_np, values.dtype)[idx], power,
                         precision=jax.lax.Precision.HIGHEST)
    d, inten = _grid_from_moments(moments, jnp)
    return Lights(d, inten)


def _irradiance_sh_of(kind: str, shape: tuple, values: Float[Array, "T C"], order: int, window) -> Float[Array, "K C"]:
    """Irradiance SH ``A_l w_l L_lm`` (all ``(order+1)^2``, zero where ``A_l = 0``) of texel values.

    Lat-long maps up to ``order <= W / 2`` are projected separably (``sh.project_latlong``),
    others by the blocked texel sum over a (T, bands) constant.
    """
    sel = _irradiance_bands(order)
    if kind == "latlong" and order <= shape[1] // 2:
        bands = tuple(int(b) for b in np.unique(_sh.band_of_index(order)[sel]))
        coeff_sel = _sh.project_latlong(values.reshape(shape + (values.shape[-1],)), order, bands)
    else:
        w = jnp.asarray(_projection_weights_sel(kind, shape, order), values.dtype)
        coeff_sel = _quad.blocked_weighted_sum(w, values)
    scale = _a_per_coeff(order)[sel]
    if window:
        scale = scale * sh_window(order, window)[sel]
    full = jnp.zeros((_sh.num_coeffs(order), values.shape[-1]), values.dtype)
    return full.at[jnp.asarray(sel)].set(coeff_sel * jnp.asarray(scale, values.dtype)[:, None])


def fit_irradiance_model(
    env, num_lights: int, order: int, window: str | None = None, grid: int = 0, report=(), clusters=None,
    light_texels: Int[Array, "K B"] | None = None,
) -> IrradianceModel:
    """The auto model with a given structure (jit/grad-able; static structure).

    ``clusters`` (a :class:`~envmap_jax.lighting.split.LightClusters`, e.g. from a model
    chosen by :func:`irradiance_auto`): the map's clustered disc lights (exact cap
    irradiance) plus SH of ``order`` of the residual (:mod:`.split`); ``num_lights`` and
    ``grid`` are then ignored. ``light_texels`` (K, B) texel indices (e.g. a chosen model's
    ``light_texels``): each row becomes one :func:`block_lights` light, the rest of the map
    goes to SH of ``order``; ``num_lights`` and ``grid`` are then ignored. Otherwise the
    ``num_lights`` brightest texels (by radiance, ``lax.top_k``) become exact lights; the
    rest of the map goes to SH of ``order`` (``grid = 0``) or to :func:`grid_lights` on a
    cube grid of face ``grid`` (then ``order`` is -1).
    """
    if clusters is not None:
        return _fit_split_model(env, clusters, int(order), window, report)
    dirs_np, omega_np, values = env_texels(env)
    kind, shape, _ = _quad.map_layout(env)
    if light_texels is not None:
        idx = jnp.asarray(light_texels, jnp.int32)
        idx = idx[:, None] if idx.ndim == 1 else idx
        lights = block_lights(env, idx)
        residual = values.at[idx.reshape(-1)].set(0.0)
        coeffs = _irradiance_sh_of(kind, shape, residual, int(order), window)
        return IrradianceModel(lights, coeffs, int(order), int(idx.shape[0]), 0, tuple(report), light_texels=idx)
    order = -1 if grid else int(order)
    chans = values.shape[-1]
    if num_lights > 0:
        lights, idx = brightest_texel_lights(env, int(num_lights))
        residual = values.at[idx].set(0.0)
    else:
        lights, idx = Lights(jnp.zeros((0, 3), values.dtype), jnp.zeros((0, chans), values.dtype)), None
        residual = values
    if grid:
        g = grid_lights(env, int(grid), exclude=idx)
        all_lights = Lights(
            jnp.concatenate([lights.directions, g.directions]), jnp.concatenate([lights.intensities, g.intensities])
        )
        return IrradianceModel(all_lights, jnp.zeros((0, chans), values.dtype), -1, int(num_lights), int(grid), tuple(report))
    full = _irradiance_sh_of(kind, shape, residual, order, window)
    return IrradianceModel(lights, full, order, int(num_lights), 0, tuple(report))


def _fit_split_model(env, clusters, order: int, window, report) -> IrradianceModel:
    """Disc lights of ``clusters`` + order-``order`` SH of the residual. The residual's
    coefficients are the map's minus the lights' texel excess (a sum over the few light
    texels), so fitting costs one order-``order`` projection of the map."""
    split = split_lights(env, clusters)
    kind, shape, values = _quad.map_layout(env)
    sel = _irradiance_bands(order)
    w_np = _projection_weights_sel(kind, shape, order)
    w = jnp.asarray(w_np, values.dtype)
    coeff = _quad.blocked_weighted_sum(w, values)
    if clusters.num_lights:
        _, _, res_vals = _quad.map_layout(split.residual)
        idx = clusters.texels
        excess = values[idx] - res_vals[idx]
        coeff = coeff - jnp.einsum("tk,tc->kc", w[idx], excess, precision=jax.lax.Precision.HIGHEST)
    scale = _a_per_coeff(order)[sel]
    if window:
        scale = scale * sh_window(order, window)[sel]
    full = jnp.zeros((_sh.num_coeffs(order), values.shape[-1]), values.dtype)
    full = full.at[jnp.asarray(sel)].set(coeff * jnp.asarray(scale, values.dtype)[:, None])
    return IrradianceModel(split.lights, full, order, 0, 0, tuple(report), clusters)


@functools.lru_cache(maxsize=16)
def _projection_weights_sel(kind: str, shape: tuple, order: int) -> np.ndarray:
    """float32 ``Y_k(w_t) Omega_t`` for the irradiance bands only (cached)."""
    sel = _irradiance_bands(order)
    dirs, omega = _quad.texel_geometry(kind, shape)
    y = _sh.sh_eval64(order, dirs)[:, sel]
    return (y * omega[:, None]).astype(np.float32)


AUTO_ORDERS = (2, 4, 8, 12, 16, 24, 32)
AUTO_CUBE_MAX_ORDER = 8
"""Cube maps are projected by a (T, bands) constant, which grows like ``T L^2``; their
``sh`` candidates stop at this order. Lat-long maps are projected separably (any order
up to ``W / 2``)."""
AUTO_LIGHTS = (0, 4, 16, 64, 256, 1024)
AUTO_BLOCKS = (1, 2, 4)
"""Block sizes of the ``sh`` family's lights: the K brightest (by power) b x b blocks of
texels, one :func:`block_lights` light each."""
AUTO_GRIDS = (4, 8, 16, 32)
AUTO_GRID_LIGHTS = (0, 16, 64, 256, 1024, 4096)
AUTO_CONTRASTS = ()
"""Default contrasts of the split family: none (opt-in). On the shared maps and the
procedural sky its estimates did not beat the texel/grid families' (the disc of a
texelised lamp differs from its texels by up to 3.7 % at the lamp's horizon), and the
search costs ~20 s per 1k map; pass e.g. ``contrasts=(2, 4, 8, 16, 32, 64, 128)``."""
_AUTO_REF_NORMALS = 6 * 32 * 32


def _auto_cost(t: int, num_lights: int, order: int, grid: int, n_eval: int, rows: int = 0, block: int = 1) -> float:
    """Cost of fitting (one pass over the map) plus ``n_eval`` evaluations, in multiply-adds.

    ``rows`` > 0: a lat-long map of that many rows projected separably, with weights
    fitted to measured times (scripts/bench_irradiance.py --protocol; fixed normals): the
    pass over the map costs as much as ~130 multiply-adds per texel (the row DFT is
    memory-bound), zeroing the light texels in a copy ~50 per texel, and each normal pays
    its ``(L+1)^2`` basis functions and ~2.4 per light. Otherwise the projection costs
    ``t x bands``; evaluating the bands used plus about 2 per directional light and 20
    per disc light.
    """
    nsel = len(_irradiance_bands(order)) if order >= 0 else 0
    if grid > 0:
        return float(3 * t + n_eval * 2 * (num_lights + 6 * grid * grid))
    if rows:
        fit = 130.0 * t + (50.0 * t + num_lights * block * block if num_lights else 0.0)
        per_light = 20.0 if grid < 0 else 2.4
        return float(fit + n_eval * ((order + 1) ** 2 + per_light * num_lights))
    if grid < 0:  # split family
        return float(t * nsel + n_eval * (nsel + 20 * num_lights))
    return float(t * nsel + n_eval * (nsel + 2 * num_lights))


def _horizon_probes(directions: np.ndarray, lights: int = 64, per_light: int = 8) -> np.ndarray:
    """Normals on the horizons of the first ``lights`` block lights (``per_light`` each).

    A block light's error is a band of the block's width around its horizon, narrower
    than the spacing of a few hundred Fibonacci probes, so the estimate looks there too.
    """
    d = directions[:lights]
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(d, u)
    phi = 2.0 * np.pi * (np.arange(per_light) + 0.5) / per_light
    return (u[:, None] * np.cos(phi)[None, :, None] + v[:, None] * np.sin(phi)[None, :, None]).reshape(-1, 3)


def _np_project(order: int, dirs: np.ndarray, power: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """float64 ``sum_t P_t Y(w_t)`` in chunks (numpy)."""
    out = np.zeros((_sh.num_coeffs(order), power.shape[1]))
    for s in range(0, dirs.shape[0], chunk):
        out += _sh.sh_eval64(order, dirs[s : s + chunk]).T @ power[s : s + chunk]
    return out


def irradiance_auto(
    env,
    target_mean: float = 0.005,
    target_max: float = 0.02,
    safety: float = 0.5,
    max_cost_ratio: float = 3.0,
    num_normals: int = _AUTO_REF_NORMALS,
    orders: tuple[int, ...] | None = None,
    light_counts: tuple[int, ...] = AUTO_LIGHTS,
    grids: tuple[int, ...] | None = None,
    grid_light_counts: tuple[int, ...] = AUTO_GRID_LIGHTS,
    num_probes: int = 2048,
    window: str | None = None,
    contrasts: tuple[float, ...] = AUTO_CONTRASTS,
    max_split_lights: int = 8,
    blocks: tuple[int, ...] = AUTO_BLOCKS,
) -> IrradianceModel:
    """Fit the ``auto`` model, choosing its structure for an error target, and report the choice.

    Error per normal and channel: ``|E - E_ref| / max(E_ref, 0.01 mean(E_ref))``; the
    targets bound its mean and max. Three families of candidates: ``split`` (the map's
    clustered disc lights of :mod:`.split` at threshold ``contrast`` x the residual's mean,
    at most ``max_split_lights``, with their exact cap irradiance, + order-L SH of the
    residual; estimated the same way),
    ``sh`` (the K brightest b x b blocks of texels, ranked by power, for b in ``blocks``,
    as :func:`block_lights` (exact texel lights for b = 1) + order-L SH of the rest, L in
    ``orders``: by default ``AUTO_ORDERS``, up to 32 on lat-long maps (the separable
    projection), up to ``AUTO_CUBE_MAX_ORDER`` on cube maps) and ``grid`` (the K brightest texels + :func:`grid_lights` of
    the rest on a cube grid of face s).
    Each candidate's error is *estimated* at ``num_probes`` Fibonacci normals (and 8 on the
    horizon of each of the 64 brightest blocks of every b > 1, where block lights err) against a
    reference (the exact sum when the map has <= 2^17 texels, else the 4096 most powerful
    texels exact and grid lights of face 64 for the rest, whose error is far below the
    targets): the SH family's from the map's exact
    projection at the highest order minus the lights' own, the grid family's from the
    cell moments.
    The cheapest candidate (cost model: one pass over the map plus ``num_normals``
    evaluations at normals fixed when the program is built, see ``_auto_cost``; at normals
    that are an argument of the program, orders above 8 cost more) whose estimate is within ``safety`` x the targets and
    whose cost is within ``max_cost_ratio`` x order-2 SH is taken; else the cheapest that
    meets the targets; else the most accurate. Needs a concrete map (call outside jit);
    the fitted model is differentiable in the map (:func:`fit_irradiance_model`).
    """
    dirs_np, omega_np, values = env_texels(env)
    if grids is None:  # a lat-long map's separable sh family is far cheaper at equal error
        grids = AUTO_GRIDS if _quad.map_layout(env)[0] == "cube" else ()
    if isinstance(values, jax.core.Tracer):
        raise ValueError(
            "irradiance_auto chooses its structure from the map's values, which are not known under "
            "jit/grad; pass num_lights= and order= (e.g. from irradiance_auto(env).describe())"
        )
    kind, shape, _ = _quad.map_layout(env)
    t = values.shape[0]
    vals64 = np.asarray(values, np.float64)
    power = vals64 * omega_np[:, None]
    lum = vals64 @ np.asarray(_LUM) if vals64.shape[1] == 3 else vals64.mean(axis=1)
    # The sh family's lights: the brightest b x b blocks (by power; b = 1: texels).
    lum_power = lum * omega_np
    block_texels = {}
    for b in blocks:
        try:
            tb = texel_blocks(kind, shape, b)
        except ValueError:
            continue
        kb = int(min(max(light_counts), tb.shape[0] // 4))
        block_texels[b] = tb[np.argsort(-lum_power[tb].sum(axis=1), kind="stable")[:kb]]
    probes = np.concatenate([fibonacci_sphere(num_probes)] + [
        _horizon_probes(_grid_from_moments(np.einsum("kbd,kbc->kdc", dirs_np[tb], power[tb]), np)[0])
        for b, tb in block_texels.items() if b > 1])

    def grid_moments(cells, pw):
        idx = _cell_index_np(kind, shape, cells)
        nc = 6 * cells * cells
        m = np.empty((nc, 3, pw.shape[1]))
        for a in range(3):
            for c in range(pw.shape[1]):
                m[:, a, c] = np.bincount(idx, weights=pw[:, c] * dirs_np[:, a], minlength=nc)
        return m

    def eval_grid(moments):
        d, inten = _grid_from_moments(moments, np)
        return sum(np.maximum(probes @ d[s : s + 2048].T, 0.0) @ inten[s : s + 2048] for s in range(0, len(d), 2048))

    if t <= (1 << 17):
        e_ref = np.zeros((probes.shape[0], power.shape[1]))
        for s in range(0, t, 2048):  # chunks whose cosines stay in cache
            e_ref += np.maximum(probes @ dirs_np[s : s + 2048].T, 0.0) @ power[s : s + 2048]
        ref_kind = "exact"
    else:  # the 4096 most powerful texels exact, grid lights of face 64 for the dim rest
        exact = np.argsort(-lum_power, kind="stable")[:4096]
        rest = power.copy()
        rest[exact] = 0.0
        e_ref = eval_grid(grid_moments(64, rest)) + np.maximum(probes @ dirs_np[exact].T, 0.0) @ power[exact]
        ref_kind = "grid64+4096 texels"
    floor = 0.01 * np.maximum(e_ref.mean(axis=0, keepdims=True), 1e-30)
    denom = np.maximum(e_ref, floor)

    kmax = int(min(max(tuple(light_counts) + tuple(grid_light_counts)), t // 4))
    top = np.argsort(-lum, kind="stable")[:kmax]
    l_dirs, l_pow = dirs_np[top], power[top]
    l_cos = np.maximum(probes @ l_dirs.T, 0.0)

    def light_part(k):
        return l_cos[:, :k] @ l_pow[:k]

    rows = []
    separable = kind == "latlong"
    if orders is None:  # the default search: what the rows resolve, cube maps to AUTO_CUBE_MAX_ORDER
        orders = tuple(o for o in AUTO_ORDERS if (o <= shape[1] // 2 if separable else o <= AUTO_CUBE_MAX_ORDER))
    if separable and max(orders) > shape[1] // 2:
        raise ValueError(f"SH order {max(orders)} needs a lat-long map at least {2 * max(orders)} texels wide; "
                         f"this one is {shape[1]}")
    orders = tuple(sorted(int(o) for o in orders))
    lmax = max(orders)
    if separable:
        c_full = _sh.project_latlong64(vals64.reshape(shape + (vals64.shape[1],)), lmax)
    else:
        c_full = _np_project(lmax, dirs_np, power)
    y_probes = _sh.sh_eval64(lmax, probes)
    # Only the bands with A_l != 0, column-major so that each order's columns are contiguous.
    sel_max = _irradiance_bands(lmax)
    y_sel = np.asfortranarray(y_probes[:, sel_max])
    for b, top_b in block_texels.items():
        kb = top_b.shape[0]
        p_b = power[top_b]  # (kb, B, C)
        d_b, i_b = _grid_from_moments(np.einsum("kbd,kbc->kdc", dirs_np[top_b], p_b), np)
        cos_b = np.maximum(probes @ d_b.T, 0.0)
        # Each block's own projection, accumulated over the blocks in rank order.
        y_b = np.einsum("kbn,kbc->knc", _sh.sh_eval64(lmax, dirs_np[top_b]), p_b)
        cum_y = np.concatenate([np.zeros((1,) + y_b.shape[1:]), np.cumsum(y_b, axis=0)])
        for k in light_counts:
            if k > kb or (b > 1 and k == 0):
                continue
            e_lights = cos_b[:, :k] @ i_b[:k]
            c_res = c_full - cum_y[k]
            if window:  # the window's shape depends on the order
                per_order = [y_probes[:, : _sh.num_coeffs(o)] @ ((_a_per_coeff(o) * sh_window(o, window))[:, None]
                                                                   * c_res[: _sh.num_coeffs(o)]) for o in orders]
            else:  # without one, order L's sum extends order L' < L's by the bands between
                weighted = (_a_per_coeff(lmax)[:, None] * c_res)[sel_max]
                per_order, acc, done = [], 0.0, 0
                for o in orders:
                    n_o = len(_irradiance_bands(o))
                    acc = acc + y_sel[:, done:n_o] @ weighted[done:n_o]
                    per_order.append(acc)
                    done = n_o
            for order, e_sh in zip(orders, per_order):
                rows.append(("sh", k, order, 0, e_lights + e_sh, None, b))
    for cells in grids:
        m_full = grid_moments(cells, power)
        idx_l = _cell_index_np(kind, shape, cells)[top]
        for k in grid_light_counts:
            if k > kmax:
                continue
            m = m_full.copy()
            np.add.at(m, idx_l[:k], -(l_pow[:k, None, :] * l_dirs[:k, :, None]))
            e = light_part(k) + eval_grid(m)
            rows.append(("grid", k, -1, cells, e, None, 1))

    # Split family: clustered disc lights (lighting.split) + SH of the residual.
    split_clusters = {}
    y_texels = None
    for contrast in contrasts:
        cl = find_light_clusters(env, contrast, max_split_lights)
        if cl.num_lights == 0 or any(c.threshold == cl.threshold for c in split_clusters.values()):
            continue
        split_clusters[contrast] = cl
        sp = split_lights(env, cl)
        e_l = np.asarray(shade_lights(Lights(*(jnp.asarray(np.asarray(x, np.float64)) for x in (
            sp.lights.directions, sp.lights.intensities, sp.lights.angular_radius))), jnp.asarray(probes)), np.float64)
        idx = np.asarray(cl.texels)
        excess = vals64[idx] * np.maximum(0.0, 1.0 - cl.threshold / np.maximum(lum[idx], 1e-300))[:, None]
        y_texels = _sh.sh_eval64(lmax, dirs_np[idx])
        for order in orders:
            nk = _sh.num_coeffs(order)
            a = _a_per_coeff(order) * (sh_window(order, window) if window else 1.0)
            c_res = c_full[:nk] - y_texels[:, :nk].T @ (excess * omega_np[idx, None])
            e = e_l + y_probes[:, :nk] @ (a[:, None] * c_res)
            rows.append(("split", cl.num_lights, order, -1, e, contrast, 1))

    sep_rows = shape[0] if separable else 0
    base_cost = _auto_cost(t, 0, 2, 0, num_normals, sep_rows)
    table = []
    for fam, k, order, cells, e, contrast, b in rows:
        rel = np.abs(e - e_ref) / denom
        table.append(
            {
                "family": fam,
                "contrast": contrast,
                "num_texel_lights": int(k) if fam != "split" else 0,
                "light_block": int(b),
                "num_split_lights": int(k) if fam == "split" else 0,
                "order": int(order),
                "grid_face_size": int(cells),
                "est_mean": float(rel.mean()),
                "est_max": float(rel.max()),
                "cost_ratio": _auto_cost(t, k, order, cells, num_normals, sep_rows if fam != "grid" else 0, b)
                / base_cost,
            }
        )
    ok = [r for r in table if r["est_mean"] <= safety * target_mean and r["est_max"] <= safety * target_max]
    cheap_ok = [r for r in ok if r["cost_ratio"] <= max_cost_ratio]
    if cheap_ok:
        best, status = min(cheap_ok, key=lambda r: r["cost_ratio"]), "target met within cost budget"
    elif ok:
        best, status = min(ok, key=lambda r: r["cost_ratio"]), "target met above cost budget"
    else:
        best, status = min(table, key=lambda r: (r["est_max"], r["cost_ratio"])), "target not met; most accurate candidate"
    report = (
        ("target_mean", target_mean),
        ("target_max", target_max),
        ("safety", safety),
        ("status", status),
        ("est_mean", best["est_mean"]),
        ("est_max", best["est_max"]),
        ("cost_ratio_vs_sh2", best["cost_ratio"]),
        ("cost_model_normals", int(num_normals)),
        ("estimate_reference", ref_kind),
        ("light_power_fraction", float(
            (power[block_texels[best["light_block"]][: best["num_texel_lights"]]].sum() if best["family"] == "sh"
             else l_pow[: best["num_texel_lights"]].sum()) / max(power.sum(), 1e-300))),
        ("window", window),
        ("error_definition", "|E - E_ref| / max(E_ref, 0.01 mean E_ref), per normal and channel"),
        ("candidates", tuple(tuple(sorted(r.items())) for r in table)),
    )
    if best["family"] == "split":
        return fit_irradiance_model(env, 0, best["order"], window, 0, report, split_clusters[best["contrast"]])
    if best["family"] == "sh":
        chosen = block_texels[best["light_block"]][: best["num_texel_lights"]]
        model = _fit_compiled(env, 0, best["order"], window, 0, chosen)
    else:
        model = _fit_compiled(env, best["num_texel_lights"], max(best["order"], 0), window, best["grid_face_size"], None)
    return dataclasses.replace(model, report=report)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _fit_compiled(env, num_lights, order, window, grid, light_texels):
    """:func:`fit_irradiance_model` as one program (eagerly its ~80 small operations would
    each compile on a map's first fit)."""
    return fit_irradiance_model(env, num_lights, order, window, grid, light_texels=light_texels)


# --------------------------------------------------------------------------------------
# One interface


def irradiance(
    env,
    normals: Float[Array, "... 3"],
    method: str = "auto",
    order: int | None = None,
    window: str | None = None,
    num_lights: int | None = None,
    **auto_options,
) -> Float[Array, "... C"]:
    """Irradiance ``E(n) = int L(w) max(0, n . w) dw`` (not divided by pi) at unit ``normals``.

    ``method``: ``"exact"`` (brute force over texels, the reference), ``"sh"``
    (Ramamoorthi-Hanrahan at ``order``, default 2, optional ``window``) or ``"auto"``
    (exact bright texels + low-order SH or grid lights, structure chosen by
    :func:`irradiance_auto` unless ``num_lights`` and ``order`` (or ``grid=``) are given;
    giving them makes it jit/grad-able).
    ``env``: a ``CubeMap`` or ``LatLong``. Returns (..., C).
    """
    if method == "exact":
        return irradiance_exact(env, normals)
    if method == "sh":
        order = 2 if order is None else int(order)
        return sh_irradiance(sh_project(env, order), normals, window)
    if method == "auto":
        grid = int(auto_options.pop("grid", 0) or 0)
        if num_lights is not None and (order is not None or grid):
            model = fit_irradiance_model(env, int(num_lights), int(order or 0), window, grid)
        else:
            kw = dict(auto_options)
            kw.setdefault("num_normals", int(np.prod(jnp.shape(normals)[:-1])))
            if order is not None:
                kw["orders"], kw["grids"] = (int(order),), ()
            if num_lights is not None:
                kw["light_counts"] = kw["grid_light_counts"] = (int(num_lights),)
            model = irradiance_auto(env, window=window, **kw)
        return model(normals)
    raise ValueError(f"unknown irradiance method {method!r}; use 'auto', 'sh' or 'exact'")


def irradiance_map(env, size: int = 32, method: str = "auto", **kwargs) -> CubeMap:
    """A ``CubeMap`` of face ``size`` whose texel ``t`` holds ``E(w_t)`` (see :func:`irradiance`)."""
    _, _, values = env_texels(env)
    normals = _cube.texel_directions(int(size), values.dtype)
    e = irradiance(env, normals, method=method, **kwargs)
    return CubeMap(e)
