import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.maps import latlong as L
from envmap_jax.maps.latlong import LatLong


def _random_ll(h, w=None, seed=0):
    w = 2 * h if w is None else w
    return LatLong(jnp.asarray(np.random.default_rng(seed).uniform(0, 1, (h, w, 3)), jnp.float32))


def test_uv_matches_design_formula_and_axes():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1000, 3))
    u, v = (np.asarray(a) for a in L.dir_to_uv(jnp.asarray(d, jnp.float32)))
    n = d / np.linalg.norm(d, axis=1, keepdims=True)
    u_ref = np.mod(np.arctan2(n[:, 0], -n[:, 2]) / (2 * np.pi), 1.0)
    v_ref = np.arccos(n[:, 1]) / np.pi
    du = np.abs(u - u_ref)
    assert np.all(np.minimum(du, 1 - du) < 1e-6)
    np.testing.assert_allclose(v, v_ref, atol=1e-6)
    axes = jnp.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    u, v = L.dir_to_uv(axes)
    np.testing.assert_allclose(np.asarray(u)[:4], [0.5, 0.25, 0.0, 0.75], atol=1e-7)
    np.testing.assert_allclose(np.asarray(v), [0.5, 0.5, 0.5, 0.5, 0.0, 1.0], atol=1e-7)


def test_texel_centres_round_trip_and_lookup():
    env = _random_ll(6, 12)
    d = L.texel_directions(6, 12)
    u, v = L.dir_to_uv(d)
    jj, ii = np.meshgrid(np.arange(12), np.arange(6))
    np.testing.assert_allclose(np.asarray(u), (jj + 0.5) / 12, atol=1e-6)
    np.testing.assert_allclose(np.asarray(v), (ii + 0.5) / 6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(L.lookup_latlong(env, d, "nearest")), np.asarray(env.image))
    np.testing.assert_allclose(np.asarray(L.lookup_latlong(env, d)), np.asarray(env.image), atol=2e-6)


def test_solid_angles_sum_to_4pi():
    for h, w in ((1, 2), (5, 7), (512, 1024)):
        assert abs(L._solid_angles_np(h, w).sum() / (4 * np.pi) - 1) < 1e-12
    assert abs(float(L.texel_solid_angles(64).sum()) / (4 * np.pi) - 1) < 1e-6


def test_seam_is_continuous():
    env = _random_ll(8, seed=1)
    eps = 1e-5
    # the seam u = 0 is the -Z meridian; step across it in x at several heights
    ys = np.linspace(-0.9, 0.9, 9)
    a = np.stack([np.full_like(ys, eps), ys, -np.ones_like(ys)], axis=1)
    b = np.stack([np.full_like(ys, -eps), ys, -np.ones_like(ys)], axis=1)
    va = np.asarray(L.lookup_latlong(env, jnp.asarray(a, jnp.float32)))
    vb = np.asarray(L.lookup_latlong(env, jnp.asarray(b, jnp.float32)))
    assert np.abs(va - vb).max() < 1e-3
    # and the two seam columns themselves differ (so a missing wrap would be caught)
    img = np.asarray(env.image)
    assert np.abs(img[:, 0] - img[:, -1]).max() > 0.1


def test_pole_is_continuous_and_equals_row_mean():
    env = _random_ll(8, seed=2)
    img = np.asarray(env.image)
    phis = np.linspace(0, 2 * np.pi, 13)[:-1]
    for sgn, row in ((1.0, 0), (-1.0, -1)):
        eps = 1e-6
        d = np.stack([eps * np.cos(phis), sgn * np.ones_like(phis), eps * np.sin(phis)], axis=1)
        vals = np.asarray(L.lookup_latlong(env, jnp.asarray(d, jnp.float32)))
        np.testing.assert_allclose(vals, np.broadcast_to(img[row].mean(axis=0), vals.shape), atol=1e-4)


def test_gradients_finite_at_poles_seam_and_zero():
    env = _random_ll(8, seed=3)
    d = jnp.array([[0, 1.0, 0], [0, -1.0, 0], [0, 0, -1.0], [1e-9, 0.3, -1.0], [0, 0, 0], [1.0, 1.0, 1.0]])
    gd = jax.grad(lambda x: L.lookup_latlong(env, x).sum())(d)
    gm = jax.grad(lambda im: L.lookup_latlong(LatLong(im), d).sum())(env.image)
    assert np.all(np.isfinite(np.asarray(gd))) and np.all(np.isfinite(np.asarray(gm)))


def test_gradient_matches_finite_differences():
    env = _random_ll(8, seed=4)
    # midway between texel centres (texel borders) the bilinear lookup is smooth
    u = jnp.array([1, 5, 9, 14]) / 16.0
    v = jnp.array([2, 3, 5, 6]) / 8.0
    d = L.uv_to_dir(u, v)
    w = jnp.asarray(np.random.default_rng(5).normal(size=(4, 3)), jnp.float32)
    f = lambda x: jnp.sum(L.lookup_latlong(env, x) * w)
    g = np.asarray(jax.grad(f)(d))
    h = 1e-3
    for k in range(4):
        for a in range(3):
            e = np.zeros((4, 3), np.float32)
            e[k, a] = h
            fd = float((f(d + e) - f(d - e)) / (2 * h))
            assert abs(g[k, a] - fd) < 2e-2 * max(1.0, abs(fd)), (k, a, g[k, a], fd)


def test_bad_shape_and_filter():
    with pytest.raises(ValueError):
        LatLong(jnp.zeros((4, 8)))
    with pytest.raises(ValueError):
        L.lookup_latlong(_random_ll(2), jnp.ones((1, 3)), "bicubic")


def test_downsample_latlong_keeps_energy_exactly_and_checks_the_factor():
    from envmap_jax.maps import downsample_latlong
    from envmap_jax.maps.latlong import texel_solid_angles

    img = np.random.default_rng(3).uniform(0, 1, (16, 32, 3)).astype(np.float32)
    img[3, 5] = 3e5  # a sun keeps its power
    small = downsample_latlong(LatLong(jnp.asarray(img)), 4)
    assert small.image.shape == (4, 8, 3)
    e0 = np.einsum("ij,ijc->c", np.asarray(texel_solid_angles(16, 32), np.float64), img)
    e1 = np.einsum("ij,ijc->c", np.asarray(texel_solid_angles(4, 8), np.float64), np.asarray(small.image))
    np.testing.assert_allclose(e1, e0, rtol=1e-6)  # measured 4e-8
    # each parent is the row-weighted mean of its 16 children
    w = np.cos(np.pi * np.arange(17) / 16)
    wr = (w[:-1] - w[1:])[:4]
    ref = (img[:4, :4] * wr[:, None, None]).sum(axis=(0, 1)) / (4 * wr.sum())
    np.testing.assert_allclose(np.asarray(small.image[0, 0]), ref, rtol=1e-5)
    with pytest.raises(ValueError, match="multiples"):
        downsample_latlong(LatLong(jnp.asarray(img)), 3)
