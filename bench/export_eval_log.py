"""A run's evaluations as a results log for docs/results/: one record per evaluation with `env_steps`,
`wall_s`, the eval metrics (means over seeds) and `eval/episode_return/seed_<i>` for every seed
(a single-seed run included), plus its config.yaml and summary.json.
  python bench/export_eval_log.py RUN_DIR docs/results/cpu_ant_reduced/kdac
Several runs of one setting with different seeds (run side by side, say) merge into one log:
  python bench/export_eval_log.py RUN_SEED0 RUN_SEEDS1_2 docs/results/walker2d_reduced_cpu/kdac
Seeds are numbered by each run's config (`seed` + i), means are over all seeds, each run's wall
time is `wall_s/seeds_<i>_<j>`, only evaluations every run made are kept, and sources.json names
the runs (the first run's config.yaml is copied).
"""

import json
import pathlib
import shutil
import sys

import yaml

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from kdac_jax.metrics_log import read_metrics  # noqa: E402

SEED_RETURN = "eval/episode_return/seed_"


def eval_records(run_dir) -> list[dict]:
    records = []
    for record in read_metrics(run_dir):
        if "eval/episode_return" not in record:
            continue
        out = {k: v for k, v in record.items()
               if k in ("env_steps", "wall_s") or k.startswith("eval/")
               or k in ("training/q_clip", "training/num_clipped", "training/action_saturation")}
        if not any(k.startswith(SEED_RETURN) for k in out):
            out[SEED_RETURN + "0"] = out["eval/episode_return"]
        records.append(out)
    return records


def run_seeds(run_dir) -> list[int]:
    config = yaml.safe_load((pathlib.Path(run_dir) / "config.yaml").read_text())
    return [config.get("seed", 0) + i for i in range(config.get("num_seeds", 1))]


def merge(runs: list[list[dict]], seeds: list[list[int]]) -> list[dict]:
    """One record per env_steps that every run evaluated: seed returns renumbered, means weighted by
    each run's number of seeds."""
    if len({s for run in seeds for s in run}) != sum(len(run) for run in seeds):
        raise SystemExit(f"error: the runs share seeds ({seeds}); merging needs distinct seeds")
    by_steps = [{r["env_steps"]: r for r in records} for records in runs]
    common = sorted(set.intersection(*(set(b) for b in by_steps)))
    merged = []
    for steps in common:
        parts = [b[steps] for b in by_steps]
        out = {"env_steps": steps}
        total = sum(len(s) for s in seeds)
        for key in sorted(set.intersection(*(set(p) for p in parts))):
            if key.startswith(SEED_RETURN) or key in ("env_steps", "wall_s"):
                continue
            out[key] = sum(p[key] * len(s) for p, s in zip(parts, seeds)) / total
        for part, run in zip(parts, seeds):
            for i, seed in enumerate(run):
                out[f"{SEED_RETURN}{seed}"] = part[f"{SEED_RETURN}{i}"]
            out["wall_s/seeds_" + "_".join(map(str, run))] = part.get("wall_s")
        merged.append(out)
    return merged


def main():
    *run_dirs, dest = map(pathlib.Path, sys.argv[1:])
    if not run_dirs:
        sys.exit("usage: export_eval_log.py RUN_DIR [RUN_DIR ...] DEST")
    runs = [eval_records(d) for d in run_dirs]
    for run_dir, records in zip(run_dirs, runs):
        if not records:
            sys.exit(f"error: {run_dir} has no evaluation records")
    records = runs[0] if len(runs) == 1 else merge(runs, [run_seeds(d) for d in run_dirs])
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    names = ("config.yaml", "summary.json") if len(runs) == 1 else ("config.yaml",)
    for name in names:
        if (run_dirs[0] / name).is_file() and (run_dirs[0] / name).resolve() != (dest / name).resolve():
            shutil.copy(run_dirs[0] / name, dest / name)
    if len(runs) > 1:
        sources = [{"run": str(d), "seeds": run_seeds(d)} for d in run_dirs]
        (dest / "sources.json").write_text(json.dumps(sources, indent=1) + "\n")
    print(f"{dest / 'metrics.jsonl'}: {len(records)} evaluations")


if __name__ == "__main__":
    main()
