"""GGX lobes of a rough probe ball as samples: the forward model of a glossy ball.

A rough ball (GGX microfacets, isotropic ``alpha = r^2`` with ``r`` the perceptual
roughness of :mod:`envmap_jax.render.materials`; Mitsuba 3's ``roughconductor`` with
``distribution = "ggx"`` and the same ``alpha``) sends toward the camera, from a surface
point with unit normal ``n`` seen along the unit direction ``v`` (toward the camera),

    L_o(v) = int_H f(v, l) L(l) (n . l) dl,
    f(v, l) = F(v . h) D(h) G1(v) G1(l) / (4 (n . v) (n . l)),     h = (v + l) / |v + l|,

``D`` the GGX normal distribution, ``G1`` Smith's GGX masking and ``G = G1(v) G1(l)`` the
separable shadowing-masking term (Mitsuba's ``MicrofacetDistribution::G``; its
``roughconductor`` draws visible normals, which changes only its noise, not its
expectation). Drawing ``h`` from the distribution of visible normals
``D_v(h) = G1(v) max(0, v . h) D(h) / (n . v)`` (Heitz 2018,
:func:`envmap_jax.render.shading.sample_ggx_vndf`) and ``l = 2 (v . h) h - v``
(pdf ``D_v(h) / (4 v . h)``), each draw carries the weight

    f(v, l) (n . l) / pdf(l) = F(v . h) G1(l)

(``0`` when ``l`` falls below the horizon: ``G1 = 0`` there, no NaN). Each sub-pixel sample
``k`` of the mirror model thus becomes ``M`` lobe samples ``(l_km, w_km = tint F G1)`` and

    pixel = (1 / (K M)) sum_(k, m) w_km L(l_km),

still LINEAR in the map (:func:`~.samples.glossy_samples` packs them as
:class:`~.samples.ProbeSamples`).

Lobe points: the ``M``-point Hammersley set, Cranley-Patterson shifted for every
(pixel, sub-pixel sample) by the point of the R2 Kronecker sequence (Roberts 2018) indexed
by ``pixel * K + k``: within a pixel the ``K`` shifted copies interleave, and between
pixels the quadrature errors decorrelate (noise, which the fit averages over the many
pixels of a texel, rather than a pattern it would copy into the map). Deterministic.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..maps.sphere import frame, safe_normalize, safe_sqrt
from ..render.shading import hammersley, sample_ggx_vndf, smith_g1
from .model import Ball, ProbeView, orthographic_ab, perspective_hit, pinhole_camera, sphere_centre

class SampleFrames(NamedTuple):
    """Per-sample surface frames in the camera's frame: unit ``normal`` (..., 3), unit
    ``to_camera`` (..., 3) (``v``, from the surface toward the eye), ``hit`` (...)."""

    normal: Float[Array, "... 3"]
    to_camera: Float[Array, "... 3"]
    hit: Bool[Array, "..."]


def sample_frames(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]) -> SampleFrames:
    """Normal and view direction of the ball at raster positions ``(x, y)`` (camera frame).

    Orthographic: ``n = (a, b, sqrt(1 - a^2 - b^2))`` at the normalised image position
    ``(a, b)``, ``v = +Z``. Perspective: the exact ray-sphere hit
    (:func:`envmap_jax.render.geometry.intersect_sphere`) of the pixel ray ``u``, ``v = -u``.
    The mirror direction ``2 (n . v) n - v`` is :func:`~.model.sample_geometry`'s.
    """
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    if view.orthographic:
        a, b, rho2 = orthographic_ab(view, x, y)
        n = jnp.stack([a, b, safe_sqrt(1.0 - rho2)], axis=-1)
        v = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), n.shape)
        return SampleFrames(safe_normalize(n), v, rho2 <= 1.0)
    u, normal, hit = perspective_hit(pinhole_camera(view), sphere_centre(view), x, y, view.width, view.height)
    return SampleFrames(normal, -u, hit)


# --------------------------------------------------------------------------------------
# Lobe samples


_PLASTIC = 1.324717957244746  # real root of x^3 = x + 1: the R2 sequence's generator


def _r2_points(index: np.ndarray) -> np.ndarray:
    """Points ``frac(1/2 + i (1/g, 1/g^2))`` of the R2 sequence (float64, exact enough for
    indices up to ~1e12)."""
    step = np.array([1.0 / _PLASTIC, 1.0 / (_PLASTIC * _PLASTIC)])
    return np.mod(0.5 + np.asarray(index, np.float64)[..., None] * step, 1.0)


def lobe_points(pixel: np.ndarray, subpixel_samples: int, lobe_samples: int) -> np.ndarray:
    """(P, K, M, 2) points in [0, 1)^2: the ``M``-point Hammersley set shifted (mod 1) by the
    R2 point of index ``pixel * K + k`` (see module doc)."""
    base = hammersley(int(lobe_samples))  # (M, 2)
    k = int(subpixel_samples)
    index = np.asarray(pixel, np.int64)[:, None] * k + np.arange(k)[None, :]
    shift = _r2_points(index)  # (P, K, 2)
    return np.mod(base[None, None] + shift[:, :, None, :], 1.0)


class LobeSamples(NamedTuple):
    """Reflected directions ``dirs`` (..., M, 3) in the frame of the inputs, ``cos_vh``
    (..., M) between the view and the microfacet normal (the Fresnel angle) and ``cos_l``
    (..., M) between the reflected direction and the surface normal (negative: below the
    horizon)."""

    dirs: Float[Array, "... M 3"]
    cos_vh: Float[Array, "... M"]
    cos_l: Float[Array, "... M"]


def sample_lobe(normal: Float[Array, "... 3"], to_camera: Float[Array, "... 3"], alpha,
                points: Float[Array, "... M 2"]) -> LobeSamples:
    """GGX reflected directions for visible normals drawn at ``points``
    (:func:`envmap_jax.render.shading.sample_ggx_vndf`), ``l = 2 (v . h) h - v``.

    ``v`` is lifted to the horizon where rounding puts it a hair below (``n . v >= 0``).
    """
    t, b = frame(normal)
    v_local = jnp.stack([jnp.sum(to_camera * t, -1), jnp.sum(to_camera * b, -1),
                         jnp.maximum(jnp.sum(to_camera * normal, -1), 0.0)], axis=-1)
    v_local = safe_normalize(v_local)[..., None, :]  # (..., 1, 3)
    h = sample_ggx_vndf(v_local, alpha, jnp.asarray(points, v_local.dtype))
    cos_vh = jnp.sum(v_local * h, -1)
    l_local = 2.0 * cos_vh[..., None] * h - v_local
    dirs = (l_local[..., 0:1] * t[..., None, :] + l_local[..., 1:2] * b[..., None, :]
            + l_local[..., 2:3] * normal[..., None, :])
    return LobeSamples(safe_normalize(dirs), cos_vh, l_local[..., 2])


def lobe_weights(ball: Ball, cos_vh: Float[Array, "..."], cos_l: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """``tint F(v . h) G1(l)``: the estimator of ``f (n . l) / pdf`` for visible-normal
    sampling; 0 below the horizon."""
    return ball.reflectance(cos_vh) * smith_g1(cos_l, ball.alpha)[..., None]


@functools.partial(jax.jit, static_argnames=("kind",))
def lobe_directions(normal, to_camera, points, alpha, eta, k, tint, rotation, kind: str):
    """Directions (map frame) and weights of the lobe samples, one compiled kernel for
    every roughness (``alpha`` is traced; the Ball's roughness is static)."""
    lobe = sample_lobe(normal, to_camera, alpha, points)
    dirs = jnp.einsum("ij,...j->...i", rotation, lobe.dirs)
    smooth = Ball(eta, k, tint, kind)  # only its Fresnel is used
    return dirs, smooth.reflectance(lobe.cos_vh) * smith_g1(lobe.cos_l, alpha)[..., None]
