"""`python -m kdac_jax.evaluate`: a checkpoint scored as the run evaluated itself, filmed, with bad
input refused, and the MuJoCo GL guard."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from kdac_jax import evaluate, runner
from kdac_jax.metrics_log import read_metrics

from conftest import tiny_config


@pytest.fixture(scope="module")
def two_seed_run(tmp_path_factory):
    config = tiny_config(num_seeds=2, total_steps=1000, output_dir=str(tmp_path_factory.mktemp("e")),
                         run_name="run")
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False)
    return run_dir


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "kdac_jax.evaluate", *map(str, args)],
                          capture_output=True, text=True, timeout=300, env=env)


def test_evaluate_repeats_the_logged_final_evaluation_and_films_it(two_seed_run, tmp_path):
    last = read_metrics(two_seed_run)[-1]
    out = tmp_path / "scores.json"
    proc = _cli(two_seed_run, "--json", out, "--video", tmp_path / "v.gif", "--video_steps", 30)
    assert proc.returncode == 0, proc.stderr
    scores = json.loads(out.read_text())
    assert scores["env_steps"] == 1000 and scores["episodes"] == 4
    assert [a["agent"] for a in scores["agents"]] == ["seed 0", "seed 1"]
    for i, agent in enumerate(scores["agents"]):
        for key in ("eval/episode_return", "eval/q_bias_states", "eval/episode_length"):
            np.testing.assert_allclose(agent[key], last[f"{key}/seed_{i}"], rtol=1e-6)
    assert f"seed 1: return {scores['agents'][1]['eval/episode_return']:.2f} +-" in proc.stdout
    frames = __import__("imageio.v2").v2.mimread(tmp_path / "v.gif")
    assert 2 <= len(frames) <= 31 and frames[0].ndim == 3
    other = evaluate.score(two_seed_run, episodes=6, seed=3)
    assert other["episodes"] == 6 and len(other["agents"]) == 2
    assert np.isfinite(other["agents"][0]["eval/episode_return"])


def test_a_checkpoints_evaluation_is_the_program_its_run_compiled(tmp_path, caplog):
    """`score` restores the learner's part of a checkpoint (no buffer, no envs) and evaluates it
    with the program the run compiled for its whole carry: the suite's compilation cache has it,
    so nothing is compiled again. (3 episodes: an evaluation that no other test compiles.)"""
    import logging

    import jax

    assert jax.config.jax_compilation_cache_dir, "the suite's compilation cache (tests/conftest.py)"
    config = tiny_config(num_seeds=2, total_steps=1000, eval_episodes=3, output_dir=str(tmp_path),
                         run_name="run")
    caplog.set_level(logging.DEBUG, logger="jax._src.compiler")
    misses = lambda: [r.getMessage() for r in caplog.records
                      if "CACHE MISS for 'jit_evaluate'" in r.getMessage()]
    run_dir = runner.new_run_dir(config)
    runner.train(config, run_dir, progress=False)
    assert len(misses()) == 1  # the run compiled it
    scores = evaluate.score(run_dir)
    assert len(misses()) == 1, misses()  # the checkpoint's evaluation did not
    last = read_metrics(run_dir)[-1]
    assert scores["agents"][1]["eval/episode_return"] == pytest.approx(
        last["eval/episode_return/seed_1"], rel=1e-6)


def test_a_filmed_episode_is_the_stepped_episode_up_to_its_first_done():
    """`episode_states` (one scanned program) gives the states that stepping from Python gives,
    and ends at the first done, or after `steps` steps."""
    import jax
    import jax.numpy as jnp

    from kdac_jax.envs import make_env

    env = make_env("cartpole")
    push = lambda obs: jnp.full(obs.shape[:-1] + (1,), 0.7)  # pushes one way: the pole falls
    state, step = jax.jit(env.reset)(jax.random.PRNGKey(3)), jax.jit(env.step)
    stepped = [state]
    while float(state.done) == 0.0:
        state = step(state, push(state.obs[None])[0])
        stepped.append(state)
    states = evaluate.episode_states(env, push, steps=200, seed=3)
    assert 5 < len(states) == len(stepped) < 100
    assert [float(s.done) for s in states] == [0.0] * (len(states) - 1) + [1.0]
    np.testing.assert_allclose(np.stack([s.obs for s in states]),
                               np.stack([s.obs for s in stepped]), rtol=1e-6, atol=1e-7)
    cut = evaluate.episode_states(env, push, steps=4, seed=3)
    assert len(cut) == 5 and all(float(s.done) == 0.0 for s in cut)
    np.testing.assert_array_equal(cut[-1].obs, states[4].obs)


@pytest.mark.parametrize("args, message", [
    (["{run}", "--episodes", "0"], "--episodes 0 is invalid: must be >= 1"),
    (["{run}", "--video", "out.avi"], "--video: video path 'out.avi' must end in .gif or .mp4"),
    (["{tmp}/nothing"], "holds no run (no config.yaml)"),
    (["{run}", "--step", "7"], "checkpoint 7 in"),
    (["{run}", "--episodes", "1000000000"], "--episodes 1000000000 is invalid: must be <= 10,000"),
    (["{run}", "--seed", str(2**64)], f"--seed {2**64} is invalid: must be in [0, 2**63)"),
    (["{run}", "--json", "{tmp}/no/such/s.json"], "/no/such/s.json' cannot be written: its folder"),
    (["{run}", "--json", "{tmp}"], "cannot be written: it is a directory"),
    (["{run}", "--video", "{tmp}/no/v.gif"], "/no/v.gif' cannot be written: its folder"),
    (["{run}", "--video", "{tmp}/v.gif", "--seed_index", "5"],
     "--seed_index 5 is invalid: this run has 2 seed(s), 0 to 1"),
])
def test_bad_input_is_refused_with_a_message(two_seed_run, tmp_path, capsys, args, message):
    # `evaluate.main`, what `python -m kdac_jax.evaluate` runs, in this process (an interpreter
    # per case would mostly import jax); the next test runs two cases through the real module
    try:
        code = evaluate.main([a.format(run=two_seed_run, tmp=tmp_path) for a in args])
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("args, message", [
    (["{run}", "--episodes", "0"], "--episodes 0 is invalid: must be >= 1"),
    (["{run}", "--step", "7"], "checkpoint 7 in")])
def test_bad_input_through_the_module(two_seed_run, tmp_path, args, message):
    proc = _cli(*[a.format(run=two_seed_run, tmp=tmp_path) for a in args])
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not list(tmp_path.iterdir())


def test_gl_guard_turns_a_missing_library_into_a_note(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(evaluate.ctypes.util, "find_library", lambda name: None)
    note = evaluate.check_gl()
    assert "MUJOCO_GL=osmesa but no libOSMesa is installed" in note
    assert os.environ["MUJOCO_GL"] == "disable"  # not unset: MuJoCo would fall back to GLFW
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(evaluate.ctypes.util, "find_library", lambda name: f"lib{name}.so.1")
    assert evaluate.check_gl() is None and os.environ["MUJOCO_GL"] == "egl"


@pytest.mark.parametrize("installed, chosen", [({"EGL", "OSMesa"}, "egl"), ({"OSMesa"}, "osmesa"),
                                               (set(), "disable")])
def test_an_unset_backend_without_a_display_gets_a_headless_one(monkeypatch, installed, chosen):
    """No display and no MUJOCO_GL (a notebook on a server): never GLFW, whose warnings would come
    before any note of ours."""
    monkeypatch.setattr(evaluate.sys, "platform", "linux")
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(evaluate.ctypes.util, "find_library",
                        lambda name: f"lib{name}.so.1" if name in installed else None)
    note = evaluate.check_gl()
    assert os.environ["MUJOCO_GL"] == chosen
    assert (note is None) == bool(installed)
    if not installed:
        assert note.startswith("no display, and neither libEGL nor libOSMesa is installed")
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")  # a desktop: MuJoCo's own default
    assert evaluate.check_gl() is None and "MUJOCO_GL" not in os.environ


def test_an_unmeasurable_q_bias_is_explained_and_written_as_null(tmp_path):
    scores = {"run_dir": "r", "env_steps": 10, "episodes": 2, "agents": [
        {"agent": "seed 0", "eval/episode_return": 1.0, "eval/episode_return_std": 0.0,
         "eval/episode_length": 5.0, "eval/q_bias": float("nan"), "eval/q_bias_states": 0.0}]}
    assert "Q bias n/a (no state had an exact discounted return" in evaluate.report(scores)
    text = json.dumps(evaluate.strict_json(scores), allow_nan=False)
    assert json.loads(text)["agents"][0]["eval/q_bias"] is None and "NaN" not in text


def test_video_of_a_sweep_root_is_refused_before_scoring_naming_a_setting_folder(tmp_path):
    import yaml

    from kdac_jax import config as config_lib

    root = tmp_path / "sweep_run"
    root.mkdir()
    config = tiny_config(sweep="k_start/k_end=0.25/0.125,0/0", num_seeds=2)
    (root / "config.yaml").write_text(yaml.safe_dump(config_lib.to_dict(config)))
    before = sorted(p.name for p in root.iterdir())
    proc = _cli(root, "--video", tmp_path / "v.gif")
    assert proc.returncode == 2, proc.stderr
    assert "--video films one agent, but" in proc.stderr and "is a sweep of 2 settings" in proc.stderr
    assert f"{root / 'sweep' / 'k_start=0.25_k_end=0.125'}" in proc.stderr
    assert "setting=None" not in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.name for p in root.iterdir()) == before and not (tmp_path / "v.gif").exists()


@pytest.mark.parametrize("option, name", [("--json", "metrics.jsonl"), ("--json", "summary.json"),
                                          ("--json", "config.yaml"), ("--video", "checkpoints/v.gif"),
                                          ("--json", "tb/s.json")])
def test_no_output_option_replaces_a_file_of_the_run(two_seed_run, option, name, capsys):
    before = {p: p.read_bytes() for p in two_seed_run.rglob("*") if p.is_file()}
    with pytest.raises(SystemExit) as stop:
        evaluate.main([str(two_seed_run), option, str(two_seed_run / name)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "which no output may replace" in err and repr(name) in err, err
    assert {p: p.read_bytes() for p in two_seed_run.rglob("*") if p.is_file()} == before


def test_a_new_file_beside_the_run_files_is_allowed():
    from kdac_jax.run_dir import replaces_run_file

    run = __import__("pathlib").Path(__file__).resolve().parent.parent / "docs/results/mjx_ant/kdac"
    assert replaces_run_file(run / "summary.json") and replaces_run_file(run / "metrics.jsonl")
    assert replaces_run_file(run / "scores.json") is None and replaces_run_file(run.parent / "x.png") is None


def test_an_mp4_without_its_writer_is_refused_before_scoring(two_seed_run, tmp_path, monkeypatch, capsys):
    real = evaluate.importlib.util.find_spec
    monkeypatch.setattr(evaluate.importlib.util, "find_spec",
                        lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    monkeypatch.setattr(evaluate, "score", lambda *a, **k: pytest.fail("scored before the check"))
    with pytest.raises(SystemExit) as stop:
        evaluate.main([str(two_seed_run), "--video", str(tmp_path / "v.mp4")])
    assert stop.value.code == 2 and "MP4 needs imageio-ffmpeg" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
