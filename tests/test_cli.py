"""`python train.py`: --help, overrides and the files of a run (bad input: test_bad_input_catalogue)."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
import yaml

from kdac_jax import algorithms, cli
from kdac_jax.algorithms import ALGORITHMS
from kdac_jax.config import field_names, owners

from conftest import cli_flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY_FLAGS = cli_flags(total_steps=600, episode_length=20, actor_hidden=(16,), critic_hidden=(16,),
                       num_quantiles=4, mc_samples=2, update_ratio=0.25, eval_every=400,
                       eval_episodes=2, buffer_size=1000, checkpoint_every=200)


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_resume_with_a_tilde_after_the_equals_sign_is_in_the_home_folder(tmp_path, monkeypatch, capsys):
    """`--resume=~/runs/x` reaches Python unexpanded: it names the home folder's run."""
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli.main(["--resume=~/runs/missing"]) == 2
    assert f"--resume {str(tmp_path / 'runs' / 'missing')!r}: no run there" in capsys.readouterr().err


def test_help_documents_every_flag():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for name in field_names():
        assert f"--{name}" in proc.stdout
    assert "--resume" in proc.stdout and "--seed" in proc.stdout
    assert "Boltzmann softmax temperature" in proc.stdout  # field docstrings are the help text
    text = " ".join(proc.stdout.split())
    assert "Train KDAC or a baseline (--algorithm)" in text  # every layer of the precedence:
    assert "the env's preset (configs/<env>.yaml" in text and "take the algorithm's own values" in text
    titles = [title for title, _ in cli.HELP_GROUPS]
    positions = [proc.stdout.index(f"\n{title}:\n") for title in titles]
    assert positions == sorted(positions)  # every group, in order
    body = proc.stdout[proc.stdout.index("\noptions:\n"):]  # past the usage line
    first_owners = {owners(name)[0] for name in field_names() if owners(name)}  # sdpg's are all shown before
    owned = [f"\n{settings.title}:\n" for name, settings in ALGORITHMS.items() if name in first_owners]
    assert body.index(f"\n{titles[-1]}:\n") < min(body.index(title) for title in owned)  # their own fields last,
    assert [body.index(title) for title in owned] == sorted(body.index(title) for title in owned)
    assert body.index(owned[0]) < body.index("--num_quantiles INT") < body.index(owned[1])  # first owner's
    assert "--actor_lr FLOAT" in proc.stdout and "--act_with {auto,target,online}" in proc.stdout
    assert "--kl_regularization BOOL" in proc.stdout and "--critic_hidden [INT,...]" in proc.stdout
    assert "--episode_length INT" in proc.stdout and "--explore_noise FLOAT" in proc.stdout  # int or null
    assert "VALUE" not in proc.stdout and "(default: None)" not in proc.stdout
    assert "(default 3e-05" not in proc.stdout and "(default 0.0003; a --sweep may vary it)" in text
    assert "(default 1.0; ant preset: 1.0; read by kdac; a --sweep may vary it)" in text  # the default env's


def test_help_shows_the_chosen_envs_preset_values_and_every_local_env():
    proc = run_cli("--env", "point_mass", "--help")
    text = " ".join(proc.stdout.split())
    assert proc.returncode == 0 and "(default 64; point_mass preset: 8)" in text  # num_envs
    assert "`point_mass`" in text and "`cartpole`" in text


def test_tiny_run_writes_config_logs_checkpoints_and_summary(tmp_path):
    proc = run_cli(*TINY_FLAGS, "--output_dir", str(tmp_path), "--run_name", "r", "--seed", "3",
                   "--eta", "0.7")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith("done: 600 env steps")
    assert "uniform random actions score" in proc.stderr and "on point_mass (mean of" in proc.stderr
    run = tmp_path / "r"
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["seed"] == 3 and saved["eta"] == 0.7 and saved["num_quantiles"] == 4
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [400, 600]
    assert all(k.split("/")[0] in ("env_steps", "wall_s", "training", "eval") for r in records for k in r)
    assert "eval/episode_return" in records[0] and "training/sps" in records[0]
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["400", "600"]
    assert json.loads((run / "summary.json").read_text())["finished"] is True


def test_in_process_main_matches_cli_contract(tmp_path, capsys):
    assert cli.main([*TINY_FLAGS, "--output_dir", str(tmp_path), "--num_envs", "-4"]) == 2
    assert "num_envs=-4 is invalid" in capsys.readouterr().err


TRACED_ELSEWHERE = {
    "kdac": (TINY_FLAGS, ["--eta", "0.5", "--mc_noise_std", "0.2", "--actor_lr", "1e-3",
                          "--discount", "0.95", "--explore_noise", "0.1"]),
    "sac": (cli_flags(algorithm="sac", total_steps=600, episode_length=20, actor_hidden=(16,),
                      critic_hidden=(16,), update_ratio=0.25, eval_every=400, eval_episodes=2,
                      buffer_size=1000, checkpoint_every=200),
            ["--init_alpha", "0.5", "--alpha_lr", "1e-3", "--critic_lr", "1e-4",
             "--target_smoothing", "0.01"]),
}
"""A tiny run of an algorithm, and other values of its traced fields (shared ones and its own)."""


