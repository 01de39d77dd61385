"""Run logs -> PNG plots: learning curves with a std band across seeds, Q-bias curves (Fig. 4) and
environment steps to a return threshold (Fig. 5).

A group is a label and a list of run directories; a multi-seed run counts once per seed.
  python -m kdac_jax.plots --group KDAC=runs/a,runs/b --group noKL=runs/c --threshold 3000 --out plots/
"""

import argparse
import pathlib

import numpy as np

from kdac_jax.metrics_log import read_metrics


def seed_curves(run_dir, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env steps [T], values [S, T]) of `key` at the records that have it, one row per seed."""
    records = [r for r in read_metrics(run_dir) if r.get(key) is not None]
    steps = np.array([r["env_steps"] for r in records])
    seeds = sorted({k for r in records for k in r if k.startswith(f"{key}/seed_")},
                   key=lambda k: int(k.rsplit("_", 1)[1]))
    columns = seeds or [key]
    values = np.array([[np.nan if r.get(c) is None else r[c] for r in records] for c in columns])
    return steps, values.reshape(len(columns), len(records))


def group_curves(run_dirs, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Curves of all seeds of all runs, on the env steps every run logged: (steps [T], values [S, T])."""
    curves = [seed_curves(d, key) for d in run_dirs]
    common = sorted(set.intersection(*(set(steps.tolist()) for steps, _ in curves)))
    rows = [values[:, np.searchsorted(steps, common)] for steps, values in curves]
    return np.array(common), np.concatenate(rows, axis=0)


def steps_to_threshold(steps: np.ndarray, values: np.ndarray, threshold: float) -> np.ndarray:
    """Per row of `values` [S, T]: the first env step whose value reaches `threshold` (NaN if never)."""
    reached = values >= threshold
    first = np.argmax(reached, axis=1)
    return np.where(reached.any(axis=1), steps[first], np.nan).astype(float)


def _figure():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(6, 4))


def _save(fig, path) -> pathlib.Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _band_plot(groups: dict, key: str, ylabel: str, title: str, path) -> pathlib.Path:
    fig, ax = _figure()
    for label, run_dirs in groups.items():
        steps, values = group_curves(run_dirs, key)
        if steps.size == 0:  # this group does not log `key` (Brax SAC has no Q bias)
            continue
        mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
        ax.plot(steps, mean, label=f"{label} (n={values.shape[0]})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)


def plot_learning_curves(groups: dict, path, key: str = "eval/episode_return") -> pathlib.Path:
    """Mean return with a shaded +-1 std band across seeds, one line per group."""
    return _band_plot(groups, key, "average return", "learning curves (mean +- std over seeds)", path)


def plot_q_bias(groups: dict, path) -> pathlib.Path:
    """Q_clip estimate minus the true discounted return (eval/q_bias), mean +- std over seeds."""
    return _band_plot(groups, "eval/q_bias", "Q estimate - true return",
                      "overestimation bias (mean +- std over seeds)", path)


def plot_steps_to_threshold(groups: dict, threshold: float, path,
                            key: str = "eval/episode_return") -> pathlib.Path:
    """Bars of the mean env steps to first reach `threshold` (seeds that never do are counted apart)."""
    labels, means, stds, never = [], [], [], []
    for label, run_dirs in groups.items():
        steps, values = group_curves(run_dirs, key)
        hits = steps_to_threshold(steps, values, threshold)
        labels.append(label)
        means.append(np.nanmean(hits) if np.isfinite(hits).any() else 0.0)
        stds.append(np.nanstd(hits) if np.isfinite(hits).any() else 0.0)
        never.append(int(np.isnan(hits).sum()))
    fig, ax = _figure()
    ax.bar(labels, means, yerr=stds, capsize=4)
    for i, count in enumerate(never):
        if count:
            ax.annotate(f"{count} never", (i, means[i]), ha="center", va="bottom")
    ax.set_ylabel(f"env steps to return >= {threshold:g}")
    ax.set_title("sample efficiency")
    return _save(fig, path)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m kdac_jax.plots", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--group", action="append", required=True, metavar="LABEL=DIR[,DIR...]",
                        help="a label and its run directories")
    parser.add_argument("--threshold", type=float, default=None, help="return for steps-to-threshold")
    parser.add_argument("--out", default="plots", help="folder for the PNG files")
    args = parser.parse_args(argv)
    groups = {}
    for item in args.group:
        label, _, dirs = item.partition("=")
        if not dirs:
            parser.error(f"--group {item!r} must look like LABEL=DIR[,DIR...]")
        missing = [d for d in dirs.split(",") if not (pathlib.Path(d) / "metrics.jsonl").is_file()]
        if missing:
            parser.error(f"no metrics.jsonl in {', '.join(missing)}")
        groups[label] = dirs.split(",")
    out = pathlib.Path(args.out)
    written = [plot_learning_curves(groups, out / "learning_curves.png"),
               plot_q_bias(groups, out / "q_bias.png")]
    if args.threshold is not None:
        written.append(plot_steps_to_threshold(groups, args.threshold, out / "steps_to_threshold.png"))
    for path in written:
        print(path)


if __name__ == "__main__":
    main()
