"""Property-based tests of the maps stage (issue 14): lookups and their gradients on random
directions, the hard ones included (+-0, denormals, exact cube edges and corners, the
lat-long poles and seam, tiny and huge lengths), against float64 references; conversions
on random maps and layouts (energy kept, smooth maps round-trip).

Bounded for CI: fixed array shapes (one compile per function), few examples, derandomized.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from envmap_jax.maps import Angular, CubeMap, LatLong, MirrorBall, lookup, to_angular, to_cube, to_latlong, to_mirrorball
from envmap_jax.maps.cubemap import texel_solid_angles as cube_omega
from envmap_jax.maps.latlong import texel_solid_angles as ll_omega

from helpers import np_cube_bilinear64, np_face_st, np_latlong_bilinear64, np_padded_faces64

FUZZ = settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
N_DIRS = 32  # directions per example (fixed: one compile)
S, H = 8, 8  # cube face size, lat-long height (width 2H)

# Components as float32 bit patterns: denormals cannot be made by arithmetic here (JAX
# turns on flush-to-zero for the process), so they are written as bits.
_SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, -0.5, 1e-30, 1e-20, 1e20, 3e38, -3e38, 1.1754944e-38]
_SPECIAL_BITS = [int(np.float32(x).view(np.uint32)) for x in _SPECIAL] + [0x000116C2, 0x800116C2, 0x00000001]
_comp_bits = st.one_of(st.sampled_from(_SPECIAL_BITS),
                       st.floats(-1.0, 1.0, width=32).map(lambda f: int(np.float32(f).view(np.uint32))))


def _hard_dirs():
    """Directions on cube edges and corners (|x| = |y| (= |z|)), poles and the seam."""
    out = []
    for signs in itertools.product((1.0, -1.0), repeat=3):
        out.append(signs)  # corners
    for a, b in itertools.combinations(range(3), 2):
        for sa, sb in itertools.product((1.0, -1.0), repeat=2):
            for t in (0.0, -0.0, 0.37):
                p = [t, t, t]
                p[a], p[b] = sa, sb
                out.append(p)  # edges
    out += [(0, 1, 0), (0, -1, 0), (0, 1e-30, 0), (0, 1, -0.0), (-0.0, -1, 0.0), (1e-8, 1, 0),  # poles
            (0, 0.3, 1), (-0.0, 0.3, 1), (1e-7, -0.2, 1), (-1e-7, 0.1, 1)]  # the seam (u = 0 at -z... +z)
    return np.asarray(out, np.float32)


HARD = _hard_dirs()
dir_batches = st.one_of(
    st.lists(_comp_bits, min_size=3 * N_DIRS, max_size=3 * N_DIRS).map(
        lambda b: np.asarray(b, np.uint32).view(np.float32).reshape(N_DIRS, 3)),
    st.integers(0, len(HARD) - N_DIRS).map(lambda i: HARD[i:i + N_DIRS]),
    hnp.arrays(np.float32, (N_DIRS, 3), elements=st.floats(-1, 1, width=32)).map(
        lambda a: a * np.float32(10.0) ** np.arange(-30, 34, 2, dtype=np.float32)[:, None]),
)


def _maps(seed):
    rng = np.random.default_rng(seed)
    faces = rng.uniform(0.0, 3.0, (6, S, S, 3)).astype(np.float32)
    img = rng.uniform(0.0, 3.0, (H, 2 * H, 3)).astype(np.float32)
    return faces, img


def _ftz(d):
    """float32 denormals flushed to zero, as XLA's CPU backend does (read from the bits)."""
    d = np.asarray(d, np.float32).copy()
    exponent = (d.view(np.uint32) >> 23) & 0xFF
    d[exponent == 0] = 0.0
    return d


@functools.lru_cache(maxsize=None)
def _jitted():
    def vals_grads(env, dirs, cot):
        val, vjp = jax.vjp(lambda e, d: lookup(e, d), env, dirs)
        g_env, g_dirs = vjp(cot)
        return val, g_env, g_dirs

    return jax.jit(vals_grads)


