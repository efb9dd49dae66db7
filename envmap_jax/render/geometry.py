"""Geometry -> G-buffer: an analytic sphere (exact ray-sphere hit) and triangle meshes
(trimesh loading, embree ray casting, barycentric normal interpolation).

A :class:`GBuffer` holds, per ray (leading batch dims, e.g. (H, W, spp)): the hit
``position``, the unit shading ``normal``, the unit ``view`` direction from the surface
toward the eye (``-d`` for a ray direction ``d``; defined for misses too, so the skybox
is ``L(-view)``), the ``mask`` (True where the ray hit), the ray ``depth`` ``t`` (0 where
it missed) and the hit ``face`` (-1 where it missed; 0 for the sphere).

The sphere's G-buffer is differentiable in its centre and radius. Mesh visibility (which
triangle a ray hits) is found by embree and is not differentiable; the hit point and
normal are then rebuilt in JAX from the triangle's vertices and the barycentrics, so they
are differentiable in the vertex positions for a fixed visibility.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..errors import MeshError, ShapeError
from ..maps.sphere import dot, safe_normalize, safe_sqrt

MESH_FORMATS = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")


class GBuffer(NamedTuple):
    """Per-ray surface data (see module doc). All fields share the leading batch shape."""

    position: Float[Array, "... 3"]
    normal: Float[Array, "... 3"]
    view: Float[Array, "... 3"]
    mask: Bool[Array, "..."]
    depth: Float[Array, "..."]
    face: Int[Array, "..."]


# --------------------------------------------------------------------------------------
# Analytic sphere


def intersect_sphere(
    origins: Float[Array, "... 3"],
    directions: Float[Array, "... 3"],
    center=(0.0, 0.0, 0.0),
    radius=1.0,
) -> GBuffer:
    """Exact ray-sphere intersection, first hit in front of the origin.

    For a unit ray direction ``d`` and ``oc = o - c``: ``b = oc . d``, the perpendicular
    offset ``h = oc - b d`` and ``disc = r^2 - |h|^2`` (this geometric form avoids the
    cancellation of ``b^2 - |oc|^2 + r^2``). The ray hits where ``disc >= 0`` at
    ``t = -b - sqrt(disc)`` (or ``-b + sqrt(disc)`` from inside), ``t > 0``; the normal is
    ``(o + t d - c) / r``. Finite values and gradients at grazing rays (``disc = 0``) and
    misses, where the outputs fall back to zero position/depth and normal ``= view``.
    """
    o = jnp.asarray(origins, jnp.float32)
    d = safe_normalize(jnp.asarray(directions, jnp.float32))
    c = jnp.asarray(center, jnp.float32)
    r = jnp.asarray(radius, jnp.float32)
    o, d = jnp.broadcast_arrays(o, d)
    oc = o - c
    b = dot(oc, d)
    h = oc - b[..., None] * d
    disc = r * r - dot(h, h)
    sq = safe_sqrt(disc)
    t_near = -b - sq
    t_far = -b + sq
    t = jnp.where(t_near > 0, t_near, t_far)
    hit = (disc >= 0) & (t > 0)
    t = jnp.where(hit, t, 0.0)
    p = o + t[..., None] * d
    view = -d
    n = safe_normalize((p - c) / r)
    n = jnp.where(hit[..., None], n, view)
    p = jnp.where(hit[..., None], p, 0.0)
    face = jnp.where(hit, 0, -1).astype(jnp.int32)
    return GBuffer(p, n, view, hit, t, face)


# --------------------------------------------------------------------------------------
# Triangle meshes


class Mesh(eqx.Module):
    """A triangle mesh: ``vertices`` (V, 3), ``faces`` (F, 3) int32, angle-weighted
    ``vertex_normals`` (V, 3); ``source`` is the trimesh object used for ray casting."""

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    vertex_normals: Float[Array, "V 3"]
    source: Any = eqx.field(static=True, default=None)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])


def angle_weighted_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals: face normals summed with the corner angle as weight (float64).

    Thuermer & Wuethrich 1998 (also what Mitsuba 3 uses when a mesh has no normals).
    Degenerate triangles (zero area or zero-length edges) contribute nothing; a vertex
    touched only by such triangles gets +Z.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]  # (F, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fl = np.linalg.norm(fn, axis=-1, keepdims=True)
    fn = np.where(fl > 0, fn / np.where(fl > 0, fl, 1.0), 0.0)
    out = np.zeros_like(v)
    for corner in range(3):
        e1 = tri[:, (corner + 1) % 3] - tri[:, corner]
        e2 = tri[:, (corner + 2) % 3] - tri[:, corner]
        l1 = np.linalg.norm(e1, axis=-1)
        l2 = np.linalg.norm(e2, axis=-1)
        ok = (l1 > 0) & (l2 > 0)
        cosang = np.where(ok, np.sum(e1 * e2, -1) / np.where(ok, l1 * l2, 1.0), 1.0)
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        np.add.at(out, f[:, corner], fn * ang[:, None])
    ol = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(ol > 0, out / np.where(ol > 0, ol, 1.0), np.array([0.0, 0.0, 1.0]))


def mesh_from_arrays(vertices, faces) -> Mesh:
    """A :class:`Mesh` from vertex (V, 3) and face (F, 3) arrays; raises MeshError if unusable."""
    import trimesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"a mesh needs vertices (V, 3) and triangle faces (F, 3); got {v.shape} and {f.shape}")
    if f.shape[0] == 0:
        raise MeshError("the mesh has no faces")
    if not np.all(np.isfinite(v)):
        raise MeshError("the mesh has non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise MeshError("the mesh has face indices outside its vertex list")
    tm = trimesh.Trimesh(vertices=v, faces=f.astype(np.int64), process=False, validate=False)
    normals = angle_weighted_normals(v, f)
    return Mesh(
        jnp.asarray(v, jnp.float32),
        jnp.asarray(f, jnp.int32),
        jnp.asarray(normals, jnp.float32),
        tm,
    )


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Load a triangle mesh (OBJ, PLY, STL, GLB/glTF, OFF) with trimesh, placed as stored.

    Scenes (GLB) are flattened into one mesh with their node transforms applied; vertices
    are kept as stored (no merging). Raises :class:`MeshError` if the file is missing,
    cannot be parsed, or holds no triangles.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types; report one clear sentence
        raise MeshError(f"cannot load mesh {path}: {type(exc).__name__}: {exc}") from None
    faces = getattr(loaded, "faces", None)
    verts = getattr(loaded, "vertices", None)
    if faces is None or verts is None or len(faces) == 0:
        raise MeshError(f"mesh {path} has no triangle faces")
    return mesh_from_arrays(np.asarray(verts), np.asarray(faces))


def _intersector(mesh: Mesh):
    """trimesh's embree intersector for the mesh (cached on the trimesh object)."""
    import trimesh

    tm = mesh.source
    if tm is None:
        raise MeshError("this Mesh was not built by load_mesh/mesh_from_arrays and cannot be ray cast")
    if trimesh.ray.has_embree:
        cached = getattr(tm, "_envmap_embree", None)
        if cached is None:
            from trimesh.ray import ray_pyembree

            cached = ray_pyembree.RayMeshIntersector(tm)
            tm._envmap_embree = cached
        return cached
    return tm.ray  # trimesh's pure-python fallback (slow; needs rtree)


