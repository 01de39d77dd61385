"""What a run may touch: never a run inside another run's folder, never a user's folder taken by a
resume, never a folder in checkpoints/ that it did not write; and runs that can always be continued
(one that failed before its first checkpoint, one whose newest checkpoint's metadata is damaged)."""

import hashlib
import json
import pathlib
import shutil

import pytest
import yaml

import kdac_jax
from kdac_jax import checkpoint
from kdac_jax import config as config_lib
from kdac_jax.metrics_log import read_metrics
from kdac_jax.run_dir import RunDirError

from conftest import tiny

SMALL = tiny(dict(total_steps=3000, checkpoint_every=1000, keep_checkpoints=3, eval_every=1000))


def hashes(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> pathlib.Path:
    """A finished run with checkpoints at env steps 1000, 2000 and 3000."""
    run_dir = tmp_path_factory.mktemp("finished") / "run"
    kdac_jax.train(SMALL, run_dir=run_dir, progress=False)
    assert checkpoint.own_steps(run_dir) == [1000, 2000, 3000]
    return run_dir


@pytest.fixture
def copy(finished, tmp_path) -> pathlib.Path:
    shutil.copytree(finished, tmp_path / "run", ignore=shutil.ignore_patterns(".lock"))
    return tmp_path / "run"


@pytest.mark.parametrize("inside", ["checkpoints", "sweep", "tb", "unrestorable_checkpoints",
                                    "checkpoints/1000/state", "tb/deeper/still"])
def test_a_new_run_inside_another_runs_folder_is_refused(copy, inside):
    before = hashes(copy)
    with pytest.raises(RunDirError, match=f"lies inside the run directory '{copy}'.*nothing was changed"):
        kdac_jax.train({**SMALL, "output_dir": str(copy / inside), "run_name": "1"}, progress=False)
    assert hashes(copy) == before and not (copy / inside / "1").exists()


def test_a_resume_of_a_run_inside_another_run_is_refused(copy):
    nested = copy / "checkpoints" / "1"  # made by an earlier version, which allowed it
    shutil.copytree(copy, nested, ignore=shutil.ignore_patterns("checkpoints"))
    (nested / "checkpoints").mkdir()
    with pytest.raises(RunDirError, match=f"--resume '{nested}' lies inside the run directory"):
        kdac_jax.train({"total_steps": 4000}, run_dir=nested, resume=True, progress=False)


def test_a_folder_in_checkpoints_that_the_run_did_not_write_stops_a_resume_and_survives(copy):
    user = copy / "checkpoints" / "1"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    before = hashes(copy)
    with pytest.raises(RunDirError, match=r"checkpoints/1 is not a checkpoint of this package.*"
                                          r"nothing was changed: move it out of checkpoints/"):
        kdac_jax.train({"total_steps": 5000, "keep_checkpoints": 2}, run_dir=copy, resume=True,
                       progress=False)
    assert hashes(copy) == before


def test_the_clean_up_removes_only_the_runs_own_checkpoints(copy):
    """keep_checkpoints=2 removes the run's oldest checkpoints and never a folder someone put in
    checkpoints/ while it trained (Orbax's own clean-up took any folder named by a number)."""
    planted = copy / "checkpoints" / "7"

    def plant(record):
        if not planted.exists():
            planted.mkdir()
            (planted / "config.yaml").write_text("a user's")

    kdac_jax.train({"total_steps": 6000, "keep_checkpoints": 2}, run_dir=copy, resume=True,
                   progress=False, progress_fn=plant)
    assert (planted / "config.yaml").read_text() == "a user's"
    assert checkpoint.own_steps(copy) == [5000, 6000] and checkpoint.latest_step(copy) == 6000
    assert checkpoint.foreign_steps(copy) == ["7"]


def test_a_resume_of_a_users_folder_is_refused_with_the_starts_message(tmp_path):
    folder = tmp_path / "mine"
    (folder / "figs").mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(config_lib.to_dict(config_lib.make_config(SMALL))))
    (folder / "notes.txt").write_text("my notes")
    before = hashes(folder)
    with pytest.raises(RunDirError) as started:
        kdac_jax.train({**SMALL, "output_dir": str(tmp_path), "run_name": "mine"}, progress=False)
    with pytest.raises(RunDirError) as resumed:
        kdac_jax.train({}, run_dir=folder, resume=True, progress=False)
    assert str(resumed.value) == str(started.value)
    assert "holds files that are not a run (figs, notes.txt)" in str(resumed.value)
    assert hashes(folder) == before and sorted(p.name for p in folder.iterdir()) == [
        "config.yaml", "figs", "notes.txt"]


def test_a_run_that_failed_before_its_first_checkpoint_resumes_from_env_step_0(tmp_path, finished):
    """A progress_fn that raises at the first record (before any checkpoint): the run dir says so,
    a new start under its name names the one command that continues it, and that resume trains
    from env step 0 to the very run an unbroken one makes."""
    run_dir = tmp_path / "broken"

    def fail(record):
        raise ValueError("the caller's callback failed")

    with pytest.raises(ValueError, match="callback failed"):
        kdac_jax.train(SMALL, run_dir=run_dir, progress=False, progress_fn=fail)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["checkpoint_env_steps"] is None and summary["ended"].startswith("failed: ValueError")
    assert summary["resume_command"] == f"python train.py --resume {run_dir}"
    with pytest.raises(RunDirError, match=f"already holds a run; continue it with: python train.py "
                                          f"--resume {run_dir},"):
        kdac_jax.train({**SMALL, "output_dir": str(tmp_path), "run_name": "broken"}, progress=False)
    resumed = kdac_jax.train({}, run_dir=run_dir, resume=True, progress=False)
    assert resumed["finished"] and resumed["checkpoint_env_steps"] == 3000
    strip = lambda records: [{k: v for k, v in r.items() if not k.startswith(("training/", "wall_s"))}
                             for r in records]
    assert strip(read_metrics(run_dir)) == strip(read_metrics(finished))


