"""Order-2 SH in the formats others consume, and the ``irradiance`` command's work.

All three take our radiance coefficients ``L_lm`` (order >= 2, basis of :mod:`.sh`,
world frame right-handed +Y up, which is also three.js', Filament's and glTF's world
frame) and return 9 RGB triples in the order L00, L1-1, L10, L11, L2-2, L2-1, L20, L21, L22.

- three.js ``SphericalHarmonics3.coefficients``: the radiance coefficients themselves.
  three.js evaluates ``getAt(n) = 0.282095 c0 + 0.488603 (c1 y + c2 z + c3 x) +
  1.092548 (c4 xy + c5 yz + c7 xz) + 0.315392 c6 (3 z^2 - 1) + 0.546274 c8 (x^2 - y^2)``
  (no Condon-Shortley phase, as ours) and ``getIrradianceAt(n)`` = E(n) (with pi; the
  Lambert BRDF's 1/pi is applied by the material).
- Filament ``cmgen --sh-shader`` ``sh.txt`` (pre-scaled): ``c_i = A_l / pi * k_i * L_lm``
  with ``k = (0.282095, 0.488603 x3, 1.092548, 1.092548, 0.315392, 1.092548, 0.546274)``,
  so Filament's shader polynomial ``c0 + c1 y + c2 z + c3 x + c4 yx + c5 yz +
  c6 (3z^2 - 1) + c7 zx + c8 (x^2 - y^2)`` gives ``E(n) / pi`` (the diffuse radiance for
  albedo 1). These match *default* cmgen (its horizontal mirroring on, as it ships) run
  with ``--sh-window=no`` (cmgen windows the SH by default): cmgen mirrors the
  environment when it loads it, which is how a right-handed +Y-up lat-long is seen from
  inside the sphere; ``--no-mirror`` gives the mirror image of these coefficients.
- glTF ``EXT_lights_image_based.irradianceCoefficients``: irradiance coefficients
  ``E_lm = A_l L_lm`` in the basis of the extension's reference implementation
  (Babylon.js ``SphericalHarmonics``), which carries the Condon-Shortley phase
  (``SH3ylmBasisConstants`` negative for L1-1, L11, L2-1, L21), so those four change
  sign; the loader divides by pi (``convertIrradianceToLambertianRadiance``).

Orientation. The coefficients describe the map *as this library reads it* (docs/conventions.md:
the centre column looks along +Z). three.js reads the same equirectangular file rotated
by 90 degrees about +Y (``equirectUv``: the centre column looks along +X), so a user who
loads the ``.hdr`` in a three.js scene and wants its LightProbe to agree needs the SH of
three.js's reading: pass ``convention="threejs"`` to :func:`irradiance_command` (the
``irradiance --convention threejs`` command), which reads a lat-long map with the named
convention of ``envmap_jax.maps.convert`` (as ``convert --convention`` does) before
projecting. Cube maps have no such ambiguity and ignore it.
"""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np

from ..maps import cubemap as _cube
from ..maps.convert import latlong_from_convention
from ..maps.cubemap import CubeMap
from ..maps.latlong import LatLong
from .irradiance import irradiance, irradiance_auto
from .sh import clamped_cosine_sh, sh_project

__all__ = [
    "sh_to_threejs",
    "sh_to_filament",
    "filament_sh_txt",
    "sh_to_gltf",
    "export_sh",
    "irradiance_command",
    "SH_NAMES",
]

SH_NAMES = ("L00", "L1-1", "L10", "L11", "L2-2", "L2-1", "L20", "L21", "L22")
_K_POLY = np.array(
    [
        0.5 * math.sqrt(1 / math.pi),
        0.5 * math.sqrt(3 / math.pi),
        0.5 * math.sqrt(3 / math.pi),
        0.5 * math.sqrt(3 / math.pi),
        0.5 * math.sqrt(15 / math.pi),
        0.5 * math.sqrt(15 / math.pi),
        0.25 * math.sqrt(5 / math.pi),
        0.5 * math.sqrt(15 / math.pi),
        0.25 * math.sqrt(15 / math.pi),
    ]
)
_BAND9 = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
_CONDON_SHORTLEY9 = np.array([1, -1, 1, -1, 1, -1, 1, -1, 1], np.float64)


def _first9(coeffs) -> np.ndarray:
    c = np.asarray(coeffs, np.float64)
    if c.ndim != 2 or c.shape[0] < 9:
        raise ValueError(f"need at least 9 SH coefficients (order 2) of shape (K, C); got {c.shape}")
    return c[:9]


