"""The Python edge of a run: drives jitted chunks, evaluation, checkpoints, logs and the progress bar.

Every schedule (evaluation, checkpoints, eval keys) is a function of the carry's env step counter, so
a resumed run repeats exactly what an uninterrupted one does.
"""

import concurrent.futures
import contextlib
import dataclasses
import itertools
import json
import logging
import os
import pathlib
import signal
import sys
import threading
import time

import jax
import numpy as np
import yaml
from tqdm import tqdm

from kdac_jax import algorithms, checkpoint, pacing
from kdac_jax import config as config_lib
from kdac_jax.envs import LOCAL_ENVS, make_vector_env
from kdac_jax.evaluation import make_action_baseline
from kdac_jax.files import write_atomic
from kdac_jax.metrics_log import MetricsLog, WandbLog, incomplete_tail, read_metrics
from kdac_jax.records import SettingLogs, by_setting
from kdac_jax.run_dir import (RunDirError, claim, edited_config_note, finished_at, new_run_dir, release,
                              resume_command, resume_config, summarize, write_setting_dirs, write_summary)
from kdac_jax.trainer import abstract_like, eval_key, initial_key, make_train

__all__ = ["NonFiniteError", "RunDirError", "Stopped", "finished_at", "final_line", "new_run_dir",
           "resume_config", "train"]


class NonFiniteError(RuntimeError):
    """A loss or parameter became NaN/Inf; the run stopped without saving the bad state."""


class Stopped(KeyboardInterrupt):
    """The run stopped on SIGINT (Ctrl-C) or SIGTERM after saving a checkpoint; `signum` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _keep_metrics_up_to(run_dir, env_steps: int) -> list[dict]:
    """Drops log records past the resumed checkpoint (the resumed run writes them again,
    identically) and returns the kept ones."""
    kept = [r for r in read_metrics(run_dir) if r["env_steps"] <= env_steps]
    write_atomic(pathlib.Path(run_dir) / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in kept))
    return kept


def _keep_resumed_log(run_dir, step: int) -> list[dict]:
    """`_keep_metrics_up_to` the resumed checkpoint, saying what a damaged log lost: an unfinished
    last line, and records between the log's end and the checkpoint (which are not trained again)."""
    tail = incomplete_tail(run_dir)
    kept = _keep_metrics_up_to(run_dir, step)
    if tail:
        _say(f"warning: metrics.jsonl ended in an incomplete line ({tail} bytes); it was dropped, "
             f"the {len(kept)} complete records up to the checkpoint are kept")
    last = kept[-1]["env_steps"] if kept else 0
    if last < step:
        _say(f"warning: metrics.jsonl stops at env step {last:,}, before the checkpoint resumed at "
             f"{step:,}: the records in between are missing from the log, and wall_s / compile_s "
             f"from here on count only the segments it holds")
    return kept


def _free_name(folder: pathlib.Path, name: str) -> pathlib.Path:
    """`folder/name`, or `folder/name-2`, `-3`... where that is taken (a step damaged twice)."""
    names = (folder / (name if n == 1 else f"{name}-{n}") for n in itertools.count(1))
    return next(path for path in names if not path.exists())


def _crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


def train(config, run_dir, resume: bool = False, progress: bool = True, max_chunks: int | None = None,
          on_record=None, exit_at_once: bool = False):
    """Runs (or resumes) training in `run_dir`; returns the final summary dict.

    The process owns `run_dir` while it trains (`kdac_jax.run_dir.claim`). `progress` shows a
    progress bar when stderr is a terminal; otherwise (or with `progress=False`) one line per chunk.
    `on_record(record)` is called with each log record as it is written. `max_chunks` stops after
    that many chunks of this call (used to test interrupted runs). A signal that must stop the run
    at once (see `_StopRequests`) ends the process with `exit_at_once` (the CLI), else raises
    KeyboardInterrupt (a notebook's kernel lives on).
    Raises NonFiniteError when training diverges (the last good checkpoint stays on disk), and
    `Stopped` after SIGINT or SIGTERM (a checkpoint of where it got to is saved first).
    """
    run_dir = pathlib.Path(run_dir).absolute()  # what summary.json records, from any working dir
    claim(run_dir)
    _quiet_background_write_failures()
    stop = _StopRequests(exit_at_once)
    try:
        return _train(config, run_dir, resume, progress, max_chunks, on_record, stop)
    finally:
        stop.restore()
        release(run_dir)


