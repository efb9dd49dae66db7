import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import envmap_jax as E
from envmap_jax.maps import cubemap as C
from envmap_jax.maps import latlong as L
from envmap_jax.maps import convert as V
from envmap_jax.maps.sphere import rotation_matrix

from conftest import data_path


def _energy(env):
    if isinstance(env, E.CubeMap):
        return np.sum(np.asarray(env.faces, np.float64) * C._solid_angles_np(env.size)[..., None], axis=(0, 1, 2))
    h, w = env.image.shape[:2]
    return np.sum(np.asarray(env.image, np.float64) * L._solid_angles_np(h, w)[..., None], axis=(0, 1))


def _smooth(d):
    """A smooth analytic radiance function of unit directions (N, 3) -> (N, 3)."""
    d = np.asarray(d, np.float64)
    return np.stack([1.5 + d[..., 0] + 0.3 * d[..., 1] * d[..., 2], 1.0 + 0.5 * d[..., 1] ** 2, 2.0 - d[..., 2] * 0.7], -1)


# ---- named conventions: each system's own pixel -> direction formula, written out here ----

def _dirs_openexr(u, v):  # Mitsuba 3 envmap / OpenEXR ImfEnvmap: centre +Z, +X at u = 1/4
    th, ph = np.pi * v, 2 * np.pi * u
    return np.stack([np.sin(th) * np.sin(ph), np.cos(th), -np.sin(th) * np.cos(ph)], -1)


def _dirs_usc(u, v):  # USC ICT probes: u in [0, 2], theta = pi (u - 1), phi = pi v
    uu = 2 * u
    th, ph = np.pi * (uu - 1), np.pi * v
    return np.stack([np.sin(ph) * np.sin(th), np.cos(ph), -np.sin(ph) * np.cos(th)], -1)


def _dirs_threejs(u, v):  # inverse of equirectUv: u = atan(z, x) / 2pi + 1/2, v_tex = asin(y) / pi + 1/2 (v_tex up)
    phi = 2 * np.pi * (u - 0.5)
    lat = np.pi * ((1 - v) - 0.5)
    return np.stack([np.cos(lat) * np.cos(phi), np.sin(lat), np.cos(lat) * np.sin(phi)], -1)


def _dirs_blender(u, v):  # Cycles equirectangular_to_direction (z-up), image v from the bottom
    vb = 1 - v
    phi, theta = -2 * np.pi * u + np.pi, -np.pi * vb + np.pi
    b = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return np.stack([b[..., 0], b[..., 2], -b[..., 1]], -1)  # Blender (x, y, z) = ours (x, -z, y)


def _dirs_py360(u, v):  # py360convert coor2uv + uv2unitxyz, its (x, y, z) read as ours
    lon = (u - 0.5) * 2 * np.pi
    lat = -(v - 0.5) * np.pi
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)


CONVENTIONS = {
    "openexr": _dirs_openexr,
    "mitsuba": _dirs_openexr,
    "skylibs": _dirs_usc,
    "nvdiffrec": _dirs_usc,
    "usc": _dirs_usc,
    "threejs": _dirs_threejs,
    "blender": _dirs_blender,
    "py360convert": _dirs_py360,
}


@pytest.mark.parametrize("name", sorted(CONVENTIONS))
def test_named_convention_against_its_formula(name):
    h, w = 16, 32
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    stored = _smooth(CONVENTIONS[name](u, v))  # an image as that system would store it
    ours = E.latlong_from_convention(jnp.asarray(stored, jnp.float32), name)
    expected = _smooth(np.asarray(L.texel_directions(h, w), np.float64))
    np.testing.assert_allclose(np.asarray(ours.image), expected, atol=1e-5)
    back = E.latlong_to_convention(ours, name)
    np.testing.assert_allclose(np.asarray(back), stored, atol=1e-5)
    # and (u, v) of a direction in that system
    d = CONVENTIONS[name](u, v).reshape(-1, 3)
    cu, cv = E.convention_uv(name, jnp.asarray(d, jnp.float32))
    du = np.abs(np.asarray(cu) - u.reshape(-1))
    assert np.all(np.minimum(du, 1 - du) < 1e-5)
    np.testing.assert_allclose(np.asarray(cv), v.reshape(-1), atol=1e-5)


