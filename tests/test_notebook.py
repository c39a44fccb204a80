"""notebooks/lookahead_depth.ipynb runs top to bottom, headless, in its small setting.

The kernel is ``python3``: with ipykernel installed in the virtualenv, jupyter_client
finds ipykernel's own kernel spec and starts it with this interpreter, so nothing has
to be registered. The notebook is committed without outputs.
"""

from __future__ import annotations

import os

import nbformat
import pytest

NOTEBOOK = os.path.join(os.path.dirname(__file__), "..", "notebooks", "lookahead_depth.ipynb")


def test_notebook_has_no_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    assert all(not c.outputs and c.execution_count is None for c in code)
    assert 'SMALL = os.environ.get("JAXSHIELD_NOTEBOOK_SMALL") == "1"' in code[0].source


def test_notebook_runs(monkeypatch, tmp_path):
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("JAXSHIELD_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=300,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on any cell error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "admissible" in text and "violations" in text
    images = [o for o in outputs if "data" in o and "image/png" in o["data"]]
    assert len(images) >= 4
