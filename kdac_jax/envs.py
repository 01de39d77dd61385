"""Vectorised brax / MJX environments with time limits and auto-reset that keep the true next obs.

Brax's own AutoResetWrapper replaces a finished episode's observation with a cached first state's;
here the transition keeps the true s' and finished environments get a fresh random reset.
"""

import contextlib
import functools
import io
import warnings
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from kdac_jax.config import ConfigError, closest_name, is_host_env
from kdac_jax.host_envs import host_env_sizes, make_gym_env
from kdac_jax.replay_buffer import Transition


@functools.cache
def _brax_envs():
    """brax.envs, imported on first use (a run on the local envs never imports brax or MJX: about
    1.5 s of every start). mujoco.mjx prints "Failed to import warp" twice at import when its
    optional Warp backend (which this package does not use) is not installed; that line is noise at
    every start, so it is dropped."""
    with contextlib.redirect_stdout(io.StringIO()):
        from brax import envs as brax_envs
    return brax_envs


@struct.dataclass
class State:
    """A local env's state, with the fields (and so the checkpoint layout) of brax's env State."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


class LocalEnv:
    """An env written in plain JAX (no physics pipeline) with brax's Env interface (reset, step,
    observation_size, action_size, backend), sized by two class attributes."""

    OBS_SIZE: int
    ACTION_SIZE: int

    @property
    def observation_size(self) -> int:
        return self.OBS_SIZE

    @property
    def action_size(self) -> int:
        return self.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "jax"


class PointMass(LocalEnv):
    """A cheap 2-D task for tests and CPU demos: move a point to the origin.

    obs = position, action = velocity in [-1, 1]^2 (scaled by 0.1 per step), reward =
    exp(-4 |pos|^2) in (0, 1]; the episode terminates when the point leaves the box [-2, 2]^2.
    A random policy scores far below one that heads for the origin.
    """

    OBS_SIZE, ACTION_SIZE = 2, 2

    def reset(self, rng) -> State:
        pos = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=pos, obs=pos, reward=zero, done=zero)

    def step(self, state: State, action) -> State:
        pos = state.pipeline_state + 0.1 * jnp.clip(action, -1.0, 1.0)
        reward = jnp.exp(-4.0 * jnp.sum(pos**2))
        done = jnp.any(jnp.abs(pos) > 2.0).astype(jnp.float32)
        return state.replace(pipeline_state=pos, obs=pos, reward=reward, done=done)


class CartPole(LocalEnv):
    """Cart-pole balancing with termination, a cheap test of what falling costs (Barto et al. 1983
    dynamics, Euler steps of 0.02 s, as in gymnasium's CartPole-v1, with a continuous force).

    obs = (x, x_dot, theta, theta_dot), action = force / 10 N in [-1, 1], reward 1 per step; the
    episode terminates when the pole leans past 12 degrees or the cart leaves [-2.4, 2.4]. Uniform
    random actions keep it up for about 20 steps; a policy that learnt to balance, to the time limit.
    """

    OBS_SIZE, ACTION_SIZE = 4, 1
    gravity, cart_mass, pole_mass, half_length, max_force, dt = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    max_angle, max_x = 12 * jnp.pi / 180, 2.4

    def reset(self, rng) -> State:
        obs = jax.random.uniform(rng, (4,), minval=-0.05, maxval=0.05)
        zero = jnp.zeros(())
        return State(pipeline_state=obs, obs=obs, reward=zero, done=zero)

    def step(self, state: State, action) -> State:
        x, x_dot, theta, theta_dot = state.pipeline_state
        force = self.max_force * jnp.clip(action[0], -1.0, 1.0)
        total_mass = self.cart_mass + self.pole_mass
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        lean = (force + self.pole_mass * self.half_length * theta_dot**2 * sin) / total_mass
        theta_acc = (self.gravity * sin - cos * lean) / (
            self.half_length * (4.0 / 3.0 - self.pole_mass * cos**2 / total_mass))
        x_acc = lean - self.pole_mass * self.half_length * theta_acc * cos / total_mass
        obs = jnp.stack([x + self.dt * x_dot, x_dot + self.dt * x_acc,
                         theta + self.dt * theta_dot, theta_dot + self.dt * theta_acc])
        done = ((jnp.abs(obs[0]) > self.max_x) | (jnp.abs(obs[2]) > self.max_angle))
        return state.replace(pipeline_state=obs, obs=obs, reward=jnp.ones(()),
                             done=done.astype(jnp.float32))


LOCAL_ENVS = {"point_mass": PointMass, "cartpole": CartPole}


def available_envs() -> list[str]:
    return sorted(set(_brax_envs()._envs) | set(LOCAL_ENVS))


def make_env(name: str, backend: str = "mjx"):
    """A single (unbatched) environment by name (a brax `Env`, or a `LocalEnv`); unknown names
    list the available ones."""
    if name in LOCAL_ENVS:
        return LOCAL_ENVS[name]()
    brax_envs = _brax_envs()
    if name not in brax_envs._envs:
        raise _unknown_env(name)
    with warnings.catch_warnings():  # brax's loader says brax itself is unmaintained; we use MJX
        warnings.filterwarnings("ignore", message="Brax System, piplines and environments are not")
        return brax_envs.get_environment(name, backend=backend)


def check_env_name(name: str) -> None:
    """Raises ConfigError for an env that cannot be made (a `gym:` one is built once to check)."""
    if is_host_env(name):
        make_gym_env(name, episode_length=1).close()
    elif name not in LOCAL_ENVS and name not in available_envs():
        raise _unknown_env(name)


def _unknown_env(name: str) -> ConfigError:
    close = closest_name(name, available_envs())
    return ConfigError(f"env={name!r} is unknown{f' (did you mean {close}?)' if close else ''}; "
                       f"available: {', '.join(available_envs())}, or gym:<id> for a gymnasium env "
                       "(e.g. gym:HalfCheetah-v5)")


def observation_size(env) -> int:
    """The env's observation size from the shapes of a traced reset.

    Brax's `env.observation_size` runs `reset` eagerly, op by op, which compiles about a thousand
    one-op programs for an MJX env (about 19 s on a 2-core CPU); tracing it compiles nothing.
    """
    return jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1]


def env_sizes(config) -> tuple[int, int]:
    """(observation size, action size) of the config's env, MJX or `gym:`."""
    if config.host_env:
        return host_env_sizes(config.env)
    env = make_env(config.env, config.backend)
    return observation_size(env), env.action_size


@struct.dataclass
class EnvState:
    """Batched environment carry: brax state (a local env's `State`), per-env episode counters,
    reset key."""

    brax_state: Any
    episode_step: jax.Array
    episode_return: jax.Array
    key: jax.Array


@struct.dataclass
class EpisodeStats:
    """Episodes that ended in one vectorised step: sum of their returns and how many."""

    return_sum: jax.Array
    count: jax.Array


@struct.dataclass
class VectorEnv:
    env: Any = struct.field(pytree_node=False)  # a brax Env or a LocalEnv
    num_envs: int = struct.field(pytree_node=False)
    episode_length: int = struct.field(pytree_node=False)

    @property
    def obs_size(self) -> int:
        return jax.eval_shape(self._reset_all, jax.random.PRNGKey(0)).obs.shape[-1]

    @property
    def action_size(self) -> int:
        return self.env.action_size

    # The env's reset and step as jitted functions of this VectorEnv, made once: the programs
    # that call them (init, warmup, chunk, evaluation; the reset also inside the step and in
    # `obs_size`) reuse one trace of each (an MJX env's step takes seconds to trace), and XLA
    # inlines them into each program as before.
    @functools.cached_property
    def _reset_all(self):
        return jax.jit(lambda key: jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs)))

    @functools.cached_property
    def _step_all(self):
        return jax.jit(jax.vmap(self.env.step))

    def reset(self, key) -> EnvState:
        key, reset_key = jax.random.split(key)
        zeros = jnp.zeros((self.num_envs,))
        return EnvState(brax_state=self._reset_all(reset_key),
                        episode_step=zeros.astype(jnp.int32), episode_return=zeros, key=key)

    def step(self, state: EnvState, action) -> tuple[EnvState, Transition, EpisodeStats]:
        """Steps every env; finished ones (terminated or at the time limit) are reset afresh.

        The returned transition holds the true next observation; `terminated` is set only by the
        environment's own termination, never by the time limit (truncation bootstraps).
        """
        current = state.brax_state
        nxt = self._step_all(current, action)
        # some envs compute fields from Python floats (walker2d's done): strong types, as reset
        # gives them, so that a carry keeps one type from its first step on (no second trace)
        nxt = jax.tree.map(lambda x: x.astype(x.dtype), nxt)
        episode_step = state.episode_step + 1
        terminated = nxt.done > 0.5
        done = terminated | (episode_step >= self.episode_length)
        episode_return = state.episode_return + nxt.reward
        transition = Transition(obs=current.obs, action=action, reward=nxt.reward,
                                next_obs=nxt.obs, terminated=terminated.astype(jnp.float32))
        stats = EpisodeStats(return_sum=jnp.sum(jnp.where(done, episode_return, 0.0)),
                             count=jnp.sum(done.astype(jnp.int32)))

        key, reset_key = jax.random.split(state.key)

        def reset_finished(_):
            fresh = self._reset_all(reset_key)
            pick = lambda f, n: jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), f, n)
            return jax.tree.map(pick, fresh, nxt)

        # A real branch (not vmapped): most steps end no episode and skip the reset entirely.
        brax_state = jax.lax.cond(jnp.any(done), reset_finished, lambda _: nxt, None)
        new_state = EnvState(brax_state=brax_state,
                             episode_step=jnp.where(done, 0, episode_step),
                             episode_return=jnp.where(done, 0.0, episode_return), key=key)
        return new_state, transition, stats


def make_vector_env(config) -> VectorEnv:
    return VectorEnv(env=make_env(config.env, config.backend), num_envs=config.num_envs,
                     episode_length=config.time_limit)
