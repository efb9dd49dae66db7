"""Materials: one pytree (:class:`Material`) for every reflectance model, and the parser of
material strings used by ``render`` and the command line (``--material`` / ``--ball``).

Every numeric field is a JAX array, so images are differentiable in albedo, roughness and
the Fresnel parameters; ``kind`` and ``fresnel`` are static (they pick the code path).

Roughness is the *perceptual* roughness ``r`` in [0, 1] of Karis 2013 / Filament, the same
as ``envmap_jax.lighting.specular``: the GGX parameter (Walter et al. 2007; Mitsuba 3's
``alpha`` of ``roughconductor``) is ``alpha = r^2``. ``r = 0`` is a perfectly smooth surface.

Material strings (case-insensitive)::

    mirror                      perfect mirror, F = 1
    chrome | silver | aluminium | gold        smooth conductor presets (exact Fresnel)
    conductor:NAME[,R]      preset conductor, optionally rough (GGX roughness (alpha = r^2))
    conductor:ETA_R,ETA_G,ETA_B,K_R,K_G,K_B[,R]   explicit complex IOR
    schlick:F0[,R] | schlick:R,G,B[,R]        Schlick Fresnel with reflectance F0
    ggx:R                   rough perfect reflector (F = 1), GGX roughness (alpha = r^2)
    diffuse:A | diffuse:R,G,B   Lambertian with albedo A
    plastic:A[,R] | plastic:R,G,B[,R]   diffuse base under a dielectric coat (eta 1.5)
    dielectric:ETA[,R]      reflection of a black dielectric (refracted light absorbed)
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..errors import MaterialError
from .shading import CONDUCTOR_PRESETS

FRESNELS = ("none", "schlick", "dielectric", "conductor")

VALID_SPECS = (
    "mirror",
    "chrome",
    "silver",
    "aluminium",
    "gold",
    "conductor:NAME[,R]",
    "conductor:ETA_R,ETA_G,ETA_B,K_R,K_G,K_B[,R]",
    "schlick:F0[,R]",
    "ggx:R",
    "diffuse:A or diffuse:R,G,B",
    "plastic:A[,R] or plastic:R,G,B[,R]",
    "dielectric:ETA[,R]",
)

_PRESET_ALIASES = {"aluminum": "aluminium", "al": "aluminium", "cr": "chrome", "ag": "silver", "au": "gold"}


class Material(eqx.Module):
    """A surface reflectance model (see module doc for the string forms).

    ``kind``: ``"specular"`` (mirror or GGX lobe with a Fresnel term), ``"diffuse"`` or
    ``"plastic"`` (diffuse base + dielectric coat). ``fresnel``: ``"none"`` (F = 1),
    ``"schlick"`` (uses ``f0``), ``"dielectric"`` (uses ``eta``) or ``"conductor"``
    (``eta`` + i ``k``). ``albedo`` (3,) diffuse reflectance, ``roughness`` GGX roughness (alpha = r^2),
    ``tint`` (3,) a multiplier of the specular lobe (1 for physical materials).
    """

    kind: str = eqx.field(static=True)
    fresnel: str = eqx.field(static=True)
    albedo: Float[Array, "3"]
    roughness: Float[Array, ""]
    eta: Float[Array, "3"]
    k: Float[Array, "3"]
    f0: Float[Array, "3"]
    tint: Float[Array, "3"]
    name: str = eqx.field(static=True, default="")

    @property
    def is_smooth_specular(self) -> bool:
        return self.kind == "specular"


def _vec(x) -> jnp.ndarray:
    return jnp.broadcast_to(jnp.asarray(x, jnp.float32), (3,))


def make_material(
    kind: str = "specular",
    fresnel: str = "none",
    albedo=0.0,
    roughness=0.0,
    eta=1.5,
    k=0.0,
    f0=0.04,
    tint=1.0,
    name: str = "",
) -> Material:
    """Build a :class:`Material` from plain numbers (scalars broadcast to 3 channels)."""
    if kind not in ("specular", "diffuse", "plastic"):
        raise MaterialError(f"unknown material kind {kind!r}; use 'specular', 'diffuse' or 'plastic'")
    if fresnel not in FRESNELS:
        raise MaterialError(f"unknown Fresnel model {fresnel!r}; use one of {', '.join(FRESNELS)}")
    return Material(
        kind,
        fresnel,
        _vec(albedo),
        jnp.asarray(roughness, jnp.float32),
        _vec(eta),
        _vec(k),
        _vec(f0),
        _vec(tint),
        name,
    )


def mirror() -> Material:
    """A perfect mirror: ``L_o = L(reflect(-v, n))``."""
    return make_material("specular", "none", name="mirror")


def conductor(name_or_eta="chrome", k=None, roughness=0.0) -> Material:
    """A conductor from a preset name (chrome, silver, aluminium, gold) or explicit ``eta``, ``k``."""
    if isinstance(name_or_eta, str):
        key = _PRESET_ALIASES.get(name_or_eta.lower(), name_or_eta.lower())
        if key not in CONDUCTOR_PRESETS:
            raise MaterialError(
                f"unknown conductor {name_or_eta!r}; presets are {', '.join(sorted(CONDUCTOR_PRESETS))}"
            )
        p = CONDUCTOR_PRESETS[key]
        return make_material("specular", "conductor", eta=p["eta"], k=p["k"], roughness=roughness, name=key)
    if k is None:
        raise MaterialError("an explicit conductor needs both eta and k")
    return make_material("specular", "conductor", eta=name_or_eta, k=k, roughness=roughness, name="conductor")


def ggx(roughness=0.2, fresnel: str = "none", **kw) -> Material:
    """A rough specular reflector with GGX roughness (alpha = r^2) ``roughness`` (F = 1 unless ``fresnel`` given)."""
    return make_material("specular", fresnel, roughness=roughness, name="ggx", **kw)


def diffuse(albedo=0.8) -> Material:
    """A Lambertian surface: ``L_o = albedo E(n) / pi``."""
    return make_material("diffuse", "none", albedo=albedo, name="diffuse")


def plastic(albedo=0.5, roughness=0.0, eta=1.5) -> Material:
    """Diffuse base under a dielectric coat of index ``eta`` (coat GGX roughness (alpha = r^2) ``roughness``)."""
    return make_material("plastic", "dielectric", albedo=albedo, roughness=roughness, eta=eta, name="plastic")


def dielectric(eta=1.5, roughness=0.0) -> Material:
    """The reflection of a black dielectric (refracted light is absorbed): ``F_dielectric L(r)``."""
    return make_material("specular", "dielectric", eta=eta, roughness=roughness, name="dielectric")


def _numbers(spec: str, body: str) -> list[float]:
    try:
        vals = [float(x) for x in body.split(",") if x.strip() != ""]
    except ValueError:
        raise MaterialError(f"material {spec!r}: {body!r} is not a comma-separated list of numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise MaterialError(f"material {spec!r} has non-finite numbers")
    return vals


def _as_list(x):
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _check_unit(spec, what, vals):
    for v in vals:
        if not (0.0 <= v <= 1.0):
            raise MaterialError(f"material {spec!r}: {what} must lie in [0, 1]; got {v}")


def _colour_and_alpha(spec: str, vals: list[float], what: str):
    if len(vals) in (1, 2):
        colour, rest = vals[:1], vals[1:]
    elif len(vals) in (3, 4):
        colour, rest = vals[:3], vals[3:]
    else:
        raise MaterialError(f"material {spec!r}: expected {what} as 1 or 3 numbers, optionally followed by a roughness")
    _check_unit(spec, what, colour)
    alpha = rest[0] if rest else 0.0
    _check_unit(spec, "roughness", [alpha])
    return colour if len(colour) == 3 else colour[0], alpha


def parse_material(spec: str | Material) -> Material:
    """Parse a material string (module doc lists the forms); a :class:`Material` passes through.

    Raises :class:`MaterialError` naming the valid forms for anything else.
    """
    if isinstance(spec, Material):
        return spec
    if not isinstance(spec, str):
        raise MaterialError(f"a material must be a string or Material, not {type(spec).__name__}")
    s = spec.strip().lower()
    head, _, body = s.partition(":")
    head = head.strip()
    if head == "mirror" and not body:
        return mirror()
    if head in CONDUCTOR_PRESETS or head in _PRESET_ALIASES:
        alpha = _numbers(spec, body) if body else []
        if len(alpha) > 1:
            raise MaterialError(f"material {spec!r}: a preset takes at most one roughness")
        _check_unit(spec, "roughness", alpha)
        return conductor(head, roughness=alpha[0] if alpha else 0.0)
    if head == "conductor":
        parts = [p.strip() for p in body.split(",")] if body else []
        if not parts:
            raise MaterialError(f"material {spec!r}: name a preset ({', '.join(sorted(CONDUCTOR_PRESETS))}) or give eta and k")
        if parts[0] in CONDUCTOR_PRESETS or parts[0] in _PRESET_ALIASES:
            alpha = _numbers(spec, ",".join(parts[1:]))
            if len(alpha) > 1:
                raise MaterialError(f"material {spec!r}: a preset takes at most one roughness")
            _check_unit(spec, "roughness", alpha)
            return conductor(parts[0], roughness=alpha[0] if alpha else 0.0)
        vals = _numbers(spec, body)
        if len(vals) not in (6, 7) and len(vals) not in (2, 3):
            raise MaterialError(
                f"material {spec!r}: unknown conductor; use a preset ({', '.join(sorted(CONDUCTOR_PRESETS))}),"
                " eta,k, or eta_r,eta_g,eta_b,k_r,k_g,k_b with an optional roughness"
            )
        if len(vals) in (2, 3):
            eta, k, rest = vals[0], vals[1], vals[2:]
        else:
            eta, k, rest = vals[0:3], vals[3:6], vals[6:]
        alpha = rest[0] if rest else 0.0
        _check_unit(spec, "roughness", [alpha])
        if min(_as_list(eta)) <= 0 or min(_as_list(k)) < 0:
            raise MaterialError(f"material {spec!r}: eta must be positive and k non-negative")
        return conductor(eta, k, roughness=alpha)
    if head == "ggx":
        vals = _numbers(spec, body) if body else [0.2]
        if len(vals) != 1:
            raise MaterialError(f"material {spec!r}: ggx takes one roughness (GGX roughness (alpha = r^2)), e.g. ggx:0.2")
        _check_unit(spec, "roughness", vals)
        return ggx(vals[0])
    if head == "schlick":
        colour, alpha = _colour_and_alpha(spec, _numbers(spec, body), "F0")
        return make_material("specular", "schlick", f0=colour, roughness=alpha, name="schlick")
    if head == "diffuse":
        vals = _numbers(spec, body) if body else [0.8]
        if len(vals) not in (1, 3):
            raise MaterialError(f"material {spec!r}: diffuse takes an albedo as 1 or 3 numbers in [0, 1]")
        _check_unit(spec, "albedo", vals)
        return diffuse(vals if len(vals) == 3 else vals[0])
    if head == "plastic":
        vals = _numbers(spec, body) if body else [0.5]
        colour, alpha = _colour_and_alpha(spec, vals, "albedo")
        return plastic(colour, alpha)
    if head == "dielectric":
        vals = _numbers(spec, body) if body else [1.5]
        if len(vals) not in (1, 2) or vals[0] <= 0:
            raise MaterialError(f"material {spec!r}: dielectric takes a positive index of refraction and an optional roughness")
        alpha = vals[1] if len(vals) == 2 else 0.0
        _check_unit(spec, "roughness", [alpha])
        return dielectric(vals[0], alpha)
    raise MaterialError(f"unknown material {spec!r}; valid forms: {'; '.join(VALID_SPECS)}")
