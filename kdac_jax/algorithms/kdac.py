"""The KDAC learner (the paper's Algorithm 1, update phase): critic (eq. 28) -> actor (eq. 29) ->
Polyak, at the K of eq. 23 for the run's step count and the temperature eta of eq. 27.

Gradient flow: the critic loss differentiates only the current critic psi (the target uses psi- and
phi- under stop_gradient); the actor loss differentiates only the actor phi through the updated critic.
Hyperparameters traced per agent (a sweep may vary them): k_start, k_end, eta, mc_noise_std and
huber_kappa, beside the shared learning rates, discount, target smoothing and acting noise.
"""

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from kdac_jax import losses
from kdac_jax.algorithms.kdac_settings import unclipped_from
from kdac_jax.config import setting_label
from kdac_jax.kernels import cuda_sort, fused_target, pallas_target, sorting_network
from kdac_jax.learner import (ActorCriticState, Learner, Policy, action_saturation,
                              actor_critic_finite_parts, deterministic_act, deterministic_policy,
                              gradient_step, init_actor_critic, optimizers, polyak, Step)
from kdac_jax.networks import QuantileCritic, monotone_quantiles
from kdac_jax.replay_buffer import Transition


def monotone_head(config) -> bool:
    """Whether the critic's quantiles come ascending by construction (no sort needed)."""
    return config.quantile_head == "monotone"


@dataclasses.dataclass(frozen=True)
class KDAC:
    """KDAC's pure functions at an explicit K (`num_clipped`) and one agent's traced
    hyperparameters (`hparams`: eta, mc_noise_std, huber_kappa, the learning rates, discount and
    target smoothing; `agent.member_hyperparams`); `make_learner` wraps them into the trainers'
    `Learner` with eq. 23's schedule."""

    init: Callable
    step: Callable
    bellman_target: Callable
    critic_loss: Callable
    actor_loss: Callable
    q_clip: Callable
    policy: Policy
    critic: QuantileCritic


def clipped_at(config, env_steps, hparams):
    """K of eq. 23 at `env_steps` for one agent's k_start, k_end and T (`hparams`, traced)."""
    return losses.num_clipped_quantiles(env_steps, hparams["total_steps"], config.num_quantiles,
                                        hparams["k_start"], hparams["k_end"], config.k_decay)


def make_policy(config, action_size: int) -> Policy:
    """The deterministic actor pi(s; phi) of Section III-B."""
    return deterministic_policy(config, action_size)


def start_warnings(config) -> list[str]:
    """What a user should know before a KDAC run starts: a K of 0 by rounding (eq. 23)."""
    lines = []
    for setting in config.sweep_settings():
        alone = config.setting_config(setting)
        unclipped = unclipped_from(alone)
        if unclipped is not None:
            where = f" (sweep setting {setting_label(setting)})" if setting else ""
            lines.append(f"warning: k_end={alone.k_end} with num_quantiles={config.num_quantiles} "
                         f"clips no quantile (K = floor(k x N) = 0) from {unclipped:.0%} of the run "
                         f"on{where}; at N = 25 the ant preset did not learn where N = 100 did "
                         "(docs/RESULTS.md)")
    return lines


SORT_NAMES = {"xla": "XLA's sort", "network": "the sorting network", "cuda": "the CUDA row sort"}


def start_notes(config) -> list[str]:
    """Which code sorts the quantiles (eqs. 21-29) and computes the KL target's critic pass, sorts
    and softmax (eqs. 25-27)."""
    notes = []
    if not monotone_head(config):
        notes.append(f"quantile sorts: {SORT_NAMES[resolve_sort(config)]}"
                     + (" (sort_kernel=auto)" if config.sort_kernel == "auto" else ""))
    if not config.kl_regularization:
        return notes
    kernel = "the fused CUDA kernel" if fused_target.resolve(config) == "cuda" else "XLA"
    notes.append(f"KL target's sorts and softmax: {kernel}"
                 + (" (target_kernel=auto)" if config.target_kernel == "auto" else ""))
    if config.target_mlp != "xla":
        interpreted = " in Pallas's interpreter" if config.target_mlp == "pallas_interpret" else ""
        notes.append(f"KL target's critic pass: the Pallas kernel{interpreted} "
                     f"({pallas_operands(config)} products)")
    return notes


def cuda_kernels(config) -> dict:
    """The CUDA kernels these settings ask for (sort_kernel=cuda, target_kernel=cuda or auto
    where it resolves to cuda): field -> kernel module."""
    kernels = {"sort_kernel": (config.sort_kernel, cuda_sort),
               "target_kernel": (fused_target.resolve(config), fused_target)}
    return {field: kernel for field, (name, kernel) in kernels.items() if name == "cuda"}


