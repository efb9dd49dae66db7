"""Several photos of one ball in one solve (issue 5): rotation and exposure estimation,
the joint map, the photographer's blind spot, and bad input.

No inverse crime: the photos are rendered from the ANALYTIC procedural scene
(``sky_radiance`` evaluated in float64 at 4 x 4 sub-pixel mirror directions, chrome
Fresnel, as ``envmap_jax.demo.demo_fit`` renders its photo), or by Mitsuba 3 from a real Poly Haven
map; the fits use the cube-texel model. Bounds are the measured values with margin (the
measured numbers are in the comments).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import CameraError, PhotoError
from envmap_jax import testing as E
from envmap_jax.inverse import alignment as AL
from envmap_jax.inverse import multiview as MV
from envmap_jax.inverse import rotations as ROT
from envmap_jax.inverse import solvers
from envmap_jax.inverse import ProbeView, SphereCircle, parse_ball, render_samples, sample_geometry
from envmap_jax.inverse.photo import Photo, photo_from_array
from envmap_jax.maps.cubemap import texel_directions
from envmap_jax.maps.procedural import DiscLight, ProceduralSky, default_sky, procedural_sky, sky_radiance
from envmap_jax.maps.sphere import rotation_matrix

SIZE, FOV, FILL = 128, 20.0, 0.85  # photo size, vertical fov, ball outline / half height
FACE = 16
# The second camera: 90 degrees of yaw and a few of pitch and roll (camera-to-map rotation).
R_TRUE = np.asarray(rotation_matrix(90.0, 6.0, -4.0), np.float64)
EXPOSURE_1 = 0.6  # the second photo's exposure relative to the first
# The direction camera 0 faces in the procedural scene: there both cameras see the three
# lamps, the scene's only features in azimuth (the sky and ground depend on elevation
# alone); facing the scene's +Z instead, every lamp falls in one view's rim or blind spot.
HEADING_DEG = 135.0
BLOB = 0.2  # the photographer: a dark disc of 0.2 ball radii (23 degrees) at each ball centre
PHOTOGRAPHER_RADIANCE = 0.03
NOISE = 0.005  # HDR noise, relative to exposure 1


def _view() -> ProbeView:
    circle = E.probe_circle(SIZE, SIZE, FOV, E.probe_camera_distance(FOV, FILL))
    return ProbeView(SIZE, SIZE, SphereCircle(*circle), FOV)


def _scene_sky() -> ProceduralSky:
    """``default_sky`` in camera 0's frame (a turn about the vertical keeps the background)."""
    sky = default_sky()
    w = np.asarray(rotation_matrix(HEADING_DEG, 0.0, 0.0), np.float64)
    lights = tuple(DiscLight(w.T @ np.asarray(l.direction), l.angular_radius_deg, l.radiance) for l in sky.lights)
    return ProceduralSky(sky.zenith, sky.horizon, sky.ground, lights)


def _render(sky, view, rotation, exposure, seed, blob=BLOB) -> Photo:
    """An HDR photo of the chrome ball: float64 analytic radiance at 4 x 4 sub-pixel mirror
    directions (``R d``), a dark photographer disc at the ball's centre, Gaussian noise."""
    k = 4
    offs = (np.arange(k) + 0.5) / k
    ox, oy = np.meshgrid(offs, offs)
    jj, ii = np.meshgrid(np.arange(view.width), np.arange(view.height))
    xs, ys = jj[..., None] + ox.ravel(), ii[..., None] + oy.ravel()
    geo_view = ProbeView(view.width, view.height, view.circle, view.fov_deg, None, rotation)
    geo = sample_geometry(geo_view, xs, ys)
    ball = parse_ball("chrome")
    rad = sky_radiance(sky, np.asarray(geo.dirs, np.float64)) * np.asarray(ball.reflectance(geo.cos), np.float64)
    c = view.circle
    rad = np.where((np.hypot(xs - c.cx, ys - c.cy) < blob * c.r)[..., None], PHOTOGRAPHER_RADIANCE, rad)
    rad = np.where(np.asarray(geo.hit)[..., None], rad, 0.05)
    sigma = NOISE * exposure
    img = rad.mean(axis=2) * exposure + sigma * np.random.default_rng(seed).standard_normal((view.height, view.width, 3))
    return photo_from_array(img.astype(np.float32), hdr=True, noise=sigma, source=f"synthetic view {seed}")


