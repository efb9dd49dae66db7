"""What an environment map is: types, lookups, conversions."""

from .cubemap import CubeMap, CubeMip, lookup_lod, mipmap
from .latlong import LatLong
from .lookup import EnvMap, lookup
from .probe_maps import Angular, MirrorBall
from .procedural import procedural_sky
from .sphere import reflect, safe_normalize