@dataclasses.dataclass
class _Ready:
    """What `_prepare` hands the loop: the carry to train from, the compiled programs, the chunk
    lengths still to run and the kept log records of earlier segments."""

    carry: object
    chunk: object
    """The compiled training chunk (`agent.CompiledChunk`): `chunk(carry, num_env_steps)`."""
    evaluate: object
    lengths: list[int]
    piece: int
    seconds_per_step: float | None
    earlier: list[dict]
    resumed: bool
    compile_s: float
    last_metrics: tuple[str, ...]
    """The learner's metrics logged as a chunk's last value (`learner.Learner.last_metrics`)."""


def _prepare(config, run_dir, resume: bool, start: float) -> _Ready:
    """Setup: builds the jitted functions, restores the newest good checkpoint (resume) or runs the
    warmup, and compiles the training chunk (one program for every length) and the evaluation
    ahead of time."""
    note = edited_config_note(run_dir) if resume else None
    if note:
        _say(note)
    _say(f"compiling the training chunk and the evaluation"
         f"{'' if resume else f', then {config.warmup_env_steps * config.num_envs:,} warmup steps'} ...")
    trainer = make_train(config)
    for line in algorithms.start_notes(config):
        _say(line)
    carry = trainer.init(initial_key(config))
    if resume and checkpoint.latest_step(run_dir) is None:
        resume = False  # stopped before its first checkpoint: the run restarts from scratch
        logged = len(read_metrics(run_dir))
        _keep_metrics_up_to(run_dir, 0)
        if logged:
            _say(f"no checkpoint had been saved (the run stopped before its first, checkpoint_every="
                 f"{config.checkpoint_every:,}): training again from the start; its {logged} log "
                 "records are written again as it goes")
    # The chunks and the evaluation compile in threads (XLA releases the GIL) while the warmup
    # compiles and runs: 33 s instead of 45 s for the three on the GPU (docs/BENCHMARKS.md).
    shapes = abstract_like(carry)
    earlier = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        if resume:  # nothing in run_dir changes unless the restore succeeds
            carry, step, skipped = checkpoint.restore_newest(run_dir, carry, config)
            for bad, reason in skipped:  # kept, out of the way of the steps this run saves again
                moved = _free_name(run_dir / "unrestorable_checkpoints", str(bad))
                moved.parent.mkdir(exist_ok=True)
                os.rename(checkpoint.checkpoint_dir(run_dir) / str(bad), moved)
                _say(f"warning: {reason}; moved it to {moved}, resuming from checkpoint {step}")
            earlier = _keep_resumed_log(run_dir, int(np.max(carry.env_steps)))
            _say(f"resuming from the checkpoint at env step {step:,} of {config.end_env_steps:,}")
        from_steps = int(np.max(carry.env_steps)) if resume else config.warmup_env_steps * config.num_envs
        lengths = config.chunk_lengths(from_steps)
        seconds = pacing.seconds_per_env_step(config, trainer.venv.obs_size, trainer.venv.action_size,
                                              jax.devices()[0].platform)
        piece = pacing.piece_length(config.chunk_env_steps, seconds)
        if piece < config.chunk_env_steps:
            _say(_slow_device_line(config, seconds, piece, sum(lengths)))
        compiling = pool.submit(trainer.compile_chunk, shapes)
        evaluate_compiled = pool.submit(trainer.compile_evaluate, shapes, eval_key(config, 0))
        warmed = None if resume else pool.submit(trainer.warmup, carry)
        pending = [f for f in (compiling, evaluate_compiled, warmed) if f is not None]
        while not all(f.done() for f in pending):  # short waits, not one C call: a signal gets in
            concurrent.futures.wait(pending, timeout=0.2)
        carry = carry if warmed is None else warmed.result()
    compile_s = time.time() - start  # warmup (or restore) included
    _say(f"compiled in {compile_s:.1f} s")
    return _Ready(carry=carry, chunk=compiling.result(), evaluate=evaluate_compiled.result(), lengths=lengths,
                  piece=piece, seconds_per_step=seconds, earlier=earlier, resumed=resume,
                  compile_s=compile_s, last_metrics=trainer.learner.last_metrics)


