"""Several seeds in one program: vmapped agents that differ, match their single-seed runs, and log
mean, spread and per-seed values."""

import dataclasses

import jax
import numpy as np

from kdac_jax import checkpoint, runner
from kdac_jax.metrics_log import read_metrics
from kdac_jax.trainer import initial_key, make_train

from conftest import TraceCounter, tiny_config


def test_seeds_differ_shapes_right_and_seed_i_is_the_single_run_with_seed_plus_i():
    config = tiny_config(num_seeds=3, seed=10)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    carry, metrics = trainer.train_chunk(carry)
    assert carry.buffer.data.obs.shape == (3, config.buffer_size, 2)
    assert metrics["training/critic_loss"].shape == (3,)
    kernels = np.asarray(carry.train_state.actor_params["params"]["Dense_0"]["kernel"])
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])
    assert traces["train_chunk"] == 1

    single_config = dataclasses.replace(config, num_seeds=1, seed=11)
    single = make_train(single_config)
    one = single.warmup(single.init(initial_key(single_config)))
    one, single_metrics = single.train_chunk(one)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[1], b, rtol=1e-4, atol=1e-5),
                 carry.train_state.actor_params, one.train_state.actor_params)
    np.testing.assert_allclose(metrics["training/critic_loss"][1],
                               single_metrics["training/critic_loss"], rtol=1e-4)
    result = trainer.evaluate(carry, jax.numpy.stack([jax.random.PRNGKey(i) for i in range(3)]))
    assert result["eval/episode_return"].shape == (3,)


def test_multi_seed_run_logs_mean_std_and_per_seed_and_exports_each_agent(tmp_path):
    config = tiny_config(num_seeds=2, output_dir=str(tmp_path), run_name="s", total_steps=1000)
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False)
    last = read_metrics(run_dir)[-1]
    per_seed = [last["eval/episode_return/seed_0"], last["eval/episode_return/seed_1"]]
    np.testing.assert_allclose(last["eval/episode_return"], np.mean(per_seed), rtol=1e-6)
    np.testing.assert_allclose(last["eval/episode_return/seeds_std"], np.std(per_seed), rtol=1e-6,
                               atol=1e-9)
    assert last["env_steps"] == 1000 and checkpoint.latest_step(run_dir) == 1000
    obs = np.zeros((1, 2), np.float32) + 0.5
    first, _ = checkpoint.load_policy(run_dir, seed_index=0)
    second, _ = checkpoint.load_policy(run_dir, seed_index=1)
    assert not np.allclose(first(obs), second(obs))


def test_td3_delayed_step_is_a_branch_with_seeds_vmapped_and_runs_every_policy_delay_steps():
    """The agents share their step count, so it enters their vmap unbatched: TD3's `lax.cond` on
    the delay stays a conditional in the compiled 2-seed chunk (a branch on each agent's own
    counter would be a select that runs the actor step on every step), and the actor steps once
    every policy_delay gradient steps, counted from the run's first (Adam's step counts)."""
    config = tiny_config(algorithm="td3", num_seeds=2, num_envs=2, update_ratio=0.5,
                         log_every=2, policy_delay=3, act_with="online", explore_noise=0.1)
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    assert "conditional" in trainer.compile_chunk(carry).program.as_text()
    for steps, actor_steps in zip(range(1, 6), (0, 0, 1, 1, 1)):  # chunks of one gradient step
        carry, _ = trainer.train_chunk(carry)
        np.testing.assert_array_equal(carry.train_state.critic_opt_state[0].count, [steps] * 2)
        # the delayed steps are the third, sixth, ... (grad_steps % 3 == 2, counted from 0)
        np.testing.assert_array_equal(carry.train_state.actor_opt_state[0].count, [actor_steps] * 2)
