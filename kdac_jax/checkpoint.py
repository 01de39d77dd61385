"""Orbax checkpoints of the whole training carry, plus the resolved config, and policy export.

Orbax writes each step into a temporary directory and renames it only once complete, so a run killed
mid-save leaves nothing that `latest_step` would pick up; the previous checkpoint stays valid.
"""

import contextlib
import errno
import importlib.metadata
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
STATE_FORMAT = 2
"""The layout of the saved training carry, written beside each checkpoint (its `format` item) with
the package's version. Raise it with any change to what the carry holds, and remake the test
fixture of a current run (tests/test_saved_format.py says how): a run of another layout is refused
on resume by name, unless `RETIRED_LEAVES` says how to read it. Checkpoints without the item were
written by kdac-jax 0.1.0 before it recorded one, in format 1."""
RETIRED_LEAVES = {1: ("train_state.grad_steps",), None: ("train_state.grad_steps",)}
"""Older formats that still resume: format -> the leaves its carry held that this one does not
(format 1 counted gradient steps in every learner's state, which the shared `learner.Step` made
redundant in format 2). Their checkpoints are read without those leaves; any other difference is
refused by name."""
ORBAX_MARKERS = ("_CHECKPOINT_METADATA", "commit_success.txt", "state")
"""What marks a folder in checkpoints/ as a checkpoint this package saved (Orbax's step metadata and
commit marker, the saved state's item), whichever Orbax version wrote it, damaged or not."""


def package_version() -> str:
    try:
        return importlib.metadata.version("kdac-jax")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not fit the requested config."""


class OtherFormatError(CheckpointError):
    """The checkpoint is intact but holds the carry of another kdac-jax version (`STATE_FORMAT`)."""


def checkpoint_dir(run_dir) -> pathlib.Path:
    return pathlib.Path(run_dir).resolve() / "checkpoints"


@contextlib.contextmanager
def _quiet():
    """Orbax without its log lines and its UserWarning that it reads each array's sharding from the
    file: its chatter ("Given directory is read only" for a reader), and its ERROR lines, which
    either repeat what it raises (this module raises it again as one line with the step) or report
    what it works around (an unreadable _CHECKPOINT_METADATA, which a restore does not need)."""
    before = absl_logging.get_verbosity()
    absl_logging.set_verbosity(min(before, absl_logging.FATAL))  # absl's verbosity: lower is quieter
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sharding info not provided when restoring")
            yield
    finally:
        absl_logging.set_verbosity(before)


WRITE_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
"""A full disk, a file-size limit, a disk quota: the failed writes that a save raises to its caller."""


def _drop_closed_loop_reports() -> None:
    """Once per process that saves: after a failed write (a full disk, a file-size limit) Orbax's
    other write tasks report the same failure again, as tracebacks from threads and at garbage
    collection, after the failure itself has been raised to the caller: asyncio's "Task (or
    _GatheringFuture) exception was never retrieved" for Orbax's serialisation tasks, and TensorStore's callbacks into the
    closed event loop ("Event loop is closed", through sys.unraisablehook), and the log line with
    traceback of the write thread whose write failed (absl's, which can come after the save's
    quiet spell has ended). Those are dropped; every other report is kept."""
    hook = sys.unraisablehook
    if getattr(hook, "drops_closed_loop_reports", False):
        return

    def unraisable(info):
        if not (isinstance(info.exc_value, RuntimeError) and str(info.exc_value) == "Event loop is closed"):
            hook(info)

    def orbax_task(record) -> bool:  # asyncio's message names the task's coroutine and its file
        message = record.getMessage()
        return not ("exception was never retrieved" in message.splitlines()[0] and "orbax" in message)

    def orbax_thread(record) -> bool:  # Orbax's write threads log a failed write (absl, ERROR)
        failed = record.exc_info[1] if record.exc_info else None
        return not (isinstance(failed, OSError) and failed.errno in WRITE_ERRNOS
                    and "raised an exception" in record.getMessage())

    unraisable.drops_closed_loop_reports = True
    sys.unraisablehook = unraisable
    logging.getLogger("asyncio").addFilter(orbax_task)
    logging.getLogger("absl").addFilter(orbax_thread)


def _manager(run_dir, read_only: bool = True) -> ocp.CheckpointManager:
    with _quiet():
        options = ocp.CheckpointManagerOptions(max_to_keep=None, create=not read_only,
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
        self.config, self._run_dir = config, run_dir
        _drop_closed_loop_reports()
        self._manager = _manager(run_dir, read_only=False)

    def save(self, carry) -> int:
        step = int(np.max(carry.env_steps))  # the same for every seed
        tree = _saved_tree(carry, self.config.checkpoint_buffer)
        with _quiet():  # a failed save raises; Orbax's own error lines would repeat it
            self._manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree),
                config=ocp.args.JsonSave(config_lib.to_dict(self.config)),
                format=ocp.args.JsonSave({"state_format": STATE_FORMAT,
                                          "kdac_jax": package_version()})), force=True)
            self._manager.wait_until_finished()
        self._remove_oldest()
        return step

    def _remove_oldest(self) -> None:
        """Keeps the newest `keep_checkpoints` of this package's checkpoints; removes only the older
        ones of those, never a folder in checkpoints/ that it did not write (Orbax's own clean-up
        would take any folder named by a number for a step of its own)."""
        for step in own_steps(self._run_dir)[:-self.config.keep_checkpoints]:
            with _quiet():
                self._manager.delete(step)

    def close(self):
        with _quiet():  # after a failed save, Orbax's error lines would repeat it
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


def _written_here(folder: pathlib.Path) -> bool:
    """True for a checkpoint folder of this package (damaged or not): it holds one of Orbax's
    markers and not a run's own files (a run made inside checkpoints/ by an older version)."""
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    return bool(names & set(ORBAX_MARKERS)) and not names & {"config.yaml", "metrics.jsonl"}


