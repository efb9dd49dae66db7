"""Scenes with a sun for the glossy tests and benchmarks, and their Mitsuba 3 references.

Two maps (128 x 256 lat-long, both with a sun of >= 6e4 before area averaging):
``procedural`` (envmap_jax.maps.procedural, sun radiance 1e5 at 20 degrees elevation) and
``rooitou`` (../shared/data/envmaps/polyhaven_1k/rooitou_park_1k.hdr, area-averaged), each
turned so that the sun is in *front* of the ball (behind the camera, highlight near the
centre), *beside* it (90 degrees, highlight on the side) or *behind* it (the highlight at
the silhouette, where the surface itself no longer sees the sun).

Mitsuba 3 references (``roughconductor``, GGX, perfect reflector, multijitter) are slow on
two cores, so each is rendered once and cached as ``.npy`` under ``results/mitsuba_refs/``
(git-ignored), keyed by every parameter of the render.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "results" / "mitsuba_refs"
DATA = ROOT.parent / "shared" / "data"

SUN_PLACES = ("front", "beside", "behind")
_AZIMUTH = {"front": 0.0, "beside": 90.0, "behind": 180.0}
ELEVATION_DEG = 20.0


def procedural_sun_map(place: str, height: int = 128) -> np.ndarray:
    """The procedural scene (float64 (H, 2H, 3)) with its 1e5 sun at ``place``."""
    import envmap_jax.maps.procedural as pr

    sky = pr.default_sky(sun_radiance=1.0e5, sun_elevation_deg=ELEVATION_DEG, sun_azimuth_deg=_AZIMUTH[place])
    return np.asarray(pr.procedural_sky(height, "latlong", sky=sky).image, np.float64)


def area_average(img: np.ndarray, height: int) -> np.ndarray:
    """A lat-long image area-averaged (solid-angle weights per row) to ``height`` x ``2 height``, float64."""
    h, w = img.shape[:2]
    k = h // height
    theta_edges = np.pi * np.arange(h + 1) / h
    wrow = (np.cos(theta_edges[:-1]) - np.cos(theta_edges[1:]))[:, None, None]
    num = (img * wrow).reshape(height, k, w // k, k, 3).sum(axis=(1, 3))
    den = np.broadcast_to(wrow, (h, w, 1)).reshape(height, k, w // k, k, 1).sum(axis=(1, 3))
    return num / den


def rooitou_sun_map(place: str, height: int = 128) -> np.ndarray | None:
    """rooitou_park_1k.hdr area-averaged to (H, 2H), turned about +Y so its sun is at ``place``;
    None when the shared data are absent."""
    path = DATA / "envmaps" / "polyhaven_1k" / "rooitou_park_1k.hdr"
    if not path.exists():
        return None
    import OpenImageIO as oiio

    img = oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)[..., :3].astype(np.float64)
    img = area_average(img, height)
    lum = img @ np.array([0.2126, 0.7152, 0.0722])
    col = int(np.unravel_index(np.argmax(lum), lum.shape)[1])
    w = img.shape[1]
    # Column of azimuth a (our lat-long: u = atan2(x, -z) / 2 pi; the sun at azimuth a in
    # the procedural convention d = (cos e sin a, sin e, cos e cos a)).
    a = np.deg2rad(_AZIMUTH[place])
    u = (np.arctan2(np.sin(a), -np.cos(a)) / (2 * np.pi)) % 1.0
    target = int(np.floor(u * w))
    return np.roll(img, target - col, axis=1)


def sun_map(scene: str, place: str, height: int = 128) -> np.ndarray | None:
    return procedural_sun_map(place, height) if scene == "procedural" else rooitou_sun_map(place, height)


def mitsuba_reference(env_img: np.ndarray, roughness: float, size: int = 64, spp: int = 4096,
                      passes: int = 2) -> np.ndarray:
    """Mitsuba 3 render (float64 (size, size, 3)) of the unit GGX sphere (alpha = roughness^2,
    perfect reflector) under ``env_img``, cached on disk by a hash of every input."""
    key = hashlib.sha1()
    key.update(np.ascontiguousarray(env_img, np.float64).tobytes())
    key.update(json.dumps([float(roughness), int(size), int(spp), int(passes), "ggx-none-v1"]).encode())
    path = CACHE / f"{key.hexdigest()[:20]}.npy"
    if path.exists():
        return np.load(path)
    import test_render_mitsuba as mt

    bsdf = {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": float(roughness) ** 2,
            "sample_visible": True}
    scene = mt.mitsuba_scene(env_img, mt.sphere_shape(bsdf), mt.EYE, mt.TARGET, mt.UP, mt.FOV, size, size, spp)
    ref = mt.mitsuba_render(scene, spp, passes=passes)
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, ref)
    tmp.replace(path)
    return ref


def sphere_errors(img, ref, mask) -> tuple[float, float]:
    """Mean and 99th percentile over the sphere's pixels (and channels) of
    ``|img - ref| / max(|ref|, 1e-3 mean(ref))``."""
    img = np.asarray(img, np.float64)
    rel = np.abs(img - ref) / np.maximum(np.abs(ref), 1e-3 * ref.mean())
    vals = rel[mask]
    return float(vals.mean()), float(np.percentile(vals, 99))
