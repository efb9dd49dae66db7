"""Glossy (rough) probe balls (issue 5): the GGX forward model as samples, against an
independent float64 quadrature and against Mitsuba 3's ``roughconductor``; the face size a
lobe supports; fitting maps and the roughness from rough-ball photos.

Measured numbers (when the bounds were set) are in the comments next to the bounds.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import MaterialError
from envmap_jax import testing as E
from envmap_jax.inverse import lobes, resolution, roughness
from envmap_jax.inverse import (
    Ball, ProbeView, SphereCircle, apply_operator, ball_samples, parse_ball, probe_operator,
)
from envmap_jax.render.shading import CONDUCTOR_PRESETS

FOV, FILL = 20.0, 0.85


def _view(size: int, fov=FOV) -> ProbeView:
    circle = E.probe_circle(size, size, FOV, E.probe_camera_distance(FOV, FILL))
    return ProbeView(size, size, SphereCircle(*circle), fov)


# --------------------------------------------------------------------------------------
# An independent float64 reference: the GGX BRDF integrated by quadrature


_LOBES = np.array([[0.3, 0.8, -0.5], [-0.7, 0.2, 0.6], [0.1, -0.6, 0.8]], np.float64)
_LOBES /= np.linalg.norm(_LOBES, axis=1, keepdims=True)
_KAPPA = np.array([3.0, 8.0, 20.0])
_COLOURS = np.array([[1.0, 0.6, 0.3], [0.2, 0.5, 1.0], [2.0, 1.8, 1.5]])


def _analytic_env(w: np.ndarray) -> np.ndarray:
    """A smooth environment: a constant plus three wide von Mises-Fisher lobes, (..., 3)."""
    w = np.asarray(w, np.float64)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    e = np.exp(_KAPPA * (w @ _LOBES.T - 1.0))  # (..., 3 lobes)
    return 0.1 + e @ _COLOURS


def _fresnel_complex(cos: np.ndarray, eta: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a conductor from the complex-valued Fresnel
    equations (Snell's law with complex index ``n = eta + i k``), (..., 3)."""
    n = np.asarray(eta, np.float64) + 1j * np.asarray(k, np.float64)
    c = np.clip(cos, 0.0, 1.0)[..., None].astype(np.complex128)
    ct = np.sqrt(1.0 - (1.0 - c * c) / (n * n))
    rs = (c - n * ct) / (c + n * ct)
    rp = (n * c - ct) / (n * c + ct)
    return 0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2)


def _smith_lambda(cos: np.ndarray, alpha: float) -> np.ndarray:
    """Smith's ``Lambda = (sqrt(1 + alpha^2 tan^2) - 1) / 2`` for GGX (cos > 0)."""
    c = np.clip(cos, 1e-150, 1.0)
    tan2 = (1.0 - c * c) / (c * c)
    return 0.5 * (np.sqrt(1.0 + alpha * alpha * tan2) - 1.0)


def _masking(cos_v: np.ndarray, cos_l: np.ndarray, alpha: float, correlated: bool) -> np.ndarray:
    """Shadowing-masking ``G1(v) G1(l)`` (separable, Mitsuba's) or the height-correlated
    ``1 / (1 + Lambda(v) + Lambda(l))``; 0 unless both cosines are positive."""
    lv, ll = _smith_lambda(cos_v, alpha), _smith_lambda(cos_l, alpha)
    g = 1.0 / (1.0 + lv + ll) if correlated else 1.0 / ((1.0 + lv) * (1.0 + ll))
    return np.where((cos_v > 0) & (cos_l > 0), g, 0.0)


def _pixel_frames_f64(view: ProbeView, x: np.ndarray, y: np.ndarray):
    """Normal and view direction at raster points, re-derived in float64 from the known
    scene (pinhole at the origin looking down -Z, unit ball on the axis at the distance
    of ``probe_camera_distance``), not from the module's geometry code."""
    d = E.probe_camera_distance(FOV, FILL)
    tan_half = math.tan(math.radians(FOV) / 2.0)
    px = (2.0 * x / view.width - 1.0) * tan_half * view.width / view.height
    py = (1.0 - 2.0 * y / view.height) * tan_half
    u = np.stack([px, py, -np.ones_like(px)], -1)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, -d])
    b = u @ c  # o = 0: |t u - c|^2 = 1 gives t^2 - 2 b t + d^2 - 1 = 0
    disc = b * b - (d * d - 1.0)
    t = b - np.sqrt(disc)
    n = t[..., None] * u - c
    return n / np.linalg.norm(n, axis=-1, keepdims=True), -u


