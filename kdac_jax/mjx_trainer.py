"""The fused MJX trainer: env stepping, replay insertion, sampling and the learner's updates under
one `jax.jit` + `lax.scan` per chunk, with the whole run state in one named, donated carry.

training_chunk -> env_step (the learner acts, store, then `updates_per_env_step` x sgd_step), repeated
as many times as the chunk's length argument says (one program for every length)
"""

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from kdac_jax.agent import (CHUNK_LENGTH, CompiledChunk, Trainer, TrainingCarry, add_step, chunk_metrics,
                            ignore_trace, initial_key, learner_part, make_agent, member_hyperparams,
                            with_hyperparams)
from kdac_jax.algorithms import make_learner
from kdac_jax.envs import VectorEnv, make_vector_env
from kdac_jax.evaluation import make_evaluator
from kdac_jax.learner import Learner
from kdac_jax.sharding import carry_shardings, make_mesh, replicated, resolve_num_devices


@dataclasses.dataclass(frozen=True)
class MjxPrograms:
    """The jitted functions of one program shape (`make_mjx_programs`), which no value of a run
    enters as a constant: `init(key, hparams)`, `warmup(carry)`, `chunk(carry, length)`,
    `evaluate(learner_part(carry), key)`; `make_mjx_train` binds them to a run's values."""

    init: Callable
    warmup: Callable
    chunk: Callable
    evaluate: Callable
    learner: Learner
    venv: VectorEnv
    mesh: object


def make_mjx_train(config, on_trace=ignore_trace, programs: MjxPrograms | None = None) -> Trainer:
    """Builds the jitted functions of a run on a JAX env (MJX/brax or a local one).

    - `init(key) -> carry`: fresh networks, empty buffer, reset envs;
    - `warmup(carry) -> carry`: `config.warmup_env_steps` vectorised steps of uniform random actions;
    - `train_chunk(carry, num_env_steps=config.chunk_env_steps) -> (carry, metrics)`: that many
      vectorised steps, each followed by `config.updates_per_env_step` gradient steps; the carry
      is donated. The number of steps is an argument of the program, not a constant in it, so one
      program serves every chunk length (a shorter one ends a run, `config.chunk_lengths`; a stop
      cuts one; pacing trains pieces); `compile_chunk(carry)` returns it compiled ahead of time;
    - `evaluate(carry, key) -> metrics`: deterministic episodes with the learner's policy, and its
      value estimate (KDAC: Q_clip) at the visited state-actions against the discounted returns;
      `compile_evaluate(carry, key)` returns it compiled ahead of time. Its program takes the
      carry's `learner_part` (no buffer, envs or key), so a checkpoint's evaluation, which restores
      no buffer or envs, is the run's program.
    The `compile_*` functions take concrete or abstract (`jax.ShapeDtypeStruct`) arguments, so they
    can run in threads while the warmup runs (`kdac_jax.runner`).
    `on_trace(name)` is called whenever `warmup`, `train_chunk` or `evaluate` is traced, that is
    compiled (tests count these to assert that a run compiles each once).

    With M = `config.num_members` > 1 agents (seeds, and the settings of `config.sweep`) each
    function maps over a leading agent axis of the carry, the keys (`initial_key`) and the
    metrics; agent m trains with its own traced hyperparameters (`member_hyperparams`: the
    learning rates, discount, target smoothing, acting noise, the algorithm's own, eq. 23's T),
    which the carry holds along that axis. With several
    devices the carry is sharded across them (`kdac_jax.sharding`); the functions are the same.
    `programs` (`make_mjx_programs`) may come from another config of the same program shape
    (`kdac_jax.trainer.program_config`): the Trainer binds them to this config's values.
    """
    programs = programs or make_mjx_programs(config, on_trace)
    mesh = programs.mesh

    def init_carry(key) -> TrainingCarry:
        # the hparams are arguments of the compiled init (the traced start values, SAC's
        # init_alpha) and attached after it, not made inside it, so that the init program holds
        # no run's values (another total_steps, eta or K shares it)
        carry = with_hyperparams(programs.init(key, member_hyperparams(config)), config)
        if mesh is None:
            return carry
        return carry.replace(hparams=jax.device_put(carry.hparams, replicated(mesh)))

    def run_chunk(carry: TrainingCarry, num_env_steps=config.chunk_env_steps):
        return programs.chunk(carry, jnp.asarray(num_env_steps, jnp.int32))

    def compile_evaluate(carry: TrainingCarry, key):
        compiled = programs.evaluate.lower(learner_part(carry), key).compile()
        return lambda carry, key: compiled(learner_part(carry), key)

    return Trainer(init=init_carry, warmup=programs.warmup, train_chunk=run_chunk,
                   compile_chunk=lambda carry: CompiledChunk(
                       programs.chunk.lower(carry, CHUNK_LENGTH).compile(), config.chunk_env_steps),
                   evaluate=lambda carry, key: programs.evaluate(learner_part(carry), key),
                   compile_evaluate=compile_evaluate, learner=programs.learner, venv=programs.venv)


