"""KDAC's settings (the paper's Tables II and III, eqs. 17-29) and its checks; its learner is
`kdac_jax.algorithms.kdac`. Imports no learner, so that the config can read it."""

import dataclasses

from kdac_jax.settings import AlgorithmSettings, setting

CUDA_SORT_MAX_ROW = 512
"""Longest row the CUDA sort kernel sorts (32 lanes x 16 keys, `kdac_jax/kernels/csrc/row_sort.cu`)."""
FUSED_TARGET_MAX_ROW = 512
"""Most quantiles the fused target kernel sorts a row (32 lanes x 16 keys, `csrc/fused_target.cu`)."""
FUSED_TARGET_MAX_TILE_BYTES = 99 * 1024
"""Its shared-memory tile of one state's sorted rows, 4 (1 + n) N bytes, fits every GPU from sm_86."""
PALLAS_UNIT_STEP = 16
"""The Pallas target kernel streams layer 0 in chunks of a width dividing critic_hidden[0] (64, 32
or 16, `pallas_target.unit_chunk`), or takes it whole up to 64 units."""
TARGET_MLPS = ("xla", "pallas", "pallas_interpret")
"""How the target critic's Monte-Carlo pass is computed (`kdac.target_critic_pass`)."""


@dataclasses.dataclass(frozen=True)
class KdacFields:
    """The fields KDAC reads beside the shared ones."""

    num_quantiles: int = setting(200, state=True, above=0)
    """N, quantile locations output by the critic."""
    quantile_head: str = setting("free", state=True, choices=("free", "monotone"))
    """Critic output layer: free, N unconstrained outputs sorted wherever eqs. 21-29 index quantiles
    (the paper), or monotone, theta_1 + cumulative softplus increments, ascending by construction so
    that no sort is needed (non-crossing quantiles; not in the paper, an option for speed)."""
    eta: float = setting(1.0, above=0)
    """Boltzmann softmax temperature of eq. 27 (KL regularisation strength)."""
    k_start: float = setting(0.1, at_least=0, below=1)
    """Fraction of quantiles clipped at the start (eq. 23)."""
    k_end: float = setting(0.01, at_least=0, below=1)
    """Fraction of quantiles clipped after the decay (eq. 23)."""
    k_decay: float = setting(0.4, above=0)
    """d_decay: fraction of total_steps over which K decays (eq. 23)."""
    mc_samples: int = setting(50, above=0)
    """n, Monte-Carlo actions sampled around a and a' (eq. 26)."""
    mc_noise_mean: float = setting(0.0)
    """mu of the Monte-Carlo action noise (eq. 26)."""
    mc_noise_std: float = setting(0.1, at_least=0)
    """sigma of the Monte-Carlo action noise (eq. 26)."""
    mc_clip_actions: bool = setting(True)
    """Clip Monte-Carlo actions to the action bounds [-1, 1]."""
    sort_kernel: str = setting("auto", choices=("auto", "xla", "network", "cuda"))
    """How the free head's quantiles are sorted (eqs. 21-29): xla (jnp.sort, any backend), network
    (a bitonic sorting network of elementwise steps, `kdac_jax.kernels.sorting_network`; any
    backend, several times XLA's sort on a CPU), cuda, a CUDA kernel of this package that sorts one
    row per warp (`kdac_jax.kernels.cuda_sort`; CUDA GPUs only, built with nvcc on first use), or
    auto: network on a CPU, xla elsewhere. Each gives the order and values of jnp.sort
    (bench/sort_kernel.py checks the CUDA kernel on the GPU); a resume may switch it."""
    target_kernel: str = setting("auto", choices=("auto", "xla", "cuda"))
    """How the per-state part of the KL target (eqs. 25, 27: each state's 1 + n rows sorted, the
    Boltzmann softmax over the n sampled rows per sorted index) is computed: xla (any backend), cuda,
    one fused kernel of this package (`kdac_jax.kernels.fused_target`; one CUDA GPU, built with nvcc on first
    use; needs kl_regularization), or auto: cuda where it can run (one CUDA GPU, nvcc or a cached
    build, the kernel's sizes), else xla. Same values as xla up to the order of the softmax's sums
    (bench/fused_target.py checks them on the GPU; docs/BENCHMARKS.md has the speed); a resume may
    switch it."""
    target_mlp: str = setting("xla", choices=TARGET_MLPS)
    """How the target critic's Monte-Carlo pass (eqs. 25-27: 2B states x (1 + n) actions) is
    computed: xla (the Flax critic, its first layer's state half once per state; any backend), or
    pallas, one Pallas kernel of this package that keeps each tile's activations on chip
    (`kdac_jax.kernels.pallas_target`; one CUDA GPU; needs kl_regularization, a critic of two hidden
    layers without LayerNorm, critic_hidden[0] <= 64 or a multiple of 16); pallas_interpret runs that
    kernel in Pallas's interpreter on any backend (slow: for tests and debugging). Products in
    bfloat16 where target_dtype or matmul_dtype is bfloat16, else float32 (TF32 on tensor cores);
    equal to xla within float rounding; a resume may switch it."""
    target_dtype: str = setting("float32", choices=("float32", "bfloat16"))
    """Matmul dtype of the target critic's Monte-Carlo pass (eqs. 25-27), float32 or bfloat16; its
    quantiles are sorted and soft-maxed in float32 either way (docs/BENCHMARKS.md has the trade-off)."""
    kl_regularization: bool = setting(True)
    """False gives the "no KL" ablation: target r + gamma (1 - d) sorted theta(s', a')."""
    huber_kappa: float = setting(1.0, above=0)
    """kappa of the Huber loss (eq. 17)."""


