"""The saved state's format: a run of this version (a committed fixture) resumes, so that a change of
what the training carry holds fails here first; a run of another format is refused by name, and
stays readable by evaluate and load_policy.

When a change of the carry makes `test_a_run_of_this_format_resumes` fail: raise
`checkpoint.STATE_FORMAT`, then remake the fixture with `python tests/test_saved_format.py`."""

import dataclasses
import hashlib
import json
import pathlib
import shutil
import sys

import numpy as np
import pytest

import kdac_jax
from kdac_jax import checkpoint, cli

HERE = pathlib.Path(__file__).resolve().parent
FIXTURE = HERE / "fixtures" / f"run_format{checkpoint.STATE_FORMAT}"
UNRECORDED = HERE / "fixtures" / "run_ee3a940"
FORMAT_1 = HERE / "fixtures" / "run_format1"
"""A run of format 1 (made at df41d82, before the learners' own step counters were retired)."""
SIZES = dict(env="point_mass", num_envs=4, episode_length=20, actor_hidden=(8,), critic_hidden=(8,),
             num_quantiles=4, mc_samples=2, batch_size=8, warmup_steps=40, buffer_size=200,
             update_ratio=0.25, log_every=200, eval_every=200, eval_episodes=2, total_steps=400,
             checkpoint_every=200)


def hashes(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def make_fixture(run_dir: pathlib.Path) -> None:
    """The fixture: a finished run of this version, small enough to commit (~100 KB)."""
    shutil.rmtree(run_dir, ignore_errors=True)
    kdac_jax.train(SIZES, run_dir=run_dir, progress=False)
    (run_dir / ".lock").unlink()


@pytest.fixture
def current_run(tmp_path) -> pathlib.Path:
    assert FIXTURE.is_dir(), (f"no fixture run of saved-state format {checkpoint.STATE_FORMAT}: "
                              "make it with python tests/test_saved_format.py")
    shutil.copytree(FIXTURE, tmp_path / "run")
    return tmp_path / "run"


def test_a_run_of_this_format_resumes(current_run):
    assert checkpoint.saved_format(current_run, 400)["state_format"] == checkpoint.STATE_FORMAT
    summary = kdac_jax.train({"total_steps": 800}, run_dir=current_run, resume=True, progress=False)
    assert summary["finished"] and summary["env_steps"] == 800
    assert checkpoint.saved_format(current_run, 800) == {"state_format": checkpoint.STATE_FORMAT,
                                                         "kdac_jax": checkpoint.package_version()}


@pytest.fixture
def older_run(tmp_path, monkeypatch) -> pathlib.Path:
    """A run saved by a (pretend) kdac-jax 0.0.9 whose carry held a field this version dropped."""
    saved_tree = checkpoint._saved_tree

    def with_a_retired_field(carry, with_buffer):
        tree = saved_tree(carry, with_buffer)
        return {**{f.name: getattr(tree, f.name) for f in dataclasses.fields(tree)},
                "retired_field": np.zeros(3)}

    with monkeypatch.context() as patch:
        patch.setattr(checkpoint, "_saved_tree", with_a_retired_field)
        patch.setattr(checkpoint, "STATE_FORMAT", 0)
        patch.setattr(checkpoint, "package_version", lambda: "0.0.9")
        kdac_jax.train(SIZES, run_dir=tmp_path / "old", progress=False)
    return tmp_path / "old"


def test_a_run_of_an_older_format_is_refused_by_name_and_changes_nothing(older_run, capsys):
    before = hashes(older_run)
    with pytest.raises(checkpoint.OtherFormatError) as refused:
        kdac_jax.train({"total_steps": 800}, run_dir=older_run, resume=True, progress=False)
    message = str(refused.value)
    assert "holds the training state of kdac-jax 0.0.9 (saved-state format 0)" in message
    assert f"(format {checkpoint.STATE_FORMAT}) cannot continue" in message
    assert "retired_field" in message and "python -m kdac_jax.evaluate" in message
    assert "\n" not in message and hashes(older_run) == before
    assert not (older_run / "unrestorable_checkpoints").exists()  # not taken for damage
    capsys.readouterr()
    assert cli.main(["--resume", str(older_run), "--total_steps", "800", "--no_progress"]) == 2
    err = capsys.readouterr().err
    assert "error: checkpoint 400 in" in err and "Traceback" not in err and hashes(older_run) == before


def test_a_run_of_an_older_format_can_still_be_evaluated_and_loaded(older_run):
    from kdac_jax import evaluate

    scores = evaluate.score(older_run)
    assert scores["env_steps"] == 400 and np.isfinite(scores["agents"][0]["eval/episode_return"])
    from kdac_jax.envs import env_sizes

    policy, config = kdac_jax.load_policy(older_run)
    obs_size, action_size = env_sizes(config)
    assert np.asarray(policy(np.zeros((1, obs_size), np.float32))).shape == (1, action_size)


def test_a_run_from_before_the_format_record_resumes_where_its_layout_is_this_one(tmp_path):
    """A run of kdac-jax 0.1.0 at ee3a940 (committed as it was written, by
    `python train.py` with SIZES there): no format item, this layout, so it resumes."""
    run = tmp_path / "run"
    shutil.copytree(UNRECORDED, run)
    assert checkpoint.saved_format(run, 400) == {"state_format": None, "kdac_jax": "0.1.0 or earlier"}
    summary = kdac_jax.train({"total_steps": 800}, run_dir=run, resume=True, progress=False)
    assert summary["finished"] and checkpoint.saved_format(run, 800)["state_format"] == checkpoint.STATE_FORMAT
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 800


def test_a_run_of_a_retired_format_resumes_without_its_retired_leaves(tmp_path):
    """Format 1's carry held each learner's own gradient-step count (`RETIRED_LEAVES`): its run
    resumes, from the parameters it saved, and writes this format from then on."""
    run = tmp_path / "run"
    shutil.copytree(FORMAT_1, run)
    assert checkpoint.saved_format(run, 400)["state_format"] == 1 != checkpoint.STATE_FORMAT
    saved_policy, _ = kdac_jax.load_policy(run, step=400)
    summary = kdac_jax.train({"total_steps": 800}, run_dir=run, resume=True, progress=False)
    assert summary["finished"] and summary["env_steps"] == 800
    assert checkpoint.saved_format(run, 800)["state_format"] == checkpoint.STATE_FORMAT
    obs = np.linspace(-1, 1, 8, dtype=np.float32).reshape(4, 2)
    trained_on, _ = kdac_jax.load_policy(run, step=800)
    assert not np.allclose(np.asarray(trained_on(obs)), np.asarray(saved_policy(obs)))  # it trained on
    from kdac_jax.metrics_log import read_metrics

    records = read_metrics(run)
    steps = [r["env_steps"] for r in records]
    assert steps[:2] == [240, 400] and steps[-1] == 800 and steps == sorted(set(steps))
    assert all(np.isfinite(r["training/critic_loss"]) for r in records[2:])


if __name__ == "__main__":
    make_fixture(FIXTURE)
    print(f"made {FIXTURE} ({sum(p.stat().st_size for p in FIXTURE.rglob('*') if p.is_file()):,} bytes)",
          file=sys.stderr)
