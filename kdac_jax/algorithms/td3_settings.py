"""DDPG's and TD3's settings; their learners are `kdac_jax.algorithms.td3`. Imports no learner,
so that the config can read it. Both explore with N(0, 0.1) noise on the online actor (the KDAC
paper's Table II), the defaults of every algorithm that declares none."""

import dataclasses

from kdac_jax.settings import AlgorithmSettings, setting


@dataclasses.dataclass(frozen=True)
class Td3Fields:
    """The fields TD3 reads beside the shared ones (Fujimoto et al. 2018)."""

    policy_noise: float = setting(0.2, at_least=0)
    """TD3: std of the target policy smoothing noise added to pi(s'; phi-) (Fujimoto et al. 2018)."""
    noise_clip: float = setting(0.5, at_least=0)
    """TD3: the smoothing noise is clipped to [-noise_clip, noise_clip]."""
    policy_delay: int = setting(2, at_least=1)
    """TD3: critic steps per actor and target-network step."""


DDPG = AlgorithmSettings(
    name="ddpg", title="DDPG (Lillicrap et al. 2016)",
    learner="kdac_jax.algorithms.td3:make_ddpg_learner", policy="kdac_jax.algorithms.td3:make_policy")
TD3 = AlgorithmSettings(
    name="td3", title="TD3 (Fujimoto et al. 2018): target policy smoothing, delayed actor",
    learner="kdac_jax.algorithms.td3:make_td3_learner", policy="kdac_jax.algorithms.td3:make_policy",
    fields=Td3Fields, traced=("policy_noise", "noise_clip"))