def test_a_run_whose_checkpoints_were_lost_is_still_refused(copy):
    for step in checkpoint.own_steps(copy):
        shutil.rmtree(copy / "checkpoints" / str(step))
    with pytest.raises(RunDirError, match="no checkpoint to resume from .*summary.json says the run ended"):
        kdac_jax.train({"total_steps": 4000}, run_dir=copy, resume=True, progress=False)


def _damage(path: pathlib.Path) -> None:
    for file in [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file()):
        file.write_bytes(b"{not json" + b"\0" * 64)


@pytest.mark.parametrize("part", ["config", "state/_METADATA"])
def test_a_damaged_newest_checkpoint_is_moved_aside_twice_over(copy, part, capfd):
    """The newest checkpoint's saved config or its state's tree metadata unreadable: the resume
    goes on from the one before it; the same step damaged again later is kept under a second name."""
    _damage(copy / "checkpoints" / "3000" / part)
    damaged = hashes(copy / "checkpoints" / "3000")
    summary = kdac_jax.train({"total_steps": 4000}, run_dir=copy, resume=True, progress=False)
    err = capfd.readouterr().err
    assert "ERROR:absl" not in err and "resuming from the checkpoint at env step 2,000" in err
    assert "warning: checkpoint 3000 in" in err and "moved it to" in err
    assert summary["finished"] and checkpoint.own_steps(copy) == [2000, 3000, 4000]
    assert hashes(copy / "unrestorable_checkpoints" / "3000") == damaged
    for step in ("3000", "4000"):  # 3000 a second time
        _damage(copy / "checkpoints" / step / part)
    summary = kdac_jax.train({"total_steps": 5000}, run_dir=copy, resume=True, progress=False)
    assert summary["finished"] and checkpoint.latest_step(copy) == 5000
    assert sorted(p.name for p in (copy / "unrestorable_checkpoints").iterdir()) == ["3000", "3000-2", "4000"]
    steps = [r["env_steps"] for r in read_metrics(copy)]
    assert steps == sorted(set(steps)) and steps[-1] == 5000  # each step logged once


def test_an_unreadable_orbax_step_metadata_file_is_worked_around_quietly(copy, capfd):
    """_CHECKPOINT_METADATA is Orbax's record of a step that a restore does not need: with it
    unreadable the checkpoint still restores, without Orbax's ERROR lines."""
    _damage(copy / "checkpoints" / "3000" / "_CHECKPOINT_METADATA")
    summary = kdac_jax.train({"total_steps": 4000}, run_dir=copy, resume=True, progress=False)
    err = capfd.readouterr().err
    assert "ERROR:absl" not in err and "resuming from the checkpoint at env step 3,000" in err
    assert summary["finished"] and not (copy / "unrestorable_checkpoints").exists()


def test_each_rounded_interval_is_announced_as_it_runs(tmp_path, capfd):
    """warmup_steps, log_every, eval_every and checkpoint_every that are not whole vectorised steps
    or whole records: the start says what runs, and the log and checkpoints show exactly that."""
    config = {**SMALL, "warmup_steps": 198, "log_every": 250, "eval_every": 500, "checkpoint_every": 700,
              "total_steps": 2000, "keep_checkpoints": 10}
    kdac_jax.train(config, run_dir=tmp_path / "run", progress=False)
    made = config_lib.make_config(config)
    evals = [r["env_steps"] for r in read_metrics(tmp_path / "run") if r.get("eval/episode_return") is not None]
    assert evals[:3] == made.steps_crossing(500, 3) == [696, 1192, 1688] and evals[-1] == 2000
    assert checkpoint.own_steps(tmp_path / "run")[:2] == made.steps_crossing(700, 2) == [944, 1440]
    err = capfd.readouterr().err
    assert ("warmup_steps=198 runs as 200; log_every=250 logs every 248; eval_every=500 acts at 696, "
            "1,192, 1,688, ...; checkpoint_every=700 acts at 944, 1,440 and the end") in err


def _records_agree(run_dir: pathlib.Path, total_steps: int, finished: bool) -> None:
    summary = json.loads((run_dir / "summary.json").read_text())
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    last = read_metrics(run_dir)[-1]["env_steps"]
    assert saved["total_steps"] == checkpoint.load_config(run_dir).total_steps == total_steps
    assert summary["env_steps"] == last == checkpoint.latest_step(run_dir) == summary["checkpoint_env_steps"]
    assert summary["finished"] is finished and ("resume_command" in summary) is not finished


def test_the_records_describe_the_same_run_after_a_rounding_a_stop_and_a_resume(tmp_path):
    """summary.json, config.yaml, the newest checkpoint's config and the log agree: after a stop
    part-way (total_steps 2,130, which runs as 2,132), then after a resume that extends the run."""
    from kdac_jax import runner

    config = config_lib.make_config({**SMALL, "total_steps": 2130, "output_dir": str(tmp_path),
                                     "run_name": "run"})
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False, max_chunks=5)
    _records_agree(run_dir, 2130, finished=False)
    kdac_jax.train({"total_steps": 2600, "eval_every": 400}, run_dir=run_dir, resume=True, progress=False)
    _records_agree(run_dir, 2600, finished=True)
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["eval_every"] == 400