def own_steps(run_dir) -> list[int]:
    """The steps of the checkpoints in checkpoints/ that this package wrote, oldest first."""
    where = checkpoint_dir(run_dir)
    if not where.is_dir():
        return []
    return sorted(int(p.name) for p in where.iterdir()
                  if p.name.isdigit() and p.is_dir() and _written_here(p))


def foreign_steps(run_dir) -> list[str]:
    """Folders in checkpoints/ that Orbax would take for checkpoints (their names are numbers) but
    that hold something else (a user's files, another run): a run refuses to train beside them."""
    where = checkpoint_dir(run_dir)
    if not where.is_dir():
        return []
    return sorted((p.name for p in where.iterdir()
                   if p.name.isdigit() and p.is_dir() and not _written_here(p)), key=int)


def latest_step(run_dir) -> int | None:
    """The newest checkpoint's step (None where there is none)."""
    steps = own_steps(run_dir)
    return steps[-1] if steps else None


def load_config(run_dir, step: int | None = None) -> config_lib.RunConfig:
    """The config saved with a checkpoint (the latest unless `step` is given)."""
    step = require_step(run_dir, step)
    try:
        with _opened(run_dir) as manager:
            saved = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return config_lib.from_saved(saved["config"])
    except Exception as err:  # orbax raises many types for unreadable files
        raise CheckpointError(f"checkpoint {step} in {run_dir} is unreadable: {_reason(err)}") from None


def newest_config(run_dir) -> tuple[config_lib.RunConfig, int]:
    """The config saved with the newest checkpoint whose config reads, and its step: a damaged
    newest checkpoint leaves the run to the one before it (as `restore_newest` does)."""
    reasons = []
    for step in reversed(own_steps(run_dir)):
        try:
            return load_config(run_dir, step), step
        except CheckpointError as err:
            reasons.append(str(err))
    raise CheckpointError("no checkpoint's config can be read: " + "; ".join(reasons))


def saved_format(run_dir, step: int) -> dict:
    """The `format` item of a checkpoint: {"state_format": n, "kdac_jax": version}, with format
    None for a checkpoint of kdac-jax 0.1.0 from before it recorded one."""
    if not (checkpoint_dir(run_dir) / str(step) / "format").exists():
        return {"state_format": None, "kdac_jax": "0.1.0 or earlier"}
    with _opened(run_dir) as manager:
        return manager.restore(step, args=ocp.args.Composite(format=ocp.args.JsonRestore()))["format"]