@FUZZ
@given(dirs=dir_batches, seed=st.integers(0, 3))
def test_lookups_are_finite_and_match_float64(dirs, seed):
    faces, img = _maps(seed)
    cot = jnp.ones((N_DIRS, 3), jnp.float32)
    d64 = _ftz(dirs).astype(np.float64)
    nonzero = np.any(d64 != 0, axis=-1)
    n = np.linalg.norm(d64, axis=-1, keepdims=True)
    unit = np.where(nonzero[:, None], d64 / np.where(n > 0, n, 1.0), 1.0)  # inf-free for huge components
    for env in (CubeMap(jnp.asarray(faces)), LatLong(jnp.asarray(img)), MirrorBall(jnp.asarray(faces[0])),
                Angular(jnp.asarray(faces[1]))):
        val, g_env, g_dirs = _jitted()(env, jnp.asarray(dirs), cot)
        assert np.all(np.isfinite(np.asarray(val)))
        assert np.all(np.isfinite(np.asarray(g_dirs)))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g_env))
        # The map gradient of a bilinear lookup is a partition of unity per direction (the
        # seamless border and the pole rows are means of texels, so they keep it).
        total = float(sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(g_env)))
        assert total == pytest.approx(3.0 * N_DIRS, rel=1e-5)
        if isinstance(env, CubeMap):
            face, s, t = np_face_st(unit)
            ref = np_cube_bilinear64(np_padded_faces64(faces), S, face, s, t)
        elif isinstance(env, LatLong):
            ref = np_latlong_bilinear64(img.astype(np.float64), unit)
        else:
            continue
        # float32 direction maths moves (s, t) by ~1e-7; the maps' slope is <= 3 per texel
        # (8 texels a face): 1e-4 absolute (measured 1.2e-6).
        np.testing.assert_allclose(np.asarray(val)[nonzero], ref[nonzero], atol=1e-4)


def _generic_dirs(rng, n):
    """Random directions away from texel boundaries, cube edges and the poles (where the
    lookup has kinks and central differences do not measure the one-sided derivative)."""
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    face, s, t = np_face_st(d)
    frac = lambda x: np.abs((x * S + 0.5) % 1.0 - 0.5)  # noqa: E731  distance to a texel-grid line
    v = np.arccos(np.clip(d[:, 1], -1, 1)) / np.pi
    u = (np.arctan2(d[:, 0], -d[:, 2]) / (2 * np.pi)) % 1.0
    ok = (frac(s) > 0.02) & (frac(t) > 0.02) & (np.abs((u * 2 * H) % 1.0 - 0.5) < 0.48) & \
         (np.abs((v * H) % 1.0 - 0.5) < 0.48) & (v > 1.0 / H) & (v < 1 - 1.0 / H)
    d = d[ok]
    return d[:n] if len(d) >= n else _generic_dirs(rng, n)  # a fixed count: one compile


@functools.lru_cache(maxsize=None)
def _dir_grad():
    return jax.jit(jax.vmap(jax.grad(lambda env, q, c: lookup(env, q) @ c, argnums=1), in_axes=(None, 0, None)))