def make_mjx_programs(config, on_trace=ignore_trace) -> MjxPrograms:
    """The jitted functions of `config`'s program shape (see `make_mjx_train`)."""
    num_devices = resolve_num_devices(config)
    mesh = make_mesh(num_devices) if num_devices > 1 else None
    venv = make_vector_env(config)
    eval_venv = dataclasses.replace(venv, num_envs=config.eval_episodes)
    learner = make_learner(config, venv.obs_size, venv.action_size)
    evaluate_policy = make_evaluator(eval_venv, learner.policy)
    agent = make_agent(config, learner, mesh)
    many = config.num_members > 1

    def init(key, hparams) -> TrainingCarry:
        key, learner_key, env_key = jax.random.split(key, 3)
        return agent.init(key, learner_key, venv.reset(env_key), hparams)

    def collect(carry: TrainingCarry, action) -> tuple[TrainingCarry, object, object]:
        with jax.named_scope("env_step"):
            env_state, transition, stats = venv.step(carry.env_state, action)
        return carry.replace(env_state=env_state), transition, stats

    def warmup(carry: TrainingCarry) -> TrainingCarry:
        on_trace("warmup")

        def random_step(carry, _):
            key, action = agent.random_action(carry)
            carry, transition, _ = collect(carry.replace(key=key), action)
            return agent.store(carry, transition), None

        carry, _ = jax.lax.scan(random_step, carry, None, length=config.warmup_env_steps)
        return carry

    def env_step(state, _):
        carry, env_steps = state  # env_steps: the count the agents share, unbatched (`learner.Step`)
        key, action, update_key = agent.act(carry, carry.env_state.brax_state.obs)
        carry, transition, stats = collect(carry.replace(key=key), action)
        env_steps = env_steps + config.num_envs
        carry, metrics = agent.learn(agent.store(carry, transition), update_key, env_steps)
        metrics.update(episode_return_sum=stats.return_sum, episode_count=stats.count)
        return (carry, env_steps), metrics

    def agent_chunk(carry: TrainingCarry, env_steps, length):
        totals = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                              jax.eval_shape(env_step, (carry, env_steps), None)[1])

        def step(_, state):
            carry, env_steps, totals = state
            (carry, env_steps), metrics = env_step((carry, env_steps), None)
            return carry, env_steps, add_step(learner, totals, metrics)

        carry, _, totals = jax.lax.fori_loop(0, length, step, (carry, env_steps, totals))
        return carry, chunk_metrics(learner, carry, totals, length)

    def train_chunk(carry: TrainingCarry, length):
        on_trace("train_chunk")
        if not many:
            return agent_chunk(carry, carry.env_steps, length)
        # every agent is at the same step: its count enters the vmap unbatched, as does the length
        return jax.vmap(agent_chunk, in_axes=(0, None, None))(carry, carry.env_steps[0], length)

    def agent_evaluate(carry: TrainingCarry, key):
        return evaluate_policy(carry.train_state.actor_params,
                               lambda obs, action: agent.value(carry, obs, action), key,
                               carry.hparams["discount"])

    def evaluate(carry: TrainingCarry, key):
        on_trace("evaluate")
        return (jax.vmap(agent_evaluate) if many else agent_evaluate)(carry, key)

    if many:  # independent agents side by side in one program: a leading agent axis
        init, warmup = jax.vmap(init), jax.vmap(warmup)

    carry_layout, chunk_layout, init_layout = {}, {}, {}
    if num_devices > 1:  # pin the layout so every chunk sees the same shardings (no recompile)
        shapes = with_hyperparams(jax.eval_shape(init, initial_key(config), member_hyperparams(config)),
                                  config)
        shardings = carry_shardings(shapes, mesh)
        carry_layout = {"out_shardings": shardings}
        chunk_layout = {"out_shardings": (shardings, replicated(mesh))}
        init_layout = {"out_shardings": shardings.replace(hparams=None)}
    return MjxPrograms(init=jax.jit(init, **init_layout),
                       warmup=jax.jit(warmup, donate_argnums=0, **carry_layout),
                       chunk=jax.jit(train_chunk, donate_argnums=0, **chunk_layout),
                       evaluate=jax.jit(evaluate), learner=learner, venv=venv, mesh=mesh)
