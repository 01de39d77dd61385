"""The algorithms a run may train (`config.algorithm`), by name: the one place the trainers,
checkpoints and start checks pick a learner, and ask what is particular to it."""

import dataclasses
from typing import Callable

from kdac_jax.algorithms import kdac, sac, sdpg, td3, tqc


def _none(config) -> list:
    return []


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What one algorithm's module offers.

    - `make_learner(config, obs_size, action_size) -> learner.Learner`;
    - `make_policy(config, action_size) -> learner.Policy`: its deterministic policy alone (what
      `checkpoint.load_policy` restores in a notebook);
    - `start_warnings(config)`, `start_notes(config)`: lines a run says before it starts;
    - `cuda_kernels(config) -> {field: kernel module}`: the CUDA kernels its settings ask for,
      checked (and built) before anything is compiled;
    - `size_fields`: its own fields that size the update's arrays beside the shared ones (batch,
      networks), which an out-of-memory message names.
    """

    make_learner: Callable
    make_policy: Callable
    start_warnings: Callable = _none
    start_notes: Callable = _none
    cuda_kernels: Callable = lambda config: {}
    size_fields: tuple[str, ...] = ()


ALGORITHMS = {
    "kdac": Algorithm(kdac.make_learner, kdac.make_policy, kdac.start_warnings, kdac.start_notes,
                      kdac.cuda_kernels, ("num_quantiles", "mc_samples")),
    "ddpg": Algorithm(td3.make_ddpg_learner, td3.make_policy),
    "td3": Algorithm(td3.make_td3_learner, td3.make_policy),
    "sac": Algorithm(sac.make_learner, sac.make_policy),
    "tqc": Algorithm(tqc.make_learner, tqc.make_policy, size_fields=("num_critics", "num_quantiles")),
    "sdpg": Algorithm(sdpg.make_learner, sdpg.make_policy, size_fields=("num_quantiles",)),
}
"""Name -> algorithm; `config.ALGORITHMS` names the same ones with their traced fields."""


def of(config) -> Algorithm:
    """The run's algorithm (`config.algorithm`, validated against `config.ALGORITHMS`)."""
    return ALGORITHMS[config.algorithm]


def make_learner(config, obs_size: int, action_size: int):
    return of(config).make_learner(config, obs_size, action_size)


def make_policy(config, action_size: int):
    return of(config).make_policy(config, action_size)
