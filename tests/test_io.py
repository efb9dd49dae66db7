"""Image and environment-map I/O (envmap_jax.io).

References are independent of the code under test: files are written or read with
OpenImageIO's ImageBuf directly, the sRGB formula and the OpenGL face table are written
out here, and the OpenEXR cube orientation is checked against OpenEXR's own lat-long
file of the same scene (OrientationCube/LatLong.exr, KernerEnvCube/LatLong.exr).
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import OpenImageIO as oiio
import pytest
from hypothesis import given, settings, strategies as st

from conftest import data_path
from envmap_jax import io
from envmap_jax.errors import (
    ChannelError,
    ImageReadError,
    ImageWriteError,
    LayoutError,
    NonFiniteError,
)
from envmap_jax.maps.cubemap import CubeMap
from envmap_jax.maps.latlong import LatLong
from envmap_jax.maps.probe_maps import Angular, MirrorBall


# --------------------------------------------------------------------------------------
# Independent references


def srgb_eotf_iec(code):
    """IEC 61966-2-1 sRGB decoding, float64."""
    c = np.asarray(code, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def srgb_oetf_iec(linear):
    x = np.asarray(linear, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0) ** (1 / 2.4) - 0.055)


def gl_texel_directions(size):
    """(6, S, S, 3) unit directions of cube texel centres from the OpenGL table
    (face: ma, sc, tc): +X (x, -z, -y), -X (-x, z, -y), +Y (y, x, z), -Y (-y, x, -z),
    +Z (z, x, -y), -Z (-z, -x, -y); s = column, t = row, centres at (i + 0.5) / S."""
    c = (np.arange(size) + 0.5) / size * 2 - 1
    tc, sc = np.meshgrid(c, c, indexing="ij")
    one = np.ones_like(sc)
    faces = [
        (one, -tc, -sc),
        (-one, -tc, sc),
        (sc, one, tc),
        (sc, -one, -tc),
        (sc, -tc, one),
        (-sc, -tc, -one),
    ]
    d = np.stack([np.stack(f, axis=-1) for f in faces])
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def sample_latlong_bilinear(image, dirs):
    """float64 bilinear lookup of an OpenEXR-convention lat-long image (cell-centred):
    u = atan2(x, -z) / 2pi mod 1, v = acos(y) / pi; wraps in u, clamps in v."""
    img = np.asarray(image, np.float64)
    h, w = img.shape[:2]
    u = np.mod(np.arctan2(dirs[..., 0], -dirs[..., 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(dirs[..., 1], -1, 1)) / np.pi
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]

    def g(yy, xx):
        return img[np.clip(yy, 0, h - 1), np.mod(xx, w)]

    top = g(y0, x0) * (1 - fx) + g(y0, x0 + 1) * fx
    bot = g(y0 + 1, x0) * (1 - fx) + g(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bot * fy


def oiio_read_rgb(path, miplevel=0):
    """Pixels through ImageBuf (a different OIIO code path), channels picked by name."""
    buf = oiio.ImageBuf(str(path), 0, miplevel)
    px = buf.get_pixels(oiio.FLOAT)
    names = list(buf.spec().channelnames)
    assert not buf.has_error, buf.geterror()
    return px[..., [names.index(c) for c in "RGB"]]


def oiio_write(path, array, dtype, names=None, attrs=None):
    buf = oiio.ImageBuf(np.ascontiguousarray(array))
    if names is not None:
        spec = buf.specmod()
        spec.channelnames = tuple(names)
    for k, v in (attrs or {}).items():
        buf.specmod().attribute(k, v)
    assert buf.write(str(path), dtype), buf.geterror()


def _files(folder):
    return sorted(os.listdir(folder))


def _one_line(exc_info):
    msg = str(exc_info.value)
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def _hdr_values(rng, shape, top=3e5):
    """Log-uniform positive radiance from 1e-3 up to ``top``."""
    return np.exp(rng.uniform(np.log(1e-3), np.log(top), shape)).astype(np.float32)


# --------------------------------------------------------------------------------------
# Formats


def test_exr_float_keeps_values_up_to_3e5_exactly(tmp_path, rng):
    x = _hdr_values(rng, (8, 12, 3))
    x[0, 0] = [3e5, 2.5e5, 1e5]
    p = tmp_path / "a.exr"
    io.write_image(p, x, bit_depth=32)
    y, meta = io.read_image(p)
    assert meta["sample_type"] == "float" and meta["bit_depth"] == 32
    np.testing.assert_array_equal(y, x)
    np.testing.assert_array_equal(oiio_read_rgb(p), x)


def test_exr_half_roundtrip_equals_float16_rounding(tmp_path, rng):
    x = _hdr_values(rng, (6, 10, 3), top=6e4)
    p = tmp_path / "h.exr"
    io.write_image(p, x)
    y, meta = io.read_image(p)
    assert meta["sample_type"] == "half"
    np.testing.assert_array_equal(y, x.astype(np.float16).astype(np.float32))


def test_exr_default_promotes_to_float_beyond_half_range(tmp_path, rng):
    x = _hdr_values(rng, (4, 8, 3))
    x[1, 1, 0] = 1e5
    out = io.write_image(tmp_path / "p.exr", x)
    assert any("float" in n for n in out["notes"])
    y, meta = io.read_image(tmp_path / "p.exr")
    assert meta["sample_type"] == "float"
    np.testing.assert_array_equal(y, x)
    with pytest.raises(ImageWriteError, match="half"):
        io.write_image(tmp_path / "q.exr", x, bit_depth=16)
    assert _files(tmp_path) == ["p.exr"]


def test_rgbe_keeps_values_within_rgbe_precision(tmp_path, rng):
    x = _hdr_values(rng, (8, 12, 3))
    x[0, 0] = [3e5, 3e5, 3e5]
    p = tmp_path / "a.hdr"
    io.write_image(p, x)
    y, meta = io.read_image(p)
    assert meta["format"] == "hdr" and meta["sample_type"] == "rgbe"
    # RGBE: 8-bit mantissas sharing the exponent of the largest channel, so every
    # channel is exact to 2^-7 of that pixel's largest value (2^-8 with rounding).
    peak = x.max(axis=-1, keepdims=True)
    assert np.all(np.abs(y - x) <= peak * 2.0**-7)
    assert np.all(np.abs(y.max(-1) - x.max(-1)) <= x.max(-1) * 2.0**-7)
    np.testing.assert_array_equal(y, oiio_read_rgb(p))


def test_srgb_functions_match_iec_61966_2_1():
    codes = np.arange(256) / 255.0
    np.testing.assert_allclose(io.srgb_to_linear(codes), srgb_eotf_iec(codes), rtol=2e-6, atol=1e-7)
    lin = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(io.linear_to_srgb(lin), srgb_oetf_iec(lin), rtol=2e-6, atol=1e-7)


@pytest.mark.parametrize("bits", [8, 16])
def test_png_read_decodes_srgb(tmp_path, bits):
    code_max = (1 << bits) - 1
    codes = (np.arange(3 * 4 * 3).reshape(3, 4, 3) * (code_max // 35)).astype(np.uint8 if bits == 8 else np.uint16)
    p = tmp_path / "c.png"
    oiio_write(p, codes, oiio.UINT8 if bits == 8 else oiio.UINT16)
    y, meta = io.read_image(p)
    assert meta["bit_depth"] == bits and meta["linearized"]
    np.testing.assert_allclose(y, srgb_eotf_iec(codes / code_max), rtol=1e-5, atol=1e-7)
    raw, meta = io.read_image(p, linearize="none")
    assert not meta["linearized"]
    np.testing.assert_allclose(raw, codes / code_max, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("ext,bits", [("png", 8), ("png", 16), ("tif", 8), ("tif", 16)])
def test_integer_write_quantises_srgb_codes(tmp_path, rng, ext, bits):
    x = rng.uniform(0, 1.2, (6, 7, 3)).astype(np.float32)  # >1 must clip
    p = tmp_path / f"a.{ext}"
    io.write_image(p, x, bit_depth=bits)
    code_max = (1 << bits) - 1
    want = np.round(np.clip(srgb_oetf_iec(x), 0, 1) * code_max)
    got = oiio.ImageBuf(str(p)).get_pixels(oiio.UINT8 if bits == 8 else oiio.UINT16).astype(np.float64)
    assert np.max(np.abs(got - want)) <= 1 and np.mean(got == want) > 0.98
    y, _ = io.read_image(p)
    np.testing.assert_allclose(y, srgb_eotf_iec(got / code_max), rtol=1e-5, atol=1e-7)


def test_exposure_scales_before_encoding(tmp_path):
    x = np.full((2, 3, 3), 0.125, np.float32)
    io.write_image(tmp_path / "e.png", x, exposure=2.0, bit_depth=16)
    y, _ = io.read_image(tmp_path / "e.png")
    np.testing.assert_allclose(y, 0.5, atol=1e-4)


def test_jpeg_roundtrip_smooth_image(tmp_path):
    yy, xx = np.mgrid[0:32, 0:48] / 48.0
    x = np.stack([0.1 + 0.8 * xx, 0.2 + 0.6 * yy, 0.5 + 0.3 * xx * yy], axis=-1).astype(np.float32)
    io.write_image(tmp_path / "a.jpg", x)
    y, meta = io.read_image(tmp_path / "a.jpg")
    assert meta["format"] == "jpeg" and meta["bit_depth"] == 8
    # Compare in code space, where JPEG's error lives: a few codes at quality 95.
    err = np.abs(srgb_oetf_iec(y) - srgb_oetf_iec(x)) * 255
    assert err.mean() < 1.5 and err.max() < 8


def test_tiff_float_roundtrip_exact(tmp_path, rng):
    x = _hdr_values(rng, (5, 9, 3))
    io.write_image(tmp_path / "a.tif", x)
    y, meta = io.read_image(tmp_path / "a.tif")
    assert meta["sample_type"] == "float" and not meta["linearized"]
    np.testing.assert_array_equal(y, x)


def test_hdr_clips_negative_values_with_a_warning(tmp_path):
    x = np.ones((2, 2, 3), np.float32)
    x[0, 0, 0] = -1
    with pytest.warns(UserWarning, match="negative"):
        io.write_image(tmp_path / "n.hdr", x)
    y, _ = io.read_image(tmp_path / "n.hdr")
    assert y[0, 0, 0] == 0 and y[1, 1, 0] == 1


# --------------------------------------------------------------------------------------
# Channels


def test_exr_channels_are_reordered_by_name(tmp_path, rng):
    x = rng.uniform(0, 1, (3, 4, 3)).astype(np.float32)
    # Store B, R, G in that order with OIIO directly: names decide, not positions.
    oiio_write(tmp_path / "c.exr", x[..., [2, 0, 1]].copy(), oiio.FLOAT, names=("B", "R", "G"))
    y, meta = io.read_image(tmp_path / "c.exr")
    np.testing.assert_array_equal(y, x)


def test_one_channel_is_replicated_with_a_warning(tmp_path, rng):
    g = rng.uniform(0, 1, (3, 4, 1)).astype(np.float32)
    oiio_write(tmp_path / "g.exr", g, oiio.FLOAT)
    with pytest.warns(UserWarning, match="replicated"):
        y, meta = io.read_image(tmp_path / "g.exr")
    assert y.shape == (3, 4, 3) and any("replicated" in n for n in meta["notes"])
    np.testing.assert_array_equal(y, np.repeat(g, 3, axis=-1))


def test_two_channels_raise_channel_error(tmp_path):
    oiio_write(tmp_path / "two.exr", np.ones((3, 4, 2), np.float32), oiio.FLOAT)
    with pytest.raises(ChannelError, match="2 channels") as e:
        io.read_image(tmp_path / "two.exr")
    _one_line(e)


def test_alpha_dropped_and_checked(tmp_path, rng):
    x = rng.uniform(0, 1, (3, 4, 4)).astype(np.float32)
    x[..., 3] = 1
    oiio_write(tmp_path / "a1.exr", x, oiio.FLOAT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y, meta = io.read_image(tmp_path / "a1.exr")
    np.testing.assert_array_equal(y, x[..., :3])
    assert any("alpha" in n for n in meta["notes"])
    x[0, 0, 3] = 0.25
    oiio_write(tmp_path / "a2.exr", x, oiio.FLOAT)
    with pytest.warns(UserWarning, match="alpha"):
        io.read_image(tmp_path / "a2.exr")


def test_more_than_four_channels(tmp_path, rng):
    x = rng.uniform(0, 1, (3, 4, 5)).astype(np.float32)
    x[..., 3] = 1.0
    oiio_write(tmp_path / "z.exr", x, oiio.FLOAT, names=("R", "G", "B", "A", "Z"))
    y, meta = io.read_image(tmp_path / "z.exr")
    np.testing.assert_array_equal(y, x[..., :3])
    assert any("Z" in n for n in meta["notes"])
    oiio_write(tmp_path / "u.exr", x, oiio.FLOAT, names=("c0", "c1", "c2", "c3", "c4"))
    with pytest.raises(ChannelError, match="5 channels"):
        io.read_image(tmp_path / "u.exr")


# --------------------------------------------------------------------------------------
# Real files


def test_real_hdr_matches_imagebuf():
    p = data_path("envmaps", "small_256x128", "ennis_256x128.hdr")
    y, meta = io.read_image(p)
    assert y.shape == (128, 256, 3) and meta["format"] == "hdr"
    np.testing.assert_array_equal(y, oiio_read_rgb(p))
    env = io.read_envmap(p)
    assert isinstance(env, LatLong) and env.image.shape == (128, 256, 3)
    # A second source with its doubled "#?RADIANCE" header line (SOURCES.md).
    p2 = data_path("envmaps", "polyhaven_1k", "dikhololo_night_1k.hdr")
    y2, _ = io.read_image(p2)
    assert y2.shape == (512, 1024, 3) and np.all(np.isfinite(y2))
    np.testing.assert_array_equal(y2[::97, ::89], oiio_read_rgb(p2)[::97, ::89])


def test_real_tiled_mipmapped_exr_level_0_and_names():
    p = data_path("envmaps", "openexr", "KernerEnvLatLong.exr")
    y, meta = io.read_image(p)
    assert y.shape == (512, 1024, 3)
    assert meta["tiled"] and meta["miplevels"] == 11 and meta["envmap"] == "latlong"
    assert meta["sample_type"] == "half" and set(meta["channel_names"]) == {"R", "G", "B", "A"}
    np.testing.assert_array_equal(y, oiio_read_rgb(p))
    y1, _ = io.read_image(p, miplevel=1)
    assert y1.shape == (256, 512, 3)
    np.testing.assert_array_equal(y1, oiio_read_rgb(p, miplevel=1))
    with pytest.raises(ImageReadError, match="mip level"):
        io.read_image(p, miplevel=40)
    cube = data_path("envmaps", "openexr", "StageEnvCube.exr")
    info = io.envmap_info(cube)
    assert info["layout"] == "cube" and info["face_size"] == 256 and info["channels"] == 3
    assert info["nonfinite"] == 0 and max(info["max"]) > 1000


def _cube_vs_latlong_error(faces, latlong, metric, stride=2):
    """Per-face error between cube faces and the lat-long sampled at their texel directions
    (every ``stride``-th texel, to keep the test fast)."""
    ref = sample_latlong_bilinear(latlong, gl_texel_directions(faces.shape[1])[:, ::stride, ::stride])
    f = np.asarray(faces, np.float64)[:, ::stride, ::stride]
    if metric == "abs":
        return np.abs(f - ref).mean(axis=(1, 2, 3))
    rel = np.abs(f - ref) / (np.abs(f) + np.abs(ref) + 1e-3)
    return np.median(rel.reshape(6, -1), axis=1)


# Measured (bilinear reference, this reader, pixel_centres="cell"): Orientation mean
# |error| per face 0.014..0.024 (the painted letters' edges); median relative error per
# face Kerner 0.002..0.020, Stage 0.004..0.014. Every wrong in-face transform (raw
# OpenEXR faces, transposed, rotated 90/180/270, mirrored either way) measured on its
# worst face >= 0.058 (Orientation), >= 0.45 (Kerner), >= 0.41 (Stage), so these bounds
# fail for each of them (checked below).
_BOUNDS = {"Orientation": ("abs", 0.04), "KernerEnv": ("rel", 0.03), "StageEnv": ("rel", 0.03)}


@pytest.mark.parametrize("name", ["Orientation", "KernerEnv", "StageEnv"])
def test_openexr_cube_orientation_agrees_with_latlong(name):
    metric, bound = _BOUNDS[name]
    cube_path = data_path("envmaps", "openexr", f"{name}Cube.exr")
    cube = io.read_envmap(cube_path)
    ll = io.read_envmap(data_path("envmaps", "openexr", f"{name}LatLong.exr"))
    assert isinstance(cube, CubeMap) and isinstance(ll, LatLong)
    faces = np.asarray(cube.faces)
    err = _cube_vs_latlong_error(faces, np.asarray(ll.image), metric)
    assert np.all(err < bound), err

    # Deliberately wrong orientations must fail the same bound, each on some face:
    # the raw OpenEXR faces, and ours transposed / rotated / mirrored the other way.
    raw = np.asarray(io.read_image(cube_path)[0]).reshape(6, cube.size, cube.size, 3)
    wrong = {
        "raw OpenEXR faces": raw,
        "transposed": faces.transpose(0, 2, 1, 3),
        "rotated 90": np.rot90(faces, 1, axes=(1, 2)),
        "rotated 180": np.rot90(faces, 2, axes=(1, 2)),
        "rotated 270": np.rot90(faces, 3, axes=(1, 2)),
        "mirrored top-bottom": faces[:, ::-1],
        "mirrored left-right": faces[:, :, ::-1],
    }
    for label, f in wrong.items():
        e = _cube_vs_latlong_error(f, np.asarray(ll.image), metric, stride=4)
        assert np.max(e) > bound, (label, e)


@pytest.mark.parametrize("name", ["KernerEnv", "StageEnv"])
def test_imfenvmap_pixel_centres_reduce_cube_latlong_disagreement(name):
    # Measured mean |cube - latlong(texel dirs)|: Kerner 0.0122 (cell) -> 0.0030
    # (imfenvmap), Stage 0.22 -> 0.055: the files follow ImfEnvmap's sample positions.
    cube_path = data_path("envmaps", "openexr", f"{name}Cube.exr")
    ll_path = data_path("envmaps", "openexr", f"{name}LatLong.exr")
    err = {}
    for mode in ("cell", "imfenvmap"):
        faces = np.asarray(io.read_envmap(cube_path, pixel_centres=mode).faces)[:, ::2, ::2]
        ll = np.asarray(io.read_envmap(ll_path, pixel_centres=mode).image)
        ref = sample_latlong_bilinear(ll, gl_texel_directions(faces.shape[1] * 2)[:, ::2, ::2])
        err[mode] = float(np.abs(faces - ref).mean())
    assert err["imfenvmap"] < 0.5 * err["cell"], err


# ImfEnvmap.cpp written out: where each pixel of an OpenEXR cube / lat-long file looks.
def imf_cube_file_directions(size):
    """(6S, S, 3) direction of each file pixel: CubeMap::pixelPosition inverted, then
    CubeMap::direction (positionInFace / (S - 1) * 2 - 1)."""
    row, col = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    m = size - 1
    pif = [(m - row, col), (m - row, m - col), (col, m - row), (col, row), (m - col, m - row), (col, m - row)]
    out = []
    for face, (px, py) in enumerate(pif):
        a, b = px / m * 2 - 1, py / m * 2 - 1
        one = np.ones_like(a)
        d = [(one, a, b), (-one, a, b), (a, one, b), (a, -one, b), (a, b, one), (a, b, -one)][face]
        out.append(np.stack(d, axis=-1))
    d = np.concatenate(out, axis=0)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def imf_latlong_file_directions(h, w):
    """LatLongMap::direction: lat = -pi (y / (H - 1) - 1/2), lon = -2 pi (x / (W - 1) - 1/2)."""
    y, x = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    lat = -np.pi * (y / (h - 1) - 0.5)
    lon = -2 * np.pi * (x / (w - 1) - 0.5)
    return np.stack([np.sin(lon) * np.cos(lat), np.sin(lat), np.cos(lon) * np.cos(lat)], axis=-1)


def _smooth_radiance(d):
    return np.stack([2 + d[..., 0], 2 + d[..., 1], 2 + 0.5 * d[..., 0] - d[..., 2]], axis=-1).astype(np.float32)


def test_openexr_cube_reader_matches_imfenvmap_formulas(tmp_path):
    # A file made by ImfEnvmap's own definitions of where each pixel looks: our faces
    # must show the same function at our texel directions (no real file involved).
    size = 16
    p = tmp_path / "imf.exr"
    io.write_image(p, _smooth_radiance(imf_cube_file_directions(size)), bit_depth=32, envmap="cube")
    want = _smooth_radiance(gl_texel_directions(size))
    err = {m: np.abs(np.asarray(io.read_envmap(p, pixel_centres=m).faces) - want).max() for m in io.PIXEL_CENTRES}
    # cell: half a texel off at the edges (O(1/S)); imfenvmap: interpolation only (O(1/S^2)).
    assert err["cell"] < 0.1 and err["imfenvmap"] < 0.01 and err["imfenvmap"] < err["cell"] / 3, err
    # With any face mirrored the other way the error is of order 1.
    raw = io.unpack_cube(io.read_image(p)[0], "cube")
    assert np.abs(raw[:, ::-1] - want).max() > 0.5
    # The writer is the inverse: a cell-centred map lands on ImfEnvmap's positions.
    q = tmp_path / "back.exr"
    io.write_envmap(q, CubeMap(want), pixel_centres="imfenvmap", bit_depth=32)
    np.testing.assert_allclose(io.read_image(q)[0], _smooth_radiance(imf_cube_file_directions(size)), atol=0.02)


def test_openexr_latlong_pixel_centres_match_imfenvmap_formulas(tmp_path):
    h, w = 32, 64
    p = tmp_path / "imf.exr"
    io.write_image(p, _smooth_radiance(imf_latlong_file_directions(h, w)), bit_depth=32, envmap="latlong")
    v = (np.arange(h) + 0.5) / h
    u = (np.arange(w) + 0.5) / w
    vv, uu = np.meshgrid(v, u, indexing="ij")  # ours: x = sin(pi v) sin(2 pi u), z = -sin cos
    ours = np.stack([np.sin(np.pi * vv) * np.sin(2 * np.pi * uu), np.cos(np.pi * vv),
                     -np.sin(np.pi * vv) * np.cos(2 * np.pi * uu)], axis=-1)
    want = _smooth_radiance(ours)
    err = {m: np.abs(np.asarray(io.read_envmap(p, pixel_centres=m).image) - want).max() for m in io.PIXEL_CENTRES}
    assert err["imfenvmap"] < 0.01 and err["imfenvmap"] < err["cell"] / 3, err
    q = tmp_path / "back.exr"
    io.write_envmap(q, LatLong(want), pixel_centres="imfenvmap", bit_depth=32)
    np.testing.assert_allclose(io.read_image(q)[0], _smooth_radiance(imf_latlong_file_directions(h, w)), atol=0.02)


# --------------------------------------------------------------------------------------
# Layouts


def _random_cube(rng, size=4, chans=3):
    return CubeMap(rng.uniform(0, 1, (6, size, size, chans)).astype(np.float32))


@pytest.mark.parametrize(
    "layout,name,shape",
    [("cube", "c.exr", (24, 4)), ("strip", "s.exr", (4, 24)), ("cross-h", "h.exr", (12, 16)),
     ("cross-v", "v.exr", (16, 12)), ("cross-h", "h.png", (12, 16))],
)
def test_cube_layout_roundtrip_and_detection(tmp_path, rng, layout, name, shape):
    cube = _random_cube(rng)
    p = tmp_path / name
    io.write_envmap(p, cube, layout=layout, bit_depth=32 if name.endswith("exr") else 16)
    img = oiio.ImageBuf(str(p))
    assert (img.spec().height, img.spec().width) == shape
    back = io.read_envmap(p)  # layout found from the aspect ratio / envmap attribute
    assert isinstance(back, CubeMap) and back.size == 4
    want = np.asarray(cube.faces)
    if name.endswith("png"):
        want = srgb_eotf_iec(np.round(srgb_oetf_iec(want) * 65535) / 65535)
        # within one 16-bit code (rounding at a code boundary may differ by one)
        np.testing.assert_allclose(np.asarray(back.faces), want, atol=5e-5)
    else:
        np.testing.assert_array_equal(np.asarray(back.faces), want)
    assert _files(tmp_path) == [name]


def test_exr_cube_and_latlong_carry_envmap_attribute(tmp_path, rng):
    io.write_envmap(tmp_path / "c.exr", _random_cube(rng))
    ll = LatLong(rng.uniform(0, 1, (8, 16, 3)).astype(np.float32))
    io.write_envmap(tmp_path / "l.exr", ll)
    # The raw header holds the OpenEXR attribute named "envmap" of type "envmap".
    for f, value in (("c.exr", 1), ("l.exr", 0)):
        header = (tmp_path / f).read_bytes()[:2000]
        k = header.index(b"envmap\x00envmap\x00")
        assert header[k + 14:k + 18] == (1).to_bytes(4, "little")  # attribute size
        assert header[k + 18] == value  # ENVMAP_LATLONG = 0, ENVMAP_CUBE = 1
    assert io.read_image(tmp_path / "c.exr")[1]["envmap"] == "cube"
    back = io.read_envmap(tmp_path / "l.exr")
    np.testing.assert_array_equal(np.asarray(back.image), np.asarray(ll.image).astype(np.float16).astype(np.float32))


def _packed_directions_adjacent(layout, size=8):
    """Max angle between directions of side-by-side pixels inside the packed layout."""
    d = io.pack_cube(gl_texel_directions(size), layout)
    filled = np.linalg.norm(d, axis=-1) > 0.5
    angles = []
    for axis in (0, 1):
        a = np.take(d, np.arange(d.shape[axis] - 1), axis=axis)
        b = np.take(d, np.arange(1, d.shape[axis]), axis=axis)
        both = np.take(filled, np.arange(d.shape[axis] - 1), axis=axis) & np.take(
            filled, np.arange(1, d.shape[axis]), axis=axis)
        cos = np.clip(np.sum(a * b, axis=-1), -1, 1)
        angles.append(np.arccos(cos)[both])
    return max(float(np.max(x)) for x in angles)


@pytest.mark.parametrize("layout", ["cross-h", "cross-v"])
def test_cross_layouts_unfold_the_cube(layout):
    # In an unfolded cube every two side-by-side pixels look in neighbouring directions:
    # texel spacing is at most 2 / S radians (face centre); a face in the wrong place or
    # orientation puts directions ~90 degrees or more apart next to each other.
    size = 8
    assert _packed_directions_adjacent(layout, size) < 2.0 / size
    faces = gl_texel_directions(size)
    bad = io.pack_cube(faces[:, :, ::-1], layout)  # every face mirrored
    filled = np.linalg.norm(bad, axis=-1) > 0.5
    cos = np.sum(bad[:, :-1] * bad[:, 1:], axis=-1)[filled[:, :-1] & filled[:, 1:]]
    assert np.arccos(np.clip(cos.min(), -1, 1)) > 1.0


def test_cross_h_and_strip_placement():
    faces = np.arange(6, dtype=np.float32)[:, None, None, None] * np.ones((6, 2, 2, 1), np.float32) + 1
    h = io.pack_cube(faces, "cross-h")[::2, ::2, 0]  # one value per block
    np.testing.assert_array_equal(h, [[0, 3, 0, 0], [2, 5, 1, 6], [0, 4, 0, 0]])
    v = io.pack_cube(faces, "cross-v")[::2, ::2, 0]
    np.testing.assert_array_equal(v, [[0, 3, 0], [2, 5, 1], [0, 4, 0], [0, 6, 0]])
    s = io.pack_cube(faces, "strip")[::2, ::2, 0]
    np.testing.assert_array_equal(s, [[1, 2, 3, 4, 5, 6]])


@settings(max_examples=25, deadline=None)
@given(size=st.integers(1, 6), chans=st.sampled_from([1, 3, 4]),
       layout=st.sampled_from(["cube", "strip", "cross-h", "cross-v"]), seed=st.integers(0, 999))
def test_pack_unpack_property(size, chans, layout, seed):
    f = np.random.default_rng(seed).normal(size=(6, size, size, chans)).astype(np.float32)
    np.testing.assert_array_equal(io.unpack_cube(io.pack_cube(f, layout), layout), f)


def test_face_files_roundtrip(tmp_path, rng):
    cube = _random_cube(rng)
    out = io.write_envmap(tmp_path / "sky_{face}.exr", cube, bit_depth=32)
    assert _files(tmp_path) == sorted(f"sky_{n}.exr" for n in ("px", "nx", "py", "ny", "pz", "nz"))
    assert len(out["paths"]) == 6
    back = io.read_envmap(tmp_path / "sky_{face}.exr")
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(cube.faces))
    # posx/negx naming; each file is our face as stored.
    for k, n in enumerate(("posx", "negx", "posy", "negy", "posz", "negz")):
        oiio_write(tmp_path / f"alt_{n}.exr", np.asarray(cube.faces[k]), oiio.FLOAT)
    back = io.read_envmap(str(tmp_path / "alt_{face}.exr"))
    np.testing.assert_array_equal(np.asarray(back.faces), np.asarray(cube.faces))


def test_probe_layouts_roundtrip_and_square_needs_layout(tmp_path, rng):
    img = rng.uniform(0, 1, (8, 8, 3)).astype(np.float32)
    for layout, kind in (("mirrorball", MirrorBall), ("angular", Angular)):
        p = tmp_path / f"{layout}.exr"
        io.write_envmap(p, kind(img), bit_depth=32)
        back = io.read_envmap(p, layout=layout)
        assert isinstance(back, kind)
        np.testing.assert_array_equal(np.asarray(back.image), img)
    with pytest.raises(LayoutError, match="mirrorball") as e:
        io.read_envmap(tmp_path / "angular.exr")
    _one_line(e)
    info = io.envmap_info(tmp_path / "angular.exr")
    assert info["layout"] is None and "mirrorball" in info["layout_note"]


def test_write_cube_as_latlong_resamples(tmp_path):
    cube = CubeMap(np.full((6, 4, 4, 3), 2.5, np.float32))
    io.write_envmap(tmp_path / "l.exr", cube, layout="latlong", size=8)
    back = io.read_envmap(tmp_path / "l.exr")
    assert isinstance(back, LatLong) and back.image.shape == (8, 16, 3)
    np.testing.assert_allclose(np.asarray(back.image), 2.5, rtol=1e-3)


def test_latlong_convention_skylibs_centre_is_minus_z(tmp_path, rng):
    # USC/skylibs: image centre = -Z (SOURCES.md); ours: centre = +Z. Same rows, so a
    # skylibs file is ours rolled by half the width.
    ll = LatLong(rng.uniform(0, 1, (4, 8, 3)).astype(np.float32))
    io.write_envmap(tmp_path / "s.exr", ll, convention="skylibs", bit_depth=32)
    stored = oiio_read_rgb(tmp_path / "s.exr")
    np.testing.assert_array_equal(stored, np.roll(np.asarray(ll.image), 4, axis=1))
    back = io.read_envmap(tmp_path / "s.exr", convention="skylibs")
    np.testing.assert_array_equal(np.asarray(back.image), np.asarray(ll.image))


# --------------------------------------------------------------------------------------
# Bad input


def test_missing_file(tmp_path):
    with pytest.raises(ImageReadError, match="no such file") as e:
        io.read_image(tmp_path / "nope.exr")
    assert "nope.exr" in _one_line(e)
    with pytest.raises(ImageReadError, match="missing"):
        io.read_envmap(tmp_path / "nope_{face}.exr")


@pytest.mark.parametrize("ext", [".exr", ".hdr", ".png", ".jpg", ".tif"])
def test_garbage_file(tmp_path, ext):
    p = tmp_path / f"bad{ext}"
    p.write_bytes(b"this is not an image at all \x00\x01\x02" * 20)
    with pytest.raises(ImageReadError) as e:
        io.read_image(p)
    assert "bad" in _one_line(e)


@pytest.mark.parametrize("ext", [".exr", ".png", ".hdr"])
def test_truncated_file(tmp_path, rng, ext):
    full = tmp_path / f"full{ext}"
    io.write_image(full, rng.uniform(0, 1, (64, 64, 3)).astype(np.float32))
    data = full.read_bytes()
    p = tmp_path / f"cut{ext}"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError) as e:
        io.read_image(p)
    _one_line(e)


def test_truncated_real_tiled_exr(tmp_path):
    src = data_path("envmaps", "openexr", "OrientationLatLong.exr")
    p = tmp_path / "cut.exr"
    p.write_bytes(src.read_bytes()[:300_000])
    with pytest.raises(ImageReadError, match="truncated or corrupt") as e:
        io.read_image(p)
    _one_line(e)


def test_unknown_extension(tmp_path):
    p = tmp_path / "a.xyz"
    p.write_bytes(b"x")
    with pytest.raises(ImageReadError, match="extension") as e:
        io.read_image(p)
    _one_line(e)
    with pytest.raises(ImageWriteError, match="extension"):
        io.write_image(tmp_path / "b.xyz", np.ones((2, 2, 3), np.float32))


def test_aspect_ratio_of_no_layout(tmp_path):
    io.write_image(tmp_path / "r.exr", np.ones((20, 50, 3), np.float32))  # 5:2
    with pytest.raises(LayoutError) as e:
        io.read_envmap(tmp_path / "r.exr")
    msg = _one_line(e)
    assert "50 x 20" in msg and all(k in msg for k in ("latlong 2:1", "cube 1:6", "strip 6:1", "cross-h 4:3"))
    assert io.envmap_info(tmp_path / "r.exr")["layout"] is None


def test_non_square_faces(tmp_path):
    io.write_image(tmp_path / "c.exr", np.ones((30, 4, 3), np.float32), envmap="cube")  # S x 7.5S
    with pytest.raises(LayoutError, match="non-square") as e:
        io.read_envmap(tmp_path / "c.exr")
    _one_line(e)
    with pytest.raises(LayoutError, match="square"):
        io.read_envmap(tmp_path / "c.exr", layout="cross-h")
    for n in io.FACE_NAMES:
        shape = (4, 5, 3) if n == "pz" else (4, 4, 3)
        io.write_image(tmp_path / f"f_{n}.exr", np.ones(shape, np.float32))
    with pytest.raises(LayoutError, match="not square"):
        io.read_envmap(tmp_path / "f_{face}.exr")


def test_nan_pixels_refused_or_replaced(tmp_path):
    x = np.ones((8, 16, 3), np.float32)
    x[0, 0, 0] = np.nan
    x[1, 1, 1] = np.inf
    x[2, 2, 2] = np.nan
    x[3, 3, 0] = 7.0
    with pytest.raises(NonFiniteError, match="3 NaN/Inf") as e:
        io.write_image(tmp_path / "n.exr", x)
    _one_line(e)
    assert _files(tmp_path) == []
    io.write_image(tmp_path / "n.exr", x, nonfinite="replace", bit_depth=32)
    np.testing.assert_array_equal(io.read_image(tmp_path / "n.exr")[0][[0, 1, 2], [0, 1, 2], [0, 1, 2]], [0, 7, 0])
    oiio_write(tmp_path / "raw.exr", x, oiio.FLOAT)  # NaN/Inf kept in the file
    with pytest.raises(NonFiniteError, match="3 NaN/Inf"):
        io.read_envmap(tmp_path / "raw.exr")
    env = io.read_envmap(tmp_path / "raw.exr", nonfinite="replace")
    y = np.asarray(env.image)
    assert np.all(np.isfinite(y)) and y[0, 0, 0] == 0 and y[1, 1, 1] == 7.0
    info = io.envmap_info(tmp_path / "raw.exr")
    assert info["nonfinite"] == 3 and info["max"] == [7.0, 1.0, 1.0]


def test_unwritable_folder(tmp_path):
    # Tests may run as root (chmod does not stop root): use a path below a regular file.
    (tmp_path / "somefile").write_text("x")
    with pytest.raises(ImageWriteError, match="folder") as e:
        io.write_image(tmp_path / "somefile" / "out.exr", np.ones((2, 2, 3), np.float32))
    _one_line(e)
    with pytest.raises(ImageWriteError, match="folder"):
        io.write_envmap(tmp_path / "nodir" / "out.exr", _random_cube(np.random.default_rng(0)))
    assert _files(tmp_path) == ["somefile"]


def test_output_equal_to_protected_input(tmp_path, rng):
    inp = tmp_path / "in.exr"
    io.write_image(inp, rng.uniform(0, 1, (4, 8, 3)).astype(np.float32))
    before = inp.read_bytes()
    env = io.read_envmap(inp)
    other_spelling = tmp_path / "sub" / ".." / "in.exr"
    (tmp_path / "sub").mkdir()
    for out in (inp, other_spelling):
        with pytest.raises(ImageWriteError, match="overwrite the input") as e:
            io.write_envmap(out, env, protect=[inp])
        _one_line(e)
    assert inp.read_bytes() == before
    assert _files(tmp_path) == ["in.exr", "sub"]


def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch, rng):
    out = tmp_path / "out.exr"
    io.write_image(out, np.zeros((4, 8, 3), np.float32))
    before = out.read_bytes()
    real_buf = oiio.ImageBuf

    class HalfWrittenBuf:
        """Writes half a file, then reports failure (a full disk, a crash mid-write)."""

        def __init__(self, *a):
            self._buf = real_buf(*a)

        def specmod(self):
            return self._buf.specmod()

        def write(self, path, *a):
            with open(path, "wb") as f:
                f.write(b"\x76\x2f\x31\x01 partial")
            return False

        def geterror(self):
            return "simulated write failure"

    monkeypatch.setattr(io.oiio, "ImageBuf", HalfWrittenBuf)
    with pytest.raises(ImageWriteError, match="simulated") as e:
        io.write_image(out, np.ones((4, 8, 3), np.float32))
    _one_line(e)
    with pytest.raises(ImageWriteError):
        io.write_envmap(tmp_path / "f_{face}.exr", _random_cube(rng))
    monkeypatch.undo()
    assert _files(tmp_path) == ["out.exr"] and out.read_bytes() == before

    def failing_replace(a, b):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io.os, "replace", failing_replace)
    with pytest.raises(ImageWriteError, match="No space"):
        io.write_image(out, np.ones((4, 8, 3), np.float32))
    monkeypatch.undo()
    assert _files(tmp_path) == ["out.exr"] and out.read_bytes() == before


def test_written_file_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        io.write_image(tmp_path / "p.exr", np.ones((2, 2, 3), np.float32))
    finally:
        os.umask(old)
    assert (os.stat(tmp_path / "p.exr").st_mode & 0o777) == 0o644


# --------------------------------------------------------------------------------------
# Info


def test_envmap_info_statistics(tmp_path, rng):
    x = rng.uniform(0, 2, (8, 16, 3)).astype(np.float32)
    x[0, 0] = [3e5, 1.0, 0.5]  # a sun in the top row
    io.write_image(tmp_path / "i.exr", x, bit_depth=32, envmap="latlong")
    info = io.envmap_info(tmp_path / "i.exr")
    assert (info["format"], info["layout"], info["width"], info["height"]) == ("openexr", "latlong", 16, 8)
    assert info["envmap"] == "latlong" and info["channels"] == 3 and info["bit_depth"] == 32
    np.testing.assert_allclose(info["min"], x.reshape(-1, 3).min(0))
    np.testing.assert_allclose(info["max"], x.reshape(-1, 3).max(0))
    np.testing.assert_allclose(info["mean"], x.reshape(-1, 3).astype(np.float64).mean(0), rtol=1e-12)
    # Solid angle of row i: (2 pi / W)(cos(pi i / H) - cos(pi (i + 1) / H)).
    c = np.cos(np.pi * np.arange(9) / 8)
    w = np.repeat(((c[:-1] - c[1:]) * 2 * np.pi / 16)[:, None], 16, axis=1)
    want = (x.astype(np.float64) * w[..., None]).sum((0, 1)) / (4 * np.pi)
    np.testing.assert_allclose(info["mean_over_sphere"], want, rtol=1e-6)
    assert info["nonfinite"] == 0