def sample_mc_actions(key, action, num_samples, mean, std, clip):
    """Monte-Carlo action set of eq. 26: [B, A] -> [B, n, A], a^j = a + eps^j, eps^j ~ N(mean, std^2)."""
    noise = mean + std * jax.random.normal(key, (action.shape[0], num_samples, action.shape[-1]))
    samples = action[:, None, :] + noise
    return jnp.clip(samples, -1.0, 1.0) if clip else samples


def resolve_sort(config) -> str:
    """The sort a run uses: config.sort_kernel, with auto resolved in this process to network on a
    CPU backend (where XLA's comparison sort is the largest part of an update), else xla."""
    if config.sort_kernel != "auto":
        return config.sort_kernel
    return "network" if jax.default_backend() == "cpu" else "xla"


def quantile_sort(config):
    """The sort every loss uses: none for the monotone head (ascending by construction), the CUDA
    kernel for sort_kernel=cuda (checked and built here, before anything is compiled), the sorting
    network, or jnp's (`resolve_sort`)."""
    if monotone_head(config):
        return losses.presorted
    kernel = resolve_sort(config)
    if kernel == "cuda":
        cuda_sort.ensure_available()
        return cuda_sort.cuda_sort
    return sorting_network.network_sort if kernel == "network" else losses.sort_quantiles


def pallas_operands(config) -> str:
    """The Pallas target kernel's product operands: bfloat16 where the target pass or every
    network's products are bfloat16 (target_dtype, matmul_dtype), else float32."""
    return "bfloat16" if "bfloat16" in (config.target_dtype, config.matmul_dtype) else "float32"


def target_critic_pass(config, critic: QuantileCritic):
    """theta(s, a; psi-) at one state per row and its 1 + n actions, the target critic's Monte-Carlo
    pass of eqs. 25-27: (params, obs [R, O], actions [R, S, A]) -> [R, S, N] float32. target_mlp=xla:
    the Flax critic in target_dtype, the state broadcast against the actions so that its half of
    the first layer is computed once per state (`networks.StateActionDense`); pallas and
    pallas_interpret: the Pallas kernel (`kernels.pallas_target`; checked here, before anything is
    compiled), the monotone head's cumulative sum applied to its output."""
    if config.target_mlp == "xla":
        def xla_pass(params, obs, actions):
            params = jax.tree.map(lambda x: x.astype(config.target_dtype), params)
            q = critic.apply(params, obs[:, None].astype(config.target_dtype),
                             actions.astype(config.target_dtype))
            return q.astype(jnp.float32)

        return xla_pass
    pallas_target.ensure_available(config)
    head = monotone_quantiles if monotone_head(config) else lambda q: q
    dtype, interpret = pallas_operands(config), config.target_mlp == "pallas_interpret"
    return lambda params, obs, actions: head(
        pallas_target.critic_at_samples(params, obs, actions, dtype, interpret))


def kl_target_from_pass(config, sort):
    """Eq. 25 from the target critic's one pass over both states ([2B, 1 + n, N]: rows [0, B) at s,
    [B, 2B) at s'), reward, discount and eta -> [B, N]: for target_kernel=cuda the per-state terms
    come from the fused CUDA kernel in one call (checked and built here, before anything is
    compiled), else from XLA's sort and reductions, one call per state (losses.kl_regularized_target).
    target_kernel=auto takes the kernel where it can run (`fused_target.resolve`)."""
    if fused_target.resolve(config) != "cuda":
        return lambda q, reward, discount, eta: losses.kl_regularized_target(
            *jnp.split(q, 2), reward, discount, eta, sort)
    fused_target.ensure_available()

    def fused(q, reward, discount, eta):
        anchor, boltzmann = fused_target.sorted_anchor_and_boltzmann(q, eta)
        (anchor_s, _), (b_s, b_next) = jnp.split(anchor, 2), jnp.split(boltzmann, 2)
        return losses.kl_target_from_terms(anchor_s, b_s, b_next, reward, discount)

    return fused


