"""Every file the package writes whole goes through `files.atomic_path`: a new file beside the
destination, renamed onto it. So a crash before the rename leaves the old file whole (simulated
here by a rename that fails), and a destination that is a symlink to a file the package does not own
is replaced, never written through. Each writer is tried: run configs, summaries, rewritten logs,
evaluate's JSON and video, plots."""

import json
import os
import pathlib
import shutil

import numpy as np
import pytest

from kdac_jax import checkpoint, evaluate, files, plots, runner
from kdac_jax import run_dir as run_dir_lib

from conftest import tiny_config

FIXTURE = pathlib.Path(__file__).resolve().parent / "fixtures" / f"run_format{checkpoint.STATE_FORMAT}"


def _config_yaml(folder: pathlib.Path) -> pathlib.Path:
    """new_run_dir writing config.yaml into a stopped attempt (config.yaml and .lock only)."""
    run = folder / "attempt"
    if not run.exists():
        run.mkdir()
        (run / "config.yaml").write_text("old: true\n")
        (run / run_dir_lib.LOCK_FILE).touch()
    run_dir_lib.new_run_dir(tiny_config(output_dir=str(folder), run_name="attempt"))
    run_dir_lib.release(run)
    return run / "config.yaml"


def _summary(folder: pathlib.Path) -> pathlib.Path:
    run_dir_lib.write_summary(folder, {"env_steps": 1})
    return folder / "summary.json"


def _log(folder: pathlib.Path) -> pathlib.Path:
    log = folder / "metrics.jsonl"
    if not log.exists():
        log.write_text("".join(json.dumps({"env_steps": step}) + "\n" for step in (1, 2, 3)))
    runner._keep_metrics_up_to(folder, 2)  # a resume drops the records past its checkpoint
    return log


def _scores(folder: pathlib.Path) -> pathlib.Path:
    run = folder / "run"
    if not run.exists():
        shutil.copytree(FIXTURE, run)
    assert evaluate.main([str(run), "--episodes", "1", "--json", str(folder / "scores.json")]) == 0
    return folder / "scores.json"


def _video(folder: pathlib.Path) -> pathlib.Path:
    return evaluate.save_video([np.zeros((8, 8, 3), np.uint8)] * 2, folder / "rollout.gif")


def _plot(folder: pathlib.Path) -> pathlib.Path:
    return plots.plot_learning_curves({"a": [FIXTURE]}, folder / "curves.png")


WRITERS = {"config": _config_yaml, "summary": _summary, "log": _log, "scores": _scores,
           "video": _video, "plot": _plot}


@pytest.mark.parametrize("writer", WRITERS)
def test_a_crash_before_the_rename_leaves_the_old_file_whole(writer, tmp_path, monkeypatch):
    path = WRITERS[writer](tmp_path)  # the path it writes, found by one write
    old = path.read_bytes()
    before = sorted(p.name for p in path.parent.iterdir())

    def crash(src, dst):
        raise OSError(5, "simulated crash before the rename")

    monkeypatch.setattr(files.os, "replace", crash)
    with pytest.raises((OSError, run_dir_lib.RunDirError, SystemExit)):
        WRITERS[writer](tmp_path)
    assert path.read_bytes() == old
    assert sorted(p.name for p in path.parent.iterdir()) == before  # no temporary file left


@pytest.mark.parametrize("writer", WRITERS)
def test_a_symlinked_destination_is_replaced_not_written_through(writer, tmp_path):
    path = WRITERS[writer](tmp_path)  # the path it writes, found by one write
    victim = tmp_path / "elsewhere" / "users_file"
    victim.parent.mkdir()
    victim.write_bytes(b"the user's own data")
    path.unlink()
    path.symlink_to(victim)
    WRITERS[writer](tmp_path)
    assert victim.read_bytes() == b"the user's own data"
    assert path.is_file() and not path.is_symlink()


def test_a_temporary_name_never_truncates_an_existing_file(tmp_path):
    """The temporary file is made with O_EXCL: a file already bearing the first free name (a
    user's, or one a kill left) is stepped over, not truncated."""
    target = tmp_path / "summary.json"
    squatter = tmp_path / f".summary{files.PARTIAL}0.json"
    squatter.write_text("someone's")
    files.write_atomic(target, "{}")
    assert squatter.read_text() == "someone's" and target.read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == [squatter.name, "summary.json"]


def test_a_new_file_gets_the_usual_permissions(tmp_path):
    files.write_atomic(tmp_path / "a.json", "{}")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~umask
