import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax.maps import cubemap as C
from helpers import np_padded_faces64
from envmap_jax.maps.cubemap import CubeMap

# The OpenGL cube-map face selection table (OpenGL 4.6 spec, table 8.19), written out
# independently of the library: major axis -> (sc, tc, ma).
GL_TABLE = {
    0: lambda x, y, z: (-z, -y, x),  # +X
    1: lambda x, y, z: (z, -y, x),  # -X
    2: lambda x, y, z: (x, z, y),  # +Y
    3: lambda x, y, z: (x, -z, y),  # -Y
    4: lambda x, y, z: (x, -y, z),  # +Z
    5: lambda x, y, z: (-x, -y, z),  # -Z
}


def _gl_face_st(d):
    x, y, z = d
    a = np.abs(d)
    axis = int(np.argmax(a))
    face = 2 * axis + (0 if d[axis] >= 0 else 1)
    sc, tc, ma = GL_TABLE[face](x, y, z)
    return face, 0.5 * (sc / abs(ma) + 1), 0.5 * (tc / abs(ma) + 1)


def _random_cube(size, chans=3, seed=0):
    return CubeMap(jnp.asarray(np.random.default_rng(seed).uniform(0, 1, (6, size, size, chans)), jnp.float32))


def test_face_selection_matches_opengl_table():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    face, s, t = (np.asarray(a) for a in C.face_st(jnp.asarray(d, jnp.float32)))
    for k in range(len(d)):
        f, s_ref, t_ref = _gl_face_st(d[k])
        assert face[k] == f
        assert abs(s[k] - s_ref) < 1e-6 and abs(t[k] - t_ref) < 1e-6


def test_face_centres_and_orientation():
    # face centres look along the axes; +Z face: s grows with +x, t grows with -y (row 0 top = +y)
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)
    face, s, t = C.face_st(jnp.asarray(axes))
    np.testing.assert_array_equal(np.asarray(face), np.arange(6))
    np.testing.assert_allclose(np.asarray(s), 0.5)
    np.testing.assert_allclose(np.asarray(t), 0.5)
    d = C.texel_directions(4)
    assert d[4, 0, 3, 0] > 0 and d[4, 0, 3, 1] > 0  # +Z face, top right texel: +x, +y
    assert d[2, 3, 0, 0] < 0 and d[2, 3, 0, 2] > 0  # +Y face, bottom left: -x, +z


def test_texel_centres_round_trip():
    size = 7
    d = C.texel_directions(size)
    face, s, t = (np.asarray(a) for a in C.face_st(d))
    ff, ii, jj = np.meshgrid(np.arange(6), np.arange(size), np.arange(size), indexing="ij")
    np.testing.assert_array_equal(face, ff)
    np.testing.assert_allclose(s, (jj + 0.5) / size, atol=1e-6)
    np.testing.assert_allclose(t, (ii + 0.5) / size, atol=1e-6)
    back = C.face_st_to_dir(jnp.asarray(face), jnp.asarray(s), jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(back), np.asarray(d), atol=1e-6)


@pytest.mark.parametrize("filt", ["nearest", "bilinear"])
def test_lookup_at_texel_centres_returns_the_texel(filt):
    cube = _random_cube(8)
    vals = C.lookup_cube(cube, C.texel_directions(8), filt)
    np.testing.assert_allclose(np.asarray(vals), np.asarray(cube.faces), atol=2e-6)


def test_lookup_ignores_direction_length():
    cube = _random_cube(8)
    d = jnp.asarray(np.random.default_rng(2).normal(size=(100, 3)), jnp.float32)
    np.testing.assert_allclose(C.lookup_cube(cube, d), C.lookup_cube(cube, 17.5 * d), atol=1e-5)


def test_solid_angles_sum_to_4pi_and_match_quadrature():
    for size in (1, 3, 16, 64):
        w = np.asarray(C._solid_angles_np(size))
        assert abs(w.sum() / (4 * np.pi) - 1.0) < 1e-12
    # one texel against a float64 midpoint rule of dOmega = dA / (1 + x^2 + y^2)^(3/2)
    size, i, j = 8, 0, 5
    n = 2000
    e = np.linspace(-1, 1, size + 1)
    xs = e[j] + (np.arange(n) + 0.5) / n * (e[j + 1] - e[j])
    ys = e[i] + (np.arange(n) + 0.5) / n * (e[i + 1] - e[i])
    xx, yy = np.meshgrid(xs, ys)
    ref = np.sum((1 + xx**2 + yy**2) ** -1.5) * (e[1] - e[0]) ** 2 / n**2
    assert abs(C._solid_angles_np(size)[0, i, j] / ref - 1) < 1e-6
    assert abs(float(C.texel_solid_angles(32).sum()) / (4 * np.pi) - 1) < 1e-6


