"""A run's life through the real CLI: exact step counts, resume of a finished run, extending it,
signals (SIGTERM while training: tests/test_faults.py), one process per run dir, restarting a run that never trained, unrestorable checkpoints,
a full disk and device memory."""

import errno
import hashlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import pytest
import yaml

from kdac_jax import checkpoint, cli, runner
from kdac_jax import run_dir as run_dir_lib
from kdac_jax.metrics_log import MetricsLog, read_metrics

from conftest import cli_flags, flags_for, small_filesystem, tiny_config

ROOT = pathlib.Path(__file__).resolve().parent.parent
SMALL = dict(episode_length=20, actor_hidden=(16,), critic_hidden=(16,), num_quantiles=4,
             mc_samples=2, update_ratio=0.25, eval_episodes=2, buffer_size=2000)
# 1130 is neither a whole number of chunks (200 env steps) nor of vectorised steps (4 envs)
FLAGS = cli_flags(**SMALL, total_steps=1130, eval_every=1000, checkpoint_every=400)
LONG = cli_flags(**SMALL, total_steps=400_000, checkpoint_every=100_000)


def train(*args, timeout=300, cwd=None):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


def start(*args):
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def hashes(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def wait_for_records(run_dir: pathlib.Path, count: int, proc, timeout=180):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if len(read_metrics(run_dir)) >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"no {count} records in {run_dir}: {proc.poll()}")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished")
    proc = train(*FLAGS, "--output_dir", str(out), "--run_name", "run")
    assert proc.returncode == 0, proc.stderr
    return out / "run", proc


def test_chunk_lengths_end_the_run_exactly():
    config = tiny_config(total_steps=1130, num_envs=4, warmup_steps=200, log_every=200)
    assert config.end_env_steps == 1132  # whole vectorised steps of 4 envs, never whole chunks
    lengths = config.chunk_lengths(config.warmup_env_steps * config.num_envs)
    assert lengths == [50] * 4 + [33] and 200 + 4 * sum(lengths) == 1132
    assert config.chunk_lengths(1000) == [33] and config.chunk_lengths(1132) == []
    # a stop between pieces of a chunk: the rest of that chunk first, so records stay at 200 + 200 k
    assert config.chunk_lengths(604) == [49, 50, 33] and config.chunk_lengths(972) == [7, 33]


def test_total_steps_is_honoured_in_logs_and_summary(finished):
    run_dir, proc = finished
    assert "total_steps=1,130 runs as 1,132 env steps" in proc.stderr
    assert proc.stdout.strip().endswith(f"run dir {run_dir}")
    steps = [r["env_steps"] for r in read_metrics(run_dir)]
    assert steps == [400, 600, 800, 1000, 1132]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == 1132 and summary["eval_env_steps"] == 1132
    assert checkpoint.latest_step(run_dir) == 1132
    # no TTY: one plain line per chunk, and the compile announced and timed
    assert "compiling the training chunk" in proc.stderr and "compiled in" in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("run: ")]
    assert len(lines) == 5 and lines[-1].startswith("run: 1,132/1,132 env steps")
    assert all("steps/s" in line and "ETA" in line for line in lines)
    assert "import warp" not in proc.stdout + proc.stderr


