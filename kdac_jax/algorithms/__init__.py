"""The one registry of the algorithms a run may train (`config.algorithm`): each algorithm's
declaration (`settings.AlgorithmSettings`, from its settings module), by name. The config builds
its fields, flags, defaults and checks from it; the trainers, checkpoints and start checks pick a
learner here. Learner modules are imported only when a learner or a hook is first asked for, so
that the config can read every declaration without importing jax."""

import dataclasses
import importlib

from kdac_jax.algorithms import kdac_settings, sac_settings, sdpg_settings, td3_settings, tqc_settings
from kdac_jax.settings import AlgorithmSettings, range_error

ALGORITHMS: dict[str, AlgorithmSettings] = {}
"""Name -> declaration, in registration order (the order of --help and of every table)."""
DEFAULT_ALGORITHM = kdac_settings.SETTINGS.name
"""The algorithm of a config that names none: the paper's."""
AUTO_FIELDS = ("act_with", "explore_noise")
"""The shared fields whose default is auto (None or "auto"), resolved for the config's algorithm
wherever the config is read (`defaults`); an algorithm's default for any other field is filled in
when a config is made (`own_defaults`)."""
UNDEFAULTABLE = ("algorithm", "env")
"""The fields an algorithm gives no default of its own: they choose the algorithm and the presets."""
SHARED_TRACED = ("actor_lr", "critic_lr", "discount", "target_smoothing")
"""The shared fields every learner takes traced (`traced_fields`)."""
SHARED_SIZES = ("batch_size", "actor_hidden", "critic_hidden")
"""The shared fields that size every learner's update arrays (`update_sizes`)."""
ACTING_NOISE = "explore_noise"
"""The shared field a learner with a deterministic actor takes traced: its acting noise."""
_composed: set[str] = set()
"""The fields the config's RunConfig was composed of, once it is (`declared_fields`)."""
_shared: dict = {}
"""The shared fields (name -> dataclasses.Field), once the config is composed (`declared_fields`)."""


def register(settings: AlgorithmSettings) -> AlgorithmSettings:
    """Adds an algorithm. Its own fields must be declared alike (type, default, checks) by every
    algorithm that declares them; once the config is built (importing `kdac_jax.config` builds it)
    an algorithm may only declare fields that some registered algorithm declared before: a new
    field is a new RunConfig field, so its algorithm is registered here, in this module."""
    name = settings.name
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
        raise ValueError(f"algorithm name {name!r} is invalid: must be a lower-case identifier")
    if name in ALGORITHMS:
        raise ValueError(f"algorithm {name!r} is registered already")
    if settings.fields is not None and not (dataclasses.is_dataclass(settings.fields)
                                            and settings.fields.__dataclass_params__.frozen):
        raise ValueError(f"algorithm {name!r}: its fields must be a frozen dataclass")
    known = {f.name: f for other in ALGORITHMS.values() if other.fields for f in dataclasses.fields(other.fields)}
    for field in dataclasses.fields(settings.fields) if settings.fields else ():
        if field.name in known and not _alike(field, known[field.name]):
            raise ValueError(f"algorithm {name!r} declares {field.name} otherwise than "
                             f"{owners(field.name)[0]} does (type, default and checks must agree)")
        if _composed and field.name not in _composed:
            raise ValueError(f"algorithm {name!r} declares {field.name}, which is not a RunConfig "
                             "field: an algorithm with new fields is registered in kdac_jax/algorithms/"
                             "__init__.py, before the config is built")
    unknown = [f for f in (*settings.traced, *settings.size_fields) if f not in settings.owns]
    if unknown:
        raise ValueError(f"algorithm {name!r}: traced and size fields {unknown} are not its own fields")
    if _composed:
        _check_defaults(settings)
    ALGORITHMS[name] = settings
    return settings


def unregister(name: str) -> None:
    """Removes an algorithm added at run time (a test's)."""
    del ALGORITHMS[name]


def _alike(a: dataclasses.Field, b: dataclasses.Field) -> bool:
    return a.type == b.type and a.default == b.default and dict(a.metadata) == dict(b.metadata)