def make_kdac(config, obs_size: int, action_size: int) -> KDAC:
    policy = make_policy(config, action_size)
    actor = policy.module
    critic = QuantileCritic(config.num_quantiles, tuple(config.critic_hidden),
                            config.critic_layer_norm, monotone_head(config), config.matmul_dtype)
    sort = quantile_sort(config)
    kl_target = kl_target_from_pass(config, sort) if config.kl_regularization else None
    critic_at_samples = target_critic_pass(config, critic) if config.kl_regularization else None

    def bellman_target(target_actor_params, target_critic_params, batch: Transition, key, hparams):
        discount = hparams["discount"] * (1.0 - batch.terminated)
        next_action = actor.apply(target_actor_params, batch.next_obs)
        if not config.kl_regularization:
            q_next = critic.apply(target_critic_params, batch.next_obs, next_action)
            return losses.distributional_td_target(q_next, batch.reward, discount, sort)
        key_s, key_next = jax.random.split(key)
        mc = dict(num_samples=config.mc_samples, mean=config.mc_noise_mean,
                  std=hparams["mc_noise_std"], clip=config.mc_clip_actions)
        # One target-critic pass for both states: rows [0, B) hold s with a and the n actions
        # sampled around a, rows [B, 2B) hold s' with a' and the n actions sampled around a'.
        # Column 0 of the s' rows is not in eq. 25; it costs 1 / (2n + 2) more rows and lets one
        # pass serve both states (docs/BENCHMARKS.md).
        anchors = lambda a, k: jnp.concatenate([a[:, None], sample_mc_actions(k, a, **mc)], axis=1)
        with jax.named_scope("target_critic_pass"):
            q = critic_at_samples(target_critic_params, jnp.concatenate([batch.obs, batch.next_obs]),
                                  jnp.concatenate([anchors(batch.action, key_s),
                                                   anchors(next_action, key_next)]))
        with jax.named_scope("target_sort_boltzmann"):
            return kl_target(q, batch.reward, discount, hparams["eta"])

    def critic_loss(critic_params, target_actor_params, target_critic_params, batch, key, num_clipped,
                    hparams):
        with jax.named_scope("bellman_target"):
            target = jax.lax.stop_gradient(
                bellman_target(target_actor_params, target_critic_params, batch, key, hparams))
        with jax.named_scope("online_critic"):
            quantiles = critic.apply(critic_params, batch.obs, batch.action)
        with jax.named_scope("quantile_loss"):
            loss = losses.clipped_quantile_huber_loss(quantiles, target, num_clipped,
                                                        hparams["huber_kappa"], sort)
        return loss, {"target_mean": jnp.mean(target)}

    def q_clip(critic_params, obs, action, num_clipped):
        """The critic's clipped value estimate Q_clip(s, a), eqs. 22 and 24: [B]."""
        return losses.clipped_mean(critic.apply(critic_params, obs, action), num_clipped, sort)

    def actor_loss(actor_params, critic_params, obs, num_clipped):
        action = actor.apply(actor_params, obs)
        q = q_clip(critic_params, obs, action, num_clipped)
        return -jnp.mean(q), {"q_clip": jnp.mean(q), "action_saturation": action_saturation(action)}

    def init(key, hparams) -> ActorCriticState:
        return init_actor_critic(config, key, policy, critic, obs_size, action_size)

    def step(state: ActorCriticState, batch: Transition, key, num_clipped, hparams):
        """One gradient step at K = `num_clipped` and one agent's `hparams` (both may be traced:
        the agents of a sweep differ in them)."""
        actor_opt, critic_opt = optimizers(config, hparams)
        smoothing = hparams["target_smoothing"]
        # the named scopes label the compiled ops for profiles (bench/profile_update.py)
        with jax.named_scope("critic_update"):
            c_loss, c_aux, critic_params, critic_opt_state = gradient_step(
                critic_loss, critic_opt, state.critic_params, state.critic_opt_state,
                state.target_actor_params, state.target_critic_params, batch, key, num_clipped,
                hparams)

        with jax.named_scope("actor_update"):
            a_loss, a_aux, actor_params, actor_opt_state = gradient_step(
                actor_loss, actor_opt, state.actor_params, state.actor_opt_state, critic_params,
                batch.obs, num_clipped)

        with jax.named_scope("target_update"):
            state = state.replace(
                actor_params=actor_params, critic_params=critic_params,
                target_actor_params=polyak(config, actor_params, state.target_actor_params, smoothing),
                target_critic_params=polyak(config, critic_params, state.target_critic_params,
                                            smoothing),
                actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state)
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, **c_aux, **a_aux}
        return state, metrics

    return KDAC(init=init, step=step, bellman_target=bellman_target, critic_loss=critic_loss,
                actor_loss=actor_loss, q_clip=q_clip, policy=policy, critic=critic)


def make_learner(config, obs_size: int, action_size: int) -> Learner:
    """KDAC as the trainers' `Learner`: each gradient step at eq. 23's K for the step count."""
    kdac = make_kdac(config, obs_size, action_size)

    def update(state: ActorCriticState, batch: Transition, key, step: Step, hparams):
        num_clipped = clipped_at(config, step.env_steps, hparams)
        state, metrics = kdac.step(state, batch, key, num_clipped, hparams)
        return state, {**metrics, "num_clipped": num_clipped}

    def value(state: ActorCriticState, obs, action, env_steps, hparams):
        """Q_clip(s, a) at the run's current K (eqs. 22, 24)."""
        return kdac.q_clip(state.critic_params, obs, action, clipped_at(config, env_steps, hparams))

    return Learner(init=kdac.init, update=update, act=deterministic_act(config, kdac.policy),
                   policy=kdac.policy.apply, value=value, finite_parts=actor_critic_finite_parts,
                   last_metrics=("num_clipped",), obs_size=obs_size, action_size=action_size)