def test_resume_of_a_finished_run_changes_nothing_then_extends_it(finished, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(finished[0], run_dir)
    before = hashes(run_dir)
    proc = train("--resume", str(run_dir))
    assert proc.returncode == 0, proc.stderr
    assert "finished at 1,132 of 1,132 env steps; nothing to do" in proc.stderr
    assert "compiling" not in proc.stderr and hashes(run_dir) == before
    first = json.loads((run_dir / "summary.json").read_text())

    # a hand edit of config.yaml is not what a resume reads: it says so before compiling, trains
    # the checkpoint's value and records that one
    trained_lr = yaml.safe_load((run_dir / "config.yaml").read_text())["actor_lr"]
    edited = (run_dir / "config.yaml").read_text().replace(f"actor_lr: {trained_lr}\n", "actor_lr: 0.123\n")
    assert "actor_lr: 0.123" in edited
    (run_dir / "config.yaml").write_text(edited)
    # the extension also switches the products to bfloat16: the parameters are float32 either way
    proc = train("--resume", str(run_dir), "--total_steps", "1500", "--matmul_dtype", "bfloat16",
                 "--no_progress")
    assert proc.returncode == 0, proc.stderr
    warning = next(line for line in proc.stderr.splitlines() if "differs from the config saved" in line)
    assert f"actor_lr (config.yaml 0.123, checkpoint {trained_lr!r})" in warning, warning
    assert "--actor_lr 0.123" in warning and "matmul_dtype" not in warning and "total_steps" not in warning
    assert proc.stderr.index(warning) < proc.stderr.index("compiling")
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["actor_lr"] == trained_lr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == 1500 and checkpoint.latest_step(run_dir) == 1500
    assert "matmul_dtype: bfloat16" in (run_dir / "config.yaml").read_text()
    assert "matmul_dtype=bfloat16 on the CPU: the rounded operands are widened" in proc.stderr
    records = read_metrics(run_dir)
    # the extension first completes the chunk the old end cut short: records on the run's grid
    assert [r["env_steps"] for r in records][-4:] == [1132, 1200, 1400, 1500]
    # times add up over both segments
    assert summary["wall_s"] > first["wall_s"] and summary["compile_s"] > first["compile_s"]
    assert all(b["wall_s"] > a["wall_s"] for a, b in zip(records, records[1:]))
    # it says where it resumed, shows the evaluation it resumed after, and both compile times
    assert "resuming from the checkpoint at env step 1,132 of 1,500" in proc.stderr
    first_line = next(line for line in proc.stderr.splitlines() if line.startswith("run: "))
    assert f"last eval {first['eval/episode_return']:.1f}" in first_line, first_line
    assert (f"compile and warmup {summary['compile_s']:.1f} s in all segments, "
            f"{summary['segment_compile_s']:.1f} s in this one") in proc.stdout
    assert 0 < summary["segment_compile_s"] < summary["compile_s"]


def test_a_config_yaml_that_does_not_read_or_agree_with_the_checkpoint_is_named(finished, tmp_path):
    """What a resume would warn of, read from the run's files alone (no compile): nothing for the
    run as it was written, the reason for a file that is no longer YAML, the fields that differ."""
    run_dir = tmp_path / "run"
    shutil.copytree(finished[0], run_dir)
    assert run_dir_lib.edited_config_note(run_dir) is None
    text = (run_dir / "config.yaml").read_text()
    (run_dir / "config.yaml").write_text(text + "discount: [\n")
    note = run_dir_lib.edited_config_note(run_dir)
    assert note.startswith(f"warning: {run_dir / 'config.yaml'} cannot be read") and "not valid YAML" in note
    assert "\n" not in note and "never config.yaml" in note
    (run_dir / "config.yaml").write_text(text.replace("discount: 0.99\n", "discount: 0.5\n"))
    note = run_dir_lib.edited_config_note(run_dir)
    assert "at env step 1,132 in discount (config.yaml 0.5, checkpoint 0.99)" in note, note


def test_signal_while_compiling_exits_cleanly_and_the_dir_starts_again(tmp_path):
    proc = start(*FLAGS, "--output_dir", str(tmp_path), "--run_name", "c")
    deadline = time.time() + 120
    while not (tmp_path / "c" / "config.yaml").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # inside the compile (about 10 s here)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == cli.EXIT_INTERRUPTED, err
    assert "interrupted before training started" in err and "Traceback" not in err
    assert not read_metrics(tmp_path / "c") and checkpoint.latest_step(tmp_path / "c") is None
    again = train(*FLAGS, "--output_dir", str(tmp_path), "--run_name", "c")  # no --resume needed
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["env_steps"] == 1132


def test_second_signal_stops_at_once_and_leaves_a_resumable_run(tmp_path):
    proc = start(*LONG, "--output_dir", str(tmp_path), "--run_name", "t")
    wait_for_records(tmp_path / "t", 2, proc)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.05)  # in the current chunk, or in the checkpoint save after it
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == cli.EXIT_INTERRUPTED, err
    assert "Traceback" not in err and ("stopped at once" in err or "interrupted: saved" in err)
    step = checkpoint.latest_step(tmp_path / "t") or 0  # none if the save itself was cut
    resumed = train("--resume", str(tmp_path / "t"), "--total_steps", str(step + 400))
    assert resumed.returncode == 0, resumed.stderr
    steps = [r["env_steps"] for r in read_metrics(tmp_path / "t")]
    assert steps == sorted(set(steps)) and steps[-1] == step + 400


