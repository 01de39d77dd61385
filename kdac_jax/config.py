"""One typed, frozen run configuration: loaded from `configs/*.yaml`, overridden from the command line,
validated once (before anything is compiled) with errors that name the field and the allowed range.

`RunConfig` is composed of the fields every algorithm reads (`SharedFields`, here) and each
algorithm's own, declared in its settings module and registered in `kdac_jax.algorithms`; this
module holds no algorithm's fields and names no algorithm."""

import dataclasses
import difflib
import fractions
import functools
import importlib.util
import math
import os
import pathlib
import re
import struct
import typing

import yaml

from kdac_jax import algorithms
from kdac_jax.settings import field_docs as declared_docs, is_positive, range_error, setting, spoken_list

CONFIG_DIR = pathlib.Path(__file__).resolve().parent / "configs"  # package data; configs/ links here
PRESET_ENVS = ("ant", "halfcheetah", "walker2d", "point_mass", "gym:Ant-v5", "gym:HalfCheetah-v5",
               "gym:Walker2d-v5", "gym:Swimmer-v5", "gym:BipedalWalker-v3")
"""Envs that ship a preset (the paper's Table III); a missing preset file for one is an error."""
INT32_MAX = 2**31 - 1
FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.1754943508222875e-38  # the smallest normal float32
HOST_ENV_PREFIX = "gym:"
"""Names gym:<id> are gymnasium envs stepped on the host; every other name is a JAX env."""
ALGORITHMS = algorithms.ALGORITHMS
"""The registry (`kdac_jax.algorithms.ALGORITHMS`), under the name the config's users know."""


def check_algorithm(name) -> None:
    """Raises ConfigError for a name that is not an algorithm's, naming the algorithms."""
    if name not in ALGORITHMS:
        lower = str(name).lower()
        hint = f" (names are lower case: {lower})" if lower != name and lower in ALGORITHMS else ""
        raise ConfigError(f"algorithm={name!r} is invalid: must be one of {', '.join(ALGORITHMS)}{hint}")


owners = algorithms.owners


def foreign_field_error(field: str, value, algorithm: str) -> "ConfigError":
    """The refusal of a value for a field that `algorithm` does not read."""
    default = RunConfig.__dataclass_fields__[field].default
    return ConfigError(f"{field}={value!r} is invalid: it belongs to {spoken_list(owners(field))}, "
                       f"and algorithm={algorithm!r} does not read it (leave it out: its default "
                       f"is {default!r})")


def refuse_given_foreign(given: dict, algorithm: str) -> None:
    """Refuses any field given for `algorithm` (flags, the API's fields, a resume's flags) that it
    does not read, also at its default value: a script looping over values must not train the
    first one silently. A config file is checked by value only: a run's config.yaml, which
    `--config` may load, lists every field."""
    if algorithm in ALGORITHMS:
        for field in foreign_fields(algorithm):
            if field in given:
                raise foreign_field_error(field, given[field], algorithm)


def foreign_fields(algorithm: str) -> list[str]:
    """Fields that other algorithms read and `algorithm` does not, in RunConfig's order."""
    own = set(ALGORITHMS[algorithm].owns)
    return [f for f in field_names() if owners(f) and f not in own]


class ConfigError(ValueError):
    """A configuration value is missing, mistyped or outside its allowed range."""