def _slow_device_line(config, seconds: float, piece: int, steps_left: int) -> str:
    """What a slow device will take, said before compiling: the estimate, and the pieces."""
    device = jax.devices()[0]
    return (f"this {device.platform.upper()} ({os.cpu_count()} cores) is slow for these sizes: about "
            f"{seconds:.1f} s per vectorised step of {config.num_envs} envs x "
            f"{config.updates_per_env_step} updates"
            f"{f', {config.num_members} agents' if config.num_members > 1 else ''} (estimated from the update's "
            f"arithmetic), so the {steps_left * config.num_envs:,} env steps to go take about "
            f"{pacing.duration_text(seconds * steps_left)} and one log record of "
            f"{config.chunk_env_steps * config.num_envs:,} steps about "
            f"{pacing.duration_text(seconds * config.chunk_env_steps)}; it trains in pieces of {piece} "
            f"vectorised step{'s' * (piece > 1)} (about {pacing.duration_text(seconds * piece)}), "
            "so a stop waits at most one piece; the measured rate follows the first piece"
            + "".join(f"; {config.env} sized for a {device.platform.upper()}: python train.py --config {name}"
                      for name in config_lib.recipes_for(config) if device.platform == "cpu"))


def _measured_line(config, ready: _Ready, seconds: float, steps_left: int) -> str:
    """The first piece's measured rate against the estimate, and what it makes of the run."""
    return (f"measured: {seconds:.1f} s per vectorised step here (estimated "
            f"{ready.seconds_per_step:.1f} s); the {steps_left * config.num_envs:,} env steps to go "
            f"take about {pacing.duration_text(seconds * steps_left)}")


class _Sinks:
    """Where each chunk's record goes: the run's metrics.jsonl (and tb/), a sweep's per-setting
    logs, and the progress bar or one plain line per chunk."""

    def __init__(self, config, run_dir, ready: _Ready, progress: bool):
        self.config, self.run_dir = config, run_dir
        sweep = config.is_sweep
        self.log = MetricsLog(run_dir, tensorboard=not sweep)  # a sweep's settings have their own tb/
        self.settings = SettingLogs(run_dir, config, ready.earlier, ready.resumed) if sweep else None
        self.wandb = (WandbLog(run_dir, config.wandb_project, config_lib.to_dict(config))
                      if config.wandb_project else None)
        self.start_steps = int(np.max(ready.carry.env_steps))
        # a resume shows the last evaluation it resumed after, not "-"
        self.last_eval = next((_eval_text(r) for r in reversed(ready.earlier) if _eval_text(r)), None)
        self.loop_start, self.shown_steps, self.segment_compile_s = time.time(), 0, ready.compile_s
        self.bar = tqdm(total=config.end_env_steps, initial=self.start_steps, unit="step",
                        dynamic_ncols=True, desc=run_dir.name,
                        disable=not (progress and sys.stderr.isatty()))

    def record(self, env_steps: int, steps_done: int, metrics: dict) -> dict:
        record = self.log.write(env_steps, metrics)
        if self.settings is not None:
            self.settings.write(env_steps, metrics)
        if self.wandb is not None:
            self.wandb.write(record)
        self.last_eval = _eval_text(metrics) or self.last_eval
        if self.bar.disable:
            rate = (env_steps - self.start_steps) / (time.time() - self.loop_start)
            _say(_progress_line(self.run_dir.name, env_steps, self.config.end_env_steps, metrics,
                                self.last_eval, rate, self.config.num_members))
        self.bar.update(steps_done - self.shown_steps)
        self.shown_steps = 0
        self.bar.set_postfix(sps=f"{metrics['training/sps']:.0f}",
                             ups=f"{metrics['training/updates_per_s']:.0f}",
                             eval=self.last_eval or "-")
        return record

    def piece(self, env_steps: int, steps_done: int) -> None:
        """A piece of a chunk done on a slow device (a chunk of many pieces can take hours): the bar
        moves, or one line says how far the run is, its rate and ETA, so it never looks hung."""
        self.shown_steps += steps_done
        self.bar.update(steps_done)
        if self.bar.disable:
            rate = (env_steps - self.start_steps) / max(time.time() - self.loop_start, 1e-9)
            left = (self.config.end_env_steps - env_steps) / rate if rate > 0 else float("nan")
            _say(f"{self.run_dir.name}: piece done, {env_steps:,}/{self.config.end_env_steps:,} env "
                 f"steps, {_rate(rate * self.config.num_members)} steps/s, next log record at "
                 f"{self.next_record:,}, ETA {_duration(left)}")

    def summary(self, records: list[dict], env_steps: int, ended: str) -> dict:
        """The run's summary, written with each setting's however the run ended (`ended`), once it
        has anything to summarise (a log record): the run dir then says what happened."""
        finished = env_steps >= self.config.end_env_steps
        summary = summarize(self.run_dir, records, env_steps, finished, ended)
        summary["segment_compile_s"] = self.segment_compile_s  # this segment's; compile_s is the run's
        summary["checkpoint_env_steps"] = checkpoint.latest_step(self.run_dir)  # null: none saved
        if not finished:  # with no checkpoint, a resume trains again from env step 0
            summary["resume_command"] = resume_command(self.run_dir)
        if records:
            if self.settings is not None:
                summary["settings"] = self.settings.summaries(records, env_steps, finished, ended)
            write_summary(self.run_dir, summary)
        return summary

    def close(self):
        self.bar.close()
        if self.wandb is not None:
            self.wandb.close()


