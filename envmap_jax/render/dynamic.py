"""Dynamic cube maps: the six 90-degree views of a mesh scene seen from a point, as a CubeMap.

Each face is rendered with rays from ``center`` through that face's texels, so the faces
come out exactly in our OpenGL orientation (docs/conventions.md): texel ``(i, j)`` of face ``f``
is the direction ``face_st_to_dir(f, (j + u) / S, (i + v) / S)`` for sub-texel samples
``(u, v)``. Equivalently, face ``f`` is the left-right mirror image of a 90-degree pinhole
render (:func:`face_camera`) with the face's forward and image-up vectors, which the tests
check. Surfaces are shaded under ``env`` with
their material; rays that miss see ``env`` itself, so a dynamic cube map of an empty
scene is the distant map resampled. The result can be used as the ``env`` of another
render, so an object reflects the scene rather than only the distant map.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ShapeError
from ..maps.cubemap import CubeMap, face_st_to_dir
from . import camera as _cam
from . import geometry as _geo
from . import shading as _sh
from .materials import parse_material

# OpenGL cube-map faces as cameras: (forward, image up) in world space, +X, -X, +Y, -Y, +Z, -Z.
# Image up is minus the face's t axis (t grows down the stored image).
FACE_FRAMES = (
    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
    ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
)


def face_camera(face: int, center=(0.0, 0.0, 0.0)) -> _cam.Camera:
    """The 90-degree pinhole camera whose image, *flipped left-right*, is cube face ``face``.

    OpenGL cube faces are seen "from outside" (their s axis runs opposite to a viewer's
    right at the centre: on +X, s runs toward -Z while a camera looking along +X with +Y
    up has +Z on its right), so face ``f`` = ``image[:, ::-1]`` of this camera's render.
    """
    if face not in range(6):
        raise ValueError(f"cube face index must be 0..5; got {face}")
    fwd, up = FACE_FRAMES[face]
    c = np.asarray(center, np.float64)
    return _cam.look_at(c, c + np.asarray(fwd), np.asarray(up), fov_deg=90.0)


def _face_rays(size: int, spp: int, center):
    off = np.asarray(_cam.subpixel_offsets(spp))  # (spp, 2)
    ii, jj = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    s = (jj[None, :, :, None] + off[None, None, None, :, 0]) / size
    t = (ii[None, :, :, None] + off[None, None, None, :, 1]) / size
    face, s, t = np.broadcast_arrays(np.arange(6)[:, None, None, None], s, t)
    d = np.asarray(face_st_to_dir(jnp.asarray(face), jnp.asarray(s, jnp.float32), jnp.asarray(t, jnp.float32)))
    o = np.broadcast_to(np.asarray(center, np.float32), d.shape)
    return o, d


def dynamic_cubemap(
    env,
    scene,
    center=(0.0, 0.0, 0.0),
    size: int = 64,
    spp: int = 4,
    smooth: bool = True,
    irradiance_method: str = "auto",
    filter: str = "bilinear",
) -> CubeMap:
    """A cube map (6, size, size, C) of ``scene`` seen from ``center`` under ``env``.

    ``scene``: a sequence of ``(mesh, material)`` pairs (material strings or Materials;
    mirror, conductor, diffuse and plastic with a smooth coat are supported; rough GGX
    uses the split-sum path). Nearest hit wins; reflections see ``env`` only (one bounce).
    """
    if not isinstance(size, (int, np.integer)) or size <= 0 or not isinstance(spp, (int, np.integer)) or spp <= 0:
        raise ShapeError(f"cube face size and spp must be positive integers; got {size!r}, {spp!r}")
    o, d = _face_rays(int(size), int(spp), center)
    sky = _sh.background(env, _geo.GBuffer(None, None, -jnp.asarray(d), None, None, None), filter)
    image = sky
    depth = np.full(d.shape[:-1], np.inf)
    for mesh, material in scene:
        mat = parse_material(material)
        face, bary = _geo.mesh_hits(mesh, o, d)
        face = face.reshape(d.shape[:-1])
        gbuf = _geo.shade_points_on_mesh(mesh, jnp.asarray(face), jnp.asarray(bary.reshape(d.shape), jnp.float32),
                                         jnp.asarray(o), jnp.asarray(d), smooth=smooth)
        method = "mirror" if _sh.is_concrete_zero(mat.roughness) else "fast"
        radiance = _sh.shade(env, gbuf, mat, method=method, irradiance_method=irradiance_method, filter=filter)
        nearer = np.asarray(gbuf.mask) & (np.asarray(gbuf.depth) < depth)
        depth = np.where(nearer, np.asarray(gbuf.depth), depth)
        image = jnp.where(jnp.asarray(nearer)[..., None], radiance, image)
    return CubeMap(jnp.mean(image, axis=-2))


__all__ = ["dynamic_cubemap", "face_camera", "FACE_FRAMES"]
