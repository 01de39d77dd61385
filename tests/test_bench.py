"""The benchmark scripts run end to end for a few steps on the CPU (their numbers are GPU work)."""

import json
import pathlib
import shutil
import subprocess
import sys
import tarfile

import numpy as np
import pytest

BENCH = pathlib.Path(__file__).resolve().parent.parent / "bench"


def run(script, *args):
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], cwd=BENCH,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_env_throughput_script(tmp_path):
    out = tmp_path / "env.json"
    run("env_throughput.py", "--envs", "point_mass", "--num_envs", "4,8", "--steps", "20", "--out", str(out))
    result = json.loads(out.read_text())
    assert result["kind"] == "env_throughput" and result["device"].startswith("cpu")
    assert result["commit"] and "env_throughput.py --envs point_mass" in result["command"]
    assert [r["num_envs"] for r in result["rows"]] == [4, 8]
    assert all(r["env_steps_per_s"] > 0 and r["compile_s"] > 0 for r in result["rows"])


def test_train_throughput_script_kdac(tmp_path):
    out = tmp_path / "train.json"
    run("train_throughput.py", "--env", "point_mass", "--num_envs", "4", "--updates_per_env_step", "2",
        "--batch_size", "16", "--num_quantiles", "4", "--mc_samples", "2", "--warmup_steps", "64",
        "--chunk_env_steps", "5", "--seconds", "0.5", "--algos", "kdac", "--num_seeds", "2",
        "--sweep", "eta=0.5,1", "--set", "quantile_head=monotone", "--out", str(out))
    row = json.loads(out.read_text())["rows"][0]
    assert row["algo"] == "kdac" and row["updates_per_s"] == row["env_steps_per_s"] / 4 * 2
    assert row["agents"] == 4 and row["set"] == ["quantile_head=monotone"]
    assert abs(row["updates_per_s_per_agent"] * 4 - row["updates_per_s"]) < 1e-6 * row["updates_per_s"]
    assert row["critic_loss_finite"] is True


def test_brax_sac_run_logs_curves_our_plots_read(tmp_path):
    from kdac_jax.plots import group_curves

    out = tmp_path / "sac"
    run("brax_sac_run.py", "--env", "fast", "--seeds", "0,1", "--total_steps", "600",
        "--num_envs", "4", "--updates_per_env_step", "1", "--num_evals", "3", "--eval_episodes", "2",
        "--warmup_steps", "64", "--episode_length", "20", "--out_dir", str(out))
    steps, values = group_curves([out], "eval/episode_return")
    assert values.shape == (2, len(steps)) and len(steps) == 3
    assert np.all(np.isfinite(values))
    assert not list(out.glob("*.partial.jsonl"))  # each seed's running log is gone once it ends
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["seeds"]) == ["0", "1"] and summary["seeds"]["1"]["wall_s"] > 0
    # seeds run in separate commands join into one group's log; a seed in two runs is refused
    other = tmp_path / "other"
    shutil.copytree(out, other)
    summary["seeds"] = {"2": summary["seeds"]["0"], "3": summary["seeds"]["1"]}
    (other / "summary.json").write_text(json.dumps(summary))
    run("brax_sac_run.py", "--merge", f"{out},{other}", "--out_dir", str(tmp_path / "group"))
    joined = [json.loads(line) for line in (tmp_path / "group" / "metrics.jsonl").read_text().splitlines()]
    first = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["eval/episode_return/seed_2"] for r in joined] == [r["eval/episode_return/seed_0"] for r in first]
    assert len(json.loads((tmp_path / "group" / "summary.json").read_text())["seeds"]) == 4
    refused = subprocess.run([sys.executable, str(BENCH / "brax_sac_run.py"), "--merge", f"{out},{out}",
                              "--out_dir", str(tmp_path / "twice")], cwd=BENCH, capture_output=True, text=True)
    assert refused.returncode != 0 and "seed 0 is in two of the merged runs" in refused.stderr