def use_compilation_cache(config) -> None:
    """Points JAX's persistent compilation cache at `config.compilation_cache_dir`: before the
    process's first compile, or JAX leaves the cache off for the rest of the process. Every
    program is kept, however fast it compiled (JAX's default skips those under 1 s, so whether a
    small program was cached depended on the machine's load)."""
    if config.compilation_cache_dir:
        _check_cache_dir(config.compilation_cache_dir)
        jax.config.update("jax_compilation_cache_dir", config.compilation_cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _check_cache_dir(folder: str) -> None:
    """A local cache folder this process cannot make or write is refused: JAX would compile
    everything again, every run, without a word. (A remote path, `gs://...`, is left to JAX.)"""
    if "://" in folder:
        return
    path = pathlib.Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        reason = err.strerror or str(err)
    else:
        if os.access(path, os.W_OK | os.X_OK):
            return
        reason = "not writable by this process"
    raise config_lib.ConfigError(f"compilation_cache_dir={folder!r} cannot be used: {reason}; give a "
                                 "folder this process can write, or leave it empty (no cache)")


def _train(config, run_dir, resume, progress, max_chunks, on_record, stop):
    use_compilation_cache(config)
    start = time.time()
    _warn_about(config)
    if config.env in LOCAL_ENVS and not resume:
        _say(_random_baseline_line(config))
    ready = _prepare(config, run_dir, resume, start)
    stop.training = True
    stop.unit = "piece" if ready.piece < config.chunk_env_steps else "chunk"
    checkpointer = checkpoint.Checkpointer(run_dir, config)
    sinks = _Sinks(config, run_dir, ready, progress)
    carry, earlier, end_steps = ready.carry, ready.earlier, config.end_env_steps
    env_steps = int(np.max(carry.env_steps))
    saved_at = env_steps if ready.resumed else None  # env step of the newest checkpoint on disk
    stop.saved = ready.resumed
    # wall_s and compile_s of a record count the whole run: earlier segments (before a resume) too
    wall_offset = (earlier[-1].get("wall_s") or 0.0) if earlier else 0.0
    compile_offset = (earlier[-1].get("training/compile_s") or 0.0) if earlier else 0.0
    records, measured = list(earlier), None
    try:
        for length in ready.lengths:
            if (max_chunks is not None and len(records) - len(earlier) >= max_chunks) or stop.signum:
                break
            t, parts = time.time(), []
            sinks.next_record = env_steps + length * config.num_envs
            for n in pacing.pieces(length, ready.piece):  # a stop waits for one piece, not the chunk
                piece_start = time.time()
                carry, part = ready.chunk(carry, n)
                parts.append((n, jax.device_get(part)))
                if ready.piece < config.chunk_env_steps:  # chunks of several pieces: each is reported
                    done_steps = int(np.max(parts[-1][1]["env_steps"]))
                    if measured is None:
                        measured = (time.time() - piece_start) / n
                        _say(_measured_line(config, ready, measured, (end_steps - done_steps) // config.num_envs))
                    sinks.piece(done_steps, n * config.num_envs)
                if stop.signum:
                    break
            length = sum(n for n, _ in parts)
            metrics = pacing.merge_pieces(parts, ready.last_metrics)
            elapsed = time.time() - t
            before, env_steps = env_steps, int(np.max(metrics.pop("env_steps")))
            _check_finite(metrics, env_steps, saved_at)
            if ready.resumed and len(records) == len(earlier):  # the resumed config trains: record it
                write_atomic(run_dir / "config.yaml", yaml.safe_dump(config_lib.to_dict(config)))
                write_setting_dirs(run_dir, config)
            if _crossed(before, env_steps, config.eval_every) or env_steps >= end_steps:
                metrics.update(jax.device_get(ready.evaluate(carry, eval_key(config, env_steps))))
            metrics = by_setting(metrics, config)
            agents = config.num_members  # throughput of all agents together
            metrics["training/sps"] = agents * length * config.num_envs / elapsed
            metrics["training/updates_per_s"] = agents * length * config.updates_per_env_step / elapsed
            metrics["training/compile_s"] = compile_offset + ready.compile_s
            metrics["wall_s"] = wall_offset + time.time() - start
            records.append(sinks.record(env_steps, env_steps - before, metrics))
            if on_record is not None:  # the caller's, once the record is on disk and in `records`
                on_record(records[-1])
            if _crossed(before, env_steps, config.checkpoint_every) or env_steps >= end_steps:
                saved_at = checkpointer.save(carry)
                stop.saved = True
        if saved_at != env_steps:  # stopped early (a signal, max_chunks): keep where it got to
            saved_at = checkpointer.save(carry)
    except NonFiniteError as err:
        _try_summary(sinks, records, env_steps, f"diverged: {err}")
        raise
    except Exception as err:
        reason = write_failure(err)
        if reason is None:  # e.g. the caller's on_record raised: the run dir still says what ran
            _try_summary(sinks, records, env_steps, f"failed: {type(err).__name__}: {err}")
            raise
        # the disk filled up, a file-size limit, the folder went away: what is on disk stays valid.
        # Orbax's writes still in flight end first (they would take the space back), then the
        # half-written checkpoint goes: its space lets the summary in
        with contextlib.suppress(Exception):
            checkpointer.close()
        checkpoint.remove_incomplete(run_dir)
        _try_summary(sinks, records, env_steps, f"cannot write: {reason}")
        raise RunDirError(f"cannot write to run directory {str(run_dir)!r}: {reason}; "
                          f"{_kept(saved_at)}") from None
    finally:
        sinks.close()
        checkpointer.close()
    if stop.signum:
        sinks.summary(records, env_steps, f"stopped by {signal.Signals(stop.signum).name}")
        _say(f"interrupted: saved checkpoint at env step {saved_at} in {run_dir}; continue it "
             f"with: {resume_command(run_dir)}")
        raise Stopped(stop.signum)
    return sinks.summary(records, env_steps, "finished")


def write_failure(err: BaseException) -> str | None:
    """Why writing failed, in a few words, if `err` is a failed write (None otherwise): an OSError,
    or what Orbax and TensorStore raise for one (a ValueError or RuntimeError whose text carries
    RESOURCE_EXHAUSTED for a full disk or OUT_OF_RANGE for a file-size limit)."""
    if isinstance(err, OSError):
        return err.strerror or str(err)
    text = str(err)
    if isinstance(err, jax.errors.JaxRuntimeError) or not any(
            said in text for said in ("Error writing", "Failed writing", "Failed to write")):
        return None  # e.g. device memory exhausted (also RESOURCE_EXHAUSTED): not a write
    for marker, reason in (("RESOURCE_EXHAUSTED", "no space left on the device"),
                           ("No space left", "no space left on the device"),
                           ("OUT_OF_RANGE", "a file grew past the file-size limit"),
                           ("File too large", "a file grew past the file-size limit"),
                           ("Disk quota exceeded", "the disk quota is exceeded")):
        if marker in text:
            return reason
    return None


class WriteFailureLogFilter(logging.Filter):
    """Drops a log record that carries a failed write (`write_failure`): Orbax logs, with its
    traceback, the exception of a checkpoint write that fails in its background thread (a full disk
    while writing a sharding file), and then raises it again in the run's thread, which reports it
    in one line naming the last good checkpoint. Every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        raised = record.exc_info[1] if record.exc_info else None
        return raised is None or write_failure(raised) is None


def _quiet_background_write_failures() -> None:
    """Puts `WriteFailureLogFilter` on absl's logger (Orbax's), once per process."""
    absl_logger = logging.getLogger("absl")
    if not any(isinstance(f, WriteFailureLogFilter) for f in absl_logger.filters):
        absl_logger.addFilter(WriteFailureLogFilter())


def _try_summary(sinks, records, env_steps, ended: str) -> None:
    """The summary of a run that cannot go on, where the disk still takes it."""
    try:
        sinks.summary(records, env_steps, ended)
    except OSError:
        pass


def _warn_about(config) -> None:
    """What a user should know before a run starts: rounded step counts and intervals, bfloat16 products that
    gain nothing on the CPU, the learner's own warnings (KDAC: a K of 0 by rounding)."""
    for line in config.rounding_notes():
        _say(line)
    if config.matmul_dtype != "float32" and jax.default_backend() == "cpu":
        _say(f"matmul_dtype={config.matmul_dtype} on the CPU: the rounded operands are widened to "
             "float32 for each product (the same values), so it runs no faster than float32")
    registered = config_lib.registered_time_limit(config.env) if config.host_env else None
    if config.episode_length is not None and registered not in (None, config.episode_length):
        _say(f"episode_length={config.episode_length} replaces {config.env}'s registered time limit "
             f"of {registered} steps (leave it out, or pass --episode_length null, for the env's own)")
    for line in algorithms.start_warnings(config):
        _say(line)


def _random_baseline_line(config) -> str:
    """What uniform random actions score on a cheap local env, scored as the evaluation scores (a
    second of compile): the scale against which the run's evaluations say it learns."""
    venv = make_vector_env(dataclasses.replace(config, num_envs=config.eval_episodes))
    returns, _ = jax.jit(make_action_baseline(venv))(jax.random.PRNGKey(config.seed), True)
    return (f"uniform random actions score {float(np.mean(returns)):.1f} on {config.env} "
            f"(mean of {config.eval_episodes} episodes of at most {config.time_limit} steps); "
            "the evaluations below are on the same scale")


def _say(line: str) -> None:
    tqdm.write(line, file=sys.stderr)


def _eval_text(metrics: dict) -> str:
    """This record's mean evaluation return ('' if none), per setting for a sweep."""
    returns = [(k[:-len("eval/episode_return")], v) for k, v in metrics.items()
               if k.endswith("eval/episode_return")]
    return ", ".join(f"{label.rstrip('/')} {v:.1f}".strip() for label, v in returns)


def _progress_line(name, env_steps, end_steps, metrics, last_eval, steps_per_s, agents: int) -> str:
    """One plain line per chunk: each agent's env steps, the rates of all agents together, the
    ETA (of every agent, as they run side by side)."""
    remaining_s = (end_steps - env_steps) / steps_per_s if steps_per_s > 0 else float("nan")
    over = f" over {agents} agents" if agents > 1 else ""
    return (f"{name}: {env_steps:,}/{end_steps:,} env steps, {_rate(metrics['training/sps'])} steps/s"
            f"{over}, {_rate(metrics['training/updates_per_s'])} updates/s{over}, last eval "
            f"{last_eval or '-'}, ETA {_duration(remaining_s)}")


def _rate(per_s: float) -> str:
    """A rate as the other lines give it: one decimal below 10 (0.9, not 1), whole numbers above."""
    return f"{per_s:.1f}" if per_s < 10 else f"{per_s:,.0f}"


def _duration(seconds: float) -> str:
    """'4m05s' or '12h03m' up to two days; beyond them in days, as the start's estimate says."""
    if not np.isfinite(seconds):
        return "-"
    if seconds >= pacing.DAYS_FROM_S:
        return pacing.duration_text(seconds)
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{secs:02d}s"


class _StopRequests:
    """SIGINT (Ctrl-C), SIGTERM (what batch schedulers send) and SIGHUP (the terminal or ssh session
    closed) while a run trains: the first asks
    the loop to stop after the current chunk (logged and checkpointed), a second stops at once.

    Before training starts (compiling, warming up, restoring) nothing of the run is saved yet, so
    either signal stops it at once: with `exit_at_once` (the CLI) by ending the process, because
    XLA's compiler threads can neither be interrupted nor joined and an interpreter shutting down
    beside them can crash; otherwise (Python, a notebook) by raising KeyboardInterrupt. Every file
    of the run dir is written atomically, so stopping at any moment loses nothing already written.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # SIGHUP: a closed terminal or ssh session

    def __init__(self, exit_at_once: bool):
        self.signum, self.training, self.saved, self._previous = None, False, False, {}
        self.unit = "chunk"  # what a first signal waits for: a chunk, or a piece of one (pacing)
        self.exit_at_once = exit_at_once
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._first) for s in self.SIGNALS}

    def _first(self, signum, frame):
        if not self.training:
            self._exit(signum, "interrupted before training started: nothing was trained; the run dir can be started again")
        self.signum = signum
        for s in self.SIGNALS:
            signal.signal(s, self._second)
        again = ("Ctrl-C again" if signum == signal.SIGINT else
                 f"a second {signal.Signals(signum).name} or Ctrl-C")
        _say(f"stopping after the current {self.unit}, then saving a checkpoint ({again} stops at "
             + ("once and keeps the last saved one)" if self.saved else
                "once, and no checkpoint is saved yet: what this process trained is lost)"))

    def _second(self, signum, frame):
        self._exit(signum, "stopped at once: the last saved checkpoint is kept" if self.saved
                   else "stopped at once: no checkpoint had been saved yet")

    def _exit(self, signum, message):
        print(message, file=sys.stderr, flush=True)
        if self.exit_at_once:
            os._exit(128 + signum)
        self.restore()
        raise KeyboardInterrupt

    def restore(self):
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def _check_finite(metrics: dict, env_steps: int, last_good: int | None) -> None:
    flags = {key.removeprefix("training/finite_"): bool(np.all(metrics.pop(key)))
             for key in [k for k in metrics if k.startswith("training/finite_")]}
    bad = [part for part, finite in sorted(flags.items()) if not finite]
    if bad:
        raise NonFiniteError(f"non-finite {' and '.join(bad)} loss or parameters in the chunk ending "
                             f"at env step {env_steps}; stopped without saving ({_kept(last_good)})")


def _kept(saved_at: int | None) -> str:
    return (f"last good checkpoint: env step {saved_at}" if saved_at is not None else
            "no checkpoint had been saved yet")


def final_line(summary: dict) -> str:
    shown = lambda ret: "n/a" if ret is None else f"{ret:.2f}"
    if "settings" in summary:
        returns = "; ".join(f"{label} {shown(s['eval/episode_return'])}"
                            for label, s in summary["settings"].items())
    else:
        returns = shown(summary["eval/episode_return"])
    segment = summary.get("segment_compile_s")
    resumed = segment is not None and abs(segment - summary["compile_s"]) > 0.05
    compiled = (f"compile and warmup {summary['compile_s']:.1f} s in all segments, {segment:.1f} s in "
                "this one" if resumed else f"compile and warmup {summary['compile_s']:.1f} s")
    return (f"done: {summary['env_steps']} env steps in {summary['wall_s']:.1f} s ({compiled}), "
            f"final eval return {returns}, run dir {summary['run_dir']}")
