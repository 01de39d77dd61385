"""The env-independent agent of a run: its carry, the `Agent` (act, store, learn around the run's
`learner.Learner`), chunk metrics and keys, shared by the MJX trainer (`kdac_jax.mjx_trainer`) and the host-env
trainer (`kdac_jax.host_trainer`), neither of which imports the other (`kdac_jax.trainer` picks one).
"""

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kdac_jax import replay_buffer
from kdac_jax.envs import EnvState, VectorEnv
from kdac_jax.learner import Learner, Step
from kdac_jax.sharding import split_along_devices


@struct.dataclass
class TrainingCarry:
    """Everything a run needs to continue exactly: learner, buffer, envs, rng key, counters."""

    train_state: struct.PyTreeNode
    """The learner's state (`Learner.init`)."""
    buffer: replay_buffer.ReplayBuffer
    env_state: EnvState
    key: jax.Array
    env_steps: jax.Array
    hparams: dict = None
    """The agent's traced hyperparameters (`member_hyperparams`): arguments of every compiled
    program, not constants in it, so runs that differ only in them share their programs. Not
    checkpointed: a restored carry takes them from the run's config."""


def member_hyperparams(config) -> dict:
    """Each agent's values of the learner's traced fields (`config.sweepable`; agent m of
    `config.member_configs()`), the settings the agents of one program may differ in
    (`RunConfig.sweep`), and the run's `total_steps` (eq. 23's T), float32 on the host: the single
    run and a sweep's agent compute from the same float32 values. They travel in the carry
    (`TrainingCarry.hparams`), so a program does not depend on them. Scalars for one agent, [M]
    arrays along the agent axis for M agents."""
    members = config.member_configs()
    values = {name: np.array([m.traced_value(name) for m in members], np.float32)
              for name in (*config.sweepable, "total_steps")}
    return {k: v if len(members) > 1 else v[0] for k, v in values.items()}


def with_hyperparams(carry: TrainingCarry, config) -> TrainingCarry:
    """`carry` holding the run's `member_hyperparams`, as arrays."""
    return carry.replace(hparams={k: jnp.asarray(v) for k, v in member_hyperparams(config).items()})


def learner_part(carry: TrainingCarry) -> TrainingCarry:
    """What an evaluation reads of a carry (the learner's state, the step count, the hparams),
    without the buffer, the envs and the key: the argument of the compiled evaluation, so that a
    run's (which has them) and `kdac_jax.evaluate`'s of a checkpoint (which restores no buffer or
    envs) are one program, compiled once where the compilation cache is on."""
    return carry.replace(buffer=None, env_state=None, key=None)


CHUNK_LENGTH = jax.ShapeDtypeStruct((), jnp.int32)
"""The abstract length argument of a training chunk (`Trainer.compile_chunk`)."""


@dataclasses.dataclass(frozen=True)
class CompiledChunk:
    """A training chunk compiled ahead of time: `chunk(carry, num_env_steps=length) -> (carry,
    metrics)`, one program for every length; `program` is what was compiled (MJX: the XLA
    executable, whose `as_text()` is its HLO)."""

    program: Callable
    length: int

    def __call__(self, carry, num_env_steps: int | None = None):
        return self.program(carry, np.int32(self.length if num_env_steps is None else num_env_steps))


def ignore_trace(name: str) -> None:
    """The default `on_trace` of `make_train`: nothing. Tests pass a counter to assert that a run
    compiles each function once (no recompilation)."""


@dataclasses.dataclass(frozen=True)
class Trainer:
    """Pure jitted functions of one run shape (see `make_train`)."""

    init: Callable
    warmup: Callable
    train_chunk: Callable
    """`train_chunk(carry, num_env_steps=config.chunk_env_steps) -> (carry, metrics)`: one program
    for every length (the run's last, shorter chunk, the rest of a chunk a stop cut, the pieces
    of a paced chunk)."""
    compile_chunk: Callable
    """`compile_chunk(carry) -> CompiledChunk`: the same, compiled ahead of time."""
    evaluate: Callable
    compile_evaluate: Callable
    learner: Learner
    venv: VectorEnv


