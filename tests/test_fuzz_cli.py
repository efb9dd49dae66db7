"""Property-based tests of the command line: random option strings exit 0 or 2, never a
traceback or status 1, print one error line for bad input, and never leave a partial
file, an output of a failed run, or a changed input.

In-process (``envmap_jax.cli.main``): each subprocess pays the JAX import; a few real
subprocess cases at the end. The memory limit is lowered so that a valid but large
request is refused up front instead of taking the CI's time.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import envmap_jax as E
from envmap_jax.cli import build_parser, main
from envmap_jax.io import write_envmap, write_image

FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

INPUTS = ["sky.exr"] * 6 + ["flat.png", "missing.exr", "folder", "notes.txt", "o_{face}.exr", "nan.exr", "grey.exr",
                            "ball.exr"]
OUTPUTS = ["out.exr"] * 4 + ["out.png", "sky.exr", "folder", "nodir/out.exr", "out.txt", "o_{face}.exr", "out.json"]
BAD = ["0", "-1", "nan", "inf", "-inf", "1e400", "abc", "", "1,2", "nan,0,0", "100000", "2x2", "sky.exr", "-3,0,1e9"]
# Values that make sense for each option (drawn 3 times in 4), so that runs get past
# parsing into the checks and the work; sizes stay small to keep the work cheap.
PLAUSIBLE = {
    "--size": ["1", "2", "4", "4,4", "8", "auto"], "--to": ["latlong", "cube", "strip", "mirrorball"],
    "--from": ["auto", "latlong", "mirrorball", "angular", "cube"], "--sphere": ["auto", "4,4,3", "12,12,10"],
    "--convention": ["skylibs", "threejs", "unity"], "--from-convention": ["openexr", "blender"],
    "--rotate": ["90,0,0", "0,45,10", "1,2"], "--nonfinite": ["error", "replace"],
    "--spp": ["1", "2"], "--eye": ["0,0,4", "0,0,0", "1,1,1"], "--target": ["0,0,0", "0,0,4"],
    "--up": ["0,1,0", "0,0,1", "0,0,0"], "--fov": ["30", "0", "179.9", "200"], "--exposure": ["0", "-2", "3"],
    "--method": ["sh", "exact", "fast", "reference", "auto"], "--order": ["0", "2", "17", "100"],
    "--sh-json": ["out.json", "out.exr", "nodir/sh.json"], "--material": ["mirror", "diffuse:0.8", "ggx:0.3"],
    "--object": ["sphere", "missing.obj"], "--out": ["out.exr", "flat.png", "nodir/e.exr"],
    "--report": ["out.json", "out.exr", "out.uncertainty.exr"], "--ball": ["chrome", "mirror", "glass"],
    "--roughness": ["0.2", "fit", "2"], "--model": ["cube", "sh"], "--sh-order": ["auto", "2", "11"],
    "--lights": ["auto", "1"], "--rotations": ["missing.json", "notes.txt"], "--model-error": ["0.02", "-1"],
    "--loss": ["l2", "huber", "l7"], "--prior-weight": ["auto", "gcv", "0.1", "-1"],
}
# `demo` runs the whole pipeline (minutes) and takes only --out: not fuzzed.
COMMANDS = ["info", "convert", "render", "irradiance", "fit"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzzcli")
    write_envmap(d / "sky.exr", E.procedural_sky(8, "latlong"))
    write_image(d / "flat.png", np.full((24, 24, 3), 0.3, np.float32))  # no ball in it: fit fails fast
    (d / "folder").mkdir()
    (d / "notes.txt").write_text("not an image")
    write_image(d / "grey.exr", np.full((8, 16, 1), 0.5, np.float32))  # a warning on read
    write_envmap(d / "ball.exr", E.to_mirrorball(E.procedural_sky(8, "latlong"), 16))  # square: needs --from
    nan = np.ones((8, 16, 3), np.float32)
    nan[2, 3] = np.nan
    out = oiio.ImageOutput.create(str(d / "nan.exr"))  # write_image refuses NaN: OpenImageIO directly
    out.open(str(d / "nan.exr"), oiio.ImageSpec(16, 8, 3, "float"))
    out.write_image(nan)
    out.close()
    return d


def _options(command: str) -> dict[str, bool]:
    """The command's options -> whether each takes a value."""
    parser = build_parser()
    sub = next(a for a in parser._actions if getattr(a, "choices", None) and "info" in a.choices).choices[command]
    return {o: a.nargs != 0 for a in sub._actions for o in a.option_strings if o not in ("-h", "--help")}