def _reference_lobe_integral(n: np.ndarray, v: np.ndarray, alpha: float, eta, k, nt: int = 256, nphi: int = 384,
                             correlated: bool = False):
    """``int f(v, l) L(l) (n . l) dl`` for the GGX conductor with separable Smith masking
    (or height-correlated), by quadrature over the half vector: ``dl = 4 (v . h) dh`` turns
    it into ``int F G(v, l) (v . h) / (n . v) L(l) D(h) dh``; ``D(h) cos(theta_h) dh = dt dphi / 2 pi``
    for ``tan^2 theta_h = alpha^2 t / (1 - t)``, and ``t = 1 - (1 - s)^2`` (Gauss-Legendre in
    ``s``) removes the ``1 / sqrt(1 - t)`` of the ``1 / cos(theta_h)`` factor."""
    gs, gw = np.polynomial.legendre.leggauss(nt)
    s = 0.5 * (gs + 1.0)
    ws = 0.5 * gw
    t = 1.0 - (1.0 - s) ** 2
    dt_ds = 2.0 * (1.0 - s)
    tan_h = alpha * np.sqrt(t / (1.0 - t))
    cos_h = 1.0 / np.sqrt(1.0 + tan_h * tan_h)
    sin_h = tan_h * cos_h
    phi = (np.arange(nphi) + 0.5) * 2.0 * np.pi / nphi
    # local frame of n
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    tx = np.cross(n, a)
    tx /= np.linalg.norm(tx)
    ty = np.cross(n, tx)
    h = (sin_h[:, None, None] * (np.cos(phi)[None, :, None] * tx + np.sin(phi)[None, :, None] * ty)
         + cos_h[:, None, None] * n)  # (nt, nphi, 3)
    vh = h @ v
    l = 2.0 * vh[..., None] * h - v
    nl = l @ n
    nv = float(v @ n)
    ok = (vh > 0) & (nl > 0)
    g = _masking(np.full_like(vh, nv), nl, alpha, correlated)
    f = _fresnel_complex(vh, eta, k) * (g * vh / nv / cos_h[:, None])[..., None]
    integrand = np.where(ok[..., None], f * _analytic_env(l), 0.0)
    w = (ws * dt_ds)[:, None] / nphi  # dt dphi / 2 pi with dphi = 2 pi / nphi
    return np.sum(integrand * w[..., None], axis=(0, 1))


def _pick_pixels(samples, view, radii):
    """Indices of the ball pixels whose centres lie nearest the given fractions of the outline radius."""
    pix = np.asarray(samples.pixel)
    x, y = pix % view.width + 0.5, pix // view.width + 0.5
    c = view.circle
    rho = np.hypot(x - c.cx, y - c.cy) / c.r
    return np.array([int(np.argmin(np.abs(rho - q))) for q in radii]), x, y, rho


@pytest.mark.parametrize("rough", [0.2, 0.5])
def test_glossy_samples_match_float64_quadrature(rough):
    """Centre, mid-radius, 0.85 R and the outermost whole pixel (n . v ~ 0.06: grazing,
    part of the lobe below the horizon): the sampled lobe (1024 lobe samples at the pixel
    centre) against the float64 half-vector quadrature of the GGX BRDF, smooth analytic
    environment, no cube map in between. Measured: <= 0.15 % (r = 0.2), <= 0.08 % (0.5)."""
    view = _view(48)
    smp = ball_samples(view, f"chrome:{rough}", spp=1, margin=0.0, lobe_samples=1024)
    pick, x, y, rho = _pick_pixels(smp, view, [0.0, 0.5, 0.85, 1.0])
    assert rho[pick[-1]] > 0.99
    n, v = _pixel_frames_f64(view, x[pick], y[pick])
    assert float(n[-1] @ v[-1]) < 0.1  # the rim pixel is grazing
    model = np.mean(np.asarray(smp.reflectance)[pick].astype(np.float64)
                    * _analytic_env(np.asarray(smp.dirs)[pick].astype(np.float64)), axis=1)
    p = CONDUCTOR_PRESETS["chrome"]
    ref = np.stack([_reference_lobe_integral(n[i], v[i], rough * rough, p["eta"], p["k"], 128, 192)
                    for i in range(len(pick))])
    np.testing.assert_allclose(model, ref, rtol=4e-3)


