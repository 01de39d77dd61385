"""What every algorithm's learner offers the trainers (`kdac_jax.algorithms` picks one by name), and
the pieces the actor-critic learners share: the deterministic actor, acting with it, Adam, Polyak.

A learner owns its state (a `flax.struct` dataclass with an `actor_params` field, the parameters of
its deterministic policy), its hyperparameters (those a sweep may vary arrive traced, one agent's
values in `hparams`), its metrics, how it acts while collecting experience, its deterministic policy
for evaluation, and its value estimate for the overestimation measurement.
"""

import dataclasses
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from kdac_jax.networks import Actor

SATURATED = 0.99
"""|action| above which an action component counts as saturated (logged as action_saturation)."""


@dataclasses.dataclass(frozen=True)
class Policy:
    """A deterministic policy network: `init(key, obs_size) -> params`, `apply(params, obs) ->
    action` in [-1, 1]; `module` is its Flax module."""

    module: nn.Module
    init: Callable
    apply: Callable


@dataclasses.dataclass(frozen=True)
class Learner:
    """The pure functions of one algorithm, as the trainers use them.

    - `init(key, hparams) -> state`: fresh networks and optimiser states, and the start values
      that come from the agent's traced hyperparameters (SAC, TQC: log alpha = log init_alpha);
    - `update(state, batch, key, step, hparams) -> (state, metrics)`: one gradient step (the
      trainers scan over it); `step` (a `Step`) says where it is in the run, for schedules (eq.
      23's K, TD3's delay), `hparams` one agent's traced hyperparameters, a dict of float32 scalars
      named in `algorithms.traced_fields` (the shared learning rates, discount, target smoothing
      and acting noise, and its declaration's `traced`);
    - `act(state, obs, key, hparams) -> action`: the action that collects experience (with its
      exploration, at the agent's traced acting noise where it has one);
    - `policy(actor_params, obs) -> action`: the deterministic policy (evaluation, notebooks);
    - `value(state, obs, action, env_steps, hparams) -> [B]`: the learner's own estimate of
      Q(s, a), what the evaluation compares with the discounted returns obtained (eval/q_bias);
    - `finite_parts(state, metrics) -> {"critic": tree, "actor": tree}`: what must stay finite;
    - `last_metrics`: names in `update`'s metrics logged as a chunk's last value, not its mean.
    """

    init: Callable
    update: Callable
    act: Callable
    policy: Callable
    value: Callable
    finite_parts: Callable
    last_metrics: tuple[str, ...]
    obs_size: int
    action_size: int


@struct.dataclass
class Step:
    """Where a gradient step is in the run: the same for every agent of a program, so the trainers
    pass it unbatched (outside the agents' `vmap`) and a learner's branch on it (`lax.cond`, e.g.
    TD3's delayed actor step) stays a branch that runs one side, where a branch on a value of each
    agent's state would become a select that computes both sides for every agent."""

    env_steps: jax.Array
    """Environment steps so far, this vectorised step's included (int32): eq. 23's t."""
    grad_steps: jax.Array
    """Gradient steps taken before this one (int32): 0 for the run's first."""

    @classmethod
    def at(cls, env_steps: int = 0, grad_steps: int = 0) -> "Step":
        return cls(jnp.int32(env_steps), jnp.int32(grad_steps))


@struct.dataclass
class ActorCriticState:
    """The state of a learner with a deterministic actor and target copies of actor and critic
    (KDAC, DDPG, TD3)."""

    actor_params: dict
    critic_params: dict
    target_actor_params: dict
    target_critic_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState


def init_actor_critic(config, key, policy: Policy, critic: nn.Module, obs_size: int,
                      action_size: int) -> ActorCriticState:
    """Fresh networks (the actor from the first half of `key`, the critic from the second), the
    targets equal to them, fresh Adam states (which do not depend on the rates: each update steps
    them at the agent's traced ones, `optimizers`)."""
    actor_key, critic_key = jax.random.split(key)
    actor_params = policy.init(actor_key, obs_size)
    critic_params = critic.init(critic_key, jnp.zeros((1, obs_size)), jnp.zeros((1, action_size)))
    return ActorCriticState(actor_params=actor_params, critic_params=critic_params,
                            target_actor_params=actor_params, target_critic_params=critic_params,
                            actor_opt_state=adam(config, config.actor_lr).init(actor_params),
                            critic_opt_state=adam(config, config.critic_lr).init(critic_params))


