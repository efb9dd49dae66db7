"""Cube maps: face selection, texel directions and solid angles, seamless bilinear lookup,
area-correct mip chains and level-of-detail (trilinear) lookup.

Convention (docs/conventions.md, = OpenGL ``samplerCube``, nvdiffrast, Filament): faces in the
order +X, -X, +Y, -Y, +Z, -Z. A direction ``d`` picks the face of its largest component
(ties go to X before Y before Z) and the face coordinates

    face  ma    sc    tc
    +X    +x    -z    -y
    -X    -x    +z    -y
    +Y    +y    +x    +z
    -Y    -y    +x    -z
    +Z    +z    +x    -y
    -Z    -z    -x    -y

    s = (sc / |ma| + 1) / 2,   t = (tc / |ma| + 1) / 2.

A face image is stored top row first: column ~ s (left to right), row ~ t (top to
bottom), texel ``(i, j)`` centred at ``s = (j + 0.5) / S``, ``t = (i + 0.5) / S``.

Seamless filtering: each face is padded with a one-texel border copied from the
neighbouring faces (the texel across an edge is the neighbour's edge texel), and the
missing fourth texel at each of the 8 corners is the mean of the three texels that meet
there, identical on all three faces. Bilinear filtering of the padded face is then
continuous across all 12 edges and at the corners, and a lookup is one face, four
texels, no branches.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .sphere import check_directions, rescale_directions, safe_normalize

FACE_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


class CubeMap(eqx.Module):
    """An environment map on the six faces of a cube.

    ``faces``: (6, S, S, C) radiance, faces in OpenGL order, rows top first (see module doc).
    """

    faces: Float[Array, "6 S S C"]

    def __check_init__(self):
        shape = getattr(self.faces, "shape", None)
        if shape is None or len(shape) != 4 or shape[0] != 6 or shape[1] != shape[2]:
            raise ValueError(
                f"CubeMap faces must have shape (6, S, S, C) with square faces; got {shape}"
            )

    @property
    def size(self) -> int:
        return int(self.faces.shape[1])

    @property
    def channels(self) -> int:
        return int(self.faces.shape[3])


# --------------------------------------------------------------------------------------
# Face selection and its inverse


def _face_select(x, y, z, xp):
    """Face index and (sc, tc, ma) for direction components, in numpy or jax (``xp``)."""
    ax, ay, az = xp.abs(x), xp.abs(y), xp.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = (~is_x) & (ay >= az)
    face = xp.where(
        is_x, xp.where(x >= 0, 0, 1), xp.where(is_y, xp.where(y >= 0, 2, 3), xp.where(z >= 0, 4, 5))
    )
    sc = xp.where(is_x, xp.where(x >= 0, -z, z), xp.where(is_y, x, xp.where(z >= 0, x, -x)))
    tc = xp.where(is_x, -y, xp.where(is_y, xp.where(y >= 0, z, -z), -y))
    ma = xp.where(is_x, ax, xp.where(is_y, ay, az))
    return face, sc, tc, ma


def _face_project(dirs):
    """Face index, ``(s, t)`` and the base texel of the lookup, for well-scaled directions.

    Branch-free (selects only); one reciprocal of the major axis instead of two divisions.
    ``dirs`` must come from :func:`~envmap_jax.maps.sphere.rescale_directions` (major axis
    in [0.5, 1) or exactly zero), so ``1 / ma`` and its derivative are well conditioned.
    """
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    ax, ay, az = jnp.abs(x), jnp.abs(y), jnp.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = (~is_x) & (ay >= az)
    ma = jnp.where(is_x, ax, jnp.where(is_y, ay, az))
    neg = jnp.where(is_x, x, jnp.where(is_y, y, z)) < 0  # -0 picks the positive face, as >= 0
    face = jnp.where(is_x, 0, jnp.where(is_y, 2, 4)).astype(jnp.int32) + neg.astype(jnp.int32)
    sc = jnp.where(is_x, jnp.where(neg, z, -z), jnp.where(is_y, x, jnp.where(neg, -x, x)))
    tc = jnp.where(is_y, jnp.where(neg, -z, z), -y)
    ok = ma > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, ma, 1.0), 0.0)
    return face, sc * inv, tc * inv


def face_st(
    dirs: Float[Array, "... 3"],
) -> tuple[Int[Array, "..."], Float[Array, "..."], Float[Array, "..."]]:
    """Face index and ``(s, t)`` in [0, 1] for each direction (any length; zero -> face 0).

    Values and gradients are finite for every input (see
    :func:`~envmap_jax.maps.sphere.rescale_directions`).
    """
    dirs = rescale_directions(check_directions(dirs))
    face, qs, qt = _face_project(dirs)
    return face, 0.5 * qs + 0.5, 0.5 * qt + 0.5


def _face_point(face, sc, tc, xp):
    """Point on the cube (unnormalised direction) for face coordinates sc, tc in [-1, 1]."""
    one = xp.ones_like(sc)
    table = [
        (one, -tc, -sc),  # +X
        (-one, -tc, sc),  # -X
        (sc, one, tc),  # +Y
        (sc, -one, -tc),  # -Y
        (sc, -tc, one),  # +Z
        (-sc, -tc, -one),  # -Z
    ]
    out = xp.zeros(sc.shape + (3,), dtype=sc.dtype)
    for f, (a, b, c) in enumerate(table):
        out = xp.where((face == f)[..., None], xp.stack([a, b, c], axis=-1), out)
    return out


def face_st_to_dir(
    face: Int[Array, "..."], s: Float[Array, "..."], t: Float[Array, "..."]
) -> Float[Array, "... 3"]:
    """Unit direction for face index and ``(s, t)`` (the inverse of :func:`face_st`)."""
    s = jnp.asarray(s)
    p = _face_point(jnp.asarray(face), 2.0 * s - 1.0, 2.0 * jnp.asarray(t) - 1.0, jnp)
    return safe_normalize(p)


@functools.lru_cache(maxsize=32)
def _texel_grid_np(size: int) -> np.ndarray:
    """float64 unit directions of all texel centres, (6, S, S, 3)."""
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    tc, sc = np.meshgrid(c, c, indexing="ij")
    face = np.broadcast_to(np.arange(6)[:, None, None], (6, size, size))
    p = _face_point(face, np.broadcast_to(sc, face.shape), np.broadcast_to(tc, face.shape), np)
    return p / np.linalg.norm(p, axis=-1, keepdims=True)


def texel_grid64(size: int) -> np.ndarray:
    """float64 unit directions of all texel centres, (6, S, S, 3) (cached; read-only use)."""
    return _texel_grid_np(size)


def texel_directions(size: int, dtype=jnp.float32) -> Float[Array, "6 S S 3"]:
    """Unit directions through the texel centres of a cube map of face size ``size``."""
    return jnp.asarray(_texel_grid_np(size), dtype=dtype)


def _area_element(x, y):
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


@functools.lru_cache(maxsize=32)
def _solid_angles_np(size: int) -> np.ndarray:
    e = np.linspace(-1.0, 1.0, size + 1)
    x0, x1 = e[:-1][None, :], e[1:][None, :]
    y0, y1 = e[:-1][:, None], e[1:][:, None]
    # Exact solid angle of a rectangle on the plane z = 1: inclusion-exclusion of the
    # area element A(x, y) = atan(xy / sqrt(x^2 + y^2 + 1)).
    w = _area_element(x1, y1) - _area_element(x0, y1) - _area_element(x1, y0) + _area_element(x0, y0)
    return np.broadcast_to(w, (6, size, size)).copy()


def solid_angles64(size: int) -> np.ndarray:
    """float64 exact solid angles of all texels, (6, S, S) (cached; read-only use)."""
    return _solid_angles_np(size)


face_select = _face_select  # (face, sc, tc, ma) for components, numpy or jax (``xp``)
face_point = _face_point  # point on the cube for (face, sc, tc), numpy or jax (``xp``)
area_element = _area_element  # atan(xy / sqrt(x^2 + y^2 + 1)): solid angle of [0,x]x[0,y] on z = 1


def _face_solid_angles(size: int, dtype=jnp.float32) -> Float[Array, "S S"]:
    """The exact texel solid angles of one face (all six are the same), for an even ``size``,
    from its top-left quadrant mirrored (the face is symmetric about both axes): inside a
    program the constant is a quarter face, not the six faces (6 MB at face 512)."""
    q = jnp.asarray(_solid_angles_np(size)[0, : size // 2, : size // 2], dtype)
    top = jnp.concatenate([q, q[:, ::-1]], axis=1)
    return jnp.concatenate([top, top[::-1]], axis=0)


def texel_solid_angles(size: int, dtype=jnp.float32) -> Float[Array, "6 S S"]:
    """Exact solid angle (steradians) of every texel; they sum to 4 pi."""
    return jnp.asarray(_solid_angles_np(size), dtype=dtype)


# --------------------------------------------------------------------------------------
# Seamless padding


@functools.lru_cache(maxsize=32)
def _pad_tables(size: int):
    """Source texel (flat index into (6*S*S)) for each padded texel, and the corner fix-up.

    Returns ``src`` (6, S+2, S+2) int32 and ``corners``: (24, 3) flat *padded* indices of
    the three texels averaged into each corner pad (own corner and its two edge pads), with
    ``corner_pos`` (24,) the flat padded positions they are written to.
    """
    p = size + 2
    ii, jj = np.meshgrid(np.arange(p) - 1, np.arange(p) - 1, indexing="ij")
    face = np.broadcast_to(np.arange(6)[:, None, None], (6, p, p))
    ii = np.broadcast_to(ii, face.shape)
    jj = np.broadcast_to(jj, face.shape)
    sc = (jj + 0.5) / size * 2.0 - 1.0
    tc = (ii + 0.5) / size * 2.0 - 1.0
    pt = _face_point(face, sc.astype(np.float64), tc.astype(np.float64), np)
    f2, sc2, tc2, ma2 = _face_select(pt[..., 0], pt[..., 1], pt[..., 2], np)
    # The point half a texel beyond an edge, projected onto the cube, falls inside the
    # neighbour's edge texel (see module doc), so its nearest texel is the one to copy.
    j2 = np.clip(np.floor((sc2 / ma2 + 1.0) * 0.5 * size), 0, size - 1).astype(np.int64)
    i2 = np.clip(np.floor((tc2 / ma2 + 1.0) * 0.5 * size), 0, size - 1).astype(np.int64)
    inside = (ii >= 0) & (ii < size) & (jj >= 0) & (jj < size)
    f2 = np.where(inside, face, f2)
    i2 = np.where(inside, ii, i2)
    j2 = np.where(inside, jj, j2)
    src = (f2 * size + i2) * size + j2

    corner_pos, corners = [], []
    for f in range(6):
        for ci, ni in ((0, 1), (p - 1, p - 2)):
            for cj, nj in ((0, 1), (p - 1, p - 2)):
                base = f * p * p
                corner_pos.append(base + ci * p + cj)
                corners.append([base + ni * p + nj, base + ci * p + nj, base + ni * p + cj])
    return (
        src.astype(np.int32),
        np.asarray(corners, dtype=np.int32),
        np.asarray(corner_pos, dtype=np.int32),
    )


@functools.lru_cache(maxsize=1)
def _edge_strips() -> tuple[tuple[int, bool, bool, bool], ...]:
    """For each face (6) and pad edge (top, bottom, left, right): the source face, whether
    the strip is a row (else a column) of it, which one (first or last) and whether it
    runs reversed. Read off :func:`_pad_tables` at a small size: the neighbour relation of
    the faces does not depend on the size (tests check it against the tables at others)."""
    size = 4
    src = _pad_tables(size)[0]
    k = np.arange(size)
    edges = ((0, slice(1, size + 1)), (size + 1, slice(1, size + 1)), (slice(1, size + 1), 0),
             (slice(1, size + 1), size + 1))
    out = []
    for f in range(6):
        for sel in edges:
            s = src[f][sel]
            f2, i2, j2 = s // (size * size), (s // size) % size, s % size
            if np.all(i2 == i2[0]):
                out.append((int(f2[0]), True, bool(i2[0] == size - 1), bool(np.array_equal(j2, k[::-1]))))
            else:
                out.append((int(f2[0]), False, bool(j2[0] == size - 1), bool(np.array_equal(i2, k[::-1]))))
    return tuple(out)


def _strip_index(size: int) -> tuple[np.ndarray, np.ndarray]:
    """``(start, step)`` (24,) each: texel ``k`` of pad strip ``e = 4 face + edge`` is the
    flat texel ``start[e] + step[e] k`` of the faces (:func:`_edge_strips`)."""
    start, step = [], []
    for f2, is_row, last, rev in _edge_strips():
        fixed = size - 1 if last else 0
        along = 1 if is_row else size  # the flat stride along a row / a column
        first = (f2 * size + fixed) * size if is_row else f2 * size * size + fixed
        start.append(first + (size - 1) * along if rev else first)
        step.append(-along if rev else along)
    return np.asarray(start, np.int32), np.asarray(step, np.int32)


def padded_faces(faces: Float[Array, "6 S S C"]) -> Float[Array, "6 S+2 S+2 C"]:
    """Faces with a one-texel seamless border (neighbour texels; corners = mean of three).

    The 24 border strips are the neighbouring faces' edge rows and columns
    (:func:`_edge_strips`), gathered with indices computed in the program from two
    24-entry tables, not read from a table of every padded texel: under ``jit`` that table
    would be a constant of ``6 (S + 2)^2`` indices (6 MB at face 512), which slows the
    program's compilation and fills its cache entry."""
    faces = jnp.asarray(faces)
    size, chans = faces.shape[1], faces.shape[3]
    start, step = _strip_index(size)
    k = jnp.arange(size, dtype=jnp.int32)
    idx = jnp.asarray(start)[:, None] + jnp.asarray(step)[:, None] * k[None, :]
    strips = faces.reshape(6 * size * size, chans)[idx].reshape(6, 4, size, chans)
    top, bottom, left, right = (strips[:, e] for e in range(4))
    c00 = (faces[:, 0, 0] + top[:, 0] + left[:, 0]) / 3.0
    c01 = (faces[:, 0, -1] + top[:, -1] + right[:, 0]) / 3.0
    c10 = (faces[:, -1, 0] + bottom[:, 0] + left[:, -1]) / 3.0
    c11 = (faces[:, -1, -1] + bottom[:, -1] + right[:, -1]) / 3.0
    first = jnp.concatenate([c00[:, None], top, c01[:, None]], axis=1)
    final = jnp.concatenate([c10[:, None], bottom, c11[:, None]], axis=1)
    middle = jnp.concatenate([left[:, :, None], faces, right[:, :, None]], axis=2)
    return jnp.concatenate([first[:, None], middle, final[:, None]], axis=1)