def test_reference_quadrature_is_converged_and_can_tell_models_apart():
    """The quadrature converges (doubling both node counts from the 128 x 192 the tests use
    changes it by < 3e-5, measured 1.2e-5) and can
    tell models apart at a grazing pixel: the height-correlated Smith term (measured
    +1.5 %) and a 10 % rougher lobe (-1.6 %) differ by several times the tolerance above."""
    view = _view(48)
    smp = ball_samples(view, "chrome:0.5", spp=1, margin=0.0, lobe_samples=4)
    pick, x, y, _ = _pick_pixels(smp, view, [0.97])
    n, v = _pixel_frames_f64(view, x[pick], y[pick])
    p = CONDUCTOR_PRESETS["chrome"]
    a = 0.5 ** 2
    ref = _reference_lobe_integral(n[0], v[0], a, p["eta"], p["k"], 128, 192)
    fine = _reference_lobe_integral(n[0], v[0], a, p["eta"], p["k"], 256, 384)
    assert np.max(np.abs(fine / ref - 1.0)) < 3e-5
    corr = _reference_lobe_integral(n[0], v[0], a, p["eta"], p["k"], 128, 192, correlated=True)
    rougher = _reference_lobe_integral(n[0], v[0], 0.55 ** 2, p["eta"], p["k"], 128, 192)
    print("correlated / separable - 1:", corr / ref - 1.0, "rougher:", rougher / ref - 1.0)
    assert np.min(np.abs(corr / ref - 1.0)) > 1e-2
    assert np.min(np.abs(rougher / ref - 1.0)) > 1e-2


def test_glossy_operator_matches_quadrature_through_the_cube():
    """The same model through ``probe_operator`` and a face-32 cube of the analytic map
    (point-sampled texels, seamless bilinear lookup), 2 x 2 sub-pixel samples x 256 lobe
    samples, against the quadrature averaged over the same sub-pixel positions: measured
    0.4 / 0.7 / 0.1 % at the centre, 0.6 R and 0.95 R (the lobe quadrature dominates:
    a GGX lobe's heavy tail makes 256-point QMC errors 0.4-1.5 % per sub-pixel sample)."""
    from envmap_jax.maps.cubemap import texel_directions
    from envmap_jax.render.camera import subpixel_offsets

    view = _view(48)
    rough = 0.3
    smp = ball_samples(view, f"chrome:{rough}", spp=2, margin=0.0, lobe_samples=256)
    cube = jnp.asarray(_analytic_env(np.asarray(texel_directions(32), np.float64)), jnp.float32)
    vals = np.asarray(apply_operator(probe_operator(smp, 32), cube), np.float64)
    pick, x, y, _ = _pick_pixels(smp, view, [0.0, 0.6, 0.95])
    p = CONDUCTOR_PRESETS["chrome"]
    offs = np.asarray(subpixel_offsets(4), np.float64)  # ball_samples' 2 x 2 grid
    ref = []
    for i in pick:
        n, v = _pixel_frames_f64(view, np.floor(x[i]) + offs[:, 0], np.floor(y[i]) + offs[:, 1])
        ref.append(np.mean([_reference_lobe_integral(n[j], v[j], rough * rough, p["eta"], p["k"], 128, 192)
                            for j in range(4)], axis=0))
    np.testing.assert_allclose(vals[pick], np.stack(ref), rtol=1.5e-2)


@pytest.mark.parametrize("orthographic", [False, True])
def test_vanishing_roughness_reproduces_the_mirror_model(orthographic):
    """r -> 0: the glossy operator converges to the mirror operator as the lobe (width
    ~alpha = r^2) shrinks; measured relative differences at r = 0.1 / 0.01 / 1e-4:
    perspective 0.15 / 0.0017 / 1.3e-6, orthographic 0.097 / 0.014 / 1.4e-6."""
    from envmap_jax.maps.procedural import procedural_sky

    view = _view(40, fov=None if orthographic else FOV)
    cube = procedural_sky(16)
    mirror = np.asarray(apply_operator(probe_operator(ball_samples(view, "chrome", spp=2), 16), cube.faces))
    errs = []
    for rough in (0.1, 0.01, 1e-4):
        smp = ball_samples(view, f"chrome:{rough}", spp=2, lobe_samples=4)
        got = np.asarray(apply_operator(probe_operator(smp, 16), cube.faces))
        errs.append(float(np.linalg.norm(got - mirror) / np.linalg.norm(mirror)))
    print("relative difference to the mirror model at r = 0.1, 0.01, 1e-4:", errs)
    assert errs[0] > 5 * errs[1] > 50 * errs[2]
    assert errs[2] < 2e-5


