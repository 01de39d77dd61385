"""Sweeps: agents of one program that differ in an algorithm's traced fields (KDAC's k_start, k_end
and eta, crossed with seeds; each algorithm's own and the shared learning rates, discount, target
smoothing and acting noise), each matching the single run of its settings, logged per setting as a
multi-seed run, resumed exactly."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

import kdac_jax
from kdac_jax import algorithms, checkpoint, runner
from kdac_jax.algorithms import ALGORITHMS
from kdac_jax.config import ConfigError, make_config
from kdac_jax.metrics_log import read_metrics
from kdac_jax.run_dir import RunDirError
from kdac_jax.trainer import initial_key, make_train

from conftest import TraceCounter, tiny, tiny_config

SWEEP = "k_start/k_end=0.25/0.125,0/0 eta=0.5,2"  # N = 8: K 2 -> 1, or 0 throughout
LABELS = ["k_start=0.25_k_end=0.125_eta=0.5", "k_start=0.25_k_end=0.125_eta=2",
          "k_start=0_k_end=0_eta=0.5", "k_start=0_k_end=0_eta=2"]


def test_sweep_settings_cross_the_axes_and_agents_are_setting_major():
    config = make_config({"sweep": SWEEP, "num_seeds": 2, "seed": 5})
    assert config.num_members == 8
    agents = config.member_configs()
    assert [(a.k_start, a.k_end, a.eta, a.seed) for a in agents[:4]] == [
        (0.25, 0.125, 0.5, 5), (0.25, 0.125, 0.5, 6), (0.25, 0.125, 2.0, 5), (0.25, 0.125, 2.0, 6)]
    assert all(a.sweep == "" and a.num_seeds == 1 for a in agents)
    assert make_config({}).member_configs() == [make_config({})]


@pytest.mark.parametrize("sweep, message", [
    ("k_start", "axis 'k_start' must look like name=v1,v2"),
    ("lr=0.1,0.2", "unknown 'lr'"),
    ("eta=1,1", "axis eta repeats a value"),
    ("k_start/k_end=0.1", "'0.1' must give 2 value\\(s\\), one for each of k_start/k_end"),
    ("eta=fast", "'fast' is not a number"),
    ("eta=1 eta=2", "eta is swept twice"),
    ("k_start=0", "its setting k_start=0 gives k_end=0.01 is invalid: must be <= k_start=0.0"),
    ("eta=0.5,-1", "its setting eta=-1 gives eta=-1.0 is invalid: must be > 0"),
    ("eta=nan", "its setting eta=nan gives eta=nan is invalid: must be finite"),
])
def test_bad_sweeps_are_refused_naming_the_value(sweep, message):
    with pytest.raises(ConfigError, match=message):
        make_config({"sweep": sweep})


def test_sweeps_refused_where_they_cannot_mean_anything():
    with pytest.raises(ConfigError, match="eta has no effect with kl_regularization false"):
        make_config({"sweep": "eta=0.5,1", "kl_regularization": False})
    with pytest.raises(ConfigError, match="must be empty for a gym: environment"):
        make_config({"env": "gym:Swimmer-v5", "sweep": "eta=0.5,1"})



def assert_agent_is_its_single_run(carry, metrics, agent: int, alone) -> None:
    """Agent `agent` of a sweep's carry after two chunks is the single run of `alone` after two
    chunks, up to the float32 rounding of batched products (rtol 1e-4)."""
    single = make_train(alone)
    one = single.warmup(single.init(initial_key(alone)))
    for _ in range(2):
        one, single_metrics = single.train_chunk(one)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[agent], b, rtol=1e-4, atol=1e-5),
                 carry.train_state, one.train_state)
    np.testing.assert_allclose(metrics["training/critic_loss"][agent],
                               single_metrics["training/critic_loss"], rtol=1e-4)


def test_each_agent_of_a_sweep_is_the_single_run_of_its_settings():
    config = tiny_config(sweep=SWEEP)
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    for _ in range(2):  # the first two chunks
        carry, metrics = trainer.train_chunk(carry)
    np.testing.assert_array_equal(metrics["training/num_clipped"], [1, 1, 0, 0])
    assert traces["train_chunk"] == 1
    for agent in (1, 2):  # eta 2 with clipping; eta 0.5 without
        assert_agent_is_its_single_run(carry, metrics, agent, config.member_configs()[agent])
    kernels = np.asarray(carry.train_state.critic_params["params"]["Dense_1"]["kernel"])
    assert not np.allclose(kernels[0], kernels[1])  # same seed, another eta: another agent


def test_a_sweeps_agent_and_its_single_run_differ_only_by_the_rounding_of_batched_products():
    """What docs/USAGE.md says: bit-identical up to the first gradient step (parameters, env
    states, the warmup's buffer), then apart by float32 rounding (~1e-8 of the largest weight after
    one env step), since the vmapped agents' products are batched matrix products summed in
    another order; training then carries the difference on."""
    config = tiny_config(sweep=SWEEP)
    trainer = make_train(config)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    agent = 2
    alone = config.member_configs()[agent]
    single = make_train(alone)
    one = single.warmup(single.init(initial_key(alone)))
    flat = lambda tree, pick: np.concatenate([np.ravel(pick(x)) for x in jax.tree.leaves(tree)])
    for part in ("train_state", "buffer", "env_state"):
        np.testing.assert_array_equal(flat(getattr(carry, part), lambda x: x[agent]),
                                      flat(getattr(one, part), lambda x: x))
    carry, _ = trainer.train_chunk(carry, 1)  # one env step: updates_per_env_step gradient steps
    one, _ = single.train_chunk(one, 1)
    batched = flat(carry.train_state.critic_params, lambda x: x[agent])
    unbatched = flat(one.train_state.critic_params, lambda x: x)
    assert np.max(np.abs(batched - unbatched)) <= 1e-6 * np.max(np.abs(unbatched))


def _sweep_config(tmp_path, name, **overrides):
    return tiny_config(sweep="k_start/k_end=0.25/0.125,0/0", num_seeds=2, total_steps=1400,
                       output_dir=str(tmp_path), run_name=name, checkpoint_every=600, **overrides)


def test_a_sweep_logs_each_setting_as_a_multi_seed_run_and_loads_its_agents(tmp_path):
    config = _sweep_config(tmp_path, "sweep")
    run_dir = runner.new_run_dir(config)
    summary = runner.train(config, run_dir, progress=False)
    labels = ["k_start=0.25_k_end=0.125", "k_start=0_k_end=0"]
    assert list(summary["settings"]) == labels
    main = read_metrics(run_dir)
    for label in labels:
        folder = run_dir / "sweep" / label
        records = read_metrics(folder)
        assert [r["env_steps"] for r in records] == [r["env_steps"] for r in main]
        last = records[-1]
        seeds = [last["eval/episode_return/seed_0"], last["eval/episode_return/seed_1"]]
        np.testing.assert_allclose(last["eval/episode_return"], np.mean(seeds), rtol=1e-6)
        assert last["eval/episode_return"] == main[-1][f"{label}/eval/episode_return"]
        assert last["wall_s"] == main[-1]["wall_s"]
        saved = json.loads((folder / "summary.json").read_text())
        assert saved["eval/episode_return"] == last["eval/episode_return"] and saved["finished"]
        alone = kdac_jax.make_config(config_file=folder / "config.yaml")
        assert alone.sweep == "" and alone.num_seeds == 2
        assert alone.k_start == {labels[0]: 0.25, labels[1]: 0.0}[label]
        assert (folder / "tb").is_dir()
    assert [r["training/num_clipped"] for r in read_metrics(run_dir / "sweep" / labels[1])] == [0.0] * len(main)
    assert not (run_dir / "tb").exists()  # the settings' tb/ hold the curves

    obs = np.full((1, 2), 0.5, np.float32)
    policy, alone = kdac_jax.load_policy(run_dir / "sweep" / labels[1], seed_index=1)
    same, _ = checkpoint.load_policy(run_dir, seed_index=1, setting=labels[1])
    other, _ = checkpoint.load_policy(run_dir, seed_index=1, setting=labels[0])
    np.testing.assert_array_equal(policy(obs), same(obs))
    assert not np.allclose(policy(obs), other(obs)) and alone.k_start == 0.0 and alone.sweep == ""
    with pytest.raises(checkpoint.CheckpointError, match="the sweep's settings are k_start=0.25_k_end"):
        checkpoint.load_policy(run_dir)
    with pytest.raises(RunDirError, match="is one setting of the sweep in"):
        runner.resume_config(run_dir / "sweep" / labels[0], {})
    with pytest.raises(RunDirError, match="is one setting of the sweep in"):
        runner.new_run_dir(dataclasses.replace(config, output_dir=str(run_dir / "sweep"),
                                               run_name=labels[0]))
    with pytest.raises(ConfigError, match="--k_start cannot be given with --resume here: the run "
                                          "sweeps k_start"):
        runner.resume_config(run_dir, {"k_start": 0.5, "total_steps": 2000})
    # a setting folder's own files are checked before any compile, as the run dir's are
    setting = run_dir / "sweep" / labels[1]
    shutil.rmtree(setting / "tb")
    (setting / "tb").write_text("")
    with pytest.raises(RunDirError, match=f"sweep/{labels[1]}/tb is a file, where the run keeps its "
                                          "TensorBoard events folder; nothing was changed"):
        runner.resume_config(run_dir, {"total_steps": 2000})
    (setting / "tb").unlink()
    (setting / "metrics.jsonl").unlink()
    (setting / "metrics.jsonl").mkdir()
    with pytest.raises(RunDirError, match=f"sweep/{labels[1]}/metrics.jsonl is a folder"):
        runner.resume_config(run_dir, {"total_steps": 2000})


def test_an_interrupted_sweep_resumes_to_the_same_logs(tmp_path):
    whole = _sweep_config(tmp_path, "whole")
    runner.train(whole, runner.new_run_dir(whole), progress=False)
    cut = _sweep_config(tmp_path, "cut")
    run_dir = runner.new_run_dir(cut)
    runner.train(cut, run_dir, progress=False, max_chunks=4)  # saved at 600 and 1000
    # as if killed after logging 800 and 1000 but before saving 1000: the resume goes back to 600
    shutil.rmtree(checkpoint.checkpoint_dir(run_dir) / "1000")
    runner.train(runner.resume_config(run_dir, {}), run_dir, resume=True, progress=False)
    timing = ("wall_s", "training/sps", "training/updates_per_s", "training/compile_s")
    strip = lambda records: [{k: v for k, v in r.items() if not k.endswith(timing)} for r in records]
    for label in ("k_start=0.25_k_end=0.125", "k_start=0_k_end=0"):
        assert strip(read_metrics(run_dir / "sweep" / label)) == strip(
            read_metrics(tmp_path / "whole" / "sweep" / label))
    with pytest.raises(checkpoint.CheckpointError, match=r"sweep \('k_start/k_end=0.25/0.125,0/0' -> 'eta=1,2'\)"):
        runner.resume_config(run_dir, {"sweep": "eta=1,2"})


def test_a_restart_in_place_drops_the_stale_settings_of_another_sweep(tmp_path):
    """A sweep stopped while compiling, started again with other settings: the old setting folders
    go (nothing was trained in them); a folder of the user's under sweep/ stays."""
    first = _sweep_config(tmp_path, "s")
    run_dir = runner.new_run_dir(first)
    from kdac_jax.run_dir import release, write_setting_dirs

    write_setting_dirs(run_dir, first)
    (run_dir / "sweep" / "mine").mkdir()
    (run_dir / "sweep" / "mine" / "notes.txt").write_text("keep")
    release(run_dir)
    again = dataclasses.replace(first, sweep="eta=0.5,2")
    runner.new_run_dir(again)
    names = sorted(p.name for p in (run_dir / "sweep").iterdir())
    assert names == ["mine"] and (run_dir / "sweep" / "mine" / "notes.txt").read_text() == "keep"


