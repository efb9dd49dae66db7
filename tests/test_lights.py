"""Lights: median-cut extraction finds a sun, energy is preserved, shading formulas.

References: the seed's B = sum max(0, d.n) i written out in numpy; a float64 brute-force
integral over a spherical cap for disc lights.
"""

import numpy as np
import jax
import jax.numpy as jnp

import envmap_jax.lighting as lt
from envmap_jax.maps import CubeMap, procedural_sky
from envmap_jax.maps import cubemap as cm
from envmap_jax.maps.sphere import fibonacci_sphere


def _sun_map(size=32, sun_texel=(2, 7, 11), radiance=3e5):
    d = cm.texel_grid64(size)
    sky = np.stack([0.5 + 0.3 * d[..., 1], 0.4 + 0.1 * d[..., 0], 0.3 + 0.05 * d[..., 2]], axis=-1)
    sky[sun_texel] = radiance
    return sky.astype(np.float32), d[sun_texel], radiance * cm.solid_angles64(size)[sun_texel]


def test_median_cut_finds_the_sun_and_preserves_energy():
    faces, sun_dir, sun_power = _sun_map()
    env = CubeMap(jnp.asarray(faces))
    lights = lt.extract_lights(env, 32)
    total = (faces.reshape(-1, 3).astype(np.float64) * cm.solid_angles64(32).reshape(-1, 1)).sum(0)
    np.testing.assert_allclose(np.asarray(lt.lights_power(lights)), total, rtol=1e-5)
    dirs = np.asarray(lights.directions)
    k = int(np.argmax(dirs @ sun_dir))
    texel_angle = 2 * np.arctan(1 / 32) * 0.5  # half a texel at the face centre, rad
    assert np.arccos(min(1.0, dirs[k] @ sun_dir)) < texel_angle
    assert abs(float(lights.intensities[k, 0]) / sun_power - 1) < 0.01


def test_shade_lights_is_the_seed_formula_and_lights_approximate_irradiance():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    i = rng.uniform(0.1, 2, size=(5, 3))
    n = fibonacci_sphere(200)
    ref = np.maximum(n @ d.T, 0) @ i
    got = lt.shade_lights(lt.Lights(jnp.asarray(d, jnp.float32), jnp.asarray(i, jnp.float32)), jnp.asarray(n, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-6)
    # 256 median-cut lights shade a sky + lamps map close to its exact irradiance.
    sky = procedural_sky(32)
    lights = lt.extract_lights(sky, 256)
    e_l = np.asarray(lt.shade_lights(lights, jnp.asarray(n, jnp.float32)))
    e_x = np.asarray(lt.irradiance_exact(sky, jnp.asarray(n, jnp.float32)))
    assert np.mean(np.abs(e_l - e_x) / e_x) < 0.01


def test_disc_light_matches_cap_integral():
    radius = np.deg2rad(12.0)
    d = np.array([0.0, 0.0, 1.0])
    # float64 brute force: uniform radiance over the cap, integral of max(0, n.w) dw.
    k = 600
    t = (np.arange(k) + 0.5) / k * radius
    p = (np.arange(2 * k) + 0.5) / (2 * k) * 2 * np.pi
    tt, pp = np.meshgrid(t, p, indexing="ij")
    w = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    dw = (np.sin(tt) * (radius / k) * (np.pi / k)).reshape(-1)
    omega = 2 * np.pi * (1 - np.cos(radius))
    angles = np.deg2rad([0.0, 30.0, 70.0, 85.0, 90.0, 95.0, 101.0, 120.0])
    normals = np.stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)], -1)
    ref = (np.maximum(normals @ w.T, 0) * dw).sum(1) / omega  # per unit power
    lights = lt.Lights(jnp.asarray([d], jnp.float32), jnp.ones((1, 1)), jnp.asarray([radius]))
    got = np.asarray(lt.shade_lights(lights, jnp.asarray(normals, jnp.float32)))[:, 0]
    np.testing.assert_allclose(got, ref, atol=2e-4)
    g = jax.grad(lambda n: lt.shade_lights(lights, n).sum())(jnp.asarray(normals, jnp.float32))
    assert np.isfinite(np.asarray(g)).all()


def test_extracted_intensities_are_differentiable():
    faces, _, _ = _sun_map(8, (2, 3, 3), 1e3)
    env = CubeMap(jnp.asarray(faces))
    lights = lt.extract_lights(env, 8)
    labels = lt.median_cut_regions(env, 8)
    labels_fixed = lambda f: lt.lights_power(lt.lights_from_regions(CubeMap(f), labels)).sum()  # noqa: E731
    g = jax.grad(labels_fixed)(jnp.asarray(faces))
    omega = cm.solid_angles64(8)[..., None]
    np.testing.assert_allclose(np.asarray(g), np.broadcast_to(omega, faces.shape), rtol=1e-5)
    assert lights.num_lights == 8