# --------------------------------------------------------------------------------------
# Lookups


def gather_rows(flat, idx):
    """Rows ``flat[idx]`` of a (T, C) table for indices in range by construction (clipped
    upstream). ``lax.gather`` directly: no negative-index wrap, no bounds handling."""
    dn = jax.lax.GatherDimensionNumbers(offset_dims=(idx.ndim,), collapsed_slice_dims=(0,), start_index_map=(0,))
    return jax.lax.gather(flat, idx[..., None], dn, slice_sizes=(1, flat.shape[1]), mode="promise_in_bounds")


_gather = gather_rows


@jax.custom_jvp
def materialize(*arrays):
    """The arrays unchanged, computed once before their consumers (identity JVP).

    XLA's CPU fuser would otherwise inline the face selection into every gathered element
    (C channels x 4 texels each recompute it). A reduction is never fused into a loop
    consumer, so each array goes through an integer ``max(bits, INT_MIN)`` over a
    length-2 axis, which is the array itself (floats pass as their bit patterns: an
    integer reduction is also kept out of the YNNPACK fusions, where a float one is slow).
    ``lax.optimization_barrier`` would be the natural tool, but the CPU compiler removes
    it before fusion.
    """
    out = []
    for a in arrays:
        bits = a if jnp.issubdtype(a.dtype, jnp.integer) else jax.lax.bitcast_convert_type(a, _int_like(a.dtype))
        low = jnp.full_like(bits, jnp.iinfo(bits.dtype).min)
        kept = jnp.max(jnp.stack([bits, low], axis=-1), axis=-1)
        out.append(kept if kept.dtype == a.dtype else jax.lax.bitcast_convert_type(kept, a.dtype))
    return tuple(out)


