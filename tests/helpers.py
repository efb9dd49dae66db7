"""Shared test helpers (append-only: add new functions at the end, never edit existing ones).

Float64 numpy references of the map lookups, independent of the JAX code paths they
check (scripts/bench_lookup.py imports them too).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envmap_jax.inverse import ProbeData
from envmap_jax.inverse.model import ProbeView, SphereCircle, parse_ball
from envmap_jax.inverse.samples import ball_samples, render_samples
from envmap_jax.maps import cubemap as _cube
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax.testing.photos import sphere_outline


# OpenGL cube-map face table (docs/conventions.md): face -> (major axis, sign, sc, tc) with sc, tc
# given as (axis, sign) of the direction components.
_GL_TABLE = {
    0: (0, +1, (2, -1), (1, -1)),  # +X: sc = -z, tc = -y
    1: (0, -1, (2, +1), (1, -1)),  # -X: sc = +z, tc = -y
    2: (1, +1, (0, +1), (2, +1)),  # +Y: sc = +x, tc = +z
    3: (1, -1, (0, +1), (2, -1)),  # -Y: sc = +x, tc = -z
    4: (2, +1, (0, +1), (1, -1)),  # +Z: sc = +x, tc = -y
    5: (2, -1, (0, -1), (1, -1)),  # -Z: sc = -x, tc = -y
}


def np_face_coords(d, face):
    """(s, t) of directions ``d`` projected onto the plane of one given face (any dtype)."""
    axis, sign, (sa, ss), (ta, ts) = _GL_TABLE[face]
    ma = np.abs(d[..., axis])
    s = 0.5 * (ss * d[..., sa] / ma + 1.0)
    t = 0.5 * (ts * d[..., ta] / ma + 1.0)
    return s, t


def np_face_st(d):
    """Face index (largest |component|, ties X before Y before Z) and (s, t), in d's dtype."""
    a = np.abs(d)
    axis = np.argmax(a, axis=-1)  # first maximum: X before Y before Z
    positive = np.take_along_axis(d, axis[..., None], -1)[..., 0] >= 0
    face = 2 * axis + (~positive)
    s = np.empty(d.shape[:-1], d.dtype)
    t = np.empty(d.shape[:-1], d.dtype)
    for f in range(6):
        m = face == f
        s[m], t[m] = np_face_coords(d[m], f)
    return face, s, t


def np_face_dirs(size, face, dtype=np.float64):
    """Unit directions of the cell-centred texel grid of one face, (size, size, 3)."""
    c = (np.arange(size, dtype=dtype) + 0.5) / size * 2.0 - 1.0
    tc, sc = np.meshgrid(c, c, indexing="ij")
    axis, sign, (sa, ss), (ta, ts) = _GL_TABLE[face]
    d = np.zeros((size, size, 3), dtype)
    d[..., axis] = sign
    d[..., sa] = ss * sc
    d[..., ta] = ts * tc
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def np_cube_solid_angles(size):
    """Exact solid angles of the texels of one face (size, size), float64."""
    e = np.linspace(-1.0, 1.0, size + 1)

    def area(x, y):
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    x0, x1, y0, y1 = e[None, :-1], e[None, 1:], e[:-1, None], e[1:, None]
    return area(x1, y1) - area(x0, y1) - area(x1, y0) + area(x0, y0)


def np_padded_faces64(faces):
    """Seamless padded faces in float64, from the library's padding tables (same definition)."""
    size, chans = faces.shape[1], faces.shape[3]
    src, corners, corner_pos = _cube._pad_tables(size)
    flat = np.asarray(faces, np.float64).reshape(-1, chans)[src.reshape(-1)]
    flat[corner_pos] = flat[corners].mean(axis=1)
    return flat  # (6 (S+2)^2, C)