@pytest.fixture(scope="module")
def scene():
    sky = _scene_sky()
    view = _view()
    photos = [_render(sky, view, None, 1.0, 0), _render(sky, view, R_TRUE, EXPOSURE_1, 1)]
    truth = np.asarray(procedural_sky(FACE, sky=sky).faces, np.float64)
    return {"sky": sky, "views": [view, view], "photos": photos, "truth": truth}


@pytest.fixture(scope="module")
def estimated(scene):
    return MV.fit_views(scene["views"], scene["photos"], "chrome", size=FACE, coarse_size=8, prior_weight=1e-2)


def _cone(size, axis, deg):
    d = np.asarray(texel_directions(size), np.float64)
    return d @ (np.asarray(axis, np.float64) / np.linalg.norm(axis)) > math.cos(math.radians(deg))


def _median_rel(est, truth, mask):
    """Median of |est - truth| / truth over ``mask``; where both are exactly 0 (a texel
    the positivity floor sends to 0 in float32 in both maps) the difference is 0."""
    e, t = np.asarray(est, np.float64)[mask], np.asarray(truth, np.float64)[mask]
    d = np.abs(e - t)
    return float(np.median(np.where(d == 0, 0.0, d / np.where(t > 0, t, np.nan))))


# --------------------------------------------------------------------------------------
# Rotations


