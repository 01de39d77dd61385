"""NaN/Inf guard and signals: stop with a clear message, keep the last good checkpoint."""

import dataclasses
import json
import pathlib
import re
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax import checkpoint, cli, runner
from kdac_jax.agent import CHUNK_LENGTH, CompiledChunk
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import make_train

from conftest import cli_flags, memory_cgroup, small_filesystem, tiny_config

ROOT = pathlib.Path(__file__).resolve().parent.parent


def nan_injecting_make_train(from_env_steps: int, part: str):
    """make_train whose compiled chunk first turns the critic's (or actor's) parameters to NaN once the
    carry has reached `from_env_steps`: the trainer's own finiteness check must catch it."""

    def make(config):
        trainer = make_train(config)
        field = f"{part}_params"

        def poisoned_chunk(carry, num_env_steps):
            bad = carry.env_steps >= from_env_steps
            params = jax.tree.map(lambda x: jnp.where(bad, jnp.nan, x),
                                  getattr(carry.train_state, field))
            carry = carry.replace(train_state=carry.train_state.replace(**{field: params}))
            return trainer.train_chunk(carry, num_env_steps)

        poisoned = jax.jit(poisoned_chunk)
        compile_chunk = lambda carry: CompiledChunk(poisoned.lower(carry, CHUNK_LENGTH).compile(),
                                                    config.chunk_env_steps)
        return dataclasses.replace(trainer, compile_chunk=compile_chunk)

    return make


@pytest.mark.parametrize("part", ["critic", "actor"])
def test_nan_stops_run_and_keeps_last_good_checkpoint(tmp_path, monkeypatch, part):
    config = tiny_config(output_dir=str(tmp_path), run_name="nan", checkpoint_every=400)
    run_dir = runner.new_run_dir(config)
    monkeypatch.setattr(runner, "make_train", nan_injecting_make_train(800, part))
    with pytest.raises(runner.NonFiniteError,
                       match=f"non-finite .*{part} .* env step 1000; .*last good checkpoint: env step 800"):
        runner.train(config, run_dir, progress=False)
    assert checkpoint.latest_step(run_dir) == 800
    assert read_metrics(run_dir)[-1]["env_steps"] == 800  # the bad chunk is not logged
    restored = checkpoint.restore(run_dir, make_train(config).init(jax.random.PRNGKey(0)), config)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(restored.train_state))


def test_cli_exits_nonzero_on_nan(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(runner, "make_train", nan_injecting_make_train(400, "critic"))
    args = [*cli_flags(total_steps=1000), "--output_dir", str(tmp_path)]
    assert cli.main(args) == cli.EXIT_DIVERGED
    err = capsys.readouterr().err
    # the parts named in alphabetical order (the NaN critic makes the actor's loss NaN too)
    assert re.search(r"error: non-finite (actor and )?critic loss or parameters", err), err
    assert "env step 600" in err


def test_diverging_resume_leaves_the_saved_config_as_it_was(tmp_path, monkeypatch, capsys):
    """A resume whose override diverges in its first chunk keeps config.yaml naming what the kept
    checkpoint was trained with, not the override."""
    args = [*cli_flags(total_steps=1000), "--output_dir", str(tmp_path), "--run_name", "r"]
    assert cli.main(args) == 0
    saved = (tmp_path / "r" / "config.yaml").read_bytes()
    monkeypatch.setattr(runner, "make_train", nan_injecting_make_train(0, "actor"))
    resume = ["--resume", str(tmp_path / "r"), "--total_steps", "1400", "--actor_lr", "1e3"]
    assert cli.main(resume) == cli.EXIT_DIVERGED
    assert re.search(r"non-finite actor( and critic)? loss or parameters in the chunk ending at "
                     r"env step 1200", capsys.readouterr().err)
    assert (tmp_path / "r" / "config.yaml").read_bytes() == saved


def test_sigterm_saves_checkpoint_of_the_last_logged_chunk(tmp_path):
    """SIGTERM (what batch schedulers send) is handled as the first Ctrl-C is: the run stops after
    the current chunk with a checkpoint (SIGINT: tests/test_run_lifecycle.py)."""
    args = [sys.executable, str(ROOT / "train.py"), *cli_flags(
        total_steps=200000, checkpoint_every=100000), "--output_dir", str(tmp_path), "--run_name", "c"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = tmp_path / "c" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "interrupted: saved checkpoint at env step" in err and "Traceback" not in err
    step = checkpoint.latest_step(tmp_path / "c")
    assert step is not None and step >= 600
    assert step == json.loads(metrics.read_text().splitlines()[-1])["env_steps"]


KILL_FLAGS = cli_flags(total_steps=6000, episode_length=20, actor_hidden=(16,), critic_hidden=(16,),
                       num_quantiles=4, mc_samples=2, update_ratio=0.25, eval_episodes=2,
                       buffer_size=2000, checkpoint_every=200)  # test_run_lifecycle's sizes: shared programs


KILLS = 4
"""Each kill costs a start of train.py (its imports, traces and cached programs: about 4 s)."""


def test_random_sigkills_then_resume_equal_uninterrupted_run(tmp_path):
    """SIGKILL at random moments (checkpoints are saved every chunk, so many kills land mid-save),
    resume after each; the final state and logs equal a run that was never interrupted."""
    import random

    from kdac_jax import config as config_lib

    rng = random.Random(0)
    run_dir, metrics = tmp_path / "k", tmp_path / "k" / "metrics.jsonl"
    records = lambda: len(metrics.read_text().splitlines()) if metrics.exists() else 0
    kills = 0
    while kills < KILLS:
        args = ["--resume", str(run_dir)] if run_dir.exists() else [
            *KILL_FLAGS, "--output_dir", str(tmp_path), "--run_name", "k"]
        proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        start, deadline = records(), time.time() + 120
        while proc.poll() is None and records() <= start and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.1))  # soon after a record: often mid-save, and a few chunks at most
        if proc.poll() is not None:
            break  # finished before this kill
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        kills += 1
    assert kills == KILLS, f"the run finished before {KILLS} kills; make it longer"
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(run_dir)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr

    config = config_lib.from_dict(config_lib.load_yaml(run_dir / "config.yaml"))
    reference_dir = runner.new_run_dir(dataclasses.replace(config, run_name="ref"))
    runner.train(dataclasses.replace(config, run_name="ref"), reference_dir, progress=False)
    template = make_train(config).init(jax.random.PRNGKey(0))
    killed = checkpoint.restore(run_dir, template, config)
    reference = checkpoint.restore(reference_dir, template, config)
    assert int(killed.env_steps) == config.total_steps
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), killed, reference)
    assert all(jax.tree.leaves(same))
    timing = ("training/sps", "training/updates_per_s", "training/compile_s", "wall_s")
    strip = lambda rs: [{k: v for k, v in r.items() if k not in timing} for r in rs]
    assert strip(read_metrics(run_dir)) == strip(read_metrics(reference_dir))


def test_a_cgroup_memory_limit_refuses_a_buffer_that_the_host_could_hold(tmp_path):
    """Under a 3 GiB cgroup (a container's or a batch job's --mem), a 4.5 GiB replay buffer is
    refused before anything is allocated, where the host's free memory alone would pass it."""
    with memory_cgroup(3 * 2**30) as enter:
        proc = subprocess.run([sys.executable, "train.py", *cli_flags(buffer_size=150_000_000),
                               "--output_dir", str(tmp_path)], cwd=pathlib.Path(__file__).parent.parent,
                              preexec_fn=enter, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "buffer_size=150,000,000 is too large here" in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.iterdir())