def np_cube_bilinear64(padded_flat, size, face, s, t):
    """Bilinear sample of padded flattened faces (as the library defines it), float64."""
    p = size + 2
    x = s * size + 0.5
    y = t * size + 0.5
    x0 = np.clip(np.floor(x), 0, size)
    y0 = np.clip(np.floor(y), 0, size)
    fx = np.clip(x - x0, 0.0, 1.0)[..., None]
    fy = np.clip(y - y0, 0.0, 1.0)[..., None]
    base = (face * p + y0.astype(np.int64)) * p + x0.astype(np.int64)
    v00, v01 = padded_flat[base], padded_flat[base + 1]
    v10, v11 = padded_flat[base + p], padded_flat[base + p + 1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    return top + fy * (bot - top)


def np_latlong_uv(d):
    """Our lat-long (u, v): u = atan2(x, -z) / 2pi mod 1, v = acos(y / |d|) / pi."""
    u = np.arctan2(d[..., 0], -d[..., 2]) / (2.0 * np.pi)
    u = np.where(u < 0, u + 1.0, u)
    v = np.arctan2(np.hypot(d[..., 0], d[..., 2]), d[..., 1]) / np.pi
    return u, v


def np_uv_to_dir(u, v):
    th, ph = np.pi * v, 2.0 * np.pi * u
    return np.stack([np.sin(th) * np.sin(ph), np.cos(th), -np.sin(th) * np.cos(ph)], axis=-1)


def np_latlong_bilinear64(img, d):
    """Bilinear lat-long lookup in float64: wraps in longitude; between the outer row
    centres and the poles it blends toward the pole value (the mean of the outer row)."""
    h, w, c = img.shape
    u, v = np_latlong_uv(np.asarray(d, np.float64))
    x = u * w - 0.5
    yr = v * h - 0.5
    y = np.where(yr < 0, 1.0 + 2.0 * yr, np.where(yr > h - 1, h + 2.0 * (yr - (h - 1)), yr + 1.0))
    x0 = np.floor(x)
    y0 = np.clip(np.floor(y), 0, h)
    fx = (x - x0)[..., None]
    fy = np.clip(y - y0, 0.0, 1.0)[..., None]
    x0 = x0.astype(np.int64) % w
    x1 = (x0 + 1) % w
    y0 = y0.astype(np.int64)
    y1 = np.minimum(y0 + 1, h + 1)
    padded = np.concatenate([img[:1].mean(axis=1, keepdims=True).repeat(w, 1), img,
                             img[-1:].mean(axis=1, keepdims=True).repeat(w, 1)], axis=0)
    a = padded[y0, x0] + fx * (padded[y0, x1] - padded[y0, x0])
    b = padded[y1, x0] + fx * (padded[y1, x1] - padded[y1, x0])
    return a + fy * (b - a)


def mitsuba_two_ball_photo(env_image, width: int = 256, height: int = 128, fov_deg: float = 12.4,
                           distance: float = 12.0, separation: float = 1.25, albedo: float = 0.18,
                           spp: int = 64, seed: int = 0):
    """A linear HDR photo (H, W, 3 float64), rendered by Mitsuba 3's path tracer, of a chrome
    ball (``conductor``, ``Cr``) at ``(-separation, 0, 0)`` and a diffuse ball of ``albedo``
    at ``(+separation, 0, 0)``, both of radius 1, under the lat-long ``env_image``; the
    pinhole camera sits at ``(0, 0, distance)`` looking at the origin (vertical fov
    ``fov_deg``, +Y up), so the camera frame is the world frame shifted. Returns the image
    and the two outlines ``(cx, cy, r)`` (chrome, grey) in pixels: the circle fitted to
    each ball's exact projected outline (an ellipse within a fraction of a pixel here)."""
    import mitsuba as mi

    from envmap_jax.testing.photos import mitsuba_envmap_image, mitsuba_variant

    mi.set_variant(mitsuba_variant())
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": float(fov_deg), "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, distance], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"},
                   "sampler": {"type": "multijitter", "sample_count": spp}},
        "chrome": {"type": "sphere", "center": [-separation, 0, 0], "radius": 1.0,
                   "bsdf": {"type": "conductor", "material": "Cr"}},
        "grey": {"type": "sphere", "center": [separation, 0, 0], "radius": 1.0,
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [albedo] * 3}}},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_image(np.asarray(env_image, np.float32)))},
    })
    img = np.array(mi.render(scene, spp=spp, seed=seed), np.float64)

    def circle(centre):
        pts = sphere_outline_px(centre, fov_deg, width, height)
        cx, cy = pts.mean(axis=0)
        return float(cx), float(cy), float(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy).mean())

    return img, circle([-separation, 0.0, -distance]), circle([separation, 0.0, -distance])


def sphere_outline_px(centre, fov_deg: float, width: int, height: int, n: int = 256) -> np.ndarray:
    """:func:`envmap_jax.testing.sphere_outline` (the exact outline of a unit sphere seen by a pinhole)."""
    return sphere_outline(centre, fov_deg, width, height, n)


def orthographic_probe_photo(sky, width: int, height: int, circle, *, ball="chrome", exposure: float = 1.0,
                             noise: float = 0.003, seed: int = 0, background: float = 0.05, supersample: int = 4):
    """An HDR photo (:class:`~envmap_jax.inverse.Photo`) of a smooth ball seen
    orthographically, outline ``circle = (cx, cy, r)`` pixels anywhere in a ``width`` x
    ``height`` frame, under the ANALYTIC procedural ``sky`` (float64
    :func:`~envmap_jax.maps.procedural.sky_radiance` at ``supersample^2`` sub-pixel
    mirror directions, the ball's Fresnel; no cube map in between), times ``exposure``,
    plus Gaussian noise of ``noise`` times the median pixel (the photo's sigma)."""
    from envmap_jax.inverse import ProbeView, SphereCircle, parse_ball, photo_from_array, sample_geometry
    from envmap_jax.maps.procedural import sky_radiance

    view = ProbeView(width, height, SphereCircle(*(float(v) for v in circle)), None)
    k = int(supersample)
    o = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(o, o)
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    geo = sample_geometry(view, jj[..., None] + ox.ravel(), ii[..., None] + oy.ravel())
    b = parse_ball(ball)
    rad = sky_radiance(sky, np.asarray(geo.dirs, np.float64)) * np.asarray(b.reflectance(geo.cos), np.float64)
    img = np.where(np.asarray(geo.hit)[..., None], rad, background).mean(axis=2) * exposure
    sigma = noise * float(np.median(img))
    img = img + sigma * np.random.default_rng(seed).standard_normal(img.shape)
    return photo_from_array(img.astype(np.float32), hdr=True, noise=sigma, source=f"orthographic sky {seed}")


def noisy_chrome_ball_data(noise: float, seed: int):
    """A 37^2 orthographic chrome-ball photo of the face-8 procedural sky, rendered by the
    fit's own model, with Gaussian noise of ``noise`` times the median pixel (its sigma):
    a :class:`~envmap_jax.inverse.ProbeData` small enough for whole solves in a test."""
    view = ProbeView(37, 37, SphereCircle(18.5, 18.5, 16.0), None)
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = np.asarray(render_samples(procedural_sky(8), smp), np.float64)
    sig = np.full_like(y, noise * np.median(y))
    yn = y + sig * np.random.default_rng(seed).standard_normal(y.shape)
    return ProbeData(smp, jnp.asarray(yn, jnp.float32), jnp.asarray(sig, jnp.float32), jnp.zeros(y.shape, bool))
