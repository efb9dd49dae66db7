"""Parametric maps (SH + spherical-Gaussian lights): closed forms, area-correct
rasterisation, the pixel-footprint model, same-model recovery, model selection, the
procedural sky without inverse crime, float32 stability with a 3e5 sun, censoring.

References are independent of the code under test: scipy quadrature of the lobe, float64
brute-force texel / pixel integrals, the analytic procedural sky rendered in float64 with
dense supersampling of every pixel.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from envmap_jax.errors import NonFiniteError, ShapeError
from envmap_jax.inverse import parametric as PM
from envmap_jax.inverse import ProbeData
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball
from envmap_jax.lighting.sh import sh_eval
from envmap_jax.maps import cubemap as cm
from envmap_jax.maps.procedural import ProceduralSky, default_sky, sky_radiance

# One small view for every fit (so the compiled solves are shared): an orthographic
# 40 x 40 photo of a chrome ball of radius 19 px, 3 x 3 samples per pixel, rim pixels out.
W, RADIUS, SPP = 40, 19.0, 3
# One SH order and light count for every fit_parametric call and the selections: the solve
# compiles per padded shape (the largest order and light count, ~27 s on 2 cores), so the
# single fits use order 3 (with order-3 truths: still same-model) to share the selections'.
FIT_ORDER, FIT_LIGHTS = 3, 1
SUN_DIR = np.array([0.4, 0.55, 0.73]) / np.linalg.norm([0.4, 0.55, 0.73])


@pytest.fixture(scope="module")
def view():
    return ProbeView(W, W, SphereCircle(W / 2, W / 2, RADIUS))


@pytest.fixture(scope="module")
def samples(view):
    return ball_samples(view, parse_ball("chrome"), spp=SPP, margin=1.0)


def _angle_deg(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def _env(sh, dirs=(), kappa=(), amp=()):
    f = lambda v, s: jnp.asarray(np.asarray(v, np.float64).reshape(s), jnp.float32)  # noqa: E731
    n = len(kappa)
    return PM.ParametricEnv(f(sh, (-1, 3)), f(dirs, (n, 3)), f(kappa, (n,)), f(amp, (n, 3)))


def _random_sh(seed=0, order=2):
    """SH coefficients of ``order`` (default 2): a DC of ~3 and random 0.3-sized higher terms."""
    rng = np.random.default_rng(seed)
    sh = np.zeros(((order + 1) ** 2, 3))
    sh[0] = [3.0, 3.2, 3.5]
    sh[1:] = 0.3 * rng.standard_normal((sh.shape[0] - 1, 3))
    return sh


def _noisy(samples, y, rel=0.01, floor=0.01, seed=1, censored=None):
    y = np.asarray(y, np.float64)
    sig = rel * np.abs(y) + floor * np.median(y)
    yn = y + sig * np.random.default_rng(seed).standard_normal(y.shape)
    cen = np.zeros(y.shape, bool) if censored is None else censored
    return ProbeData(samples, jnp.asarray(yn, jnp.float32), jnp.asarray(sig, jnp.float32), jnp.asarray(cen))


# --------------------------------------------------------------------------------------
# The map: closed forms and rasterisation


def test_light_power_closed_form_against_quadrature():
    for kappa in (0.5, 2.0, 50.0, 1e4):
        ref = 2 * np.pi * integrate.quad(lambda u: np.exp(-kappa * u), 0.0, 2.0, epsabs=0, epsrel=1e-12)[0]
        env = _env(np.zeros(3), SUN_DIR, [kappa], [1.0, 2.0, 3.0])
        got = np.asarray(PM.light_power(env), np.float64)[0]
        np.testing.assert_allclose(got, ref * np.array([1.0, 2.0, 3.0]), rtol=2e-6)


def test_radiance_matches_sh_and_lobe_formula():
    d = np.random.default_rng(2).normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sh = _random_sh()
    env = _env(sh, [SUN_DIR, -SUN_DIR], [300.0, 4.0], [[5.0, 4.0, 3.0], [0.1, 0.2, 0.3]])
    y = np.asarray(sh_eval(2, jnp.asarray(d, jnp.float32)), np.float64)
    ref = y @ sh
    for mu, k, a in ((SUN_DIR, 300.0, [5.0, 4.0, 3.0]), (-SUN_DIR, 4.0, [0.1, 0.2, 0.3])):
        ref = ref + np.exp(k * (d @ mu - 1.0))[:, None] * np.asarray(a)
    np.testing.assert_allclose(np.asarray(env.radiance(jnp.asarray(d, jnp.float32))), ref, rtol=2e-5, atol=1e-5)


def _brute_texel_means(fn, size, k):
    """float64 texel means of fn(dirs (..., 3)) -> (..., C) with k x k exact-solid-angle subcells."""
    dirs, omega = PM._sub_texels_np(size, k)
    vals = fn(dirs)
    return np.einsum("fijs,fijsc->fijc", omega, vals) / omega.sum(axis=-1)[..., None]


def test_to_cube_area_correct_and_power_conserving():
    sh = _random_sh()
    sharp, broad = 1e4, 30.0
    mu_b = np.array([-0.3, 0.2, -0.93]) / np.linalg.norm([-0.3, 0.2, -0.93])
    env = _env(sh, [SUN_DIR, mu_b], [sharp, broad], [[3e5, 2.9e5, 2.5e5], [4.0, 2.0, 1.0]])
    size = 8
    cube = np.asarray(PM.to_cube(env, size).faces, np.float64)
    omega = np.asarray(cm.texel_solid_angles(size), np.float64)
    power = np.einsum("fij,fijc->c", omega, cube)
    ref = np.sqrt(4 * np.pi) * sh[0] + np.asarray(PM.light_power(env), np.float64).sum(axis=0)
    np.testing.assert_allclose(power, ref, rtol=1e-3)  # the 1e-3 (measured ~1e-6)
    # The sharp lobe alone (1 deg wide, 11 deg texels) keeps its power to 1e-3 ...
    alone = _env(np.zeros((1, 3)), SUN_DIR, [sharp], [3e5, 3e5, 3e5])
    p_alone = np.einsum("fij,fijc->c", omega, np.asarray(PM.to_cube(alone, size).faces, np.float64))
    np.testing.assert_allclose(p_alone, np.asarray(PM.light_power(alone), np.float64)[0], rtol=1e-3)
    # ... and the texels are the float64 area means (64 x 64 sub-cells per texel).
    lobes = lambda d, m, k, a: np.exp(-0.5 * k * np.sum((d - m) ** 2, axis=-1))[..., None] * np.asarray(a)  # noqa: E731
    ref_sharp = _brute_texel_means(lambda d: lobes(d, SUN_DIR, sharp, [3e5] * 3), size, 64)
    got_sharp = np.asarray(PM.to_cube(alone, size).faces, np.float64)
    assert np.max(np.abs(got_sharp - ref_sharp)) < 2e-2 * ref_sharp.max()
    ref_sm = _brute_texel_means(
        lambda d: np.asarray(sh_eval(2, jnp.asarray(d.reshape(-1, 3), jnp.float32)), np.float64).reshape(d.shape[:-1] + (9,)) @ sh
        + lobes(d, mu_b, broad, [4.0, 2.0, 1.0]), size, 16)
    smooth_only = _env(sh, [mu_b], [broad], [4.0, 2.0, 1.0])
    np.testing.assert_allclose(np.asarray(PM.to_cube(smooth_only, size).faces), ref_sm, rtol=0, atol=2e-3 * np.abs(ref_sm).max())


# --------------------------------------------------------------------------------------
# The pixel model: lobes averaged over each pixel's footprint


def test_pixel_footprints_tile_the_ball(samples):
    fp = PM._footprints(samples.dirs, samples.reflectance)
    g = np.asarray(fp.gram, np.float64)
    area = np.sqrt(g[:, 0] * g[:, 2] - g[:, 1] ** 2)
    # an orthographic mirror ball maps image area to solid angle uniformly: 4 / R^2 per pixel
    np.testing.assert_allclose(area, 4.0 / RADIUS**2, rtol=1.5e-2)


def _pixel_brute_force(view, ball, pixels, fn, n):
    """float64 mean of R(cos) fn(w) over each pixel (n x n grid, orthographic mirror-ball geometry)."""
    c = view.circle
    row, col = np.divmod(np.asarray(pixels), view.width)
    o = (np.arange(n) + 0.5) / n
    ox, oy = np.meshgrid(o, o)
    x = col[:, None] + ox.ravel()
    y = row[:, None] + oy.ravel()
    a, b = (x - c.cx) / c.r, (c.cy - y) / c.r
    nz = np.sqrt(np.clip(1 - a * a - b * b, 0, 1))
    w = 2 * nz[..., None] * np.stack([a, b, nz], -1) - np.array([0.0, 0.0, 1.0])
    refl = np.asarray(ball.reflectance(jnp.asarray(nz, jnp.float32)), np.float64)
    return (refl * fn(w)).mean(axis=1)


@pytest.mark.parametrize("kappa", [3e2, 1e4, 1e7])
def test_pixel_model_matches_float64_pixel_integrals(view, samples, kappa):
    # A lobe 3.3 deg, 0.6 deg and 0.02 deg wide on 6 deg pixels, at a random spot.
    mu = np.array([0.31, 0.52, 0.79]) / np.linalg.norm([0.31, 0.52, 0.79])
    env = _env(np.zeros((1, 3)), mu, [kappa], [1.0, 1.0, 1.0])
    got = np.asarray(PM.render_parametric(env, samples), np.float64)
    cen = np.asarray(samples.dirs, np.float64).mean(axis=1)
    near = (cen / np.linalg.norm(cen, axis=1, keepdims=True)) @ mu > math.cos(math.radians(30))
    lobe = lambda w: np.exp(-0.5 * kappa * np.sum((w - mu) ** 2, axis=-1))[..., None]  # noqa: E731
    ref = _pixel_brute_force(view, parse_ball("chrome"), np.asarray(samples.pixel)[near], lobe, 160)
    assert np.all(got[~near] <= 1e-6 * got.max())  # nothing leaks far away
    err = np.abs(got[near] - ref).sum() / ref.sum()  # relative L1 error over the neighbourhood
    assert err < 0.06, err
    assert abs(got[near].sum() / ref.sum() - 1) < 0.03  # the power seen


def test_pixel_model_power_for_any_sharpness(samples):
    fp = PM._footprints(samples.dirs, samples.reflectance)
    g = np.asarray(fp.gram, np.float64)
    area = np.sqrt(g[:, 0] * g[:, 2] - g[:, 1] ** 2)
    rng = np.random.default_rng(0)
    mus = rng.normal(size=(40, 3))
    mus[:, 2] = np.abs(mus[:, 2]) + 0.3
    mus /= np.linalg.norm(mus, axis=1, keepdims=True)
    # Measured (40 random directions, 6 deg pixels): rms / max error 0.05 / 0.1 % (kappa 10),
    # 0.2 / 0.6 % (1e3), 1.9 / 8 % (1e5: a 0.2 deg lobe straddling pixel edges, where the
    # neighbours' affine footprints disagree by ~1 % of a pixel), 0.01 / 0.05 % (1e8).
    bounds = {10.0: (0.002, 0.005), 1e3: (0.005, 0.015), 1e5: (0.03, 0.12), 1e8: (0.002, 0.01)}
    for kappa, (rms_max, abs_max) in bounds.items():
        m = np.asarray(PM._pixel_lobes(fp, jnp.asarray(mus, jnp.float32), jnp.full(40, kappa, jnp.float32)), np.float64)
        rel = m.T @ area / (2 * np.pi / kappa * -np.expm1(-2 * kappa)) - 1
        print(f"pixel-model power, kappa {kappa:g}: rms {np.sqrt(np.mean(rel**2)):.4f}, max {np.max(np.abs(rel)):.4f}")
        assert np.sqrt(np.mean(rel**2)) < rms_max and np.max(np.abs(rel)) < abs_max, (kappa, rel)


def test_gradients_finite_everywhere(samples):
    # lobes at a pixel centre, at the antipode of pixels, at +-Z and at a cube corner
    fp = PM._footprints(samples.dirs, samples.reflectance)
    c0 = np.asarray(fp.centre[0], np.float64)
    mus = np.stack([c0, -c0, [0, 0, 1.0], [0, 0, -1.0], np.ones(3) / np.sqrt(3)])
    @jax.jit
    @jax.grad
    def grad_loss(e):
        return jnp.sum(PM.render_parametric(e, samples) ** 2) + jnp.sum(e.radiance(jnp.asarray(mus, jnp.float32)) ** 2)

    for kappa in (2.0, 1e3, 1e6, 1e9):
        grads = grad_loss(_env(_random_sh(), mus, [kappa] * 5, np.ones((5, 3))))
        assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(grads))
    zero = PM.radiance(_env(_random_sh()), jnp.zeros((2, 3)))
    assert bool(jnp.all(jnp.isfinite(zero)))


# --------------------------------------------------------------------------------------
# Fits


def _sun_scene(amp=3e3, kappa=3000.0, order=FIT_ORDER):
    return _env(_random_sh(order=order), SUN_DIR, [kappa], [amp, 0.95 * amp, 0.85 * amp])


def test_same_model_recovery(samples):
    truth = _sun_scene()
    data = _noisy(samples, PM.render_parametric(truth, samples))
    fit = PM.fit_parametric(data, order=FIT_ORDER, num_lights=FIT_LIGHTS)
    assert fit.converged and fit.num_lights == 1
    assert 0.85 < fit.chi2 / fit.num_data < 1.15  # fits to the noise
    ang = _angle_deg(fit.env.directions[0], SUN_DIR)
    p_fit = np.asarray(PM.light_power(fit.env), np.float64)[0]
    p_true = np.asarray(PM.light_power(truth), np.float64)[0]
    print(f"same-model: direction error {ang:.4f} deg, power error {p_fit / p_true - 1}, "
          f"kappa {float(fit.env.sharpness[0]):.1f} (true 3000), max |dc| {np.abs(np.asarray(fit.env.sh) - np.asarray(truth.sh)).max():.4f}")
    assert ang < 0.5
    np.testing.assert_allclose(p_fit, p_true, rtol=0.02)
    np.testing.assert_allclose(np.asarray(fit.env.sh), np.asarray(truth.sh), atol=0.03)  # c_00 = 3


@pytest.fixture(scope="module")
def selections(samples):
    smooth = _env(_random_sh())
    out = {}
    for name, env in (("smooth", smooth), ("sun", _sun_scene(order=2))):
        data = _noisy(samples, PM.render_parametric(env, samples), seed=3)
        out[name] = PM.select_parametric(data, orders=(1, 2, FIT_ORDER), max_lights=FIT_LIGHTS)
    return out


def test_selection_smooth_scene_no_lights(selections):
    sel = selections["smooth"]
    print("smooth scene:", [(r["order"], r["lights"], round(r["criterion"], 1)) for r in sel.table])
    assert sel.model.num_lights == 0
    assert sel.model.order == 2  # the true order: order 1 misfits, order 3 is penalised
    assert len(sel.table) == 6 and all(set(r) >= {"order", "lights", "chi2", "criterion", "time_s"} for r in sel.table)
    json.dumps(sel.report())


def test_selection_sun_scene_finds_the_sun(selections):
    sel = selections["sun"]
    print("sun scene:", [(r["order"], r["lights"], round(r["criterion"], 1)) for r in sel.table], "compile", sel.compile_s)
    assert sel.model.num_lights >= 1 and sel.model.order == 2
    brightest = int(np.argmax(np.asarray(PM.light_power(sel.model.env)).sum(axis=1)))
    assert _angle_deg(sel.model.env.directions[brightest], SUN_DIR) < 0.5


def _procedural_data(view, samples, sky, rel=0.01, floor=0.002, seed=0):
    """float64 pixel means of the analytic sky: 8 x 8 per pixel, 128 x 128 within 12 deg of the sun."""
    ball = parse_ball("chrome")
    pix = np.asarray(samples.pixel)
    sun = sky.lights[0]
    y = _pixel_brute_force(view, ball, pix, lambda w: sky_radiance(sky, w), 8)
    cen = np.asarray(samples.dirs, np.float64).mean(axis=1)
    near = (cen / np.linalg.norm(cen, axis=1, keepdims=True)) @ sun.direction > math.cos(math.radians(12))
    y[near] = _pixel_brute_force(view, ball, pix[near], lambda w: sky_radiance(sky, w), 128)
    return _noisy(samples, y, rel=rel, floor=floor, seed=seed)


def test_procedural_sky_no_inverse_crime(view, samples):
    # The demo's procedural sky and its real-size sun (0.27 deg radius, radiance 1e5, far
    # below one 6-degree pixel), rendered analytically per pixel in float64. The ground is
    # given the horizon's colour: the standard sky's 5x step at the horizon is beyond any
    # SH order <= 8 (chi^2/N ~ 770 at order 3, ~ 200 at order 8), which would measure the
    # Gibbs misfit of the background rather than the sun.
    base = default_sky()
    sky = ProceduralSky(base.zenith, base.horizon, base.horizon, (base.lights[0],))
    sun = base.lights[0]
    data = _procedural_data(view, samples, sky)
    sel = PM.select_parametric(data, orders=(1, 2, FIT_ORDER), max_lights=FIT_LIGHTS)
    assert sel.model.num_lights == 1
    powers = np.asarray(PM.light_power(sel.model.env), np.float64)
    j = int(np.argmax(powers.sum(axis=1)))
    ang = _angle_deg(sel.model.env.directions[j], sun.direction)
    ratio = powers[j] / sun.power
    print(f"procedural: chosen order {sel.model.order}, {sel.model.num_lights} lights, c_hat {sel.overdispersion:.2f}, "
          f"sun direction error {ang:.3f} deg, power ratio {ratio}")
    assert ang < 2.5  # the sun lies inside one pixel of 3 deg radius: the data place it no better
    np.testing.assert_allclose(ratio, 1.0, atol=0.03)


def test_float32_stable_with_a_3e5_sun(samples):
    truth = _sun_scene(amp=3e5)
    data = _noisy(samples, PM.render_parametric(truth, samples))
    fit = PM.fit_parametric(data, order=FIT_ORDER, num_lights=FIT_LIGHTS)
    assert fit.finite and fit.converged
    assert _angle_deg(fit.env.directions[0], SUN_DIR) < 0.5
    np.testing.assert_allclose(np.asarray(PM.light_power(fit.env))[0], np.asarray(PM.light_power(truth))[0], rtol=0.02)

    @jax.jit
    @jax.grad
    def grad_chi2(env):
        r = (PM.render_parametric(env, samples) - data.value) / data.sigma
        return jnp.sum(r * r)

    for env in (fit.env, truth, _env(_random_sh(), SUN_DIR, [2.0], [1.0, 1.0, 1.0])):
        g = grad_chi2(env)
        assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(g))


def test_censored_pixels_are_lower_bounds(samples):
    truth = _sun_scene(amp=3e5)
    y = np.asarray(PM.render_parametric(truth, samples), np.float64)
    clip = 50.0  # sun pixels clip (peak ~ 1e5), the sky (~1) does not
    cen = y >= clip
    assert 3 <= cen.any(axis=1).sum() < 40
    data = _noisy(samples, np.minimum(y, clip), censored=cen)
    fit = PM.fit_parametric(data, order=FIT_ORDER, num_lights=FIT_LIGHTS)
    pred = np.asarray(PM.render_parametric(fit.env, samples))
    sig = np.asarray(data.sigma)
    assert np.mean(pred[cen] >= clip - 3 * sig[cen]) > 0.99  # the model reaches the clip level
    p_fit = float(np.asarray(PM.light_power(fit.env))[0].sum())
    naive = PM.fit_parametric(ProbeData(samples, data.value, data.sigma, jnp.zeros_like(data.censored)), order=FIT_ORDER, num_lights=FIT_LIGHTS)
    p_naive = float(np.asarray(PM.light_power(naive.env))[0].sum())
    print(f"censored: sun power {p_fit:.1f} (naive {p_naive:.1f}, true {float(np.asarray(PM.light_power(truth))[0].sum()):.1f})")
    assert p_naive < 0.5 * p_fit  # clipped values taken as data make a much dimmer sun


def test_zero_data(samples):
    data = ProbeData(samples, jnp.zeros((samples.num_pixels, 3)), jnp.full((samples.num_pixels, 3), 1e-3), jnp.zeros((samples.num_pixels, 3), bool))
    fit = PM.fit_parametric(data, order=FIT_ORDER, num_lights=FIT_LIGHTS)
    assert fit.finite
    vals = np.asarray(PM.render_parametric(fit.env, samples))
    assert np.all(np.isfinite(vals)) and np.abs(vals).max() < 3e-3  # within noise of zero
    d = fit.env.describe()
    json.dumps(d)


def test_bad_input(samples):
    good = ProbeData(samples, jnp.ones((samples.num_pixels, 3)), jnp.ones((samples.num_pixels, 3)), jnp.zeros((samples.num_pixels, 3), bool))
    with pytest.raises(ShapeError):
        PM.fit_parametric(ProbeData(samples, good.value[:-1], good.sigma, good.censored), 1, 0)
    with pytest.raises(NonFiniteError):
        PM.fit_parametric(ProbeData(samples, good.value.at[0, 0].set(jnp.nan), good.sigma, good.censored), 1, 0)
    with pytest.raises(ShapeError):
        PM.fit_parametric(ProbeData(samples, good.value, good.sigma * 0, good.censored), 1, 0)
    for kw in ({"loss": "l3"}, {"solver": "cg"}):
        with pytest.raises(ValueError):
            PM.fit_parametric(good, 1, 0, **kw)
    with pytest.raises(ValueError):
        PM.select_parametric(good, criterion="waic")
    with pytest.raises(ShapeError):
        PM.ParametricEnv(jnp.zeros((5, 3)), jnp.zeros((0, 3)), jnp.zeros((0,)), jnp.zeros((0, 3)))
    with pytest.raises(ShapeError):
        PM.ParametricEnv(jnp.zeros((4, 3)), jnp.zeros((1, 3)), jnp.zeros((2,)), jnp.zeros((1, 3)))


def test_describe_and_cube_size():
    env = _env(_random_sh(), SUN_DIR, [1e4], [3e5, 3e5, 3e5])
    d = env.describe()
    json.dumps(d)
    assert d["sh_order"] == 2 and d["num_lights"] == 1 and d["num_parameters"] == 27 + 6
    assert abs(d["lights"][0]["width_deg"] - math.degrees(0.01)) < 1e-6
    # 1/sqrt(kappa) = 0.57 deg needs texels of pi / (2 S) <= 0.01 rad: S = 256 (the cap)
    assert PM.cube_size_for(env) == 256 and PM.cube_size_for(_env(_random_sh())) == 8