def test_grazing_and_below_horizon_samples_are_finite_with_zero_weight():
    """View at the horizon (n . v = 0), along the normal, and r = 1: finite directions,
    non-negative weights, exactly 0 below the horizon; the weights' mean is the
    directional albedo: F(0) for a nearly smooth ball, falling with roughness (masking;
    measured 0.21 at r = 1 for chrome seen along the normal)."""
    n = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], jnp.float32)
    v = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], jnp.float32)  # grazing, normal, grazing
    pts = jnp.asarray(lobes.lobe_points(np.arange(3), 1, 256)[:, 0], jnp.float32)
    ball = parse_ball("chrome")
    albedo = []
    for rough in (0.05, 0.5, 1.0):
        lobe = lobes.sample_lobe(n, v, rough * rough, pts)
        w = np.asarray(lobes.lobe_weights(ball.with_roughness(rough), lobe.cos_vh, lobe.cos_l))
        assert np.all(np.isfinite(np.asarray(lobe.dirs))) and np.all(np.isfinite(w))
        assert np.all(w >= 0)
        below = np.asarray(lobe.cos_l) <= 0
        assert np.all(w[below] == 0)
        albedo.append(w.mean(axis=1)[1])  # seen along the normal
    assert below.any()  # r = 1 at grazing sends lobe samples under the horizon
    f0 = np.asarray(ball.reflectance(jnp.array(1.0)))
    np.testing.assert_allclose(albedo[0], f0, rtol=0.01)  # nearly smooth: the Fresnel at normal incidence
    assert np.all(albedo[0] > albedo[1]) and np.all(albedo[1] > albedo[2]) and np.all(albedo[2] > 0.1)


def test_lobe_transfer_function_is_the_bandwidth_rule():
    """The premise of glossy_face_size: at normal incidence the sampled lobe passes map
    detail of degree l with the gain x K_1(x), x = 2 alpha (l + 1/2) (small-angle GGX).
    Measured |difference| < 0.02 at r = 0.2 for l up to the face-16 Nyquist degree 32."""
    from scipy.special import eval_legendre, k1

    rough = 0.2
    a = rough * rough
    pts = jnp.asarray(lobes.lobe_points(np.arange(1), 1, 16384)[:, 0], jnp.float32)
    z = jnp.array([[0.0, 0.0, 1.0]], jnp.float32)
    lobe = lobes.sample_lobe(z, z, a, pts)
    w = np.asarray(lobes.lobe_weights(parse_ball("mirror").with_roughness(rough), lobe.cos_vh, lobe.cos_l))[0, :, 0]
    cos = np.asarray(lobe.dirs, np.float64)[0, :, 2]
    for deg in (4, 8, 16, 32):
        gain = float(np.sum(w * eval_legendre(deg, cos)) / np.sum(w))
        x = 2.0 * a * (deg + 0.5)
        assert abs(gain - x * k1(x)) < 0.02, (deg, gain, x * k1(x))
    # and at the face the rule gives, the Nyquist gain is the rule's attenuation (0.1) or less
    s = resolution.glossy_face_size(rough)
    x = 4.0 * a * s
    assert s == 16 and x * k1(x) >= 0.1 and (2 * x) * k1(2 * x) < 0.1


def test_glossy_face_size_rule():
    assert [resolution.glossy_face_size(r) for r in (0.1, 0.2, 0.3, 0.4)] == [64, 16, 8, 4]
    assert resolution.glossy_face_size(0.0) == 256  # a mirror: no bandwidth limit
    assert resolution.glossy_face_size(0.9) == 4  # floor
    sizes = [resolution.glossy_face_size(r) for r in np.linspace(0.0, 1.0, 41)]
    assert all(a >= b for a, b in zip(sizes, sizes[1:]))
    # the pixel rule wins for a small photo, the lobe for a blurry ball
    assert resolution.glossy_face_size(0.1, num_pixels=3000) == 4  # 8 texels a side need 6 * 8^2 * 8 = 3072 pixels
    assert resolution.glossy_face_size(0.1, num_pixels=3100) == 8
    assert resolution.glossy_face_size(0.4, num_pixels=10**6) == 4
    with pytest.raises(MaterialError):
        resolution.glossy_face_size(-0.1)
    with pytest.raises(MaterialError):
        resolution.glossy_face_size(float("nan"))