def _edge_points(size):
    """Points exactly on each of the 12 cube edges and the 8 corners (unnormalised)."""
    pts = []
    ts = np.linspace(-0.93, 0.91, 7)
    for a, b in itertools.combinations(range(3), 2):
        c = 3 - a - b
        for sa, sb in itertools.product((-1.0, 1.0), repeat=2):
            for t in ts:
                p = np.zeros(3)
                p[a], p[b], p[c] = sa, sb, t
                pts.append(p)
    corners = [np.array(s) for s in itertools.product((-1.0, 1.0), repeat=3)]
    return np.array(pts), np.array(corners)


def _naive_clamped_lookup(faces, dirs):
    """A non-seamless reference: bilinear within the face, clamped at the face border."""
    size = faces.shape[1]
    out = []
    for d in dirs:
        f, s, t = _gl_face_st(d)
        x = np.clip(s * size - 0.5, 0, size - 1)
        y = np.clip(t * size - 0.5, 0, size - 1)
        x0, y0 = int(min(np.floor(x), size - 2)), int(min(np.floor(y), size - 2))
        fx, fy = x - x0, y - y0
        im = faces[f]
        out.append(
            (1 - fy) * ((1 - fx) * im[y0, x0] + fx * im[y0, x0 + 1]) + fy * ((1 - fx) * im[y0 + 1, x0] + fx * im[y0 + 1, x0 + 1])
        )
    return np.array(out)


def test_bilinear_is_continuous_across_every_edge_and_corner():
    size = 8
    cube = _random_cube(size, seed=3)
    faces = np.asarray(cube.faces)
    edges, corners = _edge_points(size)
    rng = np.random.default_rng(4)
    eps = 1e-4
    worst_ours, worst_naive = 0.0, 0.0
    for base in np.concatenate([edges, corners]):
        base = base / np.linalg.norm(base)
        # several tiny perturbations, which land on different faces around the edge/corner
        offs = rng.normal(size=(16, 3))
        dirs = base + eps * offs / np.linalg.norm(offs, axis=1, keepdims=True)
        ours = np.asarray(C.lookup_cube(cube, jnp.asarray(dirs, jnp.float32)))
        naive = _naive_clamped_lookup(faces, dirs)
        worst_ours = max(worst_ours, float(np.ptp(ours, axis=0).max()))
        worst_naive = max(worst_naive, float(np.ptp(naive, axis=0).max()))
    # Within-face variation over a step of ~1e-4 rad is ~ slope * step: the neighbouring
    # texels differ by O(0.5) over 2/size, so < 1e-3. The clamped lookup jumps by O(0.5).
    within_face = 2 * eps * size * 1.0 * 3
    assert worst_ours < within_face, (worst_ours, within_face)
    assert worst_naive > 0.1  # the test can tell a seam when there is one


def test_corner_value_is_mean_of_three_corner_texels():
    size = 4
    cube = _random_cube(size, seed=5)
    faces = np.asarray(cube.faces)
    d = np.array([[1.0, 1.0, 1.0]])
    # From the GL table, the texels touching the (+1, +1, +1) corner are +X (row 0, col 0),
    # +Y (row S-1, col S-1) and +Z (row 0, col S-1). Bilinear at the corner itself weights
    # the face's own texel, its two edge pads and the corner pad 1/4 each, and the corner
    # pad is the mean of the three, so the result is that mean on every face.
    ref = (faces[0, 0, 0] + faces[2, size - 1, size - 1] + faces[4, 0, size - 1]) / 3
    got = np.asarray(C.lookup_cube(cube, jnp.asarray(d, jnp.float32)))[0]
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_gradients_finite_at_edges_corners_and_zero():
    cube = _random_cube(8, seed=6)
    edges, corners = _edge_points(8)
    dirs = jnp.asarray(np.concatenate([edges, corners, np.zeros((1, 3))]), jnp.float32)
    gd = jax.grad(lambda d: C.lookup_cube(cube, d).sum())(dirs)
    gm = jax.grad(lambda f: C.lookup_cube(CubeMap(f), dirs).sum())(cube.faces)
    assert np.all(np.isfinite(np.asarray(gd))) and np.all(np.isfinite(np.asarray(gm)))
    mip = C.mipmap(cube)
    gl = jax.grad(lambda d: C.lookup_lod(mip, d, 1.3).sum())(dirs)
    assert np.all(np.isfinite(np.asarray(gl)))