def _names(path) -> tuple:
    """A pytree key path as plain names: a dataclass field and a dict key of that name agree."""
    return tuple(str(getattr(key, "name", getattr(key, "key", getattr(key, "idx", key)))) for key in path)


def _saved_leaves(run_dir, step: int) -> set[str]:
    """The dotted names of the leaves a checkpoint's state holds (from its metadata)."""
    with ocp.StandardCheckpointer() as reader, _quiet():
        saved = reader.metadata(checkpoint_dir(run_dir) / str(step) / "state").item_metadata.tree
    return _leaf_names(saved)


def _leaf_names(tree) -> set[str]:
    return {".".join(_names(path)) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _raise_if_other_format(run_dir, step: int, tree) -> None:
    """OtherFormatError where the checkpoint's saved tree has other fields than `tree` (the carry
    this version saves), beyond those its format retired (`RETIRED_LEAVES`): a run of another
    version, which a resume cannot continue."""
    try:
        have = _saved_leaves(run_dir, step)
        written = saved_format(run_dir, step)
    except Exception:  # unreadable metadata: damage, which the caller reports
        return
    want = _leaf_names(tree)
    differ = sorted(have ^ want)
    if not differ or (not want - have and set(differ) <= set(RETIRED_LEAVES.get(written["state_format"], ()))):
        return
    layout = "unrecorded" if written["state_format"] is None else written["state_format"]
    raise OtherFormatError(
        f"checkpoint {step} in {run_dir} holds the training state of kdac-jax {written['kdac_jax']} "
        f"(saved-state format {layout}), which this kdac-jax {package_version()} (format "
        f"{STATE_FORMAT}) cannot continue: the saved fields differ "
        f"({', '.join(differ[:3])}{', ...' if len(differ) > 3 else ''}). The run is intact: "
        "evaluate it (python -m kdac_jax.evaluate RUN_DIR), load its policy "
        "(kdac_jax.load_policy(RUN_DIR)) and plot it (python -m kdac_jax.plots --group "
        "NAME=RUN_DIR) as before; to train further, start a new run")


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
    older = _retired_leaves(run_dir, step, tree)
    try:
        with _opened(run_dir) as manager:
            if older:  # an older format's: read what this carry holds, leave its retired leaves
                restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
                    item=abstract, partial_restore=True)))["state"]
            else:
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as err:
        _raise_if_other_format(run_dir, step, tree)
        raise CheckpointError(f"checkpoint {step} in {run_dir} cannot be restored: {_reason(err)}") from None
    return _fill_from_template(restored, template_carry)


def _retired_leaves(run_dir, step: int, tree) -> tuple[str, ...]:
    """For a checkpoint of an older format that still resumes (`RETIRED_LEAVES`), the leaves it
    holds beyond `tree`; () for one of this format, of another, or whose metadata cannot be read
    (the restore then says what is wrong)."""
    try:
        written = saved_format(run_dir, step)["state_format"]
        have = _saved_leaves(run_dir, step)
    except Exception:
        return ()
    want = _leaf_names(tree)
    if written == STATE_FORMAT or written not in RETIRED_LEAVES or want - have:
        return ()
    return tuple(sorted(have - want)) if have - want <= set(RETIRED_LEAVES[written]) else ()


def restore_newest(run_dir, template_carry, config):
    """Restores the newest checkpoint whose state and config both read; returns (carry, step,
    skipped), where `skipped` lists (step, reason) of the newer ones that could not be restored.
    CheckpointError when none can; OtherFormatError at once for a run of another version."""
    require_step(run_dir, None)
    skipped = []
    for step in reversed(own_steps(run_dir)):
        try:
            load_config(run_dir, step)
            return restore(run_dir, template_carry, config, step), step, skipped
        except OtherFormatError:
            raise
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
    act = jax.jit(lambda obs: policy.apply(params, obs))

    def checked_policy(obs):
        """Actions [..., action_size] for observations [..., obs_size] of the run's env."""
        shape = np.shape(obs)
        if not shape or shape[-1] != obs_size:
            raise ValueError(f"observations of shape {shape} are invalid for this policy: {config.env}'s "
                             f"observations have {obs_size} values (shape [..., {obs_size}], e.g. "
                             f"[{obs_size}] for one, [batch, {obs_size}] for several)")
        return act(obs)

    return checked_policy, config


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

