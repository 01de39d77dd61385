"""TQC's settings; its learner is `kdac_jax.algorithms.tqc`. Imports no learner, so that the config
can read it. SAC's temperature fields (`sac_settings`) and quantile critics of its own."""

import dataclasses

from kdac_jax.algorithms.sac_settings import SacFields
from kdac_jax.settings import AlgorithmSettings, setting


@dataclasses.dataclass(frozen=True)
class TqcFields(SacFields):
    """The fields TQC reads beside the shared ones (Kuznetsov et al. 2020)."""

    num_quantiles: int = setting(200, state=True, above=0)
    """Atoms of each critic: the paper's 200 (TQC's own is 25)."""
    num_critics: int = setting(5, state=True, above=0)
    """Critics of num_quantiles atoms each, pooled into one target (Kuznetsov et al. 2020)."""
    drop_share: float = setting(0.08, at_least=0, below=1)
    """Share of each critic's atoms dropped from the top of the pooled, sorted target: d / N with
    d = round(drop_share x num_quantiles) per critic (TQC's own 2 of 25 is 0.08)."""


def dropped_per_critic(config) -> int:
    """d = round(drop_share x N) of each critic's N atoms, dropped from the pooled target's top."""
    return round(config.drop_share * config.num_quantiles)


def _keeps_atoms(config):
    dropped = dropped_per_critic(config)
    if dropped >= config.num_quantiles:
        return "drop_share", (f"must leave atoms in the target: round(drop_share x num_quantiles) = "
                              f"{dropped} of num_quantiles={config.num_quantiles} per critic would be dropped")
    return None


SETTINGS = AlgorithmSettings(
    name="tqc", title="TQC (Kuznetsov et al. 2020): truncated mixture of quantile critics",
    learner="kdac_jax.algorithms.tqc:make_learner", policy="kdac_jax.algorithms.tqc:make_policy",
    fields=TqcFields, traced=("init_alpha", "alpha_lr"), size_fields=("num_critics", "num_quantiles"), samples_actions=True,
    defaults={"explore_noise": 0.0},
    checks=(_keeps_atoms,))
