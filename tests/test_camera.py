"""Cameras: matrices against closed forms, rays against the matrices, stratification, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.errors import CameraError, ShapeError
from envmap_jax.render import camera as cam


def test_view_matrix_is_glu_look_at():
    eye, target, up = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 0.3, 0.2]), np.array([0.2, 1.0, 0.1])
    v = np.asarray(cam.view_matrix(cam.look_at(eye, target, up)), np.float64)
    # gluLookAt, written out independently: f, s = f x up / |..|, u = s x f.
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    t = np.eye(4)
    t[:3, 3] = -eye
    np.testing.assert_allclose(v, m @ t, atol=1e-5)
    # The eye maps to the origin and the target onto -Z.
    np.testing.assert_allclose((v @ np.append(eye, 1))[:3], 0, atol=1e-5)
    tv = (v @ np.append(target, 1))[:3]
    np.testing.assert_allclose(tv[:2], 0, atol=1e-5)
    assert tv[2] < 0


def test_projection_matrix_closed_form():
    c = cam.look_at(fov_deg=40.0, near=0.5, far=20.0)
    p = np.asarray(cam.projection_matrix(c, 1.5), np.float64)
    g = 1.0 / np.tan(np.deg2rad(20.0))
    want = np.array([[g / 1.5, 0, 0, 0], [0, g, 0, 0], [0, 0, -20.5 / 19.5, -2 * 20 * 0.5 / 19.5], [0, 0, -1, 0]])
    np.testing.assert_allclose(p, want, rtol=1e-5)
    o = cam.orthographic(height=3.0, near=0.5, far=20.0)
    po = np.asarray(cam.projection_matrix(o, 2.0))
    np.testing.assert_allclose(np.diag(po)[:2], [2 / 3 / 2, 2 / 3], rtol=1e-6)


def test_model_matrix():
    from envmap_jax.maps.sphere import rotation_matrix

    r = np.asarray(rotation_matrix(30.0, 10.0, 5.0))
    m = np.asarray(cam.model_matrix((1, 2, 3), r, 2.0))
    p = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose((m @ np.append(p, 1))[:3], r @ (2 * p) + [1, 2, 3], atol=1e-5)


@pytest.mark.parametrize("ortho", [False, True])
def test_rays_project_back_to_their_pixels(ortho):
    c = (cam.orthographic((0.5, 1.0, 4.0), (0, 0, 0), (0, 1, 0), height=2.5) if ortho
         else cam.look_at((0.5, 1.0, 4.0), (0, 0, 0), (0, 1, 0), 35.0))
    w, h = 12, 8
    o, d = cam.generate_rays(c, w, h, 4)
    pts = o + 3.0 * d
    xy = np.asarray(cam.project(c, pts, w, h))
    off = np.asarray(cam.subpixel_offsets(4))
    want_x = np.arange(w)[None, :, None] + off[None, None, :, 0]
    want_y = np.arange(h)[:, None, None] + off[None, None, :, 1]
    np.testing.assert_allclose(xy[..., 0], np.broadcast_to(want_x, xy.shape[:-1]), atol=2e-4)
    np.testing.assert_allclose(xy[..., 1], np.broadcast_to(want_y, xy.shape[:-1]), atol=2e-4)


def test_orientation_right_and_top():
    c = cam.look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), 30.0)
    o, d = cam.generate_rays(c, 9, 7, 1)
    d = np.asarray(d)[..., 0, :]
    assert d[3, 8, 0] > 0.1 and d[3, 0, 0] < -0.1  # +X to the right
    assert d[0, 4, 1] > 0.1 and d[6, 4, 1] < -0.1  # row 0 at the top
    np.testing.assert_allclose(d[3, 4], [0, 0, -1], atol=1e-6)
    # Vertical field of view: the top edge of the image is 15 degrees above the axis.
    x, y = jnp.array(4.5), jnp.array(0.0)
    _, dt = cam.rays_from_raster(c, x, y, 9, 7)
    assert np.isclose(np.degrees(np.arccos(-float(dt[2]))), 15.0, atol=1e-4)


def test_stratified_offsets():
    off = np.asarray(cam.subpixel_offsets(16))
    cells = np.floor(off * 4).astype(int)
    assert len({tuple(c) for c in cells}) == 16  # one sample per cell of the 4x4 grid
    key_off = np.asarray(cam.subpixel_offsets(16, jax.random.PRNGKey(3), (5, 6)))
    assert key_off.shape == (5, 6, 16, 2)
    kc = np.floor(key_off * 4).astype(int)
    for c in kc.reshape(-1, 16, 2)[:5]:
        assert len({tuple(x) for x in c}) == 16
    lhs = np.asarray(cam.subpixel_offsets(6, jax.random.PRNGKey(0), (3,)))
    for p in lhs:  # Latin hypercube: one sample per row and per column stratum
        assert sorted(np.floor(p[:, 0] * 6).astype(int)) == list(range(6))
        assert sorted(np.floor(p[:, 1] * 6).astype(int)) == list(range(6))
    assert np.all((off >= 0) & (off < 1)) and np.all((key_off >= 0) & (key_off < 1))


@pytest.mark.parametrize("kwargs", [
    dict(fov_deg=0.0), dict(fov_deg=-10.0), dict(fov_deg=180.0),
    dict(eye=(0, 0, 4), target=(0, 0, 4)),
    dict(eye=(0, 4, 0), target=(0, 0, 0), up=(0, 1, 0)),
    dict(up=(0, 0, 0)), dict(eye=(0, 0, float("nan"))),
])
def test_degenerate_cameras_raise(kwargs):
    with pytest.raises(CameraError):
        cam.look_at(**kwargs)


def test_degenerate_ortho_and_sizes_raise():
    with pytest.raises(CameraError):
        cam.orthographic(height=0.0)
    with pytest.raises(ShapeError):
        cam.look_at(eye=(1, 2))
    for w, h, s in [(0, 4, 1), (4, -1, 1), (4, 4, 0), (4.5, 4, 1)]:
        with pytest.raises(ShapeError):
            cam.generate_rays(cam.look_at(), w, h, s)
