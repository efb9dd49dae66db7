"""Ball detection on synthetic photos: sub-pixel accuracy and the three ways to fail."""

import numpy as np
import pytest

from envmap_jax.errors import SphereNotFoundError
from envmap_jax.inverse.detect import Ellipse, detect_sphere, fit_ellipse
from envmap_jax.inverse.model import ProbeView, sphere_centre, sphere_outline
from envmap_jax.inverse.pipeline import fit_probe
from envmap_jax.inverse.photo import photo_from_array


def _disc(h, w, discs, bg=0.1, seed=0, ss=4):
    """Anti-aliased textured discs (cx, cy, r) on a background, supersampled area coverage."""
    rng = np.random.default_rng(seed)
    o = (np.arange(ss) + 0.5) / ss
    yy = (np.arange(h)[:, None] + o[None, :]).ravel()
    xx = (np.arange(w)[:, None] + o[None, :]).ravel()
    img = np.full((h * ss, w * ss), bg)
    for cx, cy, r in discs:
        inside = (xx[None, :] - cx) ** 2 + (yy[:, None] - cy) ** 2 <= r * r
        shade = 0.6 + 0.3 * np.sin(xx[None, :] / 7.0) * np.cos(yy[:, None] / 5.0)
        img = np.where(inside, shade, img)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))
    img = img + 0.01 * rng.standard_normal(img.shape)
    return np.repeat(img[..., None], 3, axis=2)


def test_detects_circle_subpixel():
    det = detect_sphere(_disc(240, 320, [(171.3, 118.6, 73.4)]), linear=False)
    c = det.circle
    assert abs(c.cx - 171.3) < 0.3 and abs(c.cy - 118.6) < 0.3 and abs(c.r - 73.4) < 0.3, det.to_dict()
    assert det.confidence > 0.3


def test_no_sphere():
    rng = np.random.default_rng(5)
    img = np.repeat(rng.uniform(0.2, 0.3, (120, 160))[..., None], 3, axis=2)
    with pytest.raises(SphereNotFoundError, match="no sphere"):
        detect_sphere(img, linear=False)


def test_several_candidates():
    img = _disc(200, 400, [(100, 100, 60), (300, 100, 60)])
    with pytest.raises(SphereNotFoundError, match="several"):
        detect_sphere(img, linear=False)


def test_cut_by_frame():
    img = _disc(200, 200, [(60, 100, 80)])
    with pytest.raises(SphereNotFoundError, match="cut by the frame"):
        detect_sphere(img, linear=False)


# --------------------------------------------------------------------------------------
# Balls as people photograph them (issue 11)


from tests.conftest import data_path  # noqa: E402
from tests.helpers import sphere_outline_px  # noqa: E402

# FrostKiwi crops (top, bottom, left, right, image size) from SOURCES.md: the reference circles.
CROPS = {"tokyo": (32, 39, 63, 17, 2960), "lamp": (151, 110, 145, 119, 4096),
         "room": (71, 62, 62, 74, 4096), "tisch": (84, 150, 116, 118, 4000)}


def _reference(name):
    t, b, l, r, n = CROPS[name]
    return (l + n - r) / 2, (t + n - b) / 2, ((n - r - l) + (n - b - t)) / 4


def _outline_error(det, circle) -> float:
    """Largest radial distance (px) between the detected ellipse and a reference circle."""
    cx, cy, r = circle
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    ref = np.stack([cx + r * np.cos(phi), cy + r * np.sin(phi)], -1)
    return float(np.abs(det.ellipse.radial_distance(ref)).max())


def _wrong_circles(cx, cy, r):
    """Circles a detector could mistake for the ball: inner rings (reflections), a larger
    ring, a shifted one."""
    return [(cx, cy, 0.5 * r), (cx, cy, 0.8 * r), (cx, cy, 0.93 * r), (cx, cy, 1.1 * r),
            (cx + 0.06 * r, cy, r), (cx, cy - 0.06 * r, r)]


