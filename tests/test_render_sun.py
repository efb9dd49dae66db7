"""Glossy spheres under maps with a sun, against Mitsuba 3 (tests/sun_scenes.py).

The fast path (lights + residual, lighting.split_specular) at 64^2, roughness 0.1 / 0.3 /
0.6, the sun in front of / beside / behind the ball, procedural (1e5 sun) and rooitou_park
(its own sun): mean per-pixel error <= 2 % and 99th percentile <= 10 % on the sphere.

CI runs two cases (the ring case, sun behind at r = 0.6, and rooitou's sun in front at
r = 0.3); the whole 18-case grid runs with ``ENVMAP_SUN_GRID=1`` (and in
scripts/bench_render.py). Mitsuba references are cached in results/mitsuba_refs/.
"""

from __future__ import annotations

import os

import pytest

pytest.importorskip("mitsuba")

import jax.numpy as jnp  # noqa: E402

import sun_scenes as ss  # noqa: E402
import test_render_mitsuba as mt  # noqa: E402
from envmap_jax.lighting.split_specular import prefilter_split  # noqa: E402
from envmap_jax.maps.latlong import LatLong  # noqa: E402
from envmap_jax.render import camera as cam  # noqa: E402
from envmap_jax.render.render import render  # noqa: E402

CI_CASES = [("procedural", "behind", 0.6), ("rooitou", "front", 0.3)]
GRID = [(s, p, r) for s in ("procedural", "rooitou") for p in ss.SUN_PLACES for r in (0.1, 0.3, 0.6)]
# The residual's samples are the default's (residual_sample_count: N = 256 / 128 / 64 at r =
# 0.1 / 0.3 / 0.6; at these 4 spp each sub-pixel point takes a run of N / 2 of one Sobol set).
# Measured on the grid (mean / p99): worst rooitou, sun behind, r = 0.3 (0.94 % / 8.09 %);
# at r = 0.1 0.57-0.75 % / 4.66-6.07 % on rooitou.


def _check(scene, place, roughness):
    env_np = ss.sun_map(scene, place)
    if env_np is None:
        pytest.skip("real test data not available: ../shared/data/envmaps/polyhaven_1k/rooitou_park_1k.hdr")
    ref = ss.mitsuba_reference(env_np, roughness)
    env = LatLong(jnp.asarray(env_np, jnp.float32))
    pre = prefilter_split(env, roughness)
    img = render(env, "sphere", f"ggx:{roughness}", cam.look_at(mt.EYE, mt.TARGET, mt.UP, mt.FOV), 64, 64, 4,
                 prefiltered=pre)
    mean, p99 = ss.sphere_errors(img, ref, mt._sphere_interior(64, 64))
    print(f"{scene} sun {place} r={roughness}: mean {100 * mean:.2f} % p99 {100 * p99:.2f} % "
          f"({pre.describe()['num_lights']} lights)")
    return mean, p99


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.parametrize("scene,place,roughness", CI_CASES)
def test_glossy_sun_sphere_matches_mitsuba(scene, place, roughness):
    mean, p99 = _check(scene, place, roughness)
    # Measured (AMD EPYC, llvm_ad_rgb references): procedural behind 0.6: 1.02 % / 4.73 %;
    # rooitou front 0.3: 0.90 % / 6.29 %.
    assert mean <= 0.02 and p99 <= 0.10, (mean, p99)


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.skipif(os.environ.get("ENVMAP_SUN_GRID") != "1", reason="the full 18-case grid: ENVMAP_SUN_GRID=1")
@pytest.mark.parametrize("scene,place,roughness", GRID)
def test_glossy_sun_grid_matches_mitsuba(scene, place, roughness):
    mean, p99 = _check(scene, place, roughness)
    assert mean <= 0.02 and p99 <= 0.10, (mean, p99)
