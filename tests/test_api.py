"""The Python API writes the run dir the CLI writes: it resumes from either side."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import kdac_jax
from kdac_jax import checkpoint
from kdac_jax.config import ConfigError, KDACConfig
from kdac_jax.metrics_log import read_metrics

from conftest import TINY

ROOT = pathlib.Path(__file__).resolve().parent.parent

SMALL = {**TINY, "total_steps": 1000, "actor_hidden": (16,), "critic_hidden": (16,),
         "num_quantiles": 4, "mc_samples": 2, "update_ratio": 0.25, "eval_every": 400}


def test_train_resume_and_load_policy_from_python(tmp_path):
    seen = []
    summary = kdac_jax.train(SMALL, run_dir=tmp_path / "api", progress=False, progress_fn=seen.append)
    run_dir = tmp_path / "api"
    assert summary["finished"] and summary["env_steps"] == 1000
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert [r["env_steps"] for r in seen] == [r["env_steps"] for r in read_metrics(run_dir)]
    assert (run_dir / "config.yaml").is_file()
    assert kdac_jax.train(None, run_dir=run_dir, resume=True) == summary  # finished: unchanged

    # the CLI extends the run the API started, and the API reads the result back
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(run_dir),
                           "--total_steps", "1400", "--no_progress"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert checkpoint.latest_step(run_dir) == 1400
    policy, config = kdac_jax.load_policy(run_dir)
    assert config.total_steps == 1400 and config == kdac_jax.make_config({**SMALL, "total_steps": 1400,
                                                                         "output_dir": str(tmp_path),
                                                                         "run_name": "api"})
    action = np.asarray(policy(np.zeros((3, 2), np.float32)))
    assert action.shape == (3, 2) and np.all(np.abs(action) <= 1.0)


def test_api_refuses_bad_input_before_writing(tmp_path):
    with pytest.raises(ConfigError, match="num_envs=0 is invalid"):
        kdac_jax.train({**SMALL, "num_envs": 0}, run_dir=tmp_path / "bad")
    with pytest.raises(ConfigError, match="resume=True needs the run_dir"):
        kdac_jax.train({}, resume=True)
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("fields, message", [({"eta": -1.0}, "eta=-1.0 is invalid"),
                                             ({"mc_samples": 0}, "mc_samples=0 is invalid")])
def test_a_hand_built_config_is_validated_at_entry(tmp_path, fields, message):
    """KDACConfig(...) skips validation; train() does it before anything is compiled or written."""
    config = KDACConfig(**{**SMALL, **fields})
    with pytest.raises(ConfigError, match=message):
        kdac_jax.train(config, run_dir=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