def test_default_lobe_samples_keep_the_operator_accurate(shared_data):
    """The default lobe-sample rule against a 256-sample operator on a real map (face 8,
    the fit face of a 96^2 photo of a r = 0.3 ball; 40^2 photo here): RMS relative
    difference over the ball pixels < 1.5 % (measured 0.79 % at r = 0.2 with 32 lobe
    samples, 0.72 % at r = 0.4 with 64, the texel term of the rule taking over)."""
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_cube

    cube = to_cube(read_envmap(shared_data("envmaps", "polyhaven_1k", "potsdamer_platz_1k.hdr")), 8)
    view = _view(40)
    for rough, m in ((0.2, 32), (0.4, 64)):
        ball = parse_ball(f"chrome:{rough}")
        default = ball_samples(view, ball, spp=2, face_size=8)
        assert resolution.default_lobe_samples(rough, 8, 4) == default.dirs.shape[1] // 4 == m
        ref = ball_samples(view, ball, spp=2, lobe_samples=256)
        a = np.asarray(apply_operator(probe_operator(default, 8), cube.faces))
        b = np.asarray(apply_operator(probe_operator(ref, 8), cube.faces))
        err = float(np.linalg.norm(a - b) / np.linalg.norm(b))
        print(f"r = {rough}: default ({m} lobe samples) vs 256 operator error {err:.4f}")
        assert err < 0.015


# --------------------------------------------------------------------------------------
# Against Mitsuba 3's roughconductor


def _mitsuba():
    try:
        return E.mitsuba_variant()
    except ImportError as exc:
        pytest.skip(f"Mitsuba 3 is not available ({exc})")


def _truth(shared_data, name: str, height: int) -> np.ndarray:
    """The Poly Haven map ``name`` as a float64 lat-long of ``height`` rows (read-only: it
    is read and converted once per test process, ~2 s, and shared by the tests here)."""
    return _latlong_of(str(shared_data("envmaps", "polyhaven_1k", f"{name}_1k.hdr")), height)


@functools.lru_cache(maxsize=4)
def _latlong_of(path: str, height: int) -> np.ndarray:
    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_latlong

    image = np.asarray(to_latlong(read_envmap(path), height).image, np.float64)
    image.setflags(write=False)
    return image


@pytest.mark.parametrize("rough,bound_256,bound_default", [(0.2, 0.006, 0.015), (0.4, 0.006, 0.025)])
def test_forward_model_matches_mitsuba_roughconductor(shared_data, rough, bound_256, bound_default):
    """96^2 Mitsuba photos (roughconductor Cr, GGX, alpha = r^2, 1024 spp) of a rough chrome
    ball under potsdamer_platz vs our forward model with the TRUE map (the same lat-long,
    bilinear lookup at the lobe directions, no fit): RMS relative error over the ball
    pixels. Measured, 256 lobe samples: 0.35 % (r = 0.2), 0.40 % (r = 0.4), against a
    Mitsuba noise of 0.23 %; default samples (128 per pixel at these faces): 1.0 %, 1.9 %
    (the full-resolution map's contrast under a wide lobe; against a 256-sample operator
    at the fit face the default is within 0.8 %, test above)."""
    from envmap_jax.maps.latlong import LatLong
    from envmap_jax.maps.lookup import lookup

    _mitsuba()
    truth = _truth(shared_data, "potsdamer_platz", 64)
    size = 96
    img, circle = E.mitsuba_probe_photo(truth, "chrome", size, FOV, FILL, 1024, roughness=rough)
    view = ProbeView(size, size, SphereCircle(*circle), FOV)
    env = LatLong(jnp.asarray(truth, jnp.float32))
    errs = {}
    for m in (256, None):
        smp = ball_samples(view, f"chrome:{rough}", spp=2, margin=1.0, lobe_samples=m)
        pred = np.asarray(jnp.mean(smp.reflectance * lookup(env, smp.dirs), axis=1), np.float64)
        ref = img.reshape(-1, 3)[np.asarray(smp.pixel)]
        errs[m] = float(np.linalg.norm(pred - ref) / np.linalg.norm(ref))
        # no bias: the ball's total brightness agrees to 0.3 %
        assert abs(pred.sum() / ref.sum() - 1.0) < 3e-3
    print(f"r = {rough}: model vs Mitsuba, 256 lobe samples {errs[256]:.4f}, default {errs[None]:.4f}")
    assert errs[256] < bound_256
    assert errs[None] < bound_default
    # the smooth model is far off: the comparison can fail
    smp = ball_samples(view, "chrome", spp=2, margin=1.0)
    pred = np.asarray(jnp.mean(smp.reflectance * lookup(env, smp.dirs), axis=1), np.float64)
    ref = img.reshape(-1, 3)[np.asarray(smp.pixel)]
    assert float(np.linalg.norm(pred - ref) / np.linalg.norm(ref)) > 5 * bound_default


