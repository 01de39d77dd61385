"""The Python edge of a run: drives jitted chunks, evaluation, checkpoints, logs and the progress bar.

Every schedule (evaluation, checkpoints, eval keys) is a function of the carry's env step counter, so
a resumed run repeats exactly what an uninterrupted one does.
"""

import concurrent.futures
import json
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

from kdac_jax import checkpoint
from kdac_jax import config as config_lib
from kdac_jax.metrics_log import MetricsLog, read_metrics
from kdac_jax.run_dir import (RunDirError, claim, finished_at, new_run_dir, release, resume_config,
                              setting_dirs, summarize, write_atomic, write_setting_dirs,
                              write_summary)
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


def _crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


def _over_seeds(metrics: dict, num_seeds: int) -> dict:
    """With several seeds: the mean under each key, plus `<key>/seeds_std` and `<key>/seed_<i>`."""
    if num_seeds == 1:
        return metrics
    out = {}
    for key, values in metrics.items():
        values = np.asarray(values, np.float64)
        finite = values[np.isfinite(values)]
        out[key] = finite.mean() if finite.size else np.nan
        out[f"{key}/seeds_std"] = finite.std() if finite.size else np.nan
        out.update({f"{key}/seed_{i}": v for i, v in enumerate(values)})
    return out


def _by_setting(metrics: dict, config) -> dict:
    """A chunk's metrics over its agents: `_over_seeds`; for a sweep, each setting's under
    `<setting>/` (agents m of setting j are j * num_seeds ... (j + 1) * num_seeds - 1)."""
    if not config.sweep.strip():
        return _over_seeds(metrics, config.num_seeds)
    seeds, out = config.num_seeds, {}
    for j, setting in enumerate(config.sweep_settings()):
        part = {k: np.reshape(v, -1)[j * seeds:(j + 1) * seeds] for k, v in metrics.items()}
        part = part if seeds > 1 else {k: v[0] for k, v in part.items()}
        label = config_lib.setting_label(setting)
        out.update({f"{label}/{k}": v for k, v in _over_seeds(part, seeds).items()})
    return out


def setting_part(record: dict, label: str, labels) -> dict:
    """One sweep setting's part of a record: its `<label>/` keys unprefixed, plus the keys that
    belong to no setting (env_steps, wall_s, throughput)."""
    prefixes = tuple(f"{other}/" for other in labels)
    return {(k[len(label) + 1:] if k.startswith(f"{label}/") else k): v for k, v in record.items()
            if k.startswith(f"{label}/") or not k.startswith(prefixes)}


class _SettingLogs:
    """A sweep's per-setting logs (sweep/<setting>/metrics.jsonl and tb/), each a num_seeds run's."""

    def __init__(self, run_dir, config, earlier: list[dict], resume: bool):
        # a resume records its config once its first chunk trained, as the sweep's config.yaml
        self.dirs = setting_dirs(run_dir, config) if resume else write_setting_dirs(run_dir, config)
        for label, path in self.dirs.items():
            path.mkdir(parents=True, exist_ok=True)  # what the kept part of the sweep's log says
            write_atomic(path / "metrics.jsonl", "".join(
                json.dumps(setting_part(r, label, self.dirs)) + "\n" for r in earlier))
        self.logs = {label: MetricsLog(path) for label, path in self.dirs.items()}

    def write(self, env_steps: int, metrics: dict) -> None:
        for label, log in self.logs.items():
            log.write(env_steps, setting_part(metrics, label, self.logs))

    def summaries(self, records: list[dict], env_steps: int, finished: bool) -> dict:
        out = {}
        for label, path in self.dirs.items():
            part = [setting_part(r, label, self.dirs) for r in records]
            out[label] = summarize(path, part, env_steps, finished)
            if finished:
                write_summary(path, out[label])
        return out

    def close(self):
        for log in self.logs.values():
            log.close()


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
    run_dir = pathlib.Path(run_dir)
    claim(run_dir)
    stop = _StopRequests(exit_at_once)
    try:
        return _train(config, run_dir, resume, progress, max_chunks, on_record, stop)
    finally:
        stop.restore()
        release(run_dir)


