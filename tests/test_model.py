"""The photo model: sparse operator vs lookup_cube, adjoint, geometry vs float64 closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax import inverse as F
from envmap_jax.errors import MaterialError
from envmap_jax.inverse.problem import SolveConfig, bucket_size, pad_problem, residuals
from envmap_jax.inverse.solve import _solve_jit
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax.maps.cubemap import CubeMap
from helpers import noisy_chrome_ball_data
from envmap_jax.inverse import (
    ProbeView, SphereCircle, apply_operator, ball_samples, choose_cube_size, parse_ball, probe_operator,
    render_samples, sample_geometry, sphere_from_rim,
)


@pytest.fixture(scope="module")
def ortho_samples():
    view = ProbeView(48, 40, SphereCircle(24.3, 19.6, 17.2))
    return ball_samples(view, parse_ball("chrome"), spp=2)


def test_operator_matches_lookup_cube(ortho_samples):
    size = 5  # odd size: texel centres on the seams' neighbours, corners exercised
    x = jax.random.uniform(jax.random.PRNGKey(0), (6, size, size, 3)) + 0.1
    op = probe_operator(ortho_samples, size)
    a = np.asarray(apply_operator(op, x))
    b = np.asarray(render_samples(CubeMap(x), ortho_samples))
    np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)


def test_area_operator_matches_nearest_lookup_and_keeps_power(ortho_samples):
    """``interpolation="area"``: each sample sees the texel it falls in (the renderer's
    nearest lookup), so a pixel is the box-filtered map; a single bright texel (a sun
    smaller than a texel) reaches exactly the pixels whose samples fall in it, with its
    own value, where the bilinear model spreads it over the 2 x 2 neighbourhood."""
    from envmap_jax.maps.cubemap import lookup_cube

    size = 5
    x = jax.random.uniform(jax.random.PRNGKey(3), (6, size, size, 3)) + 0.1
    op = probe_operator(ortho_samples, size, "area")
    a = np.asarray(apply_operator(op, x))
    near = jnp.mean(ortho_samples.reflectance * lookup_cube(CubeMap(x), ortho_samples.dirs, filter="nearest"), axis=1)
    np.testing.assert_allclose(a, np.asarray(near), rtol=2e-5, atol=1e-6)
    sun = np.zeros((6, size, size, 3), np.float32)
    sun[4, 2, 2] = 1.0  # the texel the ball shows head on (+Z face centre)
    inside = np.asarray(lookup_cube(CubeMap(jnp.asarray(sun)), ortho_samples.dirs, filter="nearest"))[..., 0]  # (P, K) 0/1
    refl = np.asarray(ortho_samples.reflectance)[..., 0]
    hit = np.asarray(apply_operator(op, jnp.asarray(sun)))[:, 0]
    np.testing.assert_allclose(hit, (refl * inside).mean(axis=1), rtol=1e-5, atol=1e-7)
    spread = np.asarray(apply_operator(probe_operator(ortho_samples, size), jnp.asarray(sun)))[:, 0]
    print("pixels reached: area", (hit > 0).sum(), "bilinear", (spread > 0).sum())
    assert 0 < (hit > 0).sum() < 0.5 * (spread > 0).sum()
    with pytest.raises(ValueError, match="interpolation"):
        probe_operator(ortho_samples, size, "cubic")


def test_operator_adjoint_dot_product(ortho_samples):
    op = probe_operator(ortho_samples, 4)
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 4, 4, 3))
    u = jax.random.normal(jax.random.PRNGKey(2), (op.num_pixels, 3))
    (atu,) = jax.linear_transpose(lambda v: apply_operator(op, v), x)(u)
    lhs = float(jnp.sum(apply_operator(op, x) * u))
    rhs = float(jnp.sum(x * atu))
    assert abs(lhs - rhs) <= 1e-4 * (abs(lhs) + 1.0)


def test_orthographic_geometry_closed_form():
    view = ProbeView(64, 64, SphereCircle(32.0, 32.0, 30.0))
    rng = np.random.default_rng(0)
    x = rng.uniform(3, 61, 200)
    y = rng.uniform(3, 61, 200)
    g = sample_geometry(view, x, y)
    a, b = (x - 32.0) / 30.0, (32.0 - y) / 30.0
    inside = a * a + b * b <= 1
    n = np.stack([a, b, np.sqrt(np.maximum(1 - a * a - b * b, 0))], -1)
    r = 2 * n[:, 2:3] * n - np.array([0, 0, 1.0])
    np.testing.assert_array_equal(np.asarray(g.hit), inside)
    np.testing.assert_allclose(np.asarray(g.dirs)[inside], r[inside], atol=2e-5)
    np.testing.assert_allclose(np.asarray(g.cos)[inside], n[inside, 2], atol=2e-5)
    c = sample_geometry(view, np.array([32.0]), np.array([32.0]))
    np.testing.assert_allclose(np.asarray(c.dirs)[0], [0, 0, 1], atol=1e-6)


def test_perspective_geometry_against_float64_raytrace():
    w, h, fov = 80, 60, 30.0
    view = ProbeView(w, h, SphereCircle(47.0, 25.0, 12.0), fov)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(35, 59, 300), rng.uniform(13, 37, 300)
    g = sample_geometry(view, x, y)
    # independent float64 ray trace against the sphere that sphere_from_rim places
    f = (h / 2) / np.tan(np.deg2rad(fov) / 2)
    phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    rx, ry = 47.0 + 12.0 * np.cos(phi), 25.0 + 12.0 * np.sin(phi)
    rays = np.stack([rx - w / 2, -(ry - h / 2), -np.full_like(rx, f)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    m = np.linalg.lstsq(rays, np.ones(64), rcond=None)[0]
    c = m / np.linalg.norm(m) / np.sin(np.arccos(1 / np.linalg.norm(m)))
    u = np.stack([x - w / 2, -(y - h / 2), -np.full_like(x, f)], -1)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    b = u @ c
    disc = b * b - (c @ c - 1)
    hit = disc >= 0
    t = b - np.sqrt(np.maximum(disc, 0))
    n = t[:, None] * u - c
    r = u - 2 * np.sum(u * n, -1, keepdims=True) * n
    ok = hit & (disc > 1e-3)
    np.testing.assert_array_equal(np.asarray(g.hit)[ok], hit[ok])
    np.testing.assert_allclose(np.asarray(g.dirs)[ok], r[ok], atol=5e-4)
    np.testing.assert_allclose(np.asarray(g.cos)[ok], -np.sum(u * n, -1)[ok], atol=5e-4)


def test_sphere_from_rim_exact_cone():
    d = np.array([0.3, -0.2, -1.0])
    d /= np.linalg.norm(d)
    alpha = 0.2
    t1 = np.cross(d, [0, 1.0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(d, t1)
    phi = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    rays = np.cos(alpha) * d + np.sin(alpha) * (np.cos(phi)[:, None] * t1 + np.sin(phi)[:, None] * t2)
    axis, a = sphere_from_rim(jnp.asarray(rays))
    np.testing.assert_allclose(np.asarray(axis), d, atol=1e-5)
    assert abs(float(a) - alpha) < 1e-4


def test_ball_reflectance_and_spec():
    mirror = parse_ball("mirror")
    np.testing.assert_allclose(np.asarray(mirror.reflectance(jnp.array([0.3, 1.0]))), 1.0)
    chrome = parse_ball("chrome")
    f0 = np.asarray(chrome.reflectance(jnp.array(1.0)))
    assert np.all((f0 > 0.5) & (f0 < 0.7))  # a real chrome ball reflects ~60 %
    np.testing.assert_allclose(np.asarray(chrome.reflectance(jnp.array(0.0))), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(parse_ball("chrome*0.5").reflectance(jnp.array(1.0))), 0.5 * f0, rtol=1e-6)
    with pytest.raises(MaterialError):
        parse_ball("plastic")


def test_choose_cube_size():
    assert choose_cube_size(206_000) == 64  # 512^2 photo of a mirror ball
    assert choose_cube_size(3 * 6 * 8 * 8 * 8) == 8
    assert choose_cube_size(10) == 4


def test_bucket_size_rounds_up_within_a_step():
    sizes = [bucket_size(n) for n in range(1, 5000)]
    assert all(b >= n for n, b in zip(range(1, 5000), sizes))
    assert all(b1 <= b2 for b1, b2 in zip(sizes, sizes[1:]))  # monotone
    # One step is 2^(1/4): no bucket is more than that above what it holds.
    assert all(b <= np.ceil(n * 2 ** 0.25) + 1 for n, b in zip(range(1, 5000), sizes))
    assert len(set(sizes)) < 60  # 4 buckets per octave: ~50 below 5000, not thousands of shapes


def test_padded_problem_has_the_same_objective_and_solution():
    """The solve on the bucket-padded problem (what fit_map runs) equals the solve on the
    problem itself: the residuals agree on the real pixels and vanish on the padded ones,
    the gradient of the objective agrees, and so do chi^2, N and the fitted map."""
    truth = procedural_sky(8)
    view = ProbeView(37, 37, SphereCircle(18.5, 18.5, 16.0), None)
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = np.asarray(render_samples(truth, smp), np.float64)
    sig = np.full_like(y, 0.02 * np.median(y))
    rng = np.random.default_rng(3)
    yn = y + sig * rng.standard_normal(y.shape)
    cen = yn >= np.quantile(yn, 0.97)  # a few censored rows, as in a clipped photo
    yn = np.where(cen, np.quantile(yn, 0.97), yn)
    data = F.ProbeData(smp, jnp.asarray(yn, jnp.float32), jnp.asarray(sig, jnp.float32), jnp.asarray(cen))
    prob = F.make_problem(data, 8)
    pad = pad_problem(prob)
    p = prob.op.num_pixels
    assert pad.op.num_pixels > p and pad.op.rows.shape[0] >= prob.op.rows.shape[0]
    cfg = SolveConfig(solver="gn", loss="l2", delta=3.0, prior="smooth", positivity=False, max_steps=10,
                      cg_steps=100, cg_rtol=1e-3, linear="relcg", progress=False)
    a, b = prob.args(0.1), pad.args(0.1)
    z = jnp.asarray(rng.standard_normal((6, 8, 8, 3)), jnp.float32)
    ra, rb = residuals(z, a, cfg), residuals(z, b, cfg)
    np.testing.assert_allclose(np.asarray(rb[0][:p]), np.asarray(ra[0]), rtol=1e-6, atol=1e-6)
    assert np.all(np.asarray(rb[0][p:]) == 0.0)
    np.testing.assert_array_equal(np.asarray(rb[1]), np.asarray(ra[1]))

    def obj(zz, args):
        r = residuals(zz, args, cfg)
        return 0.5 * (jnp.sum(r[0] ** 2) + jnp.sum(r[1] ** 2))

    ga, gb = jax.grad(obj)(z, a), jax.grad(obj)(z, b)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(ga), rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(ga))))
    x0 = jnp.full((6, 8, 8, 3), 1.0, jnp.float32) * prob.map_scale
    xa, sa = _solve_jit(x0, a, cfg)
    xb, sb = _solve_jit(x0, b, cfg)
    assert float(sa.num_data) == float(sb.num_data)
    np.testing.assert_allclose(float(sb.chi2), float(sa.chi2), rtol=1e-4)
    xa, xb = np.asarray(xa), np.asarray(xb)
    np.testing.assert_allclose(xb, xa, rtol=1e-4, atol=1e-4 * float(np.max(np.abs(xa))))


def test_traced_positivity_switch_gives_the_static_solves():
    """fit_map compiles one program for both stages (SolveConfig.traced: the positivity
    switch a value in SolveArgs). Each stage equals the solve compiled with the switch
    as a constant: the unconstrained map, and the softplus-positive one started from it."""
    data = noisy_chrome_ball_data(0.05, seed=5)
    prob = F.make_problem(data, 8)
    base = SolveConfig(loss="l2", prior="smooth", positivity=False)
    traced = base._replace(traced=True)
    x_start = jnp.full((6, 8, 8, 3), 1.0, jnp.float32) * prob.map_scale
    for positivity in (False, True):
        static = base._replace(positivity=positivity)
        a_static, a_traced = prob.args(1e-3), prob.args(1e-3, positive=positivity)
        start = jnp.maximum(x_start, 1e-3 * prob.map_scale)
        x1, s1 = _solve_jit(start, a_static, static)
        x2, s2 = _solve_jit(start, a_traced, traced)
        x1, x2 = np.asarray(x1), np.asarray(x2)
        assert int(s1.steps) == int(s2.steps) >= 1
        # The two programs round differently, so the linear stage's CG decrease test may
        # end an iteration apart, each worth under 2 cg_decrease_atol of chi^2 per step.
        np.testing.assert_allclose(float(s2.chi2), float(s1.chi2), rtol=1e-5,
                                   atol=2.0 * base.cg_decrease_atol * int(s1.steps))
        np.testing.assert_allclose(x2, x1, rtol=1e-4, atol=1e-5 * float(np.max(np.abs(x1))))
        if positivity:
            assert float(x2.min()) >= 0.0  # softplus, which float32 may round to 0 far below tau
