"""Clipped lights and the grey ball (envmap_jax/inverse/grey_ball.py).

The closed forms (the mirror ball's constant solid angle per pixel, the power solve on
exact data) are checked directly; the whole method on an 8-bit photo of a chrome ball and
an 18 % grey ball rendered by Mitsuba 3 under a map with a 2e5 sun (issue 11's target:
the sun's power within 25 %, diffuse angular error under 2 degrees).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.inverse.grey_ball import (
    ClippedLight, GreyBall, GreyBallRows, clipped_lights, clipped_message, fit_clipped_powers, grey_ball_rows,
)
from envmap_jax.inverse.model import ProbeView, SphereCircle, parse_ball
from envmap_jax.inverse.photo import photo_from_array
from envmap_jax.lighting.irradiance import irradiance
from envmap_jax.maps.cubemap import CubeMap, texel_directions, texel_solid_angles
from envmap_jax.maps.probe_maps import mirrorball_ab_to_dir
from envmap_jax.maps.sphere import fibonacci_sphere


def test_mirror_ball_solid_angle_per_pixel_is_four_over_r_squared():
    # The bound rests on d omega / dA = 4 / R^2 (orthographic mirror ball): check it by
    # the Jacobian of the mapping (float64 central differences) across the ball, rim included.
    rng = np.random.default_rng(0)
    rho = np.sqrt(rng.uniform(0.0, 0.999**2, 200))
    phi = rng.uniform(0.0, 2 * np.pi, 200)
    a, b, h = rho * np.cos(phi), rho * np.sin(phi), 1e-6

    da = (_mirror64(a + h, b) - _mirror64(a - h, b)) / (2 * h)
    db = (_mirror64(a, b + h) - _mirror64(a, b - h)) / (2 * h)
    area = np.linalg.norm(np.cross(da, db), axis=-1)  # sr per unit of normalised image area
    np.testing.assert_allclose(area, 4.0, rtol=1e-5)


def _mirror64(a, b):
    """float64 mirror-ball direction (docs/conventions.md): n = (a, b, sqrt(1 - a^2 - b^2)),
    r = 2 (n . v) n - v with v = +Z."""
    nz = np.sqrt(1.0 - a * a - b * b)
    n = np.stack([a, b, nz], axis=-1)
    return 2.0 * nz[..., None] * n - np.array([0.0, 0.0, 1.0])


def test_mirror64_matches_the_library_mapping():
    a, b = np.array([0.1, -0.5, 0.7]), np.array([0.3, 0.2, -0.6])
    lib = np.asarray(mirrorball_ab_to_dir(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)), np.float64)
    np.testing.assert_allclose(lib, _mirror64(a, b), atol=1e-6)


def test_powers_recovered_exactly_from_a_grey_ball_of_exact_data():
    # A smooth sky plus two lights confined to a few texels; the grey ball's pixels are the
    # exact forward model, so the solve must return the lights' powers (to float32 rounding).
    size = 16
    dirs = np.asarray(texel_directions(size), np.float64)
    sky = 0.5 + 0.3 * np.clip(dirs[..., 1:2], 0, None) * np.array([0.6, 0.8, 1.0])
    omega = np.asarray(texel_solid_angles(size), np.float64)
    true = []
    faces = sky.copy()
    for d, p in (((0.4, 0.6, 0.7), (9.0, 8.0, 7.0)), ((-0.8, 0.3, 0.5), (1.5, 0.5, 0.2))):
        d = np.asarray(d) / np.linalg.norm(d)
        tex = np.zeros((6, size, size), bool)
        tex.reshape(-1)[np.argmax(dirs.reshape(-1, 3) @ d)] = True
        faces[tex] = np.asarray(p) / omega[tex].sum()
        centre = dirs[tex][0]
        true.append((centre, tex, np.asarray(p)))
    cube = CubeMap(jnp.asarray(faces, jnp.float32))
    normals = fibonacci_sphere(600)
    normals = normals[normals[:, 2] > 0.05]
    albedo = 0.18
    value = albedo / np.pi * np.asarray(irradiance(cube, jnp.asarray(normals, jnp.float32), method="exact"), np.float64)
    rows = GreyBallRows(jnp.asarray(normals, jnp.float32), value, np.full_like(value, 1e-4))
    # the chrome fit saw only a bound in the light texels: zero there
    seen = faces.copy()
    lights = []
    for centre, tex, p in true:
        seen[tex] = 0.1
        lights.append(ClippedLight(centre, tex, float(omega[tex].sum()), 0.05 * p, 0.05 * p, "lower bound", 1))
    fit = fit_clipped_powers(CubeMap(jnp.asarray(seen, jnp.float32)), tuple(lights), rows, albedo)
    got = {round(float(l.direction[0]), 3): l.power for l in fit.lights}
    for centre, _, p in true:
        # the point-light model of a one-texel light: exact but for the texel's extent
        np.testing.assert_allclose(got[round(float(centre[0]), 3)], p, rtol=2e-3)
    assert fit.lights[0].power.sum() > fit.lights[1].power.sum()  # brightest first
    assert fit.chi2_per_datum < 1.0 and all(l.source == "grey ball" for l in fit.lights)


def test_a_power_is_never_below_its_bound():
    # Data that want less than the bound: the solve keeps the bound (censoring is a fact).
    normals = fibonacci_sphere(200)
    normals = normals[normals[:, 2] > 0.05]
    d = np.array([0.0, 0.6, 0.8])
    tex = np.zeros((6, 8, 8), bool)
    tex[4, 2, 4] = True
    light = ClippedLight(d, tex, 0.03, np.array([2.0, 2.0, 2.0]), np.array([2.0, 2.0, 2.0]), "lower bound", 3)
    rows = GreyBallRows(jnp.asarray(normals, jnp.float32), np.zeros((len(normals), 3)), np.full((len(normals), 3), 0.01))
    fit = fit_clipped_powers(CubeMap(jnp.zeros((6, 8, 8, 3))), (light,), rows, 0.18)
    np.testing.assert_allclose(fit.lights[0].power, 2.0)


def test_grey_ball_checks_its_inputs():
    with pytest.raises(ValueError, match="albedo"):
        GreyBall(SphereCircle(10, 10, 5), 1.5)
    with pytest.raises(ValueError, match="radius"):
        GreyBall(SphereCircle(10, 10, 0), 0.18)
    photo = photo_from_array(np.full((32, 32, 3), 0.5, np.float32), hdr=True, noise=0.01)
    view = ProbeView(32, 32, SphereCircle(16, 16, 10), None)
    from envmap_jax.errors import SphereNotFoundError

    with pytest.raises(SphereNotFoundError, match="leaves"):
        grey_ball_rows(view, photo, GreyBall(SphereCircle(30, 16, 10)))
    with pytest.raises(SphereNotFoundError, match="usable pixels"):
        grey_ball_rows(view, photo, GreyBall(SphereCircle(16, 16, 2)))
    assert clipped_lights(view, photo, parse_ball("chrome"), 8) == ()
    assert clipped_message((), grey=False) is None


@pytest.fixture(scope="module")
def two_balls():
    """The 8-bit Mitsuba photo of a chrome and an 18 % grey ball under the procedural sky
    with a 2e5 sun (and three lamps), exposed for the grey ball (a photographer's choice:
    the grey ball unclipped, the sun and the lamps clipped on the chrome ball)."""
    try:
        from envmap_jax.testing.photos import mitsuba_variant

        mitsuba_variant()
    except ImportError as exc:
        pytest.skip(f"Mitsuba 3 is not available ({exc})")
    from helpers import mitsuba_two_ball_photo

    from envmap_jax.maps.procedural import default_sky, procedural_sky
    from envmap_jax.testing.photos import ldr_photo

    sky = default_sky(sun_radiance=2e5)
    truth = np.asarray(procedural_sky(256, kind="latlong", sky=sky).image, np.float64)
    # Balls six radii apart (centre to centre), as they stand on set: each sees the other
    # as a 9.6-degree disc. (At 2.5 radii, a 24-degree disc of the other ball in each
    # map, which the model does not know, the diffuse error was 2.4 degrees.)
    hdr, chrome, grey = mitsuba_two_ball_photo(truth, width=416, separation=3.0, spp=64)
    yy, xx = np.mgrid[: hdr.shape[0], : hdr.shape[1]] + 0.5
    on_grey = np.hypot(xx - grey[0], yy - grey[1]) < 0.92 * grey[2]
    # the path tracer's caustics through the chrome ball put a few fireflies on the grey
    # ball: expose its 99.5th percentile, not its maximum, at 0.9
    exposure = 0.9 / float(np.percentile(hdr[on_grey], 99.5))
    code, _ = ldr_photo(hdr, exposure=exposure)
    return photo_from_array(code.astype(np.float32), hdr=False), chrome, grey, sky, truth, exposure


@pytest.mark.slow
def test_grey_ball_recovers_a_clipped_sun_mitsuba(two_balls, tmp_path):
    """Through the command line: ``fit PHOTO --grey-ball CX,CY,R`` writes the map with the
    sun's power solved from the grey ball, and the report says so."""
    import json

    from envmap_jax.cli import main
    from envmap_jax.io import read_envmap, write_image
    from envmap_jax.maps.convert import to_cube
    from envmap_jax.maps.latlong import LatLong
    from envmap_jax.testing.metrics import rgb_angular_error

    photo, chrome, grey, sky, truth, exposure = two_balls
    png = tmp_path / "two_balls.png"
    write_image(str(png), np.asarray(photo.linear, np.float32))  # sRGB-encoded to the same 8-bit codes
    out, rep = tmp_path / "env.exr", tmp_path / "env.json"
    argv = ["fit", str(png), "--out", str(out), "--report", str(rep), "--fov", "12.4", "--size", "32",
            "--sphere", ",".join(f"{v:.4f}" for v in chrome), "--grey-ball", ",".join(f"{v:.4f}" for v in grey)]
    assert main(argv) == 0
    report = json.loads(rep.read_text())
    record = report["details"]["clipped_lights"] if "details" in report else report["clipped_lights"]
    fitted = read_envmap(str(out))

    sun = sky.lights[0]
    sun_dir = np.asarray(sun.direction) / np.linalg.norm(sun.direction)
    est = max(record["lights"], key=lambda l: float(np.dot(l["direction"], sun_dir)))
    true_power = np.asarray(sun.power) * exposure  # the map is in the photo's units
    ratio = np.asarray(est["power"]) / true_power
    normals = fibonacci_sphere(3000)
    normals = jnp.asarray(normals[normals[:, 2] > 0], jnp.float32)  # what the camera's side sees
    e_true = np.asarray(irradiance(to_cube(LatLong(jnp.asarray(truth, jnp.float32)), 64), normals, method="exact"))
    err = rgb_angular_error(np.asarray(irradiance(fitted, normals, method="exact"))[None], e_true[None])
    print("sun power ratio", ratio, "bound ratio", np.asarray(est["power_lower_bound"]) / true_power,
          "diffuse deg", err, "grey chi2/N", record["grey_ball"]["chi2_per_datum"])
    assert math.degrees(math.acos(min(1.0, float(np.dot(est["direction"], sun_dir))))) < 2.0
    assert est["power_from"] == "grey ball" and record["grey_ball"]["albedo"] == pytest.approx(0.18)
    assert np.all(np.abs(ratio - 1.0) < 0.25)  # measured 0.99
    assert err < 2.0  # measured 1.07 deg (the chrome ball alone: 11.4 deg)
    # the chrome ball alone proves almost nothing of the sun's power: its bound is far below it
    assert np.all(np.asarray(est["power_lower_bound"]) < 0.01 * true_power)  # measured 3.3e-4 of it
    # every bound is a true bound: no clipped light is claimed brighter than it can be shown to be
    for light in record["lights"]:
        d = np.asarray(light["direction"])
        nearest = max(sky.lights, key=lambda L: float(d @ (np.asarray(L.direction) / np.linalg.norm(L.direction))))
        assert np.all(np.asarray(light["power_lower_bound"]) <= np.asarray(nearest.power) * exposure * 1.02)


