"""A built-in procedural HDR environment: sky gradient, ground, a sun and coloured area lights.

The repository ships no third-party images, so the demo and most tests use this scene.
It is defined analytically (:func:`sky_radiance` gives L(w) for any direction) and
rasterised area-correctly (:func:`procedural_sky`): every texel holds the mean radiance
over its footprint (supersampled), and each compact disc source (sun, lamps) deposits
exactly its power ``L * Omega`` into the texels it covers, even when it is smaller than a
texel. The sun has the real sun's angular radius (0.2665 deg, Omega = 6.8e-5 sr) and a
radiance of 1e5 by default, so it carries most of the irradiance on a surface facing it,
as in real outdoor maps.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import cubemap as _cube
from . import latlong as _ll
from .sphere import safe_normalize

SUN_ANGULAR_RADIUS_DEG = 0.2665


class DiscLight(eqx.Module):
    """A disc source of uniform radiance seen from the centre: direction, angular radius, RGB."""

    direction: np.ndarray
    angular_radius_deg: float
    radiance: np.ndarray

    @property
    def solid_angle(self) -> float:
        return float(2.0 * np.pi * (1.0 - np.cos(np.deg2rad(self.angular_radius_deg))))

    @property
    def power(self) -> np.ndarray:
        """Radiance times solid angle (per channel), the irradiance it gives at normal incidence."""
        return np.asarray(self.radiance, np.float64) * self.solid_angle


class ProceduralSky(eqx.Module):
    """Parameters of the procedural scene (see module doc)."""

    zenith: np.ndarray
    horizon: np.ndarray
    ground: np.ndarray
    lights: tuple[DiscLight, ...]


def default_sky(sun_radiance: float = 1.0e5, sun_elevation_deg: float = 35.0, sun_azimuth_deg: float = 30.0) -> ProceduralSky:
    """The scene used by the demo: a clear sky, grey-brown ground, the sun and three lamps."""

    def d(elev, azim):
        e, a = np.deg2rad(elev), np.deg2rad(azim)
        return np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])

    sun = DiscLight(d(sun_elevation_deg, sun_azimuth_deg), SUN_ANGULAR_RADIUS_DEG, sun_radiance * np.array([1.0, 0.95, 0.85]))
    lamps = (
        DiscLight(d(15.0, -100.0), 6.0, np.array([40.0, 8.0, 4.0])),
        DiscLight(d(50.0, 160.0), 9.0, np.array([3.0, 10.0, 30.0])),
        DiscLight(d(5.0, -170.0), 4.0, np.array([12.0, 30.0, 6.0])),
    )
    return ProceduralSky(
        zenith=np.array([0.25, 0.45, 1.1]),
        horizon=np.array([1.1, 1.15, 1.25]),
        ground=np.array([0.22, 0.18, 0.14]),
        lights=(sun,) + lamps,
    )


def _background_np(sky: ProceduralSky, dirs: np.ndarray) -> np.ndarray:
    """Sky gradient and ground (no disc lights), float64, for unit directions (..., 3)."""
    y = dirs[..., 1:2]
    up = np.clip(y, 0.0, 1.0)
    t = np.sqrt(up)
    sky_col = sky.horizon * (1.0 - t) + sky.zenith * t
    # A soft 2-degree horizon transition keeps the map continuous (band-limited enough
    # for SH tests) while still being a sharp feature at map resolution.
    w = 0.5 * (1.0 + np.tanh(y / np.sin(np.deg2rad(1.0))))
    ground = sky.ground * (1.0 + 0.3 * np.clip(-y, 0.0, 1.0))
    return w * sky_col + (1.0 - w) * ground


def sky_radiance(sky: ProceduralSky, dirs: np.ndarray) -> np.ndarray:
    """L(w) of the scene for directions (..., 3) (any length), float64 numpy, discs included."""
    dirs = np.asarray(dirs, np.float64)
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-300)
    out = _background_np(sky, dirs)
    for light in sky.lights:
        inside = dirs @ np.asarray(light.direction) >= np.cos(np.deg2rad(light.angular_radius_deg))
        out = out + inside[..., None] * np.asarray(light.radiance)
    return out


def _rasterise(sky: ProceduralSky, centres: np.ndarray, subsample_dirs: np.ndarray, solid_angles: np.ndarray) -> np.ndarray:
    """Area-correct texel values: supersampled background plus power-exact disc lights.

    ``centres`` (N, 3) texel centres, ``subsample_dirs`` (N, K, 3), ``solid_angles`` (N,).
    """
    bg = _background_np(sky, subsample_dirs).mean(axis=1)
    n_texel = centres.shape[0]
    for light in sky.lights:
        cos_r = np.cos(np.deg2rad(light.angular_radius_deg))
        cover = (subsample_dirs @ np.asarray(light.direction) >= cos_r).mean(axis=1) * solid_angles
        if cover.sum() <= 0.0:
            # Smaller than the subsample spacing: put it all into the nearest texel.
            cover = np.zeros(n_texel)
            cover[np.argmax(centres @ np.asarray(light.direction))] = solid_angles[np.argmax(centres @ np.asarray(light.direction))]
        weight = cover / cover.sum()
        bg = bg + (weight / solid_angles)[:, None] * light.power[None, :]
    return bg


def _cube_subsamples(size: int, k: int) -> np.ndarray:
    offs = (np.arange(k) + 0.5) / k
    c = np.arange(size)
    # sub-texel positions in face coordinates [-1, 1]
    pos = ((c[:, None] + offs[None, :]) / size * 2.0 - 1.0).reshape(-1)
    tc, sc = np.meshgrid(pos, pos, indexing="ij")
    face = np.broadcast_to(np.arange(6)[:, None, None], (6,) + sc.shape)
    p = _cube.face_point(face, np.broadcast_to(sc, face.shape), np.broadcast_to(tc, face.shape), np)
    p = p / np.linalg.norm(p, axis=-1, keepdims=True)
    p = p.reshape(6, size, k, size, k, 3).transpose(0, 1, 3, 2, 4, 5)
    return p.reshape(6 * size * size, k * k, 3)


def _latlong_subsamples(height: int, width: int, k: int) -> np.ndarray:
    offs = (np.arange(k) + 0.5) / k
    v = ((np.arange(height)[:, None] + offs[None, :]) / height).reshape(-1)
    u = ((np.arange(width)[:, None] + offs[None, :]) / width).reshape(-1)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    p = _ll.uv_to_dir(uu, vv, xp=np).reshape(height, k, width, k, 3).transpose(0, 2, 1, 3, 4)
    return p.reshape(height * width, k * k, 3)


def procedural_sky(
    size: int = 64,
    kind: str = "cube",
    sky: ProceduralSky | None = None,
    supersample: int = 4,
    dtype=jnp.float32,
):
    """Rasterise the procedural scene as a ``CubeMap`` (face ``size``) or ``LatLong`` (height ``size``).

    Sub-pixel sampling uses ``supersample**2`` directions per texel, weighted equally
    (the solid-angle variation within a texel is second order).
    """
    sky = default_sky() if sky is None else sky
    if kind == "cube":
        centres = _cube.texel_grid64(size).reshape(-1, 3)
        sub = _cube_subsamples(size, supersample)
        omega = _cube.solid_angles64(size).reshape(-1)
        vals = _rasterise(sky, centres, sub, omega)
        return _cube.CubeMap(jnp.asarray(vals.reshape(6, size, size, 3), dtype))
    if kind == "latlong":
        h, w = size, 2 * size
        centres = _ll.texel_grid64(h, w).reshape(-1, 3)
        sub = _latlong_subsamples(h, w, supersample)
        omega = _ll.solid_angles64(h, w).reshape(-1)
        vals = _rasterise(sky, centres, sub, omega)
        return _ll.LatLong(jnp.asarray(vals.reshape(h, w, 3), dtype))
    raise ValueError(f"unknown kind {kind!r}; use 'cube' or 'latlong'")


def sun_direction(sky: ProceduralSky | None = None) -> np.ndarray:
    """Unit direction toward the brightest light of the scene (the sun)."""
    sky = default_sky() if sky is None else sky
    best = max(sky.lights, key=lambda l: float(np.sum(l.power)))
    return np.asarray(safe_normalize(jnp.asarray(best.direction)))