SHARED_SWEPT = {"kdac": ("discount",), "ddpg": ("actor_lr", "critic_lr", "explore_noise"),
                "td3": ("target_smoothing",), "sac": ("actor_lr",), "tqc": ("critic_lr",),
                "sdpg": ("explore_noise",)}
"""The shared traced fields each algorithm's sweep below varies beside (up to) two of its own:
together, every shared traced field."""


def test_the_sweeps_below_vary_every_shared_traced_field():
    assert set(SHARED_SWEPT) == set(ALGORITHMS)
    assert {n for names in SHARED_SWEPT.values() for n in names} == {*algorithms.SHARED_TRACED,
                                                                      algorithms.ACTING_NOISE}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_algorithm_sweeps_its_traced_fields_as_one_program_whose_agents_are_its_single_runs(algorithm):
    """A sweep over (up to) two of the algorithm's own traced fields and shared ones (the learning
    rates, discount, target smoothing, acting noise), default values against other ones, compiles
    one chunk program; each agent after two chunks is the single run of its setting (float32
    rounding of batched products apart, as for KDAC above)."""
    from test_algorithm_fields import OTHER_VALUE, SHARED_TRACED_VALUE

    names = [*ALGORITHMS[algorithm].traced[-2:], *SHARED_SWEPT[algorithm]]
    base = tiny_config(**tiny({"algorithm": algorithm}))
    values = {**OTHER_VALUE, **SHARED_TRACED_VALUE}
    points = [[base.traced_value(n) for n in names], [values[n] for n in names]]
    sweep = f"{'/'.join(names)}=" + ",".join("/".join(f"{v:g}" for v in p) for p in points)
    config = dataclasses.replace(base, sweep=sweep).validate()
    traces = TraceCounter()
    trainer = make_train(config, traces)
    carry = trainer.warmup(trainer.init(initial_key(config)))
    for _ in range(2):
        carry, metrics = trainer.train_chunk(carry)
    assert traces["train_chunk"] == 1 and config.num_members == 2
    for agent, alone in enumerate(config.member_configs()):
        assert [alone.traced_value(n) for n in names] == pytest.approx(points[agent])
        assert_agent_is_its_single_run(carry, metrics, agent, alone)
    critic = lambda i: np.concatenate([np.ravel(x[i]) for x in jax.tree.leaves(carry.train_state.critic_params)])
    assert not np.allclose(critic(0), critic(1))  # the same seed, other values: another agent


