"""The Python API: train, resume and load a policy from Python, writing the same run directory as
`python train.py` (config.yaml included, so a run started here resumes from the CLI and back).

    import kdac_jax
    summary = kdac_jax.train({"env": "point_mass", "total_steps": 4000}, run_dir="runs/pm")
    summary = kdac_jax.train({"total_steps": 8000}, run_dir="runs/pm", resume=True)  # extend it
    policy, config = kdac_jax.load_policy("runs/pm")
"""

import dataclasses
import json
import os
import pathlib

from kdac_jax import config as config_lib


def make_config(overrides: dict | None = None, config_file=None) -> config_lib.RunConfig:
    """A validated config: the paper's defaults < the env's preset < `config_file` < `overrides`."""
    return config_lib.make_config(overrides, config_file)


def start_run(config: config_lib.RunConfig):
    """Checks what a new run needs before any compile (the env exists, the devices do) and makes
    its run directory; returns it. Shared by `train` and `python train.py`."""
    from kdac_jax import envs  # heavy (jax, brax): imported on first use
    from kdac_jax import run_dir as run_dir_lib

    envs.check_env_name(config.env)
    check_this_process(config)
    return run_dir_lib.new_run_dir(config)


def resume_run(run_dir, overrides: dict) -> config_lib.RunConfig:
    """The config a resume of `run_dir` with `overrides` trains, checked before any compile."""
    from kdac_jax import run_dir as run_dir_lib

    config = run_dir_lib.resume_config(run_dir, overrides)
    check_this_process(config)
    return config


def check_this_process(config: config_lib.RunConfig) -> None:
    """What only the running process can tell, before any compile: the devices exist, the replay
    buffers fit in their memory, and the CUDA kernels the learner's settings ask for
    (`AlgorithmSettings.cuda_kernels`; KDAC: sort_kernel, target_kernel) can run and are built."""
    from kdac_jax import algorithms, runner, sharding

    runner.use_compilation_cache(config)  # the checks below may compile (an env's reset)
    num_devices = sharding.resolve_num_devices(config)
    check_buffer_fits(config, num_devices)
    for field, kernel in algorithms.cuda_kernels(config).items():
        if num_devices > 1:  # XLA would gather every sharded operand of the custom call
            raise config_lib.ConfigError(
                f"{field}='cuda' is invalid with {num_devices} devices: the kernel has no "
                f"partitioning rule; set num_devices=1 or {field}=xla")
        kernel.ensure_available()


def free_memory(device) -> tuple[int, str]:
    """(bytes free on `device`, its name): an accelerator's allocator limit less what is in use, or
    the host's available memory for a CPU device (which allocates from it)."""
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"the {device.device_kind}"
    return host_available_memory(), "this machine's memory"


def host_available_memory() -> int:
    """What this process may still allocate on the host: MemAvailable of /proc/meminfo (free pages
    of physical memory where there is none), or less where a cgroup limits it (a container's or a
    batch job's memory limit: `docker --memory`, SLURM `--mem`)."""
    available = None
    try:
        for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                available = int(line.split()[1]) * 1024
    except OSError:
        pass
    if available is None:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    limited = cgroup_available_memory()
    return available if limited is None else min(available, limited)


