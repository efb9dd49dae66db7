"""What an environment map is: types, lookups, conversions."""

from .convert import (
    convention_uv,
    convert,
    latlong_from_convention,
    latlong_to_convention,
    rotate_env,
    to_angular,
    to_cube,
    to_latlong,
    to_mirrorball,
)
from .cubemap import CubeMap, CubeMip, PaddedCube, lookup_lod, mipmap, pad_cube
from .latlong import LatLong
from .lookup import EnvMap, lookup
from .probe_maps import Angular, MirrorBall
from .procedural import default_sky, procedural_sky, sky_radiance
from .sphere import reflect, rotation_matrix, safe_normalize

__all__ = [
    "Angular", "CubeMap", "CubeMip", "EnvMap", "LatLong", "MirrorBall", "PaddedCube", "pad_cube",
    "convention_uv", "convert", "default_sky", "latlong_from_convention", "latlong_to_convention",
    "lookup", "lookup_lod", "mipmap", "procedural_sky", "reflect", "rotate_env", "rotation_matrix",
    "safe_normalize", "sky_radiance", "to_angular", "to_cube", "to_latlong", "to_mirrorball",
]
