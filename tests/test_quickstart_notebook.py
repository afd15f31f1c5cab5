"""docs/quickstart.ipynb runs from top to bottom (nbclient) and shows what it says it shows."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "docs" / "quickstart.ipynb"


@pytest.mark.timeout(180)
def test_quickstart_notebook_executes(monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.delenv("CYCLECORR_MODEL", raising=False)  # the built-in ImageNet model
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook with its outputs"
    nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert not [o for o in outputs if o.output_type == "stream" and o.name == "stderr"], "warnings in the notebook"
    pictures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pictures) == 3  # the two views, the heatmaps, the PCA images
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "(1, 64, 192, 192) torch.float32" in text
    errors = [float(e) for e in re.findall(r"error ([0-9.]+) px", text)]
    assert len(errors) == 3 and max(errors) < 5.0, text  # ImageNet features find a shifted crop
