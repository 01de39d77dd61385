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
import jax.numpy as jnp
import numpy as np
import yaml
from tqdm import tqdm

from kdac_jax import checkpoint
from kdac_jax import config as config_lib
from kdac_jax.metrics_log import MetricsLog, read_metrics
from kdac_jax.trainer import abstract_like, initial_key, make_train


class NonFiniteError(RuntimeError):
    """A loss or parameter became NaN/Inf; the run stopped without saving the bad state."""


class RunDirError(RuntimeError):
    """The output directory cannot hold this run."""


def write_atomic(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def new_run_dir(config) -> pathlib.Path:
    """Creates this run's directory with its resolved config; refuses one that holds anything."""
    env = config.env.replace(":", "-")  # gym:Ant-v5 -> gym-Ant-v5
    name = config.run_name or f"{env}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = pathlib.Path(config.output_dir) / name
    if run_dir.exists() and any(run_dir.iterdir()):
        raise RunDirError(f"output directory {str(run_dir)!r} already holds a run; "
                          "resume it with --resume, or pick another --run_name / --output_dir")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(run_dir / "config.yaml", yaml.safe_dump(config_lib.to_dict(config)))
    except OSError as err:
        raise RunDirError(f"cannot write run directory {str(run_dir)!r}: {err.strerror}") from None
    return run_dir


def resume_config(run_dir, overrides: dict) -> config_lib.KDACConfig:
    """The saved run's config with `overrides`; refuses changes to what the saved state means."""
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise RunDirError(f"--resume {str(run_dir)!r}: no run there (config.yaml missing)")
    if checkpoint.latest_step(run_dir) is None:  # killed before its first checkpoint: start afresh
        saved = config_lib.from_dict(config_lib.load_yaml(run_dir / "config.yaml"))
    else:
        saved = checkpoint.load_config(run_dir)
    requested = config_lib.from_dict({**config_lib.to_dict(saved), **overrides})
    checkpoint.check_compatible(saved, requested)
    return requested


def _keep_metrics_up_to(run_dir, env_steps: int) -> list[dict]:
    """Drops log records past the resumed checkpoint (the resumed run writes them again,
    identically) and returns the kept ones."""
    kept = [r for r in read_metrics(run_dir) if r["env_steps"] <= env_steps]
    write_atomic(pathlib.Path(run_dir) / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in kept))
    return kept


def _crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


def _eval_key(config, env_steps: int):
    keys = [jax.random.fold_in(jax.random.PRNGKey(config.seed + i + 7919), env_steps)
            for i in range(config.num_seeds)]
    return keys[0] if config.num_seeds == 1 else jnp.stack(keys)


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


