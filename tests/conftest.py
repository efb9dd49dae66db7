"""Shared fixtures: where the real data lives, and a skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests run on small sizes; keep XLA from grabbing every core for one test process.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
# scipy's OpenBLAS (loaded after this file): with -n 2 on 2 cores its threads wait on each
# other; a 1536^2 Cholesky took 2.5 s instead of 0.09 s (measured under the test load).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# Compiled XLA programs shared by the test workers, the notebooks they execute and later
# runs (keyed by the program, jax version and flags; .jax_cache/ is ignored by git).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# The command line's own caches (XLA's in the user's folder, and the traced solves of
# envmap_jax.inverse.programs) stay off in the tests: XLA's above serves them, and the
# traced-program cache has its own tests (test_programs.py) on temporary folders.
os.environ.setdefault("ENVMAP_JAX_COMPILE_CACHE", "0")

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def data_path(*parts: str) -> Path:
    """Path into ../shared/data, skipping the test with a clear reason when it is absent."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real test data not available: {p} (expected ../shared/data beside the repo)")
    return p


@pytest.fixture
def shared_data():
    return data_path