def test_gradients_match_finite_differences():
    cube = _random_cube(8, seed=7)
    rng = np.random.default_rng(8)
    # Bilinear filtering has kinks on the lines through texel centres; probe midway
    # between them (on texel borders, s = j / S), where the lookup is smooth.
    face = jnp.array([0, 2, 3, 4, 5])
    s = jnp.array([1, 3, 5, 2, 6]) / 8.0
    t = jnp.array([2, 5, 1, 7, 4]) / 8.0
    d = C.face_st_to_dir(face, s, t) * jnp.array([1.0, 2.0, 0.5, 1.5, 1.0])[:, None]
    w = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    f = lambda dd: jnp.sum(C.lookup_cube(cube, dd) * w)
    g = np.asarray(jax.grad(f)(d))
    h = 1e-3
    for k in range(5):
        for a in range(3):
            e = np.zeros((5, 3), np.float32)
            e[k, a] = h
            fd = (f(d + e) - f(d - e)) / (2 * h)
            assert abs(g[k, a] - fd) < 2e-2 * max(1.0, abs(fd)), (k, a, g[k, a], fd)
    # the map gradient is the bilinear weights: linear, so exact
    fm = lambda faces: jnp.sum(C.lookup_cube(CubeMap(faces), d) * w)
    gm = jax.grad(fm)(cube.faces)
    delta = jnp.asarray(rng.normal(size=cube.faces.shape), jnp.float32)
    np.testing.assert_allclose(float(jnp.vdot(gm, delta)), float(fm(cube.faces + delta) - fm(cube.faces)), rtol=1e-4)


def test_mipmap_keeps_energy_and_lod_lookup_interpolates_levels():
    cube = _random_cube(16, seed=9)
    mip = C.mipmap(cube)
    assert [lv.size for lv in mip.levels] == [16, 8, 4, 2, 1]
    e0 = np.sum(np.asarray(cube.faces) * C._solid_angles_np(16)[..., None], axis=(0, 1, 2))
    for lv in mip.levels:
        e = np.sum(np.asarray(lv.faces) * C._solid_angles_np(lv.size)[..., None], axis=(0, 1, 2))
        np.testing.assert_allclose(e, e0, rtol=1e-5)
    d = jnp.asarray(np.random.default_rng(10).normal(size=(50, 3)), jnp.float32)
    for k in range(5):
        np.testing.assert_allclose(C.lookup_lod(mip, d, float(k)), C.lookup_cube(mip.levels[k], d), atol=1e-5)
    half = C.lookup_lod(mip, d, 1.25)
    ref = 0.75 * C.lookup_cube(mip.levels[1], d) + 0.25 * C.lookup_cube(mip.levels[2], d)
    np.testing.assert_allclose(half, ref, atol=1e-5)
    # per-direction lod, clamped beyond the chain
    lods = jnp.linspace(-1.0, 6.0, 50)
    per = C.lookup_lod(mip, d, lods)
    np.testing.assert_allclose(per[0], C.lookup_cube(mip.levels[0], d[:1])[0], atol=1e-5)
    np.testing.assert_allclose(per[-1], C.lookup_cube(mip.levels[4], d[-1:])[0], atol=1e-5)


def test_downsample_is_solid_angle_weighted_mean():
    cube = _random_cube(4, seed=11)
    w = C._solid_angles_np(4)
    f = np.asarray(cube.faces)
    ref = (f[2, 0:2, 2:4] * w[2, 0:2, 2:4, None]).sum((0, 1)) / w[2, 0:2, 2:4].sum()
    np.testing.assert_allclose(np.asarray(C.downsample_cube(cube).faces[2, 0, 1]), ref, rtol=1e-6)


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        CubeMap(jnp.zeros((6, 4, 5, 3)))
    with pytest.raises(ValueError):
        CubeMap(jnp.zeros((5, 4, 4, 3)))
    with pytest.raises(ValueError):
        C.lookup_cube(_random_cube(2), jnp.ones((1, 3)), "cubic")