def test_a_baselines_sweep_resumes_exactly_evaluates_and_plots(tmp_path):
    """SAC over its start value init_alpha and the shared actor_lr: each agent starts at its own
    alpha (logged at the first chunk), a resumed sweep continues from the checkpoint's alpha (the
    start value is not applied again) to the uninterrupted run's logs, and evaluate and the plots
    read its settings."""
    from kdac_jax import evaluate, plots

    def sac_sweep(name):
        return tiny_config(**tiny(dict(algorithm="sac", sweep="init_alpha/actor_lr=1/3e-4,0.25/1e-3",
                                       total_steps=1400, output_dir=str(tmp_path), run_name=name,
                                       checkpoint_every=600)))

    labels = ["init_alpha=1_actor_lr=0.0003", "init_alpha=0.25_actor_lr=0.001"]
    whole = sac_sweep("whole")
    runner.train(whole, runner.new_run_dir(whole), progress=False)
    first = {label: read_metrics(tmp_path / "whole" / "sweep" / label)[0]["training/alpha"] for label in labels}
    assert first[labels[0]] == pytest.approx(1.0, rel=0.05) and first[labels[1]] == pytest.approx(0.25, rel=0.05)
    cut = sac_sweep("cut")
    run_dir = runner.new_run_dir(cut)
    runner.train(cut, run_dir, progress=False, max_chunks=4)
    shutil.rmtree(checkpoint.checkpoint_dir(run_dir) / "1000")  # back to 600
    runner.train(runner.resume_config(run_dir, {}), run_dir, resume=True, progress=False)
    timing = ("wall_s", "training/sps", "training/updates_per_s", "training/compile_s")
    strip = lambda records: [{k: v for k, v in r.items() if not k.endswith(timing)} for r in records]
    for label in labels:
        assert strip(read_metrics(run_dir / "sweep" / label)) == strip(
            read_metrics(tmp_path / "whole" / "sweep" / label))
    scores = tmp_path / "scores.json"
    assert evaluate.main([str(run_dir / "sweep" / labels[1]), "--json", str(scores)]) == 0
    logged = read_metrics(run_dir / "sweep" / labels[1])[-1]["eval/episode_return"]
    agents = json.loads(scores.read_text())["agents"]  # the setting's one seed, at the last step
    assert [a["agent"] for a in agents] == [f"{labels[1]}, seed 0"]
    assert agents[0]["eval/episode_return"] == pytest.approx(logged, rel=1e-4)
    plots.main(["--sweep", str(run_dir), "--out", str(tmp_path / "plots")])
    assert (tmp_path / "plots" / "learning_curves.png").stat().st_size > 0
