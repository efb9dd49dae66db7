"""``render``: images of a sphere or a mesh under an environment map, the map as background.

Pipeline per sub-pixel sample: camera ray -> G-buffer (analytic sphere, or embree on a
mesh) -> shading (``shading.shade``) -> composite with the skybox ``L(-view)`` where the
ray missed -> box-filter average over the ``spp`` stratified samples of each pixel. The
samples are processed one stratum at a time (``lax.scan``) so memory stays at one
``H x W`` slice whatever ``spp`` is. Everything after visibility is JAX, jit-compiled and
differentiable in the map, the material and (for the sphere) the camera and sphere.
"""

from __future__ import annotations

import os
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import io as _io
from ..errors import CameraError, ImageReadError, ShapeError
from ..lighting.irradiance import irradiance_map
from ..lighting.split_specular import prefilter_split
from ..maps.lookup import lookup
from ..maps.sphere import dot
from . import camera as _cam
from . import geometry as _geo
from . import shading as _sh
from .materials import Material, parse_material


class Sphere(eqx.Module):
    """An analytic sphere: ``center`` (3,), ``radius`` (differentiable)."""

    center: Float[Array, "3"] = eqx.field(default_factory=lambda: jnp.zeros(3, jnp.float32))
    radius: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(1.0, jnp.float32))


def unit_sphere() -> Sphere:
    """The CLI's default object: the unit sphere at the origin."""
    return Sphere(jnp.zeros(3, jnp.float32), jnp.asarray(1.0, jnp.float32))


def resolve_object(obj) -> Sphere | _geo.Mesh:
    """``"sphere"`` -> :func:`unit_sphere`; a path -> :func:`geometry.load_mesh`; objects pass through."""
    if isinstance(obj, (Sphere, _geo.Mesh)):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        if os.fspath(obj).lower() == "sphere":
            return unit_sphere()
        return _geo.load_mesh(obj)
    raise TypeError(f"object must be 'sphere', a mesh path, a Sphere or a Mesh, not {type(obj).__name__}")


def _sample_rays(camera, width, height, spp, key):
    off = _cam.subpixel_offsets(spp, key, (height, width) if key is not None else ())
    off = jnp.broadcast_to(off, (height, width, spp, 2))
    x = jnp.arange(width, dtype=jnp.float32)[None, :, None] + off[..., 0]
    y = jnp.arange(height, dtype=jnp.float32)[:, None, None] + off[..., 1]
    return x, y  # (H, W, spp) raster positions


def _shade_slice(env, gbuf, material, opts, sample_key):
    if opts.get("irradiance_map") is not None and material.kind in ("diffuse", "plastic"):
        # Irradiance is smooth: a bilinear lookup of a small precomputed irradiance cube map.
        irr = lookup(opts["irradiance_map"], gbuf.normal)
        if material.kind == "diffuse":
            radiance = _sh.shade_diffuse(env, gbuf, material, irradiance=irr)
        else:
            cos = jnp.clip(dot(gbuf.normal, gbuf.view), 0.0, 1.0)
            spec = _sh.shade_specular(env, gbuf, material, opts["method"], opts["num_samples"], sample_key,
                                       opts["prefiltered"], opts["filter"])
            radiance = spec + (1.0 - _sh.fresnel_dielectric(cos, material.eta)) * _sh.shade_diffuse(
                env, gbuf, material, irradiance=irr)
        sky = _sh.background(env, gbuf, opts["filter"]) if opts["background"] else None
        return _sh.composite(radiance, gbuf, sky)
    radiance = _sh.shade(
        env, gbuf, material,
        method=opts["method"], irradiance_method=opts["irradiance_method"],
        num_samples=opts["num_samples"], key=sample_key, prefiltered=opts["prefiltered"],
        filter=opts["filter"],
    )
    sky = _sh.background(env, gbuf, opts["filter"]) if opts["background"] else None
    return _sh.composite(radiance, gbuf, sky)