@pytest.mark.slow
def test_fit_probe_with_a_rough_ball_from_mitsuba(shared_data):
    """No inverse crime: a 96^2 Mitsuba photo of a r = 0.3 chrome ball (roughconductor) ->
    ``fit_probe(ball="chrome:0.3")`` at the face the lobe and the pixels support (8), then
    the three-sphere protocol under the true and the fitted map. The same photo fitted
    as a smooth ball is the contrast: its map carries the ball's blur and loses energy.
    Measured: diffuse si-RMSE 0.0024, angle 0.025 deg, power ratio 1.00 / 0.994 / 0.994,
    chi^2/N 1.49; smooth-ball fit: diffuse 0.022 / 0.23 deg, power 0.96 (fit 20 s vs
    4.4 s). (A rough ggx:0.3 sphere, measured once and left out for time: si-RMSE 0.033
    vs 0.10 for the smooth-ball fit.)"""
    from envmap_jax.inverse import fit_probe, photo_from_array
    from envmap_jax.maps.convert import to_cube
    from envmap_jax.maps.latlong import LatLong
    from envmap_jax.render.camera import look_at

    _mitsuba()
    truth = _truth(shared_data, "potsdamer_platz", 64)
    size, rough = 96, 0.3
    hdr, circle = E.mitsuba_probe_photo(truth, "chrome", size, FOV, FILL, 256, roughness=rough)
    num_pixels = ball_samples(ProbeView(size, size, SphereCircle(*circle), FOV), "chrome", spp=1, margin=0.5).num_pixels
    face = resolution.glossy_face_size(rough, num_pixels)
    assert face == 8
    photo = E.with_local_sigma(photo_from_array(hdr.astype(np.float32), hdr=True), 0.02, resolution.texel_window(circle[2], face))
    camera = look_at((0.0, 0.0, E.probe_camera_distance(FOV, FILL)), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), FOV)
    mats = {"diffuse": "diffuse:0.8"}
    true_env = LatLong(jnp.asarray(truth, jnp.float32))
    mask = E.sphere_pixel_mask(camera, 32, 32)
    ref = E.three_sphere_renders(true_env, camera, 32, 32, 4, mats)
    true_power = _power(to_cube(true_env, face).faces)
    out = {}
    for ball in (f"chrome:{rough}", "chrome"):
        fit = fit_probe(photo, size=face, sphere=circle, fov=FOV, ball=ball, model_error=0.0, loss="l2", uncertainty=False)
        m = E.three_sphere_metrics(ref, E.three_sphere_renders(fit.map, camera, 32, 32, 4, mats), mask)
        m["power_ratio"] = _power(fit.map.faces) / true_power
        out[ball] = m
        print(ball, m, "chi2/N", fit.report["residual"]["chi2_per_datum"], "time", fit.report["time_s"]["total"])
    glossy, smooth = out[f"chrome:{rough}"], out["chrome"]
    assert glossy["diffuse"]["si_rmse"] < 0.01
    assert glossy["diffuse"]["angular_deg"] < 0.1
    assert np.allclose(glossy["power_ratio"], 1.0, atol=0.03)
    # the smooth model on a rough ball is clearly worse
    assert smooth["diffuse"]["si_rmse"] > 3 * glossy["diffuse"]["si_rmse"]


def _power(faces) -> np.ndarray:
    """``sum L dOmega`` per channel of cube faces (6, S, S, 3)."""
    from envmap_jax.maps.cubemap import texel_solid_angles

    f = np.asarray(faces, np.float64)
    return (f * np.asarray(texel_solid_angles(f.shape[1]), np.float64)[..., None]).sum((0, 1, 2))


# --------------------------------------------------------------------------------------
# Ball strings, roughness, bad input


