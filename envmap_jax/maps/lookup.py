"""One lookup for every map type: ``lookup(env, dirs, filter)``."""

from __future__ import annotations

from jaxtyping import Array, Float

from .cubemap import CubeMap, CubeMip, PaddedCube, lookup_cube, lookup_lod
from .latlong import LatLong, PaddedLatLong, lookup_latlong
from .probe_maps import Angular, MirrorBall, lookup_probe
from .sphere import check_directions

EnvMap = CubeMap | PaddedCube | LatLong | PaddedLatLong | MirrorBall | Angular


def lookup(env: EnvMap, dirs: Float[Array, "... 3"], filter: str = "bilinear") -> Float[Array, "... C"]:
    """Radiance ``L(w)`` of ``env`` for directions ``dirs`` (..., 3) of any non-zero length.

    ``filter``: ``"bilinear"`` (seamless across cube edges and corners, wrapping in
    longitude, continuous at the poles) or ``"nearest"``. Pure; jit/grad/vmap-able in
    both the map and the directions. ``dirs`` must have a last axis of 3
    (:class:`~envmap_jax.errors.ShapeError` otherwise, naming the shape). Values and
    gradients are finite for every direction; the gradient with respect to ``dirs`` is
    that of the lookup as a function of the unnormalised direction (zero below
    ``max |d_i| = 2^-102``; see :func:`~envmap_jax.maps.sphere.rescale_directions`).
    """
    dirs = check_directions(dirs)
    if isinstance(env, (CubeMap, PaddedCube)):
        return lookup_cube(env, dirs, filter)
    if isinstance(env, (LatLong, PaddedLatLong)):
        return lookup_latlong(env, dirs, filter)
    if isinstance(env, (MirrorBall, Angular)):
        return lookup_probe(env, dirs, filter)
    if isinstance(env, CubeMip):
        return lookup_lod(env, dirs, 0.0)
    raise TypeError(f"lookup needs a CubeMap, PaddedCube, LatLong, PaddedLatLong, MirrorBall, Angular or CubeMip map, not {type(env).__name__}")
