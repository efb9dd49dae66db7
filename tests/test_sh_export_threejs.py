"""The exported SH, evaluated by three.js itself (from npm), and the --convention option.

three.js is installed once with npm into results/npm_three/ (git-ignored); the test skips
with a reason when node or npm is absent or the registry cannot be reached.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import jax.numpy as jnp
import pytest

from envmap_jax.lighting.irradiance import sh_irradiance
from envmap_jax.lighting.sh import sh_project, sh_rotate
from envmap_jax.lighting.sh_export import irradiance_command
from envmap_jax.maps import procedural_sky
from envmap_jax.maps.sphere import fibonacci_sphere

ROOT = Path(__file__).resolve().parents[1]
NPM_DIR = ROOT / "results" / "npm_three"
THREE_VERSION = "0.170.0"


def _three_dir() -> Path:
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: three.js cannot be run")
    mod = NPM_DIR / "node_modules" / "three" / "build" / "three.cjs"
    if not mod.exists():
        NPM_DIR.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["npm", "install", "--prefix", str(NPM_DIR), f"three@{THREE_VERSION}", "--no-audit",
                            "--no-fund"], capture_output=True, text=True, timeout=180)
        if r.returncode != 0 or not mod.exists():
            pytest.skip(f"npm could not install three@{THREE_VERSION}: {r.stderr.strip()[-200:]}")
    return mod


_SCRIPT = """
const THREE = require(process.argv[2]);
const data = JSON.parse(require('fs').readFileSync(process.argv[3], 'utf8'));
const sh = new THREE.SphericalHarmonics3();
sh.fromArray(data.coefficients.flat());
const out = data.normals.map(([x, y, z]) => {
  const t = new THREE.Vector3();
  sh.getIrradianceAt(new THREE.Vector3(x, y, z), t);
  return [t.x, t.y, t.z];
});
console.log(JSON.stringify(out));
"""


def test_threejs_evaluates_the_exported_sh_as_our_irradiance(tmp_path):
    three = _three_dir()
    env = procedural_sky(32, "latlong")
    _, info = irradiance_command(env, method="sh", order=2, size=4)
    normals = fibonacci_sphere(64)
    (tmp_path / "in.json").write_text(json.dumps({"coefficients": info["sh"]["threejs_SphericalHarmonics3"],
                                                  "normals": normals.tolist()}))
    (tmp_path / "probe.js").write_text(_SCRIPT)
    r = subprocess.run(["node", str(tmp_path / "probe.js"), str(three), str(tmp_path / "in.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    theirs = np.asarray(json.loads(r.stdout))
    ours = np.asarray(sh_irradiance(sh_project(env, 2), jnp.asarray(normals, jnp.float32)), np.float64)
    # three.js' getIrradianceAt is E(n) with the 1/pi of Lambert left to the material.
    np.testing.assert_allclose(theirs, ours, rtol=2e-5, atol=2e-5 * np.abs(ours).max())  # measured ~1e-6


def test_threejs_convention_is_a_quarter_turn_about_y():
    """three.js reads the same file with +X at the centre column: its SH are ours turned
    by 90 degrees about +Y (x -> -z, z -> x), and differ from ours for an asymmetric map."""
    env = procedural_sky(32, "latlong")
    _, ours = irradiance_command(env, method="sh", order=2, size=4)
    _, three = irradiance_command(env, method="sh", order=2, size=4, convention="threejs")
    c_ours = np.asarray(ours["sh"]["radiance_sh"])
    c_three = np.asarray(three["sh"]["radiance_sh"])
    assert three["convention"] == "threejs"
    assert np.abs(c_three - c_ours).max() > 0.05 * np.abs(c_ours).max()
    best = None
    for sign in (1.0, -1.0):
        a = sign * np.pi / 2
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        err = np.abs(np.asarray(sh_rotate(jnp.asarray(c_ours), jnp.asarray(rot))) - c_three).max()
        best = err if best is None else min(best, err)
    # Resampling the columns by a quarter turn is exact for W divisible by 4: rounding only.
    assert best <= 1e-4 * np.abs(c_ours).max()
