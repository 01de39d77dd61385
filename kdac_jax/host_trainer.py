"""The trainer for `gym:` environments: gymnasium steps on the host, everything else stays jitted.

Per vectorised env step: one jitted `act` (the learner's acting policy), the host env step, then the jitted,
donated `store` (replay insert) and `learn` (`updates_per_env_step` fused gradient steps), the same
functions the MJX trainer scans over. The run state is the same `TrainingCarry`, with no env state
in it: the gymnasium envs live on the host, so a resumed run restores the learner, buffer, key and counters
exactly and starts fresh episodes.
"""

import jax
import jax.numpy as jnp
import numpy as np

from kdac_jax.agent import (CompiledChunk, Trainer, TrainingCarry, chunk_metrics, ignore_trace,
                            make_agent, member_hyperparams, with_hyperparams)
from kdac_jax.algorithms import make_learner
from kdac_jax.evaluation import episode_metrics
from kdac_jax.host_envs import HostVectorEnv
from kdac_jax.replay_buffer import Transition

EVAL_SEED_OFFSET = 10_000  # evaluation envs draw their resets apart from the training envs'


def make_host_train(config, on_trace=ignore_trace) -> Trainer:
    """`make_train` for a `gym:` env: the same Trainer interface (see `kdac_jax.mjx_trainer`)."""
    venv = HostVectorEnv(config.env, config.num_envs, config.time_limit, config.seed)
    eval_venv = HostVectorEnv(config.env, config.eval_episodes, config.time_limit,
                              config.seed + EVAL_SEED_OFFSET)
    learner = make_learner(config, venv.obs_size, venv.action_size)
    agent = make_agent(config, learner)

    def counted(name, fn):
        def traced(*args):
            on_trace(name)
            return fn(*args)
        return traced

    random_action = jax.jit(agent.random_action)
    store = jax.jit(agent.store, donate_argnums=0)
    act = jax.jit(counted("act", agent.act))
    learn = jax.jit(counted("train_chunk", agent.learn),
                    donate_argnums=0)
    summarize = jax.jit(lambda carry, totals, length: chunk_metrics(learner, carry, totals, length))

    def act_and_score(train_state, env_steps, hparams, obs):
        action = learner.policy(train_state.actor_params, obs)
        return action, learner.value(train_state, obs, action, env_steps, hparams)

    act_and_score = jax.jit(counted("evaluate", act_and_score))

    def init(key) -> TrainingCarry:
        key, learner_key, _ = jax.random.split(key, 3)
        venv.reset(config.seed)
        hparams = member_hyperparams(config)  # one agent
        return with_hyperparams(jax.jit(agent.init)(key, learner_key, None, hparams), config)

    def warmup(carry: TrainingCarry) -> TrainingCarry:
        on_trace("warmup")
        for _ in range(config.warmup_env_steps):
            key, action = random_action(carry)
            carry = carry.replace(key=key)
            transition, *_ = venv.step(np.asarray(action))
            carry = store(carry, transition)
        return carry

    def run_chunk(carry: TrainingCarry, act_fn, learn_fn, length: int):
        per_step, returns, episodes = [], 0.0, 0
        for _ in range(length):
            key, action, update_key = act_fn(carry, venv.obs)
            carry = carry.replace(key=key)
            transition, done, _, ended = venv.step(np.asarray(action))
            carry, metrics = learn_fn(store(carry, transition), update_key)
            per_step.append(metrics)
            returns, episodes = returns + float(ended.sum()), episodes + int(done.sum())
        stacked = jax.tree.map(lambda *x: np.stack(x), *jax.device_get(per_step))
        totals = {name: values[-1] if name in learner.last_metrics else values.sum(axis=0)
                  for name, values in stacked.items()}  # as `agent.add_step` adds them up
        totals["episode_count"] = np.int32(episodes)
        totals["episode_return_sum"] = np.float32(returns)
        return carry, summarize(carry, totals, np.int32(length))

    def train_chunk(carry: TrainingCarry, num_env_steps: int = config.chunk_env_steps):
        return run_chunk(carry, act, learn, int(num_env_steps))

    def compile_chunk(carry: TrainingCarry):
        """Compiles `act` and `learn` ahead of time for this run's shapes; returns the chunk
        of host steps (`agent.CompiledChunk`)."""
        rows = lambda *shape: jax.ShapeDtypeStruct((config.num_envs, *shape), jnp.float32)
        obs_size, action_size = venv.obs_size, venv.action_size
        transition = Transition(obs=rows(obs_size), action=rows(action_size), reward=rows(),
                                next_obs=rows(obs_size), terminated=rows())
        act_compiled = act.lower(carry, transition.obs).compile()
        update_key = jax.eval_shape(agent.act, carry, transition.obs)[2]
        learn_compiled = learn.lower(carry, update_key).compile()
        return CompiledChunk(lambda c, n: run_chunk(c, act_compiled, learn_compiled, int(n)),
                             config.chunk_env_steps)

    def evaluate(carry: TrainingCarry, key):
        """`eval_episodes` deterministic episodes in parallel, scored as the MJX evaluator does."""
        obs = eval_venv.reset(int(jax.random.randint(key, (), 0, 2**31 - 1)))
        shape = (config.time_limit, config.eval_episodes)
        rewards, alive_steps, q = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        alive = np.ones(config.eval_episodes)
        terminated = np.zeros(config.eval_episodes)
        for t in range(config.time_limit):
            action, q_t = jax.device_get(act_and_score(carry.train_state, carry.env_steps,
                                                       carry.hparams, obs))
            transition, done, term, _ = eval_venv.step(action)
            rewards[t], alive_steps[t], q[t] = transition.reward, alive, q_t
            terminated = np.where(alive > 0, term.astype(float), terminated)
            alive = alive * (1.0 - done)
            obs = eval_venv.obs
            if not alive.any():
                break
        return episode_metrics(jnp.asarray(rewards), jnp.asarray(alive_steps),
                               jnp.asarray(terminated), jnp.asarray(q), carry.hparams["discount"])

    return Trainer(init=init, warmup=warmup, train_chunk=train_chunk, compile_chunk=compile_chunk,
                   evaluate=evaluate, compile_evaluate=lambda carry, key: evaluate,  # host loop
                   learner=learner, venv=venv)
