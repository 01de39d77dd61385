"""SAC's settings; its learner is `kdac_jax.algorithms.sac`. Imports no learner, so that the config
can read it. TQC (`tqc_settings`) takes SAC's temperature fields with SAC's actor."""

import dataclasses

from kdac_jax.settings import AlgorithmSettings, setting


@dataclasses.dataclass(frozen=True)
class SacFields:
    """The fields SAC reads beside the shared ones: its learned entropy temperature."""

    init_alpha: float = setting(1.0, state=True, above=0)
    """Initial entropy temperature alpha, then learned towards the entropy -|A|."""
    alpha_lr: float = setting(3e-4, above=0)
    """Adam learning rate of log alpha."""


SETTINGS = AlgorithmSettings(
    name="sac", title="SAC (Haarnoja et al. 2018): learned entropy temperature",
    learner="kdac_jax.algorithms.sac:make_learner", policy="kdac_jax.algorithms.sac:make_policy",
    fields=SacFields, traced=("init_alpha", "alpha_lr"), samples_actions=True,  # a stochastic actor with no target copy explores by sampling
    defaults={"explore_noise": 0.0})
