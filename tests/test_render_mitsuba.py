"""Forward renders checked against Mitsuba 3, an independent physically based renderer.

Same camera (perspective look_at, vertical fov, box pixel filter), same map (a real Poly
Haven panorama, area-averaged down), same material. Mitsuba's ``envmap`` interpolates its
bitmap with rows at ``v = i / (H - 1)`` (first and last rows on the poles) while ours are
cell-centred, so Mitsuba gets the (2H + 1)-row image that interpolates to ours exactly
(:func:`mitsuba_envmap_image`; the first test checks that claim texel by texel).
Mitsuba's ``llvm_ad_rgb`` is used when Debian's libLLVM 19 is present (drjit aborts on the
machine's LLVM 15), else ``scalar_rgb``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

_LLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
if os.path.exists(_LLVM19):
    os.environ.setdefault("DRJIT_LIBLLVM_PATH", _LLVM19)

mi = pytest.importorskip("mitsuba")

import jax.numpy as jnp  # noqa: E402

from envmap_jax.maps.latlong import LatLong, lookup_latlong, uv_to_dir  # noqa: E402
from envmap_jax.render import camera as cam  # noqa: E402
from envmap_jax.render import geometry as geo  # noqa: E402
from envmap_jax.render.render import render  # noqa: E402
from sun_scenes import area_average  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _pick_variant() -> str:
    for v in ("llvm_ad_rgb", "scalar_rgb"):
        try:
            mi.set_variant(v)
            mi.load_dict({"type": "diffuse"})  # forces the backend to initialise
            return v
        except Exception:  # llvm backend missing: fall back to the scalar one
            continue
    pytest.skip("no usable Mitsuba variant")


VARIANT = _pick_variant()


# --------------------------------------------------------------------------------------
# Helpers shared with scripts/bench_render.py


def read_latlong(name: str, height: int) -> np.ndarray:
    """A Poly Haven map, area-averaged (solid-angle weights) to ``height`` x ``2 height``, float64."""
    import OpenImageIO as oiio

    path = DATA / "envmaps" / "polyhaven_1k" / name
    if not path.exists():
        pytest.skip(f"real test data not available: {path}")
    return area_average(oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)[..., :3].astype(np.float64), height)


def mitsuba_envmap_image(image: np.ndarray) -> np.ndarray:
    """The (2H + 1, W) image whose Mitsuba bilinear interpolation equals our lookup."""
    from envmap_jax.maps.convert import latlong_for_mitsuba

    return latlong_for_mitsuba(image)


def mitsuba_scene(env_image, shape: dict, eye, target, up, fov, width, height, spp, max_depth=2,
                  sampler: str = "multijitter"):
    mi.set_variant(VARIANT)
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth},
        "sensor": {
            "type": "perspective",
            "fov": float(fov),
            "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(eye), target=list(target), up=list(up)),
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": sampler, "sample_count": spp},
        },
        "object": shape,
        "env": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_image(env_image).astype(np.float32))},
    })


def mitsuba_render(scene, spp: int, seed: int = 0, passes: int = 1) -> np.ndarray:
    """Mean of ``passes`` independent renders of ``spp`` samples (float64 image)."""
    mi.set_variant(VARIANT)
    acc = 0.0
    for p in range(passes):
        acc = acc + np.array(mi.render(scene, spp=spp, seed=seed + 7919 * p), np.float64)
    return acc / passes


def sphere_shape(bsdf: dict) -> dict:
    return {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "bsdf": bsdf}


def psnr(img, ref) -> float:
    mse = np.mean((np.asarray(img, np.float64) - ref) ** 2)
    return float(10.0 * np.log10(ref.max() ** 2 / mse))


def _mean_rel(img, ref, mask):
    img = np.asarray(img, np.float64)
    rel = np.abs(img - ref) / np.maximum(np.abs(ref), 1e-3 * ref.mean())
    return float(rel[mask].mean())


EYE, TARGET, UP, FOV = (0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 30.0


def _sphere_interior(width, height, margin=1.5):
    """Pixels whose whole footprint (plus a margin) lies on the sphere (away from the rim)."""
    camera = cam.look_at(EYE, TARGET, UP, FOV)
    o, d = cam.generate_rays(camera, width, height, 16)
    m = np.asarray(geo.intersect_sphere(o, d).mask).all(-1)
    from scipy.ndimage import binary_erosion

    return binary_erosion(m, iterations=int(np.ceil(margin)))


# --------------------------------------------------------------------------------------
# Tests


def test_mitsuba_envmap_image_interpolates_to_our_lookup():
    rng = np.random.default_rng(0)
    ours = rng.uniform(0.0, 2.0, (6, 12, 3))
    mi.set_variant("scalar_rgb")  # per-direction evaluation is simplest in the scalar variant
    scene = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_image(ours).astype(np.float32))})
    u = rng.uniform(0, 1, 200)
    v = rng.uniform(0.001, 0.999, 200)
    dirs = uv_to_dir(u, v, xp=np)
    got = []
    for d in dirs:
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-d))
        got.append(np.array(scene.eval(si)))
    mi.set_variant(VARIANT)
    want = np.asarray(lookup_latlong(LatLong(jnp.asarray(ours, jnp.float32)), jnp.asarray(dirs, jnp.float32)))
    np.testing.assert_allclose(np.array(got), want, rtol=2e-5, atol=2e-5)


def test_camera_orientation_matches_mitsuba():
    """Background only (an empty scene): +X right, row 0 at the top, vertical fov, off-axis eye."""
    env = read_latlong("potsdamer_platz_1k.hdr", 64)
    eye, target, up, fov = (1.0, 0.5, 3.0), (0.2, 0.1, 0.0), (0.1, 1.0, 0.0), 50.0
    w, h = 48, 32
    scene = mitsuba_scene(env, {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -100])
                                .scale(1e-3)}, eye, target, up, fov, w, h, 64)
    ref = mitsuba_render(scene, 64)
    camera = cam.look_at(eye, target, up, fov)
    o, d = cam.generate_rays(camera, w, h, 64)
    ours = np.asarray(lookup_latlong(LatLong(jnp.asarray(env, jnp.float32)), d)).mean(axis=2)
    assert psnr(ours, ref) > 45.0
    # Flipping either axis must make it clearly worse (the test can tell orientation).
    assert psnr(ours[:, ::-1], ref) < 30.0 and psnr(ours[::-1], ref) < 30.0


@pytest.mark.slow
@pytest.mark.parametrize("material,bsdf", [
    ("mirror", {"type": "conductor", "material": "none"}),
    ("chrome", {"type": "conductor", "material": "Cr"}),
])
def test_mirror_sphere_psnr(material, bsdf):
    env = read_latlong("potsdamer_platz_1k.hdr", 128)
    w = h = 64
    scene = mitsuba_scene(env, sphere_shape(bsdf), EYE, TARGET, UP, FOV, w, h, 256)
    ref = mitsuba_render(scene, 256, passes=4)
    ours = render(LatLong(jnp.asarray(env, jnp.float32)), "sphere", material, cam.look_at(EYE, TARGET, UP, FOV),
                  w, h, 64)
    p = psnr(ours, ref)
    inner = _sphere_interior(w, h)
    rel = _mean_rel(ours, ref, inner)
    print(f"{material}: PSNR {p:.1f} dB, mean rel err on sphere interior {rel:.4f} ({VARIANT})")
    assert p >= 40.0
    assert rel <= 0.01


@pytest.mark.slow
def test_diffuse_sphere_mean_relative_error():
    env = read_latlong("lebombo_1k.hdr", 32)
    w = h = 32
    scene = mitsuba_scene(env, sphere_shape({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.8}}),
                          EYE, TARGET, UP, FOV, w, h, 1024)
    ref = mitsuba_render(scene, 1024, passes=4)
    inner = _sphere_interior(w, h)
    envj = LatLong(jnp.asarray(env, jnp.float32))
    camera = cam.look_at(EYE, TARGET, UP, FOV)
    results = {}
    for method in ("quadrature", "exact"):
        try:
            ours = render(envj, "sphere", "diffuse:0.8", camera, w, h, 16, irradiance_method=method)
        except ImportError:
            continue
        results[method] = _mean_rel(ours, ref, inner)
    print(f"diffuse: mean rel err {results} ({VARIANT})")
    assert "quadrature" in results
    for method, err in results.items():
        assert err <= 0.01, (method, err)


@pytest.mark.slow
@pytest.mark.parametrize("roughness", [0.1, 0.3, 0.6])
def test_ggx_sphere_reference_path(roughness):
    """Our roughness is perceptual (GGX alpha = roughness^2, as the lighting stage); Mitsuba gets alpha."""
    env = read_latlong("lebombo_1k.hdr", 64)
    w = h = 32
    bsdf = {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": roughness**2,
            "sample_visible": True}
    scene = mitsuba_scene(env, sphere_shape(bsdf), EYE, TARGET, UP, FOV, w, h, 4096)
    ref = mitsuba_render(scene, 4096)
    envj = LatLong(jnp.asarray(env, jnp.float32))
    camera = cam.look_at(EYE, TARGET, UP, FOV)
    ours = render(envj, "sphere", f"ggx:{roughness}", camera, w, h, 4, method="reference", num_samples=512)
    inner = _sphere_interior(w, h)
    err = _mean_rel(ours, ref, inner)
    msg = f"ggx roughness {roughness} (alpha {roughness**2:.3f}): reference path mean rel err {err:.4f}"
    fast = render(envj, "sphere", f"ggx:{roughness}", camera, w, h, 4, method="fast")
    fast_err = _mean_rel(fast, ref, inner)
    msg += f", split-sum mean rel err {fast_err:.4f}"
    print(msg + f" ({VARIANT})")
    assert err <= 0.01
    # The split sum's known error (measured 0.009 / 0.021 / 0.070; most of it at r = 0.6 is
    # the n = v = r assumption itself: 0.073 with the exact lobe integral and DFG).
    assert fast_err <= _SPLIT_SUM_BOUND[roughness], (roughness, fast_err)


_SPLIT_SUM_BOUND = {0.1: 0.015, 0.3: 0.03, 0.6: 0.09}


@pytest.mark.slow
def test_chrome_ggx_split_sum_uses_conductor_fresnel():
    """Rough chrome (complex IOR per channel): the Fresnel-aware split sum vs Mitsuba's roughconductor Cr."""
    env = read_latlong("lebombo_1k.hdr", 64)
    w = h = 32
    bsdf = {"type": "roughconductor", "material": "Cr", "distribution": "ggx", "alpha": 0.09, "sample_visible": True}
    ref = mitsuba_render(mitsuba_scene(env, sphere_shape(bsdf), EYE, TARGET, UP, FOV, w, h, 4096), 4096)
    envj = LatLong(jnp.asarray(env, jnp.float32))
    fast = render(envj, "sphere", "conductor:chrome,0.3", cam.look_at(EYE, TARGET, UP, FOV), w, h, 4)
    err = _mean_rel(fast, ref, _sphere_interior(w, h))
    print(f"chrome ggx 0.3: split-sum mean rel err {err:.4f} ({VARIANT})")
    assert err <= 0.03


