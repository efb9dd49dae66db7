"""The two sparse operators of the map solve: the photo operator ``A`` and the prior's
difference graph ``D``.

``A`` (:class:`ProbeOperator`) is :func:`~.samples.render_samples` as a sparse
(P x 6 S^2) matrix per channel, so a product is one gather and one segment sum.
``D`` (:func:`edge_differences`) takes the differences over the seam-aware 4-neighbour
graph of the cube's texels (:func:`edge_pairs`): ``|D x|^2 = x^T L x`` with ``L`` the graph
Laplacian.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float, Int

from ..maps.cubemap import face_st, padded_faces
from .samples import ProbeSamples

# The operator is built on the host, once per photo and face size; each of these is one
# compiled program instead of dozens of op-by-op dispatches (each a compilation, or a
# cache load, in a fresh process).
_padded_faces = jax.jit(padded_faces)
_face_st = jax.jit(face_st)


def _host_padded(faces: np.ndarray) -> np.ndarray:
    """``padded_faces`` of a host array, on the host: one compiled program, or op by op
    when called inside a trace (``edge_differences`` under a user's ``jit``), where the
    jitted call would be staged into that trace instead of evaluated."""
    try:
        return np.asarray(_padded_faces(faces))
    except jax.errors.TracerArrayConversionError:
        with jax.ensure_compile_time_eval():
            return np.asarray(padded_faces(jnp.asarray(faces)))

class ProbeOperator(eqx.Module):
    """``A`` of :func:`render_samples` as a sparse (P x 6 S^2) matrix per channel, COO.

    ``rows`` (nnz,) pixel of each entry (sorted), ``cols`` (nnz,) flat texel index into
    (6, S, S), ``vals`` (nnz, 3) per-channel weight ``mean_k reflectance * bilinear``
    (or ``* [sample in texel]``, :func:`probe_operator`'s ``interpolation="area"``),
    duplicates within a pixel merged. Built once by :func:`probe_operator`; products
    are one gather and one segment sum (``A^T``: by ``jax.linear_transpose``, a scatter).
    """

    rows: Int[Array, "nnz"]
    cols: Int[Array, "nnz"]
    vals: Float[Array, "nnz 3"]
    num_pixels: int = eqx.field(static=True)
    size: int = eqx.field(static=True)


@functools.lru_cache(maxsize=16)
def _pad_sources(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The padding of :func:`envmap_jax.maps.cubemap.padded_faces` as a sparse matrix:
    ``(pad_index, texel_index, weight)`` triplets, derived from ``padded_faces`` itself.

    Non-corner border texels copy one texel (found by padding a map of texel indices);
    corner pads average three cube-corner texels (found by padding one-hot maps of the
    24 corner texels).
    """
    p = size + 2
    n = 6 * size * size
    ids = np.arange(n, dtype=np.float32).reshape(6, size, size, 1)
    pad_ids = _host_padded(ids)[..., 0].reshape(-1)
    corner_texels = np.array(
        [(f * size + i) * size + j for f in range(6) for i in (0, size - 1) for j in (0, size - 1)]
    )
    corner_texels = np.unique(corner_texels)
    onehot = np.zeros((n, corner_texels.size), np.float32)
    onehot[corner_texels, np.arange(corner_texels.size)] = 1.0
    pad_w = _host_padded(onehot.reshape(6, size, size, -1)).reshape(6 * p * p, -1)
    ii, jj = np.meshgrid(np.arange(p), np.arange(p), indexing="ij")
    is_corner = ((ii == 0) | (ii == p - 1)) & ((jj == 0) | (jj == p - 1))
    is_corner = np.broadcast_to(is_corner, (6, p, p)).reshape(-1)
    plain = np.nonzero(~is_corner)[0]
    pad_idx = [plain]
    tex_idx = [np.rint(pad_ids[plain]).astype(np.int64)]
    weight = [np.ones(plain.size, np.float64)]
    corners = np.nonzero(is_corner)[0]
    ci, cj = np.nonzero(pad_w[corners] > 0)
    pad_idx.append(corners[ci])
    tex_idx.append(corner_texels[cj])
    weight.append(pad_w[corners][ci, cj].astype(np.float64))
    return np.concatenate(pad_idx), np.concatenate(tex_idx), np.concatenate(weight)


def _bilinear_taps(dirs: np.ndarray, size: int, interpolation: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
    """Padded-face flat indices (..., 4) and weights (..., 4) of the seamless bilinear
    lookup (the arithmetic of ``lookup_cube``: ``x = s S + 1/2`` in the padded face), or
    with ``interpolation="area"`` the one texel each direction falls in (..., 1), weight 1
    (padded texel ``j`` is centred at ``x = j``, so the nearest one is ``round(x)``)."""
    face, s, t = (np.asarray(a) for a in _face_st(np.asarray(dirs, np.float32)))
    p = size + 2
    x = s.astype(np.float64) * size + 0.5
    y = t.astype(np.float64) * size + 0.5
    x0 = np.clip(np.floor(x), 0, size)
    y0 = np.clip(np.floor(y), 0, size)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    base = (face.astype(np.int64) * p + y0.astype(np.int64)) * p + x0.astype(np.int64)
    if interpolation == "area":
        idx = (base + np.rint(fx).astype(np.int64) + p * np.rint(fy).astype(np.int64))[..., None]
        return idx, np.ones(idx.shape, np.float64)
    if interpolation != "bilinear":
        raise ValueError(f"interpolation must be 'bilinear' or 'area'; got {interpolation!r}")
    idx = np.stack([base, base + 1, base + p, base + p + 1], axis=-1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=-1)
    return idx, w


def probe_operator(samples: ProbeSamples, size: int, interpolation: str = "bilinear") -> ProbeOperator:
    """The sparse matrix of :func:`render_samples` for cube face ``size`` (see :class:`ProbeOperator`).

    ``interpolation``: ``"bilinear"`` (the renderer's seamless lookup: texel values are
    point samples of a smooth map) or ``"area"``: each sub-pixel sample sees the mean of
    the texel it falls in, so a pixel is the box-filtered map and a texel holds the mean
    radiance over its solid angle (what :func:`~envmap_jax.maps.convert.to_cube`
    rasterises). A source smaller than a texel (a sun) is then one texel of the right
    power; under the bilinear model the fit must raise the 2 x 2 texels around it into a
    peak as bright as the pixels that see the sun, and the broad peak holds too much
    power (the benchmark scripts/bench_fit_mitsuba.py compares the two).
    """
    size = int(size)
    p = size + 2
    num_pixels = samples.num_pixels
    k = samples.dirs.shape[1]
    idx, w = _bilinear_taps(np.asarray(samples.dirs), size, interpolation)  # (P, K, 4 or 1)
    taps = idx.shape[-1]
    pad_src = sp.csr_matrix(
        (lambda a, b, c: (c, (a, b)))(*_pad_sources(size)), shape=(6 * p * p, 6 * size * size)
    )
    refl = np.asarray(samples.reflectance, np.float64)  # (P, K, 3)
    rows = np.repeat(np.arange(num_pixels), k * taps)
    cols = []
    vals = []
    for c in range(3):
        # Bilinear weights on padded texels, times the sample's reflectance, averaged
        # over samples; then padded -> source texels; scipy merges duplicate entries.
        wc = (w * refl[:, :, c : c + 1] / k).reshape(-1)
        b = sp.csr_matrix((wc, (rows, idx.reshape(-1))), shape=(num_pixels, 6 * p * p))
        a = (b @ pad_src).tocsr()
        a.sum_duplicates()
        a.sort_indices()
        cols.append(a)
    # The reflectance is positive in every channel, so the three matrices share one
    # sparsity pattern (checked); their data arrays then line up entry for entry.
    same = all(np.array_equal(cols[0].indptr, a.indptr) and np.array_equal(cols[0].indices, a.indices) for a in cols[1:])
    if not same:
        pattern = ((cols[0] != 0) + (cols[1] != 0) + (cols[2] != 0)).astype(np.float64).tocsr()
        cols = [(a + 0.0 * pattern).tocsr() for a in cols]
        for a in cols:
            a.sort_indices()
    a0 = cols[0].tocoo()
    r_idx, c_idx = a0.row, a0.col
    vals = np.stack([a.tocoo().data for a in cols], axis=-1)
    return ProbeOperator(
        jnp.asarray(r_idx, jnp.int32), jnp.asarray(c_idx, jnp.int32), jnp.asarray(vals, jnp.float32), num_pixels, size
    )


@jax.jit
def apply_operator(op: ProbeOperator, x: Float[Array, "6 S S 3"]) -> Float[Array, "P 3"]:
    """``A x``: the model value of every ball pixel (equal to :func:`render_samples`)."""
    flat = x.reshape(-1, x.shape[-1])
    return jax.ops.segment_sum(op.vals * flat[op.cols], op.rows, num_segments=op.num_pixels, indices_are_sorted=True)

@functools.lru_cache(maxsize=16)
def edge_pair_array(size: int) -> np.ndarray:
    """:func:`edge_pairs` as a NumPy (E, 2) int32 array (cached per face size)."""
    n = 6 * size * size
    # Non-corner border texels of the padded faces are exact copies of the neighbouring
    # face's edge texel, so padding a map of texel indices gives the neighbours across seams.
    ids = np.arange(n, dtype=np.float32).reshape(6, size, size, 1)
    pad = _host_padded(ids)[..., 0].round().astype(np.int64)
    own = pad[:, 1:-1, 1:-1]
    nbrs = [pad[:, 1:-1, 2:], pad[:, 1:-1, :-2], pad[:, 2:, 1:-1], pad[:, :-2, 1:-1]]
    pairs = np.concatenate([np.stack([own.ravel(), nb.ravel()], -1) for nb in nbrs])
    pairs = np.sort(pairs, axis=1)
    pairs = np.unique(pairs, axis=0)
    return pairs.astype(np.int32)


def edge_pairs(size: int) -> Int[Array, "E 2"]:
    """Unique pairs of 4-neighbour texels (flat indices into (6*S*S)), across seams too.

    Every texel has exactly 4 neighbours, so there are ``12 S^2`` pairs.
    """
    return jnp.asarray(edge_pair_array(size))


def edge_differences(x: Float[Array, "6 S S C"], pairs: Int[Array, "E 2"] | None = None) -> Float[Array, "E C"]:
    """``x_i - x_j`` over :func:`edge_pairs`; ``|D x|^2 = x^T L x`` with ``L`` the graph Laplacian.
    ``pairs``: the face's :func:`edge_pair_array` passed in as an argument (inside a
    compiled solve, so the program does not embed them as a constant), or None."""
    size, chans = x.shape[1], x.shape[3]
    pairs = edge_pairs(size) if pairs is None else pairs
    flat = x.reshape(-1, chans)
    return flat[pairs[:, 0]] - flat[pairs[:, 1]]