@st.composite
def argv(draw):
    cmd = draw(st.sampled_from(COMMANDS))
    args = [cmd, draw(st.sampled_from(INPUTS if cmd != "fit" else ["flat.png"] * 3 + INPUTS))]
    if cmd in ("convert", "render", "irradiance"):
        args.append(draw(st.sampled_from(OUTPUTS)))
    required = {"convert": ["--to"], "render": ["--object", "--material"], "fit": ["--out"]}.get(cmd, [])
    options = _options(cmd)
    # A fit with an explicit outline would run the solver: only the photo without a ball.
    choices = sorted(o for o in options if not (cmd == "fit" and o in ("--sphere", "--views")))
    drawn = [o for o in required if draw(st.integers(0, 19)) > 0]
    drawn += [draw(st.sampled_from(choices)) for _ in range(draw(st.integers(0, 4)))]
    for opt in drawn:
        args.append(opt)
        if options.get(opt, True):
            good = PLAUSIBLE.get(opt)
            args.append(draw(st.sampled_from(good)) if good and draw(st.integers(0, 3)) > 0 else draw(st.sampled_from(BAD)))
    if draw(st.integers(0, 29)) == 0:  # an unknown option or a stray positional
        args.append(draw(st.sampled_from(["--bogus", "stray"])))
    return args


def _snapshot(folder):
    return {p: os.path.getmtime(os.path.join(folder, p)) for p in os.listdir(folder)}


@FUZZ
@given(args=argv())
def test_random_option_strings_exit_0_or_2(workdir, monkeypatch, capsys, args):
    monkeypatch.chdir(workdir)
    monkeypatch.setenv("ENVMAP_JAX_MAX_MEMORY", "96M")
    before = _snapshot(workdir)
    sky = (workdir / "sky.exr").read_bytes()
    rc = main(list(args))
    out, err = capsys.readouterr()
    lines = [l for l in err.splitlines() if l.strip() and not l.startswith("libpng")]
    assert rc in (0, 2), (args, rc, err)
    assert "Traceback" not in err and "internal error" not in err, (args, err)
    errors = [l for l in lines if not l.startswith(f"envmap-jax {args[0]}: warning:")]
    if rc == 2:
        assert len(errors) == 1 and "error" in errors[0], (args, err)
    after = _snapshot(workdir)
    assert not [p for p in after if ".partial" in p or ".tmp" in p], (args, sorted(after))
    assert (workdir / "sky.exr").read_bytes() == sky, args  # an input is never changed
    new = sorted(set(after) - set(before))
    if rc == 2:
        assert new == [], (args, new)  # a failed run leaves no output
    for p in new:  # outputs of a successful run are cleared for the next example
        path = workdir / p
        if path.is_file():
            path.unlink()


@pytest.mark.parametrize("args", [
    ["convert", "sky.exr", "o.exr", "--to", "cube", "--size", "abc"],
    ["render", "sky.exr", "o.exr", "--object", "sphere", "--material", "mirror", "--fov", "inf"],
    ["irradiance", "sky.exr", "o.exr", "--sh-json", "o.exr"],
])
def test_bad_input_in_a_real_process(workdir, args):
    """The same promises through ``python -m envmap_jax.cli`` (its own signal handlers,
    warnings and exit status): status 2, one line, no traceback, no file."""
    before = sorted(os.listdir(workdir))
    r = subprocess.run([sys.executable, "-m", "envmap_jax.cli", *args], cwd=workdir, capture_output=True,
                       text=True, timeout=300)
    lines = [l for l in r.stderr.splitlines() if l.strip() and not l.startswith("libpng")]
    assert r.returncode == 2 and len(lines) == 1 and "error" in lines[0], (args, r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    assert sorted(os.listdir(workdir)) == before