@eqx.filter_jit
def _render_sphere(env, sphere, material, camera, width, height, spp, key, opts):
    x, y = _sample_rays(camera, width, height, spp, key)
    keys, pixel_key = _sample_keys(key, spp)

    def body(acc, inputs):
        xs, ys, k, j = inputs
        o, d = _cam.rays_from_raster(camera, xs, ys, width, height)
        gbuf = _geo.intersect_sphere(o, d, sphere.center, sphere.radius)
        return acc + _shade_slice(env, gbuf, material, opts, _sh.PixelSamples(k, pixel_key, j, spp)), None

    chans = _env_channels(env)
    acc0 = jnp.zeros((height, width, chans), jnp.float32)
    acc, _ = jax.lax.scan(body, acc0, (jnp.moveaxis(x, -1, 0), jnp.moveaxis(y, -1, 0), keys, jnp.arange(spp)))
    return acc / spp


def _sample_keys(key, spp: int):
    """Each sub-pixel sample's random key (as before: ``split(key, spp)``) and the key its
    pixel's samples share (:class:`~.shading.PixelSamples`)."""
    base = jax.random.PRNGKey(1) if key is None else key
    return jax.random.split(base, spp), jax.random.fold_in(base, spp)


@eqx.filter_jit
def _render_mesh_shading(env, mesh_arrays, material, origins, directions, face, bary, key, smooth, opts):
    spp = face.shape[-1]
    keys, pixel_key = _sample_keys(key, spp)
    mesh = mesh_arrays

    def body(acc, inputs):
        o, d, f, b, k, j = inputs
        gbuf = _geo.shade_points_on_mesh(mesh, f, b, o, d, smooth=smooth)
        return acc + _shade_slice(env, gbuf, material, opts, _sh.PixelSamples(k, pixel_key, j, spp)), None

    h, w = face.shape[:2]
    acc0 = jnp.zeros((h, w, _env_channels(env)), jnp.float32)
    mv = lambda a: jnp.moveaxis(a, 2, 0)
    acc, _ = jax.lax.scan(body, acc0, (mv(origins), mv(directions), mv(face), mv(bary), keys, jnp.arange(spp)))
    return acc / spp


def _irradiance_cube(env, size: int = 32):
    """A size-32 irradiance cube map of ``env`` (the lighting stage's ``irradiance_map``).

    ``method="auto"`` picks its model from the map's values, so it needs a concrete map;
    under ``grad``/``jit`` of the map the exact convolution is used instead.
    """
    method = "auto" if _concrete(env) else "exact"
    return irradiance_map(env, size=size, method=method)


def _env_channels(env) -> int:
    return int(jax.eval_shape(lambda e: lookup(e, jnp.zeros((1, 3)) + jnp.array([0.0, 0.0, 1.0])), env).shape[-1])


def _visible(gbuf_mask) -> bool:
    return bool(np.asarray(gbuf_mask).any())


@eqx.filter_jit
def _sphere_hit_any(camera, sphere, width: int, height: int):
    # One program: run eagerly, the rays and the intersection compile op by op (~50 small
    # programs, a second or two of a first render).
    o, d = _cam.generate_rays(camera, width, height, 1)
    return jnp.any(_geo.intersect_sphere(o, d, sphere.center, sphere.radius).mask)


def _concrete(*trees) -> bool:
    leaves = jax.tree_util.tree_leaves(trees)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def render_gbuffer(obj, camera: _cam.Camera, width: int, height: int, spp: int = 1, key=None, smooth: bool = True):
    """The G-buffer (H, W, spp) of ``obj`` (``"sphere"``, a path, a Sphere or a Mesh) seen by ``camera``."""
    obj = resolve_object(obj)
    o, d = _cam.generate_rays(camera, width, height, spp, key)
    if isinstance(obj, Sphere):
        return _geo.intersect_sphere(o, d, obj.center, obj.radius)
    return _geo.raycast_mesh(obj, o, d, smooth=smooth)


