"""The command line: real runs of `envmap-jax` in a subprocess, outputs checked by reading them back."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import envmap_jax as E
from envmap_jax.io import read_envmap, write_envmap

CLI = [sys.executable, "-m", "envmap_jax.cli"]


def run(*args, cwd):
    return subprocess.run(CLI + [str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture
def sky(tmp_path):
    path = tmp_path / "sky.exr"
    write_envmap(path, E.procedural_sky(16, "latlong"))
    return path


def test_info_text_and_json(sky, tmp_path):
    r = run("info", sky, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "latlong" in r.stdout
    r = run("info", sky, "--json", cwd=tmp_path)
    info = json.loads(r.stdout)
    assert info["layout"] == "latlong" and info["width"] == 32 and info["height"] == 16
    assert info["nonfinite"] == 0
    img = np.asarray(read_envmap(sky).image)
    np.testing.assert_allclose(info["max"], img.reshape(-1, 3).max(0), rtol=1e-3)


@pytest.mark.parametrize("to,ext", [("cube", "exr"), ("cross-h", "hdr"), ("cross-v", "exr"), ("strip", "exr"),
                                     ("mirrorball", "exr"), ("angular", "exr"), ("latlong", "hdr")])
def test_convert_layouts_read_back(sky, tmp_path, to, ext):
    out = tmp_path / f"out_{to}.{ext}"
    size = 48 if to in ("mirrorball", "angular") else 8
    r = run("convert", sky, out, "--to", to, "--size", size, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    layout = {"cube": "auto", "latlong": "auto"}.get(to, to)
    env = read_envmap(out, layout=layout if to in ("mirrorball", "angular") else "auto")
    src = read_envmap(sky)
    # energy is preserved by every conversion (the probes lose the rim only a little)
    from envmap_jax.maps.latlong import texel_solid_angles

    w = np.asarray(texel_solid_angles(16))[..., None]
    e_src = float(np.sum(np.asarray(E.to_latlong(src, 16).image) * w))
    e_out = float(np.sum(np.asarray(E.to_latlong(env, 16).image) * w))
    assert abs(e_out / e_src - 1) < (0.05 if to in ("mirrorball", "angular") else 0.02), (to, e_out, e_src)


def test_convert_faces_and_rotation_and_convention(sky, tmp_path):
    r = run("convert", sky, tmp_path / "f_{face}.exr", "--to", "faces", "--size", 8, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(tmp_path)) == sorted(["sky.exr"] + [f"f_{n}.exr" for n in ("px", "nx", "py", "ny", "pz", "nz")])
    r = run("convert", sky, tmp_path / "rot.exr", "--to", "latlong", "--rotate", "180,0,0", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run("convert", sky, tmp_path / "sky_usc.exr", "--to", "latlong", "--convention", "skylibs", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rot = np.asarray(read_envmap(tmp_path / "rot.exr").image)
    usc = np.asarray(read_envmap(tmp_path / "sky_usc.exr").image)
    # A 180-degree yaw of our map is the skylibs (centre -Z) storage of it: the convention
    # change is an exact column roll, the rotation a resampling (area means of the bilinear
    # interpolant, which blurs the lamps a little). The sky itself only depends on y, so
    # compare the radiance centroids, which the sun and lamps pull off the axis.
    from envmap_jax.maps.latlong import texel_directions, texel_solid_angles

    d = np.asarray(texel_directions(16)) * np.asarray(texel_solid_angles(16))[..., None]
    centroid = lambda img: np.einsum("hwc,hwk->k", img, d)
    plain = np.asarray(read_envmap(sky).image)
    flip = np.array([-1.0, 1.0, -1.0])
    for img in (rot, usc):
        np.testing.assert_allclose(centroid(img), flip * centroid(plain), atol=2e-2 * np.abs(centroid(plain)).max())
    assert np.abs(centroid(plain)[[0, 2]]).max() > 1.0  # the centroid is off-axis, so the check bites


def test_bad_input_one_line_nonzero_and_no_output(sky, tmp_path):
    cases = [
        ("info", tmp_path / "missing.exr"),
        ("convert", sky, sky, "--to", "latlong"),
        ("convert", sky, tmp_path / "no_dir" / "x.exr", "--to", "cube"),
        ("convert", sky, tmp_path / "x.exr", "--to", "latlong", "--rotate", "1,2"),
        ("convert", sky, tmp_path / "x.exr", "--to", "latlong", "--convention", "unity"),
    ]
    (tmp_path / "corrupt.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 8 +X 16\n\x02\x02")
    cases.append(("info", tmp_path / "corrupt.hdr"))
    before = sky.read_bytes()
    for args in cases:
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.returncode, r.stderr)
        lines = [l for l in r.stderr.splitlines() if l.strip() and not l.startswith("libpng")]
        assert len(lines) == 1 and "error" in lines[0], (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert sky.read_bytes() == before  # the input was never touched
    assert not (tmp_path / "x.exr").exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temporary left behind


def test_nonfinite_input_is_refused(tmp_path):
    img = np.ones((8, 16, 3), np.float32)
    img[2, 3, 1] = np.nan
    img[4, 5, 0] = np.inf
    from envmap_jax.io import write_image

    write_image(tmp_path / "nan.exr", img, nonfinite="replace")  # only to make the file...
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(tmp_path / "nan2.exr"))
    out.open(str(tmp_path / "nan2.exr"), oiio.ImageSpec(16, 8, 3, "float"))
    out.write_image(img)
    out.close()
    r = run("convert", tmp_path / "nan2.exr", tmp_path / "o.exr", "--to", "cube", cwd=tmp_path)
    assert r.returncode == 2 and "2" in r.stderr and ("NaN" in r.stderr or "non-finite" in r.stderr.lower()), r.stderr
    assert not (tmp_path / "o.exr").exists()


def test_render_and_irradiance_commands(sky, tmp_path):
    from envmap_jax.io import read_image
    from envmap_jax.maps.latlong import texel_directions

    d = np.asarray(texel_directions(16))
    smooth = tmp_path / "smooth.exr"
    write_envmap(smooth, E.LatLong(np.asarray(1.0 + 0.5 * d + 0.25 * d[..., ::-1] ** 2, np.float32)))
    r = run("render", smooth, tmp_path / "ball.exr", "--object", "sphere", "--material", "mirror", "--size", "24,16",
            "--spp", 4, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    img = read_image(tmp_path / "ball.exr")[0]
    assert img.shape == (16, 24, 3) and np.isfinite(img).all()
    # the four pixels around the image centre see the ball's centre, which reflects +Z back
    import jax.numpy as jnp
    from envmap_jax.maps.lookup import lookup

    expected = np.asarray(lookup(read_envmap(smooth), jnp.array([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(img[7:9, 11:13].mean((0, 1)), expected, rtol=0.03)
    r = run("render", sky, tmp_path / "x.png", "--object", "sphere", "--material", "velvet", cwd=tmp_path)
    assert r.returncode == 2 and "velvet" in r.stderr and not (tmp_path / "x.png").exists()
    r = run("irradiance", sky, tmp_path / "irr.exr", "--method", "sh", "--order", 2, "--size", 8,
            "--sh-json", tmp_path / "sh.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sh = json.loads((tmp_path / "sh.json").read_text())
    assert "threejs" in json.dumps(sh) or "three" in json.dumps(sh).lower()
    irr = read_envmap(tmp_path / "irr.exr")
    assert isinstance(irr, E.CubeMap) and irr.size == 8
    r = run("irradiance", sky, sky, cwd=tmp_path)
    assert r.returncode == 2


def test_fit_command_on_a_rendered_photo(tmp_path):
    """`fit` on an 8-bit photo of a chrome ball made from the analytic sky (no inverse crime)."""
    from envmap_jax.inverse.model import ProbeView, SphereCircle, parse_ball, sample_geometry
    from envmap_jax.maps.procedural import default_sky, sky_radiance
    from envmap_jax.io import write_image

    n = 96
    view = ProbeView(n, n, SphereCircle(n / 2, n / 2, 0.4 * n), None)
    jj, ii = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
    geo = sample_geometry(view, jj[..., None], ii[..., None])
    ball = parse_ball("chrome")
    rad = sky_radiance(default_sky(), np.asarray(geo.dirs, np.float64)) * np.asarray(ball.reflectance(geo.cos), np.float64)
    img = np.where(np.asarray(geo.hit)[..., None], rad, 0.05).mean(axis=2)
    photo = tmp_path / "ball.png"
    write_image(photo, np.clip(0.25 * img / np.median(img[img > 0.06]), 0, 1))
    out = tmp_path / "env.exr"
    r = run("fit", photo, "--out", out, "--orthographic", "--size", 8, "--report", tmp_path / "rep.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    env = read_envmap(out)
    assert isinstance(env, E.CubeMap) and env.size == 8 and np.isfinite(np.asarray(env.faces)).all()
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert abs(rep["sphere"]["r"] - 0.4 * n) < 1.5 and abs(rep["sphere"]["cx"] - n / 2) < 1.0
    std = read_envmap(tmp_path / "env.uncertainty.exr")
    f = np.asarray(std.faces).mean(-1)
    assert np.median(f[4]) < np.median(f[5])  # +Z (seen head-on) is surer than -Z (behind the ball)
    assert (tmp_path / "env.residual.exr").exists()
    # a photo with no ball in it: one clear error, no output
    write_image(tmp_path / "flat.png", np.full((64, 64, 3), 0.3, np.float32))
    r = run("fit", tmp_path / "flat.png", "--out", tmp_path / "none.exr", cwd=tmp_path)
    assert r.returncode == 2 and "error" in r.stderr and not (tmp_path / "none.exr").exists()


def test_fit_command_rejects_bad_options(tmp_path):
    """Bad option values: one clear line, exit 2, before any work and with no output."""
    from envmap_jax.io import write_image

    write_image(tmp_path / "p.png", np.full((32, 32, 3), 0.3, np.float32))
    for opts, msg in [(["--prior-weight", "lots"], "prior-weight"), (["--prior-weight", "-1"], "prior-weight"),
                      (["--model-error", "-0.1"], "model-error"), (["--loss", "l7"], "loss"),
                      (["--roughness", "2"], "roughness"), (["--roughness", "shiny"], "roughness"),
                      (["--model", "sh", "--sh-order", "11"], "sh-order"), (["--lights", "2"], "--model sh"),
                      (["--model", "voxels"], "model")]:
        r = run("fit", tmp_path / "p.png", "--out", tmp_path / "o.exr", *opts, cwd=tmp_path)
        assert r.returncode == 2 and msg in r.stderr, (opts, r.stderr)
        assert not (tmp_path / "o.exr").exists()


def test_fit_command_with_two_views(tmp_path):
    """``fit A B --views --rotations F``: two HDR photos of one ball 90 degrees apart (the
    analytic procedural sky, the second at 0.6 the exposure), the second's rotation
    given in the file: the exposure is estimated, one residual image per view, and the
    report gives both. (The rotation search itself: tests/test_multiview.py.)"""
    from envmap_jax.inverse.evaluate import analytic_probe_photo
    from envmap_jax.inverse.multiview import rotation_angle_deg
    from envmap_jax.io import write_image
    from envmap_jax.maps.procedural import DiscLight, ProceduralSky, default_sky
    from envmap_jax.maps.sphere import rotation_matrix

    base = default_sky()
    turn = np.asarray(rotation_matrix(135.0, 0.0, 0.0), np.float64)  # both views see the three lamps
    sky = ProceduralSky(base.zenith, base.horizon, base.ground,
                        tuple(DiscLight(turn.T @ np.asarray(l.direction), l.angular_radius_deg, l.radiance) for l in base.lights))
    r_true = np.asarray(rotation_matrix(90.0, 6.0, -4.0), np.float64)
    paths = []
    for i, (rot, expo) in enumerate([(None, 1.0), (r_true, 0.6)]):
        photo, view = analytic_probe_photo(sky, 96, 20.0, rotation=rot, exposure=expo, seed=i)
        paths.append(tmp_path / f"view{i}.exr")
        write_image(paths[-1], np.asarray(photo.linear))
    c = view.circle
    sph = f"{c.cx},{c.cy},{c.r}"
    out = tmp_path / "env.exr"
    (tmp_path / "rot.json").write_text(json.dumps([None, r_true.tolist()]))
    r = run("fit", *paths, "--views", "--out", out, "--fov", 20, "--size", 8, "--sphere", f"{sph};{sph}",
            "--rotations", tmp_path / "rot.json", "--report", tmp_path / "rep.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "rep.json").read_text())
    print("exposure", rep["exposures"], rep["time_s"], rep["residual"])
    assert rotation_angle_deg(np.asarray(rep["rotations"][1]), r_true) < 1e-6  # given, kept
    assert rep["views_fit"]["per_view"][1]["rotation_source"] == "given"
    assert abs(rep["exposures"]["scale"][1] / 0.6 - 1) < 0.01  # measured 0.07 %
    assert read_envmap(out).size == 8
    assert (tmp_path / "env.residual.view0.exr").exists() and (tmp_path / "env.residual.view1.exr").exists()
    # one sphere for two views, a rotations file without --views: one clear line each
    r = run("fit", *paths, "--views", "--out", tmp_path / "o.exr", "--fov", 20, "--sphere", sph, cwd=tmp_path)
    assert r.returncode == 2 and "--sphere" in r.stderr and not (tmp_path / "o.exr").exists()
    r = run("fit", paths[0], "--out", tmp_path / "o.exr", "--rotations", tmp_path / "rot.json", cwd=tmp_path)
    assert r.returncode == 2 and "--views" in r.stderr
    (tmp_path / "bad.json").write_text("[null]")
    r = run("fit", *paths, "--views", "--out", tmp_path / "o.exr", "--rotations", tmp_path / "bad.json", cwd=tmp_path)
    assert r.returncode == 2 and "2 entries" in r.stderr and not (tmp_path / "o.exr").exists()