@pytest.mark.parametrize("signum, after_s", [(signal.SIGINT, 0.3), (signal.SIGINT, 1.5),
                                             (signal.SIGHUP, 0.3)])
def test_signal_while_starting_up_exits_cleanly(tmp_path, signum, after_s):
    """Imports (jaxlib, numpy, mujoco) and config: a KeyboardInterrupt raised inside a C
    extension's import would turn into an ImportError or an abort; train.py stops at once instead,
    and says so for a closed terminal (SIGHUP) as for Ctrl-C."""
    proc = start(*FLAGS, "--output_dir", str(tmp_path), "--run_name", "u")
    time.sleep(after_s)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    assert "interrupted" in err and "Traceback" not in err


def test_ctrl_c_while_the_default_ant_run_compiles_exits_130(tmp_path):
    """The paper-sized ant run (its compile takes minutes on a CPU) once ended in SIGSEGV here."""
    proc = start("--env", "ant", "--output_dir", str(tmp_path), "--run_name", "a", "--no_progress")
    deadline = time.time() + 120
    while not (tmp_path / "a" / "config.yaml").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == cli.EXIT_INTERRUPTED, err
    assert "interrupted before training started" in err and "Traceback" not in err


def test_a_run_dir_is_owned_by_one_process(tmp_path):
    run_dir = tmp_path / "o"
    first = start(*LONG, "--output_dir", str(tmp_path), "--run_name", "o")
    wait_for_records(run_dir, 2, first)
    second = train("--resume", str(run_dir))
    assert second.returncode == 2, second.stderr
    assert f"is in use by another process (pid {first.pid})" in second.stderr
    assert "Traceback" not in second.stderr
    again = train(*LONG, "--output_dir", str(tmp_path), "--run_name", "o")
    assert again.returncode == 2 and "already holds a run" in again.stderr
    wait_for_records(run_dir, 4, first)  # the first run goes on writing its own log
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=120)
    assert first.returncode == cli.EXIT_INTERRUPTED, err
    records = read_metrics(run_dir)
    steps = [r["env_steps"] for r in records]
    assert steps == sorted(steps) and len(steps) >= 4 and steps[-1] == checkpoint.latest_step(run_dir)
    run_dir_lib.claim(run_dir)  # the OS dropped the lock with the process
    run_dir_lib.release(run_dir)


def test_resume_falls_back_to_the_newest_checkpoint_that_restores(finished, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(finished[0], run_dir)
    newest = run_dir / "checkpoints" / "1132"
    for path in (newest / "state").rglob("*"):
        if path.is_file() and path.stat().st_size > 16:
            path.write_bytes(b"\0" * path.stat().st_size)
    corrupt = hashes(newest)
    proc = train("--resume", str(run_dir), "--total_steps", "1500")
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines()
                if line.startswith("warning:") and "checkpoint" in line]
    assert len(warnings) == 1 and "checkpoint 1132 in" in warnings[0]
    assert "resuming from checkpoint 800" in warnings[0] and "ERROR:absl" not in proc.stderr
    # one line naming the step and the reason, not TensorStore's spec dump
    assert len(warnings[0]) < 700 and "tensorstore_spec" not in proc.stderr, warnings[0]
    assert "\n" not in warnings[0] and "resuming from the checkpoint at env step 800" in proc.stderr
    moved = run_dir / "unrestorable_checkpoints" / "1132"
    assert hashes(moved) == corrupt  # kept as it was, out of the way
    assert [r["env_steps"] for r in read_metrics(run_dir)] == [400, 600, 800, 1000, 1200, 1400, 1500]
    assert checkpoint.latest_step(run_dir) == 1500


