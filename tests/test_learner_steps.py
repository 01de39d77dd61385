"""Every algorithm's gradient steps, from the registry's list: each actor step moves its parameters
up the objective of the paper's actor (computed here from the learner's own value estimate and
policy, against the critic just updated), and each optimiser's state is carried from step to step.

The first Adam step of a parameter is -lr g / (|g| + eps) (its moments are g and g^2 after bias
correction): its sign is the sign of -g. So the sign of an actor parameter's change after a fresh
optimiser's first step says which gradient the learner took, whatever its logged loss says."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from kdac_jax import algorithms
from kdac_jax.agent import member_hyperparams
from kdac_jax.config import ALGORITHMS
from kdac_jax.learner import Step
from kdac_jax.networks import sample_squashed

from conftest import random_transitions, tiny_config

OBS, ACT, BATCH = 3, 2, 64
SIZES = dict(num_quantiles=64, mc_samples=4)  # n for SDPG: its actor and value draw other noise


def _config(name):
    own = {k: v for k, v in SIZES.items() if k in ALGORITHMS[name].owns}
    return tiny_config(algorithm=name, **own)


def _flat(tree) -> np.ndarray:
    return np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])


def _soft_objective(config, state, obs, key):
    """SAC / TQC: mean(alpha log pi(a|s) - Q(s, a)), a ~ pi(.|s) reparameterised with the actor's
    half of the update's key, Q the learner's own estimate."""
    module = algorithms.make_policy(config, ACT).module
    learner = algorithms.make_learner(config, OBS, ACT)
    alpha = jnp.exp(state.log_alpha)
    actor_key = jax.random.split(key)[1]

    def objective(actor_params, critic_state):
        action, log_prob = sample_squashed(*module.apply(actor_params, obs), actor_key)
        q = learner.value(critic_state, obs, action, config.warmup_steps, member_hyperparams(config))
        return jnp.mean(alpha * log_prob - q)

    return objective


def _deterministic_objective(config, state, obs, key):
    """KDAC, DDPG, TD3, SDPG: -mean Q(s, pi(s)), Q the learner's own estimate (KDAC's Q_clip at the
    run's K, TD3's Q_1, SDPG's mean generated sample)."""
    learner = algorithms.make_learner(config, OBS, ACT)

    def objective(actor_params, critic_state):
        action = learner.policy(actor_params, obs)
        return -jnp.mean(learner.value(critic_state, obs, action, config.warmup_steps,
                                       member_hyperparams(config)))

    return objective


@pytest.mark.parametrize("name", ALGORITHMS)
def test_the_actor_step_goes_down_its_objective_against_the_updated_online_critic(name):
    config = _config(name)
    learner = algorithms.make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    # target critics unlike the online ones: a step through a target critic points elsewhere
    other = learner.init(jax.random.PRNGKey(1), member_hyperparams(config))
    state = state.replace(target_critic_params=other.critic_params)
    batch = random_transitions(jax.random.PRNGKey(2), BATCH, OBS, ACT)
    key = jax.random.PRNGKey(3)
    step = Step.at(env_steps=config.warmup_steps, grad_steps=1)  # TD3's delayed actor steps here
    after, _ = jax.jit(learner.update)(state, batch, key, step, member_hyperparams(config))
    moved = _flat(after.actor_params) - _flat(state.actor_params)
    make = _soft_objective if hasattr(state, "log_alpha") else _deterministic_objective
    objective = make(config, state, batch.obs, key)
    # the critic as the actor saw it: updated, with the actor's own parameters before its step
    gradient = _flat(jax.grad(objective)(state.actor_params, after.replace(actor_params=state.actor_params)))
    significant = np.abs(gradient) > 1e-6 * np.max(np.abs(gradient))
    agree = np.mean(np.sign(moved[significant]) == -np.sign(gradient[significant]))
    # all agree where the objective is the learner's own (KDAC, DDPG, TD3, SAC, TQC: 1.0); SDPG's
    # value draws other noise than its actor loss (0.9+); a wrong gradient agrees about half the time
    assert agree > 0.85, agree
    # Adam's first step: lr g / (|g| + eps), lr but where |g| is near eps
    np.testing.assert_allclose(np.median(np.abs(moved[significant])), config.actor_lr, rtol=0.01)


