"""Shading: Fresnel terms (Schlick, exact dielectric, exact conductor with complex IOR per channel)
and the shading of a G-buffer under an environment map (mirror, diffuse, GGX glossy, plastic).

All functions take the cosine between the viewing direction and the (micro)surface normal,
``cos = n . v``, with leading batch dimensions, and broadcast it against per-channel
material parameters: ``cos`` of shape (...) is given a trailing channel axis, so that
``fresnel_conductor(cos (...), eta (3,), k (3,)) -> (..., 3)``. Values and gradients are
finite for every input (grazing ``cos = 0``, ``k = 0``, total internal reflection): square
roots go through :func:`safe_sqrt` and denominators are bounded away from zero.

Conductor presets (``CONDUCTOR_PRESETS``) are Mitsuba 3's built-in conductor materials
``"Cr"``, ``"Ag"``, ``"Al"``, ``"Au"`` as Mitsuba 3.9.1's ``scalar_rgb`` variant uses them
(its spectral ``data/ior/*.eta.spd / *.k.spd`` tables, from PBRT-v3 / Palik's Handbook of
Optical Constants, reduced to linear sRGB by Mitsuba; read back with
``mi.traverse(mi.load_dict({"type": "conductor", "material": "Cr"}))``), so that renders
compared against Mitsuba use the very same constants.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..maps.sphere import safe_sqrt

_DEN_MIN = 1e-12

# eta (real part) and k (extinction) of the complex index of refraction, linear sRGB channels.
CONDUCTOR_PRESETS: dict[str, dict[str, tuple[float, float, float]]] = {
    "chrome": {
        "eta": (4.3696675300598145, 2.9165053367614746, 1.6549046039581299),
        "k": (5.206546783447266, 4.231306076049805, 3.7546987533569336),
    },
    "silver": {
        "eta": (0.15527619421482086, 0.11672795563936234, 0.13838763535022736),
        "k": (4.828354358673096, 3.122222423553467, 2.1469011306762695),
    },
    "aluminium": {
        "eta": (1.6575008630752563, 0.8804047107696533, 0.521244466304779),
        "k": (9.223811149597168, 6.26950216293335, 4.8370041847229),
    },
    "gold": {
        "eta": (0.14303597807884216, 0.3753070831298828, 1.4420453310012817),
        "k": (3.982996940612793, 2.38555645942688, 1.6033592224121094),
    },
}
"""Complex IOR ``eta + i k`` per linear-sRGB channel (Mitsuba 3 presets Cr, Ag, Al, Au)."""

MITSUBA_CONDUCTOR_NAMES = {"chrome": "Cr", "silver": "Ag", "aluminium": "Al", "gold": "Au"}
"""Our preset name -> Mitsuba 3's ``conductor`` ``material`` name (same constants)."""


def _with_channels(cos, *params):
    """Broadcast ``cos`` (...) against per-channel params (C,) -> arrays of shape (..., C)."""
    cos = jnp.asarray(cos)
    params = [jnp.asarray(p, dtype=cos.dtype if jnp.issubdtype(cos.dtype, jnp.floating) else None) for p in params]
    if any(p.ndim > 0 for p in params):
        cos = cos[..., None]
    return (cos, *params)


def fresnel_schlick(cos: Float[Array, "..."], f0: Float[Array, "*C"]) -> Float[Array, "... *C"]:
    """Schlick's approximation ``F = f0 + (1 - f0) (1 - cos)^5``, ``cos`` clamped to [0, 1].

    ``f0`` is the reflectance at normal incidence: a scalar or per channel (C,).
    """
    cos, f0 = _with_channels(cos, f0)
    m = 1.0 - jnp.clip(cos, 0.0, 1.0)
    m2 = m * m
    return f0 + (1.0 - f0) * (m2 * m2 * m)


def fresnel_dielectric(cos: Float[Array, "..."], eta: Float[Array, "*C"]) -> Float[Array, "... *C"]:
    """Exact unpolarised Fresnel reflectance of a smooth dielectric interface.

    ``eta = n_t / n_i`` is the relative index (e.g. 1.5 for glass seen from air); ``cos``
    is measured on the incident side (``cos < 0`` means arriving from inside, where the
    relative index is ``1 / eta``, as in Mitsuba's ``fresnel``). With
    ``cos_t = sqrt(1 - (1 - cos^2) / eta^2)``,

        r_s = (cos - eta cos_t) / (cos + eta cos_t),  r_p = (eta cos - cos_t) / (eta cos + cos_t),
        F = (r_s^2 + r_p^2) / 2,

    and ``F = 1`` under total internal reflection.
    """
    cos, eta = _with_channels(cos, eta)
    inside = cos < 0
    eta_eff = jnp.where(inside, 1.0 / eta, eta)
    ci = jnp.abs(cos)
    sin2_t = (1.0 - ci * ci) / (eta_eff * eta_eff)
    tir = sin2_t >= 1.0
    ct = safe_sqrt(1.0 - sin2_t)
    rs = (ci - eta_eff * ct) / jnp.maximum(ci + eta_eff * ct, _DEN_MIN)
    rp = (eta_eff * ci - ct) / jnp.maximum(eta_eff * ci + ct, _DEN_MIN)
    return jnp.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


def fresnel_conductor(
    cos: Float[Array, "..."], eta: Float[Array, "*C"], k: Float[Array, "*C"]
) -> Float[Array, "... *C"]:
    """Exact unpolarised Fresnel reflectance of a conductor with complex index ``eta + i k``.

    The closed form of PBRT (3rd ed., 8.2.1) and Mitsuba's ``fresnel_conductor``: with
    ``c = cos`` (clamped to [0, 1]), ``s2 = 1 - c^2``, ``t0 = eta^2 - k^2 - s2``,
    ``|a^2 + b^2| = sqrt(t0^2 + 4 eta^2 k^2)``, ``a = sqrt((|a^2+b^2| + t0) / 2)``,

        R_s = (|a^2+b^2| + c^2 - 2 a c) / (|a^2+b^2| + c^2 + 2 a c),
        R_p = R_s (c^2 |a^2+b^2| + s2^2 - 2 a c s2) / (c^2 |a^2+b^2| + s2^2 + 2 a c s2),
        F = (R_s + R_p) / 2.

    ``k = 0`` reduces to :func:`fresnel_dielectric` (outside incidence). ``F -> 1`` at grazing.
    """
    cos, eta, k = _with_channels(cos, eta, k)
    c = jnp.clip(cos, 0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    eta2, k2 = eta * eta, k * k
    t0 = eta2 - k2 - s2
    a2pb2 = safe_sqrt(t0 * t0 + 4.0 * eta2 * k2)
    a = safe_sqrt(0.5 * (a2pb2 + t0))
    t1 = a2pb2 + c2
    t2 = 2.0 * c * a
    rs = (t1 - t2) / jnp.maximum(t1 + t2, _DEN_MIN)
    t3 = c2 * a2pb2 + s2 * s2
    t4 = t2 * s2
    rp = rs * (t3 - t4) / jnp.maximum(t3 + t4, _DEN_MIN)
    return 0.5 * (rp + rs)


def conductor_preset(name: str) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """``(eta, k)`` arrays of a preset in :data:`CONDUCTOR_PRESETS` (KeyError lists the names)."""
    try:
        p = CONDUCTOR_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown conductor {name!r}; presets are {sorted(CONDUCTOR_PRESETS)}") from None
    return jnp.asarray(p["eta"], jnp.float32), jnp.asarray(p["k"], jnp.float32)