def test_full_disk_stops_with_a_message_and_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    write = MetricsLog.write

    def write_until_full(self, env_steps, metrics):
        if env_steps > 800:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(self, env_steps, metrics)

    monkeypatch.setattr(MetricsLog, "write", write_until_full)
    assert cli.main([*FLAGS, "--output_dir", str(tmp_path), "--run_name", "d"]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "error: cannot write to run directory" in err and "No space left on device" in err
    assert "last good checkpoint: env step 800" in err
    assert checkpoint.latest_step(tmp_path / "d") == 800
    config = runner.resume_config(tmp_path / "d", {})
    template = runner.make_train(config).init(jax.random.PRNGKey(0))
    assert int(checkpoint.restore(tmp_path / "d", template, config).env_steps) == 800


@pytest.mark.parametrize("limit", ["full_disk", "file_size"])
def test_a_real_full_disk_or_file_size_limit_is_one_line_and_a_truthful_run_dir(tmp_path, limit):
    """A 1 MB tmpfs that the checkpoints fill, or `ulimit -f` that a checkpoint file outgrows:
    exit 2, one error line naming the last good checkpoint, no traceback, and a summary.json
    saying why the run ended (the half-written checkpoint's space is given back first)."""
    flags = [*cli_flags(**{**SMALL, "buffer_size": 4000}, total_steps=4000, checkpoint_every=200,
                        keep_checkpoints=50), "--run_name", "d"]
    with small_filesystem(tmp_path / "disk", size="1m" if limit == "full_disk" else "64m") as disk:
        command = [sys.executable, str(ROOT / "train.py"), *flags, "--output_dir", str(disk)]
        env = dict(os.environ)
        if limit == "file_size":  # KiB: config, log and events fit; a checkpoint's buffer does not
            command = ["bash", "-c", 'ulimit -f 40 && exec "$@"', "bash", *command]
            env["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # it would cut the suite's cache files short
        proc = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 2, proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
        errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "error: cannot write to run directory" in errors[0], proc.stderr[-3000:]
        run_dir = disk / "d"
        saved = checkpoint.latest_step(run_dir)
        kept = f"last good checkpoint: env step {saved}" if saved else "no checkpoint had been saved yet"
        assert kept in errors[0], errors[0]
        if saved or read_metrics(run_dir):  # a run that logged says how it ended
            summary = json.loads((run_dir / "summary.json").read_text())
            assert summary["ended"].startswith("cannot write: ") and not summary["finished"]
        assert not list(checkpoint.checkpoint_dir(run_dir).glob("*tmp*"))


def test_out_of_device_memory_names_the_sizes_and_leaves_no_run_dir(tmp_path, monkeypatch, capsys):
    def make_train(config):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 1.00TiB")

    monkeypatch.setattr(runner, "make_train", make_train)
    assert cli.main([*FLAGS, "--output_dir", str(tmp_path), "--run_name", "m"]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "error: out of memory for this run (num_envs=4, num_seeds=1, buffer_size=2,000" in err
    assert "critic_hidden=[16], num_quantiles=4, mc_samples=2)" in err  # KDAC's own sizes too
    assert not (tmp_path / "m").exists()
    # TQC's critics are named where they make the program large (2,000 critics: 737 GB)
    assert cli.main([*flags_for(FLAGS, ["--algorithm", "tqc"]), "--algorithm", "tqc", "--num_critics", "2000", "--output_dir",
                     str(tmp_path), "--run_name", "t"]) == cli.EXIT_BAD_INPUT
    assert "num_critics=2000, num_quantiles=4)" in capsys.readouterr().err


def test_a_stop_in_the_last_chunk_leaves_a_summary_and_the_resume_has_nothing_to_do(tmp_path):
    """SIGTERM while the last chunk trains: every step is done and saved, and summary.json says the
    run finished and how it ended; a later --resume changes nothing."""
    config = tiny_config(**SMALL, total_steps=1130, eval_every=1000, checkpoint_every=400,
                         output_dir=str(tmp_path), run_name="last")
    run_dir = runner.new_run_dir(config)

    def on_record(record):
        if record["env_steps"] >= config.end_env_steps:  # the last chunk has run, not yet saved
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(runner.Stopped):
        runner.train(config, run_dir, progress=False, on_record=on_record)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["ended"] == "stopped by SIGTERM"
    assert summary["env_steps"] == config.end_env_steps == checkpoint.latest_step(run_dir)
    before = hashes(run_dir)
    again = train("--resume", str(run_dir))
    assert again.returncode == 0 and "nothing to do" in again.stderr, again.stderr
    assert hashes(run_dir) == before


def test_a_finished_run_without_its_summary_gets_it_back_on_resume(finished, tmp_path):
    """A run dir from before summaries were written at every stop: all steps done, no summary."""
    shutil.copytree(finished[0], tmp_path / "r")
    (tmp_path / "r" / "summary.json").unlink()
    again = train("--resume", "r", cwd=tmp_path)  # a relative path: the summary records where it is
    assert again.returncode == 0, again.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["finished"] and summary["ended"] == "finished" and summary["env_steps"] == 1132
    assert summary["run_dir"] == str(tmp_path / "r")
    assert "resume_command" not in summary


def test_sighup_saves_like_sigterm_and_the_summary_says_so(tmp_path):
    proc = start(*LONG, "--output_dir", str(tmp_path), "--run_name", "h")
    wait_for_records(tmp_path / "h", 2, proc)
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGHUP, err
    assert "interrupted: saved checkpoint" in err and "Traceback" not in err
    command = f"python train.py --resume {(tmp_path / 'h').resolve()}"
    assert f"; continue it with: {command}\n" in err
    summary = json.loads((tmp_path / "h" / "summary.json").read_text())
    assert not summary["finished"] and summary["ended"] == "stopped by SIGHUP"
    assert summary["resume_command"] == command
    assert summary["env_steps"] == checkpoint.latest_step(tmp_path / "h")


def test_a_failed_start_never_removes_a_folder_it_did_not_make(tmp_path, monkeypatch, capsys):
    """A run dir left by an attempt stopped while compiling (config.yaml and its lock file) is
    started again in place; when that start fails, the folder stays: this process did not make it."""
    def make_train(config):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 1.00TiB")

    earlier = tmp_path / "m"
    earlier.mkdir()
    (earlier / "config.yaml").write_text("env: point_mass\n")
    (earlier / run_dir_lib.LOCK_FILE).write_text("")
    monkeypatch.setattr(runner, "make_train", make_train)
    assert cli.main([*FLAGS, "--output_dir", str(tmp_path), "--run_name", "m"]) == cli.EXIT_BAD_INPUT
    assert "error: out of memory" in capsys.readouterr().err
    assert earlier.is_dir() and (earlier / "config.yaml").is_file()


def test_a_log_cut_mid_line_keeps_every_complete_record_and_says_what_was_lost(tmp_path):
    flags = cli_flags(**SMALL, total_steps=3000, log_every=200, eval_every=1000, checkpoint_every=2400)
    first = train(*flags, "--output_dir", str(tmp_path), "--run_name", "r")
    assert first.returncode == 0, first.stderr
    log = tmp_path / "r" / "metrics.jsonl"
    data = log.read_bytes()
    cut = data.index(b"\n", len(data) // 2) + 1 + 20  # 20 bytes into a line past the middle
    log.write_bytes(data[:cut])
    complete = read_metrics(tmp_path / "r")
    again = train("--resume", str(tmp_path / "r"), "--total_steps", "3400")
    assert again.returncode == 0, again.stderr
    assert "incomplete line (20 bytes); it was dropped" in again.stderr
    assert f"metrics.jsonl stops at env step {complete[-1]['env_steps']:,}" in again.stderr
    records = read_metrics(tmp_path / "r")
    assert records[:len(complete)] == complete  # every complete record is kept, unchanged
    assert records[-1]["env_steps"] == 3400


@pytest.mark.parametrize("error", [
    jax.errors.JaxRuntimeError("INTERNAL: Failed to allocate 16.0GiB: Out of memory"),
    MemoryError()], ids=["internal_out_of_memory", "host_memory_error"])
def test_every_form_of_out_of_memory_is_a_clear_error(tmp_path, monkeypatch, capsys, error):
    def make_train(config):
        raise error

    monkeypatch.setattr(runner, "make_train", make_train)
    assert cli.main([*FLAGS, "--output_dir", str(tmp_path), "--run_name", "m"]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("error: out of memory for this run (num_envs=4") == 1 and "Traceback" not in err
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("signum, again", [
    (signal.SIGINT, "Ctrl-C again"), (signal.SIGTERM, "a second SIGTERM or Ctrl-C"),
    (signal.SIGHUP, "a second SIGHUP or Ctrl-C")])
@pytest.mark.parametrize("saved, says", [
    (False, "once, and no checkpoint is saved yet: what this process trained is lost)"),
    (True, "once and keeps the last saved one)")])
def test_the_first_stop_says_what_a_second_one_keeps(capsys, saved, says, signum, again):
    """The advice names the signal received: Ctrl-C is no second press after a SIGTERM."""
    stop = runner._StopRequests(exit_at_once=False)
    try:
        stop.training, stop.saved = True, saved
        stop._first(signum, None)
        assert stop.signum == signum
        assert f"stopping after the current chunk, then saving a checkpoint ({again} stops at {says}" \
            in capsys.readouterr().err
    finally:
        stop.restore()


def test_write_failures_are_told_from_other_errors():
    """Orbax's failed writes read as write failures; a device running out of memory (XLA's
    RESOURCE_EXHAUSTED too) or any other error does not, so its own message reaches the user."""
    full = ValueError('RESOURCE_EXHAUSTED: Error writing "buffer.obs/0.0" in OCDBT database at local '
                      'file "/d/checkpoints/1400.orbax-checkpoint-tmp/": No space left on device')
    big = ValueError('OUT_OF_RANGE: Error writing "x" ...: Failed to write 228 bytes to file 17: File too large')
    assert runner.write_failure(full) == "no space left on the device"
    assert runner.write_failure(big) == "a file grew past the file-size limit"
    assert runner.write_failure(OSError(errno.ENOSPC, "No space left on device")) == "No space left on device"
    device = jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 4.0GiB")
    assert runner.write_failure(device) is None and cli.is_out_of_memory(device)
    assert runner.write_failure(RuntimeError("my callback broke")) is None


def test_orbax_background_log_of_a_failed_write_is_dropped_and_other_errors_pass(tmp_path, caplog):
    """A checkpoint write that fails in Orbax's background thread is logged there by absl with its
    traceback, then raised again in the run's thread, which reports it in one line: once a run
    has started, absl's logger drops that record (and only records carrying a write failure)."""
    from absl import logging as absl_logging

    config = tiny_config(output_dir=str(tmp_path), run_name="r", total_steps=400)
    runner.train(config, runner.new_run_dir(config), progress=False)
    caplog.clear()
    for raised in (ValueError('RESOURCE_EXHAUSTED: Error writing local file "/d/_sharding": Failed to '
                              'write 2557 bytes to file 5: No space left on device'),
                   RuntimeError("my callback broke")):
        try:
            raise raised
        except type(raised):
            absl_logging.exception("_SignalingThread.run() raised an exception: %s", raised)
    logged = [r for r in caplog.records if r.name == "absl"]
    assert [str(r.exc_info[1]) for r in logged] == ["my callback broke"]  # with its traceback