def test_profile_script_times_traces_and_summarises(tmp_path):
    out = tmp_path / "profile.json"
    run("profile_update.py", "--env", "point_mass", "--num_envs", "4", "--updates_per_env_step", "2",
        "--chunk_env_steps", "5", "--seconds", "0.5", "--label", "cpu", "--trace_dir",
        str(tmp_path / "trace"), "--out", str(out), "--set", "num_quantiles=4", "mc_samples=2",
        "batch_size=16", "warmup_steps=64")
    row = json.loads(out.read_text())["rows"][0]
    assert row["label"] == "cpu" and row["updates_per_s"] > 0 and row["compile_s"] > 0
    assert {"make_train_s", "init_s", "warmup_compile_s", "warmup_run_s"} <= set(row)
    assert any(lane.startswith("/host:CPU") for lane in row["lanes"])  # the trace was read
    assert list((tmp_path / "trace").rglob("perfetto_trace.json.gz"))


def test_setup_time_script_compiles_serially_and_in_threads(tmp_path):
    rows = {}
    for mode in ("seq", "par"):
        out = tmp_path / f"{mode}.json"
        run("setup_time.py", "--mode", mode, "--env", "point_mass", "--num_envs", "4", "--out", str(out),
            "--set", "num_quantiles=4", "mc_samples=2", "batch_size=16", "warmup_steps=64",
            "buffer_size=1000", "actor_hidden=[16]", "critic_hidden=[16]")
        rows[mode] = json.loads(out.read_text())["rows"][0]
    for mode, row in rows.items():
        parts = [row[f"{name}_compile_s"] for name in ("warmup", "train_chunk", "evaluate")]
        assert row["mode"] == mode and all(p > 0 for p in parts)
        assert row["compile_wall_s"] >= max(parts)


