"""`python train.py`: every config field is a flag; bad input is a one-line error, exit code 2."""

import argparse
import pathlib
import sys
import typing

from kdac_jax import api
from kdac_jax import config as config_lib

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130


# --help groups of the shared fields: (title, first field of the group), in SharedFields' order;
# each algorithm's own fields follow under its title (`AlgorithmSettings.title`)
HELP_GROUPS = (("algorithm and environment", "algorithm"), ("devices and seeds", "num_devices"),
               ("networks", "actor_hidden"), ("optimisation and replay", "actor_lr"),
               ("acting, every algorithm", "explore_noise"),
               ("logging, evaluation, checkpoints", "log_every"))
METAVARS = {"sweep": "'NAME=V,V NAME/NAME=V/V,V/V'"}


def _metavar(name: str, default) -> str:
    choices = config_lib.RunConfig.__dataclass_fields__[name].metadata.get("choices")
    if name == "algorithm":
        choices = tuple(config_lib.ALGORITHMS)
    if choices:
        return "{" + ",".join(choices) + "}"
    if name in METAVARS:
        return METAVARS[name]
    if isinstance(default, tuple):
        return "[INT,...]"
    hint = typing.get_type_hints(config_lib.RunConfig)[name]
    return {bool: "BOOL", int: "INT", float: "FLOAT", str: "STR", int | None: "INT",
            float | None: "FLOAT"}[hint]


def _presets_asked(argv) -> tuple[str, str | None]:
    """The --env (its default where not given) and --algorithm (None where not given) of a command
    line, read before the full parse so that --help can show their presets' values."""
    early = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    early.add_argument("--env", default=config_lib.RunConfig().env)
    early.add_argument("--algorithm", default=None)
    asked = early.parse_known_args(argv)[0]
    return asked.env, asked.algorithm


def _preset(path) -> dict:
    try:
        return config_lib.load_yaml(path) if path.is_file() else {}
    except config_lib.ConfigError:  # a damaged preset is reported when the run loads it
        return {}


def _shown(value) -> str:
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(map(str, value)) + "]"
    if value is None:
        return "null"
    return str(value).lower() if isinstance(value, bool) else repr(value)


def build_parser(env: str | None = None, algorithm: str | None = None) -> argparse.ArgumentParser:
    """The train.py parser; --help shows each field's default and, where `env`'s preset sets it,
    the preset's value (`default 64; point_mass preset: 8`), what an acting field's auto default
    means for `algorithm` (`default 'auto', for td3 'online'`), and which algorithms read a field
    that only some do. Given an
    `algorithm`, it lists that algorithm's fields alone: the others' flags still parse, so that
    the config's check refuses them naming the algorithm they belong to."""
    parser = argparse.ArgumentParser(
        prog="train.py", allow_abbrev=False,
        description="Train KDAC or a baseline (--algorithm) on MJX, gymnasium or local environments. "
                    "Each value comes from, last one winning: the paper's defaults (shown below), "
                    "the env's preset (configs/<env>.yaml; each field shows the chosen --env's "
                    "preset value), --config FILE, then these flags; the acting fields left at "
                    "auto/null take the algorithm's own values. Values use YAML syntax.")
    parser.add_argument("--config", metavar="FILE|RECIPE", default=None,
                        help="YAML file of config fields applied over the env preset, or a shipped "
                             f"recipe by name ({', '.join(config_lib.recipes())}; ant_cpu: MJX ant "
                             "sized for a CPU)")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue the run in RUN_DIR from its newest checkpoint (flags given "
                             "here override its saved config where allowed)")
    parser.add_argument("--no_progress", action="store_true",
                        help="one plain line per chunk instead of a progress bar")
    docs = config_lib.field_docs(algorithm)
    defaults = config_lib.RunConfig()
    in_presets = config_lib.preset_fields()
    foreign = set(config_lib.foreign_fields(algorithm)) if algorithm in config_lib.ALGORITHMS else set()
    env, algorithm = env or defaults.env, algorithm or defaults.algorithm
    preset = _preset(config_lib.preset_path(env))
    traced = config_lib.algorithms.traced_fields(algorithm) if algorithm in config_lib.ALGORITHMS else ()
    own_defaults = config_lib.algorithms.own_defaults(algorithm)
    groups = {}
    for name in config_lib.field_names():
        title = dict((first, title) for title, first in HELP_GROUPS).get(name)
        if title:
            group = groups[title] = parser.add_argument_group(title)
        elif config_lib.owners(name):  # under the chosen algorithm's title, else its first owner's
            owner = algorithm if algorithm in config_lib.owners(name) else config_lib.owners(name)[0]
            title = config_lib.ALGORITHMS[owner].title
            group = groups.get(title) or groups.setdefault(title, parser.add_argument_group(title))
        default = getattr(defaults, name)
        note = f"default {_shown(default)}"
        if name in config_lib.algorithms.AUTO_FIELDS and algorithm in config_lib.ALGORITHMS:
            note += f", for {algorithm} {_shown(config_lib.algorithm_default(algorithm, name))}"
        if name in own_defaults:  # the auto fields are never among them
            note += f", for {algorithm} {_shown(own_defaults[name])}: its own, over any env preset"
        elif name in preset and name != "env":
            note += f"; {env} preset: {_shown(preset[name])}"
        elif name in in_presets:
            note += "; set by some presets"
        if config_lib.owners(name):
            note += f"; read by {config_lib.spoken_list(config_lib.owners(name))}"
        if name in traced:
            note += "; a --sweep may vary it"
        group.add_argument(f"--{name}", metavar=_metavar(name, default), default=None,
                           help=argparse.SUPPRESS if name in foreign else f"{docs.get(name, '')} ({note})")
    return parser


