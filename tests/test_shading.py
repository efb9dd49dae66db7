"""Shading: Fresnel against independent complex-arithmetic formulas, GGX sampling against its
density, the eye-space path against the world-space one, stability and gradients vs finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envmap_jax.maps.procedural as pr
from envmap_jax.errors import MaterialError
from envmap_jax.lighting.split_specular import fis_first_level
from envmap_jax.maps.convert import to_cube
from envmap_jax.maps.cubemap import CubeMap, CubeMip, mipmap, pad_mip
from envmap_jax.maps.latlong import LatLong
from envmap_jax.maps.sphere import reflect
from envmap_jax.render import camera as cam
from envmap_jax.render import geometry as geo
from envmap_jax.render import shading as sh
from envmap_jax.render.materials import parse_material


def _fresnel_complex(cos, n):
    """Unpolarised Fresnel from the complex amplitude coefficients (float64 numpy, independent)."""
    cos = np.asarray(cos, np.complex128)
    sin2 = 1 - cos**2
    cos_t = np.sqrt(1 - sin2 / n**2)
    rs = (cos - n * cos_t) / (cos + n * cos_t)
    rp = (n * cos - cos_t) / (n * cos + cos_t)
    return 0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2)


@pytest.mark.parametrize("name", ["chrome", "silver", "aluminium", "gold"])
def test_conductor_fresnel_matches_complex_formula(name):
    cos = np.linspace(0.0, 1.0, 101)
    eta, k = (np.array(sh.CONDUCTOR_PRESETS[name][x]) for x in ("eta", "k"))
    got = np.asarray(sh.fresnel_conductor(jnp.asarray(cos, jnp.float32), eta, k))
    want = np.stack([_fresnel_complex(cos, eta[c] + 1j * k[c]) for c in range(3)], -1)
    np.testing.assert_allclose(got, want, atol=2e-6)
    # Normal incidence: ((n-1)^2 + k^2) / ((n+1)^2 + k^2).
    np.testing.assert_allclose(got[-1], ((eta - 1) ** 2 + k**2) / ((eta + 1) ** 2 + k**2), rtol=1e-5)
    np.testing.assert_allclose(got[0], 1.0, atol=1e-6)


def test_dielectric_fresnel_and_schlick():
    cos = np.linspace(-1.0, 1.0, 201)
    got = np.asarray(sh.fresnel_dielectric(jnp.asarray(cos, jnp.float32), 1.5))
    want = np.where(cos >= 0, _fresnel_complex(np.abs(cos), 1.5), _fresnel_complex(np.abs(cos), 1 / 1.5))
    np.testing.assert_allclose(got, np.real(want), atol=2e-6)  # TIR inside: |r| = 1 from the formula too
    assert np.isclose(got[-1], 0.04, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sh.fresnel_conductor(jnp.asarray(cos[100:]), 1.5, 0.0)), got[100:], atol=2e-6)
    s = np.asarray(sh.fresnel_schlick(jnp.asarray([1.0, 0.5, 0.0]), 0.04))
    np.testing.assert_allclose(s, [0.04, 0.04 + 0.96 * 0.5**5, 1.0], atol=1e-7)


def test_fresnel_gradients_finite_and_match_fd():
    cos = jnp.array([0.0, 1e-8, 0.3, 0.999, 1.0])
    for fn in (lambda e: sh.fresnel_conductor(cos, e, jnp.array([0.0, 3.0, 1e-9])),
               lambda e: sh.fresnel_dielectric(cos, e)):
        g = jax.jacfwd(lambda e: fn(e).sum())(jnp.array([1.0, 1.5, 0.2]))
        assert np.all(np.isfinite(np.asarray(g)))
    f = lambda k: jnp.sum(sh.fresnel_conductor(jnp.array([0.2, 0.7]), jnp.array([1.3, 0.4, 2.0]), k))
    k0 = jnp.array([3.0, 2.0, 1.0])
    g = np.asarray(jax.grad(f)(k0))
    fd = [(f(k0.at[i].add(1e-3)) - f(k0.at[i].add(-1e-3))) / 2e-3 for i in range(3)]
    np.testing.assert_allclose(g, np.asarray(fd), rtol=5e-3)


def test_vndf_samples_have_the_visible_normal_density():
    alpha = 0.3
    v = jnp.array([np.sin(1.0), 0.0, np.cos(1.0)])
    u = jnp.asarray(sh.hammersley(1 << 16), jnp.float32)
    h = np.asarray(sh.sample_ggx_vndf(jnp.broadcast_to(v, (u.shape[0], 3)), alpha, u), np.float64)
    # Histogram of h.z against the density G1(v) max(0, v.h) D(h) / (n.v), integrated in float64.
    edges = np.linspace(0.6, 1.0, 9)
    hist = np.histogram(h[:, 2], bins=edges)[0] / h.shape[0]
    th = ((np.arange(800) + 0.5) * (np.pi / 2 / 800))[:, None]  # midpoint rule
    ph = ((np.arange(800) + 0.5) * (2 * np.pi / 800))[None, :]
    hh = np.stack(np.broadcast_arrays(np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)), -1)
    vn = np.asarray(v, np.float64)
    d = np.asarray(sh.ggx_ndf(jnp.asarray(hh[..., 2]), alpha), np.float64)
    g1 = float(sh.smith_g1(jnp.asarray(vn[2]), alpha))
    dens = g1 * np.maximum(0, hh @ vn) * d / vn[2] * np.sin(th) * (th[1, 0] - th[0, 0]) * (ph[0, 1] - ph[0, 0])
    want = [dens[(hh[..., 2] >= a) & (hh[..., 2] < b)].sum() for a, b in zip(edges[:-1], edges[1:])]
    np.testing.assert_allclose(hist, want, atol=4e-3)
    assert abs(dens.sum() - 1.0) < 1e-3  # the density integrates to one (checks D and G1 too)


def test_alpha_zero_vndf_is_the_normal():
    v = jnp.array([[0.3, -0.2, 0.93]])
    u = jnp.asarray(sh.hammersley(16), jnp.float32)
    h = sh.sample_ggx_vndf(jnp.broadcast_to(v, (16, 3)), 0.0, u)
    np.testing.assert_allclose(np.asarray(h), np.tile([0, 0, 1.0], (16, 1)), atol=1e-6)


def _gbuf(n=16):
    camera = cam.look_at((0.2, 0.3, 4.0))
    o, d = cam.generate_rays(camera, n, n, 1)
    return geo.intersect_sphere(o, d)


def _env(h=16, seed=0, sun=0.0):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0.2, 2.0, (h, 2 * h, 3)).astype(np.float32)
    if sun:
        img[h // 4, h // 2] = sun
    return LatLong(jnp.asarray(img))


def _smooth_env(h=16):
    """A smooth map (low-order function of direction), so finite differences see no texel kinks."""
    from envmap_jax.maps.latlong import texel_directions

    d = np.asarray(texel_directions(h, 2 * h), np.float64)
    img = np.stack([1.2 + 0.5 * d[..., 0] + 0.3 * d[..., 1] * d[..., 2],
                    1.0 + 0.4 * d[..., 1] - 0.2 * d[..., 0] ** 2,
                    0.8 + 0.3 * d[..., 2] + 0.2 * d[..., 0] * d[..., 1]], -1)
    return LatLong(jnp.asarray(img, jnp.float32))


def test_reference_ggx_at_roughness_zero_is_the_mirror():
    env, g = _env(), _gbuf()
    mat = parse_material("conductor:gold,0.0")
    ref = sh.shade_ggx_reference(env, g, mat, num_samples=8)
    mir = sh.shade_mirror(env, g, mat)
    m = np.asarray(g.mask)
    np.testing.assert_allclose(np.asarray(ref)[m], np.asarray(mir)[m], rtol=1e-5, atol=1e-6)


def test_reference_ggx_constant_map_gives_directional_albedo():
    # Under L = 1 a perfect-reflector GGX lobe reflects its directional albedo, which for
    # separable Smith is int D_v(h) G1(l) dh: compare with a float64 quadrature at one angle.
    env = LatLong(jnp.ones((8, 16, 3)))
    alpha = 0.5
    mu = 0.6
    v = np.array([np.sqrt(1 - mu**2), 0.0, mu])
    g = geo.GBuffer(jnp.zeros((1, 3)), jnp.array([[0.0, 0.0, 1.0]]), jnp.asarray(v[None], jnp.float32),
                    jnp.array([True]), jnp.ones(1), jnp.zeros(1, jnp.int32))
    got = float(sh.shade_ggx_reference(env, g, parse_material(f"ggx:{np.sqrt(alpha)}"), num_samples=4096)[0, 0])
    th = ((np.arange(1200) + 0.5) * (np.pi / 2 / 1200))[:, None]  # midpoint rule
    ph = ((np.arange(1200) + 0.5) * (2 * np.pi / 1200))[None, :]
    l = np.stack(np.broadcast_arrays(np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)), -1)
    h = l + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    d = np.asarray(sh.ggx_ndf(jnp.asarray(h[..., 2]), alpha), np.float64)
    lam = lambda c: (-1 + np.sqrt(1 + alpha**2 * (1 - c**2) / np.maximum(c**2, 1e-300))) / 2
    g2 = 1 / (1 + lam(mu)) / (1 + lam(l[..., 2]))
    f = d * g2 / (4 * mu)  # f * cos_l with the 1/(4 cos_v cos_l) Jacobian
    want = float((f * np.sin(th)).sum() * (th[1, 0] - th[0, 0]) * (ph[0, 1] - ph[0, 0]))
    assert abs(got - want) < 3e-3 * want


def test_irradiance_quadrature_closed_form():
    # Constant L = 1: E = pi for every normal. Sky-only (upper hemisphere) L: E = pi (1 + n_y) / 2.
    from envmap_jax.maps.latlong import texel_directions

    n = jnp.asarray(np.random.default_rng(2).normal(size=(20, 3)))
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    e = np.asarray(sh.irradiance_quadrature(LatLong(jnp.ones((64, 128, 1))), n))[..., 0]
    np.testing.assert_allclose(e, np.pi, rtol=2e-3)
    sky = (np.asarray(texel_directions(128, 256))[..., 1:2] > 0).astype(np.float32)
    e = np.asarray(sh.irradiance_quadrature(LatLong(jnp.asarray(sky)), n))[..., 0]
    np.testing.assert_allclose(e, np.pi * (1 + np.asarray(n)[:, 1]) / 2, atol=1e-2)


@pytest.mark.parametrize("ortho", [False, True])
def test_eye_space_path_equals_world_space(ortho):
    from envmap_jax.maps.sphere import rotation_matrix

    camera = (cam.orthographic((1.0, 2.0, 5.0), (0.2, 0.1, 0.0), (0, 1, 0), height=3.0) if ortho
              else cam.look_at((1.0, 2.0, 5.0), (0.2, 0.1, 0.0), (0, 1, 0), 35.0))
    m = cam.model_matrix((0.2, 0.1, -0.3), rotation_matrix(20.0, 10.0, -5.0), (1.0, 0.7, 1.3))
    o, d = cam.generate_rays(camera, 10, 10, 1)
    g = geo.intersect_sphere(o, d, (0.2, 0.1, -0.3), 0.9)
    mask = np.asarray(g.mask)
    minv = jnp.linalg.inv(m)
    p_obj = jnp.einsum("ij,...j->...i", minv[:3, :3], g.position) + minv[:3, 3]
    n_obj = jnp.einsum("ji,...j->...i", m[:3, :3], g.normal)  # normals transform by M^T
    r_eye = sh.eye_space_reflection(p_obj, n_obj, m, cam.view_matrix(camera), orthographic=ortho)
    r_eye = r_eye / jnp.linalg.norm(r_eye, axis=-1, keepdims=True)
    r_world = reflect(-g.view, g.normal)
    np.testing.assert_allclose(np.asarray(r_eye)[mask], np.asarray(r_world)[mask], atol=2e-4)


@pytest.mark.parametrize("spec", ["mirror", "chrome", "ggx:0.0", "ggx:1.0", "diffuse:0.8", "plastic:0.5,0.0"])
def test_no_nan_with_suns_grazing_rays_and_r_equals_minus_v(spec):
    env = _env(16, sun=3e5)
    # Grazing rays at the rim (n.v = 0 gives r = -v... n.v -> 0 gives r -> -v), exactly tangent rays, misses.
    o = jnp.array([[1.0, 0.0, 4.0], [1.0 - 1e-7, 0.0, 4.0], [0.0, 0.0, 4.0], [3.0, 0.0, 4.0]])
    d = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), o.shape)
    mat = parse_material(spec)
    method = "reference"

    def img(image, params):
        m = eqx_replace(mat, params)
        g = geo.intersect_sphere(o, d)
        out = sh.shade(LatLong(image), g, m, method=method, num_samples=16, irradiance_method="quadrature")
        return sh.composite(out, g, sh.background(LatLong(image), g))

    params = (mat.roughness, mat.albedo, mat.eta, mat.k)
    val, grads = jax.jit(jax.value_and_grad(lambda im, p: img(im, p).sum(), argnums=(0, 1)))(env.image, params)
    assert np.isfinite(float(val))
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))


def eqx_replace(mat, params):
    import equinox as eqx

    r, a, e, k = params
    return eqx.tree_at(lambda m: (m.roughness, m.albedo, m.eta, m.k), mat, (r, a, e, k))


@pytest.mark.slow
@pytest.mark.parametrize("spec,field", [
    ("ggx:0.4", "roughness"), ("conductor:gold,0.3", "eta"), ("conductor:gold,0.3", "k"),
    ("diffuse:0.3,0.5,0.7", "albedo"), ("plastic:0.5,0.3", "eta"),
])
def test_material_gradients_match_finite_differences(spec, field):
    import equinox as eqx

    env, g = _smooth_env(16), _gbuf(6)
    mat = parse_material(spec)
    getter = lambda m: getattr(m, field)

    @jax.jit
    def f(x):
        m = eqx.tree_at(getter, mat, x)
        return jnp.sum(sh.shade(env, g, m, method="reference", num_samples=64, irradiance_method="quadrature")
                       * g.mask[..., None])

    x0 = getter(mat)
    grad = np.asarray(jax.grad(f)(x0), np.float64)
    eps = 1e-3  # the rim pixels are strongly curved in roughness: keep the step small
    if x0.ndim == 0:
        fd = (f(x0 + eps) - f(x0 - eps)) / (2 * eps)
        np.testing.assert_allclose(grad, float(fd), rtol=2e-2)
    else:
        fd = [(f(x0.at[i].add(eps)) - f(x0.at[i].add(-eps))) / (2 * eps) for i in range(3)]
        np.testing.assert_allclose(grad, np.asarray(fd), rtol=2e-2, atol=1e-3)


def test_map_texel_gradients_match_finite_differences():
    env, g = _env(8), _gbuf(6)
    for spec in ("chrome", "ggx:0.5", "diffuse:0.7"):
        mat = parse_material(spec)
        f = jax.jit(lambda im: jnp.sum(sh.shade(LatLong(im), g, mat, method="reference", num_samples=16,
                                                irradiance_method="quadrature") * g.mask[..., None]))
        grad = np.asarray(jax.grad(f)(env.image))
        # The shading is linear in the map: every directional derivative equals its FD exactly.
        rng = np.random.default_rng(0)
        for _ in range(2):
            dirn = jnp.asarray(rng.normal(size=env.image.shape), jnp.float32)
            fd = (f(env.image + 1e-2 * dirn) - f(env.image - 1e-2 * dirn)) / 2e-2
            np.testing.assert_allclose(np.sum(grad * np.asarray(dirn)), float(fd), rtol=2e-3)


def test_bad_material_strings():
    for bad in ["velvet", "conductor:unobtainium", "diffuse:1.5", "ggx:abc", "ggx:0.1,0.2", "plastic:0.1,0.2,0.3,0.4,0.5",
                "dielectric:-1", "", "conductor:"]:
        with pytest.raises(MaterialError) as e:
            parse_material(bad)
        assert "valid" in str(e.value) or "must" in str(e.value) or "unknown" in str(e.value) or "takes" in str(e.value) \
            or "expected" in str(e.value) or "name a preset" in str(e.value) or "not a comma" in str(e.value)
    with pytest.raises(MaterialError, match="mirror"):
        parse_material("velvet")  # the message lists the valid forms


def test_material_strings_parse():
    m = parse_material("conductor:gold")
    np.testing.assert_allclose(np.asarray(m.eta), sh.CONDUCTOR_PRESETS["gold"]["eta"], rtol=1e-6)
    assert parse_material("chrome").fresnel == "conductor"
    assert float(parse_material("ggx:0.2").roughness) == pytest.approx(0.2)
    np.testing.assert_allclose(np.asarray(parse_material("diffuse:0.8,0.5,0.2").albedo), [0.8, 0.5, 0.2])
    p = parse_material("plastic:0.5,0.1")
    assert p.kind == "plastic" and float(p.roughness) == pytest.approx(0.1)
    assert parse_material("dielectric:1.5").fresnel == "dielectric"
    assert parse_material("conductor:1.2,3.4").fresnel == "conductor"


@pytest.mark.parametrize("roughness,samples,base", [(0.3, 128, 512), (0.6, 64, 64), (0.9, 64, 64)])
def test_fis_reads_no_level_finer_than_the_first_kept(roughness, samples, base):
    # prefilter_split keeps the residual's chain from fis_first_level on: filtered
    # importance sampling of the trimmed chain must equal that of the whole chain, down to
    # grazing views (where the sample density, and so the finest level read, is highest).
    # white noise: every level differs from the next
    faces = np.random.default_rng(4).uniform(0.5, 1.5, size=(6, base, base, 3))
    chain = mipmap(CubeMap(jnp.asarray(faces, jnp.float32)))
    first = fis_first_level(roughness, samples, base)
    assert first >= 1  # these roughnesses do drop levels
    rng = np.random.default_rng(3)
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    v = rng.normal(size=(2000, 3))
    v -= np.sum(v * n, -1, keepdims=True) * n
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    cos = np.linspace(1e-3, 1.0, 2000)[:, None]  # n.v from grazing to head-on
    v = cos * n + np.sqrt(1.0 - cos**2) * v
    gbuf = geo.GBuffer(jnp.zeros((2000, 3)), jnp.asarray(n, jnp.float32), jnp.asarray(v, jnp.float32),
                       jnp.ones((2000,), bool), jnp.ones((2000,)), jnp.zeros((2000,), jnp.int32))
    mat = parse_material(f"ggx:{roughness}")
    full = sh.shade_ggx_fis(chain, gbuf, mat, samples)
    trimmed = sh.shade_ggx_fis(pad_mip(CubeMip(chain.levels[first:])), gbuf, mat, samples)
    np.testing.assert_allclose(np.asarray(trimmed), np.asarray(full), rtol=1e-5, atol=1e-6 * float(np.max(full)))
    # and one more level dropped would change it
    coarser = sh.shade_ggx_fis(pad_mip(CubeMip(chain.levels[first + 1:])), gbuf, mat, samples)
    assert float(np.max(np.abs(np.asarray(coarser) - np.asarray(full)))) > 1e-3 * float(np.max(full))


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
def test_sobol02_runs_are_nets(m):
    # Each run of 2^m consecutive points (starting at a multiple of 2^m) has exactly one point
    # in every elementary interval [a 2^-i, (a + 1) 2^-i) x [b 2^-(m-i), (b + 1) 2^-(m-i)).
    pts = sh.sobol02(4 << m)
    for run in pts.reshape(4, 1 << m, 2):
        for i in range(m + 1):
            cells = (np.floor(run[:, 0] * 2**i) * 2 ** (m - i) + np.floor(run[:, 1] * 2 ** (m - i))).astype(int)
            assert sorted(cells) == list(range(1 << m)), (m, i)


def test_fis_sub_pixel_samples_share_one_point_set():
    # Four sub-pixel points of N / 2 samples each, runs of one Sobol set with one shift,
    # against one point of N Hammersley samples (half the work per point): as close to the
    # reference (8192 samples, no filtering) on average. Measured mean relative error:
    # r = 0.3: 1.3 % vs 2.0 %; r = 0.6: 2.1 % vs 2.5 %.
    cube = to_cube(pr.procedural_sky(32, "latlong", sky=pr.default_sky(sun_radiance=1.0)), 32)
    chain = pad_mip(mipmap(cube))
    num = 500
    rng = np.random.default_rng(0)
    n = rng.normal(size=(num, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    v = rng.normal(size=(num, 3))
    v -= np.sum(v * n, -1, keepdims=True) * n
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    cos = np.linspace(0.05, 1.0, num)[:, None]
    v = cos * n + np.sqrt(1.0 - cos**2) * v
    gbuf = geo.GBuffer(jnp.zeros((num, 3)), jnp.asarray(n, jnp.float32), jnp.asarray(v, jnp.float32),
                       jnp.ones((num,), bool), jnp.ones((num,)), jnp.zeros((num,), jnp.int32))
    key = jax.random.PRNGKey(5)
    for roughness in (0.3, 0.6):
        mat = parse_material(f"ggx:{roughness}")
        ref = np.asarray(sh.shade_ggx_reference(cube, gbuf, mat, num_samples=8192), np.float64)
        one = np.asarray(sh.shade_ggx_fis(chain, gbuf, mat, 64), np.float64)
        four = np.mean([np.asarray(sh.shade_ggx_fis(chain, gbuf, mat, 64, sh.PixelSamples(key, key, jnp.asarray(j), 4)),
                                   np.float64) for j in range(4)], axis=0)
        err_one = float(np.mean(np.abs(one - ref) / ref))
        err_four = float(np.mean(np.abs(four - ref) / ref))
        assert err_four <= err_one and err_four < 0.03, (roughness, err_four, err_one)
