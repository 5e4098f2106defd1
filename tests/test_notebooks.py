"""Every notebook in notebooks/ runs top to bottom without an error.

Each notebook is executed by nbclient in a fresh `python3` kernel, with
`TLISMNI_NOTEBOOK_FAST=1` (the notebooks then use short runs and coarse steps) and a temporary
working directory. The kernel is checked to run this test's Python (the venv's): an
ipykernel-provided `python3` spec starts `python`, which jupyter_client replaces with
`sys.executable`, but a user- or system-wide spec of that name could point elsewhere.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 300

_CHECK_KERNEL = f"""\
import sys
assert sys.prefix == {sys.prefix!r}, (
    f"the notebook kernel runs {{sys.executable}} (prefix {{sys.prefix}}), "
    "not the test's Python {sys.executable}"
)
"""


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("TLISMNI_NOTEBOOK_FAST", "1")
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(_CHECK_KERNEL))
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    error = None
    try:
        client.execute()  # the kernel's cwd is resources["metadata"]["path"]
    except nbclient.exceptions.CellExecutionError as e:
        error = str(e)
    if error is not None:
        pytest.fail(f"{path.name}: a cell raised (the inserted kernel check is cell 0):\n{error}",
                    pytrace=False)  # fmt: skip


def test_notebooks_are_found():
    assert NOTEBOOKS, "no notebooks found in notebooks/"