def _train(config, run_dir, resume, progress, max_chunks, on_record, stop):
    if config.compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", config.compilation_cache_dir)
    start = time.time()
    if config.end_env_steps != config.total_steps:
        _say(f"total_steps={config.total_steps:,} runs as {config.end_env_steps:,} env steps "
             f"(whole vectorised steps of num_envs={config.num_envs})")
    for setting in config.sweep_settings():
        alone = config.setting_config(setting)
        unclipped = alone.unclipped_from()
        if unclipped is not None:
            _say(f"warning: k_end={alone.k_end} with num_quantiles={config.num_quantiles} clips no "
                 f"quantile (K = floor(k x N) = 0) from {unclipped:.0%} of the run on"
                 f"{f' (sweep setting {config_lib.setting_label(setting)})' if setting else ''}; "
                 "at N = 25 the ant preset did not learn where N = 100 did (docs/RESULTS.md)")
    _say(f"compiling the training chunk and the evaluation"
         f"{'' if resume else f', then {config.warmup_env_steps * config.num_envs:,} warmup steps'} ...")
    trainer = make_train(config)
    carry = trainer.init(initial_key(config))
    if resume and checkpoint.latest_step(run_dir) is None:
        resume = False  # no checkpoint yet: the run restarts from scratch
        _keep_metrics_up_to(run_dir, 0)
    # The chunks and the evaluation compile in threads (XLA releases the GIL) while the warmup
    # compiles and runs: 33 s instead of 45 s for the three on the GPU (docs/BENCHMARKS.md).
    shapes = abstract_like(carry)
    earlier = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        if resume:  # nothing in run_dir changes unless the restore succeeds
            carry, step, skipped = checkpoint.restore_newest(run_dir, carry, config)
            for bad, reason in skipped:  # kept, out of the way of the steps this run saves again
                moved = run_dir / "unrestorable_checkpoints" / str(bad)
                moved.parent.mkdir(exist_ok=True)
                os.replace(checkpoint.checkpoint_dir(run_dir) / str(bad), moved)
                _say(f"warning: {reason}; moved it to {moved}, resuming from checkpoint {step}")
            earlier = _keep_metrics_up_to(run_dir, int(np.max(carry.env_steps)))
        lengths = config.chunk_lengths(int(np.max(carry.env_steps)) if resume else
                                       config.warmup_env_steps * config.num_envs)
        compiling = {n: pool.submit(trainer.compile_chunk, shapes, n) for n in sorted(set(lengths))}
        evaluate_compiled = pool.submit(trainer.compile_evaluate, shapes, eval_key(config, 0))
        warmed = None if resume else pool.submit(trainer.warmup, carry)
        pending = [f for f in (*compiling.values(), evaluate_compiled, warmed) if f is not None]
        while not all(f.done() for f in pending):  # short waits, not one C call: a signal gets in
            concurrent.futures.wait(pending, timeout=0.2)
        chunks = {n: future.result() for n, future in compiling.items()}
        evaluate = evaluate_compiled.result()
        carry = carry if warmed is None else warmed.result()
    compile_s = time.time() - start  # warmup (or restore) included
    _say(f"compiled in {compile_s:.1f} s")
    stop.training = True
    checkpointer = checkpoint.Checkpointer(run_dir, config)
    sweep = bool(config.sweep.strip())
    log = MetricsLog(run_dir, tensorboard=not sweep)  # a sweep's settings have their own tb/
    settings = _SettingLogs(run_dir, config, earlier, resume) if sweep else None

    end_steps = config.end_env_steps
    env_steps = int(np.max(carry.env_steps))
    start_steps, loop_start = env_steps, time.time()
    bar = tqdm(total=end_steps, initial=env_steps, unit="step", dynamic_ncols=True,
               desc=run_dir.name, disable=not (progress and sys.stderr.isatty()))
    saved_at = env_steps if resume else None  # env step of the newest checkpoint on disk
    # wall_s and compile_s of a record count the whole run: earlier segments (before a resume) too
    wall_offset = (earlier[-1].get("wall_s") or 0.0) if earlier else 0.0
    compile_offset = (earlier[-1].get("training/compile_s") or 0.0) if earlier else 0.0
    records, last_eval = list(earlier), None
    try:
        for length in lengths:
            if (max_chunks is not None and len(records) - len(earlier) >= max_chunks) or stop.signum:
                break
            t = time.time()
            carry, metrics = chunks[length](carry)
            metrics = jax.device_get(metrics)
            elapsed = time.time() - t
            before, env_steps = env_steps, int(np.max(metrics.pop("env_steps")))
            _check_finite(metrics, env_steps, saved_at)
            if resume and len(records) == len(earlier):  # the resumed config trains: record it
                write_atomic(run_dir / "config.yaml", yaml.safe_dump(config_lib.to_dict(config)))
                write_setting_dirs(run_dir, config)
            if _crossed(before, env_steps, config.eval_every) or env_steps >= end_steps:
                metrics.update(jax.device_get(evaluate(carry, eval_key(config, env_steps))))
            metrics = _by_setting(metrics, config)
            last_eval = _eval_text(metrics) or last_eval
            agents = config.num_members  # throughput of all agents together
            metrics["training/sps"] = agents * length * config.num_envs / elapsed
            metrics["training/updates_per_s"] = agents * length * config.updates_per_env_step / elapsed
            metrics["training/compile_s"] = compile_offset + compile_s
            metrics["wall_s"] = wall_offset + time.time() - start
            records.append(log.write(env_steps, metrics))
            if settings is not None:
                settings.write(env_steps, metrics)
            if on_record is not None:
                on_record(records[-1])
            if _crossed(before, env_steps, config.checkpoint_every) or env_steps >= end_steps:
                saved_at = checkpointer.save(carry)
            if bar.disable:
                _say(_progress_line(run_dir.name, env_steps, end_steps, metrics, last_eval,
                                    (env_steps - start_steps) / (time.time() - loop_start)))
            bar.update(env_steps - before)
            bar.set_postfix(sps=f"{metrics['training/sps']:.0f}",
                            ups=f"{metrics['training/updates_per_s']:.0f}", eval=last_eval or "-")
        if saved_at != env_steps:  # stopped early (a signal, max_chunks): keep where it got to
            saved_at = checkpointer.save(carry)
    except OSError as err:  # the disk filled up, the folder went away: what is on disk stays valid
        raise RunDirError(f"cannot write to run directory {str(run_dir)!r}: {err.strerror or err}; "
                          f"{_kept(saved_at)}") from err
    finally:
        bar.close()
        log.close()
        if settings is not None:
            settings.close()
        checkpointer.close()
    if stop.signum:
        _say(f"interrupted: saved checkpoint at env step {saved_at} in {run_dir}")
        raise Stopped(stop.signum)
    summary = summarize(run_dir, records, env_steps, finished=env_steps >= end_steps)
    if settings is not None:
        summary["settings"] = settings.summaries(records, env_steps, summary["finished"])
    if summary["finished"]:
        write_summary(run_dir, summary)
    return summary


