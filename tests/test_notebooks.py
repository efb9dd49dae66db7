"""Execute every research notebook (notebooks/NN_*.py, jupytext percent scripts) and fail on
any error. The script is converted with jupytext, run by nbclient in a fresh kernel with the
notebooks folder as working directory (so ``results/`` and ``nbtools`` resolve), and the
executed notebook is kept only in a temporary folder. The notebooks must not write into the
repository: the test compares the notebooks folder before and after.

Set ``ENVMAP_NB_KEEP=DIR`` to keep the executed .ipynb files (with their pictures) in DIR.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
SCRIPTS = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py"))
CELL_TIMEOUT_S = 300
# (script, extra environment of the kernel): the speed notebook also runs with its
# in-notebook measurements forced, so that path is exercised even when results/ exists.
CASES = [(p, {}) for p in SCRIPTS] + [
    (p, {"ENVMAP_NB_MEASURE": "1"}) for p in SCRIPTS if p.stem.startswith("04_")
]
IDS = [p.stem + ("-measure" if env else "") for p, env in CASES]


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file under ``folder`` (caches excluded)."""
    out = {}
    for p in folder.rglob("*"):
        if p.is_file() and "__pycache__" not in p.parts and ".ipynb_checkpoints" not in p.parts:
            st = p.stat()
            out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns)
    return out


def _kernel_name() -> str:
    """A kernel that runs this interpreter: the venv's own ``python3`` spec when present
    (jupyter_client replaces its ``python`` argv with ``sys.executable``), else one installed
    into ``sys.prefix`` (inside the venv, nothing global)."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        from ipykernel.kernelspec import install

        install(prefix=sys.prefix)
    return "python3"


def test_notebooks_found():
    assert len(SCRIPTS) >= 4, f"expected at least four notebooks in {NOTEBOOKS}, found {[p.name for p in SCRIPTS]}"


@pytest.mark.slow
@pytest.mark.parametrize(("script", "kernel_env"), CASES, ids=IDS)
def test_notebook_runs(script: Path, kernel_env: dict, tmp_path: Path, monkeypatch):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("matplotlib")

    nb = jupytext.read(script, fmt="py:percent")
    assert sum(c.cell_type == "code" for c in nb.cells) >= 3, "a notebook needs code cells"
    assert sum(c.cell_type == "markdown" for c in nb.cells) >= 3, "a notebook needs explanations"

    # The kernel inherits this environment: no bytecode caches in the notebooks folder, a
    # non-interactive matplotlib backend, and one XLA thread pool per process (as conftest).
    monkeypatch.setenv("PYTHONDONTWRITEBYTECODE", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    for key, value in kernel_env.items():
        monkeypatch.setenv(key, value)
    before = _snapshot(NOTEBOOKS)

    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name=_kernel_name(),
        resources={"metadata": {"path": str(NOTEBOOKS)}},
        allow_errors=False,
    )
    t0 = time.perf_counter()
    try:
        client.execute()
    finally:
        elapsed = time.perf_counter() - t0
        out = tmp_path / (script.stem + ("-measure" if kernel_env else "") + ".ipynb")
        import nbformat

        nbformat.write(nb, out)
        keep = os.environ.get("ENVMAP_NB_KEEP")
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            shutil.copy(out, Path(keep) / out.name)
        print(f"{script.name} {kernel_env or ''}: executed in {elapsed:.0f} s "
              f"({os.cpu_count()} cores, load {os.getloadavg()[0]:.1f})")

    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    images = sum(
        1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if "image/png" in o.get("data", {})
    )
    assert images >= 2, f"{script.name} showed {images} pictures; a notebook should show its results"
    after = _snapshot(NOTEBOOKS)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    assert not changed, f"{script.name} wrote into the repository: {changed}"
