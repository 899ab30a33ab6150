"""Every notebook in `notebooks/` runs top to bottom.

Each notebook is executed in a fresh `python3` kernel with `PERSP_JAX_QUICK=1`, the notebooks' size
knob for CI (fewer steps, smaller images); the notebooks assert their own claims (for example that
the training error falls), so a failed claim fails here with the cell's error. The executed copy is
thrown away: the committed notebooks keep the outputs of the full setting.
"""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))

# Generous for one cell on a shared 2-core machine; the quick setting keeps each notebook to about
# a minute or two in total.
CELL_TIMEOUT_S = 300


def test_notebooks_exist():
    assert NOTEBOOKS, f"no notebooks found in {NOTEBOOKS_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path: Path, monkeypatch: pytest.MonkeyPatch):
    # The kernel inherits this process's environment.
    monkeypatch.setenv("PERSP_JAX_QUICK", "1")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},
    )
    try:
        client.execute()
    except CellExecutionError as err:
        pytest.fail(f"{path.name} failed:\n{err}", pytrace=False)
