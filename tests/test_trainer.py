"""The fused trainer on the cheap point_mass task: learning, no re-trace, counters, K schedule."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdac_jax.envs import make_vector_env
from kdac_jax.evaluation import make_action_baseline
from kdac_jax.trainer import make_train

from conftest import TraceCounter, critic_updates, tiny_config


def random_policy_return(config, episodes=64):
    """Mean return of uniform random actions, scored like the evaluator (until termination)."""
    venv = make_vector_env(dataclasses.replace(config, num_envs=episodes))
    returns, _ = jax.jit(make_action_baseline(venv))(jax.random.PRNGKey(123), True)
    return float(returns.mean())


def test_learns_point_mass_far_above_random_policy():
    # it scores about 42 from 5k steps on (46.5 at 8k; uniform random actions about 8)
    config = tiny_config(num_envs=8, total_steps=8000, warmup_steps=1000, batch_size=64,
                         actor_hidden=(64, 64), critic_hidden=(64, 64), num_quantiles=16,
                         mc_samples=8, log_every=1000, buffer_size=8000, eval_episodes=16)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    assert int(carry.env_steps) == 1000 and int(carry.buffer.size) == 1000
    assert int(critic_updates(carry.train_state)) == 0
    for _ in range(7):
        carry, metrics = trainer.train_chunk(carry)
    assert int(metrics["env_steps"]) == 8000
    assert int(critic_updates(carry.train_state)) == 7 * config.chunk_env_steps * config.updates_per_env_step
    result = trainer.evaluate(carry, jax.random.PRNGKey(9))
    random_return = random_policy_return(config)
    # the trained policy scores about 45 of at most 50; uniform random actions about 8
    assert float(result["eval/episode_return"]) > random_return + 20.0, (result, random_return)
    assert traces["train_chunk"] == 1  # no recompilation after the first chunk
    assert traces["warmup"] == 1


def test_learns_to_balance_cartpole_where_falling_ends_the_episode():
    """Termination, as in MJX ant: the agent must learn what falling costs. Uniform random actions
    keep the pole up about 28 of 200 steps; a policy whose actions saturate the wrong way (what the
    paper's settings gave on 4 of 6 seeds at 10k steps) about 9."""
    config = tiny_config(env="cartpole", num_envs=8, total_steps=20_000, warmup_steps=1000,
                         batch_size=64, actor_hidden=(64, 64), critic_hidden=(64, 64),
                         num_quantiles=16, mc_samples=8, episode_length=200, log_every=1000,
                         buffer_size=20_000, eval_episodes=16, sort_kernel="auto")
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    for _ in range(19):
        carry, metrics = trainer.train_chunk(carry)
    assert int(metrics["env_steps"]) == 20_000
    result = trainer.evaluate(carry, jax.random.PRNGKey(9))
    random_return = random_policy_return(config)
    assert 15.0 < random_return < 45.0, random_return
    assert float(result["eval/episode_return"]) > random_return + 50.0, (result, random_return)
    assert float(metrics["training/action_saturation"]) < 1.0


@pytest.mark.parametrize("algorithm", ["kdac", "sac"])
def test_runs_of_one_program_shape_share_its_functions_and_train_as_their_own(algorithm, tmp_path):
    """Configs that differ only in the run's values (folder, seed, length, cadence, every traced
    field: SAC's start value init_alpha among them) share the jitted functions, traced once; each
    trains exactly as with functions of its own. A size is another program shape."""
    from kdac_jax.mjx_trainer import make_mjx_train
    from kdac_jax.trainer import RUN_FIELDS, initial_key, eval_key

    from test_algorithm_fields import OTHER_VALUE, SHARED_TRACED_VALUE

    base = tiny_config(algorithm=algorithm)
    values = {**OTHER_VALUE, **SHARED_TRACED_VALUE}
    other = dataclasses.replace(
        base, output_dir=str(tmp_path), run_name="other", seed=3, total_steps=3000, log_every=120,
        eval_every=600, checkpoint_every=240, keep_checkpoints=2, checkpoint_buffer=False,
        compilation_cache_dir=str(tmp_path / "xla"), wandb_project="p",
        **{name: values[name] for name in base.sweepable})  # not validated: no wandb here
    assert {f for f in RUN_FIELDS if getattr(other, f) == getattr(base, f)} == set()
    assert all(other.traced_value(n) != base.traced_value(n) for n in base.sweepable)
    shared, alone = make_train(base), make_train(other)
    assert alone.warmup is shared.warmup and alone.learner is shared.learner
    assert make_train(base, TraceCounter()).warmup is not shared.warmup  # a caller's on_trace: its own
    assert make_train(dataclasses.replace(base, buffer_size=3000)).warmup is not shared.warmup

    def trained(trainer):
        carry = trainer.warmup(trainer.init(initial_key(other)))
        carry, _ = trainer.train_chunk(carry)  # other's chunk length: 30 vectorised steps
        carry, metrics = trainer.train_chunk(carry, 7)
        return carry, metrics, trainer.evaluate(carry, eval_key(other, int(carry.env_steps)))

    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b, equal_nan=True)), trained(alone),
                        trained(make_mjx_train(other)))
    assert all(jax.tree.leaves(same))
    carry, _, _ = trained(alone)
    assert int(carry.env_steps) == 200 + 4 * (30 + 7)
    assert float(carry.hparams["total_steps"]) == 3000


