"""Orbax checkpoints of the whole training carry, plus the resolved config, and policy export.

Orbax writes each step into a temporary directory and renames it only once complete, so a run killed
mid-save leaves nothing that `latest_step` would pick up; the previous checkpoint stays valid.
"""

import contextlib
import logging
import pathlib
import re
import shutil
import sys
import time
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp
from absl import logging as absl_logging

from kdac_jax import config as config_lib

STATE_FIELDS = config_lib.state_fields()  # what the saved state means: a resume keeps them


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not fit the requested config."""


def checkpoint_dir(run_dir) -> pathlib.Path:
    return pathlib.Path(run_dir).resolve() / "checkpoints"


@contextlib.contextmanager
def _quiet(level=absl_logging.ERROR):
    """Orbax without its chatter: absl lines under `level` ("Given directory is read only" for a
    reader, "read_only=True, setting save_interval_steps=0") and its UserWarning that it reads
    each array's sharding from the file. What goes wrong still raises."""
    before = absl_logging.get_verbosity()
    absl_logging.set_verbosity(min(before, level))  # absl's verbosity: lower is quieter
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sharding info not provided when restoring")
            yield
    finally:
        absl_logging.set_verbosity(before)


def _drop_closed_loop_reports() -> None:
    """Once per process that saves: after a failed write (a full disk, a file-size limit) Orbax's
    other write tasks report the same failure again, as tracebacks from threads and at garbage
    collection, after the failure itself has been raised to the caller: asyncio's "Task (or
    _GatheringFuture) exception was never retrieved" for Orbax's serialisation tasks, and TensorStore's callbacks into the
    closed event loop ("Event loop is closed", through sys.unraisablehook). Those two are dropped;
    every other report is kept."""
    hook = sys.unraisablehook
    if getattr(hook, "drops_closed_loop_reports", False):
        return

    def unraisable(info):
        if not (isinstance(info.exc_value, RuntimeError) and str(info.exc_value) == "Event loop is closed"):
            hook(info)

    def orbax_task(record) -> bool:  # asyncio's message names the task's coroutine and its file
        message = record.getMessage()
        return not ("exception was never retrieved" in message.splitlines()[0] and "orbax" in message)

    unraisable.drops_closed_loop_reports = True
    sys.unraisablehook = unraisable
    logging.getLogger("asyncio").addFilter(orbax_task)


def _manager(run_dir, keep: int | None = None, read_only: bool = True) -> ocp.CheckpointManager:
    with _quiet():
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=not read_only,
                                               enable_async_checkpointing=False, read_only=read_only,
                                               cleanup_tmp_directories=not read_only)
        return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options)


@contextlib.contextmanager
def _opened(run_dir):
    """A read-only Orbax CheckpointManager of the run's checkpoints, quiet, closed after."""
    manager = _manager(run_dir)
    try:
        with _quiet():
            yield manager
    finally:
        manager.close()


def _reason(err: BaseException) -> str:
    """One line of an Orbax / TensorStore error: its first line without the spec dump."""
    text = next((line for line in str(err).splitlines() if line.strip()), type(err).__name__)
    text = re.sub(r"\s*\[(source locations|tensorstore_spec)=.*$", "", text)
    return text if len(text) <= 300 else text[:300] + " ..."


def _saved_tree(carry, with_buffer: bool):
    """What goes on disk: the carry, without the buffer if asked and without its hyperparameters
    (the run's config gives them), and with zero-size arrays (MJX keeps some, which Orbax cannot
    write) left out as empty nodes."""
    tree = (carry if with_buffer else carry.replace(buffer=None)).replace(hparams=None)
    return jax.tree.map(lambda x: None if x.size == 0 else x, tree)


def _fill_from_template(restored, template):
    """Puts the template's values where the checkpoint holds an empty node."""
    return jax.tree.map(lambda r, t: t if r is None else r, restored, template,
                        is_leaf=lambda x: x is None)


class Checkpointer:
    """Saves the training carry (and config) every time `save` is called; keeps the newest few."""

    def __init__(self, run_dir, config):
        self.config = config
        _drop_closed_loop_reports()
        self._manager = _manager(run_dir, keep=config.keep_checkpoints, read_only=False)

    def save(self, carry) -> int:
        step = int(np.max(carry.env_steps))  # the same for every seed
        tree = _saved_tree(carry, self.config.checkpoint_buffer)
        with _quiet(absl_logging.FATAL):  # a failed save raises; Orbax's own error lines would repeat it
            self._manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree),
                config=ocp.args.JsonSave(config_lib.to_dict(self.config))), force=True)
            self._manager.wait_until_finished()
        return step

    def close(self):
        with _quiet(absl_logging.FATAL):  # after a failed save, Orbax's error lines would repeat it
            self._manager.close()


def remove_incomplete(run_dir, patience_s: float = 5.0) -> None:
    """Removes the temporary folders of checkpoints whose save failed (Orbax names them
    `<step>.orbax-checkpoint-tmp-*` and renames one only once it is complete), so a full disk
    gets their space back; complete checkpoints are never touched. A failed save's file writes
    (TensorStore's own threads) can still land in such a folder while it is removed: it is
    removed again until it stays gone, for at most `patience_s` seconds."""
    deadline = time.monotonic() + patience_s
    while True:
        left = list(checkpoint_dir(run_dir).glob("*.orbax-checkpoint-tmp*"))
        for tmp in left:
            shutil.rmtree(tmp, ignore_errors=True)
        if not left or time.monotonic() > deadline:
            return
        time.sleep(0.05)


