"""render(): images against independent per-pixel references, skybox, antialiasing, bad input,
dynamic cube maps, and the CLI entry point render_to_file."""

from __future__ import annotations

import numpy as np
import pytest
import jax
import jax.numpy as jnp
import trimesh
from scipy.ndimage import map_coordinates

from envmap_jax.errors import CameraError, MaterialError, MeshError, ShapeError
from envmap_jax.maps.cubemap import CubeMap, texel_directions
from envmap_jax.maps.latlong import LatLong, uv_to_dir
from envmap_jax.maps.lookup import lookup
from envmap_jax.maps.procedural import procedural_sky
from envmap_jax.maps.convert import to_cube
from envmap_jax.render import camera as cam
from envmap_jax.render import geometry as geo
from envmap_jax.render.dynamic import dynamic_cubemap, face_camera
from envmap_jax.render.render import Sphere, render, render_to_file
from envmap_jax.render.shading import prefilter_for_split_sum


def _analytic_env(h=32):
    """Radiance = a smooth function of direction, so per-pixel references are easy to compute."""
    u = (np.arange(2 * h) + 0.5) / (2 * h)
    v = (np.arange(h) + 0.5) / h
    vv, uu = np.meshgrid(v, u, indexing="ij")
    d = uv_to_dir(uu, vv, xp=np)
    img = np.stack([1.0 + d[..., 0], 1.0 + d[..., 1], 1.0 + d[..., 2]], -1) * 0.5 + 0.1
    return LatLong(jnp.asarray(img, jnp.float32))


def test_mirror_sphere_pixel_matches_float64_reflection():
    env = _analytic_env()
    w = h = 16
    camera = cam.look_at()
    img = np.asarray(render(env, "sphere", "mirror", camera, w, h, 1))
    # Independent float64 per-pixel reference: ray through the pixel centre, quadratic formula, reflect.
    fy = np.tan(np.radians(15.0))
    i, j = 8, 9
    x, y = (2 * (j + 0.5) / w - 1) * fy, (1 - 2 * (i + 0.5) / h) * fy
    d = np.array([x, y, -1.0]) / np.linalg.norm([x, y, -1.0])
    o = np.array([0, 0, 4.0])
    b = o @ d
    t = -b - np.sqrt(b * b - (o @ o - 1))
    n = o + t * d
    r = d - 2 * (d @ n) * n
    want = np.asarray(lookup(env, jnp.asarray(r, jnp.float32)))
    np.testing.assert_allclose(img[i, j], want, rtol=1e-4)
    # Background pixel = the map along the camera ray.
    d0 = np.array([(2 * 0.5 / w - 1) * fy, (1 - 2 * 0.5 / h) * fy, -1.0])
    np.testing.assert_allclose(img[0, 0], np.asarray(lookup(env, jnp.asarray(d0, jnp.float32))), rtol=1e-4)


def test_background_switch_and_antialiased_rim():
    env = LatLong(jnp.full((8, 16, 3), 2.0))
    camera = cam.look_at()
    img = np.asarray(render(env, "sphere", "diffuse:0.0", camera, 32, 32, 16, background=True, irradiance_method="quadrature"))
    black_bg = np.asarray(render(env, "sphere", "diffuse:0.0", camera, 32, 32, 16, background=False, irradiance_method="quadrature"))
    assert np.allclose(black_bg[0, 0], 0) and np.allclose(img[0, 0], 2.0)
    # Coverage at the rim: the image is 2 x (1 - coverage); compare with 64x supersampled coverage.
    o, d = cam.generate_rays(camera, 32, 32, 64)
    cover = np.asarray(geo.intersect_sphere(o, d).mask).mean(-1)
    np.testing.assert_allclose(img[..., 0], 2.0 * (1 - cover), atol=2.0 * (1 / 8 + 1 / 16) + 1e-5)  # 4x4 vs 8x8 strata
    partial = (cover > 0.05) & (cover < 0.95)
    assert partial.sum() > 20 and np.all((img[..., 0][partial] > 0) & (img[..., 0][partial] < 2))


def test_mesh_render_matches_sphere_render():
    env = _analytic_env()
    s = trimesh.creation.icosphere(subdivisions=5)
    mesh = geo.mesh_from_arrays(s.vertices, s.faces)
    a = np.asarray(render(env, mesh, "chrome", None, 24, 24, 4))
    b = np.asarray(render(env, "sphere", "chrome", None, 24, 24, 4))
    o, d = cam.generate_rays(cam.look_at(), 24, 24, 16)
    inner = np.asarray(geo.intersect_sphere(o, d).mask).all(-1)
    np.testing.assert_allclose(a[inner], b[inner], rtol=2e-2)


def test_render_is_differentiable_in_map_and_sphere():
    env = _analytic_env(8)
    f = lambda im: render(LatLong(im), "sphere", "chrome", None, 8, 8, 1).sum()
    g = jax.grad(f)(env.image)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0
    fr = lambda r: render(env, Sphere(jnp.zeros(3), r), "mirror", None, 8, 8, 1, require_visible=False).sum()
    assert np.isfinite(float(jax.grad(fr)(jnp.asarray(0.8))))


def test_bad_inputs_raise_typed_errors(tmp_path):
    env = _analytic_env(8)
    with pytest.raises(MaterialError):
        render(env, "sphere", "velvet")
    with pytest.raises(ShapeError):
        render(env, "sphere", "mirror", None, 0, 8)
    with pytest.raises(ShapeError):
        render(env, "sphere", "mirror", None, 8, 8, -1)
    with pytest.raises(MeshError):
        render(env, str(tmp_path / "nothing.obj"), "mirror")
    with pytest.raises(CameraError, match="not in the camera's view"):
        render(env, "sphere", "mirror", cam.look_at((0, 0, 4), (0, 0, 8)), 8, 8)
    s = trimesh.creation.box()
    mesh = geo.mesh_from_arrays(s.vertices + 50.0, s.faces)
    with pytest.raises(CameraError):
        render(env, mesh, "mirror", None, 8, 8)