def _int_like(dtype):
    return {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}[jnp.dtype(dtype).itemsize]


@materialize.defjvp
def _materialize_jvp(primals, tangents):
    return materialize(*primals), tuple(tangents)


def bilinear4(flat, i00, i01, i10, i11, fx, fy):
    """Bilinear blend of four rows of ``flat`` (T, C): ``lerp(lerp(v00, v01, fx), lerp(v10, v11, fx), fy)``.

    The building block of every lookup; plain JAX, so it has forward- and reverse-mode
    derivatives in the map and in (fx, fy).
    """
    v00, v01 = _gather(flat, i00), _gather(flat, i01)
    v10, v11 = _gather(flat, i10), _gather(flat, i11)
    wx, wy = fx[..., None], fy[..., None]
    top = v00 + wx * (v01 - v00)
    bot = v10 + wx * (v11 - v10)
    return top + wy * (bot - top)


def _bilinear_coords(face, s, t, size, offset):
    """Base row (top-left texel) in padded, flattened faces of face size ``size`` (may be
    traced) and the bilinear fractions."""
    p = size + 2
    sizef = size.astype(s.dtype) if hasattr(size, "astype") else float(size)
    x = s * sizef + 0.5
    y = t * sizef + 0.5
    x0f = jnp.clip(jnp.floor(x), 0.0, sizef)
    y0f = jnp.clip(jnp.floor(y), 0.0, sizef)
    fx = jnp.clip(x - x0f, 0.0, 1.0)
    fy = jnp.clip(y - y0f, 0.0, 1.0)
    base = offset + (face * p + y0f.astype(jnp.int32)) * p + x0f.astype(jnp.int32)
    return base, fx, fy