class _Loader(yaml.SafeLoader):
    """YAML 1.1 with YAML 1.2's floats: `3e-4` and `1e6` are numbers, not strings."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(r"""^[-+]?(?:
    [0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[0-9][0-9_]*[eE][-+]?[0-9]+
    |\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
    |\.(?:inf|Inf|INF))$|^\.(?:nan|NaN|NAN)$""", re.X), list("-+0123456789."))


def _yaml_load(text: str):
    return yaml.load(text, Loader=_Loader)




@dataclasses.dataclass(frozen=True)
class SharedFields:
    """The fields every algorithm reads: the environment, the networks, the replay and optimiser
    settings, acting, and the logging, checkpoints and output. Defaults are KDAC's paper's (Tables
    II and III, ant preset); the acting fields' auto defaults are each algorithm's own."""

    algorithm: str = setting(algorithms.DEFAULT_ALGORITHM, state=True)
    """The learner: kdac (the paper's), or a baseline of its Section IV (the registry,
    `kdac_jax.algorithms`); each reads the shared fields and its own, and a config that sets another
    algorithm's field is refused."""
    env: str = setting("ant", state=True)
    """Environment name: a brax environment (ant, halfcheetah, walker2d, ...), one of the two cheap
    local ones (`point_mass`, a 2-D reaching task; `cartpole`, balancing), or gym:<id> for a
    gymnasium env stepped on the host (gym:HalfCheetah-v5, gym:BipedalWalker-v3...)."""
    backend: str = setting("mjx", state=True, choices=("mjx", "generalized", "positional", "spring"))
    """Physics backend for brax environments (mjx, generalized, positional, spring)."""
    num_envs: int = setting(64, state=True, above=0)
    """Environments stepped in parallel."""
    total_steps: int = setting(1_000_000, above=0)
    """Environment steps (transitions) of the run, warmup included: T of eq. 23."""
    episode_length: int | None = setting(None, state=True, above=0, none_means="the env's own")
    """Time limit; reaching it truncates (bootstraps), it does not terminate. null (None, the
    default): the env's own, a gym: env's registered limit (gymnasium's max_episode_steps, 1000
    where it registers none) and 1000 for the others (`time_limit`); a preset or flag that sets it
    for a gym: env with another registered limit is announced at the start."""
    seed: int = setting(0, state=True)
    """Seed of every random draw of the run."""
    num_devices: int = setting(0, at_least=0)
    """Local devices to shard environments, replay and each batch across; 0 means all of them."""
    num_seeds: int = setting(1, state=True, above=0)
    """Independent agents trained side by side (vmapped) in one program; agent i uses seed + i."""
    sweep: str = setting("", state=True)
    """Settings that differ between the agents of one program, each crossed with num_seeds seeds:
    space-separated axes `name=v1,v2`, crossed with each other, or `name/name=v1/v1,v2/v2` for
    names that change together; names among the algorithm's traced fields (`--help --algorithm
    NAME` lists them). E.g. `k_start/k_end=0.1/0.01,0/0` trains KDAC and its no-clip ablation as
    one program; each setting logs to <run dir>/sweep/<setting>/ as a num_seeds run would."""

    actor_hidden: tuple[int, ...] = setting((256, 256), state=True)
    """Hidden layer widths of the actor MLP."""
    critic_hidden: tuple[int, ...] = setting((256, 256), state=True)
    """Hidden layer widths of the quantile critic MLP."""
    actor_layer_norm: bool = setting(False, state=True)
    """LayerNorm before each hidden ReLU of the actor (not in the paper)."""
    critic_layer_norm: bool = setting(False, state=True)
    """LayerNorm before each hidden ReLU of the critic (not in the paper)."""
    matmul_dtype: str = setting("float32", choices=("float32", "bfloat16"))
    """Dtype of every network's matrix products (actor, critic and their targets, any algorithm):
    float32, or bfloat16 with float32 accumulation and result (mixed precision, FastTD3's default;
    not in the paper, an option for speed on GPUs; on a CPU the rounded operands are widened to
    float32 for each product, so it gains nothing there). Parameters, activations and losses stay
    float32, so a resume may switch it."""

    flat_optimizer: bool = setting(False, state=True)
    """Adam's moments and the Polyak averages of each network over one flat buffer of all its
    parameters (`optax.flatten`), not one per parameter array: fewer, larger kernels on a GPU (an
    option for speed; not in the paper). The same elementwise steps, equal up to float32 rounding
    (XLA fuses them otherwise); the saved optimiser state is laid out otherwise, so a resume keeps it."""

    actor_lr: float = setting(3e-4, above=0)
    """Adam learning rate of the actor."""
    critic_lr: float = setting(3e-4, above=0)
    """Adam learning rate of the critic."""
    batch_size: int = setting(256, above=0)
    """M, transitions per gradient step."""
    discount: float = setting(0.99, at_least=0, at_most=1)
    """gamma."""
    target_smoothing: float = setting(0.005, above=0, at_most=1)
    """xi, Polyak rate of both target networks after every gradient step."""
    buffer_size: int = setting(1_000_000, state=True, above=0)
    """Replay capacity in transitions."""
    warmup_steps: int = setting(10_000, state=True, at_least=0)
    """Transitions collected with uniform random actions before the first gradient step."""
    update_ratio: float = setting(1.0, above=0)
    """Gradient steps per collected transition; update_ratio * num_envs must be a whole number
    (the gradient steps per vectorised env step)."""

    explore_noise: float | None = setting(None, at_least=0, auto=0.1, none_means="the algorithm's")
    """Std of Gaussian noise added to the acting actor's action; null (None, the default): the
    algorithm's own (`--help --algorithm NAME` shows it): none for KDAC (the paper adds none), 0.1
    for an algorithm that declares none (the paper's Table II); an algorithm that explores by
    sampling its policy takes none."""
    act_with: str = setting("auto", choices=("auto", "target", "online"), auto="online")
    """Actor that collects experience: target, pi(s; phi-) as in the paper's Algorithm 1, online,
    pi(s; phi) as in DDPG and TD3, or auto (the default): the algorithm's own, target for KDAC,
    online for an algorithm that declares none."""
    log_every: int = setting(10_000, above=0)
    """Environment steps per jitted training chunk; metrics are logged once per chunk."""
    eval_every: int = setting(50_000, above=0)
    """Environment steps between deterministic evaluations (rounded to whole chunks)."""
    eval_episodes: int = setting(10, above=0)
    """Episodes per evaluation, run in parallel."""
    checkpoint_every: int = setting(100_000, above=0)
    """Environment steps between checkpoints (rounded to whole chunks); one is also saved at the end."""
    keep_checkpoints: int = setting(3, above=0)
    """Newest checkpoints kept on disk."""
    checkpoint_buffer: bool = setting(True, state=True)
    """Include the replay buffer in checkpoints (needed for an exact resume)."""
    compilation_cache_dir: str = ""
    """Folder for JAX's persistent compilation cache: a later run of the same shapes and settings
    (another seed, a resume) loads its compiled programs instead of compiling again; empty: off."""
    output_dir: str = "runs"
    """Folder under which each run gets its own directory (a leading ~ is your home folder)."""
    run_name: str = ""
    """Name of this run's directory; empty means `<algorithm>-<env>-s<seed>-<timestamp>`."""
    wandb_project: str = ""
    """Weights & Biases project to log every record to as well (needs the `wandb` extra); a
    resumed run continues the same W&B run; empty: off."""


def algorithm_default(algorithm: str, field: str):
    """What an auto field (`act_with`, `explore_noise`) left at auto means for `algorithm`: its
    declared default, else the field's own (`setting(auto=...)`)."""
    return ALGORITHMS[algorithm].defaults.get(field, SharedFields.__dataclass_fields__[field].metadata["auto"])


class _RunConfigMethods:
    """What a run derives from its config (step counts, sweep settings, acting) and its validation."""

    @property
    def sweepable(self) -> tuple[str, ...]:
        """The fields this run's learner takes traced (`algorithms.traced_fields`), which a sweep
        may vary."""
        return algorithms.traced_fields(self.algorithm) if self.algorithm in ALGORITHMS else ()

    def traced_value(self, name: str) -> float:
        """The value of traced field `name` the learner computes with: the acting noise resolved
        for the algorithm where `explore_noise` is left at auto."""
        return self.acting_noise if name == algorithms.ACTING_NOISE else getattr(self, name)

    @property
    def host_env(self) -> bool:
        """Whether `env` is stepped on the host (gymnasium) rather than inside the jitted chunk."""
        return is_host_env(self.env)

    @property
    def updates_per_env_step(self) -> int:
        """Gradient steps per vectorised environment step."""
        return round(self.update_ratio * self.num_envs)

    @property
    def chunk_env_steps(self) -> int:
        """Vectorised environment steps advanced by one jitted training chunk."""
        return max(1, self.log_every // self.num_envs)

    @property
    def warmup_env_steps(self) -> int:
        """Vectorised environment steps of uniform random warmup."""
        return -(-self.warmup_steps // self.num_envs)

    @property
    def learning_env_steps(self) -> int:
        """Vectorised environment steps after the warmup: `total_steps` is rounded up to whole
        vectorised steps (of `num_envs` env steps each), never to whole chunks."""
        return -(-(self.total_steps - self.warmup_env_steps * self.num_envs) // self.num_envs)

    @property
    def end_env_steps(self) -> int:
        """Environment steps the run takes in all, warmup included."""
        return (self.warmup_env_steps + self.learning_env_steps) * self.num_envs

    def sweep_settings(self) -> list[dict[str, float]]:
        """The sweep's settings (field -> value), the axes crossed in order; [{}] without a sweep.
        Raises ConfigError for a malformed `sweep`."""
        settings = [{}]
        seen = set()
        for axis in self.sweep.split():
            names_text, sep, values_text = axis.partition("=")
            names = names_text.split("/")
            bad = [n for n in names if n not in self.sweepable]
            if not sep or not values_text or bad or not names_text:
                raise ConfigError(
                    f"sweep={self.sweep!r} is invalid: axis {axis!r} must look like name=v1,v2 or "
                    f"name/name=v1/v1,v2/v2 with names among {', '.join(self.sweepable)}"
                    + (f" ({self._untraced(bad[0])})" if bad and names_text else ""))
            repeated = sorted(seen.intersection(names)) or sorted(
                {n for n in names if names.count(n) > 1})
            if repeated:
                raise ConfigError(f"sweep={self.sweep!r} is invalid: {repeated[0]} is swept twice")
            seen.update(names)
            points = []
            for point in values_text.split(","):
                parts = point.split("/")
                if len(parts) != len(names):
                    raise ConfigError(f"sweep={self.sweep!r} is invalid: {point!r} must give "
                                      f"{len(names)} value(s), one for each of {names_text}")
                try:
                    points.append({n: float(v) for n, v in zip(names, parts)})
                except ValueError:
                    raise ConfigError(f"sweep={self.sweep!r} is invalid: {point!r} is not "
                                      "a number (or numbers separated by /)") from None
            # the agents compute in float32: two values equal there would be one setting twice
            if len({tuple(struct.unpack("f", struct.pack("f", v))[0] for v in p.values())
                    for p in points}) < len(points):
                raise ConfigError(f"sweep={self.sweep!r} is invalid: axis {names_text} repeats a value"
                                  " (values equal in float32, the dtype the agents compute in, count as one)")
            settings = [{**setting, **point} for setting in settings for point in points]
        return settings

    def _untraced(self, name: str) -> str:
        """Why a sweep cannot vary `name`: the agents of one program differ only in traced values."""
        if name not in self.__dataclass_fields__:
            return f"unknown {name!r}"
        settings = ALGORITHMS.get(self.algorithm)
        if name == algorithms.ACTING_NOISE and settings and settings.samples_actions:
            return f"{name}: {self.algorithm} explores by sampling its actor and takes no acting noise"
        if owners(name) and self.algorithm not in owners(name):
            return f"{name}: algorithm={self.algorithm} does not read it"
        sizes = algorithms.update_sizes(self.algorithm) if settings else algorithms.SHARED_SIZES
        what = "it sizes the update's arrays" if name in sizes else "it shapes the compiled program"
        return f"{name}: {what}, and a sweep's agents share one program; vary it across runs instead"

    @property
    def acting_actor(self) -> str:
        """The actor that collects experience: `act_with`, auto resolved for the algorithm."""
        return self.act_with if self.act_with != "auto" else algorithm_default(self.algorithm, "act_with")

    @property
    def acting_noise(self) -> float:
        """The acting noise std: `explore_noise`, None resolved for the algorithm."""
        return (self.explore_noise if self.explore_noise is not None
                else algorithm_default(self.algorithm, "explore_noise"))

    @property
    def is_sweep(self) -> bool:
        """Whether `sweep` names any axis (its settings then log to sweep/<setting>/)."""
        return bool(self.sweep.split())

    @property
    def num_members(self) -> int:
        """Agents of the program: one per sweep setting and seed (the leading axis of its carry)."""
        return len(self.sweep_settings()) * self.num_seeds

    def setting_config(self, setting: dict[str, float]) -> "RunConfig":
        """The config of one sweep setting alone: what its agents train (with num_seeds seeds)."""
        return dataclasses.replace(self, sweep="", **setting)

    def member_configs(self) -> list["RunConfig"]:
        """One config per agent of the program, setting-major: agent m is seed m % num_seeds of
        setting m // num_seeds, and trains as the single run of `member_configs()[m]` would."""
        return [dataclasses.replace(self.setting_config(setting), num_seeds=1, seed=self.seed + i)
                for setting in self.sweep_settings() for i in range(self.num_seeds)]

    def chunk_lengths(self, env_steps: int) -> list[int]:
        """Vectorised steps of each chunk still to run from `env_steps` on: first the rest of a
        chunk that a stop cut short (records stay at whole chunks past the warmup), then whole
        chunks, then one shorter chunk where the run's end is not a whole number of chunks."""
        left = max(0, (self.end_env_steps - env_steps) // self.num_envs)
        done = max(0, env_steps // self.num_envs - self.warmup_env_steps)
        rest = min(left, -done % self.chunk_env_steps)
        whole, tail = divmod(left - rest, self.chunk_env_steps)
        return [rest] * bool(rest) + [self.chunk_env_steps] * whole + [tail] * bool(tail)

    def steps_crossing(self, every: int, count: int) -> list[int]:
        """The env steps of the first `count` log records (of a run from the start) that reach a
        multiple of `every` they had not reached: where an evaluation or a checkpoint "every `every`
        env steps" happens (and at the end of the run, always). Records come after the warmup every
        chunk of `chunk_env_steps` vectorised steps, the last at the end."""
        start, chunk, at = self.warmup_env_steps * self.num_envs, self.chunk_env_steps * self.num_envs, []
        multiple = start // every + 1
        while len(at) < count and multiple * every <= self.end_env_steps:
            step = min(start + -(-(multiple * every - start) // chunk) * chunk, self.end_env_steps)
            at.append(step)
            multiple = step // every + 1
        return at

    def rounding_notes(self) -> list[str]:
        """What the run rounds of its step counts and intervals: total_steps (to whole vectorised
        steps of num_envs env steps) on a line of its own, then one line for the rest (warmup_steps
        and log_every to whole vectorised steps, eval_every and checkpoint_every to log records)."""
        whole = f"whole vectorised steps of num_envs={self.num_envs}"
        notes, rounded = [], []
        if self.end_env_steps != self.total_steps:
            notes.append(f"total_steps={self.total_steps:,} runs as {self.end_env_steps:,} env steps ({whole})")
        if self.warmup_env_steps * self.num_envs != self.warmup_steps:
            rounded.append(f"warmup_steps={self.warmup_steps:,} runs as {self.warmup_env_steps * self.num_envs:,}")
        if self.chunk_env_steps * self.num_envs != self.log_every:
            rounded.append(f"log_every={self.log_every:,} logs every {self.chunk_env_steps * self.num_envs:,}")
        for name in ("eval_every", "checkpoint_every"):
            every = getattr(self, name)
            at = self.steps_crossing(every, 3)
            if at != list(range(every, every * len(at) + 1, every)):
                more = ", ..." if len(at) == 3 else " and the end"
                rounded.append(f"{name}={every:,} acts at {', '.join(f'{step:,}' for step in at)}{more}")
        if rounded:
            notes.append(f"env steps rounded to {whole} and to log records (an evaluation or "
                         f"checkpoint comes at the first record past each multiple): {'; '.join(rounded)}")
        return notes

    @property
    def time_limit(self) -> int:
        """The episodes' time limit: episode_length, or where it is None the env's own
        (`registered_time_limit` for a gym: env, else DEFAULT_TIME_LIMIT)."""
        if self.episode_length is not None:
            return self.episode_length
        return (registered_time_limit(self.env) if self.host_env else None) or DEFAULT_TIME_LIMIT

    def validate(self) -> "RunConfig":
        """Raises ConfigError naming the first bad field and its allowed range; returns the config,
        with each value as its field's type where that conversion is exact, as `from_dict` (and so
        make_config, YAML and the CLI) converts it: a list for a tuple, a numpy scalar, 1e6 for an
        int, an int for a float. `RunConfig(actor_hidden=[64, 64])` is the config of (64, 64)."""
        converted = {f.name: _coerce(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)}
        changed = {name: value for name, value in converted.items() if value is not getattr(self, name)
                   and (type(value) is not type(getattr(self, name)) or value != getattr(self, name))}
        if changed:
            return dataclasses.replace(self, **changed).validate()
        _check_types(self)

        def need(ok, field, allowed):
            if not ok:
                raise ConfigError(f"{field}={getattr(self, field)!r} is invalid: {allowed}")

        check_algorithm(self.algorithm)
        for field in foreign_fields(self.algorithm):  # a setting that would do nothing is refused
            if getattr(self, field) != RunConfig.__dataclass_fields__[field].default:
                raise foreign_field_error(field, getattr(self, field), self.algorithm)

        # the step counters and buffer indices are int32 on the device: refuse what would wrap
        step_limit = INT32_MAX - self.log_every - self.num_envs
        need(self.total_steps <= step_limit, "total_steps",
             f"must be <= {step_limit:,} (the int32 step counter, less one chunk)")
        need(self.buffer_size <= INT32_MAX - self.num_envs, "buffer_size",
             f"must be <= {INT32_MAX - self.num_envs:,} (int32 buffer indices)")
        need(-INT32_MAX <= self.seed <= INT32_MAX - self.num_seeds, "seed",
             f"must be in [{-INT32_MAX:,}, {INT32_MAX - self.num_seeds:,}] (seed + num_seeds is an int32)")
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            need(not isinstance(value, float) or math.isfinite(value), field.name, "must be finite")
            need(not isinstance(value, float) or abs(value) <= FLOAT32_MAX, field.name,
                 "must be finite in float32 (|value| <= 3.4e38), the dtype it is computed in")
            # 1e-50 is 0 in float32: a "> 0" check made in float64 would pass it, then it is 0
            need(not isinstance(value, float) or value == 0 or abs(value) >= FLOAT32_TINY, field.name,
                 ("must be at least 1.2e-38" if is_positive(field) else
                  "must be 0 or at least 1.2e-38 in magnitude")
                 + " (smaller is 0 or subnormal in float32, the dtype it is computed in)")
            need(not isinstance(value, int) or isinstance(value, bool) or abs(value) <= INT32_MAX,
                 field.name, f"must be <= {INT32_MAX:,} in magnitude (it reaches the device as an int32)")
            allowed = range_error(field, value)
            need(allowed is None, field.name, allowed)
        need(all(w > 0 for w in self.actor_hidden) and self.actor_hidden, "actor_hidden",
             "must be a non-empty list of positive widths")
        need(all(w > 0 for w in self.critic_hidden) and self.critic_hidden, "critic_hidden",
             "must be a non-empty list of positive widths")
        declared = ALGORITHMS[self.algorithm]
        if declared.samples_actions:  # a stochastic actor explores by sampling
            need(self.acting_actor == "online", "act_with",
                 f"must be online or auto for algorithm={self.algorithm} (it has no target actor)")
            need(self.acting_noise == 0, "explore_noise",
                 f"must be 0 for algorithm={self.algorithm}, which explores by sampling its policy")
        need(abs(self.update_ratio * self.num_envs - self.updates_per_env_step) < 1e-9
             and self.updates_per_env_step >= 1, "update_ratio",
             f"update_ratio * num_envs (num_envs={self.num_envs}) must be a whole number >= 1"
             + _whole_updates_hint(self.update_ratio, self.num_envs))
        need(self.buffer_size >= self.batch_size, "buffer_size",
             f"must be >= batch_size={self.batch_size}")
        warm = self.warmup_env_steps * self.num_envs
        need(warm >= self.batch_size, "warmup_steps",
             f"must be >= batch_size={self.batch_size} so the first batch can be sampled: set "
             f"warmup_steps >= {self.batch_size}" + (f", or batch_size <= {warm}" if warm else ""))
        need(self.buffer_size >= self.num_envs, "buffer_size", f"must be >= num_envs={self.num_envs}")
        need(self.warmup_env_steps * self.num_envs < self.total_steps, "warmup_steps",
             f"must be < total_steps={self.total_steps} once rounded up to whole vectorised steps "
             f"({self.warmup_env_steps * self.num_envs} with num_envs={self.num_envs})")
        need(self.run_name in ("",) or (self.run_name not in (".", "..") and "/" not in self.run_name
                                        and "\\" not in self.run_name and "\0" not in self.run_name),
             "run_name", "must be one plain folder name (no '/', '\\', '.' or '..'; empty for "
             "<algorithm>-<env>-s<seed>-<time>)")
        if self.host_env:  # one agent on the default device
            need(self.num_seeds == 1, "num_seeds", "must be 1 for a gym: environment")
            need(self.num_devices in (0, 1), "num_devices", "must be 0 or 1 for a gym: environment")
        cache = pathlib.Path(self.compilation_cache_dir)
        need(not self.compilation_cache_dir or not cache.exists() or cache.is_dir(),
             "compilation_cache_dir", "must be a directory, or a path where one can be made")
        need(not self.wandb_project or importlib.util.find_spec("wandb") is not None,
             "wandb_project", "needs the wandb package: pip install -e '.[wandb]' (or leave it empty)")
        if self.is_sweep:
            self._validate_sweep()
        for check in declared.checks:  # the algorithm's own, after the shared fields are known good
            failed = check(self)
            if failed:
                need(False, *failed)
        return self

    def _validate_sweep(self) -> None:
        settings = self.sweep_settings()
        if self.host_env:
            raise ConfigError(f"sweep={self.sweep!r} is invalid: must be empty for a gym: environment")
        for values in settings:
            try:
                self.setting_config(values).validate()
            except ConfigError as err:
                raise ConfigError(f"sweep={self.sweep!r} is invalid: its setting "
                                  f"{setting_label(values)} gives {err}") from None


def _compose() -> type:
    """RunConfig: the shared fields, then each registered algorithm's in registry order (a field
    that several algorithms declare comes once, where its first owner puts it)."""
    classes = algorithms.declared_fields({f.name: f for f in dataclasses.fields(SharedFields)})
    leaves = [c for c in classes if not any(other is not c and issubclass(other, c) for other in classes)]
    composed = dataclasses.make_dataclass("RunConfig", [], bases=(_RunConfigMethods, *reversed(leaves), SharedFields),
                                          frozen=True)
    composed.__module__ = __name__
    fields_init = composed.__init__

    @functools.wraps(fields_init)
    def __init__(self, **values):
        """The fields given, then the algorithm's own defaults (`algorithms.own_defaults`), then
        the fields' defaults."""
        fields_init(self, **{**algorithms.own_defaults(values.get("algorithm", SharedFields.algorithm)),
                             **values})

    composed.__init__ = __init__
    composed.__doc__ = """Every knob of a run, whichever algorithm it trains (`algorithm`): the fields every
    algorithm reads (`SharedFields`) and each algorithm's own (declared in its settings module,
    `kdac_jax.algorithms`); a config that sets another algorithm's field is refused. Flat: `--eta`,
    `RunConfig(eta=2.0)`, `config.eta`."""
    return composed


RunConfig = _compose()



def _whole_updates_hint(update_ratio: float, num_envs: int) -> str:
    """Which num_envs would make update_ratio * num_envs whole (so at least its numerator, >= 1):
    the multiples of the ratio's denominator."""
    ratio = fractions.Fraction(update_ratio).limit_denominator(10_000)
    if ratio <= 0 or abs(float(ratio) - update_ratio) > 1e-12 * update_ratio:
        return ""
    step = ratio.denominator
    near = sorted({max(step, num_envs // step * step), (num_envs // step + 1) * step})
    return (f"; with update_ratio={update_ratio:g}, num_envs must be a multiple of {step} "
            f"(e.g. {' or '.join(map(str, near))}), or change update_ratio")


DEFAULT_TIME_LIMIT = 1000
"""Episode steps of an env that registers no time limit of its own (brax's default too)."""


@functools.lru_cache(maxsize=None)
def registered_time_limit(name: str) -> int | None:
    """A gym: env's registered max_episode_steps (None: it has none, it is not registered, or
    gymnasium is not installed, which making the env reports)."""
    try:
        import gymnasium
    except ImportError:
        return None
    spec = gymnasium.registry.get(name[len(HOST_ENV_PREFIX):])
    return None if spec is None else spec.max_episode_steps


def is_host_env(name: str) -> bool:
    """The env kind of a name, decided here and nowhere else (see HOST_ENV_PREFIX)."""
    return name.startswith(HOST_ENV_PREFIX)


def setting_label(setting: dict[str, float]) -> str:
    """A sweep setting's name, also its folder: `k_start=0.1_k_end=0.01` ('default' if empty). Each
    value as %g where that is exact, else its full repr, so that different settings never share a
    name (0.1234561 and 0.1234562 are `eta=0.1234561` and `eta=0.1234562`)."""
    shown = lambda v: f"{v:g}" if float(f"{v:g}") == v else repr(float(v))
    return "_".join(f"{name}={shown(value)}" for name, value in setting.items()) or "default"


def _check_types(config: RunConfig) -> None:
    hints = typing.get_type_hints(RunConfig)
    for field in dataclasses.fields(config):
        value, hint = getattr(config, field.name), hints[field.name]
        if hint in (float, float | None):
            ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
                  or value is None and hint != float)
        elif hint is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif hint == tuple[int, ...]:
            ok = isinstance(value, tuple) and all(
                isinstance(v, int) and not isinstance(v, bool) for v in value)
        else:
            ok = isinstance(value, hint)
        if not ok:
            raise ConfigError(f"{field.name}={value!r} has the wrong type: expected {_type_name(hint)}")


def _type_name(hint) -> str:
    return {tuple[int, ...]: "list of int", float | None: "float or null"}.get(hint) or hint.__name__


def state_fields() -> tuple[str, ...]:
    """The fields a resume must keep (declared with `setting(state=True)`): env, shapes, seeds, buffer..."""
    return tuple(f.name for f in dataclasses.fields(RunConfig) if f.metadata.get("state"))


def field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(RunConfig)]


def field_docs(algorithm: str | None = None) -> dict[str, str]:
    """Field name -> the docstring under its declaration (used for `--help`): `algorithm`'s own for
    its fields, else the first declaring algorithm's."""
    docs = declared_docs(SharedFields)
    for settings in ALGORITHMS.values():
        if settings.fields is not None:
            docs = {**declared_docs(settings.fields), **docs}
    if algorithm in ALGORITHMS and ALGORITHMS[algorithm].fields is not None:
        docs.update(declared_docs(ALGORITHMS[algorithm].fields))
    return docs


def closest_name(name: str, known) -> str | None:
    """The known name closest to `name` (case aside) where one is close: a typo's likely meaning."""
    by_lower = {k.lower(): k for k in known}
    match = difflib.get_close_matches(str(name).lower(), list(by_lower), n=1)
    return by_lower[match[0]] if match else None


def close_fields(unknown: list) -> str:
    """For unknown field names: the closest known field to each where one is close, as
    " ('num_env': did you mean num_envs?)", else ''."""
    hints = [f"{name!r}: did you mean {close}?" for name in unknown
             for close in [closest_name(name, field_names())] if close]
    return f" ({'; '.join(hints)})" if hints else ""


def parse_value(name: str, text: str):
    """Parses a command-line string for field `name` into its typed value: YAML syntax, except that
    a text field takes the text as given (`exp #3`, `null`, `2024` are names, not YAML)."""
    if name not in field_names():
        raise ConfigError(f"unknown config field {name!r}{close_fields([name])}; known fields: "
                          f"{', '.join(field_names())}")
    if typing.get_type_hints(RunConfig)[name] is str:
        return text
    try:
        value = _yaml_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{name}={text!r} is not a valid value: {err}") from None
    return _coerce(name, value)


def _plain(value):
    """A numpy scalar as its Python value (np.int64(4) -> 4); anything else as it is."""
    return value.item() if type(value).__module__ == "numpy" and getattr(value, "shape", None) == () else value


def int_argument(name: str, value, meaning: str, optional: bool = False) -> int | None:
    """An API function's integer argument, taken as a config field takes an int (a Python or numpy
    integer, or an integral float such as 1e3); ConfigError naming it and `meaning` otherwise."""
    value = _plain(value)
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if (value is None and optional) or (isinstance(value, int) and not isinstance(value, bool)):
        return value
    raise ConfigError(f"{name}={value!r} is invalid: must be {meaning}{' or None' if optional else ''}")


PATH_FIELDS = ("output_dir", "compilation_cache_dir")
"""Fields that name a folder: a leading `~` is the user's home, as a shell would expand it where
it does not (`--output_dir=~/runs`, a YAML file, the API), never a folder named `~`."""


def expand_home(path):
    """`path` with a leading `~` as the user's home folder (a str), else `path` unchanged (an empty
    one stays empty, never the working folder)."""
    return os.path.expanduser(path) if str(path).startswith("~") else path


def _coerce(name: str, value):
    """`value` as field `name`'s type where that is exact, as the CLI and YAML give it: a numpy
    scalar as its Python value, an integral float for an int (1e6), a list for a tuple of ints,
    `~` expanded in a folder (`PATH_FIELDS`)."""
    hint = typing.get_type_hints(RunConfig)[name]
    value = _plain(value)
    if name in PATH_FIELDS and isinstance(value, str):
        return expand_home(value)
    if isinstance(value, (list, tuple)):
        value = [_plain(v) for v in value]
        value = [int(v) if isinstance(v, float) and v.is_integer() else v for v in value]
    if hint in (float, float | None) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, float) and value.is_integer():  # 1e6
        return int(value)
    if hint is str and value is None:
        return ""
    if hint == tuple[int, ...] and isinstance(value, (list, tuple)):
        return tuple(value)
    if hint == tuple[int, ...] and isinstance(value, int) and not isinstance(value, bool):
        return (value,)
    return value


def preset_fields() -> set[str]:
    """The fields some shipped preset sets (they may differ from the defaults for some envs)."""
    return {key for path in CONFIG_DIR.glob("*.yaml") for key in load_yaml(path)} - {"env"}


RECIPE_DIR = CONFIG_DIR / "recipes"
"""Named config files shipped with the package (`--config NAME`): ant_cpu, MJX ant sized for a CPU."""


def recipes() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.yaml"))


def recipes_for(config) -> list[str]:
    """The shipped recipes that train the config's env with other settings than it has (a run of
    a recipe is not pointed to itself)."""
    named = {name: load_yaml(RECIPE_DIR / f"{name}.yaml") for name in recipes()}
    return [name for name, fields in named.items() if fields.get("env") == config.env
            and any(getattr(config, k) != v for k, v in fields.items())]


def config_file_path(config_file) -> pathlib.Path:
    """A --config value: a YAML file's path, or the name of a shipped recipe (`recipes()`) where no
    such file exists."""
    path = pathlib.Path(config_file)
    recipe = RECIPE_DIR / f"{config_file}.yaml"
    if not path.exists() and str(config_file) in recipes():
        return recipe
    return path


def preset_path(env: str) -> pathlib.Path:
    """configs/<env>.yaml; for gym:<Task>-v<k>, configs/gym_<task>.yaml (e.g. gym_halfcheetah)."""
    if is_host_env(env):
        return CONFIG_DIR / f"gym_{env[len(HOST_ENV_PREFIX):].split('-v')[0].lower()}.yaml"
    return CONFIG_DIR / f"{env}.yaml"


def load_yaml(path, allow_empty: bool = True) -> dict:
    """Reads a YAML mapping of config fields; unknown keys are errors, not ignored. An empty file
    is no fields (`allow_empty`) or an error (a run directory's config.yaml must say what ran)."""
    path = pathlib.Path(path)
    try:
        raw = _yaml_load(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist (the shipped recipes, given "
                          f"by name: {', '.join(recipes())})") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {str(path)!r} is a directory, not a YAML file") from None
    except OSError as err:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"config file {str(path)!r} is not UTF-8 text (byte {err.start})") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {err}") from None
    if raw is None and allow_empty:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping of field: value"
                          f"{' (it is empty)' if raw is None else ''}")
    unknown = sorted((k for k in raw if k not in field_names()), key=str)
    if unknown:
        raise ConfigError(f"config file {str(path)!r} has unknown keys {unknown}{close_fields(unknown)}; "
                          f"known fields: {', '.join(field_names())}")
    return {k: _coerce(k, v) for k, v in raw.items()}


def make_config(overrides: dict | None = None, config_file=None) -> RunConfig:
    """Builds and validates a config: defaults < env preset (configs/<env>.yaml) < the algorithm's
    own defaults (`AlgorithmSettings.defaults`) < file < overrides.

    The preset is chosen by the env named in the overrides (or in `config_file`); the envs of
    PRESET_ENVS must find theirs, any other env uses the defaults.
    """
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(field_names()))
    if unknown:
        raise ConfigError(f"unknown config fields {unknown}{close_fields(unknown)}; known fields: "
                          f"{', '.join(field_names())}")
    from_file = load_yaml(config_file_path(config_file)) if config_file else {}
    for name in ("env", "algorithm"):  # they pick the presets, so they are checked first
        given = {**from_file, **overrides}
        if name in given and not (isinstance(given[name], str) and given[name]):
            raise ConfigError(f"{name}={given[name]!r} is invalid: must be a name (a non-empty str)")
    overrides = {k: _coerce(k, v) for k, v in overrides.items()}
    from_file = {k: _coerce(k, v) for k, v in from_file.items()}
    env = overrides.get("env", from_file.get("env", RunConfig.env))
    if env in PRESET_ENVS and not preset_path(env).is_file():
        raise ConfigError(f"env={env!r}: its preset {str(preset_path(env))!r} is missing "
                          "(a broken install?); reinstall kdac-jax")
    from_preset = load_yaml(preset_path(env)) if preset_path(env).is_file() else {}
    algorithm = overrides.get("algorithm", from_file.get("algorithm", RunConfig.algorithm))
    if algorithm in ALGORITHMS:  # an env preset sets KDAC's fields: another algorithm drops them,
        # and those it gives its own default
        left_out = {*foreign_fields(algorithm), *algorithms.own_defaults(algorithm)}
        from_preset = {k: v for k, v in from_preset.items() if k not in left_out}
    refuse_given_foreign(overrides, algorithm)  # a file may list them at their defaults: config.yaml does
    values = {**from_preset, **from_file, **overrides}
    return RunConfig(**{k: _coerce(k, v) for k, v in values.items()}).validate()


def to_dict(config: RunConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def from_dict(values: dict) -> RunConfig:
    unknown = sorted(set(values) - set(field_names()))
    if unknown:
        raise ConfigError(f"unknown config fields {unknown}{close_fields(unknown)}")
    return RunConfig(**{k: _coerce(k, v) for k, v in values.items()}).validate()


def from_saved(values: dict) -> RunConfig:
    """A run directory's saved config: as `from_dict`, except that fields of other algorithms are
    taken at their defaults, since they did nothing (a run saved before algorithms owned their
    fields recorded the env preset's KDAC values with a baseline); a resume's flags go through
    `from_dict` and are refused there."""
    algorithm = values.get("algorithm", RunConfig.algorithm)
    foreign = foreign_fields(algorithm) if algorithm in ALGORITHMS else []
    return from_dict({k: v for k, v in values.items() if k not in foreign})
