"""Every notebook runs top to bottom on a tiny checkpoint made here, so none can rot."""

import ctypes.util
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


def execute(path, run_dir, out_dir, monkeypatch) -> str:
    monkeypatch.setenv("KDAC_RUN_DIR", str(run_dir))
    monkeypatch.setenv("KDAC_NOTEBOOK_OUT", str(out_dir))
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(notebook, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    outputs = [o for c in notebook.cells for o in c.get("outputs", [])]
    # no third-party chatter in red: absl's Orbax lines, Orbax's or Brax's UserWarnings
    noise = [line for o in outputs if o.get("name") == "stderr" for line in o.get("text", "").splitlines()
             if "WARNING" in line or "Warning:" in line or "warnings.warn" in line]
    assert not noise, noise
    return "\n".join(o.get("text", "") for o in outputs)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tiny_run, tmp_path, monkeypatch):
    text = execute(path, tiny_run, tmp_path, monkeypatch)
    assert "return over 8 episodes" in text
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    assert (tmp_path / "rollout.gif").stat().st_size > 0


@pytest.mark.xdist_group("mjx_ant")  # the MJX ant smoke test's worker: its run is made once
@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None,
                    reason="headless MuJoCo rendering needs OSMesa (apt-get install libosmesa6)")
def test_notebook_renders_a_mujoco_rollout(mjx_run, tmp_path, monkeypatch):
    run = mjx_run("ant")  # the smoke test's three chunks: a checkpoint is enough to render
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    text = execute(NOTEBOOKS[0], run.run_dir, tmp_path / "out", monkeypatch)
    assert "saved" in text and "rendering is not available" not in text, text
    import imageio.v2 as imageio

    frames = imageio.mimread(tmp_path / "out" / "rollout.gif")
    # the reset's frame and one per step: the barely trained ant stays up for its 30-step time limit
    assert len(frames) == run.config.episode_length + 1 and frames[0].shape[:2] == (240, 320)


def test_there_is_a_notebook():
    assert NOTEBOOKS


def test_notebook_restores_evaluates_and_renders_a_gym_run(tmp_path, monkeypatch):
    """A host-stepped gymnasium run through the same notebook (Box2D renders without OpenGL)."""
    pytest.importorskip("gymnasium")
    config = tiny_config(env="gym:BipedalWalker-v3", num_envs=1, update_ratio=1.0,
                         output_dir=str(tmp_path / "runs"), run_name="gym", total_steps=300,
                         warmup_steps=200, episode_length=50, log_every=100, eval_every=100,
                         eval_episodes=2)
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False)
    text = execute(NOTEBOOKS[0], run_dir, tmp_path / "out", monkeypatch)
    assert "gym:BipedalWalker-v3 obs 24 actions 4" in text and "return over 8 episodes" in text
    assert "rendering is not available" not in text, text
    import imageio.v2 as imageio

    frames = imageio.mimread(tmp_path / "out" / "rollout.gif")
    assert len(frames) > 1 and frames[0].shape[:2] == (400, 600)


def test_notebook_refuses_a_mistyped_run_dir_and_creates_nothing(tmp_path, monkeypatch):
    from nbclient.exceptions import CellExecutionError

    wrong, out = tmp_path / "runs" / "typo", tmp_path / "out"
    with pytest.raises(CellExecutionError, match="holds no run"):
        execute(NOTEBOOKS[0], wrong, out, monkeypatch)
    assert not wrong.exists() and not out.exists()