def test_jit_and_vmap():
    cube = _random_cube(8)
    d = jnp.asarray(np.random.default_rng(12).normal(size=(4, 10, 3)), jnp.float32)
    ref = C.lookup_cube(cube, d)
    np.testing.assert_allclose(jax.jit(C.lookup_cube)(cube, d), ref, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda x: C.lookup_cube(cube, x))(d), ref, atol=1e-6)


def test_forward_mode_jvp_matches_reverse_mode():
    cube = _random_cube(8, seed=13)
    d = C.face_st_to_dir(jnp.array([1, 4]), jnp.array([3, 5]) / 8.0, jnp.array([2, 6]) / 8.0)
    td = jnp.asarray(np.random.default_rng(14).normal(size=d.shape), jnp.float32)
    tf = jnp.asarray(np.random.default_rng(15).normal(size=cube.faces.shape), jnp.float32)
    f = lambda faces, dirs: C.lookup_cube(CubeMap(faces), dirs)
    _, jv = jax.jvp(f, (cube.faces, d), (tf, td))
    _, vjp = jax.vjp(f, cube.faces, d)
    w = jnp.ones_like(jv)
    gf, gd = vjp(w)
    np.testing.assert_allclose(float(jnp.sum(jv)), float(jnp.vdot(gf, tf) + jnp.vdot(gd, td)), rtol=1e-4)


def test_padded_cube_lookup_equals_cube_lookup_and_gradient():
    cube = _random_cube(8, seed=16)
    d = jnp.asarray(np.random.default_rng(17).normal(size=(200, 3)), jnp.float32)
    pc = C.pad_cube(cube)
    assert pc.size == 8 and pc.channels == 3
    np.testing.assert_array_equal(np.asarray(pc.faces), np.asarray(cube.faces))
    for filt in ("bilinear", "nearest"):
        np.testing.assert_allclose(C.lookup_cube(pc, d, filt), C.lookup_cube(cube, d, filt), atol=1e-7)
    g1 = jax.grad(lambda f: C.lookup_cube(CubeMap(f), d).sum())(cube.faces)
    g2 = jax.grad(lambda f: C.lookup_cube(C.pad_cube(CubeMap(f)), d).sum())(cube.faces)
    np.testing.assert_allclose(g1, g2, atol=1e-6)


@pytest.mark.parametrize("size", [1, 2, 3, 5, 8])
def test_padded_faces_by_slices_equals_the_padding_tables(size):
    # padded_faces assembles the border from the neighbours' edge rows and columns; the
    # padding tables (_pad_tables, a gather per padded texel) are the definition.
    faces = np.random.default_rng(size).normal(size=(6, size, size, 2))
    got = np.asarray(C.padded_faces(jnp.asarray(faces, jnp.float32)), np.float64)
    want = np_padded_faces64(faces).reshape(6, size + 2, size + 2, 2)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_padded_faces_program_holds_no_index_table():
    # A gather with a constant index table would put 6 (S + 2)^2 indices (1 MB at face 256)
    # into every program that pads a cube.
    faces = jax.ShapeDtypeStruct((6, 256, 256, 3), jnp.float32)
    text = jax.jit(C.padded_faces).lower(faces).as_text()
    assert len(text) < 100_000, len(text)


def test_mipmap_program_holds_one_quarter_face_of_weights():
    # The solid-angle weights of the 2x2 reduction enter as a quarter of one face, mirrored
    # (the faces share them, and each is symmetric): not six faces of constants, which at
    # face 256 would be 393k numbers (several MB of program text).
    faces = jax.ShapeDtypeStruct((6, 256, 256, 3), jnp.float32)
    text = jax.jit(lambda f: C.mipmap(CubeMap(f)).levels[-1].faces).lower(faces).as_text()
    assert len(text) < 400_000, len(text)  # measured 187 kB
    cube = _random_cube(8, seed=3)
    w = np.asarray(C.texel_solid_angles(8), np.float64)[..., None]
    want = (np.asarray(cube.faces, np.float64) * w).reshape(6, 4, 2, 4, 2, 3).sum(axis=(2, 4)) / \
        w.reshape(6, 4, 2, 4, 2, 1).sum(axis=(2, 4))
    np.testing.assert_allclose(np.asarray(C.downsample_cube(cube).faces), want, rtol=1e-6)
