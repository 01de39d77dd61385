"""Gymnasium environments stepped on the host: the paper's own tasks (Table IV), e.g. `gym:HalfCheetah-v5`.

Only the environment runs on the host; acting, replay and the KDAC update stay jitted
(`kdac_jax.host_trainer`). Like the MJX path, a transition keeps the true next observation (gymnasium's
same-step auto-reset hands it over in `info["final_obs"]`), and only the environment's own termination
sets `terminated`: reaching the time limit (`episode_length`) truncates and bootstraps.
"""

import numpy as np

from kdac_jax.config import HOST_ENV_PREFIX, ConfigError, closest_name
from kdac_jax.replay_buffer import Transition

PAPER_TASKS = ("Ant-v5", "HalfCheetah-v5", "Swimmer-v5", "Walker2d-v5", "BipedalWalker-v3")


def _gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise ConfigError("gym: environments need gymnasium; install it with "
                          "pip install -e '.[gym]'") from None
    return gymnasium


def make_gym_env(name: str, episode_length: int, **kwargs):
    """One gymnasium env by `gym:<id>` name, with `episode_length` as its time limit; `kwargs` go to
    `gymnasium.make` (e.g. render_mode="rgb_array")."""
    gym = _gymnasium()
    env_id = name[len(HOST_ENV_PREFIX):]
    if env_id not in gym.registry:
        close = closest_name(env_id, gym.registry)
        raise ConfigError(f"env={name!r} is not a registered gymnasium environment"
                          f"{f' (did you mean {HOST_ENV_PREFIX}{close}?)' if close else ''}; the paper's tasks: "
                          + ", ".join(HOST_ENV_PREFIX + t for t in PAPER_TASKS))
    try:
        env = gym.make(env_id, max_episode_steps=episode_length, **kwargs)
    except Exception as err:  # a registered id whose package is missing (e.g. box2d) lands here
        raise ConfigError(f"env={name!r} cannot be created: {err}") from None
    obs_space, action_space = env.observation_space, env.action_space
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
            and isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1
            and np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        env.close()
        raise ConfigError(f"env={name!r} is not usable: KDAC needs a flat Box observation and a bounded "
                          f"flat Box action space, it has {obs_space} and {action_space}")
    return env


def host_env_sizes(name: str) -> tuple[int, int]:
    """(observation size, action size) of a `gym:` environment."""
    env = make_gym_env(name, episode_length=1)
    sizes = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    return sizes


class HostVectorEnv:
    """`num_envs` copies of a gymnasium env stepped in lock-step on the host (SyncVectorEnv).

    Actions come in [-1, 1] (the actor's tanh range) and are rescaled to the env's bounds.
    """

    def __init__(self, name: str, num_envs: int, episode_length: int, seed: int):
        gym = _gymnasium()
        self.num_envs = num_envs
        self.envs = gym.vector.SyncVectorEnv(
            [lambda: make_gym_env(name, episode_length)] * num_envs,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        space = self.envs.single_action_space
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.obs_size = self.envs.single_observation_space.shape[0]
        self.action_size = space.shape[0]
        self.reset(seed)

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.envs.reset(seed=seed)
        self.obs = obs.astype(np.float32)
        self.episode_return = np.zeros(self.num_envs)
        return self.obs

    def step(self, action) -> tuple[Transition, np.ndarray, np.ndarray, np.ndarray]:
        """Steps every env with `action` in [-1, 1]; finished ones reset in the same step.

        Returns (transition with the true next obs, done [E] bool, terminated [E] bool, returns [E]
        of the episodes that just ended, 0 elsewhere).
        """
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        env_action = self._low + 0.5 * (action + 1.0) * (self._high - self._low)
        obs, reward, terminated, truncated, info = self.envs.step(env_action)
        done = terminated | truncated
        next_obs = obs.astype(np.float32)
        if np.any(done):
            next_obs[done] = np.stack([info["final_obs"][i] for i in np.flatnonzero(done)])
        transition = Transition(obs=self.obs, action=action.astype(np.float32),
                                reward=reward.astype(np.float32), next_obs=next_obs,
                                terminated=terminated.astype(np.float32))
        self.episode_return += reward
        ended = np.where(done, self.episode_return, 0.0)
        self.episode_return[done] = 0.0
        self.obs = obs.astype(np.float32)
        return transition, done, terminated, ended

    def close(self):
        self.envs.close()
