"""The probe: the ball's outline and material, how a photo saw it, and where each pixel looks.

Geometry (docs/conventions.md). The map comes out in the camera's frame: +Z back toward
the camera, +X right and +Y up in the image; pixel coordinates have their origin at the
top-left corner of the image, pixel ``(i, j)`` covers ``[j, j+1] x [i, i+1]``.

* Perspective (pinhole, vertical field of view ``fov``, principal point at the image
  centre): the sphere is a unit ball whose outline subtends the cone of half-angle
  ``alpha`` around the axis ``d`` through its centre; rays ``u_i`` through outline points
  satisfy ``u_i . d = cos(alpha)``, so ``m = d / cos(alpha)`` solves the linear least
  squares ``u_i . m = 1`` (:func:`sphere_from_rim`), exact for the true (elliptical)
  outline. The centre is ``d / sin(alpha)`` (radius 1, scale is irrelevant for a mirror).
* Orthographic (camera far away): image position ``(a, b) = ((x - cx) / R, (cy - y) / R)``
  gives the normal ``(a, b, sqrt(1 - a^2 - b^2))`` and the mirror-ball direction of
  :func:`envmap_jax.maps.probe_maps.mirrorball_ab_to_dir`.

The mirror direction of a ray ``u`` hitting the ball at normal ``n`` is
``r = u - 2 (u . n) n`` and the Fresnel angle's cosine ``-u . n``; :func:`sample_geometry`
gives both for any raster positions, rotated into the map frame by ``ProbeView.rotation``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..errors import CameraError, MaterialError
from ..maps.probe_maps import mirrorball_ab_to_dir
from ..maps.sphere import safe_normalize, safe_sqrt
from ..render.camera import look_at, rays_from_raster
from ..render.geometry import intersect_sphere
from ..render.materials import Material, parse_material
from ..render.shading import CONDUCTOR_PRESETS, fresnel_conductor

class SphereCircle(NamedTuple):
    """The ball's outline in the photo: centre ``(cx, cy)`` and radius ``r`` in pixels.

    Origin at the top-left corner of the image, x to the right, y down (docs/conventions.md).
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
    :func:`ball_samples` draws from the GGX lobe (:mod:`.lobes`). Static: it picks the
    sampling of the operator, it is not a differentiable parameter (fit it with
    :func:`envmap_jax.inverse.roughness.fit_roughness`). Raises :class:`MaterialError`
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
        return _conductor_reflectance(cos, self.tint, self.eta, self.k)


@jax.jit
def _conductor_reflectance(cos, tint, eta, k) -> Float[Array, "... 3"]:
    """``tint * F(cos)`` of a conductor, one compiled program (host-side sample set-up)."""
    return tint * fresnel_conductor(cos, eta, k)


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


def pinhole_camera(view: ProbeView):
    """The render module's pinhole camera in the camera's own frame (eye 0, looking -Z)."""
    if not (0.0 < float(view.fov_deg) < 180.0):
        raise CameraError(f"field of view must be in (0, 180) degrees; got {view.fov_deg}")
    return look_at(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0), up=(0.0, 1.0, 0.0), fov_deg=float(view.fov_deg))


def pixel_rays(view: ProbeView, x: Float[Array, "..."], y: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """Unit camera-frame rays through raster positions ``(x, y)`` (perspective views)."""
    return _raster_rays(pinhole_camera(view), jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32),
                        view.width, view.height)


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _raster_rays(camera, x, y, width: int, height: int):
    return rays_from_raster(camera, x, y, width, height)[1]


@jax.jit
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


def sphere_outline(centre, fov_deg: float, width: int, height: int, n: int = 256) -> np.ndarray:
    """(n, 2) pixel positions (origin top-left) of the exact outline of a unit sphere at the
    camera-frame ``centre`` seen by a pinhole camera at the origin looking along -Z (+Y up,
    vertical field of view ``fov_deg``, principal point at the image centre): the rays of
    the tangent cone, axis ``c / |c|`` and half-angle ``asin(1 / |c|)``, projected."""
    c = np.asarray(centre, np.float64)
    d = c / np.linalg.norm(c)
    alpha = math.asin(1.0 / np.linalg.norm(c))
    e1 = np.cross(d, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)[:, None]
    rays = math.cos(alpha) * d + math.sin(alpha) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    f = 0.5 * height / math.tan(math.radians(0.5 * fov_deg))
    return np.stack([0.5 * width + f * rays[:, 0] / -rays[:, 2], 0.5 * height - f * rays[:, 1] / -rays[:, 2]], -1)


@functools.partial(jax.jit, static_argnames=("width", "height"))
def perspective_hit(camera, centre: Float[Array, "3"], x: Float[Array, "..."], y: Float[Array, "..."],
                     width: int, height: int):
    """Unit camera rays ``u`` through ``(x, y)``, the unit ball's normal where they hit it
    (ball at ``centre``, camera frame) and the hit mask, under one jit (op by op, every
    new sample shape would cost many small compilations)."""
    _, u = rays_from_raster(camera, x, y, width, height)
    g = intersect_sphere(jnp.zeros_like(u), u, center=centre, radius=1.0)
    return u, g.normal, g.mask


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _perspective_mirror(camera, centre, x, y, width: int, height: int):
    """Mirror directions ``u - 2 (u . n) n``, clamped incidence cosines ``-u . n`` and hit mask."""
    u, n, hit = perspective_hit(camera, centre, x, y, width, height)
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
    rot = np.eye(3, dtype=np.float32) if view.rotation is None else np.asarray(view.rotation, np.float32)
    if view.orthographic:
        c = view.circle
        circle = np.asarray([c.cx, c.cy, c.r], np.float32)
        return _orthographic_geometry(x, y, circle, rot)
    dirs, cos, hit = _perspective_mirror(pinhole_camera(view), sphere_centre(view), x, y, view.width, view.height)
    return _rotated(SampleGeometry(dirs, cos, hit), rot)


# One compiled program each, with the outline and rotation as arguments (not constants),
# so every photo of a batch, and every fresh process, reuses the same program.
@jax.jit
def _orthographic_geometry(x, y, circle: Float[Array, "3"], rot: Float[Array, "3 3"]) -> SampleGeometry:
    a = (x - circle[0]) / circle[2]
    b = (circle[1] - y) / circle[2]
    rho2 = a * a + b * b
    return _rotated(SampleGeometry(mirrorball_ab_to_dir(a, b), safe_sqrt(1.0 - rho2), rho2 <= 1.0), rot)


@jax.jit
def _rotated(geo: SampleGeometry, rot: Float[Array, "3 3"]) -> SampleGeometry:
    dirs = jnp.einsum("ij,...j->...i", rot.astype(geo.dirs.dtype), safe_normalize(geo.dirs))
    return SampleGeometry(dirs, geo.cos, geo.hit)
