"""Every notebook runs top to bottom on a tiny checkpoint made here, so none can rot."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

from kdac_jax import runner

from conftest import tiny_config

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    config = tiny_config(output_dir=str(tmp_path_factory.mktemp("runs")), run_name="nb",
                         total_steps=1000)
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False)
    return run_dir


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tiny_run, tmp_path, monkeypatch):
    monkeypatch.setenv("KDAC_RUN_DIR", str(tiny_run))
    monkeypatch.setenv("KDAC_NOTEBOOK_OUT", str(tmp_path))
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(notebook, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    text = "\n".join(o.get("text", "") for c in notebook.cells for o in c.get("outputs", []))
    assert "return over 8 episodes" in text
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    assert (tmp_path / "rollout.gif").stat().st_size > 0


def test_there_is_a_notebook():
    assert NOTEBOOKS
