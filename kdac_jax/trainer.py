"""`make_train(config)`: the jitted functions of a run (`agent.Trainer`), from the trainer its env
kind needs: the fused MJX chunk (`kdac_jax.mjx_trainer`) for JAX envs, the host loop around the same
jitted agent (`kdac_jax.host_trainer`) for `gym:` envs. The one place the two meet.
"""

import dataclasses
import functools

from kdac_jax.agent import Trainer, TrainingCarry, abstract_like, eval_key, ignore_trace, initial_key
from kdac_jax.host_trainer import make_host_train
from kdac_jax.mjx_trainer import MjxPrograms, make_mjx_programs, make_mjx_train

__all__ = ["RUN_FIELDS", "Trainer", "TrainingCarry", "abstract_like", "eval_key", "initial_key", "make_train",
           "program_config"]


RUN_FIELDS = ("output_dir", "run_name", "seed", "total_steps", "log_every", "eval_every",
              "checkpoint_every", "keep_checkpoints", "checkpoint_buffer", "compilation_cache_dir",
              "wandb_project")
"""Fields that no program of a JAX-env run reads: its folder, seed (the init key), length (eq.
23's T, an argument), chunk length (an argument), cadence and logging (the runner's)."""


def make_train(config, on_trace=ignore_trace) -> Trainer:
    """The run's `Trainer`: see `kdac_jax.mjx_trainer.make_mjx_train` for what each function does
    (the host trainer offers the same interface). `on_trace(name)` is called whenever one of
    them is traced (compiled).

    Within one process, JAX-env runs of one program shape (`program_config`: configs that differ
    only in `RUN_FIELDS` and in the values of traced fields) share its jitted functions, so that
    they are traced once: a resume, an evaluation, a notebook's runs of other seeds, lengths or
    learning rates trace nothing again. A host env (its gymnasium envs hold their own state) and
    a caller's own `on_trace` get their own."""
    if config.host_env:
        return make_host_train(config, on_trace)
    if on_trace is not ignore_trace:
        return make_mjx_train(config, on_trace)
    return make_mjx_train(config, programs=_shared_programs(program_config(config)))


def program_config(config):
    """`config` with `RUN_FIELDS` and the traced fields (`config.sweepable`: arguments of the
    programs, `agent.member_hyperparams`) at their defaults: one value for every config whose
    programs are the same. A sweep keeps its settings (its number of agents shapes them)."""
    defaults = type(config)()
    return dataclasses.replace(config, **{name: getattr(defaults, name)
                                          for name in (*RUN_FIELDS, *config.sweepable)})


@functools.lru_cache(maxsize=4)
def _shared_programs(config) -> MjxPrograms:
    return make_mjx_programs(config, ignore_trace)
