"""The batched fit (envmap_jax.inverse.batch): one compiled program per group, vmapped over
photos and sharded over devices; against a loop of fit_map and against the true scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from envmap_jax import inverse as F
from envmap_jax.errors import PhotoError
from envmap_jax.inverse import batch as B
from envmap_jax.inverse.resolution import texel_window
from envmap_jax.maps.procedural import DiscLight, ProceduralSky, procedural_sky

from helpers import orthographic_probe_photo

ROOT = Path(__file__).resolve().parents[1]

# Balls of different sizes and places in 64^2 frames: all on the canonical radius 27.
CIRCLES = [(32.0, 32.0, 29.5), (30.0, 33.0, 27.3), (34.0, 31.0, 30.2), (31.5, 32.5, 28.1)]


def scene(i: int) -> ProceduralSky:
    """A sky, a ground and one broad lamp (20 degrees radius) whose direction depends on ``i``."""
    d = np.array([np.sin(0.5 * i), 0.6, np.cos(0.5 * i)])
    return ProceduralSky(np.array([0.3, 0.5, 1.0]), np.array([1.0, 1.05, 1.1]), np.array([0.25, 0.2, 0.15]),
                         (DiscLight(d / np.linalg.norm(d), 20.0, np.array([3.0, 2.5, 2.0])),))


def photos_of(circles, seed0: int = 0, size: int = 64):
    return [orthographic_probe_photo(scene(seed0 + i), size, size, c, seed=seed0 + i) for i, c in enumerate(circles)]


def reference_problem(photo, circle, group: B.GroupFit, size: int, config: F.FitConfig = F.FitConfig()):
    """The problem of one photo on the group's canonical ball, built by the public layers
    one by one (canonical photo -> samples -> data -> make_problem)."""
    canon, view = B.canonical_photo(photo, F.SphereCircle(*circle), group.radius)
    smp = F.ball_samples(view, F.parse_ball(config.ball), spp=config.spp, margin=group.margin, face_size=size)
    data = F.probe_data(canon, smp, model_error=config.provisional_model_error, window=texel_window(group.radius, size))
    return F.make_problem(data, size, group.interpolation)


@pytest.fixture(scope="module")
def four():
    photos = photos_of(CIRCLES)
    return photos, B.fit_probes(photos, spheres=CIRCLES, size=8, prior_weight=1.0)


def test_batch_equals_a_loop_of_fit_map_and_recovers_the_scene(four):
    """The vmapped program gives what fit_map gives photo by photo on the same problems
    (same face 8, same weight 1): measured 4e-7 of the peak; asserted 1e-5 (float32
    rounding of differently batched reductions). And the maps are the analytic scene's
    (area-averaged texels) on the texels the ball sees: median relative error 0.7-0.8 %,
    relative L1 4.5-5.6 % (the lamp's rim, a discontinuity a face-8 texel straddles,
    holds the worst texels), their total radiance within 0.6 %; asserted 2 %, 8 %, 2 %."""
    photos, fit = four
    assert len(fit.groups) == 1
    g = fit.groups[0]
    assert g.radius == 27 and g.face.size == 8 and g.prior_weight.value == 1.0
    assert g.face.rule == "given" and g.prior_weight.rule == "given"
    assert fit.faces.shape == (4, 6, 8, 8, 3)
    for i, (ph, c) in enumerate(zip(photos, CIRCLES)):
        prob = reference_problem(ph, c, g, 8)
        ref = F.fit_map(prob, prior_weight=1.0)
        a, b = np.asarray(ref.cube.faces, np.float64), np.asarray(fit.maps[i].faces, np.float64)
        assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()
        assert fit.chi2_per_datum[i] == pytest.approx(ref.chi2 / ref.num_data, rel=1e-4)
        assert fit.steps[i] == ref.steps and fit.converged[i]
        truth = np.asarray(procedural_sky(8, sky=scene(i)).faces, np.float64)
        h = np.asarray(prob.h_data)
        seen = h > 0.05 * np.median(h[h > 0])
        err = np.abs(b - truth)[seen]
        assert np.median(err / truth[seen]) < 0.02
        assert err.sum() / truth[seen].sum() < 0.08
        assert b[seen].sum() / truth[seen].sum() == pytest.approx(1.0, abs=0.02)


def test_one_compilation_per_group():
    """Two canonical radii (27 and 19) make two groups; each group's program is traced
    once, and a second batch of the same shapes (other photos) traces nothing new."""
    circles = [(32.0, 32.0, 29.0), (31.0, 32.0, 28.0), (33.0, 32.0, 28.5), (32.0, 30.0, 20.5), (30.0, 33.0, 21.0)]
    n0 = B.trace_count()
    fit = B.fit_probes(photos_of(circles), spheres=circles, size=8, prior_weight=1.0)
    assert B.trace_count() - n0 == 2
    assert [g.radius for g in fit.groups] == [19, 27]
    assert [g.indices for g in fit.groups] == [(3, 4), (0, 1, 2)]
    assert list(fit.group) == [1, 1, 1, 0, 0]
    n1 = B.trace_count()
    again = B.fit_probes(photos_of(circles, seed0=10), spheres=circles, size=8, prior_weight=1.0)
    assert B.trace_count() == n1
    assert np.all(again.converged) and not np.allclose(np.asarray(again.faces), np.asarray(fit.faces))


def test_group_choices_are_medians_of_the_per_photo_rules():
    """size and prior weight left to the data: the group's face is the lower median of
    choose_face's per-photo choices and its weight the geometric median of fit_map's
    discrepancy weights on the representatives; the middle one is reproduced by fit_map
    on the reference problem."""
    circles = CIRCLES[:3]
    photos = photos_of(circles)
    fit = B.fit_probes(photos, spheres=circles, face_sizes=(4, 8), choose_from=3)
    g = fit.groups[0]
    assert g.representatives == (0, 1, 2)
    sizes = sorted(s for s, _ in g.choices)
    assert g.face.size == sizes[1] and g.face.rule.startswith("lower median")
    lams = [w for _, w in g.choices]
    assert g.prior_weight.value == pytest.approx(float(np.exp(np.median(np.log(lams)))), rel=1e-12)
    assert "geometric median" in g.prior_weight.rule
    ref = F.fit_map(reference_problem(photos[1], circles[1], g, g.face.size), prior_weight="auto")
    assert ref.prior_weight == pytest.approx(lams[1], rel=1e-4)


_SHARDED = r"""
import json, sys
import numpy as np, jax
sys.path.insert(0, {tests!r})
from test_batch import CIRCLES, photos_of
from envmap_jax.inverse import batch as B
photos = photos_of(CIRCLES)
one = B.fit_probes(photos, spheres=CIRCLES, size=8, prior_weight=1.0)
mesh = B.batch_mesh()
many = B.fit_probes(photos, spheres=CIRCLES, size=8, prior_weight=1.0, mesh=mesh)
three = B.fit_probes(photos[:3], spheres=CIRCLES[:3], size=8, prior_weight=1.0, mesh=mesh)
f = many.groups[0].faces
a, b, c = (np.asarray(x.faces, np.float64) for x in (one, many, three))
print(json.dumps({{
    "devices": len(jax.devices()), "mesh": int(mesh.shape["batch"]),
    "named": isinstance(f.sharding, jax.sharding.NamedSharding),
    "spec": f.sharding.spec == jax.sharding.PartitionSpec("batch"),
    "shard_devices": sorted(s.device.id for s in f.addressable_shards),
    "shard_rows": [int(s.data.shape[0]) for s in f.addressable_shards],
    "rel": float(np.abs(a - b).max() / np.abs(a).max()), "rel_padded": float(np.abs(a[:3] - c).max() / np.abs(a).max()),
    "chi2": float(np.abs(one.chi2_per_datum - many.chi2_per_datum).max()),
    "steps_equal": bool(np.array_equal(one.steps, many.steps)), "padded_shape": list(c.shape)}}))