def test_diagnosis_tools_export_a_run_and_probe_its_policy(tmp_path):
    from conftest import cli_flags
    root = BENCH.parent
    flags = cli_flags(env="cartpole", total_steps=1200, episode_length=40, checkpoint_every=600)
    proc = subprocess.run([sys.executable, str(root / "train.py"), *flags, "--output_dir",
                           str(tmp_path), "--run_name", "run"], cwd=root, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run("export_eval_log.py", str(tmp_path / "run"), str(tmp_path / "exported"))
    records = [json.loads(line) for line in (tmp_path / "exported" / "metrics.jsonl").open()]
    assert [r["env_steps"] for r in records] == [1000, 1200]  # eval_every 1000, and the end
    for r in records:
        assert r["eval/episode_return/seed_0"] == r["eval/episode_return"] and r["wall_s"] > 0
    assert (tmp_path / "exported" / "config.yaml").is_file()
    # a second run of the same setting with seed 3 merges into one log of seeds 0 and 3
    shutil.copytree(tmp_path / "run", tmp_path / "run3")
    config = tmp_path / "run3" / "config.yaml"
    config.write_text(config.read_text().replace("seed: 0", "seed: 3"))
    log = tmp_path / "run3" / "metrics.jsonl"
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    log.write_text("".join(json.dumps({**r, **({"eval/episode_return": r["eval/episode_return"] + 10}
                                              if "eval/episode_return" in r else {})}) + "\n"
                           for r in lines))
    run("export_eval_log.py", str(tmp_path / "run"), str(tmp_path / "run3"), str(tmp_path / "merged"))
    merged = [json.loads(line) for line in (tmp_path / "merged" / "metrics.jsonl").open()]
    assert [r["env_steps"] for r in merged] == [1000, 1200]
    for one, both in zip(records, merged):
        assert both["eval/episode_return/seed_0"] == one["eval/episode_return"]
        assert both["eval/episode_return/seed_3"] == 10 + one["eval/episode_return"]
        assert both["eval/episode_return"] == pytest.approx(one["eval/episode_return"] + 5)
        assert both["wall_s/seeds_0"] == both["wall_s/seeds_3"] == one["wall_s"]
    sources = json.loads((tmp_path / "merged" / "sources.json").read_text())
    assert [s["seeds"] for s in sources] == [[0], [3]]
    probe = subprocess.run([sys.executable, str(BENCH / "fall_probe.py"), str(tmp_path / "run"),
                            "--episodes", "4"], capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, probe.stderr[-3000:]
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert len(result["episode_length"]) == 4 and all(1 <= n <= 40 for n in result["episode_length"])
    assert sum(n < 40 for n in result["episode_length"]) <= result["terminated"] <= 4


def test_diagnose_cartpole_script_reports_every_seed():
    small = ["actor_hidden=[16]", "critic_hidden=[16]", "num_quantiles=4", "mc_samples=2",
             "batch_size=16", "warmup_steps=200"]  # the report, not learning: tiny sizes
    proc = subprocess.run([sys.executable, str(BENCH / "diagnose_cartpole.py"), "--seeds", "2",
                           "--set", "total_steps=2200", "actor_lr=1e-4", *small],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["env_steps"] == 2200 and result["set"]["total_steps"] == 2200
    assert result["set"]["actor_lr"] == 1e-4 and result["set"]["critic_hidden"] == [16]
    assert len(result["returns"]) == 2 and all(1 <= r <= 200 for r in result["returns"])
    assert len(result["action_saturation"]) == 2


def test_update_variants_script_times_each_variant(tmp_path):
    out = tmp_path / "update.json"
    run("update_variants.py", "--updates", "5", "--repeats", "1", "--obs_size", "4", "--action_size",
        "2", "--set", "num_quantiles=4", "mc_samples=2", "batch_size=8", "--out", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [r["variant"] for r in rows] == ["current_fp32", "current_bf16_target", "monotone_head",
                                            "bf16_matmuls"]
    assert all(r["updates_per_s"] > 0 and r["critic_finite"] for r in rows)
    assert {r["target_kernel"] for r in rows} == {"xla"}  # auto resolves to xla on the CPU
    # the variants are different programs: their critics after the same updates differ
    assert len({r["critic_checksum"] for r in rows}) == 4


def test_baseline_return_script_scores_random_and_zero_actions():
    proc = subprocess.run([sys.executable, str(BENCH / "baseline_return.py"), "--env", "point_mass",
                           "--episodes", "8", "--episode_length", "50"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for policy in ("random", "zero"):
        assert result[policy]["episode_length"] == 50  # point_mass never terminates
        assert np.isfinite(result[policy]["return"]) and result[policy]["return_std"] > 0
    assert result["random"]["return"] != result["zero"]["return"]


def test_gpu_scripts_bring_back_one_tar_of_every_section_within_the_device_tools_file_limit(tmp_path):
    """The device tool returns at most 8 files from $OUT; a lease suite writes a dozen."""
    sections = " ".join(f"s{i}" for i in range(12))
    script = (f'. "{BENCH}/gpu_out.sh" suite "{tmp_path}/here"\n'
              f'for s in {sections}; do echo "$s" > "$out/$s.json"; pack; done\n')
    device_out = tmp_path / "device_out"
    device_out.mkdir()
    env = {"PATH": "/usr/bin:/bin", "OUT": str(device_out), "GPU_STAGE": str(tmp_path / "stage")}
    subprocess.run(["bash", "-c", script], check=True, env=env, cwd=tmp_path)
    assert [p.name for p in device_out.iterdir()] == ["suite.tar"]
    with tarfile.open(device_out / "suite.tar") as tar:
        names = sorted(pathlib.PurePath(n).name for n in tar.getnames() if n.endswith(".json"))
        assert names == sorted(f"s{i}.json" for i in range(12))
        assert tar.extractfile("./s11.json").read() == b"s11\n"
    assert not (tmp_path / "here").exists()
    # without $OUT (here) the files are written where the script says, as they are
    subprocess.run(["bash", "-c", script], check=True, env={"PATH": "/usr/bin:/bin"}, cwd=tmp_path)
    assert sorted(p.name for p in (tmp_path / "here").iterdir()) == sorted(f"s{i}.json" for i in range(12))
