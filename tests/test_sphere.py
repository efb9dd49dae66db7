import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from envmap_jax.maps import sphere as S


def test_safe_normalize_values_and_zero():
    v = jnp.array([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0], [1e-20, 0.0, 0.0], [-2.0, 2.0, 1.0]])
    n = np.asarray(S.safe_normalize(v))
    np.testing.assert_allclose(n[0], [0.6, 0.0, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(n[1], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=1e-6)


def test_safe_functions_have_finite_gradients_at_zero():
    z = jnp.zeros(3)
    for f in (
        lambda v: S.safe_normalize(v).sum(),
        lambda v: S.safe_norm(v),
        lambda v: S.safe_atan2(v[0], v[1]),
        lambda v: S.safe_sqrt(v[0]),
    ):
        g = jax.grad(f)(z)
        assert np.all(np.isfinite(np.asarray(g)))


def test_safe_normalize_gradient_matches_finite_differences():
    v = jnp.array([0.3, -1.2, 0.7])
    w = jnp.array([0.2, 0.5, -0.9])
    f = lambda x: jnp.dot(S.safe_normalize(x), w)
    g = np.asarray(jax.grad(f)(v))
    h = 1e-3
    fd = np.array([(f(v + h * e) - f(v - h * e)) / (2 * h) for e in np.eye(3, dtype=np.float32)])
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-4)


def test_reflect_is_glsl_reflect():
    i = np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    n = np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(S.reflect(jnp.asarray(i), jnp.asarray(n)), [1 / np.sqrt(2), 1 / np.sqrt(2), 0.0], atol=1e-7)
    # mirror direction for a viewer along the normal is the normal itself
    np.testing.assert_allclose(S.reflect(-jnp.asarray(n), jnp.asarray(n)), n, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_frame_is_orthonormal_and_right_handed(x, y, z):
    v = np.array([x, y, z])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, -1.0])
    n = jnp.asarray(v / np.linalg.norm(v), jnp.float32)
    t, b = S.frame(n)
    m = np.stack([np.asarray(t), np.asarray(b), np.asarray(n)])
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(np.cross(m[0], m[1]), m[2], atol=1e-5)


def test_rotation_matrix_axes():
    r = np.asarray(S.rotation_matrix(90.0, 0.0, 0.0))
    # yaw +90 about +Y takes +Z to +X (counter-clockwise seen from above)
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-6)
    r = np.asarray(S.rotation_matrix(0.0, 90.0, 0.0))
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-6)
    r = np.asarray(S.rotation_matrix(0.0, 0.0, 90.0))
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    r = np.asarray(S.rotation_matrix(33.0, -71.0, 12.0))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    assert np.isclose(np.linalg.det(r), 1.0, atol=1e-6)


def test_fibonacci_sphere_is_uniform():
    d = S.fibonacci_sphere(20000)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=1e-3)
    # second moments of a uniform distribution are I/3
    np.testing.assert_allclose(d.T @ d / len(d), np.eye(3) / 3, atol=1e-3)


def test_safe_atan2_matches_numpy_in_every_octant():
    rng = np.random.default_rng(3)
    y = np.concatenate([rng.normal(size=20000), [0.0, 0.0, 1.0, -1.0, 1.0, -1.0, 3.0, -2.0, 1e-30, 5.0]])
    x = np.concatenate([rng.normal(size=20000), [1.0, -1.0, 0.0, 0.0, 1.0, -1.0, -3.0, 2.0, 1.0, -1e-30]])
    got = np.asarray(S.safe_atan2(jnp.asarray(y, jnp.float32), jnp.asarray(x, jnp.float32)), np.float64)
    ref = np.arctan2(y.astype(np.float32).astype(np.float64), x.astype(np.float32).astype(np.float64))
    diff = np.abs(got - ref)
    diff = np.minimum(diff, 2 * np.pi - diff)  # -pi and pi are the same angle
    assert diff.max() < 3e-7, diff.max()
    assert float(S.safe_atan2(jnp.float32(0.0), jnp.float32(0.0))) == 0.0
    g = jax.grad(lambda v: S.safe_atan2(v[0], v[1]))(jnp.array([0.3, -0.8]))
    # d atan2(y, x) = (x dy - y dx) / (x^2 + y^2)
    np.testing.assert_allclose(np.asarray(g), np.array([-0.8, -0.3]) / 0.73, rtol=1e-5)


def test_safe_atan2_gradient_on_the_diagonals():
    # |x| = |y| is where octant reductions switch branches; the gradient must stay exact
    for y, x in ((1.0, 1.0), (1.0, -1.0), (-0.7, -0.7), (0.5, -0.5)):
        g = np.asarray(jax.grad(lambda v: S.safe_atan2(v[0], v[1]))(jnp.array([y, x])))
        np.testing.assert_allclose(g, np.array([x, -y]) / (x * x + y * y), rtol=1e-5)
