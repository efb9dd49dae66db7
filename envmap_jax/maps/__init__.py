"""What an environment map is: types, lookups, conversions."""

from .convert import (
    convention_uv,
    convert,
    latlong_from_convention,
    latlong_to_convention,
    prepare,
    rotate_env,
    to_angular,
    to_cube,
    to_latlong,
    to_mirrorball,
)
from .cubemap import CubeMap, CubeMip, PaddedCube, PaddedMip, lookup_lod, mipmap, pad_cube, pad_mip
from .latlong import LatLong, PaddedLatLong, downsample_latlong, pad_latlong
from .lookup import EnvMap, lookup
from .probe_maps import Angular, MirrorBall
from .procedural import default_sky, procedural_sky, sky_radiance
from .sphere import check_directions, reflect, rescale_directions, rotation_matrix, safe_normalize

__all__ = [
    "Angular", "CubeMap", "CubeMip", "EnvMap", "LatLong", "MirrorBall", "PaddedCube", "PaddedLatLong", "PaddedMip",
    "pad_cube", "pad_mip",
    "pad_latlong", "prepare", "check_directions", "rescale_directions", "downsample_latlong",
    "convention_uv", "convert", "default_sky", "latlong_from_convention", "latlong_to_convention",
    "lookup", "lookup_lod", "mipmap", "procedural_sky", "reflect", "rotate_env", "rotation_matrix",
    "safe_normalize", "sky_radiance", "to_angular", "to_cube", "to_latlong", "to_mirrorball",
]
