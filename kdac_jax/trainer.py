"""`make_train(config)`: the jitted functions of a run (`agent.Trainer`), from the trainer its env
kind needs: the fused MJX chunk (`kdac_jax.mjx_trainer`) for JAX envs, the host loop around the same
jitted agent (`kdac_jax.host_trainer`) for `gym:` envs. The one place the two meet.
"""

from kdac_jax.agent import Trainer, TrainingCarry, abstract_like, eval_key, ignore_trace, initial_key
from kdac_jax.host_trainer import make_host_train
from kdac_jax.mjx_trainer import make_mjx_train

__all__ = ["Trainer", "TrainingCarry", "abstract_like", "eval_key", "initial_key", "make_train"]


def make_train(config, on_trace=ignore_trace) -> Trainer:
    """The run's `Trainer`: see `kdac_jax.mjx_trainer.make_mjx_train` for what each function does
    (the host trainer offers the same interface). `on_trace(name)` is called whenever one of
    them is traced (compiled)."""
    make = make_host_train if config.host_env else make_mjx_train
    return make(config, on_trace)
