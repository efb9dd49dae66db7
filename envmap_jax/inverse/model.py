"""The photo of a shiny sphere as a function of the environment map.

With the ball's geometry and reflectance known, every photo pixel is LINEAR in the map:

    pixel_c = (1 / K) sum_k  F_c(cos_k) * L_c(r_k),        L_c(r) = lookup_cube(cube, r)_c

over ``K`` stratified sub-pixel samples ``k`` (near the rim one pixel covers a large solid
angle, so one sample per pixel is not enough), with ``r_k`` the mirror direction of the
ray through sample ``k``, ``cos_k`` the cosine between that ray and the ball's normal,
``F_c`` the ball's reflectance (conductor Fresnel for a chrome ball: about 0.55-0.65 at
normal incidence, rising to 1 at grazing) and ``L_c`` the seamless bilinear cube lookup.
So the whole inverse problem is (weighted, censored, regularised) linear least squares in
the cube texels; :func:`render_samples` is the forward operator ``A`` and its transpose
(the adjoint) comes from JAX (``jax.linear_transpose`` / ``vjp``) for free.

Geometry (DESIGN.md ``fit`` contract). The map comes out in the camera's frame: +Z back
toward the camera, +X right and +Y up in the image; pixel coordinates have their origin
at the top-left corner of the image, pixel ``(i, j)`` covers ``[j, j+1] x [i, i+1]``.

* Perspective (pinhole, vertical field of view ``fov``, principal point at the image
  centre): the sphere is a unit ball whose outline subtends the cone of half-angle
  ``alpha`` around the axis ``d`` through its centre; rays ``u_i`` through outline points
  satisfy ``u_i . d = cos(alpha)``, so ``m = d / cos(alpha)`` solves the linear least
  squares ``u_i . m = 1`` (:func:`sphere_from_rim`), exact for the true (elliptical)
  outline. The centre is ``d / sin(alpha)`` (radius 1, scale is irrelevant for a mirror).
* Orthographic (camera far away): image position ``(a, b) = ((x - cx) / R, (cy - y) / R)``
  gives the normal ``(a, b, sqrt(1 - a^2 - b^2))`` and the mirror-ball direction of
  :func:`envmap_jax.maps.probe_maps.mirrorball_ab_to_dir`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..errors import CameraError, MaterialError, SphereNotFoundError
from ..maps.cubemap import CubeMap, lookup_cube
from ..maps.probe_maps import mirrorball_ab_to_dir
from ..maps.sphere import safe_normalize, safe_sqrt


class SphereCircle(NamedTuple):
    """The ball's outline in the photo: centre ``(cx, cy)`` and radius ``r`` in pixels.

    Origin at the top-left corner of the image, x to the right, y down (DESIGN.md).
    """

    cx: float
    cy: float
    r: float


# --------------------------------------------------------------------------------------
# Ball reflectance


class Ball(eqx.Module):
    """Reflectance of the probe ball: a perfect mirror or a conductor (complex IOR), times a
    tint, smooth or rough.

    ``eta``, ``k``: (3,) complex index of refraction per linear-sRGB channel (ignored for
    ``kind == "mirror"``); ``tint``: (3,) global scale (e.g. an exposure or a measured
    albedo correction). ``reflectance(cos)`` = tint * F(cos). ``roughness``: the
    perceptual GGX roughness ``r`` in [0, 1] of :mod:`envmap_jax.render.materials`
    (GGX ``alpha = r^2``, Mitsuba 3's ``roughconductor`` ``alpha``); ``0`` is a smooth
    ball (the mirror model of this module), ``> 0`` a glossy one, whose pixels
    :func:`ball_samples` draws from the GGX lobe (:mod:`.glossy`). Static: it picks the
    sampling of the operator, it is not a differentiable parameter (fit it with
    :func:`envmap_jax.inverse.glossy.fit_roughness`). Raises :class:`MaterialError`
    for a roughness outside [0, 1] or NaN.
    """

    eta: Float[Array, "3"]
    k: Float[Array, "3"]
    tint: Float[Array, "3"]
    kind: str = eqx.field(static=True, default="conductor")
    name: str = eqx.field(static=True, default="chrome")
    roughness: float = eqx.field(static=True, default=0.0, converter=float)

    def __check_init__(self):
        if not (0.0 <= self.roughness <= 1.0):  # NaN fails both comparisons
            raise MaterialError(f"ball roughness must lie in [0, 1] (perceptual, alpha = r^2); got {self.roughness}")

    @property
    def alpha(self) -> float:
        """GGX ``alpha = roughness^2``."""
        return self.roughness * self.roughness

    def with_roughness(self, roughness: float) -> "Ball":
        """The same ball (Fresnel, tint, name) with another roughness."""
        return Ball(self.eta, self.k, self.tint, self.kind, self.name, roughness)

    def reflectance(self, cos: Float[Array, "..."]) -> Float[Array, "... 3"]:
        """``tint * F(cos)`` (..., 3); ``cos`` is clamped to [0, 1]."""
        cos = jnp.asarray(cos)
        if self.kind == "mirror":
            return jnp.broadcast_to(self.tint, cos.shape + (3,)).astype(cos.dtype)
        from ..render.shading import fresnel_conductor

        return self.tint * fresnel_conductor(cos, self.eta, self.k)


def parse_ball(spec: "str | Ball" = "chrome", tint=(1.0, 1.0, 1.0)) -> Ball:
    """A :class:`Ball` from a material string: ``mirror`` (F = 1) or a conductor preset
    of :data:`envmap_jax.render.shading.CONDUCTOR_PRESETS` (``chrome``, ``silver``,
    ``aluminium``, ``gold``; Mitsuba 3's constants), optionally ``NAME*SCALE`` for a tint
    (``chrome*0.9``). Rough balls take the render module's material strings
    (:func:`envmap_jax.render.materials.parse_material`, the grammar of ``render
    --material``): ``chrome:0.2``, ``conductor:chrome,0.2``, ``conductor:ETA_R,ETA_G,ETA_B,
    K_R,K_G,K_B,0.2`` (explicit IOR) or ``ggx:0.2`` (a rough ball with F = 1), each
    optionally ``*SCALE`` (``chrome:0.2*0.9``); the number is the perceptual roughness
    (GGX alpha = r^2). A :class:`Ball` passes through; a render ``Material`` is converted.
    Raises :class:`MaterialError` for anything else (other materials, a roughness
    outside [0, 1], NaN).
    """
    if isinstance(spec, Ball):
        return spec
    from ..render.materials import Material, parse_material
    from ..render.shading import CONDUCTOR_PRESETS

    def from_material(spec, material, tint) -> Ball:
        """A :class:`Ball` from a render :class:`~envmap_jax.render.materials.Material`: only
        specular materials with no Fresnel (``ggx:R``: a rough perfect reflector) or a
        conductor's (``conductor:...``, ``chrome:R``) describe a probe ball."""
        if material.kind != "specular" or material.fresnel not in ("none", "conductor"):
            what = material.kind if material.kind != "specular" else f"{material.fresnel} specular"
            raise MaterialError(
                f"ball material {spec!r} is a {what} material; a probe ball must be 'mirror', 'ggx:R' or a conductor "
                "('chrome', 'chrome:R', 'conductor:NAME[,R]', 'conductor:ETA_R,ETA_G,ETA_B,K_R,K_G,K_B[,R]'), optionally *SCALE"
            )
        # Material holds float32 numbers: the shortest decimal that round-trips in float32
        # gives back the roughness as written ("chrome:0.2" -> 0.2, not 0.20000000298).
        rough = float(str(np.float32(material.roughness)))
        tint = tint * material.tint
        if material.fresnel == "none":
            name = "mirror" if rough == 0.0 else (material.name or "ggx")
            zeros = jnp.zeros(3, jnp.float32)
            return Ball(zeros, zeros, tint, "mirror", name, rough)
        return Ball(jnp.asarray(material.eta, jnp.float32), jnp.asarray(material.k, jnp.float32), tint, "conductor",
                    material.name or "conductor", rough)

    if isinstance(spec, Material):
        return from_material(spec.name or "material", spec, jnp.asarray(tint, jnp.float32))
    if not isinstance(spec, str):
        raise MaterialError(f"a ball must be a material string or a Ball, not {type(spec).__name__}")
    text = spec.strip().lower()
    scale = 1.0
    if "*" in text:
        text, s = text.split("*", 1)
        text = text.strip()
        try:
            scale = float(s)
        except ValueError:
            raise MaterialError(f"ball tint {s!r} in {spec!r} is not a number") from None
        if not (scale > 0 and math.isfinite(scale)):
            raise MaterialError(f"ball tint must be positive and finite; got {scale}")
    tint = jnp.asarray(tint, jnp.float32) * scale
    zeros = jnp.zeros(3, jnp.float32)
    if text == "mirror":
        return Ball(zeros, zeros, tint, "mirror", "mirror")
    text = {"cr": "chrome", "ag": "silver", "al": "aluminium", "aluminum": "aluminium", "au": "gold"}.get(text, text)
    if text in CONDUCTOR_PRESETS:
        p = CONDUCTOR_PRESETS[text]
        return Ball(jnp.asarray(p["eta"], jnp.float32), jnp.asarray(p["k"], jnp.float32), tint, "conductor", text)
    if ":" not in text:
        raise MaterialError(
            f"unknown ball material {spec!r}; use 'mirror' or one of {sorted(CONDUCTOR_PRESETS)} (optionally NAME*SCALE), "
            "or a rough ball such as 'chrome:0.2', 'conductor:chrome,0.2' or 'ggx:0.2'"
        )
    return from_material(spec, parse_material(text), tint)


# --------------------------------------------------------------------------------------
# Camera and sphere geometry


def _as_nested_tuple(a):
    return None if a is None else tuple(map(tuple, np.asarray(a, np.float64).tolist()))


class ProbeView(eqx.Module):
    """How one photo saw the ball: image size, camera model, outline, and the map rotation.

    ``fov_deg`` is the photo's vertical field of view (perspective) or ``None``
    (orthographic). ``circle`` is the outline; ``rim`` optionally holds measured outline
    points (N, 2) in pixels, used (perspective) to place the sphere exactly.
    ``rotation``: (3, 3) camera-to-map rotation (identity: the map in the camera's frame).
    """

    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    circle: SphereCircle = eqx.field(static=True)
    fov_deg: float | None = eqx.field(static=True, default=None)
    # Static fields must be hashable, not arrays: kept as nested tuples, read back with np.asarray.
    rim: tuple | None = eqx.field(static=True, default=None, converter=_as_nested_tuple)
    rotation: tuple | None = eqx.field(static=True, default=None, converter=_as_nested_tuple)

    @property
    def orthographic(self) -> bool:
        return self.fov_deg is None


def _camera(view: ProbeView):
    """The render module's pinhole camera in the camera's own frame (eye 0, looking -Z)."""
    from ..render.camera import look_at

    if not (0.0 < float(view.fov_deg) < 180.0):
        raise CameraError(f"field of view must be in (0, 180) degrees; got {view.fov_deg}")
    return look_at(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), up=(0.0, 1.0, 0.0), fov_deg=float(view.fov_deg))


def pixel_rays(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """Unit camera-frame rays through raster positions ``(x, y)`` (perspective views)."""
    from ..render.camera import rays_from_raster

    _, dirs = rays_from_raster(_camera(view), jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), view.width, view.height)
    return dirs


def sphere_from_rim(rays: Float[Array, "N 3"]) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Axis ``d`` and half-angle ``alpha`` of the cone of rays tangent to a sphere.

    Every outline ray satisfies ``u_i . d = cos(alpha)``: the least-squares solution of
    ``u_i . m = 1`` is ``m = d / cos(alpha)`` (exact for noise-free outline rays).
    """
    rays = jnp.asarray(rays, jnp.float32)
    m, *_ = jnp.linalg.lstsq(rays, jnp.ones(rays.shape[0], rays.dtype))
    norm_m = jnp.linalg.norm(m)
    return m / norm_m, jnp.arccos(jnp.clip(1.0 / norm_m, -1.0, 1.0))


def sphere_centre(view: ProbeView) -> Float[Array, "3"]:
    """Camera-frame centre of the unit ball seen by a perspective ``view``."""
    if view.rim is not None and len(view.rim) >= 5:
        pts = np.asarray(view.rim, np.float64)
    else:
        phi = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        c = view.circle
        pts = np.stack([c.cx + c.r * np.cos(phi), c.cy + c.r * np.sin(phi)], axis=-1)
    axis, alpha = sphere_from_rim(pixel_rays(view, pts[:, 0], pts[:, 1]))
    return axis / jnp.sin(alpha)


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _perspective_hit(camera, centre: Float[Array, "3"], x: Float[Array, "..."], y: Float[Array, "..."],
                     width: int, height: int):
    """Unit camera rays ``u`` through ``(x, y)``, the unit ball's normal where they hit it
    (ball at ``centre``, camera frame) and the hit mask. Under one jit: run op by op,
    each new sample shape cost ~4.6 s of small compilations (measured), jitted ~1 s."""
    from ..render.camera import rays_from_raster
    from ..render.geometry import intersect_sphere

    _, u = rays_from_raster(camera, x, y, width, height)
    g = intersect_sphere(jnp.zeros_like(u), u, center=centre, radius=1.0)
    return u, g.normal, g.mask


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _perspective_mirror(camera, centre, x, y, width: int, height: int):
    """Mirror directions ``u - 2 (u . n) n``, clamped incidence cosines ``-u . n`` and hit mask."""
    u, n, hit = _perspective_hit(camera, centre, x, y, width, height)
    cos_signed = -jnp.sum(u * n, axis=-1)
    return u + 2.0 * cos_signed[..., None] * n, jnp.clip(cos_signed, 0.0, 1.0), hit


def orthographic_ab(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]):
    """Raster ``(x, y)`` as the normalised position ``(a, b)`` on an orthographic view's
    ball outline (``a`` right, ``b`` up, the outline at ``a^2 + b^2 = 1``) and ``rho^2``."""
    c = view.circle
    a = (x - c.cx) / c.r
    b = (c.cy - y) / c.r
    return a, b, a * a + b * b


class SampleGeometry(NamedTuple):
    """Per-sample geometry: map directions ``dirs`` (..., 3), ``cos`` between ray and normal,
    and ``hit`` (True where the sample sees the ball)."""

    dirs: Float[Array, "... 3"]
    cos: Float[Array, "..."]
    hit: Bool[Array, "..."]


def sample_geometry(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]) -> SampleGeometry:
    """Mirror direction, incidence cosine and hit mask for raster positions ``(x, y)``.

    Perspective: exact ray-sphere intersection (``envmap_jax.render.geometry``), mirror
    direction ``r = u - 2 (u . n) n`` for the camera ray ``u`` and normal ``n``,
    ``cos = -u . n``. Orthographic: the mirror-ball mapping (module doc), ``cos = n_z``.
    Directions are rotated by ``view.rotation`` into the map frame.
    """
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    if view.orthographic:
        a, b, rho2 = orthographic_ab(view, x, y)
        hit = rho2 <= 1.0
        dirs = mirrorball_ab_to_dir(a, b)
        cos = safe_sqrt(1.0 - rho2)
    else:
        dirs, cos, hit = _perspective_mirror(_camera(view), sphere_centre(view), x, y, view.width, view.height)
    dirs = safe_normalize(dirs)
    if view.rotation is not None:
        dirs = jnp.einsum("ij,...j->...i", jnp.asarray(view.rotation, dirs.dtype), dirs)
    return SampleGeometry(dirs, cos, hit)


# --------------------------------------------------------------------------------------
# Samples of the ball's pixels: the rows of the linear operator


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
    from ..render.camera import subpixel_offsets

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
    (:func:`envmap_jax.inverse.glossy.glossy_samples`; ``None``: the rule of
    :func:`envmap_jax.inverse.glossy.default_lobe_samples` for the cube face
    ``face_size``, by default the face :func:`envmap_jax.inverse.glossy.glossy_face_size`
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
    keep = np.asarray(jnp.all(geo.hit, axis=-1))
    if not keep.any():
        raise SphereNotFoundError(f"sphere {tuple(c)} covers no whole pixel of the photo")
    idx = np.nonzero(keep)[0]
    pixel = jnp.asarray(ii[idx] * view.width + jj[idx], jnp.int32)
    photo = jnp.full(idx.shape, photo_index, jnp.int32)
    if ball.roughness > 0.0:
        from .glossy import glossy_samples

        return glossy_samples(view, ball, xs[idx], ys[idx], pixel, photo, lobe_samples=lobe_samples, face_size=face_size)
    return ProbeSamples(
        pixel=pixel,
        photo=photo,
        dirs=geo.dirs[idx],
        reflectance=ball.reflectance(geo.cos[idx]),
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


# --------------------------------------------------------------------------------------
# Resolution from the data


def choose_cube_size(num_pixels: int, pixels_per_texel: float = 8.0, minimum: int = 4, maximum: int = 256) -> int:
    """Cube face size supported by the probe: the largest power of two with at least
    ``pixels_per_texel`` ball pixels per map texel.

    A mirror ball spreads its pixels almost uniformly over the sphere of directions
    (orthographic: dOmega = 4 dA in units of the ball radius), so ``P`` ball pixels
    support about ``P / pixels_per_texel`` texels, ``6 S^2`` of them on a cube.
    """
    s = math.sqrt(max(num_pixels, 1) / (6.0 * pixels_per_texel))
    size = 2 ** int(math.floor(math.log2(max(s, 1.0))))
    return int(min(max(size, minimum), maximum))


# --------------------------------------------------------------------------------------
# The operator as an explicit sparse matrix (fast matrix-free products)


class ProbeOperator(eqx.Module):
    """``A`` of :func:`render_samples` as a sparse (P x 6 S^2) matrix per channel, COO.

    ``rows`` (nnz,) pixel of each entry (sorted), ``cols`` (nnz,) flat texel index into
    (6, S, S), ``vals`` (nnz, 3) per-channel weight ``mean_k reflectance * bilinear``
    (or ``* [sample in texel]``, :func:`probe_operator`'s ``interpolation="area"``),
    duplicates within a pixel merged. Built once by :func:`probe_operator`; products
    are one gather and one segment sum (``A^T``: by ``jax.linear_transpose``, a scatter).
    """

    rows: Int[Array, "nnz"]
    cols: Int[Array, "nnz"]
    vals: Float[Array, "nnz 3"]
    num_pixels: int = eqx.field(static=True)
    size: int = eqx.field(static=True)


def _pad_sources(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The padding of :func:`envmap_jax.maps.cubemap.padded_faces` as a sparse matrix:
    ``(pad_index, texel_index, weight)`` triplets, derived from ``padded_faces`` itself.

    Non-corner border texels copy one texel (found by padding a map of texel indices);
    corner pads average three cube-corner texels (found by padding one-hot maps of the
    24 corner texels).
    """
    from ..maps.cubemap import padded_faces

    p = size + 2
    n = 6 * size * size
    with jax.ensure_compile_time_eval():
        ids = jnp.arange(n, dtype=jnp.float32).reshape(6, size, size, 1)
        pad_ids = np.asarray(padded_faces(ids))[..., 0].reshape(-1)
        corner_texels = np.array(
            [(f * size + i) * size + j for f in range(6) for i in (0, size - 1) for j in (0, size - 1)]
        )
        corner_texels = np.unique(corner_texels)
        onehot = np.zeros((n, corner_texels.size), np.float32)
        onehot[corner_texels, np.arange(corner_texels.size)] = 1.0
        pad_w = np.asarray(padded_faces(jnp.asarray(onehot.reshape(6, size, size, -1)))).reshape(6 * p * p, -1)
    ii, jj = np.meshgrid(np.arange(p), np.arange(p), indexing="ij")
    is_corner = ((ii == 0) | (ii == p - 1)) & ((jj == 0) | (jj == p - 1))
    is_corner = np.broadcast_to(is_corner, (6, p, p)).reshape(-1)
    plain = np.nonzero(~is_corner)[0]
    pad_idx = [plain]
    tex_idx = [np.rint(pad_ids[plain]).astype(np.int64)]
    weight = [np.ones(plain.size, np.float64)]
    corners = np.nonzero(is_corner)[0]
    ci, cj = np.nonzero(pad_w[corners] > 0)
    pad_idx.append(corners[ci])
    tex_idx.append(corner_texels[cj])
    weight.append(pad_w[corners][ci, cj].astype(np.float64))
    return np.concatenate(pad_idx), np.concatenate(tex_idx), np.concatenate(weight)


def _bilinear_taps(dirs: np.ndarray, size: int, interpolation: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
    """Padded-face flat indices (..., 4) and weights (..., 4) of the seamless bilinear
    lookup (the arithmetic of ``lookup_cube``: ``x = s S + 1/2`` in the padded face), or
    with ``interpolation="area"`` the one texel each direction falls in (..., 1), weight 1
    (padded texel ``j`` is centred at ``x = j``, so the nearest one is ``round(x)``)."""
    from ..maps.cubemap import face_st

    face, s, t = (np.asarray(a) for a in face_st(jnp.asarray(dirs, jnp.float32)))
    p = size + 2
    x = s.astype(np.float64) * size + 0.5
    y = t.astype(np.float64) * size + 0.5
    x0 = np.clip(np.floor(x), 0, size)
    y0 = np.clip(np.floor(y), 0, size)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    base = (face.astype(np.int64) * p + y0.astype(np.int64)) * p + x0.astype(np.int64)
    if interpolation == "area":
        idx = (base + np.rint(fx).astype(np.int64) + p * np.rint(fy).astype(np.int64))[..., None]
        return idx, np.ones(idx.shape, np.float64)
    if interpolation != "bilinear":
        raise ValueError(f"interpolation must be 'bilinear' or 'area'; got {interpolation!r}")
    idx = np.stack([base, base + 1, base + p, base + p + 1], axis=-1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=-1)
    return idx, w


def probe_operator(samples: ProbeSamples, size: int, interpolation: str = "bilinear") -> ProbeOperator:
    """The sparse matrix of :func:`render_samples` for cube face ``size`` (see :class:`ProbeOperator`).

    ``interpolation``: ``"bilinear"`` (the renderer's seamless lookup: texel values are
    point samples of a smooth map) or ``"area"``: each sub-pixel sample sees the mean of
    the texel it falls in, so a pixel is the box-filtered map and a texel holds the mean
    radiance over its solid angle (what :func:`~envmap_jax.maps.convert.to_cube`
    rasterises). A source smaller than a texel (a sun) is then one texel of the right
    power; under the bilinear model the fit must raise the 2 x 2 texels around it into a
    peak as bright as the pixels that see the sun, and the broad peak holds too much
    power (measured on a Mitsuba photo of rooitou_park, 256^2 photo, face 16: diffuse
    re-render angular error 1.33 degrees bilinear, 0.41 area).
    """
    import scipy.sparse as sp

    size = int(size)
    p = size + 2
    num_pixels = samples.num_pixels
    k = samples.dirs.shape[1]
    idx, w = _bilinear_taps(np.asarray(samples.dirs), size, interpolation)  # (P, K, 4 or 1)
    taps = idx.shape[-1]
    pad_src = sp.csr_matrix(
        (lambda a, b, c: (c, (a, b)))(*_pad_sources(size)), shape=(6 * p * p, 6 * size * size)
    )
    refl = np.asarray(samples.reflectance, np.float64)  # (P, K, 3)
    rows = np.repeat(np.arange(num_pixels), k * taps)
    cols = []
    vals = []
    for c in range(3):
        # Bilinear weights on padded texels, times the sample's reflectance, averaged
        # over samples; then padded -> source texels; scipy merges duplicate entries.
        wc = (w * refl[:, :, c : c + 1] / k).reshape(-1)
        b = sp.csr_matrix((wc, (rows, idx.reshape(-1))), shape=(num_pixels, 6 * p * p))
        a = (b @ pad_src).tocsr()
        a.sum_duplicates()
        a.sort_indices()
        cols.append(a)
    # The reflectance is positive in every channel, so the three matrices share one
    # sparsity pattern (checked); their data arrays then line up entry for entry.
    same = all(np.array_equal(cols[0].indptr, a.indptr) and np.array_equal(cols[0].indices, a.indices) for a in cols[1:])
    if not same:
        pattern = ((cols[0] != 0) + (cols[1] != 0) + (cols[2] != 0)).astype(np.float64).tocsr()
        cols = [(a + 0.0 * pattern).tocsr() for a in cols]
        for a in cols:
            a.sort_indices()
    a0 = cols[0].tocoo()
    r_idx, c_idx = a0.row, a0.col
    vals = np.stack([a.tocoo().data for a in cols], axis=-1)
    return ProbeOperator(
        jnp.asarray(r_idx, jnp.int32), jnp.asarray(c_idx, jnp.int32), jnp.asarray(vals, jnp.float32), num_pixels, size
    )


def apply_operator(op: ProbeOperator, x: Float[Array, "6 S S 3"]) -> Float[Array, "P 3"]:
    """``A x``: the model value of every ball pixel (equal to :func:`render_samples`)."""
    flat = x.reshape(-1, x.shape[-1])
    return jax.ops.segment_sum(op.vals * flat[op.cols], op.rows, num_segments=op.num_pixels, indices_are_sorted=True)
