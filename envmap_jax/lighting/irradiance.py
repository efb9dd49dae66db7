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
- ``"auto"``: the compact bright texels (sun, lamps, softboxes) are kept as exact
  directional lights ``sum_j i_j max(0, d_j . n)`` with ``i_j = L_j Omega_j`` (the seed's
  ``B = c sum max(0, d . n) i``, c = 1), and the rest of the map goes through SH of
  low order. The light count and order are chosen for a stated error target from a
  cheap estimate (see :func:`irradiance_auto`) and reported
  (``IrradianceModel.describe()``).

All three are linear in the map, hence differentiable with respect to it.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..maps import cubemap as _cube
from ..maps.cubemap import CubeMap
from ..maps.latlong import LatLong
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
    brightest texels (exact) and, for the ``grid`` family, one light per cell of a coarse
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

    def __call__(self, normals: Float[Array, "... 3"]) -> Float[Array, "... C"]:
        return eval_irradiance_model(self, normals)

    @property
    def num_lights(self) -> int:
        return self.lights.num_lights

    def describe(self) -> dict:
        """A JSON-able dict: the structure (texel lights, grid, SH order) and the choice report."""
        out = {
            "method": "auto",
            "family": "split" if self.clusters is not None else ("grid" if self.grid else "sh"),
            "num_texel_lights": self.num_texel_lights,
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
    if model.order >= 0:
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


def fit_irradiance_model(
    env, num_lights: int, order: int, window: str | None = None, grid: int = 0, report=(), clusters=None
) -> IrradianceModel:
    """The auto model with a given structure (jit/grad-able; static structure).

    ``clusters`` (a :class:`~envmap_jax.lighting.split.LightClusters`, e.g. from a model
    chosen by :func:`irradiance_auto`): the map's clustered disc lights (exact cap
    irradiance) plus SH of ``order`` of the residual (:mod:`.split`); ``num_lights`` and
    ``grid`` are then ignored. Otherwise the ``num_lights`` brightest texels become exact
    lights; the rest of the map goes to SH of ``order`` (``grid = 0``) or to
    :func:`grid_lights` on a cube grid of face ``grid`` (then ``order`` is -1).
    """
    if clusters is not None:
        return _fit_split_model(env, clusters, int(order), window, report)
    order = -1 if grid else int(order)
    dirs_np, omega_np, values = env_texels(env)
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
    kind, shape, _ = _quad.map_layout(env)
    sel = _irradiance_bands(order)
    w = jnp.asarray(_projection_weights_sel(kind, shape, order), values.dtype)
    coeff_sel = _quad.blocked_weighted_sum(w, residual)
    scale = _a_per_coeff(order)[sel]
    if window:
        scale = scale * sh_window(order, window)[sel]
    full = jnp.zeros((_sh.num_coeffs(order), chans), values.dtype)
    full = full.at[jnp.asarray(sel)].set(coeff_sel * jnp.asarray(scale, values.dtype)[:, None])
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


AUTO_ORDERS = (2, 4, 6, 8)
AUTO_LIGHTS = (0, 4, 16, 64, 256, 1024)
AUTO_GRIDS = (4, 8, 16, 32)
AUTO_GRID_LIGHTS = (0, 16, 64, 256, 1024, 4096)
AUTO_CONTRASTS = ()
"""Default contrasts of the split family: none (opt-in). On the shared maps and the
procedural sky its estimates did not beat the texel/grid families' (the disc of a
texelised lamp differs from its texels by up to 3.7 % at the lamp's horizon), and the
search costs ~20 s per 1k map; pass e.g. ``contrasts=(2, 4, 8, 16, 32, 64, 128)``."""
_AUTO_REF_NORMALS = 6 * 32 * 32


def _auto_cost(t: int, num_lights: int, order: int, grid: int, n_eval: int) -> float:
    """Multiply-adds per channel of fitting (one pass over the map) plus ``n_eval`` evaluations."""
    if grid < 0:  # split family: disc lights cost ~20 multiply-adds each (the cap formula)
        nsel = len(_irradiance_bands(order))
        return float(t * nsel + n_eval * (nsel + 20 * num_lights))
    if grid:
        return float(3 * t + n_eval * 2 * (num_lights + 6 * grid * grid))
    nsel = len(_irradiance_bands(order))
    return float(t * nsel + n_eval * (nsel + 2 * num_lights))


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
    orders: tuple[int, ...] = AUTO_ORDERS,
    light_counts: tuple[int, ...] = AUTO_LIGHTS,
    grids: tuple[int, ...] = AUTO_GRIDS,
    grid_light_counts: tuple[int, ...] = AUTO_GRID_LIGHTS,
    num_probes: int = 384,
    window: str | None = None,
    contrasts: tuple[float, ...] = AUTO_CONTRASTS,
    max_split_lights: int = 8,
) -> IrradianceModel:
    """Fit the ``auto`` model, choosing its structure for an error target, and report the choice.

    Error per normal and channel: ``|E - E_ref| / max(E_ref, 0.01 mean(E_ref))``; the
    targets bound its mean and max. Three families of candidates: ``split`` (the map's
    clustered disc lights of :mod:`.split` at threshold ``contrast`` x the residual's mean,
    at most ``max_split_lights``, with their exact cap irradiance, + order-L SH of the
    residual; estimated the same way),
    ``sh`` (the K brightest texels as exact lights + order-L SH of the rest) and ``grid``
    (the K brightest texels + :func:`grid_lights` of the rest on a cube grid of face s).
    Each candidate's error is *estimated* at ``num_probes`` Fibonacci normals against a
    reference (the exact sum when the map has <= 2^17 texels, else grid lights of face
    64, whose error is far below the targets): the SH family's from the map's exact
    order-8 projection minus the lights' own, the grid family's from the cell moments.
    The cheapest candidate (cost model: one pass over the map plus ``num_normals``
    evaluations, see ``_auto_cost``) whose estimate is within ``safety`` x the targets and
    whose cost is within ``max_cost_ratio`` x order-2 SH is taken; else the cheapest that
    meets the targets; else the most accurate. Needs a concrete map (call outside jit);
    the fitted model is differentiable in the map (:func:`fit_irradiance_model`).
    """
    dirs_np, omega_np, values = env_texels(env)
    if isinstance(values, jax.core.Tracer):
        raise ValueError(
            "irradiance_auto chooses its structure from the map's values, which are not known under "
            "jit/grad; pass num_lights= and order= (e.g. from irradiance_auto(env).describe())"
        )
    kind, shape, _ = _quad.map_layout(env)
    t = values.shape[0]
    vals64 = np.asarray(values, np.float64)
    power = vals64 * omega_np[:, None]
    probes = fibonacci_sphere(num_probes)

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
        return np.maximum(probes @ d.T, 0.0) @ inten

    if t <= (1 << 17):
        e_ref = np.zeros((num_probes, power.shape[1]))
        for s in range(0, t, 16384):
            e_ref += np.maximum(probes @ dirs_np[s : s + 16384].T, 0.0) @ power[s : s + 16384]
        ref_kind = "exact"
    else:
        e_ref = eval_grid(grid_moments(64, power))
        ref_kind = "grid64"
    floor = 0.01 * np.maximum(e_ref.mean(axis=0, keepdims=True), 1e-30)
    denom = np.maximum(e_ref, floor)

    lum = vals64 @ np.asarray(_LUM) if vals64.shape[1] == 3 else vals64.mean(axis=1)
    kmax = int(min(max(tuple(light_counts) + tuple(grid_light_counts)), t // 4))
    top = np.argsort(-lum, kind="stable")[:kmax]
    l_dirs, l_pow = dirs_np[top], power[top]
    l_cos = np.maximum(probes @ l_dirs.T, 0.0)

    def light_part(k):
        return l_cos[:, :k] @ l_pow[:k]

    rows = []
    lmax = max(orders)
    c_full = _np_project(lmax, dirs_np, power)
    y_lights = _sh.sh_eval64(lmax, l_dirs)
    y_probes = _sh.sh_eval64(lmax, probes)
    a_full = _a_per_coeff(lmax) * (sh_window(lmax, window) if window else 1.0)
    for order in orders:
        nk = _sh.num_coeffs(order)
        a = _a_per_coeff(order) * (sh_window(order, window) if window else 1.0)
        for k in light_counts:
            if k > kmax:
                continue
            c_res = c_full[:nk] - y_lights[:k, :nk].T @ l_pow[:k]
            e = light_part(k) + y_probes[:, :nk] @ (a[:, None] * c_res)
            rows.append(("sh", k, order, 0, e))
    del a_full
    for cells in grids:
        m_full = grid_moments(cells, power)
        idx_l = _cell_index_np(kind, shape, cells)[top]
        for k in grid_light_counts:
            if k > kmax:
                continue
            m = m_full.copy()
            np.add.at(m, idx_l[:k], -(l_pow[:k, None, :] * l_dirs[:k, :, None]))
            e = light_part(k) + eval_grid(m)
            rows.append(("grid", k, -1, cells, e))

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
            rows.append(("split", cl.num_lights, order, -1, e, contrast))
    rows = [r if len(r) == 6 else r + (None,) for r in rows]

    base_cost = _auto_cost(t, 0, 2, 0, num_normals)
    table = []
    for fam, k, order, cells, e, contrast in rows:
        rel = np.abs(e - e_ref) / denom
        table.append(
            {
                "family": fam,
                "contrast": contrast,
                "num_texel_lights": int(k) if fam != "split" else 0,
                "num_split_lights": int(k) if fam == "split" else 0,
                "order": int(order),
                "grid_face_size": int(cells),
                "est_mean": float(rel.mean()),
                "est_max": float(rel.max()),
                "cost_ratio": _auto_cost(t, k, order, cells, num_normals) / base_cost,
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
        ("light_power_fraction", float(l_pow[: best["num_texel_lights"]].sum() / max(power.sum(), 1e-300))),
        ("window", window),
        ("error_definition", "|E - E_ref| / max(E_ref, 0.01 mean E_ref), per normal and channel"),
        ("candidates", tuple(tuple(sorted(r.items())) for r in table)),
    )
    if best["family"] == "split":
        return fit_irradiance_model(env, 0, best["order"], window, 0, report, split_clusters[best["contrast"]])
    return fit_irradiance_model(
        env, best["num_texel_lights"], max(best["order"], 0), window, best["grid_face_size"], report
    )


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