def test_unknown_convention():
    with pytest.raises(ValueError, match="known"):
        E.latlong_from_convention(jnp.zeros((2, 4, 3)), "unity")


# ---- resampling ----

def _area_means_latlong(h, k=16, f=None):
    """float64 reference: the solid-angle mean of f (default _smooth) over every lat-long texel."""
    f = _smooth if f is None else f
    d = np.asarray(L._texel_grid_np(h * k, 2 * h * k))
    w = L._solid_angles_np(h * k, 2 * h * k)
    num = (f(d) * w[..., None]).reshape(h, k, 2 * h, k, 3).sum((1, 3))
    return num / w.reshape(h, k, 2 * h, k).sum((1, 3))[..., None]


def _area_means_cube(size, k=16):
    d = np.asarray(C._texel_grid_np(size * k))
    w = C._solid_angles_np(size * k)
    num = (_smooth(d) * w[..., None]).reshape(6, size, k, size, k, 3).sum((2, 4))
    return num / w.reshape(6, size, k, size, k).sum((2, 4))[..., None]


def test_smooth_round_trip_latlong_cube_latlong():
    # Resampling texel means through a bilinear interpolant: the mean error is second order
    # (measured 8.9e-4, 2.2e-4, 5.6e-5 at h = 32, 64, 128); the largest error sits at the
    # poles, where a lat-long texel's mean is not its centre value, and is first order
    # (8.5e-3, 4.3e-3, 2.2e-3).
    h = 64
    env = E.LatLong(jnp.asarray(_area_means_latlong(h), jnp.float32))
    cube = E.to_cube(env, 32)
    err = np.abs(np.asarray(cube.faces) - _area_means_cube(32))
    assert err.mean() < 3e-4 and err.max() < 5e-3, (err.mean(), err.max())
    back = E.to_latlong(cube, h)
    err = np.abs(np.asarray(back.image) - np.asarray(env.image))
    assert err.mean() < 1e-3 and err.max() < 1e-2, (err.mean(), err.max())
    # upsampling is bilinear: values at the fine texel centres interpolate the coarse map
    up = E.to_cube(cube, 128)
    np.testing.assert_allclose(np.asarray(up.faces), np.asarray(E.lookup(cube, C.texel_directions(128))), atol=1e-6)


def test_procedural_energy_is_exact_and_kept_by_conversion():
    sky = E.default_sky()
    cube = E.procedural_sky(32, "cube", sky=sky)
    ll = E.procedural_sky(32, "latlong", sky=sky)
    # reference: the background integrated on a fine float64 lat-long grid plus the exact light powers
    h = 2048
    d = np.asarray(L._texel_grid_np(h, 2 * h))
    from envmap_jax.maps.procedural import _background_np

    ref = (_background_np(sky, d) * L._solid_angles_np(h, 2 * h)[..., None]).sum((0, 1))
    ref = ref + sum(light.power for light in sky.lights)
    np.testing.assert_allclose(_energy(cube), ref, rtol=2e-3)
    np.testing.assert_allclose(_energy(ll), ref, rtol=2e-3)
    np.testing.assert_allclose(_energy(E.to_latlong(cube, 32)), ref, rtol=5e-3)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rooitou_park_1k.hdr", "studio_small_03_1k.hdr", "potsdamer_platz_1k.hdr"])
def test_energy_kept_latlong_cube_latlong_on_real_maps(name):
    import OpenImageIO as oiio

    path = data_path("envmaps", "polyhaven_1k", name)
    img = oiio.ImageInput.open(str(path)).read_image("float")[..., :3]
    env = E.LatLong(jnp.asarray(img))
    e0 = _energy(env)
    cube = E.to_cube(env, 256)  # matching resolution: texel spacing pi/512 both ways
    back = E.to_latlong(cube, 512)
    np.testing.assert_allclose(_energy(cube), e0, rtol=5e-3)
    np.testing.assert_allclose(_energy(back), e0, rtol=5e-3)


