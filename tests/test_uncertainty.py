"""Posterior std: exact diagonal vs an independent dense brute force, Hutchinson vs exact,
and unseen directions (behind the ball) coming out uncertain."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from envmap_jax.maps.cubemap import CubeMap, texel_directions
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax import inverse as F
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball, render_samples
from envmap_jax.inverse.problem import linearize_problem, sparse_identity
from envmap_jax.inverse.uncertainty import posterior_std


def _problem(size=4, fov=30.0):
    truth = procedural_sky(size)
    view = ProbeView(48, 48, SphereCircle(24, 24, 20), fov)
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = render_samples(truth, smp)
    sig = jnp.full_like(y, 0.01)
    return F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), size), truth, smp, sig


def test_exact_std_matches_dense_bruteforce():
    prob, truth, smp, sig = _problem()
    lam = 1e-2
    std, method = posterior_std(prob, truth, lam, loss="l2", method="exact")
    assert method == "exact"
    # brute force: dense Jacobian of the lookup_cube model (not the sparse operator)
    n = 6 * 4 * 4
    for c in range(3):
        def model(v, c=c):
            x = jnp.zeros((6, 4, 4, 3)).at[..., c].set(v.reshape(6, 4, 4))
            return render_samples(CubeMap(x), smp)[:, c] / sig[:, c]
        j = np.asarray(jax.jacfwd(model)(jnp.zeros(n)), np.float64)
        pairs = np.asarray(F.edge_pairs(4))
        d = np.zeros((len(pairs), n))
        d[np.arange(len(pairs)), pairs[:, 0]] = 1
        d[np.arange(len(pairs)), pairs[:, 1]] = -1
        h = j.T @ j + lam / float(prob.map_scale) ** 2 * d.T @ d
        ref = np.sqrt(np.diag(np.linalg.inv(h)))
        np.testing.assert_allclose(np.asarray(std.faces)[..., c].ravel(), ref, rtol=1e-3)


def test_hutchinson_agrees_with_exact_and_unseen_is_uncertain():
    prob, truth, _, _ = _problem(size=8, fov=60.0)  # near camera: a ~26 degree blind cap
    ex, _ = posterior_std(prob, truth, 1e-2, loss="l2", method="exact")
    hu, label = posterior_std(prob, truth, 1e-2, loss="l2", method="hutchinson", probes=400)
    assert label.startswith("hutchinson")
    e, h = np.asarray(ex.faces), np.asarray(hu.faces)
    assert np.median(np.abs(h - e) / e) < 0.1
    # directions behind the ball (toward -Z, away from the camera) are never seen
    d = np.asarray(texel_directions(8))
    back = d[..., 2] < -0.98
    front = d[..., 2] > 0.5
    assert back.any()
    assert np.min(e[back]) > 10 * np.max(e[front])


def test_coarse_std_tracks_the_exact_one_where_the_data_hold_the_map():
    """coarse_posterior_std (the std of a face-S fit estimated on the face-S/2 problem and
    spread x2 over the finer texels) against the exact std at S, on the texels the photo
    determines: the same order, within a factor 1.5 for the middle 80 % (the scaling is
    what the pixel count per texel gives; measured on the 256^2 bench photo: median 1.06,
    10-90 % 0.81-1.29; here 0.90, 0.74-0.98)."""
    from envmap_jax.inverse.uncertainty import coarse_posterior_std, observed_texels

    truth = procedural_sky(16)
    view = ProbeView(96, 96, SphereCircle(48, 48, 44), None)
    smp = ball_samples(view, parse_ball("chrome"), spp=2)
    y = render_samples(truth, smp)
    data = F.ProbeData(smp, y, jnp.full_like(y, 0.01), jnp.zeros(y.shape, bool))
    prob = F.make_problem(data, 16)
    ex, _ = posterior_std(prob, truth, 1e-2, loss="l2", method="exact")
    co, label = coarse_posterior_std(prob, data, truth, 1e-2, 8, loss="l2")
    assert "at face 8" in label and co.faces.shape == ex.faces.shape
    e, c = np.asarray(ex.faces, np.float64), np.asarray(co.faces, np.float64)
    seen = observed_texels(e, truth.faces)
    assert seen.mean() > 0.5
    ratio = c.mean(-1)[seen] / e.mean(-1)[seen]
    lo, med, hi = np.percentile(ratio, [10, 50, 90])
    print("coarse / exact std on observed texels: 10/50/90 %", lo, med, hi)
    assert 1 / 1.5 < lo and hi < 1.5 and 0.8 < med < 1.25


def test_hutchinson_with_the_shared_ordering_equals_a_solve_per_channel():
    """posterior_std orders the first channel's H and reuses that ordering for the others
    (same pattern), solving its probes 16 at a time: the estimate equals a plain sparse
    solve of each channel with the same Rademacher probes."""
    prob, truth, _, _ = _problem(size=8, fov=60.0)
    lam, probes = 1e-2, 40
    hu, _ = posterior_std(prob, truth, lam, loss="l2", method="hutchinson", probes=probes, seed=3)
    lin = linearize_problem(prob, np.asarray(truth.faces), "l2")
    n = 6 * 8 * 8
    rng = np.random.default_rng(3)
    for c in range(3):
        h = lin.hessian(c, lam)
        h = (h + 1e-9 * float(h.diagonal().max()) * sparse_identity(n)).tocsc()
        v = rng.choice([-1.0, 1.0], size=(n, probes))
        ref = np.sqrt(np.maximum(np.mean(v * spla.spsolve(h, v), axis=1), 0.0))
        np.testing.assert_allclose(np.asarray(hu.faces)[..., c].ravel(), ref, rtol=2e-6)
