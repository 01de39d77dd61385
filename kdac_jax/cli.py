"""`python train.py`: every config field is a flag; bad input is a one-line error, exit code 2."""

import argparse
import sys

from kdac_jax import config as config_lib

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="train.py", allow_abbrev=False,
        description="Train KDAC on MJX environments. Defaults: the paper's hyperparameters, then "
                    "configs/<env>.yaml, then --config FILE, then the flags below.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="YAML file of config fields applied over the env preset")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue the run in RUN_DIR from its latest checkpoint "
                             "(flags given here override its saved config where allowed)")
    parser.add_argument("--no_progress", action="store_true", help="hide the progress bar")
    docs = config_lib.field_docs()
    defaults = config_lib.KDACConfig()
    for name in config_lib.field_names():
        default = getattr(defaults, name)
        shown = list(default) if isinstance(default, tuple) else default
        parser.add_argument(f"--{name}", metavar="VALUE", default=None,
                            help=f"{docs.get(name, '')} (default {shown!r}, or the preset's)")
    return parser


def parse_overrides(args) -> dict:
    return {name: config_lib.parse_value(name, getattr(args, name))
            for name in config_lib.field_names() if getattr(args, name) is not None}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from absl import logging as absl_logging

    from kdac_jax import checkpoint, envs, runner, sharding  # heavy: after --help and flag errors

    absl_logging.set_verbosity(absl_logging.ERROR)  # Orbax's info/warning chatter

    try:
        overrides = parse_overrides(args)
        if args.resume:
            if args.config:
                raise config_lib.ConfigError("--config cannot be combined with --resume")
            config = runner.resume_config(args.resume, overrides)
            sharding.resolve_num_devices(config)
            run_dir = args.resume
        else:
            config = config_lib.make_config(overrides, args.config)
            envs.check_env_name(config.env)
            sharding.resolve_num_devices(config)
            run_dir = runner.new_run_dir(config)
    except (config_lib.ConfigError, checkpoint.CheckpointError, runner.RunDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT

    print(f"run dir: {run_dir}", file=sys.stderr)
    try:
        summary = runner.train(config, run_dir, resume=bool(args.resume),
                               progress=not args.no_progress)
    except checkpoint.CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except runner.NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_DIVERGED
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    print(runner.final_line(summary))
    return 0
