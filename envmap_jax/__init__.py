"""envmap_jax: differentiable environment lighting in JAX.

Stages (docs/conventions.md): maps (what a map is) -> lighting (what a map does to a surface) ->
render (images of objects under a map); inverse (maps from photos) builds on all three.
Every public function is pure and composes with jax.jit, jax.grad, jax.jvp and jax.vmap.
"""

from . import errors
from .errors import *  # noqa: F401,F403  (typed exceptions are part of the API)
from .maps import *  # noqa: F401,F403
from .io import (  # noqa: F401
    LAYOUTS,
    detect_layout,
    envmap_info,
    linear_to_srgb,
    read_envmap,
    read_image,
    srgb_to_linear,
    write_envmap,
    write_image,
)
from .lighting import *  # noqa: F401,F403
# ``envmap_jax.render`` is the render function (the stage's own modules stay importable
# as ``envmap_jax.render.camera`` etc. through ``from envmap_jax.render.camera import ...``)
from .render import *  # noqa: F401,F403
from .inverse import *  # noqa: F401,F403

__version__ = "0.1.0"