@pytest.mark.data
@pytest.mark.slow
def test_frostkiwi_outline_within_one_percent_and_confidence_ranks_it_first():
    """All four FrostKiwi photos (balls filling the frame, 3000-4096 px): the outline lies
    within 1 % of the radius of the reference circle everywhere, and no wrong circle scores
    above the reference one."""
    from envmap_jax.inverse.detect import score_circle
    from envmap_jax.io import read_image

    for name in CROPS:
        img, _ = read_image(data_path("probes", "frostkiwi_mirrorball", f"{name}.jpg"), linearize="none")
        ref = _reference(name)
        det = detect_sphere(img, linear=False)
        # measured (max over the outline / r): tokyo 0.86 %, lamp 0.77 %, room 0.48 %, tisch 0.24 %
        assert _outline_error(det, ref) < 0.01 * ref[2], (name, det.to_dict())
        right = score_circle(img, ref, linear=False)
        wrong = [score_circle(img, c, linear=False) for c in _wrong_circles(*ref)]
        assert right > max(wrong), (name, right, wrong)  # measured right 0.38-0.65, wrong <= 0.06
        assert det.confidence >= 0.4  # measured 0.49 (tokyo) to 0.98 (room)


@pytest.mark.data
def test_everett_tiny_crops_find_the_ball_filling_the_frame():
    """The 32x32 chrome-ball crops: the ball fills the frame (r ~ 16); it is found on all
    25, and the inner rings (r 8, r 13: what the Hough transform alone picked) score below it."""
    from envmap_jax.inverse.detect import score_circle
    from envmap_jax.io import read_image

    radii = []
    for i in range(25):
        img, _ = read_image(data_path("probes", "multi_illumination_everett_kitchen2", "probes", f"dir_{i}_chrome32.jpg"),
                            linearize="none")
        det = detect_sphere(img, linear=False)
        c = det.circle
        radii.append(c.r)
        assert abs(c.cx - 16.4) < 1.0 and abs(c.cy - 16.35) < 1.0, (i, det.to_dict())  # measured within 0.3 px
        right = score_circle(img, tuple(c), linear=False)
        for wrong in ((c.cx, c.cy, 8.0), (c.cx, c.cy, 13.0), (c.cx + 3, c.cy, 13.0)):
            assert score_circle(img, wrong, linear=False) < right, (i, wrong)
    assert 15.3 < min(radii) and max(radii) < 16.5, radii  # measured 15.66-16.06


def _mitsuba_off_axis(size=192, fov=60.0, centre=(1.777, 1.026, -5.638), spp=16):
    """A chrome (Cr) ball of radius 1 off the optical axis (20 deg), pinhole camera at the
    origin looking down -Z, rendered by Mitsuba 3, under a structured lat-long sky; and the
    true outline: the tangent cone of the ball projected by the same pinhole."""
    import os

    if os.path.exists("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"):
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")
    mi = pytest.importorskip("mitsuba")
    for variant in ("llvm_ad_rgb", "scalar_rgb"):
        try:
            mi.set_variant(variant)
            break
        except Exception:  # noqa: BLE001
            continue
    hh, ww = 64, 128
    v, u = np.mgrid[0:hh, 0:ww]
    env = np.stack([0.3 + 0.25 * np.sin(u / ww * 6 * np.pi) * np.cos(v / hh * 3 * np.pi), 0.4 + 0.3 * (v / hh),
                    0.5 + 0.2 * np.cos(u / ww * 2 * np.pi)], -1)
    env[(u // 16 + v // 16) % 2 == 0] *= 2.5
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": fov, "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"},
                   "sampler": {"type": "multijitter", "sample_count": spp}},
        "ball": {"type": "sphere", "center": list(centre), "radius": 1.0, "bsdf": {"type": "conductor", "material": "Cr"}},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(env.astype(np.float32))},
    })
    img = np.asarray(mi.render(scene), np.float64)
    return img, sphere_outline_px(centre, fov, size, size, 720)


