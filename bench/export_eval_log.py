"""A run's evaluations as a results log for docs/results/: one record per evaluation with `env_steps`,
`wall_s`, the eval metrics (means over seeds) and `eval/episode_return/seed_<i>` for every seed
(a single-seed run included), plus its config.yaml and summary.json.
  python bench/export_eval_log.py RUN_DIR docs/results/cpu_ant_reduced/kdac
"""

import json
import pathlib
import shutil
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from kdac_jax.metrics_log import read_metrics  # noqa: E402


def eval_records(run_dir) -> list[dict]:
    records = []
    for record in read_metrics(run_dir):
        if "eval/episode_return" not in record:
            continue
        out = {k: v for k, v in record.items()
               if k in ("env_steps", "wall_s") or k.startswith("eval/")
               or k in ("training/q_clip", "training/num_clipped", "training/action_saturation")}
        if not any(k.startswith("eval/episode_return/seed_") for k in out):
            out["eval/episode_return/seed_0"] = out["eval/episode_return"]
        records.append(out)
    return records


def main():
    run_dir, dest = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    records = eval_records(run_dir)
    if not records:
        sys.exit(f"error: {run_dir} has no evaluation records")
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    for name in ("config.yaml", "summary.json"):
        if (run_dir / name).is_file():
            shutil.copy(run_dir / name, dest / name)
    print(f"{dest / 'metrics.jsonl'}: {len(records)} evaluations")


if __name__ == "__main__":
    main()
