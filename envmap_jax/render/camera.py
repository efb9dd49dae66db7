"""Cameras (pinhole with a vertical field of view, orthographic), their GLSL-style P, V, M
matrices, and primary rays with stratified sub-pixel samples.

Conventions. World frame right-handed, +Y up (docs/conventions.md). The camera sits at ``eye`` and
looks at ``target``; its frame is ``f = normalize(target - eye)``,
``r = normalize(f x up)`` (image +X, to the right), ``u = r x f`` (image up). Eye space
is OpenGL's: the camera looks along -Z, +X right, +Y up, so ``V`` (``gluLookAt``) maps
``eye -> 0`` and ``f -> -Z``. Images are stored row 0 at the top: pixel ``(i, j)`` covers
``x in [j, j + 1]``, ``y in [i, i + 1]`` of a ``W x H`` raster, and a sample at raster
position ``(x, y)`` has normalised device coordinates

    ndc_x = 2 x / W - 1  (right = +1),     ndc_y = 1 - 2 y / H  (top = +1).

Perspective: the ray leaves ``eye`` along
``normalize(f + ndc_x tan(fov/2) (W/H) r + ndc_y tan(fov/2) u)`` with ``fov`` the
*vertical* field of view. Orthographic: the ray leaves
``eye + ndc_x (h/2)(W/H) r + ndc_y (h/2) u`` along ``f``, ``h`` the view's height in
world units. This is Mitsuba 3's ``perspective`` sensor with ``to_world =
look_at(eye, target, up)`` and ``fov_axis = "y"`` (+X right, row 0 at the top), which the
Mitsuba tests check.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import CameraError, ShapeError
from ..maps.sphere import safe_normalize

PERSPECTIVE = "perspective"
ORTHOGRAPHIC = "orthographic"


class Camera(eqx.Module):
    """A pinhole or orthographic camera (a pytree; every array field is differentiable).

    ``eye``, ``target``, ``up``: (3,) world positions / direction. ``fov_deg``: vertical
    field of view in degrees (perspective). ``ortho_height``: height of the view in world
    units (orthographic). ``near``, ``far``: clip distances of the projection matrix only
    (rays are not clipped). ``kind``: ``"perspective"`` or ``"orthographic"`` (static).
    Build cameras with :func:`look_at` or :func:`orthographic`, which validate them.
    """

    eye: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov_deg: Float[Array, ""]
    ortho_height: Float[Array, ""]
    near: float = eqx.field(static=True, default=0.1)
    far: float = eqx.field(static=True, default=100.0)
    kind: str = eqx.field(static=True, default=PERSPECTIVE)

    @property
    def is_orthographic(self) -> bool:
        return self.kind == ORTHOGRAPHIC


def _vec3(name: str, value) -> jax.Array:
    arr = jnp.asarray(value, dtype=jnp.float32)
    if arr.shape != (3,):
        raise ShapeError(f"camera {name} must be 3 numbers (x, y, z); got shape {arr.shape}")
    return arr


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _validate(eye, target, up, fov_deg, ortho_height, kind, near, far) -> None:
    """Raise :class:`CameraError` for degenerate cameras (only on concrete values)."""
    if not _is_concrete(eye, target, up, fov_deg, ortho_height):
        return
    e, t, u = (np.asarray(a, np.float64) for a in (eye, target, up))
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(t)) and np.all(np.isfinite(u))):
        raise CameraError("camera eye, target and up must be finite numbers")
    f = t - e
    fl = np.linalg.norm(f)
    if fl <= 1e-12:
        raise CameraError("camera eye and target coincide, so the view direction is undefined")
    ul = np.linalg.norm(u)
    if ul <= 1e-12:
        raise CameraError("camera up vector is zero")
    sin_angle = np.linalg.norm(np.cross(f / fl, u / ul))
    if sin_angle < 1e-6:
        raise CameraError("camera up vector is parallel to the view direction; pick another up")
    if kind == PERSPECTIVE:
        fov = float(fov_deg)
        if not (0.0 < fov < 180.0) or not math.isfinite(fov):
            raise CameraError(f"field of view must be in (0, 180) degrees; got {fov}")
    else:
        oh = float(ortho_height)
        if not (oh > 0.0) or not math.isfinite(oh):
            raise CameraError(f"orthographic view height must be positive; got {oh}")
    if not (0.0 < near < far):
        raise CameraError(f"clip distances must satisfy 0 < near < far; got near={near}, far={far}")


def look_at(
    eye=(0.0, 0.0, 4.0),
    target=(0.0, 0.0, 0.0),
    up=(0.0, 1.0, 0.0),
    fov_deg: float = 30.0,
    near: float = 0.1,
    far: float = 100.0,
) -> Camera:
    """Perspective camera at ``eye`` looking at ``target`` with vertical field of view ``fov_deg``.

    Defaults are the CLI's: eye (0, 0, 4), target the origin, up +Y, 30 degrees.
    Raises :class:`CameraError` for a zero/negative/>=180 fov, ``eye == target`` or ``up``
    parallel to the view.
    """
    eye, target, up = _vec3("eye", eye), _vec3("target", target), _vec3("up", up)
    fov = jnp.asarray(fov_deg, jnp.float32)
    _validate(eye, target, up, fov, 1.0, PERSPECTIVE, near, far)
    return Camera(eye, target, up, fov, jnp.asarray(2.0, jnp.float32), near, far, PERSPECTIVE)


def orthographic(
    eye=(0.0, 0.0, 4.0),
    target=(0.0, 0.0, 0.0),
    up=(0.0, 1.0, 0.0),
    height: float = 2.0,
    near: float = 0.1,
    far: float = 100.0,
) -> Camera:
    """Orthographic camera looking from ``eye`` toward ``target``; ``height`` = view height (world units).

    The default height 2 frames the unit sphere exactly (its outline touches the top and
    bottom of the image).
    """
    eye, target, up = _vec3("eye", eye), _vec3("target", target), _vec3("up", up)
    h = jnp.asarray(height, jnp.float32)
    _validate(eye, target, up, 30.0, h, ORTHOGRAPHIC, near, far)
    return Camera(eye, target, up, jnp.asarray(30.0, jnp.float32), h, near, far, ORTHOGRAPHIC)


def camera_frame(camera: Camera) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
    """``(r, u, f)``: image right, image up and forward (view) unit vectors in world space."""
    f = safe_normalize(camera.target - camera.eye)
    r = safe_normalize(jnp.cross(f, camera.up), fallback=(1.0, 0.0, 0.0))
    u = jnp.cross(r, f)
    return r, u, f


def view_matrix(camera: Camera) -> Float[Array, "4 4"]:
    """``V`` (world -> eye), as GLSL/``gluLookAt``: rows ``r, u, -f`` and translation ``-R eye``."""
    r, u, f = camera_frame(camera)
    rot = jnp.stack([r, u, -f])
    t = -rot @ camera.eye
    top = jnp.concatenate([rot, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], top.dtype)], axis=0)


def projection_matrix(camera: Camera, aspect: float) -> Float[Array, "4 4"]:
    """``P`` (eye -> clip), OpenGL conventions (``gluPerspective`` / ``glOrtho``), ``aspect = W / H``.

    Perspective: ``[[c/a, 0, 0, 0], [0, c, 0, 0], [0, 0, (F+N)/(N-F), 2FN/(N-F)], [0, 0, -1, 0]]``
    with ``c = 1 / tan(fov / 2)``. Orthographic: ``x / (a h/2)``, ``y / (h/2)``, depth to [-1, 1].
    """
    n, f = camera.near, camera.far
    zero = jnp.zeros((), jnp.float32)
    if camera.is_orthographic:
        sy = 2.0 / camera.ortho_height
        sx = sy / aspect
        rows = [
            [sx, zero, zero, zero],
            [zero, sy, zero, zero],
            [zero, zero, -2.0 / (f - n) + zero, -(f + n) / (f - n) + zero],
            [zero, zero, zero, 1.0 + zero],
        ]
    else:
        c = 1.0 / jnp.tan(0.5 * jnp.deg2rad(camera.fov_deg))
        rows = [
            [c / aspect, zero, zero, zero],
            [zero, c, zero, zero],
            [zero, zero, (f + n) / (n - f) + zero, 2.0 * f * n / (n - f) + zero],
            [zero, zero, -1.0 + zero, zero],
        ]
    return jnp.stack([jnp.stack([jnp.asarray(v, jnp.float32) for v in row]) for row in rows])


def model_matrix(
    translation=(0.0, 0.0, 0.0), rotation=None, scale=1.0
) -> Float[Array, "4 4"]:
    """``M`` (object -> world) = ``T(translation) R(rotation) S(scale)`` as a 4x4 matrix.

    ``rotation``: a 3x3 matrix (e.g. from :func:`envmap_jax.maps.sphere.rotation_matrix`);
    ``scale``: a scalar or (3,) per-axis factors.
    """
    t = jnp.asarray(translation, jnp.float32)
    rot = jnp.eye(3, dtype=jnp.float32) if rotation is None else jnp.asarray(rotation, jnp.float32)
    s = jnp.broadcast_to(jnp.asarray(scale, jnp.float32), (3,))
    lin = rot * s[None, :]
    top = jnp.concatenate([lin, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], jnp.float32)], axis=0)


def _check_size(width: int, height: int, spp: int) -> None:
    for name, v in (("width", width), ("height", height), ("spp", spp)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
            raise ShapeError(f"image {name} must be a positive integer; got {v!r}")


def radical_inverse_base2(i: np.ndarray) -> np.ndarray:
    """Van der Corput radical inverse in base 2 of non-negative integers ``i`` (< 2^32):
    the bits of ``i`` mirrored about the binary point, float64 in [0, 1)."""
    i = i.astype(np.uint32)
    i = ((i << 16) | (i >> 16)) & 0xFFFFFFFF
    i = ((i & 0x55555555) << 1) | ((i & 0xAAAAAAAA) >> 1)
    i = ((i & 0x33333333) << 2) | ((i & 0xCCCCCCCC) >> 2)
    i = ((i & 0x0F0F0F0F) << 4) | ((i & 0xF0F0F0F0) >> 4)
    i = ((i & 0x00FF00FF) << 8) | ((i & 0xFF00FF00) >> 8)
    return i.astype(np.float64) / 2.0**32


def subpixel_offsets(spp: int, key: jax.Array | None = None, shape: tuple[int, ...] = ()) -> Float[Array, "... spp 2"]:
    """Stratified sub-pixel sample positions in [0, 1)^2, ``(*shape, spp, 2)`` as (x, y).

    Deterministic (``key=None``): the centres of an ``n x n`` grid when ``spp = n^2``,
    otherwise the Hammersley set ``((k + 1/2) / spp, radical_inverse_2(k))`` (the same for
    every pixel). With a ``key``: jittered strata, drawn independently per pixel (a
    uniform point inside each grid cell for square ``spp``; a random Latin hypercube
    otherwise). Either way each of ``spp`` strata holds exactly one sample.
    """
    n = int(round(math.sqrt(spp)))
    square = n * n == spp
    if square:
        g = (np.arange(n) + 0.5) / n
        gy, gx = np.meshgrid(g, g, indexing="ij")
        base = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    else:
        k = np.arange(spp)
        base = np.stack([(k + 0.5) / spp, radical_inverse_base2(k)], axis=-1)
    base = jnp.asarray(base, jnp.float32)
    if key is None:
        return jnp.broadcast_to(base, shape + (spp, 2))
    kj, kp = jax.random.split(key)
    if square:
        jit = jax.random.uniform(kj, shape + (spp, 2), minval=-0.5, maxval=0.5) / n
        return jnp.clip(base + jit, 0.0, 1.0 - 1e-7)
    # Latin hypercube: x strata in order, y strata permuted per pixel.
    u = jax.random.uniform(kj, shape + (spp, 2))
    perm = jnp.argsort(jax.random.uniform(kp, shape + (spp,)), axis=-1).astype(jnp.float32)
    xs = (jnp.arange(spp, dtype=jnp.float32) + u[..., 0]) / spp
    ys = (perm + u[..., 1]) / spp
    return jnp.stack([xs, ys], axis=-1)


def rays_from_raster(
    camera: Camera, x: Float[Array, "..."], y: Float[Array, "..."], width: int, height: int
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """Origins and unit directions of rays through raster positions ``(x, y)`` (pixels, row 0 top)."""
    aspect = width / height
    ndc_x = 2.0 * x / width - 1.0
    ndc_y = 1.0 - 2.0 * y / height
    r, u, f = camera_frame(camera)
    if camera.is_orthographic:
        half = 0.5 * camera.ortho_height
        origins = camera.eye + (ndc_x * half * aspect)[..., None] * r + (ndc_y * half)[..., None] * u
        dirs = jnp.broadcast_to(f, origins.shape)
        return origins, dirs
    tan_half = jnp.tan(0.5 * jnp.deg2rad(camera.fov_deg))
    d = f + (ndc_x * tan_half * aspect)[..., None] * r + (ndc_y * tan_half)[..., None] * u
    dirs = safe_normalize(d)
    origins = jnp.broadcast_to(camera.eye, dirs.shape)
    return origins, dirs


def generate_rays(
    camera: Camera,
    width: int,
    height: int,
    spp: int = 1,
    key: jax.Array | None = None,
) -> tuple[Float[Array, "H W spp 3"], Float[Array, "H W spp 3"]]:
    """Primary rays, ``origins, directions`` of shape (H, W, spp, 3), directions unit length.

    Samples are stratified inside each pixel (:func:`subpixel_offsets`): deterministic
    without ``key``, jittered with one. Averaging a per-sample image over the ``spp`` axis
    is a box-filtered (antialiased) pixel. Raises :class:`ShapeError` for non-positive sizes.
    """
    _check_size(width, height, spp)
    off = subpixel_offsets(spp, key, (height, width) if key is not None else ())
    jj = jnp.arange(width, dtype=jnp.float32)[None, :, None]
    ii = jnp.arange(height, dtype=jnp.float32)[:, None, None]
    x = jj + off[..., 0]
    y = ii + off[..., 1]
    x, y = jnp.broadcast_arrays(x, y)
    return rays_from_raster(camera, x, y, width, height)


def project(camera: Camera, points: Float[Array, "... 3"], width: int, height: int) -> Float[Array, "... 2"]:
    """Raster position ``(x, y)`` (pixels, row 0 top) of world points: ``P V p``, divided by w.

    The inverse of :func:`rays_from_raster`; used to check the matrices against the rays.
    """
    pv = projection_matrix(camera, width / height) @ view_matrix(camera)
    ph = jnp.concatenate([points, jnp.ones(points.shape[:-1] + (1,), points.dtype)], axis=-1)
    clip = jnp.einsum("ij,...j->...i", pv, ph)
    w = clip[..., 3:4]
    ndc = clip[..., :2] / jnp.where(jnp.abs(w) > 1e-20, w, 1e-20)
    x = (ndc[..., 0] + 1.0) * 0.5 * width
    y = (1.0 - ndc[..., 1]) * 0.5 * height
    return jnp.stack([x, y], axis=-1)
