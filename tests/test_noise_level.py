"""The noise level estimated from the data (inverse/noise_level.py): a relative model error
``k`` (or a photo-noise scale ``s``) recovered from the residual of a least-smoothed fit,
on photos whose noise is drawn from the model with known parameters. The photos are the
operator's own renders of a map (no representation error), so the only misfit is the
noise drawn, and the truth is known exactly."""

import numpy as np
import pytest

from envmap_jax import inverse as F
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball
from envmap_jax.inverse.noise_level import bright_rows, determined_dof, estimate_noise_level
from envmap_jax.inverse.photo import Photo, local_max
from envmap_jax.inverse.resolution import texel_window
from envmap_jax.maps.cubemap import CubeMap
from envmap_jax.maps.procedural import default_sky, procedural_sky

FACE, WIDTH, R = 8, 96, 44.0


def _scene():
    view = ProbeView(WIDTH, WIDTH, SphereCircle(48.0, 48.0, R), None)
    smp = ball_samples(view, parse_ball("chrome"), spp=2, margin=0.5)
    sky = procedural_sky(FACE, sky=default_sky(sun_radiance=50.0))
    clean = np.zeros((WIDTH * WIDTH, 3), np.float64)
    data0 = F.probe_data(_photo(np.ones((WIDTH, WIDTH, 3)), 1e-3), smp)
    prob0 = F.make_problem(data0, FACE)
    clean[np.asarray(smp.pixel)] = np.asarray(F.apply_operator(prob0.op, sky.faces), np.float64)
    return view, smp, clean.reshape(WIDTH, WIDTH, 3)


def _photo(linear, sigma):
    lin = np.asarray(linear, np.float32)
    return Photo(lin, np.full(lin.shape, sigma, np.float32), np.zeros(lin.shape, bool), None, True, "<test>", None, "test")


def _estimate(clean, smp, sigma_photo, k, *, declared=None, outliers=0.0, seed=0):
    rng = np.random.default_rng(seed)
    window = texel_window(R, FACE)
    n = rng.standard_normal(clean.shape)
    # M is the noisy photo's local maximum (what the estimate reads): two fixed-point passes.
    m = local_max(clean, window)[..., None]
    for _ in range(2):
        noisy = clean + n * np.sqrt(sigma_photo**2 + (k * m) ** 2)
        m = local_max(noisy, window)[..., None]
    if outliers:
        # What the texels cannot hold (dust, a detail finer than a texel): a few pixels far
        # off. Below the rest, so the local maximum, hence sigma, stays as drawn.
        ball = np.asarray(smp.pixel)
        hit = rng.choice(ball, int(outliers * ball.size), replace=False)
        flat = noisy.reshape(-1, 3)
        flat[hit] -= 50.0 * np.sqrt(sigma_photo**2 + (k * m.reshape(-1, 1)[hit]) ** 2)
    photo = _photo(noisy, sigma_photo if declared is None else declared)
    data = F.probe_data(photo, smp, model_error=0.02, window=window)
    prob = F.make_problem(data, FACE)
    x0 = F.fit_map(prob, prior_weight=1e-5, loss="l2", prior="smooth", positivity=False).cube.faces
    return estimate_noise_level(photo, data, prob, x0, window)


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_model_error_recovered(scene):
    """k drawn at 0.03 over a photo noise of 1e-3: recovered within 8 % (s is then barely
    identified: k M is 30x the photo noise or more); the new rows' sigma is the model's,
    and the floor misfit in it is near 1 - dof / N."""
    _, smp, clean = scene
    level, data, prob = _estimate(clean, smp, 1e-3, 0.03)
    print(level)
    assert abs(level.model_error / 0.03 - 1.0) < 0.08  # measured -3.6 %
    assert np.allclose(np.asarray(prob.sigma), np.asarray(data.sigma)) and prob.op is not None
    assert 0.6 < level.floor_misfit / (1.0 - level.dof / level.num_data) < 1.4


def test_model_error_ignores_a_few_far_outliers(scene):
    """0.2 % of the pixels 50 sigma off move k by under 10 % (measured 5.4 %: they pull
    the least-squares fit itself); matching the mean instead would raise the misfit
    six-fold (1 + 0.002 * 50^2), k about 2.4-fold."""
    _, smp, clean = scene
    base = _estimate(clean, smp, 1e-3, 0.03)[0]
    out = _estimate(clean, smp, 1e-3, 0.03, outliers=0.002)[0]
    print(base.model_error, out.model_error, out.floor_misfit)
    assert abs(out.model_error / base.model_error - 1.0) < 0.10
    assert out.floor_misfit > 3.0 * base.floor_misfit  # the outliers stay in chi^2 (held, not spread)


