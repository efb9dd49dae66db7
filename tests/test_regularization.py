"""Prior-weight selection by GCV: against a dense float64 brute force, Hutchinson against
exact traces, the choice against the map error, and the fallback of ``fit_map("auto")``."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from envmap_jax import inverse as F
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball, render_samples
from envmap_jax.inverse.prior_weight import gcv_curve, gcv_prior_weight
from envmap_jax.inverse.problem import linearize_problem
from envmap_jax.maps.procedural import procedural_sky


def _problem(w, face, noise, seed=0, censor=False):
    truth = procedural_sky(face)
    view = ProbeView(w, w, SphereCircle(w / 2, w / 2, 0.45 * w), None)
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = np.asarray(render_samples(truth, smp), np.float64)
    sig = np.full_like(y, noise * np.median(y))
    yn = y + sig * np.random.default_rng(seed).standard_normal(y.shape)
    cen = np.zeros(y.shape, bool)
    if censor:
        clip = np.quantile(yn, 0.98)
        cen = yn >= clip
        yn = np.where(cen, clip, yn)
    data = F.ProbeData(smp, jnp.asarray(yn, jnp.float32), jnp.asarray(sig, jnp.float32), jnp.asarray(cen))
    return truth, F.make_problem(data, face)


def test_gcv_matches_dense_bruteforce():
    """chi^2, dof and GCV against the influence matrix built densely in float64."""
    _, prob = _problem(40, 4, 0.02, censor=True)
    x = np.asarray(F.fit_map(prob, prior_weight=1e-2, loss="l2").cube.faces)
    lin = linearize_problem(prob, x, "l2")
    lams = [1e-3, 1e-1, 10.0]
    got = gcv_curve(lin, lams)
    n_act = int(np.sum(lin.weights > 0))
    for i, lam in enumerate(lams):
        chi2 = dof = 0.0
        for c in range(3):
            a = lin.ops[c].toarray()
            w = lin.weights[:, c]
            h = a.T @ (w[:, None] * a) + lam * lin.lam_unit * lin.priors[c].toarray()
            infl = (np.sqrt(w)[:, None] * a) @ np.linalg.solve(h, a.T * np.sqrt(w)[None, :])
            xs = np.linalg.solve(h, a.T @ (w * lin.values[:, c]))
            chi2 += float(np.sum(w * (a @ xs - lin.values[:, c]) ** 2))
            dof += float(np.trace(infl))
        # (1e-5: the 1e-10 ridge that keeps unseen, weakly coupled texels factorisable)
        assert got.chi2[i] == pytest.approx(chi2, rel=1e-5)
        assert got.dof[i] == pytest.approx(dof, rel=1e-5)
        assert got.gcv[i] == pytest.approx(n_act * chi2 / (n_act - dof) ** 2, rel=1e-5)
    # satisfied censored rows carry no weight, so they are not counted as data
    assert n_act < lin.weights.size


def test_hutchinson_dof_agrees_with_exact():
    _, prob = _problem(64, 8, 0.02)
    x = np.asarray(F.fit_map(prob, prior_weight=1e-2, loss="l2").cube.faces)
    lin = linearize_problem(prob, x, "l2")
    lams = [1e-2, 1.0, 100.0]
    ex = gcv_curve(lin, lams, exact_limit=10**6)
    hu = gcv_curve(lin, lams, exact_limit=0, probes=64)
    assert np.allclose(hu.chi2, ex.chi2, rtol=1e-9)
    # Hutchinson's relative error ~ sqrt(2 / probes) at worst; these traces are dominated
    # by the diagonal, so it is far smaller (measured under 1 %).
    assert np.allclose(hu.dof, ex.dof, rtol=0.05), (hu.dof, ex.dof)
    assert np.all(np.diff(ex.dof) < 0)  # more prior, fewer effective parameters


def test_gcv_choice_is_close_to_the_best_map():
    """Same-model data: the GCV weight's map error is within 5 % of the best weight on a
    grid (measured 0.4 %); the heavy end of the grid is 60x worse, so a bad choice fails."""
    truth, prob = _problem(32, 8, 0.01)
    x = np.asarray(F.fit_map(prob, prior_weight=1e-2, loss="l2").cube.faces)
    lin = linearize_problem(prob, x, "l2")
    lam, curve = gcv_prior_weight(lin)
    tf = np.asarray(truth.faces, np.float64).reshape(-1, 3)
    seen = lin.data[1].diagonal() > 1e-3 * lin.data[1].diagonal().max()

    def err(lam):
        xs = np.stack([spla.splu(lin.hessian(c, lam)).solve(lin.rhs[c]) for c in range(3)], -1)
        return np.abs(xs - tf)[seen].mean() / tf[seen].mean()

    grid = np.exp(np.linspace(np.log(1e-6), np.log(1e3), 10))
    errs = np.array([err(v) for v in grid])
    assert err(lam) < 1.05 * errs.min(), (lam, err(lam), errs)
    assert errs[-1] > 10 * errs.min()
    assert curve.lams[0] < lam < curve.lams[-1]


def test_auto_when_discrepancy_is_unreachable_and_the_misfit_rule():
    """A misfit the noise does not describe (the noise given 10x too small): chi^2 / N
    cannot reach 1. ``auto`` says so and keeps the smallest weight; ``model_error``
    estimates the overdispersion from the least-smoothed fit (``c = chi^2_min / (N -
    dof)``, about 100 here) and applies the discrepancy principle to the rescaled noise:
    the weight is then about the one the true noise gives, times 100 (the data term in
    units of a noise 10x too small is 100x larger). ``misfit`` takes the largest weight
    within one chi^2 standard deviation of the best fit."""
    from envmap_jax.inverse.prior_weight import misfit_prior_weight

    _, prob = _problem(64, 8, 0.02)
    small = prob._replace(sigma=prob.sigma * 0.1, h_data=prob.h_data * 100.0)
    auto = F.fit_map(small, prior_weight="auto", loss="l2", prior="smooth")
    assert auto.rule.startswith("smallest weight"), auto.rule
    assert auto.prior_weight == pytest.approx(1e-6)
    fit = F.fit_map(small, prior_weight="model_error", loss="l2", prior="smooth")
    ok = F.fit_map(prob, prior_weight="auto", loss="l2", prior="smooth")
    assert fit.rule.startswith("discrepancy principle with the model error"), fit.rule
    assert ok.rule.startswith("discrepancy"), ok.rule
    # What the rule determines: the misfit, measured in the TRUE noise, is the discrepancy
    # principle's chi^2 = N (up to the search's 20 % band and the dof estimate).
    true_chi2 = fit.chi2 / 100.0 / fit.num_data
    ratio = fit.prior_weight / ok.prior_weight
    print("model_error: chi2/N in the true noise", true_chi2, "weights", fit.prior_weight, ok.prior_weight, "ratio", ratio)
    assert 0.7 < true_chi2 < 1.3  # measured 0.88
    # The weight itself: chi^2 is flat in log lam near the target, so the band allows a
    # wide range of weights; the order of magnitude is the data term's 100x.
    assert 10.0 < ratio < 1000.0  # measured 38
    lin = linearize_problem(small, np.asarray(fit.cube.faces), "l2")
    lam, curve = misfit_prior_weight(lin)
    got = gcv_curve(lin, [lam]).chi2[0]
    assert got == pytest.approx(curve["target_chi2"], rel=2e-3)
    assert curve["chi2"][0] < curve["target_chi2"] < curve["chi2"][-1]
    g = F.fit_map(small, prior_weight="gcv", loss="l2", prior="smooth")
    assert g.rule == "GCV" and g.gcv is not None
    with pytest.raises(ValueError, match="prior_weight"):
        F.fit_map(prob, prior_weight="lcurve")