def test_fit_without_a_grey_ball_warns_of_a_clipped_light(capsys):
    # An 8-bit orthographic photo of the analytic sky whose sun clips: the command's one
    # warning line gives the bound and names the flag.
    from envmap_jax.inverse import fit_probe
    from envmap_jax.inverse.pipeline import FitWarning
    from envmap_jax.maps.procedural import DiscLight, ProceduralSky
    from envmap_jax.testing.photos import analytic_probe_photo

    sun = DiscLight(np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81]), 3.0, np.array([400.0, 380.0, 350.0]))
    sky = ProceduralSky(np.array([0.3, 0.5, 1.0]), np.array([1.0, 1.05, 1.1]), np.array([0.9, 0.95, 1.0]), (sun,))
    hdr, view = analytic_probe_photo(sky, 48, 20.0, noise=0.0)
    lin = np.asarray(hdr.linear)
    code = np.clip(lin / (2.0 * np.median(lin[lin > 0.1])), 0, 1)  # the sky at half scale, the sun far above
    photo = photo_from_array((np.round(code * 255) / 255).astype(np.float32), hdr=False, response=1.0)
    with pytest.warns(FitWarning, match=r"brightest light is clipped: its power is at least .*--grey-ball"):
        fit = fit_probe(photo, sphere=tuple(view.circle), fov=20.0, size=8, uncertainty=False)
    rec = fit.report.details["clipped_lights"]
    assert rec["grey_ball"] is None and rec["lights"] and rec["lights"][0]["power_from"] == "lower bound"