def _say(line: str) -> None:
    tqdm.write(line, file=sys.stderr)


def _eval_text(metrics: dict) -> str:
    """This record's mean evaluation return ('' if none), per setting for a sweep."""
    returns = [(k[:-len("eval/episode_return")], v) for k, v in metrics.items()
               if k.endswith("eval/episode_return")]
    return ", ".join(f"{label.rstrip('/')} {v:.1f}".strip() for label, v in returns)


def _progress_line(name, env_steps, end_steps, metrics, last_eval, steps_per_s) -> str:
    eta = (end_steps - env_steps) / steps_per_s if steps_per_s > 0 else float("nan")
    return (f"{name}: {env_steps:,}/{end_steps:,} env steps, {metrics['training/sps']:,.0f} steps/s, "
            f"{metrics['training/updates_per_s']:,.0f} updates/s, last eval "
            f"{last_eval or '-'}, ETA {_duration(eta)}")


def _duration(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "-"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{secs:02d}s"


class _StopRequests:
    """SIGINT (Ctrl-C) and SIGTERM (what batch schedulers send) while a run trains: the first asks
    the loop to stop after the current chunk (logged and checkpointed), a second stops at once.

    Before training starts (compiling, warming up, restoring) nothing of the run is saved yet, so
    either signal stops it at once: with `exit_at_once` (the CLI) by ending the process, because
    XLA's compiler threads can neither be interrupted nor joined and an interpreter shutting down
    beside them can crash; otherwise (Python, a notebook) by raising KeyboardInterrupt. Every file
    of the run dir is written atomically, so stopping at any moment loses nothing already written.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, exit_at_once: bool):
        self.signum, self.training, self._previous = None, False, {}
        self.exit_at_once = exit_at_once
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._first) for s in self.SIGNALS}

    def _first(self, signum, frame):
        if not self.training:
            self._exit(signum, "interrupted before training started: nothing was trained; the run dir can be started again")
        self.signum = signum
        for s in self.SIGNALS:
            signal.signal(s, self._second)
        _say("stopping after the current chunk, then saving a checkpoint "
             "(Ctrl-C again stops at once and keeps the last saved one)")

    def _second(self, signum, frame):
        self._exit(signum, "stopped at once: the last saved checkpoint is kept")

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
    bad = [part for part in ("critic", "actor") if not np.all(metrics.pop(f"training/finite_{part}"))]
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
    return (f"done: {summary['env_steps']} env steps in {summary['wall_s']:.1f} s "
            f"(compile and warmup {summary['compile_s']:.1f} s), final eval return "
            f"{returns}, run dir {summary['run_dir']}")
