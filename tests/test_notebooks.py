"""The notebooks run top to bottom (thin: the logic is in the package), at tiny settings."""

import os
import pathlib

import pytest

# Runs experiments, processes or notebooks: the whole suite only (make test).
pytestmark = pytest.mark.slow

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_quickstart.ipynb", "02_sensitivity.ipynb",
                                          "03_trade_study.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_tells_in_prose(path):
    """Prose before every code cell, a section on what to conclude, and no stored outputs
    (the notebooks are read on GitHub and diffed as code)."""
    nb = nbformat.read(path, as_version=4)
    kinds = [c.cell_type for c in nb.cells]
    assert kinds[0] == "markdown" and nb.cells[0].source.startswith("# ")
    for i, kind in enumerate(kinds):
        if kind == "code":
            assert kinds[i - 1] == "markdown", f"code cell {i} has no prose before it"
    prose = [c.source for c in nb.cells if c.cell_type == "markdown"]
    assert any(s.lstrip("# ").lower().startswith("what to conclude") for s in prose)
    assert sum(len(s.split()) for s in prose) >= 200
    for c in nb.cells:
        if c.cell_type == "code":
            assert not c.outputs and c.execution_count is None, "strip the outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("SKYLIGHT_NB_TINY", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, "the notebook shows no figure"
    assert os.environ["SKYLIGHT_NB_TINY"] == "1"