def test_parse_ball_accepts_rough_material_strings():
    cr = CONDUCTOR_PRESETS["chrome"]
    for spec in ("chrome:0.2", "conductor:chrome,0.2", "Cr:0.2", " CHROME:0.2 "):
        b = parse_ball(spec)
        assert (b.kind, b.name, b.roughness) == ("conductor", "chrome", 0.2), spec
        np.testing.assert_array_equal(np.asarray(b.eta), np.asarray(cr["eta"], np.float32))
        assert b.alpha == pytest.approx(0.04)
    b = parse_ball("chrome:0.3*0.9")
    assert b.roughness == 0.3 and np.allclose(np.asarray(b.tint), 0.9)
    b = parse_ball("ggx:0.25")
    assert (b.kind, b.roughness) == ("mirror", 0.25)
    np.testing.assert_array_equal(np.asarray(b.reflectance(jnp.array([0.3, 1.0]))), np.ones((2, 3), np.float32))
    b = parse_ball("conductor:1.5,2.0,2.5,3.0,3.5,4.0,0.1")
    assert (b.kind, b.name, b.roughness) == ("conductor", "conductor", 0.1)
    np.testing.assert_allclose(np.asarray(b.k), [3.0, 3.5, 4.0])
    # today's forms: unchanged, smooth
    for spec, kind in (("chrome", "conductor"), ("mirror", "mirror"), ("chrome*0.9", "conductor"), ("gold", "conductor"),
                       ("conductor:silver", "conductor")):
        b = parse_ball(spec)
        assert b.kind == kind and b.roughness == 0.0, spec
    assert parse_ball("chrome:0").roughness == 0.0
    # a render Material converts; a Ball passes through
    from envmap_jax.render.materials import parse_material

    assert parse_ball(parse_material("gold:0.4")).roughness == pytest.approx(0.4)
    b = parse_ball("chrome:0.2")
    assert parse_ball(b) is b
    assert b.with_roughness(0.5).roughness == 0.5 and b.with_roughness(0.5).name == "chrome"


@pytest.mark.parametrize("spec", ["chrome:1.5", "chrome:-0.1", "chrome:nan", "conductor:chrome,inf", "chrome:0.1,0.2",
                                  "diffuse:0.5", "plastic:0.5,0.2", "dielectric:1.5,0.1", "schlick:0.9,0.2", "wood",
                                  "chrome*-1", "chrome:abc"])
def test_parse_ball_rejects_bad_specs(spec):
    with pytest.raises(MaterialError):
        parse_ball(spec)


def test_ball_roughness_is_checked():
    z = jnp.zeros(3)
    for bad in (-0.01, 1.01, float("nan"), float("inf")):
        with pytest.raises(MaterialError):
            Ball(z, z, jnp.ones(3), "mirror", "mirror", bad)
        with pytest.raises(MaterialError):
            parse_ball("chrome").with_roughness(bad)
    assert Ball(z, z, jnp.ones(3), "mirror", "mirror", 1.0).alpha == 1.0
    view = _view(48)  # the operator test's view and sampling: its compiled geometry is reused
    with pytest.raises(MaterialError):
        roughness.fit_roughness(np.ones((48, 48, 3)), view, bounds=(0.5, 0.2))
    with pytest.raises(MaterialError):
        roughness.fit_roughness(np.ones((48, 48, 3)), view, bounds=(0.0, 0.5))
    with pytest.raises(ValueError):
        ball_samples(view, "chrome:0.3", lobe_samples=0)


def test_mitsuba_probe_photo_roughness_keyword():
    """``roughness=0`` renders today's smooth conductor bit for bit; a rough ball differs;
    out-of-range roughness is refused."""
    _mitsuba()
    truth = np.ones((8, 16, 3)) * np.linspace(0.2, 1.0, 16)[None, :, None]
    a, ca = E.mitsuba_probe_photo(truth, "chrome", 16, FOV, FILL, 4)
    b, cb = E.mitsuba_probe_photo(truth, "chrome", 16, FOV, FILL, 4, roughness=0.0)
    np.testing.assert_array_equal(a, b)
    assert ca == cb
    c, _ = E.mitsuba_probe_photo(truth, "chrome", 16, FOV, FILL, 4, roughness=0.5)
    assert not np.allclose(a, c)
    with pytest.raises(ValueError):
        E.mitsuba_probe_photo(truth, "chrome", 16, FOV, FILL, 4, roughness=1.5)


