"""The traced-program cache (envmap_jax.inverse.programs): a later process runs the same
program without tracing it, with the same numbers; anything it cannot keep falls back."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envmap_jax import inverse as F
from envmap_jax.inverse import programs as G

from helpers import noisy_chrome_ball_data


@pytest.fixture
def cache(tmp_path):
    before = G.use_program_cache(tmp_path / "programs")
    yield tmp_path / "programs"
    G.use_program_cache(before)


def _new_process(*jitted):
    """What a new process starts with: no program loaded and nothing traced (the files
    stay)."""
    G._LOADED.clear()
    for f in jitted:
        f.clear_cache()


def _counted():
    traces = []

    @functools.partial(jax.jit, static_argnames=("power",))
    def f(x, pair, power):
        traces.append(1)  # runs only while tracing
        return {"y": jnp.sin(x) ** power + pair[0], "z": jnp.sum(pair[1] * x)}

    return f, traces


def test_a_later_process_runs_the_kept_program_without_tracing(cache):
    f, traces = _counted()
    x = jnp.linspace(-2.0, 3.0, 17, dtype=jnp.float32)
    pair = (jnp.float32(0.5), jnp.arange(17, dtype=jnp.float32))
    got = G.cached_call(f, 3, x, pair)
    assert len(traces) == 1
    files = [p for p in os.listdir(cache) if p.endswith(".jaxexport")]
    assert len(files) == 1
    _new_process(f)
    again = G.cached_call(f, 3, x, pair)
    assert len(traces) == 1  # the export traced f; the reload did not
    _new_process(f)
    want = f(x, pair, 3)
    assert len(traces) == 2  # (the count does see a trace)
    for out in (got, again):
        assert set(out) == {"y", "z"}
        np.testing.assert_array_equal(np.asarray(out["y"]), np.asarray(want["y"]))
        np.testing.assert_array_equal(np.asarray(out["z"]), np.asarray(want["z"]))


def test_the_key_follows_static_shapes_dtypes_and_the_source(cache, monkeypatch):
    f, _ = _counted()
    x = jnp.ones(4, jnp.float32)
    pair = (jnp.float32(1.0), jnp.ones(4, jnp.float32))
    keys = {G.program_key(f, 2, (x, pair)), G.program_key(f, 3, (x, pair)),
            G.program_key(f, 2, (jnp.ones(5, jnp.float32), (pair[0], jnp.ones(5, jnp.float32)))),
            G.program_key(f, 2, (x.astype(jnp.bfloat16), pair)),
            G.program_key(f, 2, (x, [pair[0], pair[1]]))}  # a list, not a tuple: another tree
    assert len(keys) == 5
    assert G.program_key(f, 2, (x, pair)) == G.program_key(f, 2, (x + 1.0, pair))  # values are not the key
    before = G.program_key(f, 2, (x, pair))
    monkeypatch.setattr(G, "_fingerprint", lambda: "another source")
    assert G.program_key(f, 2, (x, pair)) != before


def test_a_corrupt_file_is_replaced_and_an_unexportable_program_falls_back(cache):
    f, traces = _counted()
    x = jnp.linspace(0.0, 1.0, 8, dtype=jnp.float32)
    pair = (jnp.float32(2.0), jnp.ones(8, jnp.float32))
    want = f(x, pair, 2)
    path = cache / (G.program_key(f, 2, (x, pair)) + ".jaxexport")
    path.write_bytes(b"\x00\x01 not a program")
    got = G.cached_call(f, 2, x, pair)
    np.testing.assert_array_equal(np.asarray(got["y"]), np.asarray(want["y"]))
    assert path.stat().st_size > 1000  # exported anew over the corrupt bytes
    _new_process()
    np.testing.assert_array_equal(np.asarray(G.cached_call(f, 2, x, pair)["y"]), np.asarray(want["y"]))

    @functools.partial(jax.jit, static_argnames=("k",))
    def with_callback(x, k):
        jax.debug.callback(lambda v: None, x)  # export refuses host callbacks
        return x * k

    np.testing.assert_array_equal(np.asarray(G.cached_call(with_callback, 3.0, x)), np.asarray(x * 3.0))
    assert len(list(cache.glob("*.jaxexport"))) == 1


def test_off_and_under_transformations_it_calls_the_function(tmp_path):
    f, _ = _counted()
    x = jnp.linspace(0.0, 1.0, 6, dtype=jnp.float32)
    pair = (jnp.float32(0.0), jnp.ones(6, jnp.float32))
    before = G.use_program_cache(None)
    try:
        np.testing.assert_array_equal(np.asarray(G.cached_call(f, 1, x, pair)["z"]), np.asarray(f(x, pair, 1)["z"]))
        G.use_program_cache(tmp_path / "p")
        # Inside grad the arguments are tracers: no program is kept, the gradient is f's.
        g = jax.grad(lambda v: G.cached_call(f, 1, v, pair)["z"])(x)
        np.testing.assert_allclose(np.asarray(g), np.ones(6), rtol=0, atol=0)
        assert not list((tmp_path / "p").glob("*.jaxexport"))
    finally:
        G.use_program_cache(before)


def test_fit_map_with_kept_programs_gives_the_same_map_bit_for_bit(cache):
    """A whole fit_map (prior weight searched, both stages) with the cache off, then on
    (the solves exported), then in a 'new process' (the solves loaded): one map."""
    data = noisy_chrome_ball_data(0.03, seed=11)
    G.use_program_cache(None)
    plain = F.fit_map(data, 8, prior_weight="discrepancy", loss="l2", max_solves=4)
    G.use_program_cache(cache)
    exported = F.fit_map(data, 8, prior_weight="discrepancy", loss="l2", max_solves=4)
    assert list(cache.glob("*.jaxexport"))
    _new_process()
    loaded = F.fit_map(data, 8, prior_weight="discrepancy", loss="l2", max_solves=4)
    assert plain.solves >= 2
    for fit in (exported, loaded):
        assert fit.prior_weight == plain.prior_weight and fit.solves == plain.solves
        np.testing.assert_array_equal(np.asarray(fit.cube.faces), np.asarray(plain.cube.faces))