@dataclasses.dataclass(frozen=True)
class Agent:
    """The env-independent agent, shared by the MJX and the host trainers: how it acts, stores and
    learns.

    - `init(key, learner_key, env_state, hparams) -> carry`: fresh networks (from `learner_key`,
      with the agent's traced start values) and an empty buffer; `key` becomes the carry's key;
    - `random_action(carry) -> (key, action)`: uniform in [-1, 1] (warmup);
    - `act(carry, obs) -> (key, action, update_key)`: the learner's acting policy (`Learner.act`);
    (both return the carry's next key rather than the carry: on the host path a jitted function
    that returned the undonated carry would copy the whole replay buffer every env step);
    - `store(carry, transition) -> carry`: into the replay buffer, counting env steps;
    - `learn(carry, update_key, env_steps=None) -> (carry, metrics)`: `updates_per_env_step`
      gradient steps on batches from the buffer, at the carry's hyperparameters and the step count
      `env_steps` (the carry's where None; with agents vmapped, the trainer passes the count they
      share unbatched, so that the learner's branches on it stay branches: `learner.Step`);
    - `value(carry, obs, action) -> [B]`: the learner's Q estimate at the carry's step count.
    The carry's `hparams` are one agent's traced hyperparameters (`member_hyperparams`, scalars).
    """

    init: Callable
    random_action: Callable
    act: Callable
    store: Callable
    learn: Callable
    value: Callable