def parse_overrides(args) -> dict:
    return {name: config_lib.parse_value(name, getattr(args, name))
            for name in config_lib.field_names() if getattr(args, name) is not None}


def main(argv=None) -> int:
    env, algorithm = _presets_asked(sys.argv[1:] if argv is None else argv)
    if algorithm is not None:  # before --help too, which would list every algorithm's fields
        try:
            config_lib.check_algorithm(algorithm)
        except config_lib.ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return EXIT_BAD_INPUT
    parser = build_parser(env, algorithm)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # argparse's own error, with the field a mistyped flag is close to
        names = [arg[2:].split("=")[0] for arg in unknown if arg.startswith("--")]
        parser.error(f"unrecognized arguments: {' '.join(unknown)}{config_lib.close_fields(names)}")
    import jax
    from absl import logging as absl_logging

    from kdac_jax import checkpoint, runner  # heavy: after --help and flag errors

    absl_logging.set_verbosity(absl_logging.ERROR)  # Orbax's info/warning chatter

    try:
        overrides = parse_overrides(args)
        if args.resume is not None:
            args.resume = config_lib.expand_home(args.resume)  # --resume=~/runs/x: no shell expands it
            config = _resume_config(args, overrides)
            run_dir = args.resume
            done_at = runner.finished_at(run_dir, config)
            summarised = (pathlib.Path(run_dir) / "summary.json").is_file()
            if done_at is not None and summarised:  # nothing to do: say so and change nothing
                print(f"{run_dir}: finished at {done_at:,} of {config.end_env_steps:,} env steps; "
                      "nothing to do (pass a larger --total_steps to extend it)", file=sys.stderr)
                return 0
        else:
            config = config_lib.make_config(overrides, args.config)
            run_dir = api.start_run(config)
    except (config_lib.ConfigError, checkpoint.CheckpointError, runner.RunDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT

    print(f"run dir: {run_dir}", file=sys.stderr)
    try:
        summary = runner.train(config, run_dir, resume=args.resume is not None,
                               progress=not args.no_progress, exit_at_once=True)
    except (checkpoint.CheckpointError, runner.RunDirError) as err:
        return _bad_start(f"error: {err}", run_dir, args)
    except (jax.errors.JaxRuntimeError, MemoryError) as err:
        if not is_out_of_memory(err):
            raise
        return _bad_start(f"error: out of memory for this run ({program_sizes(config)}): "
                          f"{(str(err) or type(err).__name__).splitlines()[0]}", run_dir, args)
    except runner.NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_DIVERGED
    except runner.Stopped as stopped:
        return 128 + stopped.signum
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    print(runner.final_line(summary))
    return 0


def program_sizes(config) -> str:
    """The sizes that make a run's program large: envs, agents, replay, batch, networks and the
    algorithm's own (`algorithms.update_sizes`: KDAC's N and n, TQC's critics and atoms)."""
    from kdac_jax import algorithms

    sizes = {"num_envs": config.num_envs, "num_seeds": config.num_seeds}
    if config.is_sweep:
        sizes["sweep agents"] = config.num_members
    sizes["buffer_size"] = f"{config.buffer_size:,}"
    for name in algorithms.update_sizes(config.algorithm):
        value = getattr(config, name)
        sizes[name] = list(value) if isinstance(value, tuple) else value
    return ", ".join(f"{name}={value}" for name, value in sizes.items())


def is_out_of_memory(err: BaseException) -> bool:
    """Every form an allocation failure takes: host MemoryError, XLA's RESOURCE_EXHAUSTED, and the
    INTERNAL errors whose text says "Out of memory" (as some device allocations report it)."""
    text = str(err).lower()
    return isinstance(err, MemoryError) or "resource_exhausted" in text or "out of memory" in text


def _bad_start(message: str, run_dir, args) -> int:
    """Reports a run that could not go on; a fresh run dir that nothing was trained in is removed."""
    from kdac_jax import run_dir as run_dir_lib

    print(message, file=sys.stderr)
    if args.resume is None:
        run_dir_lib.remove_if_never_ran(run_dir)
    return EXIT_BAD_INPUT


def _resume_config(args, overrides: dict):
    if not args.resume:
        raise config_lib.ConfigError("--resume needs a run directory (got an empty one)")
    if args.config:
        raise config_lib.ConfigError("--config cannot be combined with --resume")
    return api.resume_run(args.resume, overrides)
