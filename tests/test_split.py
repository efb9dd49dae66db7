"""Lights + residual split (lighting.split) and GGX shading of disc lights (lighting.split_specular)."""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import envmap_jax.maps.procedural as pr
from envmap_jax.lighting.lights import Lights, luminance
from envmap_jax.lighting.quadrature import env_texels
from envmap_jax.lighting.split import (
    core_clusters,
    find_light_clusters,
    footprint_lights,
    footprint_per_axis,
    pad_clusters,
    split_env,
    split_lights,
)
from envmap_jax.lighting.split_specular import LIGHT_CHUNK, cap_points, disc_point_count, prefilter_split, shade_lights_ggx
from envmap_jax.lighting.specular import lobe_width
from envmap_jax.maps.latlong import LatLong


@pytest.fixture(scope="module")
def sky():
    return pr.procedural_sky(64, "latlong")


def test_split_keeps_energy_and_finds_the_sun_as_one_disc(sky):
    split = split_env(sky)
    _, omega, values = env_texels(sky)
    _, _, res = env_texels(split.residual)
    total = np.asarray(values, np.float64).T @ omega
    parts = np.asarray(split.lights.intensities, np.float64).sum(0) + np.asarray(res, np.float64).T @ omega
    np.testing.assert_allclose(parts, total, rtol=2e-6)  # float32 texel sums; measured 3e-7
    assert np.all(np.asarray(res) >= 0.0) and np.all(np.asarray(split.lights.intensities) >= 0.0)
    sun = pr.default_sky().lights[0]
    d = np.asarray(split.lights.directions)
    j = int(np.argmax(d @ sun.direction))
    ang = np.degrees(np.arccos(np.clip(d[j] @ sun.direction, -1, 1)))
    assert ang < 0.5  # measured 0.03 deg (texel 2.8 deg)
    # The sun's power minus what stays under the threshold in its few texels.
    p = np.asarray(split.lights.intensities)[j]
    assert np.all(p <= sun.power * (1 + 1e-4)) and np.all(p >= 0.97 * sun.power)  # measured 0.9995
    info = split.clusters.describe()
    assert info["clusters_found"] >= 1 and not info["max_lights_reached"]
    # The residual is bounded by the threshold (in luminance).
    assert float(np.max(np.asarray(luminance(res)))) <= info["threshold"] * (1 + 1e-5)


def test_split_is_differentiable_in_the_map(sky):
    clusters = find_light_clusters(sky)
    idx = int(np.asarray(clusters.texels)[0])

    def f(img):
        s = split_lights(type(sky)(img), clusters)
        return jnp.sum(s.lights.intensities) + 0.5 * jnp.sum(s.residual.image ** 2) * 1e-6

    g = jax.jit(jax.grad(f))(sky.image)
    flat = np.asarray(g).reshape(-1, 3)
    eps = 1.0
    e = np.zeros(sky.image.size, np.float32)
    e[idx * 3 + 1] = eps
    e = e.reshape(sky.image.shape)
    fd = (f(sky.image + e) - f(sky.image - e)) / (2 * eps)
    np.testing.assert_allclose(flat[idx, 1], float(fd), rtol=2e-2)


def test_disc_points_integrate_the_ggx_lobe():
    """K stratified points over a 1-degree disc against 2048, and against the directional limit."""
    rng = np.random.default_rng(0)
    n = jnp.asarray(np.tile([0.0, 0.0, 1.0], (16, 1)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(16, 3)) * [0.3, 0.3, 0.1] + [0, 0, 1], jnp.float32)
    v = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    r_dir = 2.0 * v[:, 2:3] * n - v
    lights = Lights(jnp.asarray(r_dir[:1]), jnp.ones((1, 3)), jnp.asarray([np.radians(1.0)], jnp.float32))
    one = lambda c: jnp.ones(c.shape + (3,), c.dtype)
    for rough in (0.1, 0.3, 0.6):
        k = disc_point_count(np.radians(1.0), rough)
        fine = np.asarray(shade_lights_ggx(lights, n, v, rough, one, 2048))
        got = np.asarray(shade_lights_ggx(lights, n, v, rough, one, k))
        err = np.abs(got - fine).max() / fine.max()
        assert err < 0.02, (rough, k, err)  # measured 0.1-0.5 %
    # A tiny disc is a directional light: one point at the centre.
    small = Lights(lights.directions, lights.intensities, jnp.asarray([1e-5]))
    d1 = np.asarray(shade_lights_ggx(small, n, v, 0.3, one, 1))
    d64 = np.asarray(shade_lights_ggx(small, n, v, 0.3, one, 64))
    np.testing.assert_allclose(d1, d64, rtol=1e-3)
    u = cap_points(16)
    assert np.all((u[:, 0] > 0) & (u[:, 0] < 1))


