"""Execute the notebooks top to bottom (quick settings) and check no cell errors.

Each notebook runs in a fresh ``python3`` kernel (ipykernel of the current
interpreter) with ``LRMPC_NOTEBOOK_QUICK=1`` and its working directory in a
temporary folder, so nothing is written into the repository.
"""

from __future__ import annotations

import pathlib
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
TIMEOUT_S = 600  # per notebook, and per cell (the kernel compiles every jitted function from scratch)


def test_notebooks_found():
    names = [p.name for p in NOTEBOOKS]
    assert {"01_reproduce_paper.ipynb", "02_monte_carlo.ipynb", "03_tuning.ipynb"} <= set(names), names


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:  # committed with outputs cleared
        if cell.cell_type == "code":
            assert not cell.get("outputs") and cell.get("execution_count") is None, f"{path.name}: outputs not cleared"
    # the kernel inherits this process's environment; kernel "python3" is ipykernel run by
    # this interpreter (jupyter_client substitutes sys.executable for the spec's "python")
    monkeypatch.setenv("LRMPC_NOTEBOOK_QUICK", "1")
    # share the test session's persistent XLA cache (conftest.py) with the kernels, so
    # programs compiled by one notebook (or by earlier tests) are not compiled again
    import jax

    cache = jax.config.jax_compilation_cache_dir
    if cache:
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as e:  # pragma: no cover - the failure message is the point
        pytest.fail(f"{path.name}: a cell raised\n{e}")
    elapsed = time.perf_counter() - t0
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: {errors[0].get('ename')}: {errors[0].get('evalue')}"
    print(f"{path.name}: executed in {elapsed:.1f} s")
    assert elapsed <= TIMEOUT_S, f"{path.name}: took {elapsed:.0f} s (> {TIMEOUT_S} s)"
