"""Orbax checkpoints: full-state round trip, exact resume, atomic saves, bad checkpoints, export."""

import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import checkpoint, runner
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import make_train

from conftest import tiny_config

TIMING_KEYS = ("training/sps", "training/updates_per_s", "training/compile_s", "wall_s")


def trees_equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))


def deterministic(records):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def fresh_run(tmp_path, name, **overrides):
    config = tiny_config(output_dir=str(tmp_path), run_name=name, **overrides)
    return config, runner.new_run_dir(config)


def test_round_trip_of_full_state(tmp_path):
    config, run_dir = fresh_run(tmp_path, "rt")
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    carry, _ = trainer.train_chunk(carry)
    saver = checkpoint.Checkpointer(run_dir, config)
    step = saver.save(carry)
    saver.close()
    assert step == int(carry.env_steps) == checkpoint.latest_step(run_dir)
    restored = checkpoint.restore(run_dir, trainer.init(jax.random.PRNGKey(42)), config)
    assert trees_equal(restored, carry)  # params, targets, optimiser states, buffer, env, key, counters
    assert checkpoint.load_config(run_dir) == config


def test_checkpoint_without_buffer_keeps_template_buffer(tmp_path):
    config, run_dir = fresh_run(tmp_path, "nobuf", checkpoint_buffer=False)
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    saver = checkpoint.Checkpointer(run_dir, config)
    saver.save(carry)
    saver.close()
    template = trainer.init(jax.random.PRNGKey(1))
    restored = checkpoint.restore(run_dir, template, config)
    assert trees_equal(restored.train_state, carry.train_state)
    assert int(restored.buffer.size) == 0


def test_interrupted_and_resumed_run_is_bit_identical(tmp_path):
    config_a, dir_a = fresh_run(tmp_path, "a", checkpoint_every=400)
    runner.train(config_a, dir_a, progress=False)
    config_b, dir_b = fresh_run(tmp_path, "b", checkpoint_every=400)
    partial = runner.train(config_b, dir_b, progress=False, max_chunks=5)  # stops at env step 1200
    assert not partial["finished"] and checkpoint.latest_step(dir_b) == 1200
    runner.train(config_b, dir_b, resume=True, progress=False)
    template = make_train(config_a).init(jax.random.PRNGKey(0))
    final_a = checkpoint.restore(dir_a, template, config_a)
    final_b = checkpoint.restore(dir_b, template, config_b)
    assert int(final_a.env_steps) == config_a.total_steps
    assert trees_equal(final_a, final_b)
    assert deterministic(read_metrics(dir_a)) == deterministic(read_metrics(dir_b))
    # wall_s counts the whole run: the resumed segment goes on from the first one's last record
    walls = [r["wall_s"] for r in read_metrics(dir_b)]
    assert walls == sorted(walls) and walls[0] > 0


def test_resume_from_earlier_checkpoint_drops_and_rewrites_later_logs(tmp_path):
    config, run_dir = fresh_run(tmp_path, "c", checkpoint_every=800)
    runner.train(config, run_dir, progress=False, max_chunks=4)  # checkpoints 800 and 1000
    shutil.rmtree(checkpoint.checkpoint_dir(run_dir) / "1000")  # as if killed before saving 1000
    assert read_metrics(run_dir)[-1]["env_steps"] == 1000 and checkpoint.latest_step(run_dir) == 800
    runner.train(config, run_dir, resume=True, progress=False, max_chunks=1)
    assert [r["env_steps"] for r in read_metrics(run_dir)] == [400, 600, 800, 1000]


def test_resume_refuses_state_changing_config_and_allows_harmless(tmp_path):
    config, run_dir = fresh_run(tmp_path, "d")
    runner.train(config, run_dir, progress=False, max_chunks=1)
    with pytest.raises(checkpoint.CheckpointError, match="num_quantiles \\(8 -> 16\\)"):
        runner.resume_config(run_dir, {"num_quantiles": 16})
    with pytest.raises(checkpoint.CheckpointError, match="env \\('point_mass' -> 'ant'\\)"):
        runner.resume_config(run_dir, {"env": "ant"})
    assert runner.resume_config(run_dir, {"log_every": 400}).log_every == 400