def test_lights_below_the_horizon_reflect_nothing():
    n = jnp.asarray([[0.0, 0.0, 1.0]])
    v = jnp.asarray([[0.0, 0.0, 1.0]])
    one = lambda c: jnp.ones(c.shape + (3,), c.dtype)
    below = Lights(jnp.asarray([[0.0, 0.2, -0.98]]) / np.linalg.norm([0.0, 0.2, -0.98]), jnp.ones((1, 3)) * 1e5,
                   jnp.asarray([0.01]))
    assert float(jnp.max(shade_lights_ggx(below, n, v, 0.6, one, 16))) == 0.0


def test_footprint_lights_carry_the_disc_power(sky):
    clusters = find_light_clusters(sky)
    split = split_lights(sky, clusters)
    fp = footprint_lights(sky, clusters, per_axis=4)
    assert fp.num_lights == 16 * int(clusters.texels.shape[0])
    np.testing.assert_allclose(np.asarray(fp.intensities).sum(0), np.asarray(split.lights.intensities).sum(0),
                               rtol=1e-5)
    # Every point lies within two texels (5.6 deg here) of its light's direction.
    d = np.asarray(split.lights.directions)[np.repeat(np.asarray(clusters.labels), 16)]
    ang = np.degrees(np.arccos(np.clip(np.sum(np.asarray(fp.directions) * d, -1), -1, 1)))
    assert ang.max() < 2 * 180.0 / 64 + max(np.degrees(np.asarray(split.lights.angular_radius)))


def _glow_sky(height: int = 128) -> LatLong:
    """The procedural sky with a wide faint glow around its sun (radiance 6 over 5 degrees: above
    the light threshold, ~4, but far below the sun's texels, ~1e4)."""
    sky = pr.procedural_sky(height, "latlong")
    d = np.asarray(env_texels(sky)[0]).reshape(height, 2 * height, 3)
    sun = pr.default_sky().lights[0].direction
    ang = np.degrees(np.arccos(np.clip(d @ sun, -1.0, 1.0)))
    img = np.asarray(sky.image).copy()
    img += np.where(ang < 5.0, 6.0, 0.0)[..., None]
    return LatLong(jnp.asarray(img, jnp.float32))


def test_core_clusters_return_the_glow_to_the_residual_and_keep_energy():
    env = _glow_sky()
    clusters = find_light_clusters(env)
    core = core_clusters(env, clusters, 1e-3)
    n_core = int(core.texels.shape[0])
    assert n_core < int(clusters.texels.shape[0])  # the glow's texels left
    before = np.bincount(np.asarray(clusters.labels), minlength=clusters.num_lights)
    after = np.bincount(np.asarray(core.labels), minlength=clusters.num_lights)
    # The sun (the most powerful light, label 0) keeps its own texel or two (measured 1 of 49);
    # the other lights' texels are all within 1e-3 of their own peaks' excess and stay.
    assert 1 <= after[0] <= 4 and before[0] >= 20, (before, after)
    np.testing.assert_array_equal(after[1:], before[1:])
    assert core.num_lights == clusters.num_lights and core.threshold == clusters.threshold
    split = split_lights(env, core)
    _, omega, values = env_texels(env)
    _, _, res = env_texels(split.residual)
    total = np.asarray(values, np.float64).T @ omega
    parts = np.asarray(split.lights.intensities, np.float64).sum(0) + np.asarray(res, np.float64).T @ omega
    np.testing.assert_allclose(parts, total, rtol=2e-6)
    # The sun's power stays in the lights: the glow's excess is what moves (under 1 % here).
    full = split_lights(env, clusters)
    kept = float(np.asarray(split.lights.intensities).sum()) / float(np.asarray(full.lights.intensities).sum())
    assert 0.9 < kept <= 1.0 + 1e-6, kept
    assert dict(core.report)["core_texels"] == n_core


