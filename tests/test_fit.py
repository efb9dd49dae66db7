"""The least-squares solve: seam graph, robust residuals, same-model recovery, censoring,
robustness, the discrepancy rule and failure reporting."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import ConvergenceError, PhotoError
from envmap_jax.maps.cubemap import texel_directions
from envmap_jax.lighting.irradiance import irradiance
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax import inverse as F
from envmap_jax.inverse import ProbeView, SphereCircle, ball_samples, parse_ball, render_samples
from envmap_jax.inverse.photo import Photo


def _data(w, size, fov=None, noise=1e-3, seed=0, spp=2):
    truth = procedural_sky(size)
    view = ProbeView(w, w, SphereCircle(w / 2, w / 2, w / 2 - 1), fov)
    smp = ball_samples(view, parse_ball("chrome"), spp=spp)
    y = render_samples(truth, smp)
    sig = jnp.full_like(y, noise) * jnp.median(y)
    return truth, smp, y, sig


def _observed(prob):
    h = np.asarray(prob.h_data)
    return h > 0.05 * np.median(h[h > 0])


def test_edge_pairs_seam_aware():
    s = 6
    pairs = np.asarray(F.edge_pairs(s))
    assert pairs.shape == (12 * s * s, 2)
    deg = np.bincount(pairs.ravel(), minlength=6 * s * s)
    assert np.all(deg == 4)
    d = np.asarray(texel_directions(s), np.float64).reshape(-1, 3)
    ang = np.arccos(np.clip(np.sum(d[pairs[:, 0]] * d[pairs[:, 1]], -1), -1, 1))
    assert ang.max() < 2.0 * (np.pi / 2 / s)  # neighbours are adjacent, across seams too


def test_robust_residual_squares_and_gradients():
    r = jnp.array([-10.0, -2.0, 0.0, 0.5, 3.0, 50.0])
    h = F.robust_residual(r, "huber", 1.0)
    a = np.abs(np.asarray(r))
    np.testing.assert_allclose(np.asarray(h) ** 2 / 2, np.where(a <= 1, a * a / 2, a - 0.5), rtol=1e-6)
    c = F.robust_residual(r, "cauchy", 1.0)
    np.testing.assert_allclose(np.asarray(c) ** 2 / 2, 0.5 * np.log1p(a * a), rtol=1e-5)
    for loss in ("huber", "cauchy", "l2"):
        g = jax.grad(lambda v: jnp.sum(F.robust_residual(v, loss, 1.0) ** 2))(r)
        assert np.all(np.isfinite(np.asarray(g)))
    g0 = jax.grad(lambda v: F.robust_residual(v, "cauchy", 1.0))(0.0)
    assert abs(float(g0) - 1.0) < 1e-6


@pytest.mark.parametrize("fov", [None, 25.0])
def test_same_model_noise_free_recovery_small(fov):
    # Small version of the check (512^2 photo -> 6x32^2, in test_..._full below):
    # a 128^2 photo of a 6x8^2 map, noise-free data weighted as if sigma = 1e-3.
    truth, smp, y, sig = _data(128, 8, fov)
    prob = F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), 8)
    fit = F.fit_map(prob, prior_weight=1e-6, loss="l2")
    obs = _observed(prob)
    if fov is not None:
        assert obs.mean() < 0.995  # the back of the ball (a ~12 degree cap) is not seen
    x, xt = np.asarray(fit.cube.faces), np.asarray(truth.faces)
    rel = np.linalg.norm((x - xt)[obs]) / np.linalg.norm(xt[obs])
    assert rel < 1e-3, rel
    assert np.median(np.abs(x - xt)[obs] / xt[obs]) < 1e-3


@pytest.mark.slow
def test_same_model_noise_free_recovery_full():
    truth, smp, y, sig = _data(512, 32)
    prob = F.make_problem(F.ProbeData(smp, y, sig, jnp.zeros(y.shape, bool)), 32)
    fit = F.fit_map(prob, prior_weight=1e-6, loss="l2")
    obs = _observed(prob)
    x, xt = np.asarray(fit.cube.faces), np.asarray(truth.faces)
    assert np.linalg.norm((x - xt)[obs]) / np.linalg.norm(xt[obs]) < 1e-3
    assert np.max(np.abs(x - xt)[obs] / xt[obs]) < 1e-2


def test_censored_pixels_are_lower_bounds():
    truth, smp, y, sig = _data(96, 8, noise=1e-2)
    clip = float(np.percentile(np.asarray(y), 97))
    cen = y >= clip
    yc = jnp.minimum(y, clip)
    prob = F.make_problem(F.ProbeData(smp, yc, sig, cen), 8)
    fit = F.fit_map(prob, prior_weight=1e-4)
    pred = np.asarray(F.apply_operator(prob.op, fit.cube.faces))
    c = np.asarray(cen)
    # censored pixels: the model reaches at least the clip level (within 3 sigma) ...
    assert np.mean(pred[c] >= clip - 3 * np.asarray(sig)[c]) > 0.99
    # ... and is not pulled down to it: the sun texel keeps most of its true radiance
    sun = np.unravel_index(np.argmax(np.asarray(truth.faces)[..., 0]), truth.faces.shape[:3])
    assert np.asarray(fit.cube.faces)[sun][0] > 0.3 * np.asarray(truth.faces)[sun][0]
    # treating the clipped values as data instead gives a much dimmer sun
    naive = F.fit_map(F.make_problem(F.ProbeData(smp, yc, sig, jnp.zeros_like(cen)), 8), prior_weight=1e-4)
    assert np.asarray(naive.cube.faces)[sun][0] < 0.5 * np.asarray(fit.cube.faces)[sun][0]


def test_huber_resists_outliers():
    truth, smp, y, sig = _data(96, 8, noise=1e-2)
    rng = np.random.default_rng(3)
    bad = rng.random(y.shape[0]) < 0.05
    yo = np.asarray(y).copy()
    yo[bad] += 5.0 * float(np.median(yo))  # the photographer / dust: bright blobs
    yo = yo + np.asarray(sig) * rng.standard_normal(yo.shape)
    errs = {}
    for loss in ("l2", "huber"):
        prob = F.make_problem(F.ProbeData(smp, jnp.asarray(yo, jnp.float32), sig, jnp.zeros(y.shape, bool)), 8)
        fit = F.fit_map(prob, prior_weight=1e-3, loss=loss, raise_on_failure=False)
        obs = _observed(prob)
        xt = np.asarray(truth.faces)
        errs[loss] = np.median(np.abs(np.asarray(fit.cube.faces) - xt)[obs] / xt[obs])
    assert errs["huber"] < 0.3 * errs["l2"], errs


def test_discrepancy_principle_hits_chi2_target():
    truth, smp, y, sig = _data(96, 8, noise=0.05)
    yn = y + sig * jax.random.normal(jax.random.PRNGKey(4), y.shape)
    prob = F.make_problem(F.ProbeData(smp, yn, sig, jnp.zeros(y.shape, bool)), 8)
    fit = F.fit_map(prob, prior_weight="auto", loss="l2")
    per = fit.chi2 / fit.num_data
    assert 0.8 < per < 1.25, (per, fit.history)
    # the target is a real constraint: a heavy prior misses it
    heavy = F.fit_map(prob, prior_weight=1e4, loss="l2", raise_on_failure=False)
    assert heavy.chi2 / heavy.num_data > 1.5


def test_unfittable_data_raise_convergence_error_with_residual():
    _, smp, y, sig = _data(64, 4)
    # A negative photo cannot come from a positive map.
    prob = F.make_problem(F.ProbeData(smp, -jnp.abs(y) - 1.0, sig, jnp.zeros(y.shape, bool)), 4)
    with pytest.raises(ConvergenceError, match="chi\\^2 per datum reached"):
        F.fit_map(prob, prior_weight=1e-3)


def test_fit_probe_bad_input():
    a = np.full((40, 40, 3), 0.5, np.float32)
    ph1 = Photo(a, a * 0 + 0.01, np.zeros(a.shape, bool), 0.1, True, "a")
    ph2 = Photo(a[:30], a[:30] * 0 + 0.01, np.zeros(a[:30].shape, bool), 0.2, True, "b")
    # brackets of different sizes are registered (inverse/registration.py) rather than
    # refused; HDR photos, though, are already merged: a clear error, not a silent merge
    with pytest.raises(PhotoError, match="must be LDR"):
        F.fit_probe([ph1, ph2], sphere=(20, 20, 15))
    ph3 = Photo(a, a * 0 + 0.01, np.ones(a.shape, bool), None, False, "c")
    with pytest.raises(PhotoError, match="clipped"):
        F.fit_probe(ph3, sphere=(20, 20, 15))


# --------------------------------------------------------------------------------------
# fit_probe's models: rough balls, SH + lights, several views


def _analytic_photo(sky, w, fov, **kw):
    from envmap_jax.testing import analytic_probe_photo

    return analytic_probe_photo(sky, w, fov, **kw)


def test_fit_probe_sh_and_lights_finds_the_sun():
    """``model="sh"``: a smooth sky (SH order 2) and a sun of 2 degrees radius, 1000 times
    the sky; one light. The photo integrates the analytic sky over each pixel with 16 x 16
    samples: at 4 x 4 (the generator's default) the sun's few pixels are aliased, and
    its power is then not determined by the data. It sits on
    the sun, and the whole model (SH + light) casts the sky's irradiance.

    The split of the sun's power between the lobe and the order-2 SH is not determined by
    the data: two fits that both reach chi^2/N = 1.00 put 0.944 (Intel) and 0.868 (AMD) of
    it in the lobe. What the photo does determine is the light the scene casts, so that is
    what is asserted: the irradiance of the fitted model against the analytic sky's."""
    from envmap_jax.maps.procedural import DiscLight, ProceduralSky

    radius_deg = 2.0
    sun = DiscLight(np.array([0.41, 0.57, 0.71]) / np.linalg.norm([0.41, 0.57, 0.71]), radius_deg,
                    np.array([1000.0, 950.0, 850.0]))
    sky = ProceduralSky(np.array([0.3, 0.5, 1.0]), np.array([1.0, 1.05, 1.1]), np.array([0.9, 0.95, 1.0]), (sun,))
    photo, view = _analytic_photo(sky, 64, 20.0, supersample=16)
    res = F.fit_probe(photo, sphere=tuple(view.circle), fov=20.0, model="sh", sh_order=2, num_lights=1)
    rep = res.report
    chosen = rep["model"]["parametric"]["chosen"]
    assert rep["model"]["map"] == "sh" and res.uncertainty is None and chosen["sh_order"] == 2
    assert chosen["num_lights"] == 1 and rep["model"]["parametric"]["rule"] == "given"
    best = max(chosen["lights"], key=lambda l: sum(l["power"]))
    ang = np.degrees(np.arccos(np.clip(np.dot(best["direction"], sun.direction), -1, 1)))
    true_power = np.asarray(sun.radiance) * 2 * np.pi * (1 - np.cos(np.radians(radius_deg)))
    ratio = np.asarray(best["power"]) / true_power
    # Normals toward the sun, the axes the ball sees (+Z faces the camera) and two between.
    normals = np.array([sun.direction, [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                        [0.6, 0.0, 0.8], [-0.48, 0.6, 0.64]])
    truth = procedural_sky(64, sky=sky, supersample=8)
    e_fit = np.asarray(irradiance(res.map, jnp.asarray(normals, jnp.float32), method="exact"), np.float64)
    e_true = np.asarray(irradiance(truth, jnp.asarray(normals, jnp.float32), method="exact"), np.float64)
    rel = np.abs(e_fit / e_true - 1)
    print("sun: angle", ang, "lobe power ratio", ratio, "irradiance rel. error", rel.max(axis=1),
          "chi2/N", rep["residual"]["chi2_per_datum"])
    assert ang < 1.5  # measured 0.88 degrees (a Gaussian lobe fitted to a disc)
    assert np.all(np.abs(ratio - 1) < 0.05)  # measured 1.007 (AMD EPYC)
    assert rel.max() < 0.03  # measured 0.017 (AMD EPYC)
    assert res.map.size == rep["model"]["face_size"] >= 8 and np.isfinite(np.asarray(res.map.faces)).all()
    with pytest.raises(Exception, match="smooth balls"):
        F.fit_probe(photo, sphere=tuple(view.circle), fov=20.0, model="sh", ball="chrome:0.3")
    with pytest.raises(ValueError, match="sh_order"):
        F.fit_probe(photo, sphere=tuple(view.circle), fov=20.0, model="sh", sh_order=12)


def test_fit_probe_rough_ball_chooses_face_and_working_size():
    """A rough ball given as ``chrome:0.3``: the face comes from the lobe's bandwidth (8 for
    r = 0.3, however many pixels) and the photo is reduced to the pixels that face needs
    (each costs lobe samples x 4 operator entries). The photo: a face-64 cube of the
    procedural sky seen through 256 lobe samples per pixel (a finer map and 2-4x the
    lobe samples the fit uses; the rough-ball model against Mitsuba is in test_glossy),
    the default sky without its sun (a 0.27-degree sun's highlight is as small as the
    lobe, and it is what a face-8 map cannot hold: chi^2 / N 11.9 with it)."""
    from envmap_jax import testing as E
    from envmap_jax.inverse import glossy_face_size
    from envmap_jax.inverse.photo import photo_from_array

    w, fov = 192, 20.0
    circle = SphereCircle(*E.probe_circle(w, w, fov, E.probe_camera_distance(fov, 0.85)))
    view = ProbeView(w, w, circle, fov)
    smp = ball_samples(view, parse_ball("chrome:0.3"), spp=2, lobe_samples=64)
    from envmap_jax.maps.procedural import default_sky

    sky = default_sky(sun_radiance=0.0)
    y = np.asarray(render_samples(procedural_sky(64, sky=sky), smp), np.float64)
    img = np.full((w * w, 3), 0.05)
    img[np.asarray(smp.pixel)] = y
    sigma = 0.003 * float(np.median(y))
    img = img.reshape(w, w, 3) + sigma * np.random.default_rng(0).standard_normal((w, w, 3))
    photo = photo_from_array(img.astype(np.float32), hdr=True, noise=sigma)
    res = F.fit_probe(photo, sphere=tuple(circle), fov=fov, ball="chrome:0.3", uncertainty=False)
    m = res.report["model"]
    print(m, res.report["residual"])
    assert m["face_size"] == glossy_face_size(0.3) == 8 and "GGX lobe" in m["size_rule"]
    assert m["working_downsample"] >= 2 and m["ball_roughness"] == pytest.approx(0.3)
    assert m["lobe_samples_per_pixel"] >= 64
    assert res.report["ball_roughness"]["source"] == "ball"
    assert res.report["residual"]["chi2_per_datum"] < 2.5  # measured 1.71
    truth = np.asarray(procedural_sky(8, sky=sky).faces, np.float64)
    front = np.asarray(texel_directions(8))[..., 2] > 0.3  # the hemisphere the ball shows well
    est = np.asarray(res.map.faces, np.float64)
    rel = np.median(np.abs(est - truth)[front] / truth[front])
    print("median relative error, front texels", rel)
    assert rel < 0.12  # measured 0.075 (face 8: each texel averages 11 degrees of the lamps' edges)
    # The roughness fitted instead of given: searched on a ball of at most 64 px radius,
    # then the photo reduced and the face chosen for the roughness found.
    fitted = F.fit_probe(photo, sphere=tuple(circle), fov=fov, ball="chrome", roughness="fit", uncertainty=False)
    rr = fitted.report["ball_roughness"]
    print("fitted roughness", rr["value"], fitted.report["model"]["face_size"], fitted.report["model"]["working_downsample"])
    assert rr["source"].startswith("fitted") and abs(rr["value"] - 0.3) < 0.08  # measured 0.285
    assert fitted.report["model"]["face_size"] == glossy_face_size(rr["value"])
    assert fitted.report["model"]["working_downsample"] >= 2
    with pytest.raises(Exception, match="roughness"):
        F.fit_probe(photo, sphere=tuple(circle), fov=fov, roughness=1.5)


# --------------------------------------------------------------------------------------
# The command line's --rotate (world frame) and --exposures (brackets without EXIF)


def _sky_and_ground(world_dirs):
    """A bright sky (y > 0, brighter toward +X) over a dark ground (0.1), linear radiance."""
    d = np.asarray(world_dirs, np.float64)
    sky = (1.0 + 0.3 * d[..., 0])[..., None] * np.array([0.8, 0.9, 1.0])
    return np.where(d[..., 1:2] > 0, sky, 0.1)


@pytest.mark.slow
def test_cli_rotate_puts_the_sky_up_and_exposures_merge_brackets(tmp_path):
    """A camera looking straight up (``--rotate 0,90,0``: pitch +90 turns its view
    direction -Z to world +Y, docs/conventions.md) photographs a mirror ball (orthographic)
    under a bright sky over a dark ground, the radiance evaluated analytically at 4 x 4
    sub-pixel mirror directions. Two 8-bit PNG brackets with no EXIF, their exposure times
    given by ``--exposures``. The fitted map, written in the world frame, must hold the sky
    at +Y: in the camera frame the sky lies at -Z (behind the ball, toward the rim), and
    the opposite pitch would put it at -Y."""
    from envmap_jax import io
    from envmap_jax.cli import main
    from envmap_jax.maps.sphere import rotation_matrix

    w, circle = 64, SphereCircle(32.0, 32.0, 28.0)
    view = ProbeView(w, w, circle)
    r = np.asarray(rotation_matrix(0.0, 90.0, 0.0), np.float64)
    k = 4
    o = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(o, o)
    jj, ii = np.meshgrid(np.arange(w), np.arange(w))
    from envmap_jax.inverse import sample_geometry

    geo = sample_geometry(view, jj[..., None] + ox.ravel(), ii[..., None] + oy.ravel())
    world = np.asarray(geo.dirs, np.float64) @ r.T  # camera-to-world
    rad = np.where(np.asarray(geo.hit)[..., None], _sky_and_ground(world), 0.05).mean(axis=2)
    times = (1.0 / 64.0, 1.0 / 16.0)
    paths = []
    for i, t in enumerate(times):
        p = tmp_path / f"up{i}.png"
        io.write_image(p, (rad * t * 40.0).astype(np.float32))  # sRGB, clipped at 1, 8 bits
        paths.append(str(p))
    out = tmp_path / "world.exr"
    code = main(["fit", *paths, "--out", str(out), "--sphere", "32,32,28", "--orthographic", "--ball", "mirror",
                 "--size", "8", "--exposures", ",".join(f"{t:g}" for t in times), "--rotate", "0,90,0",
                 "--report", str(tmp_path / "rep.json")])
    assert code == 0
    env = io.read_envmap(out)
    faces = np.asarray(env.faces, np.float64).mean(axis=-1)
    dirs = np.asarray(texel_directions(env.size), np.float64)
    y = dirs[..., 1]
    sky = faces[(y > 0.15) & (y < 0.6)].mean()  # the sky the ball shows (between its rim and its equator)
    ground = faces[y < -0.3].mean()
    print("sky / ground", sky / ground)
    assert sky > 5.0 * ground  # measured 8.9 (the sky's texels at its rim, 0.8-1.3, over the ground's 0.1)
    import json

    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["merged_brackets"] and rep["rotate"]["yaw_pitch_roll_deg"] == [0.0, 90.0, 0.0]
    assert "world" in rep["model"]["frame"]
    # Bad input, before any work: one time per photo.
    assert main(["fit", *paths, "--out", str(tmp_path / "x.exr"), "--exposures", "0.1"]) == 2
    assert main(["fit", *paths, "--out", str(tmp_path / "x.exr"), "--exposures", "0.1,-1"]) == 2
    assert main(["fit", *paths, "--out", str(tmp_path / "x.exr"), "--rotate", "0,nan,0"]) == 2
    assert not (tmp_path / "x.exr").exists()


def test_fit_config_is_typed_and_shared_by_every_layer():
    """One FitConfig: bad values refused on construction (before any work), overrides
    checked again, and the lower layers' defaults read from it."""
    import inspect

    from envmap_jax.inverse import FitConfig
    from envmap_jax.inverse.config import DEFAULTS

    with pytest.raises(ValueError, match="loss"):
        FitConfig(loss="l1")
    with pytest.raises(ValueError, match="prior_weight"):
        FitConfig(prior_weight="gcvv")
    with pytest.raises(ValueError, match="size"):
        FitConfig(size=0)
    with pytest.raises(Exception, match="roughness"):
        FitConfig(roughness=1.5)
    with pytest.raises(TypeError, match="unknown FitConfig"):
        DEFAULTS.replace(sizee=8)
    with pytest.raises(ValueError, match="face_sizes"):
        DEFAULTS.replace(face_sizes=(32, 16))
    assert DEFAULTS.replace(size=16).size == 16 and DEFAULTS.size == "auto"
    with pytest.raises(Exception):
        DEFAULTS.size = 8  # frozen
    for fn, name, field in ((F.fit_map, "loss", DEFAULTS.data_loss), (F.fit_map, "prior", DEFAULTS.prior),
                            (F.fit_map, "prior_weight", DEFAULTS.prior_weight), (F.fit_views, "loss", DEFAULTS.data_loss),
                            (F.fit_views, "model_error", DEFAULTS.provisional_model_error)):
        assert inspect.signature(fn).parameters[name].default == field, (fn.__name__, name)


def test_fit_compile_cache_in_the_user_cache_folder(tmp_path, monkeypatch):
    """``envmap-jax fit`` keeps compiled programs in $XDG_CACHE_HOME/envmap_jax/xla and the
    traced solves in .../envmap_jax/programs, leaves an XLA cache folder the user set alone,
    and ENVMAP_JAX_COMPILE_CACHE=0 switches both off."""
    import jax

    from envmap_jax.cli._fit import enable_compile_cache
    from envmap_jax.inverse.programs import program_cache, use_program_cache

    saved = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    saved_programs = use_program_cache(None)
    try:
        monkeypatch.setenv("ENVMAP_JAX_COMPILE_CACHE", "0")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "off"))
        assert enable_compile_cache() is None and program_cache() is None
        assert not (tmp_path / "off").exists()
        monkeypatch.setenv("ENVMAP_JAX_COMPILE_CACHE", "1")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg0"))
        assert enable_compile_cache() == str(tmp_path / "mine")
        assert program_cache() == str(tmp_path / "xdg0" / "envmap_jax" / "programs")
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        path = enable_compile_cache()
        assert path == str(tmp_path / "xdg" / "envmap_jax" / "xla") and (tmp_path / "xdg" / "envmap_jax" / "xla").is_dir()
        assert jax.config.jax_compilation_cache_dir == path
        assert program_cache() == str(tmp_path / "xdg" / "envmap_jax" / "programs")
        assert (tmp_path / "xdg" / "envmap_jax" / "programs").is_dir()
    finally:
        jax.config.update("jax_compilation_cache_dir", saved[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", saved[1])
        use_program_cache(saved_programs)


def test_face_search_starts_at_the_two_finest_levels_and_steps_down_while_the_finer_does_not_pay():
    """choose_face's walk (GCV with a 10 % gain per level): a photo with detail at every
    scale (the analytic sky's sun) keeps the cap after two levels, without the coarsest;
    a map that a face-16 cube holds exactly (bilinear lookups of it) steps down to 16,
    and a constant map to the coarsest level searched. The photos: a 128^2 chrome ball
    (cap 32 at one ball pixel per texel), 1 % noise, rendered by the fit's own operator
    for the last two, and from the float64 analytic sky for the first."""
    from helpers import orthographic_probe_photo
    from envmap_jax.inverse.photo import photo_from_array
    from envmap_jax.maps.cubemap import CubeMap
    from envmap_jax.maps.procedural import default_sky

    w, circle = 128, SphereCircle(64.0, 64.0, 60.0)
    view = ProbeView(w, w, circle, None)
    smp = ball_samples(view, parse_ball("chrome"), spp=4)

    def operator_photo(truth):
        y = np.asarray(render_samples(truth, smp), np.float64)
        img = np.full((w * w, 3), 0.05)
        img[np.asarray(smp.pixel)] = y
        sigma = 0.01 * float(np.median(y))
        img = img.reshape(w, w, 3) + sigma * np.random.default_rng(0).standard_normal((w, w, 3))
        return photo_from_array(img.astype(np.float32), hdr=True, noise=sigma)

    photos = {
        "sun": orthographic_probe_photo(default_sky(), w, w, tuple(circle), noise=0.01, supersample=2),
        "face16": operator_photo(procedural_sky(16, sky=default_sky(sun_radiance=0.0))),
        "constant": operator_photo(CubeMap(jnp.ones((6, 8, 8, 3), jnp.float32))),
    }
    found = {}
    for name, photo in photos.items():
        face = F.fit_probe(photo, sphere=tuple(circle), uncertainty=False).report.face
        found[name] = (face.size, [lv.size for lv in face.levels], face.rule)
    print(found)
    assert found["sun"][:2] == (32, [16, 32]) and "finest allowed" in found["sun"][2]
    assert found["face16"][:2] == (16, [16, 32, 8]) and "next finer face lowers GCV by less" in found["face16"][2]
    assert found["constant"][:2] == (8, [16, 32, 8]) and "coarsest searched" in found["constant"][2]


def test_model_error_photo_estimates_for_8_bit_photos_and_keeps_2_percent_for_hdr():
    """``model_error="photo"``: the fit estimates the model error
    (:mod:`~envmap_jax.inverse.noise_level`) for a photo made from 8-bit codes and keeps 2 %
    of the local maximum for a linear HDR one; the report's rule says which."""
    from helpers import orthographic_probe_photo
    from envmap_jax.inverse.config import DEFAULTS, FitConfig
    from envmap_jax.inverse.photo import photo_from_array
    from envmap_jax.inverse.response import srgb_oetf
    from envmap_jax.maps.procedural import default_sky

    photo_cfg = FitConfig(model_error="photo")
    assert photo_cfg.estimates_model_error(True) and not photo_cfg.estimates_model_error(False)
    assert DEFAULTS.model_error == 0.02 and not DEFAULTS.estimates_model_error(True)
    assert FitConfig(model_error="auto").estimates_model_error(False)
    assert not FitConfig(model_error=0.05).estimates_model_error(True)
    with pytest.raises(ValueError, match="model_error"):
        FitConfig(model_error="jpeg")
    w, circle = 96, (48.0, 48.0, 44.0)
    hdr = orthographic_probe_photo(default_sky(sun_radiance=0.0), w, w, circle, noise=0.003, supersample=2)
    lin = np.asarray(hdr.linear, np.float64)
    code = np.round(np.clip(srgb_oetf(np.clip(lin / np.percentile(lin, 99.0), 0.0, None)), 0, 1) * 255) / 255
    ldr = photo_from_array(code.astype(np.float32), hdr=False)
    rules = {}
    for name, photo in (("hdr", hdr), ("ldr", ldr)):
        rep = F.fit_probe(photo, sphere=circle, uncertainty=False, model_error="photo").report
        rules[name] = rep.noise["model_error_rule"]
    print(rules)
    assert rules["hdr"].startswith("fixed (a linear HDR photo)")
    # the estimate made: used ("estimated: ..."), or reported with why it was not
    assert rules["ldr"].startswith("estimated") or "the estimate (k = " in rules["ldr"]
