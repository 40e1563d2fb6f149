"""The notebooks run top to bottom (small settings): quick start, then planning with the bundled policy."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from .conftest import fast_compile_env

NB = Path(__file__).resolve().parent.parent / "notebooks"


def _execute(name: str, cwd: Path) -> nbformat.NotebookNode:
    nb = nbformat.read(NB / name, as_version=4)
    NotebookClient(nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}).execute()
    return nb


def _outputs(nb) -> str:
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def test_quickstart_then_planning(tmp_path, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", fast_compile_env()["XLA_FLAGS"])  # the kernels inherit it
    run_dir = tmp_path / "quick"
    monkeypatch.setenv("PIPLOCO_NB_ITERS", "2")
    monkeypatch.setenv("PIPLOCO_NB_RUN_DIR", str(run_dir))
    quick = _execute("quickstart.ipynb", tmp_path)
    text = _outputs(quick)
    assert "lin RMSE" in text and "sim2sim" in text
    assert (run_dir / "walk.gif").stat().st_size > 1000
    assert any(o.get("output_type") == "display_data" for c in quick.cells for o in c.get("outputs", []))

    # Planning runs on the bundled pretrained policy (its default without PIPLOCO_RUN).
    monkeypatch.delenv("PIPLOCO_RUN", raising=False)
    monkeypatch.setenv("PIPLOCO_NB_STEPS", "12")
    plan = _execute("planning.ipynb", tmp_path)
    assert "mean roll/pitch violation" in _outputs(plan)


@pytest.mark.parametrize("name", ["quickstart.ipynb", "planning.ipynb"])
def test_notebooks_are_stored_without_outputs(name):
    nb = nbformat.read(NB / name, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")
