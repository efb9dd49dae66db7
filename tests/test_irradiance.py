"""Irradiance: constants, the one-light statistics, sh/exact/auto on real maps, float32 sums,
gradients, the export formats and the CLI helper.

Error definitions used below (stated once):
- "per-normal relative": |E - E_ref| / max(E_ref, 0.01 mean(E_ref)), per normal and channel
  (the floor only matters for near-black normals; it never binds on the maps here);
- "peak relative": |E - E_ref| / max_n E_ref, per channel, the normalisation of the issue's
  one-light statistics ("9.4 % of the peak").
E_ref is a float64 numpy brute-force sum over texels written in this file.
"""

from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import envmap_jax.lighting as lt
from envmap_jax.maps import CubeMap, LatLong, procedural_sky
from envmap_jax.maps import cubemap as cm
from envmap_jax.maps import latlong as ll
from envmap_jax.maps.sphere import fibonacci_sphere

DATA = Path(__file__).parents[2] / "shared" / "data" / "envmaps"
POLYHAVEN = sorted((DATA / "polyhaven_1k").glob("*.hdr"))
SMALL = sorted((DATA / "small_256x128").glob("*.hdr"))


def _read_hdr(path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, f"OpenImageIO cannot open {path}"  # present but unreadable is a failure
    img = inp.read_image("float")
    inp.close()
    return np.asarray(img, np.float32)[..., :3]


def _exact_latlong_np(img, normals, factor=1, keep_bright=0):
    """float64 brute force over a lat-long map (top row +Y). With ``factor`` > 1 the map
    minus its ``keep_bright`` brightest texels is reduced area-correctly (power summed
    over factor x factor blocks, placed at the block centre) while those texels stay
    exact at full resolution (a sun keeps its exact direction and power)."""
    img = img.astype(np.float64)
    h, w, c = img.shape
    dirs = ll.texel_grid64(h, w)
    power = img * ll.solid_angles64(h, w)[..., None]
    lum = (img @ [0.2126, 0.7152, 0.0722]).reshape(-1)
    bright = np.zeros(h * w, bool)
    if keep_bright:
        bright[np.argsort(-lum)[:keep_bright]] = True
    bright = bright.reshape(h, w)
    rest = np.where(bright[..., None], 0.0, power)
    rest = rest.reshape(h // factor, factor, w // factor, factor, c).sum(axis=(1, 3)).reshape(-1, c)
    d = np.concatenate([dirs[bright], ll.texel_grid64(h // factor, w // factor).reshape(-1, 3)])
    p = np.concatenate([power[bright], rest])
    out = np.zeros((normals.shape[0], c))
    for s in range(0, d.shape[0], 16384):
        out += np.maximum(normals @ d[s : s + 16384].T, 0.0) @ p[s : s + 16384]
    return out


def _per_normal_rel(e, ref):
    return np.abs(e - ref) / np.maximum(ref, 0.01 * ref.mean(axis=0, keepdims=True))


def _peak_rel(e, ref):
    return np.abs(e - ref) / ref.max(axis=0, keepdims=True)


# --------------------------------------------------------------------------------------
# Constants


def _a_l_by_integration(l):
    p = np.polynomial.legendre.Legendre.basis(l).convert(kind=np.polynomial.Polynomial)
    q = (p * np.polynomial.Polynomial([0, 1])).integ()
    return 2 * np.pi * (q(1.0) - q(0.0))


def test_clamped_cosine_coefficients():
    published = {0: np.pi, 1: 2 * np.pi / 3, 2: np.pi / 4, 3: 0.0, 4: -np.pi / 24, 5: 0.0, 6: np.pi / 64}
    for l, v in published.items():
        assert abs(lt.clamped_cosine_sh(l) - v) < 1e-6
    for l in range(16):
        assert abs(lt.clamped_cosine_sh(l) - _a_l_by_integration(l)) < 1e-9


def test_rh_constants():
    published = np.array([0.429043, 0.511664, 0.743125, 0.886227, 0.247708])
    exact = np.asarray(lt.RH_CONSTANTS)
    # c1, c2, c4, c5 agree with the paper to 1e-6. The paper's c3 = 0.743125 is 3 c5 not
    # correctly rounded: the exact value (3/4) sqrt(5/pi) pi/4 ... = 0.74312387 is 1.13e-6 away.
    np.testing.assert_allclose(exact[[0, 1, 3, 4]], published[[0, 1, 3, 4]], atol=1e-6)
    assert abs(exact[2] - 3 * exact[4]) < 1e-15 and abs(exact[2] - published[2]) < 1.2e-6
    # Independent closed forms: c1 = pi/4 * sqrt(15/pi)/4, c2 = (2 pi/3) sqrt(3/pi) / 4, ...
    np.testing.assert_allclose(
        exact,
        [np.sqrt(15 * np.pi) / 16, np.sqrt(3 * np.pi) / 6, 3 * np.sqrt(5 * np.pi) / 16, np.sqrt(np.pi) / 2, np.sqrt(5 * np.pi) / 16],
        rtol=1e-12,
    )


def test_bands_up_to_two_hold_127_of_128():
    energy = lambda l: (2 * l + 1) / (4 * np.pi) * lt.clamped_cosine_sh(l) ** 2  # noqa: E731
    total = 2 * np.pi / 3  # int max(0, cos)^2 over the sphere
    assert abs(sum(energy(l) for l in range(3)) / total - 127 / 128) < 1e-12
    assert abs(sum(energy(l) for l in range(200)) / total - 1.0) < 1e-5


def test_order3_equals_order2():
    sky = procedural_sky(16)
    n = jnp.asarray(fibonacci_sphere(300), jnp.float32)
    e2 = lt.irradiance(sky, n, method="sh", order=2)
    e3 = lt.irradiance(sky, n, method="sh", order=3)
    np.testing.assert_allclose(np.asarray(e3), np.asarray(e2), rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------
# One directional light


def test_one_directional_light_at_order2():
    # Reference statistics from the Legendre expansion f2(x) = 1/4 + x/2 + 5/16 P2(x).
    x = np.linspace(-1, 1, 400001)
    f = np.maximum(x, 0)
    f2 = 0.25 + 0.5 * x + 5 / 16 * 0.5 * (3 * x * x - 1)
    ref_max, ref_min = np.abs(f2 - f).max(), f2.min()
    ref_rms = np.sqrt(np.trapezoid((f2 - f) ** 2, x) / np.trapezoid(f * f, x))
    assert abs(ref_max - 0.094) < 5e-4 and abs(ref_min + 0.0396) < 5e-4 and abs(ref_rms - 0.088) < 5e-4
    assert abs(x[np.argmax(np.abs(f2 - f))]) < 1e-3 and abs(ref_rms - 1 / np.sqrt(128)) < 1e-6

    # The library, on a map whose only light is one texel (a delta of power P at its centre).
    size = 16
    faces = np.zeros((6, size, size, 1), np.float32)
    faces[4, 5, 9, 0] = 1000.0
    env = CubeMap(jnp.asarray(faces))
    d = cm.texel_grid64(size)[4, 5, 9]
    power = 1000.0 * cm.solid_angles64(size)[4, 5, 9]
    normals = fibonacci_sphere(200_000)
    e = np.asarray(lt.irradiance(env, jnp.asarray(normals, jnp.float32), method="sh", order=2))[:, 0]
    exact = power * np.maximum(normals @ d, 0.0)
    err = e - exact
    assert abs(np.abs(err).max() / power - ref_max) < 5e-4
    assert abs(e.min() / power - ref_min) < 5e-4
    assert abs(np.sqrt(np.mean(err**2) / np.mean(exact**2)) - ref_rms) < 5e-4
    assert abs(normals[np.argmax(np.abs(err))] @ d) < 5e-3
    # The exact method reproduces the delta exactly.
    e_exact = np.asarray(lt.irradiance(env, jnp.asarray(normals[:2000], jnp.float32), method="exact"))[:, 0]
    np.testing.assert_allclose(e_exact, exact[:2000], rtol=1e-5, atol=1e-5 * power)


def test_quadratic_form_equals_order2_sh():
    sky = procedural_sky(16)
    c = lt.sh_project(sky, 2)
    n = jnp.asarray(fibonacci_sphere(500), jnp.float32)
    q = lt.eval_quadratic_form(lt.irradiance_quadratic_form(c), n)
    np.testing.assert_allclose(np.asarray(q), np.asarray(lt.sh_irradiance(c, n)), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("order", [2, 4])
def test_nonneg_window_keeps_sun_irradiance_nonnegative(order):
    # Two suns on black: the plain expansion rings below zero, the windowed one must not.
    faces = np.zeros((6, 16, 16, 1), np.float32)
    faces[0, 3, 4, 0] = faces[2, 9, 9, 0] = 5e4
    env = CubeMap(jnp.asarray(faces))
    n = jnp.asarray(fibonacci_sphere(20000), jnp.float32)
    plain = np.asarray(lt.irradiance(env, n, method="sh", order=order))
    win = np.asarray(lt.irradiance(env, n, method="sh", order=order, window="nonneg"))
    assert plain.min() < -0.01 * plain.max()
    assert win.min() >= -1e-6 * win.max()


# --------------------------------------------------------------------------------------
# exact vs float64 brute force, float32 accuracy


def test_exact_matches_float64_bruteforce_cube_and_latlong():
    sky = procedural_sky(16)
    n = fibonacci_sphere(100)
    dirs = cm.texel_grid64(16).reshape(-1, 3)
    p = np.asarray(sky.faces, np.float64).reshape(-1, 3) * cm.solid_angles64(16).reshape(-1, 1)
    ref = np.maximum(n @ dirs.T, 0) @ p
    got = np.asarray(lt.irradiance_exact(sky, jnp.asarray(n, jnp.float32), max_elements=4096, texel_block=256))
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    img = np.asarray(procedural_sky(16, kind="latlong").image)
    got = np.asarray(lt.irradiance_exact(LatLong(jnp.asarray(img)), jnp.asarray(n, jnp.float32)))
    np.testing.assert_allclose(got, _exact_latlong_np(img, n), rtol=1e-5)


def test_float32_exact_with_3e5_sun_matches_float64():
    size = 512
    dirs = cm.texel_grid64(size).reshape(-1, 3)
    omega = cm.solid_angles64(size).reshape(-1)
    vals = np.stack([1.0 + 0.5 * dirs[:, 1], 0.7 + 0.2 * dirs[:, 0] ** 2, 0.4 + 0.1 * dirs[:, 2]], axis=-1)
    sun = np.array([0.4, 0.7, 0.3]) / np.linalg.norm([0.4, 0.7, 0.3])
    vals[np.argsort(-(dirs @ sun))[:4]] = 3.0e5
    vals32 = vals.astype(np.float32)
    normals = fibonacci_sphere(16)
    got = np.asarray(lt.irradiance_exact(CubeMap(jnp.asarray(vals32.reshape(6, size, size, 3))), jnp.asarray(normals, jnp.float32)))
    ref = np.maximum(normals @ dirs.T, 0.0) @ (vals32.astype(np.float64) * omega[:, None])
    # The sums themselves are pairwise (their error is ~1e-7 here); what remains is the
    # float32 rounding of the cosine n . w (~1e-7 absolute) times the sun's power, which
    # reaches 1.03e-6 of E on one normal. Total power and SH sums meet 1e-6 (test_sh.py).
    rel = np.abs(got / ref - 1.0)
    assert rel.max() < 2e-6 and np.median(rel) < 2e-7


# --------------------------------------------------------------------------------------
# Real maps


def _sunless_maps():
    names = {"pisa_256x128", "uffizi_256x128", "wells_256x128", "potsdamer_platz_1k", "lebombo_1k"}
    return [p for p in SMALL + POLYHAVEN if p.stem in names]


@pytest.mark.parametrize("path", _sunless_maps() or [None], ids=lambda p: p.stem if p else "missing")
def test_sh_order2_vs_exact_on_real_maps_without_sun(path):
    if path is None:
        pytest.skip(f"real maps not found under {DATA}")
    img = _read_hdr(path)
    normals = cm.texel_grid64(16).reshape(-1, 3)
    factor = 1 if img.shape[0] <= 256 else 4
    ref = _exact_latlong_np(img, normals, factor=factor, keep_bright=4096 if factor > 1 else 0)
    e = np.asarray(lt.irradiance(LatLong(jnp.asarray(img)), jnp.asarray(normals, jnp.float32), method="sh", order=2))
    rel = _peak_rel(e, ref)
    assert rel.mean() <= 0.01 and rel.max() <= 0.05, (path.stem, rel.mean(), rel.max())


def test_ennis_window_breaks_order2_but_not_auto():
    path = DATA / "small_256x128" / "ennis_256x128.hdr"
    if not path.exists():
        pytest.skip(f"{path} not found")
    img = _read_hdr(path)
    normals = cm.texel_grid64(16).reshape(-1, 3)
    ref = _exact_latlong_np(img, normals)
    env = LatLong(jnp.asarray(img))
    n32 = jnp.asarray(normals, jnp.float32)
    sh_rel = _peak_rel(np.asarray(lt.irradiance(env, n32, method="sh", order=2)), ref)
    assert sh_rel.mean() > 0.01  # the compact bright window is beyond order 2 (measured 1.9 %)
    auto = _per_normal_rel(np.asarray(lt.irradiance(env, n32, method="auto")), ref)
    assert auto.mean() <= 0.005 and auto.max() <= 0.02


@pytest.mark.slow
def test_auto_vs_exact_on_all_polyhaven_maps():
    if len(POLYHAVEN) < 10:
        pytest.skip(f"the ten Poly Haven maps are not under {DATA / 'polyhaven_1k'}")
    normals = cm.texel_grid64(16).reshape(-1, 3)
    n32 = jnp.asarray(normals, jnp.float32)
    worst = {}
    for path in POLYHAVEN:
        img = _read_hdr(path)
        # Reference: the 4096 brightest texels (sun, lamps) exact at full resolution, the
        # rest reduced 4x4 area-correctly (checked: <= 0.08 % from the full-resolution sum).
        ref = _exact_latlong_np(img, normals, factor=4, keep_bright=4096)
        model = lt.irradiance_auto(LatLong(jnp.asarray(img)), num_normals=normals.shape[0])
        rel = _per_normal_rel(np.asarray(model(n32)), ref)
        worst[path.stem] = (rel.mean(), rel.max(), model.describe()["family"])
        assert np.isfinite(rel).all()
    bad = {k: v for k, v in worst.items() if not (v[0] <= 0.005 and v[1] <= 0.02)}
    assert not bad, bad


# --------------------------------------------------------------------------------------
# auto model, maps, gradients


def test_auto_model_reports_its_choice_and_is_accurate():
    sky = procedural_sky(32)
    n = jnp.asarray(fibonacci_sphere(500), jnp.float32)
    model = lt.irradiance_auto(sky, num_normals=500)
    info = model.describe()
    for key in ("family", "num_texel_lights", "order", "est_mean", "est_max", "status", "candidates", "cost_ratio_vs_sh2"):
        assert key in info
    ref = np.asarray(lt.irradiance(sky, n, method="exact"))
    rel = _per_normal_rel(np.asarray(model(n)), ref)
    assert rel.mean() <= 0.005 and rel.max() <= 0.02
    sh2 = _per_normal_rel(np.asarray(lt.irradiance(sky, n, method="sh")), ref)
    assert sh2.max() > 0.2  # the sun breaks plain order-2 SH


def test_irradiance_map_is_a_cubemap_of_E():
    sky = procedural_sky(16)
    emap = lt.irradiance_map(sky, 8, method="exact")
    assert isinstance(emap, CubeMap) and emap.faces.shape == (6, 8, 8, 3)
    n = cm.texel_directions(8).reshape(-1, 3)
    np.testing.assert_allclose(np.asarray(emap.faces).reshape(-1, 3), np.asarray(lt.irradiance_exact(sky, n)), rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(method="exact"),
        dict(method="sh", order=2),
        dict(method="sh", order=4, window="hann"),
        dict(method="auto", num_lights=8, order=2),
        dict(method="auto", num_lights=8, grid=4),
    ],
    ids=["exact", "sh2", "sh4-hann", "auto-sh", "auto-grid"],
)
def test_gradients_finite_and_match_finite_differences(kwargs):
    sky = procedural_sky(8)
    faces = sky.faces
    # Hard normals: cube corner, edge, poles, a grazing one.
    normals = jnp.asarray(
        np.concatenate([[[1, 1, 1], [1, 1, 0], [0, 1, 0], [0, -1, 0], [1, 1e-7, 0]] / np.linalg.norm([[1, 1, 1], [1, 1, 0], [0, 1, 0], [0, -1, 0], [1, 1e-7, 0]], axis=1, keepdims=True), fibonacci_sphere(20)]),
        jnp.float32,
    )
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(normals.shape[0], 3)), jnp.float32)

    def loss(f):
        return jnp.sum(lt.irradiance(CubeMap(f), normals, **kwargs) * weights)

    g = jax.grad(loss)(faces)
    assert np.isfinite(np.asarray(g)).all()
    direction = jnp.asarray(np.random.default_rng(1).normal(size=faces.shape), jnp.float32)
    # Keep the structure fixed: the direction must not reorder the brightest texels.
    eps = 1e-2
    fd = (loss(faces + eps * direction) - loss(faces - eps * direction)) / (2 * eps)
    an = jnp.sum(g * direction)
    assert abs(float(fd) - float(an)) <= 2e-3 * max(1.0, abs(float(an))) + 1e-3 * float(jnp.sum(jnp.abs(g * direction)))


def test_auto_under_jit_needs_structure():
    sky = procedural_sky(8)
    n = jnp.asarray(fibonacci_sphere(10), jnp.float32)
    f = jax.jit(lambda faces: lt.irradiance(CubeMap(faces), n, method="auto"))
    with pytest.raises(ValueError, match="num_lights"):
        f(sky.faces)
    g = jax.jit(lambda faces: lt.irradiance(CubeMap(faces), n, method="auto", num_lights=4, order=2))
    assert np.isfinite(np.asarray(g(sky.faces))).all()


# --------------------------------------------------------------------------------------
# Export formats (checked against the published evaluation code of each consumer)


def _threejs_get_irradiance_at(c, n):
    # three.js src/math/SphericalHarmonics3.js getIrradianceAt
    x, y, z = n
    return (
        c[0] * 0.886227
        + c[1] * 2.0 * 0.511664 * y
        + c[2] * 2.0 * 0.511664 * z
        + c[3] * 2.0 * 0.511664 * x
        + c[4] * 2.0 * 0.429043 * x * y
        + c[5] * 2.0 * 0.429043 * y * z
        + c[6] * (0.743125 * z * z - 0.247708)
        + c[7] * 2.0 * 0.429043 * x * z
        + c[8] * 0.429043 * (x * x - y * y)
    )


def _filament_irradiance_sh(c, n):
    # Filament shaders: Irradiance_SphericalHarmonics (pre-scaled coefficients, gives E / pi)
    x, y, z = n
    return c[0] + c[1] * y + c[2] * z + c[3] * x + c[4] * y * x + c[5] * y * z + c[6] * (3 * z * z - 1) + c[7] * z * x + c[8] * (x * x - y * y)


def _babylon_irradiance(c, n):
    # Babylon.js SH3ylmBasisConstants (with the Condon-Shortley phase) x trigonometric terms
    x, y, z = n
    k = [
        np.sqrt(1 / (4 * np.pi)),
        -np.sqrt(3 / (4 * np.pi)),
        np.sqrt(3 / (4 * np.pi)),
        -np.sqrt(3 / (4 * np.pi)),
        np.sqrt(15 / (4 * np.pi)),
        -np.sqrt(15 / (4 * np.pi)),
        np.sqrt(5 / (16 * np.pi)),
        -np.sqrt(15 / (4 * np.pi)),
        np.sqrt(15 / (16 * np.pi)),
    ]
    t = [1, y, z, x, x * y, y * z, 3 * z * z - 1, x * z, x * x - y * y]
    return sum(c[i] * k[i] * t[i] for i in range(9))


def test_export_formats_against_published_definitions():
    sky = procedural_sky(16)
    coeffs = np.asarray(lt.sh_project(sky, 2), np.float64)
    n = fibonacci_sphere(50)
    e = np.asarray(lt.sh_irradiance(jnp.asarray(coeffs, jnp.float32), jnp.asarray(n, jnp.float32)), np.float64)
    out = lt.export_sh(coeffs)
    three = np.asarray(out["threejs_SphericalHarmonics3"])
    fil = np.asarray(out["filament_sh_txt_prescaled"])
    gltf = np.asarray(out["gltf_EXT_lights_image_based_irradianceCoefficients"])
    for i, ni in enumerate(n):
        np.testing.assert_allclose(_threejs_get_irradiance_at(three, ni), e[i], rtol=2e-5, atol=1e-4)
        np.testing.assert_allclose(_filament_irradiance_sh(fil, ni) * np.pi, e[i], rtol=2e-5, atol=1e-4)
        np.testing.assert_allclose(_babylon_irradiance(gltf, ni), e[i], rtol=2e-5, atol=1e-4)
    lines = out["filament_sh_txt"].splitlines()
    assert len(lines) == 9 and lines[0].endswith("// L00, irradiance, pre-scaled base") and "L2-2" in lines[4]


def test_irradiance_command_helper():
    sky = procedural_sky(16)
    import json

    for method in ("auto", "sh", "exact"):
        cube, info = lt.irradiance_command(sky, method=method, size=8)
        assert isinstance(cube, CubeMap) and cube.faces.shape == (6, 8, 8, 3)
        assert np.isfinite(np.asarray(cube.faces)).all()
        text = json.dumps(lt.sh_export._jsonable(info))
        assert "threejs_SphericalHarmonics3" in text and info["method"] == method
    with pytest.raises(ValueError):
        lt.irradiance_command(sky, method="nope")


def test_split_family_disc_lights_plus_residual_sh():
    """Clustered disc lights (lighting.split) + order-4 SH of the residual, reused under jit."""
    from envmap_jax.lighting.split import find_light_clusters

    sky = procedural_sky(16)
    n = jnp.asarray(fibonacci_sphere(300), jnp.float32)
    clusters = find_light_clusters(sky, 4.0)
    f = jax.jit(lambda faces: lt.fit_irradiance_model(CubeMap(faces), 0, 4, clusters=clusters)(n))
    ref = np.asarray(lt.irradiance(sky, n, method="exact"))
    rel = _per_normal_rel(np.asarray(f(sky.faces)), ref)
    # Measured 0.32 % mean, 7.4 % max (6 x 16^2 cube: each lamp is a few 5.6-degree texels,
    # whose outline the disc only approximates where the lamp straddles the horizon).
    assert rel.mean() <= 0.01 and rel.max() <= 0.10, (rel.mean(), rel.max())
    model = lt.irradiance_auto(sky, num_normals=300, contrasts=(4.0,))
    fams = {c["family"] for c in model.describe()["candidates"]}
    assert "split" in fams


# --------------------------------------------------------------------------------------
# Block lights and the sh family's structure


@pytest.mark.parametrize("kind,shape,block", [("latlong", (16, 32), 4), ("latlong", (8, 16), 1), ("cube", (8,), 2)])
def test_texel_blocks_tile_the_map_once(kind, shape, block):
    tb = lt.texel_blocks(kind, shape, block)
    n = shape[0] * shape[1] if kind == "latlong" else 6 * shape[0] ** 2
    assert tb.shape == (n // block**2, block**2)
    assert np.array_equal(np.sort(tb.reshape(-1)), np.arange(n))
    # each block is one square of rows and columns (of one face)
    rows = (tb // (shape[1] if kind == "latlong" else shape[0])) % (shape[0])
    assert (np.ptp(rows, axis=1) == block - 1).all()
    with pytest.raises(ValueError, match="do not tile"):
        lt.texel_blocks(kind, shape, 3)


def test_block_light_is_exact_where_the_block_is_lit_and_errs_only_at_its_horizon():
    h, w = 32, 64
    rng = np.random.default_rng(0)
    # one colour times a random grey: no colour spread, so where the block is lit its light is exact
    img = ((rng.random((h, w, 1)) + 0.1) * np.array([1.0, 0.8, 0.6])).astype(np.float32)
    env = LatLong(jnp.asarray(img))
    tb = lt.texel_blocks("latlong", (h, w), 4)
    block = tb[[70]]  # 4 x 4 texels just below the horizon, ~22 degrees across
    lights = lt.block_lights(env, block)
    dirs, omega = ll.texel_grid64(h, w).reshape(-1, 3), ll.solid_angles64(h, w).reshape(-1)
    p = img.reshape(-1, 3).astype(np.float64)[block[0]] * omega[block[0], None]
    normals = fibonacci_sphere(4000)
    exact = np.maximum(normals @ dirs[block[0]].T, 0.0) @ p
    got = np.asarray(lt.shade_lights(lights, jnp.asarray(normals, jnp.float32), directional=True), np.float64)
    cos_t = normals @ dirs[block[0]].T
    lit, dark = (cos_t > 0).all(axis=1), (cos_t < 0).all(axis=1)
    assert np.abs(got - exact)[lit].max() <= 1e-5 * exact.max()  # the first moment, exactly
    assert np.abs(got[dark]).max() == 0.0 and np.abs(exact[dark]).max() == 0.0
    assert np.abs(got - exact)[~lit & ~dark].max() > 10 * np.abs(got - exact)[lit].max()  # the horizon band
    # one texel per light: the texels' exact irradiance
    one = lt.block_lights(env, tb[:3].reshape(-1, 1)[:5])
    p1 = img.reshape(-1, 3).astype(np.float64)[tb[:3].reshape(-1)[:5]] * omega[tb[:3].reshape(-1)[:5], None]
    e1 = np.maximum(normals @ dirs[tb[:3].reshape(-1)[:5]].T, 0.0) @ p1
    g1 = np.asarray(lt.shade_lights(one, jnp.asarray(normals, jnp.float32), directional=True), np.float64)
    assert np.abs(g1 - e1).max() <= 1e-6 * e1.max()


def _protocol_maps():
    import sun_scenes as ss

    import envmap_jax.maps.procedural as pr

    maps = {p.stem: ss.area_average(_read_hdr(p).astype(np.float64), 128) for p in POLYHAVEN}
    for sun in (1e5, 3e5):
        sky = pr.default_sky(sun_radiance=sun, sun_elevation_deg=20.0, sun_azimuth_deg=40.0)
        maps[f"procedural_sun_{sun:.0e}"] = np.asarray(pr.procedural_sky(128, "latlong", sky=sky).image, np.float64)
    return maps


@pytest.mark.slow
def test_auto_meets_the_diffuse_target_on_every_map_and_its_structure_refits_under_jit():
    """Issue 13's set-up (scripts/bench_irradiance.py --protocol): 128 x 256 maps, 3000
    Fibonacci normals, a float64 brute-force reference over every texel. The chosen
    structure is reused under jit on the map as an argument and gives the same model;
    its cost model is within 3x order-2 SH (measured times: the benchmark)."""
    if len(POLYHAVEN) < 10:
        pytest.skip(f"the ten Poly Haven maps are not under {DATA / 'polyhaven_1k'}")
    normals = fibonacci_sphere(3000)
    n32 = jnp.asarray(normals, jnp.float32)
    worst, chosen = {}, {}
    for name, img in _protocol_maps().items():
        ref = _exact_latlong_np(img, normals)
        image = jnp.asarray(img, jnp.float32)
        model = lt.irradiance_auto(LatLong(image), num_normals=3000)
        d = model.describe()
        e = np.asarray(model(n32))
        rel = _per_normal_rel(e, ref)
        worst[name] = (rel.mean(), rel.max())
        chosen[name] = (d["num_texel_lights"], d["light_block"], d["order"])
        assert d["status"] == "target met within cost budget" and d["cost_ratio_vs_sh2"] <= 3.0, (name, d["status"])
        refit = jax.jit(lambda im: lt.fit_irradiance_model(LatLong(im), 0, d["order"], light_texels=model.light_texels)(n32))
        assert np.allclose(np.asarray(refit(image)), e, rtol=1e-4, atol=1e-5 * e.max()), name
    bad = {k: v for k, v in worst.items() if not (v[0] <= 0.005 and v[1] <= 0.02)}
    assert not bad, bad  # measured: mean 0.007-0.104 %, max 0.59-1.11 %
    # the structure follows the map: several orders and light counts, not one fixed choice
    assert len({c[2] for c in chosen.values()}) >= 3 and len({c[0] for c in chosen.values()}) >= 3, chosen


def test_high_order_model_at_fixed_and_traced_normals_agree():
    """Normals known when the program is built get their basis from numpy (a constant);
    traced normals run the band recurrence: the same irradiance."""
    img = np.asarray(procedural_sky(16, "latlong").image, np.float32)
    model = lt.fit_irradiance_model(LatLong(jnp.asarray(img)), 0, 16, light_texels=lt.texel_blocks("latlong", img.shape[:2], 1)[:4])
    n = jnp.asarray(fibonacci_sphere(300), jnp.float32)
    fixed = np.asarray(jax.jit(lambda: model(n))())
    traced = np.asarray(jax.jit(lambda nn: model(nn))(n))
    eager = np.asarray(model(n))
    assert np.allclose(fixed, traced, rtol=2e-5, atol=2e-5 * np.abs(fixed).max())
    assert np.allclose(eager, traced, rtol=2e-5, atol=2e-5 * np.abs(fixed).max())


def test_auto_orders_follow_the_map_and_an_order_it_cannot_hold_is_refused():
    env = procedural_sky(16, "latlong")  # 16 x 32: rows resolve |m| <= 16
    orders = {c["order"] for c in lt.irradiance_auto(env, num_normals=100).describe()["candidates"]}
    assert max(orders) == 16 and 24 not in orders
    with pytest.raises(ValueError, match="at least 48 texels wide"):
        lt.irradiance_auto(env, orders=(24,))
    cube = procedural_sky(8)  # cube maps: the default search stops at order 8, a given order is honoured
    assert max(c["order"] for c in lt.irradiance_auto(cube, num_normals=50).describe()["candidates"]) == 8
    assert lt.irradiance_auto(cube, orders=(10,), num_normals=50).describe()["order"] == 10
