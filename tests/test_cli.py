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


def run(*args, cwd, timeout=600):
    return subprocess.run(CLI + [str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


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
    from envmap_jax.testing import analytic_probe_photo
    from envmap_jax.inverse import rotation_angle_deg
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


# --------------------------------------------------------------------------------------
# Bad input (issue 14): in-process `main([...])` where possible (each subprocess pays the
# JAX import), real subprocesses for signals.

from envmap_jax.cli import build_parser, main


def cli(capsys, *args):
    """``envmap-jax ARGS`` in this process: (status, stdout, stderr lines)."""
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, [l for l in err.splitlines() if l.strip() and not l.startswith("libpng")]


def leftovers(folder, keep):
    """Files in ``folder`` other than ``keep`` (outputs, temporaries)."""
    return sorted(set(os.listdir(folder)) - {os.path.basename(str(k)) for k in keep})


@pytest.fixture
def photo(tmp_path):
    from envmap_jax.io import write_image

    path = tmp_path / "p.png"
    write_image(path, np.full((32, 32, 3), 0.3, np.float32))
    return path


@pytest.mark.parametrize("args,needs", [
    (["convert", "{sky}", "o.exr", "--to", "cube", "--size", 100000], "memory limit"),  # was rc 134 (C++ abort)
    (["convert", "{sky}", "o.exr", "--to", "latlong", "--size", 100000], "memory limit"),  # grew without end
    (["irradiance", "{sky}", "o.exr", "--method", "sh", "--order", 100], "order limit"),  # ran for minutes
    (["irradiance", "{sky}", "o.exr", "--size", 100000], "memory limit"),  # was rc 1
    (["render", "{sky}", "o.exr", "--object", "sphere", "--material", "mirror", "--size", "100000,100000"], "memory limit"),
    (["fit", "{photo}", "--out", "o.exr", "--size", 100000], "memory limit"),
])
def test_sizes_over_the_limits_are_refused_up_front(capsys, sky, photo, tmp_path, monkeypatch, args, needs):
    monkeypatch.chdir(tmp_path)
    args = [str(a).format(sky=sky, photo=photo) for a in args]
    rc, out, err = cli(capsys, *args)
    assert rc == 2 and len(err) == 1 and needs in err[0], (args, rc, err)
    assert "ENVMAP_JAX_MAX_" in err[0]  # says how to raise it
    assert leftovers(tmp_path, [sky, photo]) == []


def test_memory_limit_is_overridable(capsys, sky, tmp_path, monkeypatch):
    monkeypatch.setenv("ENVMAP_JAX_MAX_MEMORY", "1K")
    rc, _, err = cli(capsys, "convert", sky, tmp_path / "o.exr", "--to", "cube", "--size", 4)
    assert rc == 2 and "1 KiB" in err[0] and not (tmp_path / "o.exr").exists(), err
    monkeypatch.setenv("ENVMAP_JAX_MAX_MEMORY", "lots")
    rc, _, err = cli(capsys, "convert", sky, tmp_path / "o.exr", "--to", "cube", "--size", 4)
    assert rc == 2 and "ENVMAP_JAX_MAX_MEMORY" in err[0], err
    monkeypatch.setenv("ENVMAP_JAX_MAX_MEMORY", "64T")
    rc, _, err = cli(capsys, "convert", sky, tmp_path / "o.exr", "--to", "cube", "--size", 4)
    assert rc == 0 and E.io.read_envmap(tmp_path / "o.exr").size == 4, err
    monkeypatch.setenv("ENVMAP_JAX_MAX_SH_ORDER", "1")
    rc, _, err = cli(capsys, "irradiance", sky, tmp_path / "i.exr", "--method", "sh", "--order", 2)
    assert rc == 2 and "limit 1" in err[0], err


def test_absurd_header_refused_before_reading(capsys, tmp_path, monkeypatch):
    """A Radiance header claiming 3000 x 3000 pixels over a few bytes of data: refused
    from the header by the memory limit (here lowered to 64 MiB), not read."""
    monkeypatch.setenv("ENVMAP_JAX_MAX_MEMORY", "64M")
    bad = tmp_path / "huge.hdr"
    bad.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 3000 +X 3000\n\x02\x02\x00\x10")
    for args in (["info", bad], ["convert", bad, tmp_path / "o.exr", "--to", "cube"]):
        rc, _, err = cli(capsys, *args)
        assert rc == 2 and len(err) == 1 and "memory limit of 64 MiB" in err[0], err
    assert leftovers(tmp_path, [bad]) == []


def test_one_output_never_replaces_another(capsys, sky, photo, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = sky.read_bytes()
    os.link(sky, tmp_path / "hard.exr")
    os.symlink(sky, tmp_path / "soft.exr")
    for args in [
        ["fit", photo, "--out", "env.exr", "--report", "env.exr"],  # exited 0 and lost the map
        ["fit", photo, "--out", "env.exr", "--report", "env.uncertainty.exr"],  # a derived output
        ["fit", photo, "--out", "env.exr", "--report", "./env.residual.exr"],
        ["irradiance", sky, "out.exr", "--sh-json", "out.exr"],  # exited 0 and lost the map
        ["irradiance", sky, "hard.exr"],  # a hard link to the input
        ["convert", sky, "soft.exr", "--to", "cube"],  # a symlink to the input
        ["render", sky, "soft.exr", "--object", "sphere", "--material", "mirror"],
    ]:
        rc, _, err = cli(capsys, *args)
        assert rc == 2 and len(err) == 1, (args, err)
        assert "same file" in err[0] or "is the input" in err[0], (args, err)
        assert leftovers(tmp_path, [sky, photo, "hard.exr", "soft.exr"]) == [], args
    assert sky.read_bytes() == before


def test_a_failing_run_leaves_no_outputs(capsys, sky, photo, tmp_path, monkeypatch):
    """Every output is checked before the work, and written as one group: a failure at
    any point (here the JSON after the map) leaves none of them, nor a temporary."""
    monkeypatch.chdir(tmp_path)
    for args in [["irradiance", sky, "irr.exr", "--size", 4, "--sh-json", "missing/sh.json"],
                 ["fit", photo, "--out", "env.exr", "--report", "missing/r.json"]]:
        rc, _, err = cli(capsys, *args)
        assert rc == 2 and "missing" in err[0], err
        assert leftovers(tmp_path, [sky, photo]) == [], args
    import envmap_jax.cli._commands as commands  # the JSON writer where the command looks it up

    def broken(report):
        raise ValueError("the JSON could not be made")

    monkeypatch.setattr(commands, "to_json", broken)
    rc, _, err = cli(capsys, "irradiance", sky, "irr.exr", "--method", "sh", "--size", 4, "--sh-json", "sh.json")
    assert rc == 2 and "could not be made" in err[0], err
    assert leftovers(tmp_path, [sky, photo]) == []  # irr.exr was written to a temporary and removed


def test_fit_and_render_check_outputs_before_the_work(capsys, sky, photo, tmp_path, monkeypatch):
    import envmap_jax.cli._commands as commands
    import envmap_jax.cli._fit as fit_cmd

    def no_work(*a, **k):
        raise AssertionError("the work started before the outputs were checked")

    # Where the commands look the work up (bound at their import).
    monkeypatch.setattr(fit_cmd, "fit_probe", no_work)
    monkeypatch.setattr(commands, "render_to_file", no_work)
    for args in [["fit", photo, "--out", tmp_path / "nodir" / "env.exr"],
                 ["fit", photo, "--out", tmp_path / "env.txt"],
                 ["render", sky, tmp_path / "nodir" / "r.exr", "--object", "sphere", "--material", "mirror"],
                 ["render", sky, tmp_path / "r.exr", "--object", "sphere", "--material", "mirror", "--fov", 0]]:
        rc, _, err = cli(capsys, *args)
        assert rc == 2 and len(err) == 1 and "work started" not in err[0], (args, err)


@pytest.mark.parametrize("args", [
    ["convert", "{sky}", "o.exr", "--to", "cube", "--rotate", "nan,0,0"],  # wrote a constant map, exit 0
    ["convert", "{sky}", "o.exr", "--to", "cube", "--rotate", "0,inf,0"],
    ["convert", "{sky}", "o.exr", "--from", "mirrorball", "--to", "cube", "--sphere", "nan,4,4"],
    ["render", "{sky}", "o.exr", "--object", "sphere", "--material", "mirror", "--fov", "nan"],
    ["render", "{sky}", "o.exr", "--object", "sphere", "--material", "mirror", "--exposure", "inf"],
    ["render", "{sky}", "o.exr", "--object", "sphere", "--material", "mirror", "--eye", "0,nan,4"],
    ["fit", "{photo}", "--out", "o.exr", "--fov", "nan"],
    ["fit", "{photo}", "--out", "o.exr", "--model-error", "inf"],
    ["fit", "{photo}", "--out", "o.exr", "--sphere", "16,16,nan"],
    ["fit", "{photo}", "--out", "o.exr", "--prior-weight", "nan"],
])
def test_nonfinite_numbers_in_options_are_usage_errors(capsys, sky, photo, tmp_path, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    args = [a.format(sky=sky, photo=photo) for a in args]
    rc, _, err = cli(capsys, *args)
    assert rc == 2 and len(err) == 1 and ("finite" in err[0] or "number" in err[0]), (args, err)
    assert leftovers(tmp_path, [sky, photo]) == []


def test_sizes_zero_and_negative_are_rejected_alike(capsys, sky, tmp_path):
    msgs = []
    for cmd in (["convert", sky, tmp_path / "o.exr", "--to", "cube"], ["irradiance", sky, tmp_path / "o.exr"]):
        for size in ("0", "-1"):
            rc, _, err = cli(capsys, *cmd, "--size", size)  # 0 silently meant "default" in convert
            assert rc == 2 and len(err) == 1 and "positive integer" in err[0], (cmd, size, err)
            msgs.append(err[0].replace(size, "N"))
    assert len(set(msgs)) == 2  # 0 and -1 give the same message, per command
    assert not (tmp_path / "o.exr").exists()


def test_usage_errors_and_warnings_are_one_line(capsys, sky, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = cli(capsys, "convert", sky, "o.exr", "--to", "cube", "--size", "abc")
    assert rc == 2 and len(err) == 1 and "--size" in err[0] and "usage" not in err[0], err  # was a usage block
    rc, _, err = cli(capsys, "convert", sky, "o.exr")
    assert rc == 2 and len(err) == 1 and "--to" in err[0], err
    rc, _, err = cli(capsys)
    assert rc == 2 and len(err) == 1, err
    rc, _, err = cli(capsys, "convert", sky, "o.exr", "--to", "cube", "--bogus")
    assert rc == 2 and len(err) == 1 and err[0].startswith("envmap-jax convert: error: unrecognized"), err
    from envmap_jax.io import write_image

    grey = tmp_path / "grey.exr"
    write_image(grey, np.full((8, 16, 1), 0.5, np.float32))
    rgba = tmp_path / "rgba.exr"
    write_image(rgba, np.concatenate([np.ones((8, 16, 3)), np.full((8, 16, 1), 0.5)], -1).astype(np.float32))
    for path in (grey, rgba):
        rc, _, err = cli(capsys, "convert", path, "o.exr", "--to", "cube", "--size", 2)
        assert rc == 0, err
        assert len(err) == 1 and err[0].startswith("envmap-jax convert: warning:"), err
        assert ".py" not in err[0] and "UserWarning" not in err[0], err


def test_info_on_a_fifo_does_not_hang(tmp_path):
    """In a subprocess: a reader blocked on a FIFO holds the GIL, so a regression would
    hang the test process itself; here it times out."""
    fifo = tmp_path / "pipe.exr"
    os.mkfifo(fifo)
    try:
        r = run("info", fifo, cwd=tmp_path, timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("info on a FIFO hung")
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "regular file" in lines[0], r.stderr


def test_convert_reads_mirror_ball_and_angular_images(capsys, sky, tmp_path, monkeypatch):
    """``--from mirrorball|angular`` reads a probe (the error for a square image asks for
    it); ``--sphere CX,CY,R`` crops the ball from a larger photo, ``--sphere auto`` finds it."""
    from envmap_jax.io import write_image
    from envmap_jax.maps.latlong import texel_solid_angles

    monkeypatch.chdir(tmp_path)
    n = 48
    rc, _, err = cli(capsys, "convert", sky, "ball.exr", "--to", "mirrorball", "--size", n)
    assert rc == 0, err
    rc, _, err = cli(capsys, "convert", "ball.exr", "ll.exr", "--to", "latlong", "--size", 16)
    assert rc == 2 and "--from mirrorball or --from angular" in err[0] and "layout=" not in err[0], err
    # every option an error message suggests exists on that command
    parser = build_parser()
    sub = next(a for a in parser._actions if a.choices and "convert" in a.choices).choices["convert"]
    assert "--from" in sub._option_string_actions
    rc, _, err = cli(capsys, "convert", "ball.exr", "ll.exr", "--from", "mirrorball", "--to", "latlong", "--size", 16)
    assert rc == 0, err
    w = np.asarray(texel_solid_angles(16))[..., None]
    energy = lambda p: float(np.sum(np.asarray(read_envmap(p).image) * w))
    assert abs(energy("ll.exr") / energy(sky) - 1) < 0.05  # measured 0.6 % (the rim's resampling)
    # the ball inside a larger photo, 10 px from the left and 6 px from the top
    ball = np.asarray(read_envmap("ball.exr", layout="mirrorball").image)
    big = np.zeros((n + 20, n + 30, 3), np.float32)
    big[6:6 + n, 10:10 + n] = ball
    write_image("photo.exr", big)
    rc, _, err = cli(capsys, "convert", "photo.exr", "crop.exr", "--from", "mirrorball", "--to", "mirrorball",
                     "--sphere", f"{10 + n / 2},{6 + n / 2},{n / 2}")
    assert rc == 0, err
    crop = np.asarray(read_envmap("crop.exr", layout="mirrorball").image)
    assert crop.shape == ball.shape
    np.testing.assert_allclose(crop, ball, rtol=2e-3, atol=2e-3)  # the same pixels (half-float rounding)
    rc, _, err = cli(capsys, "convert", "photo.exr", "crop2.exr", "--from", "mirrorball", "--to", "mirrorball",
                     "--sphere", "auto")
    assert rc == 0, err
    crop2 = np.asarray(read_envmap("crop2.exr", layout="mirrorball").image)
    assert abs(crop2.shape[0] - n) <= 2  # the detected outline is the ball's
    rc, _, err = cli(capsys, "convert", "photo.exr", "x.exr", "--from", "mirrorball", "--to", "cube")
    assert rc == 2 and "--sphere" in err[0] and not os.path.exists("x.exr"), err
    rc, _, err = cli(capsys, "convert", "photo.exr", "x.exr", "--from", "angular", "--to", "cube",
                     "--sphere", "70,30,40")
    assert rc == 2 and "reaches past" in err[0] and not os.path.exists("x.exr"), err


def test_nonfinite_map_suggests_an_option_that_exists(capsys, tmp_path, monkeypatch):
    import OpenImageIO as oiio

    monkeypatch.chdir(tmp_path)
    img = np.ones((8, 16, 3), np.float32)
    img[2, 3, 1] = np.nan
    out = oiio.ImageOutput.create("nan.exr")
    out.open("nan.exr", oiio.ImageSpec(16, 8, 3, "float"))
    out.write_image(img)
    out.close()
    rc, _, err = cli(capsys, "convert", "nan.exr", "o.exr", "--to", "cube", "--size", 2)
    assert rc == 2 and "--nonfinite replace" in err[0] and "nonfinite=" not in err[0], err
    rc, _, err = cli(capsys, "convert", "nan.exr", "o.exr", "--to", "cube", "--size", 2, "--nonfinite", "replace")
    assert rc == 0 and np.isfinite(np.asarray(read_envmap("o.exr").faces)).all(), err
    rc, _, err = cli(capsys, "irradiance", "nan.exr", "i.exr", "--size", 2, "--method", "sh")
    assert rc == 2 and "--nonfinite replace" in err[0], err
    # render has no such option: it names the convert call that makes a readable copy
    rc, _, err = cli(capsys, "render", "nan.exr", "r.exr", "--object", "sphere", "--material", "mirror", "--size", "4,4")
    assert rc == 2 and "envmap-jax convert" in err[0] and "nonfinite=" not in err[0], err


def test_latin1_obj_loads(tmp_path):
    """An OBJ with a Latin-1 comment: trimesh needs charset_normalizer (a declared
    dependency) to decode it; it failed with "No module named 'charset_normalizer'"."""
    from envmap_jax.render.geometry import load_mesh

    obj = tmp_path / "tri.obj"
    obj.write_bytes("# modèle café\nv -1 -1 0\nv 1 -1 0\nv 0 1 0\nf 1 2 3\n".encode("latin-1"))
    mesh = load_mesh(obj)
    np.testing.assert_array_equal(np.asarray(mesh.vertices), [[-1, -1, 0], [1, -1, 0], [0, 1, 0]])
    assert np.asarray(mesh.faces).tolist() == [[0, 1, 2]]


@pytest.mark.slow
def test_sigterm_removes_partial_files(sky, tmp_path):
    """TERM while a large map is being written: the temporary is removed (as on INT), the
    status is 128 + 15, and nothing is left in the folder."""
    import signal
    import time

    out = tmp_path / "big.exr"
    p = subprocess.Popen(CLI + ["convert", str(sky), str(out), "--to", "latlong", "--size", "2048"],
                         stderr=subprocess.PIPE, text=True)
    seen = False
    deadline = time.time() + 300
    while p.poll() is None and time.time() < deadline:
        if any(".partial" in f for f in os.listdir(tmp_path)):
            seen = True
            p.send_signal(signal.SIGTERM)
            break
        time.sleep(0.002)
    rc = p.wait(timeout=300)
    err = p.stderr.read()
    assert seen, ("the partial file was never seen", rc, err)
    assert rc == 128 + signal.SIGTERM and "interrupted" in err, (rc, err)
    assert leftovers(tmp_path, [sky]) == []


def test_discard_removes_the_writers_own_temporary(tmp_path):
    """A signal during a write can find io.write_image's own temporary (``.<our temporary>.<token>.partial.exr``)
    next to ours: discarding the group removes both (the SIGTERM test above hit that race)."""
    from envmap_jax.cli._common import OutputGroup

    out = tmp_path / "big.exr"
    group = OutputGroup([], [out])
    ours = group.temp(out)
    nested = os.path.join(os.path.dirname(ours), "." + os.path.basename(ours) + ".f62441b2.partial.exr")
    other = tmp_path / "keep.exr"
    for f in (ours, nested, other):
        open(f, "w").close()
    group.discard()
    assert leftovers(tmp_path, [other]) == []


def test_keyword_suggestions_are_given_as_the_commands_options():
    """A library message that suggests a keyword (``use model='cube'``) is printed with the
    option of the command that raised it, and a typed Suggestion the command has no option
    for names the convert call that has one."""
    from envmap_jax.cli._main import _message
    from envmap_jax.errors import NonFiniteError, PhotoError, Suggestion

    parser = build_parser()
    msg = _message(PhotoError("ball 'chrome' has roughness 0.3: use model='cube'"), parser, "fit")
    assert msg.endswith("use --model cube") and "--model" in _fit_options(parser), msg
    err = NonFiniteError("x.exr holds 3 NaN/Inf value(s)", suggest=Suggestion("nonfinite", ("replace",)))
    assert str(err) == "x.exr holds 3 NaN/Inf value(s); pass nonfinite='replace'"
    assert _message(err, parser, "irradiance") == "x.exr holds 3 NaN/Inf value(s); pass --nonfinite replace"
    msg = _message(err, parser, "fit")
    assert "nonfinite" not in msg.split("`")[0] and "envmap-jax convert IN OUT --to latlong --nonfinite replace" in msg


def _fit_options(parser):
    sub = next(a for a in parser._actions if a.choices and "fit" in a.choices).choices["fit"]
    return sub._option_string_actions


def test_fit_on_a_panorama_without_a_ball(capsys, tmp_path):
    """A lat-long panorama given to `fit` (there is no ball in it): exit 2, one line, no
    output (it used to "detect" a ball of r = 15 and fit it)."""
    from envmap_jax.io import write_image

    img = np.asarray(E.procedural_sky(64, "latlong").image)
    pano = tmp_path / "pano.png"
    write_image(pano, np.clip(0.25 * img / np.median(img), 0, 1))
    rc, _, err = cli(capsys, "fit", pano, "--out", tmp_path / "env.exr", "--report", tmp_path / "r.json")
    assert rc == 2 and len(err) == 1 and "sphere" in err[0], err
    assert leftovers(tmp_path, [pano]) == []


def test_irradiance_convention_reads_the_map_as_convert_does(capsys, sky, tmp_path, monkeypatch):
    """``irradiance --convention threejs`` = ``convert --from-convention threejs`` then
    ``irradiance``: the same map, so the same irradiance (to half-float rounding)."""
    monkeypatch.chdir(tmp_path)
    assert cli(capsys, "convert", sky, "t.exr", "--to", "latlong", "--from-convention", "threejs")[0] == 0
    assert cli(capsys, "irradiance", "t.exr", "a.exr", "--method", "sh", "--size", 4)[0] == 0
    assert cli(capsys, "irradiance", sky, "b.exr", "--method", "sh", "--size", 4, "--convention", "threejs")[0] == 0
    assert cli(capsys, "irradiance", sky, "c.exr", "--method", "sh", "--size", 4)[0] == 0
    a, b, c = (np.asarray(read_envmap(f"{k}.exr").faces) for k in "abc")
    np.testing.assert_allclose(b, a, rtol=2e-3)
    assert np.abs(c - a).max() > 0.05 * np.abs(a).max()  # the convention matters for this sky
    rc, _, err = cli(capsys, "irradiance", sky, "d.exr", "--convention", "unity")
    assert rc == 2 and "unity" in err[0] and not os.path.exists("d.exr"), err


def test_demo_out_must_be_a_folder(capsys, sky, tmp_path):
    for out in (sky, tmp_path / "nodir" / "demo"):
        rc, _, err = cli(capsys, "demo", "--out", out)
        assert rc == 2 and len(err) == 1 and "--out" in err[0], err
    assert leftovers(tmp_path, [sky]) == []


def test_face_pattern_output_needs_the_faces_layout(tmp_path, capsys):
    # found by test_fuzz_cli: 'o_{face}.exr' with --to cube (or from render) left hidden
    # partial files behind; now refused up front, and a group's cleanup removes both forms
    from envmap_jax.cli import main
    from envmap_jax.io import write_image

    write_image(str(tmp_path / "sky.exr"), np.full((16, 32, 3), 0.5, np.float32))
    out = str(tmp_path / "o_{face}.exr")
    assert main(["convert", str(tmp_path / "sky.exr"), out, "--to", "cube"]) == 2
    assert main(["render", str(tmp_path / "sky.exr"), out, "--object", "sphere", "--material", "mirror",
                 "--size", "8,8"]) == 2
    err = capsys.readouterr().err
    assert "use --to faces" in err and "cannot be a '{face}' pattern" in err
    assert sorted(os.listdir(tmp_path)) == ["sky.exr"]