def bilinear_flat(flat, face, s, t, size, offset=0):
    """Bilinear sample of padded, flattened faces (T, C) of face size ``size`` (may be
    traced), faces starting at row ``offset`` (mip chains concatenate levels)."""
    base, fx, fy = materialize(*_bilinear_coords(face, s, t, size, offset))
    p = size + 2
    return bilinear4(flat, base, base + 1, base + p, base + p + 1, fx, fy)


_bilinear_flat = bilinear_flat  # old private name (lighting.specular imports it)


class PaddedCube(eqx.Module):
    """A cube map with its seamless one-texel border already built (see :func:`pad_cube`).

    ``padded``: (6, S+2, S+2, C). Looking up a ``PaddedCube`` skips rebuilding the border,
    which pays when one map serves many lookup calls (rendering, fitting loops).
    """

    padded: Float[Array, "6 S+2 S+2 C"]

    @property
    def size(self) -> int:
        return int(self.padded.shape[1]) - 2

    @property
    def channels(self) -> int:
        return int(self.padded.shape[3])

    @property
    def faces(self) -> Float[Array, "6 S S C"]:
        return self.padded[:, 1:-1, 1:-1]


def pad_cube(cube: CubeMap) -> PaddedCube:
    """Build the seamless border once; differentiable (the border is a gather of texels)."""
    return PaddedCube(padded_faces(cube.faces))


