"""Property-based tests of the readers on mutated files: truncations, flipped bytes and
absurd headers never crash, hang or allocate without bound; they raise the typed errors
of envmap_jax.errors (or read an image, when the mutation left a valid file).

The memory limit is lowered for these tests (a mutated header can claim any size) so a
claim over ~2 M pixels is refused from the header, before any allocation.
"""

from __future__ import annotations

import os
import struct
import tempfile
import warnings
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from envmap_jax import io
from envmap_jax.errors import EnvmapError

FORMATS = [".exr", ".hdr", ".png", ".jpg", ".tif"]
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


_SEEDS: dict[str, bytes] = {}


def seed(ext: str) -> bytes:
    """One small valid file per format (a 2:1 lat-long map, so read_envmap has a layout);
    a function, not a fixture, so that hypothesis does not print it with each failure."""
    if not _SEEDS:
        rng = np.random.default_rng(0)
        img = rng.uniform(0.0, 1.0, (8, 16, 3)).astype(np.float32)
        with tempfile.TemporaryDirectory() as d:
            for e in FORMATS:
                path = os.path.join(d, f"seed{e}")
                io.write_image(path, img)
                with open(path, "rb") as f:
                    _SEEDS[e] = f.read()
    return _SEEDS[ext]


@pytest.fixture
def small_limit(monkeypatch):
    monkeypatch.setenv(io.MEMORY_LIMIT_ENV, "64M")


def read_all_ways(data: bytes, ext: str) -> None:
    """Every reader on ``data``: only typed errors may come out."""
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, f"m{ext}")
        with open(path, "wb") as f:
            f.write(data)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for reader in (io.read_header, io.read_image, io.read_envmap, io.envmap_info):
                try:
                    out = reader(path)
                except EnvmapError as e:
                    assert str(e).strip() and "\n" not in str(e).strip(), repr(e)  # one sentence
                    continue
                if reader is io.read_image:
                    img, meta = out
                    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.float32
        assert os.listdir(d) == [f"m{ext}"]  # readers leave nothing behind


@pytest.mark.parametrize("ext", FORMATS)
@FUZZ
@given(frac=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_files_raise_typed_errors(small_limit, ext, frac):
    data = seed(ext)
    read_all_ways(data[: int(frac * len(data))], ext)


@pytest.mark.parametrize("ext", FORMATS)
@FUZZ
@given(data=st.data())
def test_flipped_bytes_raise_typed_errors(small_limit, ext, data):
    raw = bytearray(seed(ext))
    n = data.draw(st.integers(1, 8))
    # Headers are where parsers go wrong: half the flips land in the first 256 bytes.
    for _ in range(n):
        hi = len(raw) - 1 if data.draw(st.booleans()) else min(255, len(raw) - 1)
        pos = data.draw(st.integers(0, hi))
        raw[pos] ^= data.draw(st.integers(1, 255))
    read_all_ways(bytes(raw), ext)


def _png_with_size(raw: bytes, w: int, h: int) -> bytes:
    """The PNG with its IHDR width/height replaced and the chunk's CRC made valid again."""
    i = raw.index(b"IHDR")
    body = struct.pack(">II", w, h) + raw[i + 12:i + 4 + 13]
    return raw[:i + 4] + body + struct.pack(">I", zlib.crc32(b"IHDR" + body)) + raw[i + 4 + 13 + 4:]


def _exr_with_window(raw: bytes, box: tuple[int, int, int, int]) -> bytes:
    """The EXR with its dataWindow (xmin, ymin, xmax, ymax) replaced."""
    key = b"dataWindow\x00box2i\x00"
    i = raw.index(key) + len(key) + 4  # the attribute's size field
    return raw[:i] + struct.pack("<4i", *box) + raw[i + 16:]


def _hdr_with_size(raw: bytes, w: int, h: int) -> bytes:
    i = raw.index(b"-Y ")
    j = raw.index(b"\n", i)
    return raw[:i] + f"-Y {h} +X {w}".encode() + raw[j:]


DIMS = st.one_of(st.integers(-2, 40), st.integers(0, 2**31 - 1), st.sampled_from([2**16, 2**31 - 1, 2**32 - 1]))


@FUZZ
@given(w=DIMS, h=DIMS)
def test_absurd_png_and_hdr_headers(small_limit, w, h):
    if w >= 0 and h >= 0 and w < 2**32 and h < 2**32:
        read_all_ways(_png_with_size(seed(".png"), w, h), ".png")
    read_all_ways(_hdr_with_size(seed(".hdr"), w, h), ".hdr")


@FUZZ
@given(box=st.tuples(*[st.one_of(st.integers(-3, 40), st.integers(-2**31, 2**31 - 1))] * 4))
def test_absurd_exr_data_window(small_limit, box):
    read_all_ways(_exr_with_window(seed(".exr"), box), ".exr")


@pytest.mark.parametrize("ext", [".png", ".hdr", ".exr"])
def test_absurd_header_is_refused_from_the_header(small_limit, tmp_path, ext):
    """A header claiming 3000 x 3000 pixels in a file of a few hundred bytes: refused by
    the memory check (309 MiB of float pixels over the 64 MiB limit) before any read."""
    make = {".png": lambda r: _png_with_size(r, 3000, 3000), ".hdr": lambda r: _hdr_with_size(r, 3000, 3000),
            ".exr": lambda r: _exr_with_window(r, (0, 0, 2999, 2999))}[ext]
    path = tmp_path / f"big{ext}"
    path.write_bytes(make(seed(ext)))
    with pytest.raises(EnvmapError, match="3000 x 3000.*memory limit of 64 MiB"):
        io.read_image(path)