def test_probe_conversions_keep_the_map():
    h = 32
    env = E.LatLong(jnp.asarray(_smooth(np.asarray(L.texel_directions(h), np.float64)), jnp.float32))
    for to, n in ((E.to_mirrorball, 96), (E.to_angular, 96)):
        probe = to(env, n)
        back = E.to_latlong(probe, h)
        d = np.asarray(L.texel_directions(h))
        # the rim region of a probe (near -Z) is badly sampled; compare the front 3/4 of the sphere
        keep = d[..., 2] > -0.7
        err = np.abs(np.asarray(back.image) - np.asarray(env.image))[keep]
        assert err.max() < 3e-2, (to.__name__, err.max())
        np.testing.assert_allclose(_energy(back), _energy(env), rtol=2e-2)


@settings(max_examples=8, deadline=None)
@given(st.floats(-180, 180), st.floats(-90, 90), st.floats(-180, 180))
def test_rotation_property(yaw, pitch, roll):
    h = 32
    env = E.LatLong(jnp.asarray(_area_means_latlong(h, 8), jnp.float32))
    r = np.asarray(rotation_matrix(yaw, pitch, roll), np.float64)
    rot = E.rotate_env(env, r)
    # L_out(w) = L_in(R^T w); for row vectors R^T w is w @ R
    expected = _area_means_latlong(h, 8, f=lambda d: _smooth(d @ r))
    err = np.abs(np.asarray(rot.image) - expected)
    assert err.mean() < 2e-3 and err.max() < 1.5e-2, (err.mean(), err.max())
    np.testing.assert_allclose(_energy(rot), _energy(env), rtol=2e-3)


@pytest.mark.parametrize("yaw,pitch,roll", [(90.0, 0.0, 0.0), (-35.0, 60.0, 10.0)])
def test_rotation_round_trip(yaw, pitch, roll):
    env = E.procedural_sky(16, "cube")
    r = np.asarray(rotation_matrix(yaw, pitch, roll), np.float64)
    there = E.rotate_env(env, r)
    back = E.rotate_env(there, r.T)
    np.testing.assert_allclose(_energy(back), _energy(env), rtol=1e-2)
    # away from the sun and lamps (sharp features blur with each resampling) the map returns
    bright = np.asarray(env.faces).max(-1) > 5.0
    from scipy.ndimage import binary_dilation

    far = ~binary_dilation(bright, iterations=2)
    rel = np.abs(np.asarray(back.faces) - np.asarray(env.faces)) / np.asarray(env.faces)
    assert np.median(rel[far]) < 1e-2


def test_rotation_moves_the_radiance_centroid_by_r():
    cube = E.procedural_sky(16, "cube")
    r = np.asarray(rotation_matrix(90.0, 20.0, 0.0), np.float64)
    rot = E.rotate_env(cube, r)

    def centroid(c):  # first moment  sum Omega L(w) w  (luminance-weighted), rotates with the map
        lum = np.asarray(c.faces, np.float64).sum(-1) * C._solid_angles_np(c.size)
        return (lum[..., None] * np.asarray(C._texel_grid_np(c.size))).sum((0, 1, 2))

    m0, m1 = centroid(cube), centroid(rot)
    np.testing.assert_allclose(m1, r @ m0, atol=2e-2 * np.linalg.norm(m0))
    np.testing.assert_allclose(_energy(rot), _energy(cube), rtol=1e-2)


def test_convert_dispatch_and_errors():
    cube = E.procedural_sky(8, "cube")
    assert isinstance(E.convert(cube, "latlong"), E.LatLong)
    assert E.convert(cube, "latlong").height == 16
    assert isinstance(E.convert(cube, "mirrorball", 32), E.MirrorBall)
    with pytest.raises(ValueError):
        E.convert(cube, "octahedral")
    with pytest.raises(ValueError):
        E.to_cube(cube, 0)


def test_padded_cube_converts_like_its_cube():
    cube = E.procedural_sky(8, "cube")
    pc = E.pad_cube(cube)
    np.testing.assert_allclose(np.asarray(E.to_latlong(pc, 8).image), np.asarray(E.to_latlong(cube, 8).image), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(E.rotate_env(pc, yaw=30.0).faces), np.asarray(E.rotate_env(cube, yaw=30.0).faces),
                               rtol=1e-6)
