"""The tutorial notebook ("your own system in ten minutes") runs from top to bottom and its outcomes hold."""

from __future__ import annotations

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "your_own_system.ipynb"


@pytest.mark.slow
def test_the_tutorial_notebook_runs_and_its_outcomes_hold(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": tmp_path}})
    client.execute()  # a failing cell (an assert of the notebook included) raises CellExecutionError
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.output_type == "stream")
    assert "tutorial done: 6 runs, every one at the target" in text, text[-2000:]
    assert "method granularity: QP" in text  # the validation printed
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 3  # the trajectory, the custom plot and the sweep's figure
