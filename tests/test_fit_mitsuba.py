"""No inverse crime: maps fitted to chrome-ball photos rendered by Mitsuba 3 (issue 5).

Mitsuba's path tracer renders the photo (perspective camera, conductor ``Cr`` ball = our
``chrome``, box filter) from a real Poly Haven map; ``fit_probe`` recovers the map; the
map is compared with the truth over the texels its posterior std calls observed, and by
the three-sphere protocol (diffuse / mirror spheres re-rendered by ``envmap_jax.render``
under both maps from the photo's viewpoint, sphere pixels only). Bounds are the values
measured with this setup (scripts/bench_fit_mitsuba.py) with margin; the numbers measured
when they were set are in the comments.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from envmap_jax import testing as E
from envmap_jax.inverse.resolution import texel_window

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "envmaps" / "polyhaven_1k"
FOV, FILL = 20.0, 0.85

try:
    VARIANT = E.mitsuba_variant()
except ImportError as exc:  # mitsuba missing or no usable backend
    pytest.skip(f"Mitsuba 3 is not available ({exc})", allow_module_level=True)


def _truth(name: str, height: int) -> np.ndarray:
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_latlong

    path = DATA / f"{name}_1k.hdr"
    if not path.exists():
        pytest.skip(f"real test data not available: {path}")
    return np.asarray(to_latlong(read_envmap(path), height).image, np.float64)


def _camera():
    from envmap_jax.render.camera import look_at

    return look_at((0.0, 0.0, E.probe_camera_distance(FOV, FILL)), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), FOV)


def _fit(truth, photo_size, spp, ldr=False, loss="l2"):
    """Mitsuba photo -> fit_probe; noise = 2 % of the local maximum (the representation error)."""
    from envmap_jax.inverse import choose_cube_size, fit_probe, photo_from_array

    hdr, circle = E.mitsuba_probe_photo(truth, "chrome", photo_size, FOV, FILL, spp)
    face = choose_cube_size(int(math.pi * circle[2] ** 2))
    if ldr:
        yy, xx = np.mgrid[:photo_size, :photo_size] + 0.5
        ball = np.hypot(xx - circle[0], yy - circle[1]) < circle[2]
        code, _ = E.ldr_photo(hdr, exposure=0.18 / float(np.median(hdr[ball].mean(-1))))
        photo = photo_from_array(code.astype(np.float32), hdr=False)
    else:
        photo = photo_from_array(hdr.astype(np.float32), hdr=True)
    photo = E.with_local_sigma(photo, 0.02, texel_window(circle[2], face))
    fit = fit_probe(photo, size=face, sphere="auto" if ldr else circle, fov=FOV, ball="chrome", model_error=0.0, loss=loss)
    return fit, circle


MATS_FAST = {"diffuse": "diffuse:0.8", "mirror": "mirror"}


def test_metrics_are_exposure_invariant_and_can_fail():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.1, 2.0, (8, 8, 3))
    assert E.si_rmse(3.7 * ref, ref) < 1e-12
    assert E.rgb_angular_error(0.2 * ref, ref) < 1e-6
    assert abs(E.aligned_psnr(5.0 * ref, ref) - E.aligned_psnr(ref, ref)) < 1e-6 or E.aligned_psnr(5.0 * ref, ref) > 200
    swapped = ref[..., ::-1]
    assert E.rgb_angular_error(swapped, ref) > 5.0 and E.si_rmse(swapped, ref) > 0.1
    # 90 degrees between pure red and pure green
    assert abs(E.rgb_angular_error(np.array([[[1.0, 0, 0]]]), np.array([[[0, 1.0, 0]]])) - 90.0) < 1e-9


def test_fit_mitsuba_photo_potsdamer_small():
    """128^2 HDR photo of a 128x64 map, face 8 (auto rule)."""
    truth = _truth("potsdamer_platz", 64)
    fit, _ = _fit(truth, 128, 16)
    m, _, _ = E.evaluate_fit(fit, truth, _camera(), 32, 4, MATS_FAST, oracle=False)
    print(VARIANT, m)
    assert m["face_size"] == 8
    assert m["observed_fraction"] > 0.5  # measured 0.60
    assert m["psnr_db"] > 32.0  # measured 34.8 dB
    assert np.allclose(m["power_ratio"], 1.0, atol=0.03)  # measured 1.006
    assert abs(m["exposure_scale"] - 1.0) < 0.03  # chrome Fresnel known: absolute scale
    assert m["spheres"]["diffuse"]["si_rmse"] < 0.01  # measured 0.0029
    assert m["spheres"]["diffuse"]["angular_deg"] < 0.1  # measured 0.014
    assert m["spheres"]["mirror"]["si_rmse"] < 0.12  # measured 0.071 (face 8: resolution-limited)


def test_fit_mitsuba_photo_keeps_the_sun_small():
    """rooitou_park: the sun carries most of the power; the fit must keep it (the diffuse
    sphere's colour depends on it). The photo's peak is 3e4 times its median, so the fit
    uses the area model (a texel of the sun's power, not a bilinear peak that holds too
    much: with it, power 1.31 and 1.29 degrees)."""
    truth = _truth("rooitou_park", 64)
    fit, _ = _fit(truth, 128, 16)
    m, _, _ = E.evaluate_fit(fit, truth, _camera(), 32, 4, {"diffuse": "diffuse:0.8"}, oracle=False)
    print(VARIANT, m)
    assert fit.report["model"]["interpolation"] == "area"
    assert 0.9 < float(np.mean(m["power_ratio"])) < 1.15  # measured 1.006
    assert m["spheres"]["diffuse"]["si_rmse"] < 0.05  # measured 0.031
    assert m["spheres"]["diffuse"]["angular_deg"] < 1.0  # measured 0.54


@pytest.mark.slow
@pytest.mark.parametrize("name,bounds", [
    # (psnr_min, diffuse si-RMSE max, diffuse angle max, power ratio range)
    # measured (bench, 64 spp): rooitou PSNR 35.1, si 0.018, angle 0.99 deg, power 1.17;
    # st_fagans PSNR 28.1, si 0.041, angle 0.92 deg, power 0.76 (lamps' energy partly lost)
    # Relative prior (session 2 default), 32 spp: rooitou PSNR 35.1, si 0.025, angle 1.35 deg,
    # power 1.29 (slightly worse at this size, where the plain prior's weight was pinned at
    # 1e-6; at 512^2 the plain prior's discrepancy weight smeared the sun: 16.2 deg, relative 1.07).
    # Area model for bright sources (session 3 default, both maps qualify): rooitou PSNR 47.3,
    # si 0.015, angle 0.36 deg, power 1.013; st_fagans PSNR 40.6, si 0.0031, angle 0.096 deg,
    # power 0.998.
    ("rooitou_park", (42.0, 0.03, 0.8, (0.9, 1.15))),
    ("st_fagans_interior", (36.0, 0.015, 0.4, (0.9, 1.1))),
])
def test_fit_mitsuba_photo_256(name, bounds):
    """256^2 HDR photo of a 256x128 map, face 16 (auto rule). The issue's diffuse targets
    (angle < 1 deg, si-RMSE < 0.05) are met with room; the bounds allow for the sampler
    (32 spp here) and the render size."""
    psnr_min, si_max, ang_max, (p_lo, p_hi) = bounds
    truth = _truth(name, 128)
    fit, _ = _fit(truth, 256, 32)
    m, _, _ = E.evaluate_fit(fit, truth, _camera(), 48, 4, MATS_FAST, oracle=False)
    print(VARIANT, name, m)
    assert m["face_size"] == 16
    assert m["psnr_db"] > psnr_min
    assert p_lo < float(np.mean(m["power_ratio"])) < p_hi
    assert m["spheres"]["diffuse"]["si_rmse"] < si_max
    assert m["spheres"]["diffuse"]["angular_deg"] < ang_max


@pytest.mark.slow
def test_fit_mitsuba_ldr_photo_auto_detection():
    """8-bit clipped sRGB photo: the ball is found automatically (within a pixel or so of
    the known outline) and clipped pixels enter as lower bounds."""
    truth = _truth("st_fagans_interior", 128)
    fit, circle = _fit(truth, 256, 32, ldr=True)
    sph = fit.report["sphere"]
    assert sph["source"] == "detected"
    assert math.hypot(sph["cx"] - circle[0], sph["cy"] - circle[1]) < 2.0  # measured 0.75 px
    assert abs(sph["r"] - circle[2]) < 2.0  # measured -0.95 px
    assert fit.report["model"]["clipped_fraction"] > 0.005  # censoring is exercised
    # Not asserted: about half the censored entries end more than 3 sigma below their
    # bound (measured 1675 of ~3200): a face-16 texel cannot be raised to a small clipped
    # lamp without over-predicting its unclipped neighbours.
    m, _, _ = E.evaluate_fit(fit, truth, _camera(), 48, 4, MATS_FAST, oracle=False)
    print(VARIANT, m)
    assert m["spheres"]["diffuse"]["angular_deg"] < 6.0  # measured 4.0 (clipped lamps: lower bounds only)
    assert m["spheres"]["diffuse"]["si_rmse"] < 0.25  # measured 0.13 (power 0.44: what the clipping hides)


@pytest.mark.slow
def test_fit_mitsuba_defaults_choose_face_and_prior_weight_from_the_data():
    """A Mitsuba-rendered mirror ball (128^2 photo of potsdamer_platz, outline given),
    every choice left to fit_probe's defaults: the face by GCV (the old
    fixed rule of 8 pixels per texel gave face 8). Scored at the face chosen, over the
    texels the photo determines, against the map rasterised there. A prior weight left at
    the search's floor is reported as a warning."""
    import jax.numpy as jnp

    from envmap_jax.inverse import fit_probe, photo_from_array
    from envmap_jax.maps.convert import to_cube
    from envmap_jax.maps.latlong import LatLong

    truth = _truth("potsdamer_platz", 128)
    hdr, circle = E.mitsuba_probe_photo(truth, "mirror", 128, FOV, FILL, 32)
    fit = fit_probe(photo_from_array(hdr.astype(np.float32), hdr=True), sphere=circle, fov=FOV, ball="mirror")
    rep = fit.report
    ref = np.asarray(to_cube(LatLong(jnp.asarray(truth, jnp.float32)), fit.map.size).faces, np.float64)
    est = np.asarray(fit.map.faces, np.float64)
    obs = E.observed_texels(np.asarray(fit.uncertainty.faces), est)
    rel = np.median(np.abs(est - ref)[obs] / np.maximum(ref[obs], 1e-6))
    print(VARIANT, "face", fit.map.size, "levels", rep.face.levels, "prior weight", rep.prior_weight, "median", rel)
    # Measured: levels 16, 32 -> 32 (the two finest first; 32 pays, so 8 is not tried).
    assert max(lv.size for lv in rep.face.levels) >= fit.map.size >= 16
    assert fit.map.size in [lv.size for lv in rep.face.levels]
    assert rel < 0.05  # measured 0.032 at the floor weight (0.0135 with prior_weight="model_error")
    assert rep.prior_weight.at_floor == any("lower bound" in w for w in rep.warnings)
