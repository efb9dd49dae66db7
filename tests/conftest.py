"""Shared fixtures: where the real data lives, and a skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests run on small sizes; keep XLA from grabbing every core for one test process.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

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
