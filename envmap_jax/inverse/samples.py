"""The ball's pixels and their sub-pixel samples: the rows of the linear photo model.

With the ball's geometry and reflectance known, every photo pixel is LINEAR in the map:

    pixel_c = (1 / K) sum_k  F_c(cos_k) * L_c(r_k),        L_c(r) = lookup_cube(cube, r)_c

over ``K`` stratified sub-pixel samples ``k`` (near the rim one pixel covers a large solid
angle, so one sample per pixel is not enough), with ``r_k`` the mirror direction of the
ray through sample ``k`` (:func:`~.model.sample_geometry`), ``cos_k`` the cosine between
that ray and the ball's normal, ``F_c`` the ball's reflectance and ``L_c`` the seamless
bilinear cube lookup. A glossy ball replaces each sample by GGX lobe samples
(:mod:`.lobes`). :func:`render_samples` is the forward operator ``A``; its adjoint comes
from JAX (``jax.linear_transpose``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..errors import SphereNotFoundError
from ..maps.cubemap import CubeMap, lookup_cube
from ..render.camera import subpixel_offsets
from .lobes import lobe_directions, lobe_points, sample_frames
from .model import Ball, ProbeView, parse_ball, sample_geometry
from .resolution import check_roughness, default_lobe_samples, glossy_face_size

class ProbeSamples(eqx.Module):
    """The ball pixels of one or more photos and their sub-pixel samples.

    ``pixel``: (P,) flat index ``row * width + col`` into its photo; ``photo``: (P,)
    which photo; ``dirs``: (P, K, 3) map directions; ``reflectance``: (P, K, 3) ball
    reflectance ``tint * F(cos)`` of each sample. The model value of pixel ``p`` is
    ``mean_k reflectance[p, k] * L(dirs[p, k])`` (:func:`render_samples`).
    """

    pixel: Int[Array, "P"]
    photo: Int[Array, "P"]
    dirs: Float[Array, "P K 3"]
    reflectance: Float[Array, "P K 3"]

    @property
    def num_pixels(self) -> int:
        return int(self.pixel.shape[0])


def _subpixel_grid(spp: int) -> np.ndarray:
    """(spp*spp, 2) stratified offsets in [0, 1)^2, the render module's deterministic grid."""
    return np.asarray(subpixel_offsets(spp * spp), np.float64)


def ball_samples(
    view: ProbeView,
    ball: "Ball | str",
    spp: int = 2,
    margin: float = 0.0,
    photo_index: int = 0,
    lobe_samples: int | None = None,
    face_size: int | None = None,
) -> ProbeSamples:
    """Samples of every pixel lying entirely on the ball (``spp x spp`` per pixel).

    A pixel is kept only when all its samples hit the ball and its centre lies at least
    ``margin`` pixels inside the outline (real outlines are known to about a pixel and rim
    pixels mix ball and background, so they are not data). Raises
    :class:`SphereNotFoundError` if no pixel qualifies or the ball is cut by the frame.

    A glossy ball (``ball.roughness > 0``) replaces each sub-pixel sample's mirror
    direction by ``lobe_samples`` GGX lobe directions and weights
    (:func:`glossy_samples`; ``None``: the rule of
    :func:`envmap_jax.inverse.resolution.default_lobe_samples` for the cube face
    ``face_size``, by default the face :func:`envmap_jax.inverse.resolution.glossy_face_size`
    chooses for this ball and pixel count); a smooth ball ignores both.
    """
    ball = parse_ball(ball)
    c = view.circle
    if not (c.r > 0 and math.isfinite(c.r)):
        raise SphereNotFoundError(f"sphere radius must be positive; got {c.r}")
    x0 = max(int(math.floor(c.cx - c.r)) - 1, 0)
    x1 = min(int(math.ceil(c.cx + c.r)) + 1, view.width)
    y0 = max(int(math.floor(c.cy - c.r)) - 1, 0)
    y1 = min(int(math.ceil(c.cy + c.r)) + 1, view.height)
    if x1 <= x0 or y1 <= y0:
        raise SphereNotFoundError(f"sphere {tuple(c)} lies outside the {view.width}x{view.height} photo")
    jj, ii = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), indexing="xy")
    jj, ii = jj.ravel(), ii.ravel()
    # Cheap pre-selection in the image plane, then the exact test on the samples.
    inner = np.hypot(jj + 0.5 - c.cx, ii + 0.5 - c.cy) <= c.r - margin
    jj, ii = jj[inner], ii[inner]
    if jj.size == 0:
        raise SphereNotFoundError(f"sphere {tuple(c)} covers no whole pixel of the photo")
    offs = _subpixel_grid(spp)
    xs = jj[:, None] + offs[None, :, 0]
    ys = ii[:, None] + offs[None, :, 1]
    geo = sample_geometry(view, xs, ys)
    keep = np.all(np.asarray(geo.hit), axis=-1)
    if not keep.any():
        raise SphereNotFoundError(f"sphere {tuple(c)} covers no whole pixel of the photo")
    idx = np.nonzero(keep)[0]
    pixel = jnp.asarray(ii[idx] * view.width + jj[idx], jnp.int32)
    photo = jnp.full(idx.shape, photo_index, jnp.int32)
    if ball.roughness > 0.0:
        return glossy_samples(view, ball, xs[idx], ys[idx], pixel, photo, lobe_samples=lobe_samples, face_size=face_size)
    return ProbeSamples(
        pixel=pixel,
        photo=photo,
        dirs=jnp.asarray(np.asarray(geo.dirs)[idx]),
        reflectance=ball.reflectance(jnp.asarray(np.asarray(geo.cos)[idx])),
    )


