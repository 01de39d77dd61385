"""A run directory: making one, who owns it, what it holds, and its summary.

A run dir holds config.yaml (the resolved config), metrics.jsonl, tb/, checkpoints/ and, once the
run has finished, summary.json. A sweep's run dir also holds sweep/<setting>/ for each of its
settings: that setting's config.yaml, metrics.jsonl, tb/ and summary.json as a num_seeds run of it
would write them (its checkpoints are the sweep's), and `setting.json` naming the sweep it is part of. One process at a time owns it, through an OS lock on its `.lock`
file: the OS releases the lock when the owner ends, however it ends (SIGKILL included), so a lock
is never stale.
"""

import dataclasses
import fcntl
import json
import os
import pathlib
import shlex
import shutil
import struct
import sys
import time

import yaml

from kdac_jax import checkpoint
from kdac_jax import config as config_lib
from kdac_jax.files import is_partial, write_atomic
from kdac_jax.metrics_log import read_metrics

LOCK_FILE = ".lock"
SETTING_FILE = "setting.json"  # marks sweep/<setting>/ as part of a sweep's run dir
_held: dict[str, object] = {}  # run dirs this process owns -> their open lock files
_created: set[str] = set()  # run dirs this process made (the only ones its clean-up may remove)
RUN_FILES = {"config.yaml", "metrics.jsonl", "tb", "checkpoints", LOCK_FILE, "summary.json",
             "unrestorable_checkpoints", "sweep"}
"""What a run dir of this package holds, besides the temporary files a kill may leave of
`files.atomic_path` (`files.is_partial`); a folder with anything else is not one."""


class RunDirError(RuntimeError):
    """The output directory cannot hold this run, or another process owns it."""