"""


def test_sharded_over_four_devices_matches_one_device():
    """A 4-device CPU mesh (XLA's host-platform device count, in a subprocess): the batch
    axis is split one photo per device, and the result is the single-device one (measured
    1.6-2.4e-7 of the peak; asserted 1e-5). Three photos are padded to four and cut back."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    code = _SHARDED.format(tests=str(ROOT / "tests"))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["mesh"] == 4
    assert out["named"] and out["spec"]
    assert out["shard_devices"] == [0, 1, 2, 3] and out["shard_rows"] == [1, 1, 1, 1]
    assert out["rel"] < 1e-5 and out["rel_padded"] < 1e-5 and out["chi2"] < 1e-4 and out["steps_equal"]
    assert out["padded_shape"] == [3, 6, 8, 8, 3]


def test_bad_input_is_refused_before_any_work(tmp_path):
    missing = [str(tmp_path / "a.exr"), str(tmp_path / "b.exr")]  # never read: the checks come first
    with pytest.raises(ValueError, match="no photo"):
        B.fit_probes([])
    with pytest.raises(ValueError, match="1 outlines for 2 photos"):
        B.fit_probes(missing, spheres=[(10, 10, 5)])
    with pytest.raises(ValueError, match="not one for all"):
        B.fit_probes(missing, spheres=(10, 10, 5))
    with pytest.raises(ValueError, match="list of paths"):
        B.fit_probes(missing[0])
    with pytest.raises(ValueError, match="model='cube'"):
        B.fit_probes(missing, model="sh")
    with pytest.raises(ValueError, match="roughness"):
        B.fit_probes(missing, roughness="fit")
    with pytest.raises(ValueError, match="'batch' axis"):
        B.fit_probes(missing, mesh=jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("x",)))
    small = photos_of([(16.0, 16.0, 12.0)], size=32)
    with pytest.raises(PhotoError, match="at least 16 px"):
        B.fit_probes(small, spheres=[(16.0, 16.0, 12.0)], size=8, prior_weight=1.0)


def test_resampled_noise_is_the_std_of_the_resampled_image():
    """The noise of the canonical photo: the resampling is a linear map ``M`` (found by
    resampling each one-hot image through registration.resample_to_circle itself), so a
    pixel's std is ``sqrt(sum_j M_ij^2 sigma_j^2)``; resampled_noise gives it to float32
    rounding, and it is below the interpolated sigma (2/3 of it on average)."""
    from envmap_jax.inverse.registration import resample_to_circle

    h = w = 12
    sigma = np.random.default_rng(1).uniform(0.5, 2.0, (h, w, 1))
    src, dst = F.SphereCircle(6.3, 5.8, 4.9), F.SphereCircle(5.0, 5.0, 4.0)
    cols = []
    for j in range(h * w):
        e = np.zeros(h * w)
        e[j] = 1.0
        cols.append(resample_to_circle(e.reshape(h, w, 1), src, dst, (10, 10))[0].reshape(-1))
    m = np.stack(cols, axis=1)  # (100, 144)
    ref = np.sqrt(np.square(m) @ np.square(sigma.reshape(-1)))
    got = B.resampled_noise(sigma, src, dst, (10, 10)).reshape(-1)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    interp = resample_to_circle(sigma, src, dst, (10, 10))[0].reshape(-1)
    assert np.all(got <= interp * (1 + 1e-6)) and 0.55 < np.mean(got / interp) < 0.8