def concat_samples(parts: list[ProbeSamples]) -> ProbeSamples:
    """Join the samples of several photos (same ``spp``) into one problem."""
    return ProbeSamples(*(jnp.concatenate([getattr(p, f) for p in parts]) for f in ("pixel", "photo", "dirs", "reflectance")))


def render_samples(cube: CubeMap, samples: ProbeSamples) -> Float[Array, "P C"]:
    """The forward operator: ``mean_k reflectance[p, k] * lookup_cube(cube, dirs[p, k])``.

    Linear in ``cube.faces``; ``jax.linear_transpose`` of it is the adjoint (a scatter).
    """
    vals = lookup_cube(cube, samples.dirs)
    return jnp.mean(samples.reflectance * vals, axis=1)


def render_probe(
    cube: CubeMap, view: ProbeView, ball: Ball | str = "chrome", spp: int = 2, background=0.0
) -> Float[Array, "H W 3"]:
    """A full synthetic photo of the ball under ``cube`` (background elsewhere; pixels
    on the outline are the coverage-weighted mix of ball and background)."""
    ball = parse_ball(ball)
    offs = _subpixel_grid(spp)
    jj, ii = np.meshgrid(np.arange(view.width), np.arange(view.height), indexing="xy")
    xs = jj[..., None] + offs[:, 0]
    ys = ii[..., None] + offs[:, 1]
    geo = sample_geometry(view, xs, ys)
    vals = ball.reflectance(geo.cos) * lookup_cube(cube, geo.dirs)
    bg = jnp.asarray(background, jnp.float32)
    vals = jnp.where(geo.hit[..., None], vals, bg)
    return jnp.mean(vals, axis=2)

def glossy_samples(
    view: ProbeView,
    ball: Ball,
    xs: Float[Array, "P K"],
    ys: Float[Array, "P K"],
    pixel: Int[Array, "P"],
    photo: Int[Array, "P"],
    *,
    lobe_samples: int | None = None,
    face_size: int | None = None,
) -> ProbeSamples:
    """:class:`ProbeSamples` of a glossy ball: ``lobe_samples`` GGX lobe directions
    (map frame) and weights for each of the ``K`` sub-pixel positions ``(xs, ys)`` of the
    ``P`` pixels (all on the ball; :func:`~.samples.ball_samples` selects them and calls this).

    ``lobe_samples=None``: :func:`default_lobe_samples` for the face ``face_size`` (None:
    :func:`glossy_face_size` of this ball and ``P`` pixels).
    """
    rough = check_roughness(ball.roughness)
    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    num_pixels, k = xs.shape
    if face_size is None:
        face_size = glossy_face_size(rough, num_pixels)
    m = default_lobe_samples(rough, int(face_size), k) if lobe_samples is None else int(lobe_samples)
    if m < 1:
        raise ValueError(f"lobe_samples must be a positive integer; got {lobe_samples}")
    fr = sample_frames(view, xs, ys)
    pts = jnp.asarray(lobe_points(np.asarray(pixel), k, m), jnp.float32)
    rot = jnp.eye(3, dtype=jnp.float32) if view.rotation is None else jnp.asarray(view.rotation, jnp.float32)
    dirs, weights = lobe_directions(fr.normal, fr.to_camera, pts, jnp.float32(ball.alpha), ball.eta, ball.k, ball.tint,
                                 rot, ball.kind)
    return ProbeSamples(
        pixel=jnp.asarray(pixel, jnp.int32),
        photo=jnp.asarray(photo, jnp.int32),
        dirs=dirs.reshape(num_pixels, k * m, 3),
        reflectance=weights.reshape(num_pixels, k * m, 3),
    )
