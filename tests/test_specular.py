"""GGX prefiltering and the split-sum table against float64 brute-force integrals written
here from the definitions (alpha = roughness^2, n = v = r for the prefilter)."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import envmap_jax.lighting as lt
from envmap_jax.lighting import specular as sp  # names not (yet) re-exported by the package
from envmap_jax.maps import CubeMap, procedural_sky
from envmap_jax.maps import cubemap as cm
from envmap_jax.maps.procedural import default_sky


def _brute_prefilter(faces, r_dir, roughness, weight="smith"):
    size = faces.shape[1]
    w = cm.texel_grid64(size).reshape(-1, 3)
    om = cm.solid_angles64(size).reshape(-1)
    a2 = roughness**4
    h = w + r_dir
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    nh = h @ r_dir
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    nl = np.maximum(w @ r_dir, 0)
    # The lobe at n = v = r: D G1(l) (Smith, the BRDF's own) or Karis' D (n.l).
    g1 = 2 * nl / (nl + np.sqrt(a2 + (1 - a2) * nl * nl) + 1e-300)
    wt = d * (g1 if weight == "smith" else nl) * om
    return (faces.reshape(-1, faces.shape[-1]).astype(np.float64) * wt[:, None]).sum(0) / wt.sum()


@pytest.fixture(scope="module")
def lamp_sky():
    # The procedural scene without its sun (a 0.27-degree 1e5 sun needs far more samples
    # than a test can afford); sky, ground and three lamps of 4-9 degrees remain.
    sky = default_sky()
    sky = type(sky)(sky.zenith, sky.horizon, sky.ground, sky.lights[1:])
    return procedural_sky(32, sky=sky)


@pytest.mark.slow
def test_prefilter_matches_bruteforce_lobe_integral(lamp_sky):
    mip = lt.prefilter_ggx(lamp_sky, roughness=[0.0, 0.4, 0.7, 1.0], samples=512)
    assert mip.roughness == (0.0, 0.4, 0.7, 1.0) and [lv.size for lv in mip.levels] == [32, 16, 8, 4]
    np.testing.assert_array_equal(np.asarray(mip.levels[0].faces), np.asarray(lamp_sky.faces))
    faces = np.asarray(lamp_sky.faces)
    rng = np.random.default_rng(3)
    for k, r in enumerate(mip.roughness[1:], start=1):
        got = np.asarray(lt.roughness_to_lod(mip, r))
        assert abs(float(got) - k) < 1e-6
        # Compare at the level's texel centres (between them bilinear interpolation of a
        # 4x4 face adds its own error, a resolution choice).
        size = mip.levels[k].size
        centres = cm.texel_grid64(size).reshape(-1, 3)
        pick = rng.choice(centres.shape[0], 8, replace=False)
        vals = np.asarray(mip.levels[k].faces).reshape(-1, 3)[pick]
        ref = np.array([_brute_prefilter(faces, d, r) for d in centres[pick]])
        rel = np.abs(vals / ref - 1)
        assert rel.max() < 0.03 and rel.mean() < 0.012, (r, rel.max(), rel.mean())


def test_split_sum_levels_keep_resolution_and_equal_size_levels_look_up():
    rough, sizes = sp.split_sum_levels(64)
    assert len(rough) == 17 and rough[0] == 0.0 and rough[-1] == 1.0
    assert sizes[0] == 64 and all(b <= a for a, b in zip(sizes, sizes[1:]))
    # r = 0.3 (lobe half width ~6.7 deg) keeps the full 64^2 faces, >= 4 texels per half width.
    k = rough.index(0.3125)
    assert sizes[k] == 64 and (np.pi / 2 / sizes[k]) * 4 <= sp.lobe_width(0.3125) * 1.0001
    sky = procedural_sky(16)
    mip = lt.prefilter_ggx(sky, roughness=[0.0, 0.2, 0.4, 1.0], sizes=[16, 16, 8, 8], samples=64)
    assert [lv.size for lv in mip.levels] == [16, 16, 8, 8]
    d = jnp.asarray(np.random.default_rng(1).normal(size=(50, 3)), jnp.float32)
    # Between two levels of equal size the lookup is the blend of the two levels' bilinear lookups.
    table = lt.split_sum_table(8, samples=64)
    got = lt.ggx_split_sum(mip, table, d, d, 0.1, 1.0)
    ab = np.asarray(lt.split_sum_lookup(table, 1.0, 0.1)).sum()
    want = 0.5 * (cm.lookup_cube(mip.levels[0], d) + cm.lookup_cube(mip.levels[1], d)) * ab
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=2e-5, atol=1e-6)
    with pytest.raises(ValueError):
        lt.prefilter_ggx(sky, roughness=[0.0, 0.5], sizes=[16, 12])


def _brute_conductor_dfg(nv, r, eta, k, n=600):
    """int F_conductor(v.h) D G1(v) G1(l) / (4 n.v) dl, float64 quadrature, per channel."""
    from envmap_jax.render.shading import fresnel_conductor

    a2 = r**4
    th = (np.arange(n) + 0.5) / n * np.pi / 2
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    t, p = np.meshgrid(th, ph, indexing="ij")
    l = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    v = np.array([np.sqrt(1 - nv * nv), 0, nv])
    h = l + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    nh, vh, nl = h[..., 2], h @ v, l[..., 2]
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    g1 = lambda c: 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))  # noqa: E731
    dw = np.sin(t) * (np.pi / 2 / n) * (np.pi / n)
    f = np.asarray(fresnel_conductor(jnp.asarray(vh.reshape(-1), jnp.float32), eta, k), np.float64).reshape(vh.shape + (3,))
    return (f * (d * g1(nv) * g1(nl) / (4 * nv) * dw)[..., None]).sum((0, 1))


def test_fresnel_split_sum_table_against_conductor_bruteforce():
    from envmap_jax.render.shading import conductor_preset, fresnel_conductor

    n = 16
    table = np.asarray(sp.split_sum_fresnel_table(n, nodes=33, samples=4096))
    eta, k = conductor_preset("gold")
    f_nodes = np.asarray(fresnel_conductor(sp.fresnel_nodes(33), eta, k))
    for i, j in [(8, 5), (12, 10), (3, 9), (15, 2)]:
        nv, r = (i + 0.5) / n, (j + 0.5) / n
        got = table[i, j] @ f_nodes
        want = _brute_conductor_dfg(nv, r, eta, k)
        np.testing.assert_allclose(got, want, rtol=5e-3, atol=2e-3, err_msg=str((i, j)))
    # F = 1: the weights sum to A + B of the separable-Smith scale/bias table.
    ab = np.asarray(lt.split_sum_table(n, samples=4096, geometry="separable")).sum(-1)
    np.testing.assert_allclose(table.sum(-1), ab, atol=1e-5)


def test_prefilter_is_differentiable():
    sky = procedural_sky(16)
    g = jax.grad(lambda f: lt.prefilter_ggx(CubeMap(f), roughness=[0.0, 0.5, 1.0], samples=16).levels[-1].faces.sum())(sky.faces)
    assert np.isfinite(np.asarray(g)).all() and float(jnp.sum(g)) > 0


def _brute_split_sum(nv, r, n=1200, geometry="smith"):
    a2 = r**4
    th = (np.arange(n) + 0.5) / n * np.pi / 2
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    t, p = np.meshgrid(th, ph, indexing="ij")
    l = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    v = np.array([np.sqrt(1 - nv * nv), 0, nv])
    h = l + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    nh, vh, nl = h[..., 2], h @ v, l[..., 2]
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    lam = lambda m: 0.5 * (-1 + np.sqrt(1 + a2 * (1 - m * m) / (m * m)))  # noqa: E731
    if geometry == "smith":  # height-correlated Smith (Heitz 2014)
        g = 1 / (1 + lam(nv) + lam(nl))
    else:  # Karis 2013: Schlick-Smith with k = alpha / 2
        k = r * r / 2
        g = nv / (nv * (1 - k) + k) * nl / (nl * (1 - k) + k)
    f = d * g / (4 * nv)  # BRDF without Fresnel, times n.l
    dw = np.sin(t) * (np.pi / 2 / n) * (2 * np.pi / (2 * n))
    fc = (1 - vh) ** 5
    return ((1 - fc) * f * dw).sum(), (fc * f * dw).sum()


def test_split_sum_table_against_bruteforce_and_limits():
    n = 16
    table = np.asarray(lt.split_sum_table(n))
    assert table.shape == (n, n, 2)
    for i, j in [(8, 8), (12, 10), (4, 13), (15, 15), (2, 6)]:
        nv, r = (i + 0.5) / n, (j + 0.5) / n
        a, b = _brute_split_sum(nv, r)
        assert abs(table[i, j, 0] - a) < 3e-3 and abs(table[i, j, 1] - b) < 3e-3, (i, j, table[i, j], a, b)
    # Smooth limit (r -> 0): a mirror with Schlick Fresnel at the mirror direction.
    nv = (np.arange(n) + 0.5) / n
    np.testing.assert_allclose(table[:, 0, 0], 1 - (1 - nv) ** 5, atol=2e-2)
    np.testing.assert_allclose(table[:, 0, 1], (1 - nv) ** 5, atol=2e-2)
    # Karis' variant (Schlick-Smith, k = alpha / 2), as in UE4's LUT.
    k = np.asarray(lt.split_sum_table(n, geometry="schlick"))
    for i, j in [(8, 8), (15, 15), (3, 12)]:
        a, b = _brute_split_sum((i + 0.5) / n, (j + 0.5) / n, geometry="schlick")
        assert abs(k[i, j, 0] - a) < 3e-3 and abs(k[i, j, 1] - b) < 3e-3, (i, j, k[i, j], a, b)


def test_ggx_split_sum_mirror_limit_and_grazing():
    sky = procedural_sky(16)
    mip = lt.prefilter_ggx(sky, roughness=[0.0, 0.5, 1.0], samples=16)
    table = lt.split_sum_table(16, samples=256)
    n = jnp.asarray([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    v = jnp.asarray([[0.0, 0.6, 0.8], [0.0, 1e-7, 1.0]])
    spec = lt.ggx_split_sum(mip, table, n, v, 0.0, 1.0)
    r = 2 * 0.6 * np.array([0, 1, 0]) - np.array([0, 0.6, 0.8])
    mirror = np.asarray(cm.lookup_cube(sky, jnp.asarray(r[None], jnp.float32)))[0]
    ab = np.asarray(lt.split_sum_lookup(table, 0.6, 0.0))
    np.testing.assert_allclose(np.asarray(spec)[0], mirror * ab.sum(), rtol=1e-5)
    g = jax.grad(lambda vv: lt.ggx_split_sum(mip, table, n, vv, 0.3, 0.04).sum())(v)
    assert np.isfinite(np.asarray(spec)).all() and np.isfinite(np.asarray(g)).all()