def test_dynamic_cubemap_orientation_and_empty_scene():
    env = _analytic_env(16)
    far = trimesh.creation.box()  # a box far away behind +Z: visible only on the +Z face
    mesh = geo.mesh_from_arrays(far.vertices * 3.0 + np.array([0.3, 0.2, 5.0]), far.faces)
    cube = dynamic_cubemap(env, [(mesh, "diffuse:0.0")], center=(0, 0, 0), size=8, spp=1)
    assert isinstance(cube, CubeMap) and cube.faces.shape == (6, 8, 8, 3)
    dirs = texel_directions(8)
    sky = np.asarray(lookup(env, dirs))
    faces = np.asarray(cube.faces)
    hit = np.all(faces == 0, -1)
    assert hit[4].any() and not hit[[0, 1, 2, 3, 5]].any()
    np.testing.assert_allclose(faces[~hit], sky[~hit], rtol=1e-5)
    # Face k equals the left-right mirrored render of face_camera(k).
    for k in (0, 2, 4):
        img = np.asarray(render(env, mesh, "diffuse:0.0", face_camera(k), 8, 8, 1, require_visible=False))
        np.testing.assert_allclose(img[:, ::-1], faces[k], rtol=1e-4, atol=1e-5)


def test_render_to_file_writes_exr_and_png(tmp_path):
    import OpenImageIO as oiio

    env = _analytic_env(16)
    from envmap_jax import io

    src = tmp_path / "env.exr"
    io.write_image(src, np.asarray(env.image), bit_depth=32)
    out = tmp_path / "out.exr"
    summary = render_to_file(src, out, object="sphere", material="chrome", size="12,10", spp=4,
                             eye="0,0,4", fov=30.0)
    assert summary["width"] == 12 and out.exists()
    img = oiio.ImageBuf(str(out)).get_pixels(oiio.FLOAT)
    want = np.asarray(render(env, "sphere", "chrome", cam.look_at(), 12, 10, 4))
    np.testing.assert_allclose(img[..., :3], want, rtol=2e-3)  # half-float EXR
    png = tmp_path / "out.png"
    render_to_file(src, png, material="diffuse:0.5", size=8, spp=1, orthographic=True)
    assert png.exists()
    for bad in [dict(material="velvet"), dict(size="0,4"), dict(eye="1,2"), dict(fov=0.0)]:
        target = tmp_path / "bad.exr"
        with pytest.raises(Exception) as e:
            render_to_file(src, target, **bad)
        assert type(e.value).__module__.startswith("envmap_jax") and not target.exists()


def _highlight_shape(img, rays: int = 90):
    """The brightest highlight of ``img`` (H, W, 3): the largest rise of luminance along a
    ray from its centre, out to where it falls below 2 % of the peak (as a fraction of
    the peak), and its contours at 50 % and 10 % of the peak as max / min of the rays'
    radii."""
    lum = np.asarray(img, np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    peak = lum.max()
    ys, xs = np.nonzero(lum > 0.5 * peak)
    w = lum[ys, xs]
    cy, cx = (ys * w).sum() / w.sum(), (xs * w).sum() / w.sum()
    phi = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
    r = np.arange(0.0, 0.25 * min(lum.shape), 0.25)
    prof = map_coordinates(lum, [cy + r[None] * np.sin(phi)[:, None], cx + r[None] * np.cos(phi)[:, None]], order=1) / peak
    assert (prof < 0.02).any(axis=1).all()  # every ray leaves the highlight
    rise = max(float(np.diff(p[:int(np.argmax(p < 0.02)) + 1]).max()) for p in prof)
    shape = {}
    for level in (0.5, 0.1):
        rad = np.array([r[int(np.argmax(p < level))] for p in prof])
        shape[level] = float(rad.max() / rad.min())
    return rise, shape


@pytest.mark.slow
def test_demo_glossy_sphere_shows_a_round_smooth_highlight():
    """The demo's ``ggx:0.3`` sphere (its procedural sky with a 1e5 sun, 256^2, 4 spp): the
    sun's highlight falls off monotonically along every ray from its centre and its
    contours are round. The check bites: the map prefiltered whole with the same samples
    for every texel (prefilter_for_split_sum, the old path) shows the sun as a star of
    sample copies, which rise again along the rays and make the contours ragged."""
    sky = to_cube(procedural_sky(128, "latlong"), 64)  # as envmap_jax.demo.run_demo
    rise, shape = _highlight_shape(render(sky, "sphere", "ggx:0.3", None, 256, 256, 4))
    print("lights + residual: rise", rise, "contours max/min", shape)
    # measured: rise 0.15 % of the peak; contours 1.07 and 1.10 (the importance-sampled
    # reference, 1024 samples: 1.10 and 1.20 with its sampling noise)
    assert rise < 0.005
    assert shape[0.5] < 1.15 and shape[0.1] < 1.15
    star_rise, star_shape = _highlight_shape(
        render(sky, "sphere", "ggx:0.3", None, 256, 256, 4, prefiltered=prefilter_for_split_sum(sky)))
    print("coherent prefilter: rise", star_rise, "contours max/min", star_shape)
    # measured: rise 1.7 %; contours 1.27 and 1.42
    assert star_rise > 0.01 and star_shape[0.1] > 1.25