def test_footprint_points_follow_the_lobe_and_texel():
    # 0.35-degree texels (a 512-row map) under a 0.74-degree lobe: one point per texel; 1.4-degree
    # texels: four per axis (the tent's shape is inside the lobe); never more than four.
    assert footprint_per_axis(512, np.radians(0.74)) == 1
    assert footprint_per_axis(128, np.radians(0.74)) == 4
    assert footprint_per_axis(64, np.radians(0.01)) == 4
    assert footprint_per_axis(128, np.radians(2.0)) == 2


def test_many_lights_are_shaded_in_chunks_exactly():
    """Past LIGHT_CHUNK lights the shading scans over chunks; it sums the same terms."""
    rng = np.random.default_rng(3)
    j = 3 * LIGHT_CHUNK + 5
    d = rng.normal(size=(j, 3)) + [0.0, 0.0, 2.0]
    lights = Lights(jnp.asarray(d / np.linalg.norm(d, axis=-1, keepdims=True), jnp.float32),
                    jnp.asarray(rng.uniform(0.5, 2.0, (j, 3)), jnp.float32), jnp.zeros((j,), jnp.float32))
    n = rng.normal(size=(40, 3)) * [0.3, 0.3, 0.1] + [0, 0, 1]
    n = jnp.asarray(n / np.linalg.norm(n, axis=-1, keepdims=True), jnp.float32)
    v = jnp.asarray(np.tile([0.0, 0.0, 1.0], (40, 1)), jnp.float32)
    one = lambda c: jnp.ones(c.shape + (3,), c.dtype)
    shade = jax.jit(lambda ls: shade_lights_ggx(ls, n, v, 0.3, one, 1))  # one compile per light count
    got = np.asarray(shade(lights), np.float64)
    ref = sum(np.asarray(shade(Lights(lights.directions[i:i + 1], lights.intensities[i:i + 1],
                                      lights.angular_radius[i:i + 1])), np.float64) for i in range(j))
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-7 * float(np.max(ref)))


def test_a_narrow_lobe_shades_only_the_lights_core():
    """r = 0.1 under a sun with a wide glow: footprint points for the core only, not the glow."""
    env = _glow_sky(128)
    pre = prefilter_split(env, 0.1)
    info = pre.describe()
    assert pre.shading_lights is not None
    per_axis = footprint_per_axis(128, lobe_width(0.1))
    assert pre.lights.num_lights == info["core_texels"] * per_axis ** 2
    assert info["core_texels"] <= int(find_light_clusters(env).texels.shape[0]) - 40  # the glow's 48 texels left


def test_padded_clusters_split_as_the_clusters_do():
    # pad_clusters lets clusters of one map share one compiled split: the padding entries
    # (texel 0, label num_lights) must add no light and take nothing from the residual.
    env = _glow_sky(64)
    clusters = find_light_clusters(env)
    core = core_clusters(env, clusters, 1e-3)
    assert int(core.texels.shape[0]) < int(clusters.texels.shape[0])
    a = split_lights(env, core)
    b = split_lights(env, pad_clusters(core, int(clusters.texels.shape[0])))
    for x, y in ((a.lights.intensities, b.lights.intensities), (a.lights.directions, b.lights.directions),
                 (a.lights.angular_radius, b.lights.angular_radius), (a.residual.image, b.residual.image)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="cannot pad"):
        pad_clusters(clusters, 3)
