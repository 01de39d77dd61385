"""Train KDAC (or a baseline, `--algorithm`): `python train.py --env ant --num_envs 64`
(see `python train.py --help`)."""

import os
import signal
import sys


def _stop_at_once(signum, frame):
    """Ctrl-C, SIGTERM or SIGHUP while starting up: nothing is trained or half-written yet (files are
    written atomically), and a KeyboardInterrupt raised inside a C extension's import turns into an
    ImportError or an abort, so the process ends at once. Training installs its own handlers."""
    print("interrupted while starting up", file=sys.stderr, flush=True)
    os._exit(128 + signum)


if __name__ == "__main__":
    for startup_signal in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(startup_signal, _stop_at_once)
    from kdac_jax.cli import main

    sys.exit(main())