def cgroup_available_memory(proc_cgroup="/proc/self/cgroup", mount="/sys/fs/cgroup") -> int | None:
    """Memory left under this process's cgroup memory limits (v2 `memory.max` less
    `memory.current`, v1 `memory.limit_in_bytes` less `memory.usage_in_bytes`), the tightest over
    its cgroup and every ancestor; None where no limit applies or none can be read."""
    def number(path):
        try:
            return int(path.read_text().split()[0])
        except (OSError, ValueError, IndexError):  # "max": no limit
            return None

    try:
        lines = pathlib.Path(proc_cgroup).read_text().splitlines()
    except OSError:
        return None
    left = []
    for line in lines:
        _, controllers, path = line.split(":", 2)
        if controllers == "":
            roots, files = (pathlib.Path(mount), pathlib.Path(mount) / "unified"), ("memory.max", "memory.current")
        elif "memory" in controllers.split(","):
            roots, files = (pathlib.Path(mount) / "memory",), ("memory.limit_in_bytes", "memory.usage_in_bytes")
        else:
            continue
        for root in roots:
            folder = root / path.lstrip("/")
            for level in (folder, *folder.parents):
                limit, usage = number(level / files[0]), number(level / files[1])
                if limit is not None and usage is not None and limit < 2**60:  # v1's "no limit" is ~2**63
                    left.append(max(limit - usage, 0))
                if level == root:
                    break
    return min(left) if left else None