def test_overstated_photo_noise_is_scaled_down(scene):
    """The photo's noise declared at 3x the noise drawn (no model error): k about 0 and s
    recovers 1/3 within 8 %."""
    _, smp, clean = scene
    level = _estimate(clean, smp, 2e-3, 0.0, declared=6e-3)[0]
    print(level)
    assert level.model_error < 1e-3  # k M at most a few % of the photo noise (measured 7e-5)
    assert abs(level.photo_scale * 3.0 - 1.0) < 0.08  # measured -1.6 %


def test_determined_dof_counts_seen_texels(scene):
    """3 x the texels some pixel sees, at most the pixels, below 0.99 N."""
    _, smp, clean = scene
    data = F.probe_data(_photo(clean + 0.01, 1e-3), smp)
    prob = F.make_problem(data, FACE)
    seen = np.zeros(6 * FACE * FACE, bool)
    seen[np.asarray(prob.op.cols)] = True
    assert determined_dof(prob) == pytest.approx(3.0 * seen.sum())
    fine = F.make_problem(data, 64)
    n = 3 * smp.num_pixels
    assert determined_dof(fine) <= 0.99 * n


def test_bright_rows_keep_their_own_discrepancy(scene):
    """A sun finer than a texel (4 pixels at 1000x the sky): the discrepancy on every row
    alone lets the prior raise its few pixels' misfit a hundredfold; with them guarded, their misfit rises by at
    most about one per entry over the least-smoothed fit (the search stops within a factor
    1.5 of its target)."""
    view, smp, _ = scene
    faces = np.asarray(procedural_sky(FACE, sky=default_sky(sun_radiance=0.0)).faces, np.float64)
    data0 = F.probe_data(_photo(np.ones((WIDTH, WIDTH, 3)), 1e-3), smp)
    prob0 = F.make_problem(data0, FACE)
    img = np.zeros((WIDTH * WIDTH, 3))
    img[np.asarray(smp.pixel)] = np.asarray(F.apply_operator(prob0.op, faces.astype(np.float32)), np.float64)
    clean = img.reshape(WIDTH, WIDTH, 3)
    rng = np.random.default_rng(1)
    window = texel_window(R, FACE)
    # A sun finer than a texel: 2 x 2 pixels near the ball's centre, 1000x the sky.
    clean[40:42, 50:52] *= 1000.0
    noisy = clean + rng.standard_normal(clean.shape) * 0.02 * local_max(clean, window)[..., None]
    photo = _photo(noisy, 1e-3)
    data = F.probe_data(photo, smp, model_error=0.02, window=window)
    prob = F.make_problem(data, FACE)
    x0 = F.fit_map(prob, prior_weight=1e-5, loss="l2", prior="smooth", positivity=False).cube.faces
    level, data, prob = estimate_noise_level(photo, data, prob, x0, window)
    guard = bright_rows(data)
    assert 0 < guard.sum() < 0.05 * guard.size
    start = CubeMap(x0)
    value, sigma = np.asarray(data.value, np.float64), np.asarray(data.sigma, np.float64)

    def guarded_misfit(cube):
        r = (np.asarray(F.apply_operator(prob.op, cube.faces), np.float64) - value) / sigma
        return float(np.sum(r[guard] ** 2))

    # The floor the search starts from: the smallest weight, from the same start.
    floor = guarded_misfit(F.fit_map(prob, prior_weight=1e-6, x0=start, positivity=False).cube)
    runs = {}
    for name, g in (("all rows", None), ("guarded", guard)):
        fit = F.fit_map(prob, x0=start, target_excess=level.dof, guard=g, positivity=False)
        runs[name] = (fit.prior_weight, guarded_misfit(fit.cube) - floor)
    print(runs, int(guard.sum()))
    n = int(guard.sum())
    assert runs["guarded"][1] <= 1.5 * n
    assert runs["all rows"][1] > 3.0 * n  # the guard binds: without it the sun's rows pay for the rest
    assert runs["guarded"][0] < runs["all rows"][0]