def _check_defaults(settings: AlgorithmSettings) -> None:
    """An algorithm's `defaults` name fields it reads (its own or shared ones, not
    `UNDEFAULTABLE`) with values that pass their fields' checks."""
    own = {f.name: f for f in dataclasses.fields(settings.fields)} if settings.fields else {}
    readable = {**{k: v for k, v in _shared.items() if k not in UNDEFAULTABLE}, **own}
    wrong = sorted(set(settings.defaults) - set(readable))
    if wrong:
        raise ValueError(f"algorithm {settings.name!r} gives defaults for {wrong}: an algorithm's "
                         "defaults are for the fields it reads (its own and the shared ones, but "
                         f"{' and '.join(UNDEFAULTABLE)})")
    for field, value in settings.defaults.items():
        error = range_error(readable[field], value)
        if error:
            raise ValueError(f"algorithm {settings.name!r}: its default {field}={value!r} is invalid: {error}")


def declared_fields(shared: dict) -> list[type]:
    """The field classes of every registered algorithm, in order (each once), for the config to
    compose with its `shared` fields (name -> dataclasses.Field); from this call on, the fields are
    RunConfig's and an algorithm registered later may declare no new one."""
    classes = []
    for settings in ALGORITHMS.values():
        if settings.fields is not None and settings.fields not in classes:
            classes.append(settings.fields)
    _composed.update(f.name for cls in classes for f in dataclasses.fields(cls))
    _shared.update(shared)
    for settings in ALGORITHMS.values():
        _check_defaults(settings)
    return classes


def own_defaults(name) -> dict:
    """Algorithm `name`'s defaults that a config takes when it is made: those for fields other
    than the auto ones (which are resolved where they are read); {} for a name that is no
    algorithm's (the config refuses it)."""
    settings = ALGORITHMS.get(name)
    return {k: v for k, v in settings.defaults.items() if k not in AUTO_FIELDS} if settings else {}


def owners(field: str) -> list[str]:
    """The algorithms that read `field`, where only some do; [] for a field every algorithm reads."""
    return [name for name, settings in ALGORITHMS.items() if field in settings.owns]


def _resolved(hook):
    """A callable, or a "module:function" name imported now."""
    if not isinstance(hook, str):
        return hook
    module, _, name = hook.partition(":")
    return getattr(importlib.import_module(module), name)


def of(config) -> AlgorithmSettings:
    """The run's algorithm (`config.algorithm`, validated by the config)."""
    return ALGORITHMS[config.algorithm]


def traced_fields(name: str) -> tuple[str, ...]:
    """The fields algorithm `name`'s learner takes traced, which a sweep may vary: the shared
    learning rates, discount and target smoothing, the acting noise of a deterministic actor (one
    that `samples_actions` takes none), then its declaration's own `traced`."""
    settings = ALGORITHMS[name]
    return (*SHARED_TRACED, *(() if settings.samples_actions else (ACTING_NOISE,)), *settings.traced)


def update_sizes(name: str) -> tuple[str, ...]:
    """The fields that size algorithm `name`'s update arrays: the batch and the networks, then its
    declaration's own `size_fields` (what an out-of-memory message names; what a sweep cannot vary)."""
    return (*SHARED_SIZES, *ALGORITHMS[name].size_fields)


def make_learner(config, obs_size: int, action_size: int):
    return _resolved(of(config).learner)(config, obs_size, action_size)


def make_policy(config, action_size: int):
    return _resolved(of(config).policy)(config, action_size)


def start_warnings(config) -> list[str]:
    return list(_resolved(of(config).start_warnings)(config))


def start_notes(config) -> list[str]:
    return list(_resolved(of(config).start_notes)(config))


def cuda_kernels(config) -> dict:
    return dict(_resolved(of(config).cuda_kernels)(config))


for _settings in (kdac_settings.SETTINGS, td3_settings.DDPG, td3_settings.TD3, sac_settings.SETTINGS,
                  tqc_settings.SETTINGS, sdpg_settings.SETTINGS):
    register(_settings)