def test_mitsuba_perspective_ball_off_axis_outline_is_an_ellipse():
    img, truth = _mitsuba_off_axis()
    det = detect_sphere(img, linear=True)
    d = det.ellipse.radial_distance(truth)
    # measured: max 1.01 px, mean 0.40 px inside (a chrome rim fades into what lies behind it);
    # the best circle cannot do better than 1.0 px (the outline's axes differ by 2 px)
    assert np.abs(d).max() < 1.15, np.abs(d).max()
    assert abs(d.mean()) < 0.6
    from skimage.measure import CircleModel

    circ = CircleModel.from_estimate(truth)  # the best circle through the true outline
    (ccx, ccy), cr = circ.center, circ.radius
    res = np.hypot(truth[:, 0] - ccx, truth[:, 1] - ccy) - cr
    assert np.abs(res).max() > 0.9  # the truth is no circle: the test can tell
    # the ellipse's axes follow the truth's (a along the direction away from the image centre)
    assert det.ellipse.a - det.ellipse.b > 0.8  # truth: 31.95 - 29.97 = 1.98 px


def test_mitsuba_off_axis_outline_under_the_camera_is_within_a_pixel():
    """With the camera known (the pinhole's fov, the principal point at the image centre),
    the perspective model places the ball by the tangent cone through the detected rim
    (``sphere_centre``): the outline it implies, projected by the same pinhole, lies within
    a pixel of the true one everywhere (the free ellipse, fitted without the camera:
    1.01 px). ``fit_probe`` reports that outline as ``outline_under_camera``."""
    img, truth = _mitsuba_off_axis()
    det = detect_sphere(img, linear=True)
    view = ProbeView(192, 192, det.circle, 60.0, det.rim)
    cone = fit_ellipse(sphere_outline(np.asarray(sphere_centre(view)), 60.0, 192, 192, 720))
    d = cone.radial_distance(truth)
    free = det.ellipse.radial_distance(truth)
    print("under the camera: max", np.abs(d).max(), "mean", d.mean(), "; free ellipse: max", np.abs(free).max())
    assert np.abs(d).max() < 1.0  # measured 0.54 px
    assert np.abs(d).max() < np.abs(free).max()
    # the pipeline reports the same outline (its working photo is the photo itself here)
    fit = fit_probe(photo_from_array(img.astype(np.float32), hdr=True), size=8, fov=60.0, ball="chrome",
                    prior_weight=1e-3, uncertainty=False)
    rep = fit.report.to_dict()["sphere"]["outline_under_camera"]
    assert np.abs(Ellipse(**rep).radial_distance(truth)).max() < 1.0


def test_panorama_is_not_a_ball():
    """An equirectangular panorama (synthetic: smooth sky, sun, horizon; and the same scene
    cropped square) raises SphereNotFoundError with a message, never returns a circle."""
    h = 128
    v, u = np.mgrid[0:h, 0:2 * h] + 0.5
    theta, phi = np.pi * v / h, 2 * np.pi * u / (2 * h)
    sky = np.where(theta < np.pi / 2, 1.0 + 0.5 * np.cos(theta), 0.2 + 0.05 * np.sin(7 * phi))
    sun = 50.0 * np.exp(-((theta - 0.6) ** 2 + (phi - 2.0) ** 2) / 0.002)
    pano = np.stack([sky * 0.8, sky * 0.9, sky], -1) + sun[..., None]
    with pytest.raises(SphereNotFoundError, match="panorama"):
        detect_sphere(pano, linear=True)
    with pytest.raises(SphereNotFoundError, match="no sphere"):
        detect_sphere(pano[:, :h], linear=True)


@pytest.mark.data
def test_real_panoramas_are_not_balls():
    from envmap_jax.io import read_image

    for name in ("ennis", "pisa", "uffizi", "wells"):
        img, _ = read_image(data_path("envmaps", "small_256x128", f"{name}_256x128.hdr"), linearize="none")
        with pytest.raises(SphereNotFoundError, match="no sphere"):
            detect_sphere(img, linear=True)
