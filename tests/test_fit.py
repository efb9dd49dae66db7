"""The least-squares solve: seam graph, robust residuals, same-model recovery, censoring,
robustness, the discrepancy rule and failure reporting."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import ConvergenceError, PhotoError
from envmap_jax.maps.cubemap import texel_directions
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax.inverse import fit as F
from envmap_jax.inverse.model import ProbeView, SphereCircle, ball_samples, parse_ball, render_samples
from envmap_jax.inverse.photo import Photo


def _data(w, size, fov=None, noise=1e-3, seed=0, spp=2):
    truth = procedural_sky(size)
    view = ProbeView(w, w, SphereCircle(w / 2, w / 2, w / 2 - 1), fov)
    smp = ball_samples(view, parse_ball("chrome"), spp=spp)
    y = render_samples(truth, smp)
    sig = jnp.full_like(y, noise) * jnp.median(y)
    return truth, smp, y, sig


def _observed(prob):
    h = np.asarray(prob.h_data)
    return h > 0.05 * np.median(h[h > 0])


def test_edge_pairs_seam_aware():
    s = 6
    pairs = np.asarray(F.edge_pairs(s))
    assert pairs.shape == (12 * s * s, 2)
    deg = np.bincount(pairs.ravel(), minlength=6 * s * s)
    assert np.all(deg == 4)
    d = np.asarray(texel_directions(s), np.float64).reshape(-1, 3)
    ang = np.arccos(np.clip(np.sum(d[pairs[:, 0]] * d[pairs[:, 1]], -1), -1, 1))
    assert ang.max() < 2.0 * (np.pi / 2 / s)  # neighbours are adjacent, across seams too


def test_robust_residual_squares_and_gradients():
    r = jnp.array([-10.0, -2.0, 0.0, 0.5, 3.0, 50.0])
    h = F.robust_residual(r, "huber", 1.0)
    a = np.abs(np.asarray(r))
    np.testing.assert_allclose(np.asarray(h) ** 2 / 2, np.where(a <= 1, a * a / 2, a - 0.5), rtol=1e-6)
    c = F.robust_residual(r, "cauchy", 1.0)
    np.testing.assert_allclose(np.asarray(c) ** 2 / 2, 0.5 * np.log1p(a * a), rtol=1e-5)
    for loss in ("huber", "cauchy", "l2"):
        g = jax.grad(lambda v: jnp.sum(F.robust_residual(v, loss, 1.0) ** 2))(r)
        assert np.all(np.isfinite(np.asarray(g)))
    g0 = jax.grad(lambda v: F.robust_residual(v, "cauchy", 1.0))(0.0)
    assert abs(float(g0) - 1.0) < 1e-6


@pytest.mark.parametrize("fov", [None, 25.0])
def test_same_model_noise_free_recovery_small(fov):
    # Small version of the check (512^2 photo -> 6x32^2, in test_..._full below):
    # a 128^2 photo of a 6x8^2 map, noise-free data weighted as if sigma = 1e-3.
    truth, smp, y, sig = _data(128, 8, fov)
    prob = F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), 8)
    fit = F.fit_map(prob, prior_weight=1e-6, loss="l2")
    obs = _observed(prob)
    if fov is not None:
        assert obs.mean() < 0.995  # the back of the ball (a ~12 degree cap) is not seen
    x, xt = np.asarray(fit.cube.faces), np.asarray(truth.faces)
    rel = np.linalg.norm((x - xt)[obs]) / np.linalg.norm(xt[obs])
    assert rel < 1e-3, rel
    assert np.median(np.abs(x - xt)[obs] / xt[obs]) < 1e-3


@pytest.mark.slow
def test_same_model_noise_free_recovery_full():
    truth, smp, y, sig = _data(512, 32)
    prob = F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), 32)
    fit = F.fit_map(prob, prior_weight=1e-6, loss="l2")
    obs = _observed(prob)
    x, xt = np.asarray(fit.cube.faces), np.asarray(truth.faces)
    assert np.linalg.norm((x - xt)[obs]) / np.linalg.norm(xt[obs]) < 1e-3
    assert np.max(np.abs(x - xt)[obs] / xt[obs]) < 1e-2


def test_censored_pixels_are_lower_bounds():
    truth, smp, y, sig = _data(96, 8, noise=1e-2)
    clip = float(np.percentile(np.asarray(y), 97))
    cen = y >= clip
    yc = jnp.minimum(y, clip)
    prob = F.make_problem(F.ProbeData(smp, yc, sig, cen), 8)
    fit = F.fit_map(prob, prior_weight=1e-4)
    pred = np.asarray(F.apply_operator(prob.op, fit.cube.faces))
    c = np.asarray(cen)
    # censored pixels: the model reaches at least the clip level (within 3 sigma) ...
    assert np.mean(pred[c] >= clip - 3 * np.asarray(sig)[c]) > 0.99
    # ... and is not pulled down to it: the sun texel keeps most of its true radiance
    sun = np.unravel_index(np.argmax(np.asarray(truth.faces)[..., 0]), truth.faces.shape[:3])
    assert np.asarray(fit.cube.faces)[sun][0] > 0.3 * np.asarray(truth.faces)[sun][0]
    # treating the clipped values as data instead gives a much dimmer sun
    naive = F.fit_map(F.make_problem(F.ProbeData(smp, yc, sig, jnp.zeros_like(cen)), 8), prior_weight=1e-4)
    assert np.asarray(naive.cube.faces)[sun][0] < 0.5 * np.asarray(fit.cube.faces)[sun][0]


def test_huber_resists_outliers():
    truth, smp, y, sig = _data(96, 8, noise=1e-2)
    rng = np.random.default_rng(3)
    bad = rng.random(y.shape[0]) < 0.05
    yo = np.asarray(y).copy()
    yo[bad] += 5.0 * float(np.median(yo))  # the photographer / dust: bright blobs
    yo = yo + np.asarray(sig) * rng.standard_normal(yo.shape)
    errs = {}
    for loss in ("l2", "huber"):
        prob = F.make_problem(F.ProbeData(smp, jnp.asarray(yo, jnp.float32), sig, jnp.zeros(y.shape, bool)), 8)
        fit = F.fit_map(prob, prior_weight=1e-3, loss=loss, raise_on_failure=False)
        obs = _observed(prob)
        xt = np.asarray(truth.faces)
        errs[loss] = np.median(np.abs(np.asarray(fit.cube.faces) - xt)[obs] / xt[obs])
    assert errs["huber"] < 0.3 * errs["l2"], errs


def test_discrepancy_principle_hits_chi2_target():
    truth, smp, y, sig = _data(96, 8, noise=0.05)
    yn = y + sig * jax.random.normal(jax.random.PRNGKey(4), y.shape)
    prob = F.make_problem(F.ProbeData(smp, yn, sig, jnp.zeros(y.shape, bool)), 8)
    fit = F.fit_map(prob, prior_weight="auto", loss="l2")
    per = fit.chi2 / fit.num_data
    assert 0.8 < per < 1.25, (per, fit.history)
    # the target is a real constraint: a heavy prior misses it
    heavy = F.fit_map(prob, prior_weight=1e4, loss="l2", raise_on_failure=False)
    assert heavy.chi2 / heavy.num_data > 1.5


def test_unfittable_data_raise_convergence_error_with_residual():
    _, smp, y, sig = _data(64, 4)
    # A negative photo cannot come from a positive map.
    prob = F.make_problem(F.ProbeData(smp, -jnp.abs(y) - 1.0, sig, jnp.zeros(y.shape, bool)), 4)
    with pytest.raises(ConvergenceError, match="chi\\^2 per datum reached"):
        F.fit_map(prob, prior_weight=1e-3)


def test_fit_probe_bad_input():
    a = np.full((40, 40, 3), 0.5, np.float32)
    ph1 = Photo(a, a * 0 + 0.01, np.zeros(a.shape, bool), 0.1, True, "a")
    ph2 = Photo(a[:30], a[:30] * 0 + 0.01, np.zeros(a[:30].shape, bool), 0.2, True, "b")
    with pytest.raises(PhotoError, match="different sizes"):
        F.fit_probe([ph1, ph2], sphere=(20, 20, 15))
    ph3 = Photo(a, a * 0 + 0.01, np.ones(a.shape, bool), None, False, "c")
    with pytest.raises(PhotoError, match="clipped"):
        F.fit_probe(ph3, sphere=(20, 20, 15))
