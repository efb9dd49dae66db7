"""Real spherical harmonics: closed forms, scipy, orthonormality by quadrature, rotation,
windows, float32 accuracy of projections with a 3e5 sun.

References are independent of envmap_jax.lighting: explicit polynomials of Ramamoorthi &
Hanrahan / three.js, scipy.special complex harmonics, Fibonacci quadrature in float64,
float64 numpy sums.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest
from scipy import special

from envmap_jax.lighting import (
    apply_sh_window,
    clamped_cosine_sh,
    sh_eval,
    sh_project,
    sh_reconstruct,
    sh_rotate,
    sh_rotation_matrix,
    sh_window,
)
from envmap_jax.maps import CubeMap, LatLong
from envmap_jax.maps import cubemap as cm
from envmap_jax.maps import latlong as ll
from envmap_jax.maps.sphere import fibonacci_sphere, rotation_matrix


def _closed_form_order2(d):
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack(
        [
            0.282095 * np.ones_like(x),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3 * z * z - 1),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=-1,
    )


def test_order2_matches_published_polynomials():
    d = fibonacci_sphere(500)
    got = np.asarray(sh_eval(2, jnp.asarray(d, jnp.float32)))
    np.testing.assert_allclose(got, _closed_form_order2(d), atol=2e-6)


def test_high_order_matches_scipy():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta = np.arccos(d[:, 2])
    phi = np.arctan2(d[:, 1], d[:, 0])
    order = 14
    with jax.enable_x64(True):
        got = np.asarray(sh_eval(order, jnp.asarray(d)))
    for l in range(order + 1):
        for m in range(-l, l + 1):
            # scipy's complex Y_l^m carries the Condon-Shortley phase (-1)^m; ours does not.
            yc = special.sph_harm_y(l, abs(m), theta, phi)
            if m == 0:
                ref = yc.real
            elif m > 0:
                ref = np.sqrt(2) * (-1) ** m * yc.real
            else:
                ref = np.sqrt(2) * (-1) ** m * yc.imag
            np.testing.assert_allclose(got[:, l * l + l + m], ref, atol=1e-10, err_msg=f"l={l} m={m}")


def test_orthonormal_by_quadrature():
    n = 200_000
    d = fibonacci_sphere(n)
    with jax.enable_x64(True):
        y = np.asarray(sh_eval(10, jnp.asarray(d)))
    gram = y.T @ y * (4 * np.pi / n)
    assert np.abs(gram - np.eye(gram.shape[0])).max() < 2e-5


def test_finite_everywhere_including_poles_and_zero():
    dirs = jnp.array([[0, 0, 1.0], [0, 0, -1.0], [0, 1.0, 0], [0, 0, 0], [1, 1, 1.0]])
    y = sh_eval(12, dirs)
    g = jax.jacfwd(lambda v: sh_eval(12, v).sum())(dirs)
    assert np.isfinite(np.asarray(y)).all() and np.isfinite(np.asarray(g)).all()


def test_rotation_identity_pointwise():
    rng = np.random.default_rng(1)
    order = 6
    c = jnp.asarray(rng.normal(size=((order + 1) ** 2, 2)), jnp.float32)
    r = rotation_matrix(37.0, -21.0, 64.0)
    w = jnp.asarray(fibonacci_sphere(200), jnp.float32)
    lhs = sh_reconstruct(sh_rotate(c, r), w @ r.T)
    rhs = sh_reconstruct(c, w)
    np.testing.assert_allclose(np.asarray(lhs), np.asarray(rhs), atol=2e-4)
    d = np.asarray(sh_rotation_matrix(order, r))
    np.testing.assert_allclose(d @ d.T, np.eye(d.shape[0]), atol=2e-5)


def _smooth_field(w):
    a = np.array([0.3, 0.8, -0.5]) / np.linalg.norm([0.3, 0.8, -0.5])
    return np.stack([np.exp(2.0 * w @ a), 1.0 + w[..., 0] * w[..., 2] ** 2], axis=-1)


def test_rotate_map_then_project_equals_project_then_rotate():
    size = 48
    dirs = cm.texel_grid64(size)
    r = np.asarray(rotation_matrix(50.0, 20.0, -35.0), np.float64)
    base = CubeMap(jnp.asarray(_smooth_field(dirs), jnp.float32))
    # The rotated map L'(w) = L(R^T w), evaluated analytically at the texel centres.
    rotated = CubeMap(jnp.asarray(_smooth_field(dirs @ r), jnp.float32))
    order = 4
    c_then_rot = np.asarray(sh_rotate(sh_project(base, order), jnp.asarray(r, jnp.float32)))
    rot_then_c = np.asarray(sh_project(rotated, order))
    scale = np.abs(rot_then_c).max()
    assert np.abs(c_then_rot - rot_then_c).max() < 2e-3 * scale


def test_projection_of_constant_and_latlong():
    # Texels are read as their centre value times their exact solid angle, so the DC term
    # is exact and the others vanish up to the (second-order) centre-sampling error.
    for env in (CubeMap(jnp.full((6, 32, 32, 1), 2.0)), LatLong(jnp.full((64, 128, 1), 2.0))):
        c = np.asarray(sh_project(env, 3))[:, 0]
        assert abs(c[0] - 2.0 * np.sqrt(4 * np.pi)) < 1e-5 * c[0]
        assert np.abs(c[1:]).max() < 1e-3 * c[0]


def test_windows():
    order = 6
    for kind in ("hann", "lanczos"):
        w = sh_window(order, kind)
        assert w.shape == ((order + 1) ** 2,) and w[0] == 1.0
        band = w[[l * l for l in range(order + 1)]]
        assert np.all(np.diff(band) < 0) and band[-1] > 0
    np.testing.assert_allclose(sh_window(2, "hann")[[0, 1, 4]], [1.0, 0.75, 0.25])
    c = jnp.ones((9, 1))
    np.testing.assert_allclose(np.asarray(apply_sh_window(c, "hann"))[:, 0], sh_window(2, "hann"))


@pytest.mark.parametrize("order", [2, 4, 6])
def test_nonneg_window_makes_irradiance_kernel_nonnegative(order):
    w = sh_window(order, "nonneg")[[l * l for l in range(order + 1)]]
    x = np.linspace(-1, 1, 20001)
    # Kernel recomputed here from A_l = 2 pi int_0^1 x P_l(x) dx (numpy Legendre).
    a = []
    for l in range(order + 1):
        p = np.polynomial.legendre.Legendre.basis(l).convert(kind=np.polynomial.Polynomial)
        q = (p * np.polynomial.Polynomial([0, 1])).integ()
        a.append(2 * np.pi * (q(1.0) - q(0.0)))
        assert abs(a[-1] - clamped_cosine_sh(l)) < 1e-12
    k = sum((2 * l + 1) / (4 * np.pi) * a[l] * w[l] * np.polynomial.legendre.Legendre.basis(l)(x) for l in range(order + 1))
    k_plain = sum((2 * l + 1) / (4 * np.pi) * a[l] * np.polynomial.legendre.Legendre.basis(l)(x) for l in range(order + 1))
    assert k.min() >= -1e-9 * k.max()
    assert k_plain.min() < -1e-3 * k_plain.max()  # the window does something


def test_float32_projection_with_3e5_sun_matches_float64():
    size = 512
    dirs = cm.texel_grid64(size)
    omega = cm.solid_angles64(size)
    sky = np.stack([1.0 + 0.5 * dirs[..., 1], 0.8 + 0.2 * dirs[..., 0] ** 2, 0.6 + 0.1 * dirs[..., 2]], axis=-1)
    sun = np.array([0.4, 0.7, 0.3]) / np.linalg.norm([0.4, 0.7, 0.3])
    flat = sky.reshape(-1, 3)
    k = np.argsort(-(dirs.reshape(-1, 3) @ sun))[:4]
    flat[k] = 3.0e5
    faces32 = flat.reshape(6, size, size, 3).astype(np.float32)
    got = np.asarray(sh_project(CubeMap(jnp.asarray(faces32)), 2), np.float64)
    # float64 reference on the same float32 values, closed-form basis.
    basis = _closed_form_exact(dirs.reshape(-1, 3))
    ref = (basis * omega.reshape(-1, 1)).T @ faces32.reshape(-1, 3).astype(np.float64)
    scale = np.linalg.norm(ref, axis=0)
    assert np.abs(got - ref).max(axis=0).max() / scale.min() < 1e-6


def _closed_form_exact(d):
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    k0, k1 = 0.5 / np.sqrt(np.pi), 0.5 * np.sqrt(3 / np.pi)
    k2, k20, k22 = 0.5 * np.sqrt(15 / np.pi), 0.25 * np.sqrt(5 / np.pi), 0.25 * np.sqrt(15 / np.pi)
    return np.stack(
        [k0 * np.ones_like(x), k1 * y, k1 * z, k1 * x, k2 * x * y, k2 * y * z, k20 * (3 * z * z - 1), k2 * x * z, k22 * (x * x - y * y)],
        axis=-1,
    )


# --------------------------------------------------------------------------------------
# Separable projection of lat-long maps


@pytest.mark.parametrize("shape,order", [((8, 16), 2), ((16, 32), 8), ((33, 70), 5), ((64, 128), 16), ((32, 64), 32)])
def test_separable_latlong_projection_equals_the_float64_texel_sum(shape, order):
    """Row DFT + row sums + a rotation per band == sum_t L_t Y(w_t) Omega_t, to float32
    rounding, up to the highest order the rows resolve (W / 2), odd sizes included; a 3e5
    sun in a few texels."""
    from envmap_jax.lighting.sh import project_latlong, project_latlong64, sh_eval64

    h, w = shape
    rng = np.random.default_rng(order)
    img = rng.random((h, w, 3)) * np.where(rng.random((h, w, 1)) < 0.01, 3.0e5, 1.0)
    img32 = img.astype(np.float32)
    dirs, omega = ll.texel_grid64(h, w).reshape(-1, 3), ll.solid_angles64(h, w).reshape(-1)
    ref = (sh_eval64(order, dirs) * omega[:, None]).T @ img32.reshape(-1, 3).astype(np.float64)
    got = np.asarray(project_latlong(jnp.asarray(img32), order), np.float64)
    assert np.abs(got - ref).max() <= 1e-6 * np.abs(ref).max()  # measured 3.7e-8 - 1.1e-7
    assert np.abs(project_latlong64(img32, order) - ref).max() <= 1e-12 * np.abs(ref).max()
    # sh_project takes this path for lat-long maps
    assert np.array_equal(np.asarray(sh_project(LatLong(jnp.asarray(img32)), order)), np.asarray(got, np.float32))


def test_separable_projection_selected_bands_gradient_and_limits():
    from envmap_jax.lighting.sh import latlong_projection, project_latlong, sh_eval64

    h, w = 16, 32
    img = jnp.asarray(np.random.default_rng(3).random((h, w, 3)), jnp.float32)
    full = np.asarray(project_latlong(img, 6))
    part = np.asarray(project_latlong(img, 6, (0, 2, 6)))
    keep = latlong_projection(h, w, 6, (0, 2, 6)).coeffs
    assert np.array_equal(keep, np.r_[0, np.arange(4, 9), np.arange(36, 49)])
    assert np.allclose(part, full[keep], rtol=0, atol=1e-6 * np.abs(full).max())
    # linear: the gradient of one coefficient is its weight Y_k(w_t) Omega_t
    g = np.asarray(jax.grad(lambda im: project_latlong(im, 4)[7, 1])(img))
    dirs, omega = ll.texel_grid64(h, w), ll.solid_angles64(h, w)
    want = sh_eval64(4, dirs)[..., 7] * omega
    assert np.abs(g[..., 1] - want).max() <= 1e-6 * np.abs(want).max() and not g[..., 0].any()
    with pytest.raises(ValueError, match="at least 34 texels wide"):
        project_latlong(img, 17)


@pytest.mark.parametrize("order", [9, 16, 32])
def test_high_orders_loop_over_bands_and_match_float64(order):
    """Above order 8, ``sh_eval`` and ``sh_reconstruct`` run the recurrence as one loop over
    the bands (compile time independent of the order): the same functions, poles and the
    zero vector included; the gradient with respect to the direction matches central
    differences (float64)."""
    from envmap_jax.lighting.sh import sh_eval64

    d = np.concatenate([fibonacci_sphere(400), [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 0, 0]]])
    unit = d.copy()
    unit[-1] = [0, 0, 1]  # the zero vector reads as +Z (sh_eval's contract)
    ref = sh_eval64(order, unit)
    with jax.enable_x64(True):
        got = np.asarray(sh_eval(order, jnp.asarray(d)))
        assert np.abs(got - ref).max() <= 1e-12 * np.abs(ref).max()
        c = np.random.default_rng(order).normal(size=((order + 1) ** 2, 2))
        rec = np.asarray(sh_reconstruct(jnp.asarray(c), jnp.asarray(d)))
        assert np.abs(rec - ref @ c).max() <= 1e-12 * np.abs(ref @ c).max()
        f = lambda v: sh_reconstruct(jnp.asarray(c), v)[..., 0]  # noqa: E731
        v0 = jnp.asarray([0.3, -0.5, 0.8])
        g = np.asarray(jax.grad(f)(v0))
        eps = 1e-6
        fd = [(float(f(v0.at[i].add(eps))) - float(f(v0.at[i].add(-eps)))) / (2 * eps) for i in range(3)]
        assert np.allclose(g, fd, rtol=1e-6, atol=1e-8 * np.abs(g).max())
    got32 = np.asarray(sh_eval(order, jnp.asarray(d, jnp.float32)))
    assert np.abs(got32 - ref).max() <= 1e-5 * np.abs(ref).max()
    assert np.isfinite(got32).all()