@FUZZ
@given(seed=st.integers(0, 2**31 - 1), log_scale=st.integers(-30, 30))
def test_direction_gradients_match_float64_central_differences(seed, log_scale):
    rng = np.random.default_rng(seed)
    faces, img = _maps(seed % 4)
    d = _generic_dirs(rng, 8)
    c = rng.normal(size=3)
    scale = 10.0 ** log_scale
    cube, ll = CubeMap(jnp.asarray(faces)), LatLong(jnp.asarray(img))
    padded = np_padded_faces64(faces)
    refs = {
        "cube": (cube, lambda q: np_cube_bilinear64(padded, S, *np_face_st(q)) @ c),
        "latlong": (ll, lambda q: np_latlong_bilinear64(img.astype(np.float64), q) @ c),
    }
    for name, (env, f64) in refs.items():
        g = np.asarray(_dir_grad()(env, jnp.asarray(d * scale, jnp.float32), jnp.asarray(c, jnp.float32)),
                       np.float64) * scale
        h = 1e-7
        fd = np.stack([(f64(d + h * e) - f64(d - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
        assert np.all(np.isfinite(g)), name
        # grad(c d) = grad(d) / c for the scale-invariant lookup; float32 against float64
        # differences: 1e-3 of the largest slope (measured 1.1e-6).
        np.testing.assert_allclose(g, fd, atol=1e-3 * np.abs(fd).max() + 1e-4, err_msg=name)


def _smooth_field(rng):
    """A random quadratic radiance field L(w) = a + B w + w^T C w, positive, 3 channels."""
    a = rng.uniform(2.0, 3.0, 3)
    b = rng.uniform(-0.5, 0.5, (3, 3))
    cm = rng.uniform(-0.3, 0.3, (3, 3, 3))
    return lambda w: a + w @ b + np.einsum("...i,cij,...j->...c", w, cm, w)


def _as(kind, field, n):
    from envmap_jax.maps.cubemap import _texel_grid_np
    from envmap_jax.maps.latlong import _texel_grid_np as ll_grid

    if kind == "cube":
        return CubeMap(jnp.asarray(field(_texel_grid_np(n)), jnp.float32))
    return LatLong(jnp.asarray(field(ll_grid(n, 2 * n)), jnp.float32))


def _energy(env):
    """Sum of texel values times their exact solid angles (float64)."""
    if isinstance(env, CubeMap):
        return np.einsum("fij,fijc->c", np.asarray(cube_omega(env.size), np.float64), np.asarray(env.faces, np.float64))
    return np.einsum("ij,ijc->c", np.asarray(ll_omega(env.height, env.width), np.float64), np.asarray(env.image, np.float64))


def _interpolant_energy(env, fine=64):
    """Integral of the map's bilinear interpolant (its lookup) over the sphere, in float64:
    midpoint rule on a fine cube grid with exact sub-texel solid angles."""
    from envmap_jax.maps.cubemap import solid_angles64, texel_grid64

    d = texel_grid64(fine).reshape(-1, 3)
    if isinstance(env, CubeMap):
        faces = np.asarray(env.faces)
        vals = np_cube_bilinear64(np_padded_faces64(faces), faces.shape[1], *np_face_st(d))
    else:
        vals = np_latlong_bilinear64(np.asarray(env.image, np.float64), d)
    return np.einsum("t,tc->c", solid_angles64(fine).reshape(-1), vals)


@FUZZ
@given(seed=st.integers(0, 2**31 - 1), src=st.sampled_from(["cube", "latlong"]),
       dst=st.sampled_from(["cube", "latlong"]), noisy=st.booleans())
def test_conversions_keep_energy(seed, src, dst, noisy):
    rng = np.random.default_rng(seed)
    field = _smooth_field(rng)
    env = _as(src, field, 8)
    if noisy:  # texel noise and a one-texel sun: the hardest case for energy
        leaf = env.faces if src == "cube" else env.image
        arr = np.asarray(leaf) * rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32)
        arr.reshape(-1, 3)[rng.integers(arr.size // 3)] = 1e3
        env = CubeMap(jnp.asarray(arr)) if src == "cube" else LatLong(jnp.asarray(arr))
    out = to_cube(env, 6) if dst == "cube" else to_latlong(env, 6)
    # The conversion keeps the integral of the source's interpolant up to its sub-sample
    # quadrature (measured <= 2.6e-3 with a one-texel sun of 1e3 on 8-texel maps, <= 2e-5
    # on smooth ones).
    np.testing.assert_allclose(_energy(out), _interpolant_energy(env), rtol=(1e-2 if noisy else 2e-4))
    if not noisy:
        # On smooth maps the interpolant's integral is the texel sum's (measured <= 7e-4).
        # (Not with a sun: near a lat-long pole the lookup blends toward the row mean, so a
        # sun in the first row of an 8-row map loses up to ~3 % of its texel-sum energy.)
        np.testing.assert_allclose(_energy(out), _energy(env), rtol=5e-3)


@FUZZ
@given(seed=st.integers(0, 2**31 - 1), via=st.sampled_from(["cube", "latlong", "mirrorball", "angular"]))
def test_smooth_maps_round_trip_through_every_layout(seed, via):
    rng = np.random.default_rng(seed)
    field = _smooth_field(rng)
    src = _as("latlong", field, 16)
    mid = {"cube": lambda e: to_cube(e, 16), "latlong": lambda e: to_latlong(e, 24),
           "mirrorball": lambda e: to_mirrorball(e, 64), "angular": lambda e: to_angular(e, 64)}[via](src)
    back = to_latlong(mid, 16)
    ref = np.asarray(src.image, np.float64)
    err = np.abs(np.asarray(back.image, np.float64) - ref) / np.abs(ref)
    # Near -Z (the rim) a probe pixel spans the most solid angle: a mirror ball of 64 px
    # has under one pixel of radial resolution within ~30 deg of -Z. The lookup reads only
    # the disc there (it used to blend in the black corners: max 0.36); measured over 20
    # seeds, max 0.087 within 30 deg of -Z (mirror ball) and 0.021 (angular), so the rim
    # has its own bound and the tighter one holds away from it (45 / 12 deg).
    from envmap_jax.maps.latlong import _texel_grid_np as ll_grid

    cos_from_minus_z = -ll_grid(16, 32)[..., 2]
    keep = {"mirrorball": cos_from_minus_z < np.cos(np.radians(45)),
            "angular": cos_from_minus_z < np.cos(np.radians(12))}.get(via, np.ones(cos_from_minus_z.shape, bool))
    # Two bilinear resamplings of a quadratic field: measured mean <= 7.4e-3 (mirror ball,
    # all texels), max <= 2.2e-2 away from the rim.
    assert err.mean() < 1.5e-2, err.mean()
    assert err[keep].max() < 4e-2, err[keep].max()
    assert err.max() < {"mirrorball": 0.15, "angular": 4e-2}.get(via, 4e-2), err.max()