def lookup_cube(
    cube: CubeMap | PaddedCube, dirs: Float[Array, "... 3"], filter: str = "bilinear"
) -> Float[Array, "... C"]:
    """Radiance of ``cube`` looking along ``dirs`` (any length), seamless bilinear or nearest."""
    size, chans = cube.size, cube.channels
    face, s, t = face_st(dirs)
    if filter == "nearest":
        j = jnp.clip(jnp.floor(s * size), 0, size - 1).astype(jnp.int32)
        i = jnp.clip(jnp.floor(t * size), 0, size - 1).astype(jnp.int32)
        if isinstance(cube, PaddedCube):
            p = size + 2
            return _gather(cube.padded.reshape(-1, chans), (face * p + i + 1) * p + j + 1)
        return _gather(cube.faces.reshape(-1, chans), (face * size + i) * size + j)
    if filter != "bilinear":
        raise ValueError(f"unknown filter {filter!r}; use 'bilinear' or 'nearest'")
    padded = cube.padded if isinstance(cube, PaddedCube) else padded_faces(cube.faces)
    return _bilinear_flat(padded.reshape(-1, chans), face, s, t, size, 0)


# --------------------------------------------------------------------------------------
# Mip chains


class CubeMip(eqx.Module):
    """A chain of cube maps, ``levels[0]`` the finest, face sizes non-increasing.

    :func:`mipmap` halves the size at each level; prefiltered chains
    (``lighting.specular``) may keep a size over several levels. :func:`lookup_lod`
    works for any sizes.
    """

    levels: tuple[CubeMap, ...]

    @property
    def num_levels(self) -> int:
        return len(self.levels)


