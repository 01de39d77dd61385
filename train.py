"""Train KDAC: `python train.py --env ant --num_envs 64` (see `python train.py --help`)."""

import sys

from kdac_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