def render(
    env,
    obj="sphere",
    material: str | Material = "mirror",
    camera: _cam.Camera | None = None,
    width: int = 256,
    height: int = 256,
    spp: int = 4,
    *,
    method: str = "fast",
    key: jax.Array | None = None,
    num_samples: int = 256,
    irradiance_method: str = "auto",
    background: bool = True,
    smooth: bool = True,
    prefiltered=None,
    filter: str = "bilinear",
    require_visible: bool = True,
) -> Float[Array, "H W C"]:
    """Render ``obj`` with ``material`` under the environment map ``env``: image (H, W, C), linear.

    ``obj``: ``"sphere"`` (unit sphere at the origin), a mesh file path, a :class:`Sphere`
    or a :class:`geometry.Mesh` (placed as stored). ``material``: a material string
    (``materials`` module doc) or :class:`Material`. ``camera``: default
    ``look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), 30 deg)``. ``spp``: stratified samples per
    pixel (deterministic grid without ``key``, jittered with one), box-filtered.
    ``method``: ``"fast"`` (split-sum GGX) or ``"reference"`` (GGX importance sampling,
    ``num_samples`` per shading point). ``irradiance_method`` (diffuse, plastic): ``"auto"``
    looks normals up in a 32^2 irradiance cube map from the lighting stage; ``"exact"``,
    ``"sh"`` or ``"quadrature"`` evaluate the irradiance at every normal. ``background``: composite the skybox where the
    ray misses (else black). ``prefiltered``: a precomputed GGX mip chain for the fast
    path. Differentiable in ``env`` and ``material`` (and, for spheres, the sphere and
    camera). Raises ``ShapeError`` for non-positive sizes, ``MaterialError``,
    ``MeshError``, and ``CameraError`` if the object is nowhere in the frame.
    """
    for name, v in (("width", width), ("height", height), ("spp", spp), ("num_samples", num_samples)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
            raise ShapeError(f"{name} must be a positive integer; got {v!r}")
    material = parse_material(material)
    obj = resolve_object(obj)
    camera = _cam.look_at() if camera is None else camera
    if method not in ("fast", "reference", "mirror"):
        raise ValueError(f"unknown method {method!r}; use 'fast', 'reference' or 'mirror'")
    if method in ("fast", "reference") and _concrete(material.roughness) and _sh.is_concrete_zero(material.roughness):
        method = "mirror"  # smooth surface: the exact mirror lookup (decided before tracing)
    needs_prefilter = (
        method == "fast" and material.kind != "diffuse"
    )
    if needs_prefilter and prefiltered is None:
        if _concrete(env, material.roughness) and np.ndim(material.roughness) == 0:
            # Lights + residual (lighting.split_specular): the sun shaded exactly, only the
            # smooth residual prefiltered, at this material's roughness alone.
            prefiltered = prefilter_split(env, float(material.roughness))
        else:
            prefiltered = _sh.prefilter_for_split_sum(env)
    irr_map = None
    if material.kind in ("diffuse", "plastic") and irradiance_method == "auto":
        irr_map = _irradiance_cube(env)
    opts = dict(method=method, irradiance_method=irradiance_method, num_samples=int(num_samples),
                prefiltered=prefiltered, filter=filter, background=background, irradiance_map=irr_map)

    if isinstance(obj, Sphere):
        if require_visible and _concrete(camera, obj):
            # Cheap visibility check on a coarse pass (a 1-pixel-sample render of the mask).
            if not _visible(_sphere_hit_any(camera, obj, int(width), int(height))):
                raise CameraError("the sphere is not in the camera's view; check eye, target and fov")
        return _render_sphere(env, obj, material, camera, int(width), int(height), int(spp), key, opts)

    o, d = _cam.generate_rays(camera, width, height, spp, key)
    face, bary = _geo.mesh_hits(obj, np.asarray(o), np.asarray(d))
    face = face.reshape(height, width, spp)
    if require_visible and not (face >= 0).any():
        raise CameraError("the mesh is not in the camera's view; check eye, target and fov")
    return _render_mesh_shading(
        env, _geo.Mesh(obj.vertices, obj.faces, obj.vertex_normals, None), material, o, d,
        jnp.asarray(face, jnp.int32),
        jnp.asarray(bary.reshape(height, width, spp, 3), jnp.float32), key, bool(smooth), opts,
    )


# --------------------------------------------------------------------------------------
# The function behind `envmap-jax render`


def _parse_triple(name: str, value) -> tuple[float, float, float]:
    if isinstance(value, str):
        parts = value.split(",")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise ShapeError(f"--{name} must be three comma-separated numbers X,Y,Z; got {value!r}") from None
    else:
        vals = tuple(float(v) for v in value)
    if len(vals) != 3 or not all(np.isfinite(vals)):
        raise ShapeError(f"--{name} must be three finite numbers X,Y,Z; got {value!r}")
    return vals


def _parse_size(size) -> tuple[int, int]:
    if isinstance(size, str):
        parts = size.lower().replace("x", ",").split(",")
        try:
            vals = [int(p) for p in parts]
        except ValueError:
            raise ShapeError(f"--size must be W,H (or one number N for N x N); got {size!r}") from None
    elif isinstance(size, (int, np.integer)):
        vals = [int(size)]
    else:
        vals = [int(v) for v in size]
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or min(vals) <= 0:
        raise ShapeError(f"--size must be two positive integers W,H; got {size!r}")
    return vals[0], vals[1]


def render_to_file(
    env_path: str | os.PathLike,
    out_path: str | os.PathLike,
    object: str = "sphere",
    material: str = "mirror",
    size: str | int | Sequence[int] = (256, 256),
    spp: int = 16,
    eye: str | Sequence[float] = (0.0, 0.0, 4.0),
    target: str | Sequence[float] = (0.0, 0.0, 0.0),
    up: str | Sequence[float] = (0.0, 1.0, 0.0),
    fov: float = 30.0,
    orthographic: bool = False,
    ortho_height: float = 2.0,
    exposure: float = 0.0,
    method: str = "fast",
) -> dict:
    """``envmap-jax render ENV OUT``: read the map, render, write OUT atomically; returns a summary.

    ``.exr`` (and ``.hdr``/``.tif``) get the linear radiance, ``.png``/``.jpg`` an sRGB
    image exposed by ``2**exposure``. All arguments are validated (and the map read)
    before anything is written; errors are typed ``EnvmapError`` subclasses with one clear
    sentence, and no partial output is left (``io.write_image`` writes a temporary file
    and renames it). ``size`` is ``"W,H"`` or (W, H); ``eye``/``target``/``up`` are
    ``"X,Y,Z"`` strings or triples; ``fov`` is the vertical field of view in degrees.
    """
    env_path, out_path = os.fspath(env_path), os.fspath(out_path)
    width, height = _parse_size(size)
    if not isinstance(spp, (int, np.integer)) or spp <= 0:
        raise ShapeError(f"--spp must be a positive integer; got {spp!r}")
    mat = parse_material(material)
    eye, target, up = _parse_triple("eye", eye), _parse_triple("target", target), _parse_triple("up", up)
    if orthographic:
        camera = _cam.orthographic(eye, target, up, height=ortho_height)
    else:
        camera = _cam.look_at(eye, target, up, fov_deg=fov)
    obj = resolve_object(object)
    if not os.path.isfile(env_path):
        raise ImageReadError(f"environment map not found: {env_path}")
    env = _io.read_envmap(env_path)
    image = render(env, obj, mat, camera, width, height, int(spp), method=method)
    image = np.asarray(image, np.float32)
    written = _io.write_image(out_path, image, exposure=exposure, protect=[env_path]
                              + ([os.fspath(object)] if not isinstance(obj, Sphere) else []))
    return {
        "path": written["path"],
        "width": width,
        "height": height,
        "spp": int(spp),
        "object": "sphere" if isinstance(obj, Sphere) else os.fspath(object),
        "material": material if isinstance(material, str) else mat.name,
        "camera": "orthographic" if orthographic else f"perspective fov {fov} deg",
        "notes": written.get("notes", []),
    }