def downsample_cube(cube: CubeMap) -> CubeMap:
    """Area-correct 2x2 reduction: each parent is the solid-angle-weighted mean of its 4 children.

    This keeps the integral of L over the sphere exactly (up to rounding).
    """
    faces = cube.faces
    size = faces.shape[1]
    if size % 2:
        raise ValueError(f"cannot halve a cube map of odd face size {size}")
    w = _face_solid_angles(size, faces.dtype)[None, ..., None]  # the same on every face
    h = size // 2
    num = (faces * w).reshape(6, h, 2, h, 2, -1).sum(axis=(2, 4))
    den = w.reshape(1, h, 2, h, 2, 1).sum(axis=(2, 4))
    return CubeMap(num / den)


def mipmap(cube: CubeMap, levels: int | None = None) -> CubeMip:
    """Mip chain down to face size 1 (or ``levels`` levels), area-correct at every step."""
    out = [cube]
    while out[-1].size % 2 == 0 and out[-1].size > 1 and (levels is None or len(out) < levels):
        out.append(downsample_cube(out[-1]))
    if levels is not None and len(out) < levels:
        raise ValueError(f"face size {cube.size} gives only {len(out)} mip levels, not {levels}")
    return CubeMip(tuple(out))


class PaddedMip(eqx.Module):
    """A mip chain with every level's seamless border built, as one table (:func:`pad_mip`).

    ``flat``: (T, C), the padded levels' texels one after another; ``sizes`` and
    ``offsets`` (static): each level's face size and first row. A trilinear lookup
    (:func:`lookup_lod`) of a ``PaddedMip`` is two bilinear gathers from ``flat``; a
    ``CubeMip`` would rebuild the borders at every call, inside every program that samples it.
    """

    flat: Float[Array, "T C"]
    sizes: tuple[int, ...] = eqx.field(static=True)
    offsets: tuple[int, ...] = eqx.field(static=True)

    @property
    def num_levels(self) -> int:
        return len(self.sizes)

    @property
    def channels(self) -> int:
        return int(self.flat.shape[-1])

    @property
    def size(self) -> int:
        """The finest level's face size."""
        return self.sizes[0]


def pad_mip(mip: CubeMip) -> PaddedMip:
    """``mip`` as a :class:`PaddedMip` (its levels padded by :func:`padded_faces`)."""
    sizes = tuple(int(lv.size) for lv in mip.levels)
    chans = mip.levels[0].channels
    flats = [padded_faces(lv.faces).reshape(-1, chans) for lv in mip.levels]
    offsets = tuple(int(o) for o in np.cumsum([0] + [f.shape[0] for f in flats[:-1]]))
    return PaddedMip(jnp.concatenate(flats, axis=0), sizes, offsets)


def lookup_lod(
    mip: CubeMip | PaddedMip, dirs: Float[Array, "... 3"], lod: Float[Array, "..."] | float
) -> Float[Array, "... C"]:
    """Trilinear lookup: bilinear (seamless) on levels floor(lod) and floor(lod)+1, blended.

    ``lod`` is clamped to [0, num_levels - 1]; lod 0 is the finest level.
    """
    table = mip if isinstance(mip, PaddedMip) else pad_mip(mip)
    face, s, t = face_st(dirs)
    nl = table.num_levels
    lod = jnp.clip(jnp.broadcast_to(jnp.asarray(lod, s.dtype), s.shape), 0.0, nl - 1.0)
    l0 = jnp.clip(jnp.floor(lod), 0, max(nl - 2, 0)).astype(jnp.int32)
    frac = (lod - l0.astype(lod.dtype))[..., None]
    size_tab = jnp.asarray(table.sizes, jnp.int32)
    off_tab = jnp.asarray(table.offsets, jnp.int32)
    l1 = jnp.minimum(l0 + 1, nl - 1)
    a = _bilinear_flat(table.flat, face, s, t, size_tab[l0], off_tab[l0])
    b = _bilinear_flat(table.flat, face, s, t, size_tab[l1], off_tab[l1])
    return a + frac * (b - a)
