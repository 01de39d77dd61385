"""Brax SAC learning runs logged like ours (metrics.jsonl with `eval/episode_return`), so that
`python -m kdac_jax.plots` compares them with KDAC runs. Paper settings passed explicitly (brax defaults: gamma 0.9, lr 1e-4):
  python bench/brax_sac_run.py --env ant --seeds 0,1,2 --total_steps 1000000 --out_dir runs/sac-ant
metrics.jsonl holds the seeds that finished; seed_<k>.partial.jsonl the running seed's evaluations so
far (rewritten after each, removed when the seed ends), so a run cut mid-seed keeps its curve;
summary.json the command, commit, device and each finished seed's wall time.
Seeds run in separate commands (one GPU command each) are joined into one group's files with
  python bench/brax_sac_run.py --merge runs/sac-ant-0,runs/sac-ant-1,runs/sac-ant-2 --out_dir runs/sac-ant
"""

import argparse
import json
import pathlib
import sys
import time

from common import code_version, device_info, shim_device_put_replicated


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="ant")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--total_steps", type=int, default=1_000_000)
    parser.add_argument("--num_envs", type=int, default=64)
    parser.add_argument("--updates_per_env_step", type=int, default=64)
    parser.add_argument("--num_evals", type=int, default=21)
    parser.add_argument("--eval_episodes", type=int, default=10)
    parser.add_argument("--warmup_steps", type=int, default=10_000)
    parser.add_argument("--episode_length", type=int, default=1000)
    parser.add_argument("--out_dir", required=True)
    parser.add_argument("--merge", default=None,
                        help="comma-separated output dirs of earlier runs, joined into --out_dir")
    args = parser.parse_args()
    if args.merge:
        return merge([pathlib.Path(d) for d in args.merge.split(",")], pathlib.Path(args.out_dir))

    from brax import envs
    from brax.training.agents.sac import train as sac

    shim_device_put_replicated()
    out = pathlib.Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=False)
    seeds = [int(s) for s in args.seeds.split(",")]
    curves, summary = {}, {"command": " ".join(["python", *sys.argv]), "commit": code_version(),
                            **device_info(), "seeds": {}}
    for seed in seeds:  # one after another; the log is rewritten after each (a cut run keeps them)
        start, curve = time.time(), []
        partial = out / f"seed_{seed}.partial.jsonl"  # the running seed's evaluations so far

        def record(step, metrics, curve=curve, start=start, seed=seed, partial=partial):
            curve.append((int(step), float(metrics["eval/episode_reward"]), time.time() - start))
            write_log(partial, {seed: curve})

        sac.train(environment=envs.get_environment(args.env, backend="mjx"),
                  num_timesteps=args.total_steps, episode_length=args.episode_length,
                  num_envs=args.num_envs, num_eval_envs=args.eval_episodes, learning_rate=3e-4,
                  discounting=0.99, batch_size=256, num_evals=args.num_evals,
                  min_replay_size=args.warmup_steps, max_replay_size=1_000_000,
                  grad_updates_per_step=args.updates_per_env_step, deterministic_eval=True,
                  seed=seed, progress_fn=record)
        curves[seed] = curve
        write_log(out / "metrics.jsonl", curves)
        summary["seeds"][str(seed)] = {"wall_s": time.time() - start, "final": curve[-1][1],
                                       "env_steps": curve[-1][0]}
        write_json(out / "summary.json", summary)
        partial.unlink(missing_ok=True)


def merge(dirs: list, out: pathlib.Path) -> None:
    """One group's metrics.jsonl and summary.json from runs of one seed each (or several), in the
    order given; every run must have finished its seeds on the same evaluation steps."""
    curves, summaries = {}, []
    for d in dirs:
        summary = json.loads((d / "summary.json").read_text())
        records = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        for j, seed in enumerate(summary["seeds"]):
            if seed in curves:
                raise SystemExit(f"error: seed {seed} is in two of the merged runs ({d})")
            curves[seed] = [(r["env_steps"], r[f"eval/episode_return/seed_{j}"], r["wall_s"])
                            for r in records]
        summaries.append(summary)
    steps = {s: [c[0] for c in curve] for s, curve in curves.items()}
    if len({tuple(v) for v in steps.values()}) != 1:
        raise SystemExit(f"error: the runs evaluated at different env steps: {steps}")
    out.mkdir(parents=True, exist_ok=False)
    write_log(out / "metrics.jsonl", curves)
    write_json(out / "summary.json", {"runs": summaries,
                                      "seeds": {k: v for s in summaries for k, v in s["seeds"].items()}})


def write_json(path, value) -> None:
    path.with_suffix(".tmp").write_text(json.dumps(value, indent=2) + "\n")
    path.with_suffix(".tmp").replace(path)


def write_log(path, curves: dict) -> None:
    """One record per evaluation: the mean over the seeds run so far and each seed's return."""
    seeds = list(curves)
    lines = []
    for i, (step, _, _) in enumerate(curves[seeds[0]]):
        values = [curves[s][i][1] for s in seeds]
        lines.append(json.dumps({"env_steps": step, "eval/episode_return": sum(values) / len(values),
                                 **{f"eval/episode_return/seed_{j}": v for j, v in enumerate(values)},
                                 "wall_s": curves[seeds[0]][i][2]}) + "\n")
    path.with_suffix(".tmp").write_text("".join(lines))
    path.with_suffix(".tmp").replace(path)


if __name__ == "__main__":
    main()