def test_axis_angle_round_trip_and_smooth_at_identity():
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-6, 0.3, 2.0, math.pi - 1e-3, math.pi):
        axis = rng.normal(size=3)
        w = angle * axis / np.linalg.norm(axis)
        r = np.asarray(ROT.rotation_from_axis_angle(jnp.asarray(w, jnp.float32)), np.float64)
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-5) and np.linalg.det(r) > 0
        assert abs(ROT.rotation_angle_deg(r) - math.degrees(angle)) < 1e-2
        w2 = ROT.axis_angle_from_rotation(r)
        r2 = np.asarray(ROT.rotation_from_axis_angle(jnp.asarray(w2, jnp.float32)), np.float64)
        assert ROT.rotation_angle_deg(r, r2) < 0.02
    # At w = 0 the derivative is exact (no NaN): d exp([w]_x) / dw_k = [e_k]_x.
    jac = jax.jacfwd(ROT.rotation_from_axis_angle)(jnp.zeros(3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        skew = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
        assert np.allclose(np.asarray(jac[..., k]), skew, atol=1e-6)


def test_so3_grid_covers_the_rotations():
    grid = ROT.so3_grid(4096)
    assert np.allclose(np.einsum("nji,njk->nik", grid, grid), np.eye(3), atol=1e-9)
    rng = np.random.default_rng(1)
    q = rng.normal(size=(300, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    probes = ROT.quaternion_matrices(q)
    cos = (np.einsum("pij,nij->pn", probes, grid) - 1.0) / 2.0  # trace(P^T G) = 1 + 2 cos(angle)
    nearest = np.degrees(np.arccos(np.clip(cos.max(axis=1), -1, 1)))
    # (6 pi / n)^(1/3) = 9.5 degrees typical; measured: median 7.4, max 11.8 degrees.
    assert np.median(nearest) < 9.5 and nearest.max() < 14.0


def test_check_rotation_rejects_what_is_not_one():
    assert np.allclose(ROT.check_rotation(R_TRUE), R_TRUE, atol=1e-9)
    with pytest.raises(CameraError, match="reflection"):
        ROT.check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(CameraError, match="orthogonal"):
        ROT.check_rotation(1.1 * np.eye(3))
    with pytest.raises(CameraError, match="shape"):
        ROT.check_rotation(np.eye(4))
    with pytest.raises(CameraError, match="NaN"):
        ROT.check_rotation(np.full((3, 3), np.nan))


# --------------------------------------------------------------------------------------
# Two synthetic views


def test_estimated_rotation_and_exposure(estimated):
    err = ROT.rotation_angle_deg(estimated.rotations[1], R_TRUE)
    exp_err = abs(estimated.exposures[1] / EXPOSURE_1 - 1.0)
    rep = estimated.report
    print("rotation error (deg)", err, "exposure", estimated.exposures[1], "time", rep["time_s"])
    assert err < 0.5  # measured 0.20 degrees
    assert exp_err < 0.005  # measured 0.06 %
    assert estimated.exposures[0] == 1.0 and np.allclose(estimated.rotations[0], np.eye(3))
    pv = rep["per_view"][1]
    assert pv["rotation_source"] == "estimated" and pv["exposure_source"] == "estimated"
    assert abs(pv["rotation_angle_deg"] - ROT.rotation_angle_deg(R_TRUE)) < 0.5
    assert pv["search"]["grid_candidates"] == 4096 and pv["stages"][-1]["overlap"] > 0.5
    assert pv["stages"][-1]["last_change_deg"] < 0.05


def test_joint_map_sees_more_and_replaces_the_photographer(scene, estimated):
    """Observed fraction (posterior std < 0.1 of the median texel) single vs joint; in the
    photographer's cone of each view (20 degrees around its camera direction) the joint
    map follows the other view's clean observation once the blind spots are masked.
    Unmasked, a robust loss does NOT do it here: the photographer's dark pixels carry a
    smaller noise (the model error scales with the local maximum), so they outweigh the
    other view's bright ones in the (Huber: L1-like) data term."""
    views, photos, truth = scene["views"], scene["photos"], scene["truth"]
    # Each view alone, in the map frame and units (view 1 with its estimated rotation and exposure).
    singles = [MV.fit_views([v], [p], "chrome", size=FACE, prior_weight=1e-2, estimate="none", rotations=[r],
                            exposures=[e]) for v, p, r, e in zip(views, photos, estimated.rotations, estimated.exposures)]
    frac_single = [s.report["joint"]["observed_fraction"] for s in singles]
    frac_joint = estimated.report["joint"]["observed_fraction"]
    print("observed fraction: single", frac_single, "joint", frac_joint)
    assert frac_joint > max(frac_single) + 0.08  # measured 0.742, 0.727 -> 0.885
    # Behind the ball for view 0 (its -Z cap, where its rim compresses the directions):
    # the joint posterior std there is a fraction of view 0's alone.
    behind = _cone(FACE, (0.0, 0.0, -1.0), 25.0)
    std0 = np.asarray(singles[0].uncertainty.faces).mean(-1)
    std_j = np.asarray(estimated.uncertainty.faces).mean(-1)
    ratio = float(np.median(std_j[behind]) / np.median(std0[behind]))
    print("posterior std behind view 0, joint / alone:", ratio)
    assert ratio < 0.3  # measured 0.13

    # The photographer: each view's own blind spot, which the other sees cleanly.
    kw = dict(size=FACE, prior_weight=1e-2, estimate="none", rotations=estimated.rotations,
              exposures=estimated.exposures, uncertainty=False, mask_blind_spots=False)
    unmasked = {loss: MV.fit_views(views, photos, "chrome", loss=loss, **kw) for loss in ("huber", "l2")}
    assert estimated.report["blind_spots_masked"] == [True, True]
    for name, axis in (("view 0", (0.0, 0.0, 1.0)), ("view 1", R_TRUE[:, 2])):
        cone = np.broadcast_to(_cone(FACE, axis, 20.0)[..., None], truth.shape)
        err = {"masked (default)": _median_rel(estimated.map.faces, truth, cone),
               "huber, unmasked": _median_rel(unmasked["huber"].map.faces, truth, cone),
               "l2, unmasked": _median_rel(unmasked["l2"].map.faces, truth, cone),
               "the other view alone": _median_rel(singles[1 if name == "view 0" else 0].map.faces, truth, cone),
               "this view alone": _median_rel(singles[0 if name == "view 0" else 1].map.faces, truth, cone)}
        print(f"{name} photographer region, median relative error:", err)
        # Measured (view 0's cone / view 1's): this view alone 0.93 / 0.90 (the photographer
        # itself), the other view alone 0.07 / 0.06, masked joint 0.068 / 0.056, unmasked
        # joint: huber 0.78 / 0.67 (the dark pixels win), l2 0.52 / 0.49 (averaged).
        assert err["this view alone"] > 0.8
        assert err["the other view alone"] < 0.12
        assert err["masked (default)"] < 0.12
        assert err["masked (default)"] < 0.2 * err["huber, unmasked"]
        assert err["masked (default)"] < 0.25 * err["l2, unmasked"]


def test_known_rotation_reproduces_the_estimated_map(scene, estimated):
    known = MV.fit_views(scene["views"], scene["photos"], "chrome", size=FACE, prior_weight=1e-2,
                         rotations=[None, R_TRUE], uncertainty=False)
    assert known.report["per_view"][1]["rotation_source"] == "given"
    assert np.allclose(known.rotations[1], R_TRUE, atol=1e-9)
    assert abs(known.exposures[1] / EXPOSURE_1 - 1.0) < 0.01  # measured MEXP
    obs = E.observed_texels(np.asarray(estimated.uncertainty.faces), np.asarray(estimated.map.faces))
    mask = np.broadcast_to(obs[..., None], scene["truth"].shape)
    diff = _median_rel(estimated.map.faces, known.map.faces, mask)
    print("estimated vs known-rotation map: median relative difference", diff, "exposure", known.exposures[1])
    assert diff < 0.01  # measured 0.06 %


def test_refine_recovers_a_same_model_rotation_and_its_jacobian_is_exact():
    """Data made by the model itself (a face-16 cube, exposure 0.7): LM from 7.8 degrees
    off lands on the rotation; and the LM step's columns (unbatched jvps under jit) match
    autodiff outside jit and central differences (the batched ones XLA's CPU backend gets
    wrong). The scene's view and face: the compiled solver is shared with the tests above."""
    cube = procedural_sky(FACE)
    # ~8000 pixels: XLA's batched-tangent miscompilation shows from a few thousand rows.
    view = _view()
    smp = MV.camera_samples(view, parse_ball("chrome"))
    rotated = smp.__class__(smp.pixel, smp.photo, jnp.einsum("ij,pkj->pki", jnp.asarray(R_TRUE, jnp.float32), smp.dirs),
                            smp.reflectance)
    y = 0.7 * np.asarray(render_samples(cube, rotated), np.float64)
    image = np.zeros((SIZE, SIZE, 3))
    image.reshape(-1, 3)[np.asarray(smp.pixel)] = y
    photo = photo_from_array(image.astype(np.float32), hdr=True, noise=1e-4)
    rows = AL.view_rows(smp, photo)
    ref = AL.ReferenceMap(cube, np.ones((6, FACE, FACE, 3), bool), np.zeros((6, FACE, FACE, 3), bool))
    start = R_TRUE @ np.asarray(rotation_matrix(6.0, 4.0, -3.0), np.float64)
    est = AL.refine_rotation(rows, ref, start)
    assert ROT.rotation_angle_deg(est.rotation, R_TRUE) < 0.02  # measured 0.00
    assert abs(est.exposure / 0.7 - 1.0) < 1e-3
    # The Jacobian used by the LM steps against float64 central differences.
    r = AL._reference(ref)
    overlap = AL._model_and_overlap(jnp.asarray(start, jnp.float32), rows, r)[1]
    args = AL._RefineArgs(rows, r, jnp.asarray(start, jnp.float32), overlap.any.astype(jnp.float32), overlap.lower)
    cfg = AL._MisfitConfig()
    p0 = jnp.asarray([0.0, 0.0, 0.0, math.log(0.7)], jnp.float32)
    fn = lambda p: AL._refine_residuals(p, args, cfg)  # noqa: E731
    import lineax as lx

    def columns(p):
        op = lx.FunctionLinearOperator(jax.linearize(fn, p)[1], jax.eval_shape(lambda: p))
        return solvers.SmallDenseLeastSquares().init(op, {})[0]

    cols = np.asarray(jax.jit(columns)(p0), np.float64)
    eager = np.stack([np.asarray(jax.jvp(fn, (p0,), (jnp.eye(4)[k],))[1], np.float64).ravel() for k in range(4)])
    scale = np.max(np.abs(eager))
    assert np.max(np.abs(cols - eager)) < 1e-4 * scale  # measured ~1e-7 (batched under jit: ~1)
    # And autodiff against central differences (the lookup is piecewise bilinear: a few
    # entries straddle a texel edge, so the 99th percentile is compared).
    h = 1e-4
    fd = np.stack([(np.asarray(fn(p0.at[k].add(h)), np.float64) - np.asarray(fn(p0.at[k].add(-h)), np.float64)).ravel() / (2 * h)
                   for k in range(4)])
    assert np.percentile(np.abs(cols - fd), 99) < 0.02 * scale


# --------------------------------------------------------------------------------------
# Bad input


def test_bad_input(scene):
    views, photos = scene["views"], scene["photos"]
    with pytest.raises(PhotoError, match="2 views but 1 photos"):
        MV.fit_views(views, photos[:1])
    with pytest.raises(CameraError, match="reflection"):
        MV.fit_views(views, photos, rotations=[None, np.diag([1.0, -1.0, 1.0])])
    with pytest.raises(CameraError, match="orthogonal"):
        MV.fit_views(views, photos, rotations=[None, R_TRUE * 1.05])
    with pytest.raises(PhotoError, match="rotations for 2 views"):
        MV.fit_views(views, photos, rotations=[None])
    with pytest.raises(CameraError, match="needs every view's rotation"):
        MV.fit_views(views, photos, estimate="none")
    small = ProbeView(64, 64, SphereCircle(32.0, 32.0, 27.0), FOV)
    with pytest.raises(PhotoError, match="describes a 64x64"):
        MV.fit_views([views[0], small], photos)
    with pytest.raises(PhotoError, match="exposure of view 1"):
        MV.fit_views(views, photos, exposures=[None, -1.0])


def test_views_without_overlap_raise(scene):
    """View 0 keeps only a sliver of unclipped pixels at its right edge (4 % of the
    sphere): no rotation puts 10 % of view 1's pixels on directions it determines."""
    views, photos = scene["views"], scene["photos"]
    p0 = photos[0]
    c = views[0].circle
    xx = np.arange(SIZE)[None, :, None] + 0.5
    keep = np.broadcast_to(xx - c.cx > 0.8 * c.r, p0.linear.shape)
    clipped = Photo(p0.linear, p0.sigma, jnp.asarray(~keep), p0.exposure_time, p0.hdr, "mostly clipped")
    with pytest.raises(AL.ViewOverlapError, match="shares too few directions"):
        MV.fit_views(views, [clipped, photos[1]], size=FACE, prior_weight=1e-2)
    with pytest.raises(AL.ViewOverlapError, match="needed to estimate its exposure"):
        MV.fit_views(views, [clipped, photos[1]], size=FACE, prior_weight=1e-2, rotations=[None, R_TRUE])


# --------------------------------------------------------------------------------------
# Mitsuba 3: two photos of a real map, the second with the map turned by Mitsuba


def test_mitsuba_two_views_of_a_real_map(shared_data):
    try:
        variant = E.mitsuba_variant()
    except ImportError as exc:
        pytest.skip(f"Mitsuba 3 is not available ({exc})")
    path = shared_data("envmaps", "polyhaven_1k", "potsdamer_platz_1k.hdr")
    import mitsuba as mi

    from envmap_jax.io import read_envmap
    from envmap_jax.maps.convert import to_latlong

    truth = np.asarray(to_latlong(read_envmap(path), 64).image, np.float32)
    dist = E.probe_camera_distance(FOV, FILL)
    mi.set_variant(variant)

    def render(to_world):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "path", "max_depth": 2},
            "sensor": {"type": "perspective", "fov": FOV, "fov_axis": "y",
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, dist], target=[0.0, 0.0, 0.0],
                                                                  up=[0.0, 1.0, 0.0]),
                       "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "rfilter": {"type": "box"},
                                "pixel_format": "rgb"},
                       "sampler": {"type": "independent", "sample_count": 32}},
            "ball": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0,
                     "bsdf": {"type": "conductor", "material": "Cr"}},
            "env": {"type": "envmap", "bitmap": mi.Bitmap(E.mitsuba_envmap_image(truth)), "to_world": to_world},
        })
        img = np.array(mi.render(scene, spp=32, seed=0), np.float32)
        return photo_from_array(img, hdr=True, source="mitsuba")

    # The map turned by Q in the world: the second photo sees L(Q^T d), so its
    # camera-to-map rotation is Q^T. Q is read back from Mitsuba's own transform.
    turn = (mi.ScalarTransform4f().rotate([0, 1, 0], 90.0) @ mi.ScalarTransform4f().rotate([1, 0, 0], 7.0)
            @ mi.ScalarTransform4f().rotate([0, 0, 1], -5.0))
    q = np.array(turn.matrix, np.float64)[:3, :3]
    photos = [render(mi.ScalarTransform4f()), render(turn)]
    view = _view()
    fit = MV.fit_views([view, view], photos, "chrome", size=FACE, prior_weight=1e-2, uncertainty=False)
    err = ROT.rotation_angle_deg(fit.rotations[1], q.T)
    print("Mitsuba potsdamer_platz: rotation error (deg)", err, "exposure", fit.exposures[1], fit.report["time_s"])
    assert err < 0.5  # measured 0.05 degrees
    assert abs(fit.exposures[1] - 1.0) < 0.01  # same exposure: measured 0.07 %