@pytest.mark.slow
def test_mirror_bunny_away_from_silhouettes():
    path = DATA / "meshes" / "stanford-bunny.obj"
    if not path.exists():
        pytest.skip(f"real test data not available: {path}")
    mesh = geo.load_mesh(path)
    env = read_latlong("potsdamer_platz_1k.hdr", 128)
    eye, target, up, fov = (0.05, 0.14, 0.42), (-0.017, 0.11, 0.0), (0.0, 1.0, 0.0), 30.0
    w = h = 64
    import trimesh

    with tempfile.TemporaryDirectory() as tmp:
        ply = os.path.join(tmp, "bunny.ply")
        # Hand Mitsuba our vertex normals so both interpolate the same shading normals.
        tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), process=False)
        tm.vertex_normals = np.asarray(mesh.vertex_normals, np.float64)
        with open(ply, "wb") as fh:
            fh.write(tm.export(file_type="ply", vertex_normal=True, encoding="binary"))
        shape = {"type": "ply", "filename": ply, "face_normals": False,
                 "bsdf": {"type": "conductor", "material": "none"}}
        # Each pixel covers ~10 triangles of varying normal: both renderers need many
        # stratified samples for the box-filtered pixel to converge (multijitter 4096 in
        # Mitsuba agrees with itself to 0.1 %).
        scene = mitsuba_scene(env, shape, eye, target, up, fov, w, h, 4096)
        ref = mitsuba_render(scene, 4096)
    camera = cam.look_at(eye, target, up, fov)
    ours = np.asarray(render(LatLong(jnp.asarray(env, jnp.float32)), mesh, "mirror", camera, w, h, 256))
    # Pixels away from silhouettes: all 16 samples hit, and so do the 8 neighbours' samples;
    # and the mirror ray escapes (our shading is one bounce; Mitsuba's would hit the bunny).
    o, d = cam.generate_rays(camera, w, h, 16)
    g = geo.raycast_mesh(mesh, o, d)
    full = np.asarray(g.mask).all(-1)
    from scipy.ndimage import binary_erosion

    interior = binary_erosion(full, iterations=2)
    v, n = np.asarray(g.view, np.float64), np.asarray(g.normal, np.float64)
    refl = 2.0 * np.sum(n * v, -1, keepdims=True) * n - v
    occ = geo.occluded(mesh, np.asarray(g.position), refl, offset=1e-4)
    escapes = ~(occ & np.asarray(g.mask)).any(-1)
    keep = interior & escapes
    err = _mean_rel(ours, ref, keep)
    print(f"mirror bunny: mean rel err {err:.4f} over {keep.sum()} pixels ({VARIANT})")
    assert keep.sum() > 300
    assert err <= 0.01