def _adam_counts(opt_state) -> list[int]:
    return [int(s.count) for s in jax.tree.leaves(
        opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
        if isinstance(s, optax.ScaleByAdamState)]


@pytest.mark.parametrize("name", ALGORITHMS)
def test_each_optimiser_state_is_carried_from_step_to_step(name):
    """After t updates, each Adam state has counted the steps at which its parameters moved, and
    its moments are not a single step's (a state not carried would count 1 or 0)."""
    config = _config(name)
    learner = algorithms.make_learner(config, OBS, ACT)
    state = learner.init(jax.random.PRNGKey(0), member_hyperparams(config))
    update = jax.jit(learner.update)
    fields = [f for f in vars(state) if f.endswith("_opt_state")]
    moved = {f: 0 for f in fields}
    steps = 6
    for t in range(steps):
        batch = random_transitions(jax.random.PRNGKey(10 + t), BATCH, OBS, ACT)
        new, _ = update(state, batch, jax.random.PRNGKey(100 + t),
                        Step.at(config.warmup_steps + t, t), member_hyperparams(config))
        for f in fields:  # actor_opt_state steps actor_params, alpha_opt_state log_alpha
            prefix = f.removesuffix("_opt_state")
            params = next(getattr(new, p) for p in (f"{prefix}_params", f"log_{prefix}") if hasattr(new, p))
            before = next(getattr(state, p) for p in (f"{prefix}_params", f"log_{prefix}") if hasattr(state, p))
            moved[f] += int(not np.array_equal(_flat(params), _flat(before)))
        state = new
    for f in fields:
        counts = _adam_counts(getattr(state, f))
        assert counts and all(c == moved[f] for c in counts), (f, counts, moved[f])
        assert moved[f] >= steps // 2  # every step, or every policy_delay-th
    assert not hasattr(state, "grad_steps")  # one step counter: the shared `learner.Step`


def _params(state) -> dict:
    return {f: getattr(state, f) for f in vars(state) if f.endswith("_params") or f == "log_alpha"}


@pytest.mark.parametrize("name", ALGORITHMS)
def test_flat_optimizer_buffers_take_the_same_steps(name):
    """flat_optimizer: each Adam state's moments are one vector of all the network's parameters,
    and the parameters, targets and temperature after t updates are those of per-array Adam up to
    float32 rounding (XLA fuses the same elementwise ops otherwise: a last-bit difference)."""
    per_array = _config(name)
    flat = dataclasses.replace(per_array, flat_optimizer=True).validate()
    states = {}
    for config in (per_array, flat):
        learner = algorithms.make_learner(config, OBS, ACT)
        state, update = learner.init(jax.random.PRNGKey(0), member_hyperparams(config)), jax.jit(learner.update)
        for t in range(4):
            batch = random_transitions(jax.random.PRNGKey(10 + t), BATCH, OBS, ACT)
            state, _ = update(state, batch, jax.random.PRNGKey(100 + t),
                              Step.at(config.warmup_steps + t, t), member_hyperparams(config))
        states[config.flat_optimizer] = state
    same = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)
    jax.tree.map(same, _params(states[True]), _params(states[False]))
    for field in (f for f in vars(states[True]) if f.endswith("_opt_state")):
        adam_states = [s for s in jax.tree.leaves(getattr(states[True], field), is_leaf=lambda x: isinstance(
            x, optax.ScaleByAdamState)) if isinstance(s, optax.ScaleByAdamState)]
        assert adam_states and all(np.ndim(s.mu) == 1 for s in adam_states), field
        per = [s for s in jax.tree.leaves(getattr(states[False], field), is_leaf=lambda x: isinstance(
            x, optax.ScaleByAdamState)) if isinstance(s, optax.ScaleByAdamState)]
        same(adam_states[0].mu, _flat(per[0].mu))


def test_the_fused_trainer_with_flat_optimizer_buffers_trains_the_same_chunk():
    from kdac_jax.trainer import initial_key, make_train

    results = []
    for flat in (False, True):
        config = tiny_config(flat_optimizer=flat)
        trainer = make_train(config)
        carry, _ = trainer.train_chunk(trainer.warmup(trainer.init(initial_key(config))))
        results.append(_params(carry.train_state))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7), results[0], results[1])