def train(config, run_dir, resume: bool = False, progress: bool = True, max_chunks: int | None = None):
    """Runs (or resumes) training in `run_dir`; returns the final summary dict.

    `max_chunks` stops after that many chunks of this call (used to test interrupted runs).
    Raises NonFiniteError when training diverges; the last good checkpoint stays on disk.
    """
    run_dir = pathlib.Path(run_dir)
    if config.compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", config.compilation_cache_dir)
    trainer = make_train(config)
    start = time.time()
    carry = trainer.init(initial_key(config))
    if resume and checkpoint.latest_step(run_dir) is None:
        resume = False  # no checkpoint yet: the run restarts from scratch
        _keep_metrics_up_to(run_dir, 0)
    # The chunk and the evaluation compile in threads (XLA releases the GIL) while the warmup
    # compiles and runs here: 33 s instead of 45 s for the three on the GPU (docs/BENCHMARKS.md).
    shapes = abstract_like(carry)
    t0 = time.time()
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        chunk_compiled = pool.submit(trainer.compile_chunk, shapes)
        evaluate_compiled = pool.submit(trainer.compile_evaluate, shapes, _eval_key(config, 0))
        if resume:  # nothing in run_dir changes unless the restore succeeds
            carry = checkpoint.restore(run_dir, carry, config)
            write_atomic(run_dir / "config.yaml", yaml.safe_dump(config_lib.to_dict(config)))
            earlier = _keep_metrics_up_to(run_dir, int(np.max(carry.env_steps)))
        else:
            carry, earlier = trainer.warmup(carry), []
        train_chunk, evaluate = chunk_compiled.result(), evaluate_compiled.result()
    compile_s = time.time() - t0  # warmup (or restore) included
    checkpointer = checkpoint.Checkpointer(run_dir, config)
    log = MetricsLog(run_dir)

    chunk_steps = config.chunk_env_steps * config.num_envs
    warmup_total = config.warmup_env_steps * config.num_envs
    end_steps = warmup_total + -(-(config.total_steps - warmup_total) // chunk_steps) * chunk_steps
    env_steps = int(np.max(carry.env_steps))
    bar = tqdm(total=end_steps, initial=env_steps, unit="step", disable=not progress,
               dynamic_ncols=True, desc=run_dir.name)
    saved_at = env_steps if resume else None  # env step of the newest checkpoint on disk
    # wall_s of a record counts the whole run: earlier segments (before a resume) included
    wall_offset = (earlier[-1].get("wall_s") or 0.0) if earlier else 0.0
    last_eval, chunks, record = None, 0, {}
    interrupt = _StopOnSigint()
    try:
        while (env_steps < end_steps and (max_chunks is None or chunks < max_chunks)
               and not interrupt.requested):
            t = time.time()
            carry, metrics = train_chunk(carry)
            metrics = jax.device_get(metrics)
            elapsed = time.time() - t
            before, env_steps = env_steps, int(np.max(metrics.pop("env_steps")))
            chunks += 1
            _check_finite(metrics, env_steps, saved_at)
            if _crossed(before, env_steps, config.eval_every) or env_steps >= end_steps:
                metrics.update(jax.device_get(evaluate(carry, _eval_key(config, env_steps))))
            metrics = _over_seeds(metrics, config.num_seeds)
            if "eval/episode_return" in metrics:
                last_eval = float(metrics["eval/episode_return"])
            metrics["training/sps"] = config.num_seeds * chunk_steps / elapsed  # all seeds together
            metrics["training/updates_per_s"] = (
                config.num_seeds * config.chunk_env_steps * config.updates_per_env_step / elapsed)
            metrics["training/compile_s"] = compile_s
            metrics["wall_s"] = wall_offset + time.time() - start
            record = log.write(env_steps, metrics)
            if _crossed(before, env_steps, config.checkpoint_every) or env_steps >= end_steps:
                saved_at = checkpointer.save(carry)
            bar.update(env_steps - before)
            bar.set_postfix(sps=f"{metrics['training/sps']:.0f}",
                            ups=f"{metrics['training/updates_per_s']:.0f}",
                            eval=f"{last_eval:.1f}" if last_eval is not None else "-")
        if saved_at != env_steps:  # stopped early (Ctrl-C, max_chunks): keep where it got to
            saved_at = checkpointer.save(carry)
    finally:
        interrupt.restore()
        bar.close()
        log.close()
        checkpointer.close()
    if interrupt.requested:
        tqdm.write(f"interrupted: saved checkpoint at env step {saved_at} in {run_dir}",
                   file=sys.stderr)
        raise KeyboardInterrupt

    summary = {"env_steps": env_steps, "wall_s": time.time() - start, "compile_s": compile_s,
               "eval/episode_return": record.get("eval/episode_return"),
               "finished": env_steps >= end_steps, "run_dir": str(run_dir)}
    if summary["finished"]:
        write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


class _StopOnSigint:
    """The first Ctrl-C asks the loop to stop after the current chunk (logged and checkpointed);
    a second one interrupts at once."""

    def __init__(self):
        self.requested = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("stopping after the current chunk, then saving a checkpoint "
              "(Ctrl-C again stops at once and keeps the last saved one)", file=sys.stderr)

    def restore(self):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _check_finite(metrics: dict, env_steps: int, last_good: int | None) -> None:
    bad = [part for part in ("critic", "actor") if not np.all(metrics.pop(f"training/finite_{part}"))]
    if bad:
        kept = f"last good checkpoint: env step {last_good}" if last_good is not None else \
            "no checkpoint had been saved yet"
        raise NonFiniteError(f"non-finite {' and '.join(bad)} loss or parameters in the chunk ending "
                             f"at env step {env_steps}; stopped without saving ({kept})")


def final_line(summary: dict) -> str:
    ret = summary["eval/episode_return"]
    return (f"done: {summary['env_steps']} env steps in {summary['wall_s']:.1f} s "
            f"(compile and warmup {summary['compile_s']:.1f} s), final eval return "
            f"{'n/a' if ret is None else f'{ret:.2f}'}, run dir {summary['run_dir']}")