def test_missing_corrupt_and_empty_checkpoints(tmp_path):
    config, run_dir = fresh_run(tmp_path, "e")
    with pytest.raises(checkpoint.CheckpointError, match="holds no complete checkpoint"):
        checkpoint.load_config(run_dir)
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.load_policy(tmp_path / "nope")
    runner.train(config, run_dir, progress=False, max_chunks=1)
    step_dir = checkpoint.checkpoint_dir(run_dir) / str(checkpoint.latest_step(run_dir))
    for path in (step_dir / "state").rglob("*"):
        if path.is_file() and path.stat().st_size > 0:
            path.write_bytes(b"\0garbage")
    template = make_train(config).init(jax.random.PRNGKey(0))
    with pytest.raises(checkpoint.CheckpointError, match="cannot be restored"):
        checkpoint.restore(run_dir, template, config)


def test_exported_policy_matches_actor(tmp_path):
    config, run_dir = fresh_run(tmp_path, "p")
    runner.train(config, run_dir, progress=False, max_chunks=2)
    policy, saved_config = checkpoint.load_policy(run_dir)
    assert saved_config == config
    trainer = make_train(config)
    carry = checkpoint.restore(run_dir, trainer.init(jax.random.PRNGKey(0)), config)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    np.testing.assert_array_equal(policy(obs), trainer.learner.policy(carry.train_state.actor_params, obs))
    assert policy(obs).shape == (5, 2) and float(jnp.max(jnp.abs(policy(obs)))) <= 1.0
    with pytest.raises(checkpoint.CheckpointError, match=r"seed_index=1 is invalid: the run has 1 seed"):
        checkpoint.load_policy(run_dir, seed_index=1)


KILL_SCRIPT = """
import sys, time
from kdac_jax import checkpoint, runner
from conftest import tiny_config
config = tiny_config(output_dir=sys.argv[1], run_name="k", checkpoint_every=200)
run_dir = runner.new_run_dir(config)
original_save = checkpoint.Checkpointer.save
def slow_save(self, carry):
    print("saving", int(carry.env_steps), flush=True)
    if int(carry.env_steps) == 600:
        # hang just before Orbax's atomic rename: the data is written to a temporary directory only
        from orbax.checkpoint._src.path import atomicity
        async def hang(*args, **kwargs):
            print("in-save", flush=True); time.sleep(600)
        atomicity.AtomicRenameTemporaryPath.finalize = hang
    return original_save(self, carry)
checkpoint.Checkpointer.save = slow_save
runner.train(config, run_dir, progress=False)
"""


def test_kill_during_save_leaves_previous_checkpoint_usable(tmp_path):
    tests_dir = pathlib.Path(__file__).parent
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(tmp_path)], cwd=tests_dir,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONPATH": str(tests_dir.parent)})
    deadline = time.time() + 240
    for line in proc.stdout:
        if line.strip() == "in-save" or time.time() > deadline:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run_dir = tmp_path / "k"
    leftovers = [p.name for p in checkpoint.checkpoint_dir(run_dir).iterdir()]
    assert any("tmp" in name for name in leftovers), leftovers  # the half-written save is there
    assert checkpoint.latest_step(run_dir) == 400  # but restore picks the previous good one
    config = checkpoint.load_config(run_dir)
    restored = checkpoint.restore(run_dir, make_train(config).init(jax.random.PRNGKey(0)), config)
    assert int(restored.env_steps) == 400
    summary = runner.train(config, run_dir, resume=True, progress=False)
    assert summary["finished"] and summary["env_steps"] == config.total_steps


def test_a_write_threads_report_of_a_failed_write_is_dropped_and_others_are_kept(caplog):
    """Orbax's write thread logs a failed write with its traceback (absl, ERROR), possibly after
    the save's quiet spell: the failure is already raised to the caller, so that line is dropped."""
    import errno

    from absl import logging as absl_logging

    checkpoint._drop_closed_loop_reports()
    logger = absl_logging.get_absl_logger()
    for err in (OSError(errno.ENOSPC, "No space left on device"), ValueError("something else")):
        try:
            raise err
        except Exception:
            logger.exception("[thread=x] _SignalingThread.run() raised an exception: %s", err)
    messages = [r.getMessage() for r in caplog.records]
    assert not any("No space left" in m for m in messages)
    assert any("something else" in m for m in messages)
