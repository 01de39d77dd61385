"""How a setting is declared: as a field of a frozen dataclass, with its checks beside it
(`setting`), and how an algorithm declares itself (`AlgorithmSettings`). Every module that
declares fields uses this one vocabulary: the shared fields (`kdac_jax.config`) and each
algorithm's own (`kdac_jax.algorithms.<name>_settings`); `kdac_jax.config.RunConfig` is composed
of them all. Imports nothing of the package."""

import ast
import dataclasses
import inspect
from typing import Callable, Mapping

NOT_SET = object()
"""A check's bound that is not given."""


def setting(default, *, state: bool = False, choices: tuple = (), above=NOT_SET, at_least=NOT_SET,
            below=NOT_SET, at_most=NOT_SET, auto=NOT_SET, none_means: str = ""):
    """A config field with its checks: `choices` (the allowed values), a range (`above` / `at_least`
    and `below` / `at_most`); `state`: a field that defines what a run's saved state means, or that
    acted only at its start (the warmup, the initial temperature), which a resume must not change;
    `auto`: the value the field's auto default (None or "auto") takes for an algorithm that gives it
    none of its own (`AlgorithmSettings.defaults`); `none_means`: what a None value means, where
    the field allows it (for its range's message). Every float is checked finite in float32 and
    every int to fit an int32 wherever it is declared (`config.RunConfig.validate`)."""
    metadata = {"state": state, "choices": tuple(choices), "above": above, "at_least": at_least,
                "below": below, "at_most": at_most, "auto": auto, "none_means": none_means}
    return dataclasses.field(default=default, metadata=metadata)


def is_positive(field: dataclasses.Field) -> bool:
    """Whether a field's range excludes 0 and everything under it."""
    above, at_least = field.metadata.get("above", NOT_SET), field.metadata.get("at_least", NOT_SET)
    return (above is not NOT_SET and above >= 0) or (at_least is not NOT_SET and at_least > 0)


def range_error(field: dataclasses.Field, value) -> str | None:
    """What `value` breaks of `field`'s declared checks (the "allowed" part of an error), or None.
    None passes where the field declares what it means (`none_means`)."""
    meta = field.metadata
    if value is None and meta.get("none_means"):
        return None
    if meta.get("choices") and value not in meta["choices"]:
        return f"must be one of {', '.join(map(str, meta['choices']))}"
    low, low_open = ((meta["above"], True) if meta.get("above", NOT_SET) is not NOT_SET
                     else (meta.get("at_least", NOT_SET), False))
    high, high_open = ((meta["below"], True) if meta.get("below", NOT_SET) is not NOT_SET
                       else (meta.get("at_most", NOT_SET), False))
    if low is NOT_SET and high is NOT_SET:
        return None
    too_low = low is not NOT_SET and (value <= low if low_open else value < low)
    too_high = high is not NOT_SET and (value >= high if high_open else value > high)
    if not (too_low or too_high):
        return None
    none = f" (or null: {meta['none_means']})" if meta.get("none_means") else ""
    if isinstance(value, int) and not isinstance(value, bool) and high is NOT_SET and is_positive(field):
        return "must be a positive integer" + none
    if high is NOT_SET:
        return f"must be {'>' if low_open else '>='} {low:g}" + none
    if low is NOT_SET:
        return f"must be {'<' if high_open else '<='} {high:g}" + none
    return f"must be in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}" + none


def field_docs(cls) -> dict[str, str]:
    """Field name -> the docstring under it, for the fields declared in `cls` and its bases (a
    field declared again takes the nearer class's docstring)."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass.__module__ == "builtins":
            continue
        try:
            tree = ast.parse(inspect.getsource(klass))
        except (OSError, TypeError):  # a class made at run time has no source
            continue
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def spoken_list(names: list[str]) -> str:
    """Names as a sentence lists them: 'a', 'a and b', 'a, b and c'."""
    return " and ".join(filter(None, [", ".join(names[:-1]), names[-1]])) if names else ""


def _none(config) -> list:
    return []


@dataclasses.dataclass(frozen=True)
class AlgorithmSettings:
    """One algorithm, as its settings module declares it; the registry (`kdac_jax.algorithms`)
    holds one per name, and the config, the command line, validation, pacing and the tests read it.

    The learner and the hooks are callables or "module:function" names, imported when first used,
    so that the config can read every declaration without importing a learner:
    - `learner(config, obs_size, action_size) -> learner.Learner`;
    - `policy(config, action_size) -> learner.Policy`: its deterministic policy alone (what
      `checkpoint.load_policy` restores in a notebook);
    - `start_warnings(config)`, `start_notes(config)`: lines a run says before it starts;
    - `cuda_kernels(config) -> {field: kernel module}`: the CUDA kernels its settings ask for,
      checked (and built) before anything is compiled.
    """

    name: str
    """Its `--algorithm` name: lower case."""
    title: str
    """What it is, in one line (--help's heading of its own fields)."""
    learner: str | Callable
    policy: str | Callable
    fields: type | None = None
    """A frozen dataclass of the fields it reads beside those every algorithm reads, declared with
    `setting`; a field that several algorithms read is declared by each, alike but for its docstring."""
    traced: tuple[str, ...] = ()
    """Of its fields, the ones its learner takes traced: what a sweep may vary, since the agents of
    one compiled program can differ only in those."""
    size_fields: tuple[str, ...] = ()
    """Its fields that size the update's arrays beside the shared ones (batch, networks), which an
    out-of-memory message names."""
    defaults: Mapping[str, object] = dataclasses.field(default_factory=dict)
    """Its own defaults for fields it reads, shared ones or its own that another algorithm
    declares too (TQC's `num_critics`): what a config of this algorithm takes where nothing sets
    the field, and over an env preset's value (a preset holds KDAC's settings for its env); a
    `--config` file, a flag or a field given in Python sets it still. `act_with` (the actor that
    collects experience) and `explore_noise` (its acting noise std) are resolved where they are
    read, so they hold however the config is made; any other field's is filled in when the config
    is made (`RunConfig(algorithm=...)`, `make_config`, flags; `dataclasses.replace` keeps the
    fields it does not name)."""
    samples_actions: bool = False
    """Whether its actor is stochastic and explores by sampling its policy: it has no target actor
    to act with and takes no acting noise (both are refused)."""
    checks: tuple[Callable, ...] = ()
    """Its own checks of a config, beyond each field's declared range: functions of the config
    returning (field, what is allowed) where the config is invalid, else None."""
    start_warnings: str | Callable = _none
    start_notes: str | Callable = _none
    cuda_kernels: str | Callable = lambda config: {}

    @property
    def owns(self) -> tuple[str, ...]:
        """Its own fields, in their declared order."""
        return tuple(f.name for f in dataclasses.fields(self.fields)) if self.fields else ()
