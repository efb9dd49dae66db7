"""G-buffers: analytic sphere against closed forms, meshes (embree) against the sphere and float64 brute force."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from envmap_jax.errors import MeshError
from envmap_jax.render import camera as cam
from envmap_jax.render import geometry as geo

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_sphere_hits_closed_form():
    o = jnp.array([[0.0, 0.0, 4.0], [0.5, 0.2, 4.0], [2.0, 0.0, 4.0], [0.0, 0.0, 0.0]])
    d = jnp.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    g = geo.intersect_sphere(o, d, (0.0, 0.0, 0.0), 1.0)
    np.testing.assert_array_equal(np.asarray(g.mask), [True, True, False, True])
    z = np.sqrt(1 - 0.25 - 0.04)
    np.testing.assert_allclose(np.asarray(g.position[1]), [0.5, 0.2, z], atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.normal[1]), [0.5, 0.2, z], atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.depth[:2]), [3.0, 4.0 - z], atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.position[3]), [1, 0, 0], atol=1e-6)  # from inside
    np.testing.assert_allclose(np.asarray(g.view), -np.asarray(d), atol=1e-7)
    assert float(g.depth[2]) == 0.0 and int(g.face[2]) == -1


def test_sphere_grazing_rays_finite_gradients():
    # Rays tangent to the sphere and just inside/outside: values and gradients stay finite.
    xs = jnp.array([1.0 - 1e-7, 1.0, 1.0 + 1e-7, 0.9999])
    o = jnp.stack([xs, jnp.zeros(4), jnp.full(4, 4.0)], -1)
    d = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), o.shape)

    def f(c, r):
        g = geo.intersect_sphere(o, d, c, r)
        return jnp.sum(g.normal * jnp.array([1.0, 2.0, 3.0])) + jnp.sum(g.depth)

    gc, gr = jax.grad(f, argnums=(0, 1))(jnp.zeros(3), jnp.asarray(1.0))
    assert np.all(np.isfinite(np.asarray(gc))) and np.isfinite(float(gr))


def test_sphere_gradient_matches_finite_difference():
    camera = cam.look_at((0.3, 0.2, 4.0))
    o, d = cam.generate_rays(camera, 6, 6, 1)

    def f(r):
        g = geo.intersect_sphere(o, d, (0.05, 0.0, 0.0), r)
        return jnp.sum(jnp.where(g.mask, g.depth, 0.0))

    r0 = 1.2
    eps = 1e-3
    fd = (f(r0 + eps) - f(r0 - eps)) / (2 * eps)
    np.testing.assert_allclose(float(jax.grad(f)(r0)), float(fd), rtol=2e-3)


def _icosphere(subdiv=4):
    s = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
    return geo.mesh_from_arrays(s.vertices, s.faces)


def test_mesh_sphere_matches_analytic_sphere():
    mesh = _icosphere(5)
    camera = cam.look_at()
    o, d = cam.generate_rays(camera, 24, 24, 1)
    gm = geo.raycast_mesh(mesh, o, d)
    gs = geo.intersect_sphere(o, d)
    both = np.asarray(gm.mask & gs.mask)
    assert both.sum() > 100
    # Smooth interpolated normals of a fine icosphere are within ~0.2 degrees of the true ones.
    cosang = np.sum(np.asarray(gm.normal) * np.asarray(gs.normal), -1)[both]
    assert cosang.min() > np.cos(np.radians(0.5))
    np.testing.assert_allclose(np.asarray(gm.depth)[both], np.asarray(gs.depth)[both], atol=5e-3)  # chord error of the facets
    flat = geo.raycast_mesh(mesh, o, d, smooth=False)
    assert np.sum(np.asarray(flat.normal) * np.asarray(gs.normal), -1)[both].min() > np.cos(np.radians(3.0))


def test_mesh_hits_against_brute_force():
    mesh = _icosphere(2)
    rng = np.random.default_rng(1)
    o = np.tile([0.0, 0.0, 3.0], (200, 1)) + rng.normal(0, 0.3, (200, 3))
    d = np.array([0.0, 0.0, -1.0]) + rng.normal(0, 0.25, (200, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    face, bary = geo.mesh_hits(mesh, o, d)
    v = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    # float64 brute force over all triangles.
    t, w, ok = geo._moller_trumbore(o[:, None], d[:, None], v[None, :, 0], v[None, :, 1], v[None, :, 2])
    valid = ok & (t > 1e-9) & np.all(w >= -1e-9, -1)
    tt = np.where(valid, t, np.inf)
    want = np.where(np.isfinite(tt.min(1)), tt.argmin(1), -1)
    agree = (face == want)
    assert agree.mean() > 0.98  # disagreements only on shared edges
    hit = face >= 0
    np.testing.assert_allclose(bary[hit].sum(-1), 1.0, atol=1e-9)


def test_degenerate_triangle_normals_are_finite():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 0], [2, 2, 0], [2, 2, 0], [0.5, 0.5, 0]], np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5], [0, 6, 6], [0, 1, 1]])
    mesh = geo.mesh_from_arrays(v, f)
    assert np.all(np.isfinite(np.asarray(mesh.vertex_normals)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(mesh.vertex_normals), axis=-1), 1.0, atol=1e-6)
    # Shading a hit on the zero-area faces (forced) still gives unit, finite normals.
    face = jnp.array([1, 2, 3, 0])
    bary = jnp.full((4, 3), 1.0 / 3.0)
    o = jnp.tile(jnp.array([0.2, 0.2, 1.0]), (4, 1))
    d = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (4, 1))
    for smooth in (True, False):
        g = geo.shade_points_on_mesh(mesh, face, bary, o, d, smooth=smooth)
        n = np.asarray(g.normal)
        assert np.all(np.isfinite(n))
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    grad = jax.grad(lambda vv: jnp.sum(geo.shade_points_on_mesh(
        geo.Mesh(vv, mesh.faces, mesh.vertex_normals), face, bary, o, d, smooth=False).normal))(mesh.vertices)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl", "glb"])
def test_load_mesh_formats(tmp_path, fmt):
    s = trimesh.creation.box()
    p = tmp_path / f"box.{fmt}"
    s.export(p)
    m = geo.load_mesh(p)
    assert m.num_faces == 12
    np.testing.assert_allclose(np.sort(np.asarray(m.vertices), axis=0)[[0, -1]], [[-0.5] * 3, [0.5] * 3], atol=1e-6)


def test_bad_meshes_raise(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        geo.load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(MeshError):
        geo.load_mesh(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match="no"):
        geo.load_mesh(empty)
    with pytest.raises(MeshError):
        geo.mesh_from_arrays(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(MeshError):
        geo.mesh_from_arrays(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_bunny_loads():
    p = DATA / "meshes" / "stanford-bunny.obj"
    if not p.exists():
        pytest.skip(f"real test data not available: {p}")
    m = geo.load_mesh(p)
    assert m.num_faces == 69451
    assert np.all(np.isfinite(np.asarray(m.vertex_normals)))
