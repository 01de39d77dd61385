"""SDPG's settings; its learner is `kdac_jax.algorithms.sdpg`. Imports no learner, so that the
config can read it."""

import dataclasses

from kdac_jax.settings import AlgorithmSettings, setting


@dataclasses.dataclass(frozen=True)
class SdpgFields:
    """The fields SDPG reads beside the shared ones (Singh, Lee and Chen 2020)."""

    num_quantiles: int = setting(200, state=True, above=0)
    """n, return samples the generator critic makes per state-action."""
    huber_kappa: float = setting(1.0, above=0)
    """kappa of the quantile Huber loss between the sorted samples and the target samples."""


SETTINGS = AlgorithmSettings(
    name="sdpg", title="SDPG (Singh, Lee and Chen 2020): sample-based distributional critic",
    learner="kdac_jax.algorithms.sdpg:make_learner", policy="kdac_jax.algorithms.sdpg:make_policy",
    fields=SdpgFields, traced=("huber_kappa",), size_fields=("num_quantiles",))