def check_buffer_fits(config: config_lib.RunConfig, num_devices: int) -> None:
    """Refuses a replay buffer that cannot be allocated: every agent's buffer of `buffer_size`
    transitions (split over `num_devices`) must fit in a device's free memory, and, where
    checkpoints hold it, in the host's memory too (a checkpoint copies it there)."""
    import jax

    from kdac_jax import envs, replay_buffer

    obs_size, action_size = envs.env_sizes(config)
    total = config.num_members * replay_buffer.buffer_bytes(config.buffer_size, obs_size, action_size)
    device = jax.local_devices()[0]
    free, where = free_memory(device)
    places = [(total // num_devices, free, where + (" (per device)" if num_devices > 1 else ""), "")]
    if config.checkpoint_buffer and device.platform != "cpu":
        places.append((total, host_available_memory(), "the host (where each checkpoint copies it)",
                       ", or set checkpoint_buffer=false"))
    size = lambda n: f"{n / 2**30:,.1f} GiB" if n >= 2**30 else f"{n / 2**20:,.1f} MiB"
    many = config.num_members > 1
    for need, have, name, other_fix in places:
        if need > have:
            raise config_lib.ConfigError(
                f"buffer_size={config.buffer_size:,} is too large here: the replay "
                f"{f'buffers of {config.num_members} agents' if many else 'buffer'} ({obs_size} + "
                f"{obs_size} observation floats, {action_size} action floats and 2 more a transition) "
                f"need{'' if many else 's'} {size(need)}, but {name} has {size(have)} free; at most "
                f"about {int(config.buffer_size * have / need):,} transitions"
                f"{' per agent' if many else ''} fit (lower buffer_size or num_seeds{other_fix})")


def train(config=None, run_dir=None, resume: bool = False, progress: bool = True,
          progress_fn=None) -> dict:
    """Trains (or resumes) a run as `python train.py` does and returns its summary.

    Args:
      config: a `RunConfig`, or a dict of config fields over the defaults and the env's preset
        (with `resume`, a dict of the overrides a `--resume` accepts); None for the defaults.
      run_dir: the run's directory; None names one under `config.output_dir` as the CLI does.
      resume: continue the run in `run_dir` (a finished run returns its summary unchanged unless
        `total_steps` grows).
      progress: a progress bar on a terminal, else one line per chunk on stderr.
      progress_fn: called with each log record (a dict with `env_steps`, `training/...`,
        `eval/...`) as it is written.
    Raises `config.ConfigError`, `run_dir.RunDirError` or `checkpoint.CheckpointError` for bad
    input, before anything is compiled or written; `runner.NonFiniteError` when training diverges.
    """
    _check_train_arguments(config, run_dir, progress_fn)
    from kdac_jax import runner  # heavy (jax, brax): imported on first use

    run_dir = None if run_dir is None else config_lib.expand_home(run_dir)  # ~: the home, not a folder named ~

    if resume:
        if run_dir is None:
            raise config_lib.ConfigError("resume=True needs the run_dir to resume")
        if isinstance(config, config_lib.RunConfig):
            raise config_lib.ConfigError("resume=True takes a dict of overrides, not a RunConfig")
        config = resume_run(run_dir, dict(config or {}))
        if runner.finished_at(run_dir, config) is not None:
            summary = pathlib.Path(run_dir) / "summary.json"
            if summary.is_file():
                return json.loads(summary.read_text())
        return runner.train(config, run_dir, resume=True, progress=progress, on_record=progress_fn)
    if run_dir is not None:
        _refuse_two_folders(config or {})
    if isinstance(config, config_lib.RunConfig):
        config = config.validate()  # a RunConfig(...) built by hand has not been checked yet
    else:
        config = config_lib.make_config(dict(config or {}))
    if run_dir is not None:
        run_dir = pathlib.Path(run_dir)
        config = dataclasses.replace(config, output_dir=str(run_dir.parent), run_name=run_dir.name)
    run_dir = start_run(config)
    return runner.train(config, run_dir, progress=progress, on_record=progress_fn)


def _refuse_two_folders(config) -> None:
    """`train(config, run_dir=...)` with a config that names its own folder (a dict that gives
    output_dir or run_name, a RunConfig whose are not the defaults): two places for one run,
    refused as a resume refuses them."""
    folder = ("output_dir", "run_name")
    if isinstance(config, dict):
        named = {name: config[name] for name in folder if name in config}
    else:
        named = {name: getattr(config, name) for name in folder
                 if getattr(config, name) != config_lib.RunConfig.__dataclass_fields__[name].default}
    if named:
        shown = " and ".join(f"{name}={value!r}" for name, value in named.items())
        raise config_lib.ConfigError(f"{shown} cannot be combined with run_dir: run_dir "
                                     "names the run's folder; give one or the other")


def _check_train_arguments(config, run_dir, progress_fn) -> None:
    """`train`'s arguments, checked before anything is imported, compiled or written."""
    if not (config is None or isinstance(config, (dict, config_lib.RunConfig))):
        raise config_lib.ConfigError(f"config={config!r} is invalid: must be a dict of config "
                                     "fields, a RunConfig or None")
    if run_dir is not None:
        if not isinstance(run_dir, (str, os.PathLike)):
            raise config_lib.ConfigError(f"run_dir={run_dir!r} is invalid: must be a path (str or "
                                         "pathlib.Path) or None")
        if pathlib.Path(run_dir).name in ("", ".", ".."):
            raise config_lib.ConfigError(f"run_dir={str(run_dir)!r} is invalid: it must name the "
                                         "run's own folder (e.g. 'runs/pm')")
    if progress_fn is not None and not callable(progress_fn):
        raise config_lib.ConfigError(f"progress_fn={progress_fn!r} is invalid: must be a function "
                                     "of one log record, or None")


def load_policy(run_dir, step: int | None = None, seed_index: int = 0):
    """A jitted deterministic policy `obs -> action` from a run's checkpoint (the newest unless
    `step`), and the run's config; see `kdac_jax.checkpoint.load_policy`. A sweep's setting
    folder (<run dir>/sweep/<setting>) loads that setting's agent from the sweep's checkpoint."""
    if not isinstance(run_dir, (str, os.PathLike)):
        raise config_lib.ConfigError(f"run_dir={run_dir!r} is invalid: must be a path (str or "
                                     "pathlib.Path)")
    step = config_lib.int_argument("step", step, "a checkpoint's env step (an int)", optional=True)
    seed_index = config_lib.int_argument("seed_index", seed_index,
                                         "an int (the agent's index among the run's seeds)")
    from kdac_jax import checkpoint
    from kdac_jax import run_dir as run_dir_lib

    run_dir = config_lib.expand_home(run_dir)
    part = run_dir_lib.setting_of(run_dir)
    if part is None:
        return checkpoint.load_policy(run_dir, step, seed_index)
    policy, config = checkpoint.load_policy(part["sweep_run_dir"], step, seed_index,
                                            setting=pathlib.Path(run_dir).name)
    return policy, config.setting_config(part["setting"])