def test_a_program_compiled_ahead_of_time_is_the_program_that_a_call_compiles():
    """A run compiles its chunk and evaluation ahead of time from abstract arguments
    (`abstract_like`); calling them with the arrays (`python -m kdac_jax.evaluate`, a notebook, a
    test) must lower the same program, or XLA and the persistent compilation cache see two and
    compile both. An array sharded over a mesh keeps its sharding."""
    from kdac_jax.agent import CHUNK_LENGTH, learner_part
    from kdac_jax.mjx_trainer import make_mjx_programs
    from kdac_jax.trainer import abstract_like, eval_key, initial_key

    config = tiny_config()
    programs = make_mjx_programs(config)
    carry, key = make_train(config).init(initial_key(config)), eval_key(config, 0)
    ahead, called = abstract_like(carry), carry
    assert (programs.chunk.lower(ahead, CHUNK_LENGTH).as_text()
            == programs.chunk.lower(called, jnp.asarray(50, jnp.int32)).as_text())
    # the evaluation program takes the carry's learner part, as the trainer passes it
    assert (programs.evaluate.lower(learner_part(ahead), key).as_text()
            == programs.evaluate.lower(learner_part(called), key).as_text())
    mesh = jax.sharding.Mesh(jax.devices()[:1], ("agents",))
    placed = jax.device_put(carry.env_steps, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    assert abstract_like(placed).sharding == placed.sharding


def test_chunk_metrics_and_k_schedule():
    config = tiny_config(total_steps=4000, warmup_steps=200, k_start=0.5, k_end=0.125, k_decay=0.5)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    ks = []
    for _ in range(9):
        carry, metrics = trainer.train_chunk(carry)
        for key in ("training/critic_loss", "training/actor_loss", "training/q_clip"):
            assert np.isfinite(float(metrics[key]))
        assert bool(metrics["training/finite_critic"]) and bool(metrics["training/finite_actor"])
        ks.append(int(metrics["training/num_clipped"]))
    # N = 8: K falls from floor(0.5 * 8) = 4 toward floor(0.125 * 8) = 1 within T * d_decay = 2000 steps
    assert ks[0] <= 4 and ks[-1] == 1 and all(a >= b for a, b in zip(ks, ks[1:]))
    assert traces["train_chunk"] == 1


def test_acting_uses_target_actor():
    """Algorithm 1: a_t = pi(s_t; phi-). Different online params leave the stored actions unchanged."""
    config = tiny_config()
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(jax.random.PRNGKey(0)))
    scrambled = carry.replace(train_state=carry.train_state.replace(
        actor_params=jax.tree.map(lambda x: x + 3.0, carry.train_state.actor_params)))
    index = int(carry.buffer.insert_index)
    a, _ = trainer.train_chunk(jax.tree.map(jnp.copy, carry))
    b, _ = trainer.train_chunk(scrambled)
    np.testing.assert_array_equal(a.buffer.data.action[index:index + config.num_envs],
                                  b.buffer.data.action[index:index + config.num_envs])


def test_ablations_are_config_switches_that_train():
    """Fig. 7 ablations: no KL regularisation, no clipping (K = 0), non-distributional (N = 1)."""
    ablations = {"no_kl": dict(kl_regularization=False), "no_clip": dict(k_start=0.0, k_end=0.0),
                 "non_distributional": dict(num_quantiles=1, k_start=0.0, k_end=0.0),
                 "eta_sweep": dict(eta=50.0), "n_sweep": dict(mc_samples=2)}
    for name, overrides in ablations.items():
        config = tiny_config(**overrides)
        trainer = make_train(config)
        carry, metrics = trainer.train_chunk(trainer.warmup(trainer.init(jax.random.PRNGKey(0))))
        assert np.isfinite(float(metrics["training/critic_loss"])), name
        if name in ("no_clip", "non_distributional"):
            assert int(metrics["training/num_clipped"]) == 0, name
