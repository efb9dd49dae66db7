import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from envmap_jax.maps import probe_maps as P


def test_mirrorball_reference_points():
    # centre reflects the view direction back (+Z); (a, b) = (1/sqrt2, 0): normal at 45 deg -> +X
    d = P.mirrorball_ab_to_dir(jnp.array([0.0, 2**-0.5, 0.0, 1.0]), jnp.array([0.0, 0.0, 2**-0.5, 0.0]))
    np.testing.assert_allclose(np.asarray(d), [[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1]], atol=1e-6)


def test_mirrorball_matches_reflection_formula():
    rng = np.random.default_rng(0)
    ab = rng.uniform(-0.7, 0.7, size=(500, 2))
    n = np.concatenate([ab, np.sqrt(1 - (ab**2).sum(1, keepdims=True))], axis=1)
    v = np.array([0, 0, 1.0])
    r_ref = 2 * (n @ v)[:, None] * n - v
    r = P.mirrorball_ab_to_dir(jnp.asarray(ab[:, 0], jnp.float32), jnp.asarray(ab[:, 1], jnp.float32))
    np.testing.assert_allclose(np.asarray(r), r_ref, atol=1e-6)


def test_angular_reference_points():
    d = P.angular_ab_to_dir(jnp.array([0.0, 0.5, 0.0, 0.999999]), jnp.array([0.0, 0.0, 0.5, 0.0]))
    np.testing.assert_allclose(np.asarray(d), [[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1]], atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 0.98))
def test_direction_round_trips(x, y, z):
    d = np.array([x, y, z])
    if np.linalg.norm(d) < 1e-2:
        return
    d = d / np.linalg.norm(d)
    dj = jnp.asarray(d, jnp.float32)
    for to_ab, to_dir in ((P.mirrorball_dir_to_ab, P.mirrorball_ab_to_dir), (P.angular_dir_to_ab, P.angular_ab_to_dir)):
        a, b = to_ab(dj)
        back = np.asarray(to_dir(a, b))
        tol = 1e-5 if d[2] > -0.9 else 2e-3  # the rim is ill-conditioned
        np.testing.assert_allclose(back, d, atol=tol)


def test_finite_gradients_at_rim_centre_and_zero():
    d = jnp.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, 0], [1e-8, 0, -1.0]])
    for to_ab in (P.mirrorball_dir_to_ab, P.angular_dir_to_ab):
        g = jax.grad(lambda x: sum(c.sum() for c in to_ab(x)))(d)
        assert np.all(np.isfinite(np.asarray(g)))
    ab = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.6, 0.8], [2.0, 2.0]])
    for to_dir in (P.mirrorball_ab_to_dir, P.angular_ab_to_dir):
        g = jax.grad(lambda x: to_dir(x[:, 0], x[:, 1]).sum())(ab)
        assert np.all(np.isfinite(np.asarray(g)))


def test_probe_lookup_at_pixel_centres_returns_pixel():
    n = 16
    img = jnp.asarray(np.random.default_rng(1).uniform(size=(n, n, 3)), jnp.float32)
    for kind, cls in (("mirrorball", P.MirrorBall), ("angular", P.Angular)):
        d, mask = P.probe_texel_directions(kind, n)
        inner = np.asarray(mask) & (np.hypot(*P.pixel_ab(n)) < 0.9)
        vals = np.asarray(P.lookup_probe(cls(img), d, "bilinear"))
        np.testing.assert_allclose(vals[inner], np.asarray(img)[inner], atol=1e-4)
        vals = np.asarray(P.lookup_probe(cls(img), d, "nearest"))
        np.testing.assert_allclose(vals[inner], np.asarray(img)[inner], atol=0)


def test_lookup_near_minus_z_reads_only_the_disc():
    """Directions near -Z map to the rim, where bilinear taps straddle the disc's edge: the
    lookup renormalises over the taps whose pixel centre lies on the disc, so a map that is
    1 on the disc returns 1 there whatever the corners hold (before: the corners' 0 was
    blended in: down to 0.08 (mirror ball) and 0.16 (angular) at 64 px within 30 degrees
    of -Z), and the gradient with
    respect to the image gives the corners no weight."""
    n = 64
    a, b = P.pixel_ab(n)
    disc = (a * a + b * b) <= 1.0
    img = np.where(disc, 1.0, 0.0)[..., None].repeat(3, -1).astype(np.float32)
    rng = np.random.default_rng(3)
    theta = np.radians(rng.uniform(0.0, 30.0, 2000))
    phi = rng.uniform(0.0, 2 * np.pi, 2000)
    dirs = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)], -1)
    for cls in (P.MirrorBall, P.Angular):
        got = np.asarray(P.lookup_probe(cls(jnp.asarray(img)), jnp.asarray(dirs, jnp.float32)))
        np.testing.assert_allclose(got, 1.0, atol=1e-5)
        g = jax.grad(lambda im: P.lookup_probe(cls(im), jnp.asarray(dirs, jnp.float32)).sum())(jnp.asarray(img))
        assert float(jnp.abs(g[~disc]).max()) == 0.0
        # The weights still sum to one per lookup (3 channels x 2000 directions).
        assert abs(float(g.sum()) - 3 * 2000) < 1e-2