def unclipped_from(config) -> float | None:
    """The fraction of the run from which eq. 23 gives K = 0 although k_end > 0, because
    floor(k x N) < 1 (e.g. the ant preset's k_end 0.01 with N = 25); None when it never does."""
    n, k_start, k_end = config.num_quantiles, config.k_start, config.k_end
    if k_end == 0 or k_end * n >= 1:
        return None
    if k_start * n < 1:
        return 0.0
    fraction = (k_start - 1 / n) / (k_start - k_end) * config.k_decay
    return fraction if fraction < 1 else None


def _clipping_decays(config):
    if config.k_end > config.k_start:
        return "k_end", f"must be <= k_start={config.k_start}"
    return None


def _sort_kernel_fits(config):
    if config.sort_kernel == "cuda" and config.num_quantiles > CUDA_SORT_MAX_ROW:
        return "num_quantiles", f"must be <= {CUDA_SORT_MAX_ROW} with sort_kernel=cuda (the kernel's longest row)"
    if config.sort_kernel in ("network", "cuda") and config.quantile_head == "monotone":
        return "sort_kernel", "must be auto or xla with quantile_head=monotone, whose quantiles need no sort"
    return None


def _target_kernel_fits(config):
    if config.target_kernel != "cuda":
        return None
    if not config.kl_regularization:
        return "target_kernel", "must be xla with kl_regularization false, whose target has no Boltzmann softmax"
    if config.num_quantiles > FUSED_TARGET_MAX_ROW:
        return "num_quantiles", f"must be <= {FUSED_TARGET_MAX_ROW} with target_kernel=cuda (the kernel's longest row)"
    tile = 4 * (1 + config.mc_samples) * config.num_quantiles
    if tile > FUSED_TARGET_MAX_TILE_BYTES:
        return "mc_samples", (f"must keep 4 (1 + mc_samples) num_quantiles <= {FUSED_TARGET_MAX_TILE_BYTES} "
                              f"bytes with target_kernel=cuda (one state's rows in shared memory; here {tile})")
    return None


def _target_mlp_fits(config):
    if config.target_mlp == "xla":
        return None
    if not config.kl_regularization:
        return "target_mlp", "must be xla with kl_regularization false, which has no Monte-Carlo pass"
    if config.critic_layer_norm:
        return "target_mlp", "must be xla with critic_layer_norm true (the kernel has no LayerNorm)"
    if len(config.critic_hidden) != 2:
        return "target_mlp", (f"must be xla for critic_hidden={list(config.critic_hidden)}: the kernel "
                              "takes two hidden layers")
    if not (config.critic_hidden[0] <= 64 or config.critic_hidden[0] % PALLAS_UNIT_STEP == 0):
        return "critic_hidden", (f"must have a first width <= 64 or a multiple of {PALLAS_UNIT_STEP} "
                                 f"with target_mlp={config.target_mlp} (the kernel streams it in such chunks)")
    return None


def _target_fields_swept_with_kl(config):
    """eta (eq. 27) and mc_noise_std (eq. 26) shape only the KL-regularised target."""
    swept = {name for setting in config.sweep_settings() for name in setting}
    for name in ("eta", "mc_noise_std"):
        if not config.kl_regularization and name in swept:
            return "sweep", f"{name} has no effect with kl_regularization false"
    return None


SETTINGS = AlgorithmSettings(
    name="kdac", title="KDAC (the paper's): target, clipping and Monte-Carlo samples (eqs. 17-29)",
    learner="kdac_jax.algorithms.kdac:make_learner", policy="kdac_jax.algorithms.kdac:make_policy",
    fields=KdacFields, traced=("k_start", "k_end", "eta", "mc_noise_std", "huber_kappa"),
    size_fields=("num_quantiles", "mc_samples"),
    defaults={"act_with": "target", "explore_noise": 0.0},  # Algorithm 1: the target actor, no noise
    checks=(_clipping_decays, _sort_kernel_fits, _target_kernel_fits, _target_mlp_fits,
            _target_fields_swept_with_kl),
    start_warnings="kdac_jax.algorithms.kdac:start_warnings",
    start_notes="kdac_jax.algorithms.kdac:start_notes",
    cuda_kernels="kdac_jax.algorithms.kdac:cuda_kernels")