def _moller_trumbore(o, d, a, b, c):
    """float64 ray-triangle hit ``t`` and barycentrics ``(w0, w1, w2)`` (for p = w0 a + w1 b + w2 c)."""
    e1, e2 = b - a, c - a
    pvec = np.cross(d, e2)
    det = np.sum(e1 * pvec, -1)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = o - a
    u = np.sum(tvec * pvec, -1) * inv
    qvec = np.cross(tvec, e1)
    v = np.sum(d * qvec, -1) * inv
    t = np.sum(e2 * qvec, -1) * inv
    return t, np.stack([1.0 - u - v, u, v], axis=-1), ok


def mesh_hits(mesh: Mesh, origins: np.ndarray, directions: np.ndarray):
    """Visibility by embree: per ray the hit face (-1 for a miss) and barycentrics (float64 numpy).

    Embree finds the triangle; ``t`` and the barycentrics are then recomputed exactly in
    float64 (Moller-Trumbore) for that triangle and clamped to the triangle.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    n = o.shape[0]
    face = np.full(n, -1, np.int64)
    bary = np.zeros((n, 3), np.float64)
    bary[:, 0] = 1.0
    if n == 0:
        return face, bary
    tri_idx, ray_idx = _intersector(mesh).intersects_id(o, d, multiple_hits=False, return_locations=False)
    tri_idx = np.asarray(tri_idx, np.int64)
    ray_idx = np.asarray(ray_idx, np.int64)
    if ray_idx.size:
        verts = np.asarray(mesh.source.vertices, np.float64)
        tri = verts[np.asarray(mesh.source.faces, np.int64)[tri_idx]]
        _, w, _ = _moller_trumbore(o[ray_idx], d[ray_idx], tri[:, 0], tri[:, 1], tri[:, 2])
        w = np.clip(w, 0.0, 1.0)
        s = w.sum(-1, keepdims=True)
        w = np.where(s > 0, w / np.where(s > 0, s, 1.0), 1.0 / 3.0)
        face[ray_idx] = tri_idx
        bary[ray_idx] = w
    return face, bary


def shade_points_on_mesh(
    mesh: Mesh,
    face: Int[Array, "..."],
    bary: Float[Array, "... 3"],
    origins: Float[Array, "... 3"],
    directions: Float[Array, "... 3"],
    smooth: bool = True,
) -> GBuffer:
    """G-buffer from known hits (face, barycentrics), rebuilt in JAX from the mesh arrays.

    ``position = sum_i w_i v_i``; the normal is ``normalize(sum_i w_i n_i)`` (smooth) or the
    face normal ``normalize((v1 - v0) x (v2 - v0))`` (flat), oriented toward the viewer.
    A degenerate triangle (zero area) falls back to the interpolated vertex normal, and if
    that is zero too, to the view direction, so normals are always finite unit vectors.
    """
    d = safe_normalize(jnp.asarray(directions, jnp.float32))
    o = jnp.asarray(origins, jnp.float32)
    view = -d
    hit = face >= 0
    fidx = jnp.where(hit, face, 0)
    tri = mesh.faces[fidx]  # (..., 3)
    vtx = mesh.vertices[tri]  # (..., 3, 3)
    w = jnp.asarray(bary, jnp.float32)
    p = jnp.sum(w[..., None] * vtx, axis=-2)
    geo = jnp.cross(vtx[..., 1, :] - vtx[..., 0, :], vtx[..., 2, :] - vtx[..., 0, :])
    geo_len2 = dot(geo, geo)
    interp = jnp.sum(w[..., None] * mesh.vertex_normals[tri], axis=-2)
    interp_len2 = dot(interp, interp)
    n_interp = jnp.where((interp_len2 > 1e-20)[..., None], safe_normalize(interp), view)
    n_geo = jnp.where((geo_len2 > 1e-30)[..., None], safe_normalize(geo), n_interp)
    # Two-sided surfaces: flip both normals to the viewer's side of the geometric normal.
    flip = jnp.where(dot(n_geo, view) < 0, -1.0, 1.0)[..., None]
    n = n_interp * flip if smooth else n_geo * flip
    n = jnp.where(hit[..., None], n, view)
    p = jnp.where(hit[..., None], p, 0.0)
    t = jnp.where(hit, dot(p - o, d), 0.0)
    return GBuffer(p, n, view, hit, t, jnp.asarray(face, jnp.int32))


def raycast_mesh(
    mesh: Mesh,
    origins: Float[Array, "... 3"],
    directions: Float[Array, "... 3"],
    smooth: bool = True,
) -> GBuffer:
    """Cast rays at a mesh with embree and return its G-buffer (shape of the ray batch).

    Visibility (not differentiable) is found on the CPU; the G-buffer is then computed by
    :func:`shade_points_on_mesh` (differentiable in the vertices for fixed visibility).
    """
    o = np.asarray(origins, np.float32)
    d = np.asarray(directions, np.float32)
    if o.shape[-1] != 3 or d.shape != o.shape:
        raise ShapeError(f"origins and directions must both be (..., 3); got {o.shape} and {d.shape}")
    batch = o.shape[:-1]
    face, bary = mesh_hits(mesh, o, d)
    return shade_points_on_mesh(
        mesh,
        jnp.asarray(face.reshape(batch), jnp.int32),
        jnp.asarray(bary.reshape(batch + (3,)), jnp.float32),
        jnp.asarray(o),
        jnp.asarray(d),
        smooth=smooth,
    )


def occluded(mesh: Mesh, points: np.ndarray, directions: np.ndarray, offset: float = 1e-4) -> np.ndarray:
    """True where a ray from ``points`` (nudged by ``offset`` along it) along ``directions`` hits the mesh."""
    p = np.asarray(points, np.float64)
    d = np.asarray(directions, np.float64)
    face, _ = mesh_hits(mesh, p + offset * d, d)
    return (face >= 0).reshape(p.shape[:-1])


def combine(a: GBuffer, b: GBuffer) -> GBuffer:
    """Per ray, the nearer of two G-buffers' hits (for scenes of several objects)."""
    take_b = b.mask & (~a.mask | (b.depth < a.depth))
    sel = lambda x, y: jnp.where(take_b.reshape(take_b.shape + (1,) * (x.ndim - take_b.ndim)), y, x)
    return GBuffer(*(sel(x, y) for x, y in zip(a, b)))