def latest_step(run_dir) -> int | None:
    if not checkpoint_dir(run_dir).is_dir():
        return None
    with _opened(run_dir) as manager:
        return manager.latest_step()


def load_config(run_dir, step: int | None = None) -> config_lib.RunConfig:
    """The config saved with a checkpoint (the latest unless `step` is given)."""
    step = require_step(run_dir, step)
    try:
        with _opened(run_dir) as manager:
            saved = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
    except Exception as err:  # orbax raises many types for unreadable files
        raise CheckpointError(f"checkpoint {step} in {run_dir} is unreadable: {_reason(err)}") from None
    return config_lib.from_saved(saved["config"])


def check_compatible(saved: config_lib.RunConfig, requested: config_lib.RunConfig) -> None:
    changed = [f"{f} ({getattr(saved, f)!r} -> {getattr(requested, f)!r})" for f in STATE_FIELDS
               if getattr(saved, f) != getattr(requested, f)]
    if changed:
        raise CheckpointError("cannot resume: the checkpoint was made with a different "
                              + ", ".join(changed) + "; these fields define the saved state")


def restore(run_dir, template_carry, config, step: int | None = None):
    """Restores the carry saved at `step` (latest by default) into the structure of `template_carry`.

    Parts the checkpoint does not hold (the buffer, if not saved; zero-size arrays) come from the
    template.
    """
    step = require_step(run_dir, step)
    tree = _saved_tree(template_carry, config.checkpoint_buffer)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)
    try:
        with _opened(run_dir) as manager:
            restored = manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as err:
        raise CheckpointError(f"checkpoint {step} in {run_dir} cannot be restored: {_reason(err)}") from None
    return _fill_from_template(restored, template_carry)


def restore_newest(run_dir, template_carry, config):
    """Restores the newest checkpoint that restores; returns (carry, step, skipped), where
    `skipped` lists (step, reason) of the newer ones that could not be restored. CheckpointError
    when none can."""
    require_step(run_dir, None)
    with _opened(run_dir) as manager:
        steps = sorted(manager.all_steps(), reverse=True)
    skipped = []
    for step in steps:
        try:
            with _quiet(absl_logging.FATAL):  # Orbax logs each failure as ERROR lines; the reason is kept here
                return restore(run_dir, template_carry, config, step), step, skipped
        except CheckpointError as err:
            skipped.append((step, str(err)))
    raise CheckpointError("no checkpoint can be restored: " + "; ".join(reason for _, reason in skipped))


def require_step(run_dir, step: int | None) -> int:
    """`step`, or the newest complete checkpoint's; CheckpointError where there is none."""
    if not pathlib.Path(run_dir).is_dir():
        raise CheckpointError(f"run directory {str(run_dir)!r} does not exist")
    available = latest_step(run_dir)
    if available is None:
        raise CheckpointError(f"run directory {str(run_dir)!r} holds no complete checkpoint")
    return available if step is None else step


def restore_part(run_dir, step: int, template: dict) -> dict:
    """The parts of the carry saved at `step` that `template` names (nested dicts of arrays or
    shapes, e.g. {"train_state": {"actor_params": ...}}): nothing else is read."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    try:
        with _opened(run_dir) as manager:
            return manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
                item=abstract, partial_restore=True)))["state"]
    except Exception as err:
        raise CheckpointError(f"checkpoint {step} in {run_dir} cannot be restored: {_reason(err)}") from None


def load_policy(run_dir, step: int | None = None, seed_index: int = 0, setting: str | None = None):
    """A jitted deterministic policy `obs -> action` from a run's checkpoint (latest by default);
    for a multi-seed run, the agent `seed_index`; for a sweep, seed `seed_index` of the setting
    labelled `setting` (its folder name under sweep/).

    Restores only the policy's parameters (the learner state's `actor_params`): no optimiser,
    replay buffer or environment is built.
    Returns (policy, config).
    """
    from kdac_jax.algorithms import make_policy
    from kdac_jax.envs import env_sizes

    config = load_config(run_dir, step)
    step = require_step(run_dir, step)
    obs_size, action_size = env_sizes(config)
    policy = make_policy(config, action_size)
    template = jax.eval_shape(lambda key: policy.init(key, obs_size), jax.random.PRNGKey(0))
    if not 0 <= seed_index < config.num_seeds:
        raise CheckpointError(f"seed_index={seed_index} is invalid: the run has "
                              f"{config.num_seeds} seed(s) (0 to {config.num_seeds - 1})")
    agent = _agent_index(config, seed_index, setting)
    if config.num_members > 1:
        template = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((config.num_members, *x.shape), x.dtype), template)
    params = restore_part(run_dir, step, {"train_state": {"actor_params": template}})[
        "train_state"]["actor_params"]
    if config.num_members > 1:
        params = jax.tree.map(lambda x: x[agent], params)
    return jax.jit(lambda obs: policy.apply(params, obs)), config


def _agent_index(config, seed_index: int, setting: str | None) -> int:
    labels = [config_lib.setting_label(s) for s in config.sweep_settings()]
    if not config.is_sweep:
        if setting is not None:
            raise CheckpointError(f"setting={setting!r} is invalid: the run is not a sweep")
        return seed_index
    if setting not in labels:
        raise CheckpointError(f"setting={setting!r} is invalid: the sweep's settings are "
                              f"{', '.join(labels)} (or load from its folder sweep/<setting>)")
    return labels.index(setting) * config.num_seeds + seed_index