def sh_to_threejs(coeffs) -> list[list[float]]:
    """three.js ``SphericalHarmonics3.coefficients`` (9 x C) from our radiance SH."""
    return _first9(coeffs).tolist()


def sh_to_filament(coeffs) -> list[list[float]]:
    """Filament cmgen pre-scaled irradiance SH (9 x C): shader polynomial gives E / pi."""
    a = np.array([clamped_cosine_sh(int(l)) for l in _BAND9])
    return (_first9(coeffs) * (a / math.pi * _K_POLY)[:, None]).tolist()


def filament_sh_txt(coeffs) -> str:
    """The text of cmgen's ``sh.txt``: one ``(r, g, b); // Llm, irradiance, pre-scaled base`` per line."""
    rows = sh_to_filament(coeffs)
    return "".join(
        "(" + ", ".join(f"{v:18.15f}" for v in row) + f"); // {name}, irradiance, pre-scaled base\n"
        for row, name in zip(rows, SH_NAMES)
    )


def sh_to_gltf(coeffs) -> list[list[float]]:
    """glTF ``EXT_lights_image_based`` ``irradianceCoefficients`` (9 x C, module doc)."""
    a = np.array([clamped_cosine_sh(int(l)) for l in _BAND9])
    return (_first9(coeffs) * (a * _CONDON_SHORTLEY9)[:, None]).tolist()


def export_sh(coeffs) -> dict:
    """All formats in one JSON-able dict (radiance SH of our basis included)."""
    c = _first9(coeffs)
    return {
        "basis": "real SH without Condon-Shortley phase, z polar, world frame +Y up right-handed; "
        "index l*l+l+m; E(n) = integral L max(0, n.w) dw (not divided by pi)",
        "order": [f"{n}" for n in SH_NAMES],
        "radiance_sh": c.tolist(),
        "threejs_SphericalHarmonics3": sh_to_threejs(c),
        "filament_sh_txt_prescaled": sh_to_filament(c),
        "filament_sh_txt": filament_sh_txt(c),
        "gltf_EXT_lights_image_based_irradianceCoefficients": sh_to_gltf(c),
    }


def irradiance_command(env, method: str = "auto", order: int | None = None, size: int = 32,
                       convention: str | None = None) -> tuple[CubeMap, dict]:
    """The work of ``envmap-jax irradiance ENV OUT [--method] [--order] [--size] [--sh-json F]
    [--convention NAME]``.

    ``convention``: read a ``LatLong`` as stored in that named convention (``"threejs"``,
    ``"blender"``, ... of ``envmap_jax.maps.convert``; module doc, Orientation) before
    anything is computed, so the map and the SH are those of that reading.

    ``env``: a CubeMap or LatLong. Returns the irradiance ``CubeMap`` of face ``size``
    (values ``E(n)``, not divided by pi) and a JSON-able dict: the method and its
    choice (for ``auto``: light count, order, estimated errors), and the order-2 SH of
    the map in three.js, Filament (pre-scaled) and glTF formats (:func:`export_sh`).
    """
    if size < 1:
        raise ValueError(f"--size must be a positive face size, not {size}")
    if convention is not None and isinstance(env, LatLong):
        # env holds the file's image in our reading; take that image as stored in `convention`.
        env = latlong_from_convention(env.image, convention)
    faces_dtype = jnp.float32
    normals = _cube.texel_directions(int(size), faces_dtype)
    info: dict = {"method": method, "size": int(size), "convention": convention or "openexr"}
    if method == "auto":
        kw = {} if order is None else {"orders": (int(order),)}
        model = irradiance_auto(env, **kw)
        e = model(normals)
        info.update(_jsonable(model.describe()))
    elif method in ("sh", "exact"):
        if method == "sh":
            info["order"] = 2 if order is None else int(order)
        e = irradiance(env, normals, method=method, order=order)
    else:
        raise ValueError(f"unknown irradiance method {method!r}; use auto, sh or exact")
    info["sh"] = export_sh(np.asarray(sh_project(env, 2)))
    return CubeMap(e), info


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        if obj and all(isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], str) for x in obj):
            return {k: _jsonable(v) for k, v in obj}
        return [_jsonable(x) for x in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def to_json(info: dict) -> str:
    """``json.dumps`` of a dict from :func:`irradiance_command`."""
    return json.dumps(_jsonable(info), indent=2)
