"""--wandb_project: every log record also goes to a W&B run, which a resume continues. The real
wandb needs an account (or its offline mode and the package, which CI does not install), so a fake
`wandb` module on PYTHONPATH records the calls our code makes."""

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

from kdac_jax.metrics_log import read_metrics

from conftest import cli_flags

ROOT = pathlib.Path(__file__).resolve().parent.parent

FAKE_WANDB = '''
import json, os

def _call(kind, **fields):
    with open(os.environ["FAKE_WANDB_CALLS"], "a") as f:
        f.write(json.dumps({"call": kind, **fields}) + "\\n")

class Run:
    def __init__(self, id):
        self.id = id
    def log(self, data, step):
        _call("log", data=data, step=step)
    def finish(self):
        _call("finish")

def init(project, name, dir, config, id, resume):
    _call("init", project=project, name=name, id=id, resume=resume, env=config["env"])
    return Run(id or "run-1")
'''


def _train(tmp_path, *args):
    env = {**os.environ, "PYTHONPATH": f"{tmp_path / 'fake'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "FAKE_WANDB_CALLS": str(tmp_path / "calls.jsonl")}
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], capture_output=True,
                          text=True, timeout=300, env=env)


def test_records_go_to_wandb_and_a_resume_continues_the_same_run(tmp_path):
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "wandb.py").write_text(FAKE_WANDB)
    first = _train(tmp_path, *cli_flags(total_steps=600), "--output_dir", str(tmp_path),
                   "--run_name", "w", "--wandb_project", "kdac-tests")
    assert first.returncode == 0, first.stderr
    resumed = _train(tmp_path, "--resume", str(tmp_path / "w"), "--total_steps", "1000")
    assert resumed.returncode == 0, resumed.stderr
    calls = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    inits = [c for c in calls if c["call"] == "init"]
    assert inits == [
        {"call": "init", "project": "kdac-tests", "name": "w", "id": None, "resume": "allow", "env": "point_mass"},
        {"call": "init", "project": "kdac-tests", "name": "w", "id": "run-1", "resume": "allow", "env": "point_mass"}]
    assert [c["call"] for c in calls].count("finish") == 2
    logged = {c["step"]: c["data"] for c in calls if c["call"] == "log"}
    records = read_metrics(tmp_path / "w")
    assert sorted(logged) == [r["env_steps"] for r in records] == [400, 600, 800, 1000]
    final = records[-1]
    assert logged[1000]["eval/episode_return"] == final["eval/episode_return"]
    assert logged[1000]["training/critic_loss"] == final["training/critic_loss"]


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed here")
def test_wandb_project_without_wandb_is_refused_before_anything_runs(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *cli_flags(), "--output_dir",
                           str(tmp_path), "--wandb_project", "p"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    assert "wandb_project='p' is invalid: needs the wandb package: pip install -e '.[wandb]'" in proc.stderr
    assert not list(tmp_path.iterdir())