def actor_critic_finite_parts(state: ActorCriticState, metrics) -> dict:
    """What must stay finite in an `ActorCriticState` learner (KDAC, DDPG, TD3, SDPG): each loss
    with its online and target networks."""
    return {"critic": (metrics["critic_loss"], state.critic_params, state.target_critic_params),
            "actor": (metrics["actor_loss"], state.actor_params, state.target_actor_params)}


def deterministic_policy(config, action_size: int) -> Policy:
    """The MLP actor with tanh output of KDAC, DDPG and TD3, sized from the config."""
    actor = Actor(action_size, tuple(config.actor_hidden), config.actor_layer_norm, config.matmul_dtype)
    return Policy(module=actor, init=lambda key, obs_size: actor.init(key, jnp.zeros((1, obs_size))),
                  apply=actor.apply)


def deterministic_act(config, policy: Policy) -> Callable:
    """Acting with a deterministic actor: the target actor pi(s; phi-) (the paper's Algorithm 1)
    or the online one pi(s; phi) (`RunConfig.acting_actor`), plus N(0, sigma^2) noise at the
    agent's traced sigma (`hparams["explore_noise"]`, `RunConfig.acting_noise`), clipped to the
    action bounds. The noise is drawn whatever sigma is (a sweep's agents may differ in it, and a
    run at sigma = 0 shares its program); at sigma = 0 the action is the policy's exactly, as
    tanh keeps it in [-1, 1]."""
    actor = config.acting_actor

    def act(state, obs, key, hparams):
        params = state.target_actor_params if actor == "target" else state.actor_params
        action = policy.apply(params, obs)
        noise = hparams["explore_noise"] * jax.random.normal(key, action.shape)
        return jnp.clip(action + noise, -1.0, 1.0)

    return act


def adam_step(optimizer, grads, opt_state, params):
    """One optimiser step: (new params, new optimiser state)."""
    updates, opt_state = optimizer.update(grads, opt_state)
    return optax.apply_updates(params, updates), opt_state


def gradient_step(loss_fn, optimizer, params, opt_state, *args):
    """One optimiser step down `loss_fn(params, *args) -> (loss, aux)`:
    (loss, aux, new params, new optimiser state), all at the params before the step."""
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *args)
    with jax.named_scope("adam"):  # profiles label it (bench/profile_update.py)
        params, opt_state = adam_step(optimizer, grads, opt_state, params)
    return loss, aux, params, opt_state


def adam(config, learning_rate) -> optax.GradientTransformation:
    """Adam at `learning_rate` (a float, or a traced scalar: Adam's state does not depend on it, so
    a learner makes its optimisers' states at the config's rates and steps them at the agent's
    traced ones, `optimizers`): over each parameter array, or with `flat_optimizer` over one flat
    buffer of all of a network's parameters (`optax.flatten`): its moments are one vector, and one
    elementwise kernel updates every parameter. Adam is elementwise: the values are the same up to
    float32 rounding (XLA fuses the same operations otherwise)."""
    optimizer = optax.adam(learning_rate)
    return optax.flatten(optimizer) if config.flat_optimizer else optimizer


def optimizers(config, hparams) -> tuple[optax.GradientTransformation, optax.GradientTransformation]:
    """The actor's and the critic's Adam at one agent's traced `actor_lr` and `critic_lr`: made
    inside the update, so that the rates are arguments of the compiled program, not constants."""
    return adam(config, hparams["actor_lr"]), adam(config, hparams["critic_lr"])


def polyak(config, params, target_params, smoothing):
    """theta- <- xi theta + (1 - xi) theta-, xi = `smoothing` (the agent's traced
    `target_smoothing`); with `flat_optimizer`, over the network's parameters as one flat vector
    (the same elementwise update)."""
    if not config.flat_optimizer:
        return optax.incremental_update(params, target_params, smoothing)
    flat, unravel = ravel_pytree(params)
    return unravel(optax.incremental_update(flat, ravel_pytree(target_params)[0], smoothing))


def action_saturation(action) -> jax.Array:
    """The share of action components pinned at a bound, where tanh passes almost no gradient."""
    return jnp.mean((jnp.abs(action) > SATURATED).astype(jnp.float32))

