"""``lookup`` on every map type: shapes checked, gradients at tiny directions and at the
lat-long poles (issue 14, items 3 and 4), against float64 references (tests/helpers.py)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import ShapeError
from envmap_jax.maps import Angular, CubeMap, LatLong, MirrorBall, lookup, lookup_lod, mipmap, pad_cube

from helpers import np_cube_bilinear64, np_face_st, np_latlong_bilinear64, np_padded_faces64

RNG = np.random.default_rng(7)
FACES = RNG.uniform(0.1, 2.0, (6, 8, 8, 3)).astype(np.float32)
IMAGE = RNG.uniform(0.1, 2.0, (8, 16, 3)).astype(np.float32)


def _maps():
    cube = CubeMap(jnp.asarray(FACES))
    return {
        "cube": cube,
        "padded": pad_cube(cube),
        "latlong": LatLong(jnp.asarray(IMAGE)),
        "mirrorball": MirrorBall(jnp.asarray(FACES[0])),
        "angular": Angular(jnp.asarray(FACES[1])),
        "mip": mipmap(cube),
    }


@pytest.mark.parametrize("shape", [(2, 2), (2, 1), (2, 4), (), (5, 0)])
def test_wrong_direction_shapes_are_refused_naming_the_shape(shape):
    # Before: lookup(cube, jnp.ones((2, 2))) returned shape (2, 3) (JAX clamps d[..., 2]).
    for name, env in _maps().items():
        with pytest.raises(ShapeError, match=r"\(\.\.\., 3\).*" + re_shape(shape)):
            lookup(env, jnp.ones(shape))
    with pytest.raises(ShapeError):
        lookup_lod(_maps()["mip"], jnp.ones((3, 2)), 0.5)


def re_shape(shape):
    return r"\(" + r", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + r"\)"


def _fd64(f, d, h):
    """float64 central differences of a scalar function of a 3-vector."""
    d = np.asarray(d, np.float64)
    return np.array([(f(d + h * e) - f(d - h * e)) / (2 * h) for e in np.eye(3)])


def test_cube_gradient_at_a_direction_of_length_1e30_is_exact():
    # Before: one component was NaN (1 / ma^2 overflows in the division's derivative).
    cube = CubeMap(jnp.asarray(FACES))
    padded = np_padded_faces64(FACES)
    cot = np.array([0.3, -1.0, 0.6])

    def ref(d):
        face, s, t = np_face_st(d[None])
        return float(np_cube_bilinear64(padded, 8, face, s, t)[0] @ cot)

    grad = jax.jit(jax.grad(lambda d: lookup(cube, d) @ jnp.asarray(cot, jnp.float32)))
    for d in ([0.31, -0.47, 0.83], [0.9, 0.23, -0.35], [-0.21, 0.71, 0.13]):  # off texel centres (kinks)
        d = np.asarray(d, np.float32)
        g1 = np.asarray(grad(jnp.asarray(d)))
        np.testing.assert_allclose(g1, _fd64(ref, d, 1e-6), rtol=2e-3, atol=2e-4)  # measured 4e-6
        for scale in (1e-30, 1e-20, 1e20):
            gs = np.asarray(grad(jnp.asarray(d * np.float32(scale))))
            assert np.all(np.isfinite(gs))
            # The lookup is scale invariant, so grad(c d) = grad(d) / c exactly.
            np.testing.assert_allclose(gs * scale, g1, rtol=1e-5, atol=1e-6 * np.abs(g1).max())


@functools.lru_cache(maxsize=None)
def _pole_grad():
    return jax.jit(jax.grad(lambda e, d, c: lookup(e, d) @ c, argnums=1))


@pytest.mark.parametrize("pole", [(0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 2.5, 0.0), (0.0, -0.5, 0.0)])
def test_latlong_gradient_at_the_poles_is_the_central_difference_limit(pole):
    # Before: jax.grad gave (0, 0, 0) at the poles; float64 central differences do not.
    env = LatLong(jnp.asarray(IMAGE))
    img64 = IMAGE.astype(np.float64)
    cot = np.array([0.5, 1.0, -0.7])
    g = np.asarray(_pole_grad()(env, jnp.asarray(pole, jnp.float32), jnp.asarray(cot, jnp.float32)))
    fd = _fd64(lambda d: float(np_latlong_bilinear64(img64, d[None])[0] @ cot), pole, 1e-7)
    assert np.abs(fd[[0, 2]]).max() > 0.05  # the test map has a real slope across the pole
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-5)  # measured 1e-6


def test_latlong_gradient_near_the_pole_matches_finite_differences():
    # Just off the pole the lookup is differentiable; float64 steps much smaller than the
    # distance to the pole.
    env = LatLong(jnp.asarray(IMAGE))
    img64 = IMAGE.astype(np.float64)
    cot = np.array([0.5, 1.0, -0.7])
    grad = lambda d: _pole_grad()(env, d, jnp.asarray(cot, jnp.float32))  # noqa: E731
    for d in ([0.01, 1.0, 0.02], [-0.03, -1.0, 0.01], [1e-3, 1.0, -2e-3]):
        g = np.asarray(grad(jnp.asarray(d, jnp.float32)))
        fd = _fd64(lambda q: float(np_latlong_bilinear64(img64, q[None])[0] @ cot), d, 1e-7)
        np.testing.assert_allclose(g, fd, rtol=2e-3, atol=2e-3 * np.abs(fd).max())  # measured 3e-5


# Finiteness on zero, denormal, tiny and huge directions for every map type: tests/test_fuzz_maps.py.


def test_prepared_maps_look_up_like_the_plain_ones_in_value_and_gradient():
    from envmap_jax.maps import prepare

    d = jnp.asarray(np.random.default_rng(2).normal(size=(64, 3)), jnp.float32).at[0].set(jnp.array([0.0, 1.0, 0.0]))
    cot = jnp.asarray(np.random.default_rng(3).normal(size=(64, 3)), jnp.float32)
    look = jax.jit(lookup, static_argnums=2)
    grad = jax.jit(jax.grad(lambda e, q: jnp.vdot(lookup(e, q), cot), argnums=1))
    for env in (CubeMap(jnp.asarray(FACES)), LatLong(jnp.asarray(IMAGE))):
        prepared = jax.jit(prepare)(env)
        assert type(prepared).__name__ == ("PaddedCube" if isinstance(env, CubeMap) else "PaddedLatLong")
        np.testing.assert_array_equal(np.asarray(prepared.faces if isinstance(env, CubeMap) else prepared.image),
                                      FACES if isinstance(env, CubeMap) else IMAGE)
        for filt in ("nearest", "bilinear"):
            np.testing.assert_allclose(np.asarray(look(prepared, d, filt)), np.asarray(look(env, d, filt)), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(grad(prepared, d)), np.asarray(grad(env, d)), rtol=1e-5, atol=1e-6)


def test_lookups_and_conversions_make_no_host_transfers():
    # GPU-ready hot paths (issue 15): once compiled, a lookup, its gradients and the
    # conversions run on device data without any implicit host <-> device copy.
    from envmap_jax.maps import to_cube, to_latlong, to_mirrorball

    cube = CubeMap(jax.device_put(FACES))
    ll = LatLong(jax.device_put(IMAGE))
    d = jax.device_put(np.random.default_rng(5).normal(size=(50, 3)).astype(np.float32))
    f = jax.jit(lambda e, q: lookup(e, q))
    g = jax.jit(jax.grad(lambda e, q: lookup(e, q).sum(), argnums=(0, 1)))
    convs = (lambda: to_cube(ll, 4).faces, lambda: to_latlong(cube, 4).image, lambda: to_mirrorball(ll, 6).image)
    for e in (cube, ll):  # compile first (constants may be copied then)
        f(e, d), g(e, d)
    for c in convs:
        c()
    with jax.transfer_guard("disallow"):
        for e in (cube, ll):
            jax.block_until_ready((f(e, d), g(e, d)))
        for c in convs:
            jax.block_until_ready(c())