def claim(run_dir) -> None:
    """Makes this process the owner of `run_dir` until it ends (or `release`); RunDirError naming
    the owner's pid when another process owns it. Claiming a dir this process owns is a no-op.

    The lock is a POSIX record lock (`fcntl.lockf`) on an empty file, so taking it writes nothing.
    """
    path = pathlib.Path(run_dir).resolve()
    if str(path) in _held:
        return
    try:
        lock = open(path / LOCK_FILE, "a")
    except OSError as err:
        raise RunDirError(f"cannot write run directory {str(run_dir)!r}: {err.strerror}") from None
    try:
        fcntl.lockf(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        owner = _lock_owner(lock)
        lock.close()
        raise RunDirError(f"run directory {str(run_dir)!r} is in use by another process"
                          f"{f' (pid {owner})' if owner else ''}; wait for it to end, or stop it "
                          "(Ctrl-C or SIGTERM saves a checkpoint) and then --resume") from None
    _held[str(path)] = lock


def release(run_dir) -> None:
    lock = _held.pop(str(pathlib.Path(run_dir).resolve()), None)
    if lock is not None:
        lock.close()  # closing the file drops the lock


def _lock_owner(lock) -> int | None:
    """The pid holding `lock`'s file, where the platform says (struct flock of Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    query = struct.pack("hhqqi", fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0)
    try:
        answer = fcntl.fcntl(lock, fcntl.F_GETLK, query)
    except OSError:
        return None
    kind, _, _, _, pid = struct.unpack("hhqqi", answer)
    return pid if kind != fcntl.F_UNLCK and pid > 0 else None


def is_run(folder) -> bool:
    """True for a run directory of this package (or a sweep's setting folder): its config.yaml
    beside its lock file, log, checkpoints or summary. A folder holding only a config.yaml (one
    written for --config) is not one."""
    folder = pathlib.Path(folder)
    return (folder / "config.yaml").is_file() and any(
        (folder / name).exists() for name in ("metrics.jsonl", "checkpoints", LOCK_FILE,
                                              "summary.json", SETTING_FILE))


def run_holding(path) -> pathlib.Path | None:
    """The run directory (or a sweep's setting folder) that the file `path` would lie in, if any."""
    return next((folder for folder in pathlib.Path(os.path.realpath(path)).parents if is_run(folder)), None)


def _refuse_inside_a_run(run_dir: pathlib.Path, what: str) -> None:
    """A run may not lie in another run's folder at any depth (its checkpoints/, sweep/, tb/...),
    where that run's own clean-up or a resume of it could remove or rewrite it."""
    holder = run_holding(run_dir)
    if holder is not None:
        inside = pathlib.Path(os.path.realpath(run_dir)).relative_to(holder)
        raise RunDirError(f"{what} {str(run_dir)!r} lies inside the run directory {str(holder)!r} "
                          f"(as {str(inside)!r}), where that run's own files and clean-up could remove "
                          "it; nothing was changed: put runs outside one another (another "
                          "--output_dir)")


def _refuse_foreign_checkpoints(run_dir: pathlib.Path, what: str) -> None:
    """checkpoints/ may hold only this package's checkpoints: Orbax takes any folder there named
    by a number for one of its steps (reads it as the newest, could remove it as the oldest)."""
    foreign = checkpoint.foreign_steps(run_dir)
    if foreign:
        shown = ", ".join(f"checkpoints/{name}" for name in foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise RunDirError(f"{what} {str(run_dir)!r}: {shown} is not a checkpoint of this package "
                          "(it holds other files), where the run would take it for one; nothing was "
                          "changed: move it out of checkpoints/, then try again")


def _not_a_run(run_dir: pathlib.Path, entries: list[str]) -> RunDirError:
    """The refusal of a folder that holds files which are not a run (the user's own)."""
    foreign = [name for name in entries if name not in RUN_FILES and not is_partial(name)] or entries
    shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
    return RunDirError(f"output directory {str(run_dir)!r} exists and holds files that are not a "
                       f"run ({shown}); nothing was changed: pick another --run_name / "
                       "--output_dir, or empty it")


def replaces_run_file(path) -> str | None:
    """Why an output option may not write the file `path` (None if it may): it is, or lies in, one
    of a run directory's own files and folders (its log, config, summary, checkpoints, events...).
    New files of the user's beside them (scores.json, rollout.gif) are allowed."""
    folder = run_holding(path)
    if folder is None:
        return None
    own = pathlib.Path(os.path.realpath(path)).relative_to(folder)
    if own.parts[0] not in RUN_FILES | {SETTING_FILE}:
        return None
    return (f"it is {str(own)!r} of the run directory {str(folder)!r}, which no output may "
            "replace; pick a path outside the run's own files")


def never_ran(run_dir) -> bool:
    """True for a dir that has nothing trained in it: no checkpoint, no complete log record, no
    summary (a run stopped while compiling or during its first chunk)."""
    run_dir = pathlib.Path(run_dir)
    return (not (run_dir / "summary.json").exists() and not read_metrics(run_dir)
            and checkpoint.latest_step(run_dir) is None)


def new_run_dir(config) -> pathlib.Path:
    """Creates this run's directory, owned by this process, with its resolved config.

    Refuses a dir that holds a run, and an existing non-empty folder that is not a run dir of this
    package (its files are the user's); a run dir where nothing was trained yet (stopped while
    compiling) is started again in place.
    """
    env = config.env.replace(":", "-")  # gym:Ant-v5 -> gym-Ant-v5
    name = config.run_name or f"{config.algorithm}-{env}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    # resolved once ('..', symlinks) before any check: 'd/missing/../X' is d/X, the folder it names
    run_dir = pathlib.Path(os.path.realpath(pathlib.Path(config.output_dir) / name))
    cannot = lambda err: RunDirError(f"cannot write run directory {str(run_dir)!r}: {err.strerror}")
    _check_path_length(run_dir, config)
    try:
        entries = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else []
        holds_run = bool(entries) and not never_ran(run_dir)
        missing = [d for d in (run_dir, *run_dir.parents) if not d.exists()]
    except OSError as err:  # e.g. a name too long for the file system
        raise cannot(err) from None
    part_of_sweep(run_dir)
    _refuse_inside_a_run(run_dir, "output directory")
    if holds_run:
        raise RunDirError(f"output directory {str(run_dir)!r} already holds a run; continue it with: "
                          f"{resume_command(run_dir)}, or pick another --run_name / --output_dir")
    foreign = [name for name in entries if name not in RUN_FILES and not is_partial(name)]
    # a stopped attempt of this package's has its config.yaml and its lock file; a folder without
    # both (a user's own config.yaml, say) is the user's, never taken over
    if foreign or (entries and not {"config.yaml", LOCK_FILE} <= set(entries)):
        raise _not_a_run(run_dir, entries)
    _refuse_foreign_checkpoints(run_dir, "output directory")
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"output directory {str(run_dir)!r} is a file, not a folder; pick another "
                          "--run_name / --output_dir")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        for made in missing:  # what this call made before it failed (e.g. a name too long)
            try:
                made.rmdir()  # only ever an empty one
            except OSError:
                continue
        raise cannot(err) from None
    if missing:
        _created.add(str(run_dir.resolve()))
    claim(run_dir)
    _drop_stale_settings(run_dir, config)
    try:
        write_atomic(run_dir / "config.yaml", yaml.safe_dump(config_lib.to_dict(config)))
        if (run_dir / "metrics.jsonl").exists():  # at most a partial line of the stopped attempt
            write_atomic(run_dir / "metrics.jsonl", "")
    except OSError as err:
        raise cannot(err) from None
    return run_dir


DEEPEST_FILE = 160
"""Bytes below a run dir that its deepest file takes, with room: Orbax's temporary checkpoint
folders (`checkpoints/<step>.orbax-checkpoint-tmp-<time>/state/ocdbt.process_0/d/<32 hex>`)."""


def _check_path_length(run_dir: pathlib.Path, config) -> None:
    """Refuses, before anything is made, a run dir whose deepest files would pass the file
    system's path limit: the run would train, then fail at its first checkpoint."""
    existing = next(p for p in (run_dir, *run_dir.parents) if os.path.exists(p))  # no raise if too long
    try:
        limit = os.pathconf(existing, "PC_PATH_MAX")
    except (OSError, ValueError):
        limit = 4096
    settings = [len(f"sweep/{config_lib.setting_label(s)}/") for s in config.sweep_settings()] if config.is_sweep else [0]
    need = len(os.fsencode(str(run_dir))) + 1 + max(DEEPEST_FILE, max(settings) + 64)
    if need > limit:
        raise RunDirError(f"output directory {str(run_dir)[:80]!r}... is {len(os.fsencode(str(run_dir))):,} "
                          f"bytes long, and the run's deepest files need about {need - len(os.fsencode(str(run_dir))):,} "
                          f"more, past this file system's path limit of {limit:,} bytes; nothing was "
                          "written: pick a shorter --output_dir / --run_name")


def _drop_stale_settings(run_dir: pathlib.Path, config) -> None:
    """A run dir started again in place (nothing trained in it) may hold the setting folders of the
    sweep its stopped attempt had; those not among this config's settings are removed, so evaluate
    and plots never read a setting that is not part of the run. Only folders of this package's own
    making (setting.json and run files) are touched."""
    sweep = run_dir / "sweep"
    if not sweep.is_dir():
        return
    kept = set(setting_dirs(run_dir, config).values())
    for folder in sweep.iterdir():
        ours = folder.is_dir() and (folder / SETTING_FILE).is_file() and all(
            p.name in RUN_FILES | {SETTING_FILE} for p in folder.iterdir())
        if ours and folder not in kept:
            shutil.rmtree(folder)


def resume_config(run_dir, overrides: dict) -> config_lib.RunConfig:
    """The saved run's config with `overrides`; refuses changes to what the saved state means."""
    run_dir = pathlib.Path(run_dir)
    part_of_sweep(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise RunDirError(f"--resume {str(run_dir)!r}: no run there (config.yaml missing)")
    moved = [f"--{name}" for name in ("output_dir", "run_name") if name in overrides]
    if moved:  # the CLI's flags and the API's fields alike
        raise config_lib.ConfigError(f"{' and '.join(moved)} cannot be combined with --resume: "
                                     "a resumed run stays in its run directory")
    if not is_run(run_dir):  # a user's folder with its own config.yaml: refused as a start refuses it
        raise _not_a_run(run_dir, sorted(p.name for p in run_dir.iterdir()))
    _refuse_inside_a_run(run_dir, "--resume")
    _refuse_foreign_checkpoints(run_dir, "--resume")
    # the run's own files and each sweep setting's: a file where a folder belongs, or the reverse
    settings = [p for p in (run_dir / "sweep").glob("*") if (p / SETTING_FILE).is_file()]
    for folder in (run_dir, *sorted(settings)):
        for name, want_dir in (("metrics.jsonl", False), ("tb", True), ("summary.json", False)):
            path = folder / name
            if path.exists() and path.is_dir() != want_dir:
                shown = str(path.relative_to(run_dir))
                raise RunDirError(f"--resume {str(run_dir)!r}: {shown} is a {'file' if want_dir else 'folder'}"
                                  f", where the run keeps its {'TensorBoard events folder' if want_dir else 'file'};"
                                  " nothing was changed: move it away (the run writes it again), then resume")
    if checkpoint.latest_step(run_dir) is None:  # killed before its first checkpoint: start afresh
        _refuse_logs_without_checkpoint(run_dir)
        saved = config_lib.from_saved(config_lib.load_yaml(run_dir / "config.yaml", allow_empty=False))
    else:  # the newest checkpoint whose config reads: a damaged one is moved aside by the restore
        saved, _ = checkpoint.newest_config(run_dir)
    if overrides.get("algorithm", saved.algorithm) != saved.algorithm:  # before the config is built:
        # the saved values of the run's own algorithm would be blamed as the other's foreign fields
        raise config_lib.ConfigError(
            f"--algorithm {overrides['algorithm']} cannot be given with --resume here: the run trains "
            f"{saved.algorithm}, and an algorithm cannot change on resume (the checkpoint holds "
            f"{saved.algorithm}'s networks); start a new run for {overrides['algorithm']}")
    config_lib.refuse_given_foreign(overrides, saved.algorithm)
    swept = sorted({name for setting in saved.sweep_settings() for name in setting} & set(overrides))
    if swept:
        raise config_lib.ConfigError(
            f"--{swept[0]} cannot be given with --resume here: the run sweeps {swept[0]} "
            f"(sweep={saved.sweep!r}), so one value would be recorded and have no effect")
    requested = config_lib.from_dict({**config_lib.to_dict(saved), **overrides})
    checkpoint.check_compatible(saved, requested)

    def refuse(number, reason):
        raise RunDirError(f"{str(run_dir / 'metrics.jsonl')!r} line {number} is {reason}; "
                          "fix or delete that line, then resume")

    read_metrics(run_dir, on_bad_line=refuse)  # the resume rewrites the log: refuse one it cannot read
    return requested


def edited_config_note(run_dir) -> str | None:
    """A warning for a resume whose config.yaml no longer says what its newest checkpoint trained
    (hand-edited, damaged, or written by a resume stopped before its next checkpoint): a resume
    trains with the checkpoint's config and its own flags and rewrites config.yaml after its first
    chunk, so an edit there would be silently ignored, then lost. None where they agree (a field
    the file leaves out, or another algorithm's, is not compared) or no checkpoint holds a config."""
    run_dir = pathlib.Path(run_dir)
    try:
        saved, step = checkpoint.newest_config(run_dir)
    except checkpoint.CheckpointError:
        return None
    path = run_dir / "config.yaml"
    after = ("a resume trains with the checkpoint's config and this command's flags, never "
             "config.yaml, which records what trains and is written again after the first chunk")
    try:
        written = {k: list(v) if isinstance(v, tuple) else v
                   for k, v in config_lib.load_yaml(path, allow_empty=False).items()}
    except config_lib.ConfigError as err:
        reason = " ".join(str(err).split())
        return (f"warning: {path} cannot be read as the run's config ({reason}); {after}; "
                f"Ctrl-C now keeps config.yaml as it is")
    trained = yaml.safe_load(yaml.safe_dump(config_lib.to_dict(saved)))
    foreign = set(config_lib.foreign_fields(saved.algorithm))
    differing = [k for k in written if k in trained and k not in foreign and written[k] != trained[k]]
    if not differing:
        return None
    shown = ", ".join(f"{k} (config.yaml {written[k]!r}, checkpoint {trained[k]!r})" for k in differing[:5])
    more = f" and {len(differing) - 5} more" if len(differing) > 5 else ""
    flag = differing[0]
    return (f"warning: {path} differs from the config saved with the checkpoint at env step "
            f"{step:,} in {shown}{more} (an edit, or a resume with flags stopped before its next "
            f"checkpoint): {after}; to change a field pass its flag (--{flag} "
            f"{_flag_value(written[flag])}); Ctrl-C now keeps config.yaml as it is")


def _flag_value(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, list) else str(value)


def _refuse_logs_without_checkpoint(run_dir: pathlib.Path) -> None:
    """A run dir that trained but lost its checkpoints (checkpoints/ missing or not a folder, or a
    summary.json of an ended run beside an empty one) is refused: restarting it from scratch would
    rewrite what it logged. A run stopped before its first checkpoint (an empty checkpoints/ folder,
    no summary) starts again from env step 0, as a new run with its seed would."""
    logged = read_metrics(run_dir)
    ended = (run_dir / "summary.json").exists()
    where = checkpoint.checkpoint_dir(run_dir)
    if not ended and (not logged or where.is_dir()):  # never trained, or stopped before a checkpoint
        return
    if where.is_dir() and ended and _never_saved(run_dir):  # ended (failed) before its first save
        return
    why = ("checkpoints/ is missing" if not where.exists() else
           "checkpoints is not a folder" if not where.is_dir() else
           "checkpoints/ holds no complete checkpoint, yet summary.json says the run ended")
    reach = f" to env step {logged[-1]['env_steps']:,}" if logged else ""
    raise RunDirError(f"--resume {str(run_dir)!r}: its log holds {len(logged)} records{reach} but "
                      f"there is no checkpoint to resume from ({why}); nothing was changed: restore "
                      "checkpoints/, or start a new run with another --run_name")


def _never_saved(run_dir: pathlib.Path) -> bool:
    """True where summary.json says the run ended with no checkpoint saved (its `checkpoint_env_steps`
    is null): it has nothing to restore, so a resume trains it again from env step 0."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and "checkpoint_env_steps" in summary and summary["checkpoint_env_steps"] is None


def remove_if_never_ran(run_dir) -> None:
    """Deletes a run dir this process made when nothing was trained in it (a run that failed to
    start leaves no directory behind); a folder that existed before this process is never removed."""
    run_dir = pathlib.Path(run_dir)
    if str(run_dir.resolve()) in _created and run_dir.is_dir() and never_ran(run_dir):
        release(run_dir)
        shutil.rmtree(run_dir)
        _created.discard(str(run_dir.resolve()))


def part_of_sweep(run_dir) -> None:
    """RunDirError for a sweep's setting folder: only the sweep's own run dir trains or resumes."""
    marker = pathlib.Path(run_dir) / SETTING_FILE
    if marker.is_file():
        sweep_dir = pathlib.Path(run_dir).resolve().parent.parent
        raise RunDirError(f"{str(run_dir)!r} is one setting of the sweep in {str(sweep_dir)!r}; "
                          "resume or extend that run dir instead")


def setting_dirs(run_dir, config) -> dict[str, pathlib.Path]:
    """Setting label -> its folder, for a sweep's run dir ({} without a sweep)."""
    if not config.is_sweep:
        return {}
    labels = (config_lib.setting_label(s) for s in config.sweep_settings())
    return {label: pathlib.Path(run_dir) / "sweep" / label for label in labels}


def write_setting_dirs(run_dir, config) -> dict[str, pathlib.Path]:
    """Makes (or updates) each setting's folder with its config.yaml and setting.json."""
    dirs = setting_dirs(run_dir, config)
    for index, (setting, path) in enumerate(zip(config.sweep_settings(), dirs.values())):
        path.mkdir(parents=True, exist_ok=True)
        alone = dataclasses.replace(config.setting_config(setting), output_dir=str(path.parent),
                                    run_name=path.name)
        write_atomic(path / "config.yaml", yaml.safe_dump(config_lib.to_dict(alone)))
        write_atomic(path / SETTING_FILE, json.dumps(
            {"sweep_run_dir": "../..", "setting": setting, "setting_index": index,
             "agents": list(range(index * config.num_seeds, (index + 1) * config.num_seeds))},
            indent=2))
    return dirs


def setting_of(run_dir) -> dict | None:
    """A setting folder's setting.json (its sweep run dir resolved), or None for any other dir."""
    marker = pathlib.Path(run_dir) / SETTING_FILE
    if not marker.is_file():
        return None
    info = json.loads(marker.read_text())
    info["sweep_run_dir"] = str((pathlib.Path(run_dir) / info["sweep_run_dir"]).resolve())
    return info


def finished_at(run_dir, config) -> int | None:
    """The env step of the newest checkpoint when it is the end of a run of `config`, else None."""
    step = checkpoint.latest_step(run_dir)
    return step if step is not None and step >= config.end_env_steps else None


def summarize(run_dir, records: list[dict], env_steps: int, finished: bool, ended: str) -> dict:
    """The summary of a run from its whole log: times summed over every segment (resumes
    included), the last evaluation, and how its last segment ended (`ended`: "finished", "stopped
    by SIGTERM", "diverged: ...", "cannot write: ...")."""
    last = records[-1] if records else {}
    evals = [r for r in records if "eval/episode_return" in r]
    return {"env_steps": env_steps, "wall_s": last.get("wall_s", 0.0),
            "compile_s": last.get("training/compile_s", 0.0),
            "eval/episode_return": evals[-1]["eval/episode_return"] if evals else None,
            "eval_env_steps": evals[-1]["env_steps"] if evals else None,
            "finished": finished, "ended": ended, "run_dir": str(run_dir)}


def resume_command(run_dir) -> str:
    """The command line that continues the run in `run_dir` (its absolute path, shell-quoted)."""
    return f"python train.py --resume {shlex.quote(str(pathlib.Path(run_dir).absolute()))}"


def write_summary(run_dir, summary: dict) -> None:
    write_atomic(pathlib.Path(run_dir) / "summary.json", json.dumps(summary, indent=2))