def make_agent(config, learner: Learner, mesh=None) -> Agent:
    action_size = learner.action_size

    def init(key, learner_key, env_state, hparams) -> TrainingCarry:
        return TrainingCarry(
            train_state=learner.init(learner_key, hparams),
            buffer=replay_buffer.init_buffer(config.buffer_size, learner.obs_size, action_size),
            env_state=env_state, key=key, env_steps=jnp.zeros((), jnp.int32))

    def random_action(carry: TrainingCarry):
        key, action_key = jax.random.split(carry.key)
        action = jax.random.uniform(action_key, (config.num_envs, action_size),
                                    minval=-1.0, maxval=1.0)
        return key, action

    def act(carry: TrainingCarry, obs):
        key, act_key, update_key = jax.random.split(carry.key, 3)
        return key, learner.act(carry.train_state, obs, act_key, carry.hparams), update_key

    def store(carry: TrainingCarry, transition) -> TrainingCarry:
        with jax.named_scope("replay_insert"):
            buffer = replay_buffer.insert(carry.buffer, transition)
        return carry.replace(buffer=buffer, env_steps=carry.env_steps + config.num_envs)

    def sgd_step(train_state, batch, key, step, hparams):
        if mesh is not None:  # each device computes the loss of its part of the batch
            batch = jax.lax.with_sharding_constraint(batch, split_along_devices(mesh))
        return learner.update(train_state, batch, key, step, hparams)

    def learn(carry: TrainingCarry, update_key, env_steps=None):
        env_steps = carry.env_steps if env_steps is None else env_steps
        # the gradient steps before this env step's: those of the vectorised steps since the warmup
        first = (env_steps // config.num_envs - config.warmup_env_steps - 1) * config.updates_per_env_step
        sample_keys, update_keys = jnp.moveaxis(jax.vmap(jax.random.split)(
            jax.random.split(update_key, config.updates_per_env_step)), 1, 0)
        # All of this env step's batches are drawn up front (the buffer does not change between
        # its gradient steps), so the update loop never holds the buffer: one gather, no copies.
        with jax.named_scope("replay_sample"):
            batches = jax.vmap(lambda k: replay_buffer.sample(carry.buffer, k, config.batch_size))(
                sample_keys)
        train_state, metrics = jax.lax.scan(
            lambda ts, xs: sgd_step(ts, xs[0], xs[1], Step(env_steps, first + xs[2]), carry.hparams),
            carry.train_state, (batches, update_keys, jnp.arange(config.updates_per_env_step)))
        # a step's metric: the mean over its gradient steps, or the last of the learner's last_metrics
        return carry.replace(train_state=train_state), {
            name: value[-1] if name in learner.last_metrics else jnp.mean(value)
            for name, value in metrics.items()}

    def value(carry: TrainingCarry, obs, action):
        return learner.value(carry.train_state, obs, action, carry.env_steps, carry.hparams)

    return Agent(init=init, random_action=random_action, act=act, store=store,
                 learn=learn, value=value)


def add_step(learner: Learner, totals: dict, metrics: dict) -> dict:
    """A chunk's running totals with one more env step's metrics: sums, and the newest value of
    the learner's `last_metrics` (the chunk keeps one fixed-size total per metric, so that its
    program does not depend on how many env steps it runs)."""
    return {name: value if name in learner.last_metrics else totals[name] + value
            for name, value in metrics.items()}


def chunk_metrics(learner: Learner, carry: TrainingCarry, totals: dict, length) -> dict:
    """A chunk's logged metrics from its totals over `length` env steps (`add_step`): means (the
    last value of the learner's `last_metrics`), the episodes that ended and their mean return,
    finiteness flags of the learner's parts (`training/finite_<part>`: a non-finite metric of any
    step makes its sum non-finite), the step count."""
    totals = dict(totals)
    episodes = totals.pop("episode_count")
    return_sum = totals.pop("episode_return_sum")
    metrics = {f"training/{name}": value if name in learner.last_metrics else value / length
               for name, value in totals.items()}
    metrics["training/episodes"] = episodes
    metrics["training/episode_return"] = jnp.where(
        episodes > 0, return_sum / jnp.maximum(episodes, 1), jnp.nan)
    for part, tree in learner.finite_parts(carry.train_state, totals).items():
        metrics[f"training/finite_{part}"] = _all_finite(tree)
    metrics["env_steps"] = carry.env_steps
    return metrics


def abstract_like(tree):
    """Shapes, dtypes and shardings of `tree`'s arrays, for the `compile_*` functions of a Trainer.

    An array on one device gets no sharding: lowered with one, a program is annotated with it and
    so is another program, to XLA and to JAX's persistent compilation cache, than the one that
    calling the jitted function with the array lowers, although both run the same (a program
    compiled ahead of time by a run and the same one called by `python -m kdac_jax.evaluate`, a
    notebook or a test would be compiled twice)."""
    def abstract(x):
        sharded = not isinstance(x.sharding, jax.sharding.SingleDeviceSharding)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding if sharded else None)

    return jax.tree.map(abstract, tree)


def initial_key(config) -> jax.Array:
    """The key `Trainer.init` takes: PRNGKey(seed), or with M agents the stack of each agent's
    PRNGKey(seed + i), i its seed index, so that agent m is the single run of
    `config.member_configs()[m]` (seed i of a multi-seed run is the single run with seed + i)."""
    keys = [jax.random.PRNGKey(member.seed) for member in config.member_configs()]
    return keys[0] if len(keys) == 1 else jnp.stack(keys)


def eval_key(config, env_steps: int) -> jax.Array:
    """The key of the run's evaluation at `env_steps` (stacked per agent, as `initial_key`): a
    function of the step alone, so a resumed run evaluates as an uninterrupted one, and
    `python -m kdac_jax.evaluate` can repeat a logged evaluation."""
    keys = [jax.random.fold_in(jax.random.PRNGKey(member.seed + 7919), env_steps)
            for member in config.member_configs()]
    return keys[0] if len(keys) == 1 else jnp.stack(keys)


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves))