@pytest.mark.parametrize("algorithm", TRACED_ELSEWHERE)
def test_compilation_cache_is_written_then_reused_by_a_run_that_differs_in_traced_values(
        algorithm, tmp_path):
    """A second run of the same shapes with another seed and other values of the traced fields
    loads the cached programs (they are arguments of the programs, not constants in them): same
    files, none added, and it trains with the new values."""
    tiny_flags, other_values = TRACED_ELSEWHERE[algorithm]
    cache = tmp_path / "xla"
    flags = [*tiny_flags, "--output_dir", str(tmp_path), "--compilation_cache_dir", str(cache)]
    first = run_cli(*flags, "--run_name", "a")
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in cache.iterdir())
    assert any(name.startswith("jit_train_chunk-") for name in entries)
    second = run_cli(*flags, "--run_name", "b", "--seed", "1", *other_values)
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in cache.iterdir()) == entries  # every program came from the cache
    assert second.stdout.strip().splitlines()[-1].startswith("done: 600 env steps")
    saved = yaml.safe_load((tmp_path / "b" / "config.yaml").read_text())
    for flag, value in zip(other_values[::2], other_values[1::2]):
        assert saved[flag[2:]] == pytest.approx(float(value)), flag
    if algorithm == "kdac":  # scoring a checkpoint loads the run's evaluation from its cache
        scored = subprocess.run([sys.executable, "-m", "kdac_jax.evaluate", str(tmp_path / "b")],
                                capture_output=True, text=True, timeout=300,
                                env={**os.environ, "JAX_DEBUG_LOG_MODULES": "jax._src.compiler"})
        assert scored.returncode == 0, scored.stderr
        assert "Persistent compilation cache hit for 'jit_evaluate'" in scored.stderr
        assert "CACHE MISS for 'jit_evaluate'" not in scored.stderr
    if algorithm == "kdac":  # the control, once: an untraced field (a size) compiles its own programs
        third = run_cli(*flags, "--run_name", "c", "--critic_hidden", "8")
        assert third.returncode == 0, third.stderr
        assert len(list(cache.iterdir())) > len(entries)


def test_default_run_names_tell_algorithms_apart(monkeypatch, tmp_path):
    """Five point_mass runs of five algorithms get five names that say which is which."""
    import time

    from kdac_jax import run_dir as run_dir_lib
    from kdac_jax.config import ALGORITHMS, make_config

    monkeypatch.setattr(time, "strftime", lambda fmt: "20261218-000000")
    names = []
    for algorithm in ALGORITHMS:
        config = make_config({"env": "point_mass", "algorithm": algorithm, "output_dir": str(tmp_path / algorithm)})
        names.append(run_dir_lib.new_run_dir(config).name)
        run_dir_lib.release(tmp_path / algorithm / names[-1])
    assert names == [f"{a}-point_mass-s0-20261218-000000" for a in ALGORITHMS]


def test_help_with_an_algorithm_shows_what_its_acting_defaults_mean():
    text = " ".join(run_cli("--algorithm", "td3", "--help").stdout.split())
    assert "(default 'auto', for td3 'online')" in text  # act_with
    assert "(default null, for td3 0.1; a --sweep may vary it)" in text  # explore_noise
    assert "(default 'auto', for kdac 'target')" in " ".join(run_cli("--help").stdout.split())


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_help_with_an_algorithm_lists_its_own_fields_and_what_a_sweep_may_vary(algorithm):
    """Its own fields under its title with its own docstrings, no other algorithm's, and each
    traced field marked as one a --sweep may vary."""
    from kdac_jax import cli as cli_lib
    from kdac_jax.config import field_docs, foreign_fields

    text = " ".join(cli_lib.build_parser("point_mass", algorithm).format_help().split())
    settings = ALGORITHMS[algorithm]
    if settings.owns:
        assert f"{settings.title}:" in text
    for name in settings.owns:
        assert f"--{name} " in text and field_docs(algorithm)[name] in text
    assert not [name for name in foreign_fields(algorithm) if f"--{name} " in text]
    helps = {action.dest: action.help or "" for action in
             cli_lib.build_parser("point_mass", algorithm)._actions}
    marked = {name for name, text in helps.items() if "a --sweep may vary it" in text}
    assert marked == set(algorithms.traced_fields(algorithm))  # the shared ones and its own


@pytest.mark.parametrize("args", [["--help", "--algorithm", "nope"], ["--algorithm", "TD3", "--help"],
                                  ["--algorithm=", "--help"], ["--algorithm", "nope", "--env", "ant"]])
def test_an_unknown_algorithm_is_refused_before_help_or_anything_else(args, capsys):
    """Not every algorithm's help with exit 0: exit 2 naming the algorithms."""
    assert cli.main(args) == cli.EXIT_BAD_INPUT
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "is invalid: must be one of kdac, ddpg, td3, sac, tqc, sdpg" in captured.err
    if "TD3" in args:
        assert captured.err.rstrip().endswith("(names are lower case: td3)")
