"""`make_train(config)`: the jitted functions of a run (`agent.Trainer`), from the trainer its env
kind needs: the fused MJX chunk (`kdac_jax.mjx_trainer`) for JAX envs, the host loop around the same
jitted agent (`kdac_jax.host_trainer`) for `gym:` envs. The one place the two meet.
"""

import dataclasses
import functools

from kdac_jax.agent import Trainer, TrainingCarry, abstract_like, eval_key, ignore_trace, initial_key
from kdac_jax.host_trainer import make_host_train
from kdac_jax.mjx_trainer import make_mjx_train

__all__ = ["Trainer", "TrainingCarry", "abstract_like", "eval_key", "initial_key", "make_train"]


def make_train(config, on_trace=ignore_trace) -> Trainer:
    """The run's `Trainer`: see `kdac_jax.mjx_trainer.make_mjx_train` for what each function does
    (the host trainer offers the same interface). `on_trace(name)` is called whenever one of
    them is traced (compiled).

    Within one process, JAX-env runs whose configs differ only in their folder (`output_dir`,
    `run_name`) share one Trainer, so that its functions are traced once: a resume, an
    evaluation or a notebook's second run of the same config traces nothing again. A host env
    (its gymnasium envs hold their own state) and a caller's own `on_trace` get a new one."""
    if config.host_env:
        return make_host_train(config, on_trace)
    if on_trace is not ignore_trace:
        return make_mjx_train(config, on_trace)
    defaults = type(config)()
    return _shared_mjx_train(dataclasses.replace(config, output_dir=defaults.output_dir,
                                                 run_name=defaults.run_name))


@functools.lru_cache(maxsize=4)
def _shared_mjx_train(config) -> Trainer:
    return make_mjx_train(config, ignore_trace)
