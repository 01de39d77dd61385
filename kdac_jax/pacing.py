"""How long a run takes on this device, and chunks cut to a time: a run logs one record per
`log_every` env steps, but on a slow device (a paper-sized run on a CPU: about 40 s per vectorised
step of 64 envs) one such chunk lasts many minutes, and a stop would wait for it. The runner then
trains each record's chunk in pieces of a whole number of vectorised steps, short enough that a
stop is honoured within about `STOP_WITHIN_S` seconds, and merges the pieces' metrics into the
record the whole chunk would have logged (`merge_pieces`).

The piece length is fixed before compiling, from an estimate of the update's arithmetic (XLA's
own count for the run's lowered update, `update_flops`) against this device's measured rate
(`CPU_FLOPS_PER_CORE`); the runner reports the measured rate after the first piece. A piece is the
run's one training-chunk program called with fewer steps, so pieces compile nothing more.
"""

import dataclasses
import functools
import math
import os

import jax
import numpy as np

from kdac_jax import algorithms
from kdac_jax.agent import initial_key, member_hyperparams
from kdac_jax.learner import Step
from kdac_jax.replay_buffer import Transition

STOP_WITHIN_S = 30.0
"""A stop (SIGINT, SIGTERM, SIGHUP) waits at most about this long for the piece in flight."""

CPU_FLOPS_PER_CORE = 5.6e9
"""Float32 FLOP/s of the update (as `update_flops` counts it) that one CPU core sustains inside a
training chunk: the main command (`--env ant --num_envs 64`: batch 256, N 200, n 50, two 256-wide
layers, 7.17 GFLOP an update) trained 1.57 updates/s on 2 cores, 40.7 s per vectorised
step of 64 updates, in the slower of two measured runs (the other: 30.5 s; docs/BENCHMARKS.md);
update-only scans run 1.8-2.4x that rate (the chunk adds the MJX step and the buffer's gathers)."""


BOOKKEEPING_FIELDS = ("total_steps", "seed", "log_every", "eval_every", "eval_episodes",
                      "checkpoint_every", "keep_checkpoints", "output_dir", "run_name")
"""Fields the update's arithmetic does not depend on: runs that differ only in them (a resume, a
run in a new folder) share one count (`update_flops` traces it once per process)."""


def update_flops(config, obs_size: int, action_size: int) -> float:
    """Floating-point operations of one gradient step of the run's learner (one agent), as XLA's
    cost analysis counts them in the lowered update: traced on abstract arrays, nothing compiled or
    allocated, so every algorithm gets its estimate from its own code."""
    defaults = {name: getattr(type(config)(), name) for name in BOOKKEEPING_FIELDS}
    return _update_flops(dataclasses.replace(config, **defaults), obs_size, action_size)


@functools.lru_cache(maxsize=32)
def _update_flops(config, obs_size: int, action_size: int) -> float:
    learner = algorithms.make_learner(config, obs_size, action_size)
    hparams = member_hyperparams(config.member_configs()[0])
    state = jax.eval_shape(learner.init, initial_key(config.member_configs()[0]), hparams)
    rows = lambda *shape: jax.ShapeDtypeStruct((config.batch_size, *shape), np.float32)
    batch = Transition(obs=rows(obs_size), action=rows(action_size), reward=rows(),
                       next_obs=rows(obs_size), terminated=rows())
    update = lambda s, b, k: learner.update(s, b, k, Step.at(), hparams)
    analysis = jax.jit(update).lower(state, batch, jax.random.PRNGKey(0)).cost_analysis()
    return float((analysis[0] if isinstance(analysis, list) else analysis)["flops"])


def seconds_per_env_step(config, obs_size: int, action_size: int, platform: str) -> float | None:
    """Estimated seconds of one vectorised step (its `updates_per_env_step` gradient steps, every
    agent of the program) on a CPU; None on an accelerator, where a chunk lasts seconds."""
    if platform != "cpu":
        return None
    flops = config.num_members * config.updates_per_env_step * update_flops(config, obs_size, action_size)
    return flops / (CPU_FLOPS_PER_CORE * (os.cpu_count() or 1))


def piece_length(chunk_env_steps: int, seconds_per_step: float | None) -> int:
    """The longest piece, a divisor of the chunk in vectorised steps, estimated to last at most
    `STOP_WITHIN_S` (one step where even that is longer); the whole chunk without an estimate."""
    if seconds_per_step is None or chunk_env_steps * seconds_per_step <= STOP_WITHIN_S:
        return chunk_env_steps
    fitting = [d for d in range(1, chunk_env_steps + 1)
               if chunk_env_steps % d == 0 and d * seconds_per_step <= STOP_WITHIN_S]
    return max(fitting, default=1)


def pieces(length: int, piece: int) -> list[int]:
    """A chunk of `length` vectorised steps as pieces of `piece` steps and one shorter rest."""
    whole, rest = divmod(length, piece)
    return [piece] * whole + ([rest] if rest else [])


def merge_pieces(parts: list[tuple[int, dict]], last_metrics: tuple[str, ...]) -> dict:
    """The metrics of one chunk from those of its consecutive pieces, given as (vectorised steps,
    metrics as `agent.chunk_metrics` returns them, on the host): means weighted by length, the
    last env step and last value of the learner's `last_metrics` (KDAC: K), episodes summed with their returns, finiteness of every piece.
    Arrays keep their leading agent axis where the program has several agents."""
    if len(parts) == 1:
        return parts[0][1]
    lengths = np.array([n for n, _ in parts], np.float64)
    first = parts[0][1]
    stack = lambda key: np.stack([np.asarray(m[key], np.float64) for _, m in parts])
    weights = (lengths / lengths.sum()).reshape(-1, *([1] * np.ndim(first["env_steps"])))
    merged = {}
    for key in first:
        values = stack(key)
        if key == "env_steps" or key.removeprefix("training/") in last_metrics:
            merged[key] = parts[-1][1][key]
        elif key.startswith("training/finite_"):
            merged[key] = np.all(values.astype(bool), axis=0)
        elif key == "training/episodes":
            merged[key] = values.sum(axis=0)
        elif key == "training/episode_return":
            episodes = stack("training/episodes")
            total = np.sum(np.where(episodes > 0, values * episodes, 0.0), axis=0)
            count = episodes.sum(axis=0)
            merged[key] = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        else:
            merged[key] = np.sum(values * weights, axis=0)
    return merged


DAYS_FROM_S = 2 * 86400
"""Durations from two days on are given in days."""


def duration_text(seconds: float) -> str:
    """'45 s', '12 min', '3.4 h' or '2.1 days'."""
    if not math.isfinite(seconds):
        return "-"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h" if seconds < DAYS_FROM_S else f"{seconds / 86400:.1f} days"