def test_nonnegative_qp_matches_bounded_least_squares():
    """The warm-started Lawson-Hanson solve against scipy's BVLS on a random problem with
    many active bounds, from a cold and from a wrong warm start."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(0)
    a = np.abs(rng.normal(size=(90, 60))) ** 3
    y = a @ np.maximum(rng.normal(size=60), 0.0) + 0.5 * rng.normal(size=90)
    normal, rhs = a.T @ a + 1e-2 * np.eye(60), a.T @ y
    chol = np.linalg.cholesky(normal)
    ref = lsq_linear(chol.T, np.linalg.solve(chol, rhs), bounds=(0.0, np.inf), method="bvls", tol=1e-12).x
    assert (ref == 0).sum() > 10
    for start in (None, rng.uniform(size=60) > 0.5):
        x, free, _ = roughness.nonnegative_qp(normal, rhs, start)
        assert np.all(x >= 0) and np.array_equal(free, x > 0)
        np.testing.assert_allclose(x, ref, atol=1e-8 * np.abs(ref).max())


def test_coarse_map_misfit_is_fit_maps_objective():
    """The exact solve of coarse_map_misfit minimises the objective fit_map minimises (l2
    loss, the same fixed prior weight, no positivity): its objective is no higher than
    fit_map's (CG-converged) and the data misfits agree."""
    from envmap_jax.inverse import ProbeData, edge_differences, fit_map, make_problem
    from envmap_jax.maps.procedural import procedural_sky

    view = _view(48)  # the quadrature tests' view and sampling (spp 1): compiled once
    smp = ball_samples(view, "chrome:0.4", spp=1, lobe_samples=16)
    val = apply_operator(probe_operator(smp, 8), procedural_sky(8).faces)
    data = ProbeData(smp, val, 0.02 * val + 1e-3, jnp.zeros(val.shape, bool))
    prob = make_problem(data, 4)
    lam = 0.1

    def objective(x):
        x = jnp.asarray(x, jnp.float32)
        r = (apply_operator(prob.op, x) - prob.value) / prob.sigma
        return float(jnp.sum(r * r) + lam * jnp.sum(jnp.square(edge_differences(x) / prob.map_scale)))

    ours = roughness.coarse_map_misfit(prob, lam, positive=False)
    theirs = fit_map(prob, prior_weight=lam, loss="l2", positivity=False, cg_steps=300, cg_rtol=1e-6, max_steps=20)
    assert objective(ours.map) <= objective(theirs.cube.faces) * (1 + 1e-4)
    assert ours.misfit == pytest.approx(theirs.chi2 / theirs.num_data, rel=2e-2)
    pos = roughness.coarse_map_misfit(prob, lam, positive=True)
    assert np.all(pos.map >= 0) and objective(pos.map) >= objective(ours.map) * (1 - 1e-6)


# --------------------------------------------------------------------------------------
# Roughness from the photo


def _model_photo(truth: np.ndarray, view: ProbeView, rough: float) -> np.ndarray:
    """A photo by our own forward model (128 lobe samples x 2 x 2 sub-pixels, true lat-long
    map looked up directly): the same-model case."""
    from envmap_jax.maps.latlong import LatLong
    from envmap_jax.maps.lookup import lookup

    smp = ball_samples(view, f"chrome:{rough}", spp=2, margin=0.0, lobe_samples=128)
    img = np.zeros((view.height * view.width, 3))
    img[np.asarray(smp.pixel)] = np.asarray(jnp.mean(smp.reflectance * lookup(LatLong(jnp.asarray(truth, jnp.float32)),
                                                                               smp.dirs), axis=1))
    return img.reshape(view.height, view.width, 3)


@pytest.mark.parametrize("source,rough", [("model", 0.4), ("mitsuba", 0.3)])
def test_fit_roughness_recovers_the_roughness(shared_data, source, rough):
    """64^2 photos of potsdamer_platz: the estimate within 15 % of the truth (measured
    0.446 for 0.4 same-model, 0.295 for 0.3 Mitsuba). The 15 %: the estimate is the
    roughest ball the 2 % noise cannot rule out, and the misfit crosses the noise level
    about 10 % above r_true here. The profile's minimum lies far below the truth (the
    degeneracy: minimising the misfit would fail)."""
    truth = _truth(shared_data, "potsdamer_platz", 64)
    view = _view(64)
    if source == "mitsuba":
        _mitsuba()
        img, _ = E.mitsuba_probe_photo(truth, "chrome", 64, FOV, FILL, 512, roughness=rough)
    else:
        img = _model_photo(truth, view, rough)
    res = roughness.fit_roughness(img, view, "chrome", grid=6, refine=3)
    print(source, rough, "->", res.roughness, f"{res.evaluations} evaluations, {res.time_s:.1f} s",
          np.round(res.curve, 3).tolist())
    assert abs(res.roughness / rough - 1.0) < 0.15
    assert res.curve[np.argmin(res.curve[:, 1]), 0] < 0.6 * rough
