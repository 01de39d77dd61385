"""Run logs -> PNG plots: learning curves with a std band across seeds, Q-bias curves (Fig. 4) and
environment steps to a return threshold (Fig. 5).

A group is a label and a list of run directories; a multi-seed run counts once per seed. Each
setting of a sweep is a run directory of its own (<run dir>/sweep/<setting>); `--sweep RUN_DIR`
makes one group of each.
  python -m kdac_jax.plots --group KDAC=runs/a,runs/b --group noKL=runs/c --threshold 3000 --out plots/
  python -m kdac_jax.plots --sweep runs/ant-sweep --out plots/
"""

import argparse
import math
import os
import pathlib
import sys
import textwrap

import yaml

import numpy as np

from kdac_jax.files import atomic_path
from kdac_jax.metrics_log import read_metrics


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def run_records(run_dir) -> list[dict]:
    """The run's usable log records; each line that cannot be used is named in a warning."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    return read_metrics(run_dir, on_bad_line=lambda n, why: _warn(f"{path} line {n} is {why}; skipped"))


def seed_curves(run_dir, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env steps [T], values [S, T]) of `key` at the records that have it, one row per seed."""
    records = [r for r in run_records(run_dir) if r.get(key) is not None]
    steps = np.array([r["env_steps"] for r in records], dtype=np.int64)
    seeds = sorted({k for r in records for k in r if k.startswith(f"{key}/seed_")},
                   key=lambda k: int(k.rsplit("_", 1)[1]))
    columns = seeds or [key]
    values = np.array([[np.nan if r.get(c) is None else r[c] for r in records] for c in columns])
    return steps, values.reshape(len(columns), len(records))


def group_curves(run_dirs, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Curves of all seeds of all runs, on the env steps every run logged: (steps [T], values [S, T]).

    Runs with no value of `key` are left out (with a warning); runs of unequal length are cut to
    their common steps (`common_end_note` says so)."""
    curves = []
    for run_dir in run_dirs:
        steps, values = seed_curves(run_dir, key)
        if steps.size:
            curves.append((steps, values))
        else:
            _warn(f"{run_dir}: no record has {key}; left out of its plot")
    if not curves:
        return np.zeros(0, np.int64), np.zeros((0, 0))
    common = sorted(set.intersection(*(set(steps.tolist()) for steps, _ in curves)))
    rows = [values[:, np.searchsorted(steps, common)] for steps, values in curves]
    return np.array(common, dtype=np.int64), np.concatenate(rows, axis=0)


def sparse_note(run_dirs, key: str, reference: str = "eval/episode_return") -> str:
    """'' when every evaluation logged `key`, else how many did: a Q bias is missing from an
    evaluation in which no state had an exact discounted return."""
    if key == reference:
        return ""
    records = [r for d in run_dirs for r in run_records(d) if r.get(reference) is not None]
    have = sum(r.get(key) is not None for r in records)
    if have == len(records):
        return ""
    return f"; at {have} of {len(records)} evaluations, the others unmeasurable"


def common_end_note(run_dirs, key: str) -> str:
    """'' when the runs' curves of `key` end together, else where the plot cuts them."""
    ends = [int(steps[-1]) for steps, _ in (seed_curves(d, key) for d in run_dirs) if steps.size]
    if len(set(ends)) <= 1:
        return ""
    return f"; runs cut to their common end, {min(ends):,} of {max(ends):,} steps"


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


def group_colors(groups: dict) -> dict:
    """One colour per label, by its place among all the call's groups: the same in every figure,
    also where a figure leaves out a group that has nothing to show."""
    return {label: f"C{i % 10}" for i, label in enumerate(groups)}


def _save(fig, path, caption: str = "") -> pathlib.Path:
    """Writes the figure; a `caption` goes below the axes, wrapped to the figure's width, so that
    it covers neither the curves nor the legend."""
    import matplotlib.pyplot as plt

    lines = textwrap.wrap(caption, 100)
    if lines:
        fig.text(0.5, 0.01, "\n".join(lines), ha="center", va="bottom", fontsize=7)
    fig.tight_layout(rect=(0, 0.03 + 0.035 * len(lines) if lines else 0, 1, 1))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as partial:  # an earlier figure stays whole until the new one is
        fig.savefig(partial, dpi=110)
    plt.close(fig)
    return path


def env_names(groups: dict) -> str:
    """The env(s) the groups' runs trained on, from their config.yaml ('' where none says)."""
    names = set()
    for run_dirs in groups.values():
        for run_dir in run_dirs:
            try:
                names.add(str(yaml.safe_load((pathlib.Path(run_dir) / "config.yaml").read_text())["env"]))
            except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
                continue
    return ", ".join(sorted(names))


def _titled(groups: dict, what: str) -> str:
    env = env_names(groups)
    return f"{env}: {what}" if env else what


def _band_plot(groups: dict, key: str, ylabel: str, title: str, path, zero_line=False,
               empty_reason: str = "") -> pathlib.Path:
    fig, ax = _figure()
    empty, colors = [], group_colors(groups)
    for label, run_dirs in groups.items():
        steps, values = group_curves(run_dirs, key)
        if steps.size == 0 or not np.isfinite(values).any():
            empty.append(label)
            continue
        mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
        ax.plot(steps, mean, marker="o", markersize=3, color=colors[label],
                label=f"{label} (n={values.shape[0]}{common_end_note(run_dirs, key)}"
                      f"{sparse_note(run_dirs, key)})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25, color=colors[label])
    note = ""
    if empty:
        note = f"no {key} for {', '.join(empty)}" + (f": {empty_reason}" if empty_reason else "")
        _warn(note)
    if zero_line:
        ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(_titled(groups, title), fontsize=10)
    if len(empty) < len(groups):
        ax.legend(fontsize=8)
    return _save(fig, path, caption=note)


def plot_learning_curves(groups: dict, path, key: str = "eval/episode_return") -> pathlib.Path:
    """Mean return with a shaded +-1 std band across seeds, one line per group."""
    return _band_plot(groups, key, "deterministic evaluation return",
                      "evaluation return, mean and std (band) over seeds", path)


def plot_q_bias(groups: dict, path) -> pathlib.Path:
    """The learner's Q estimate (KDAC: Q_clip) minus the true discounted return (eval/q_bias),
    mean +- std over seeds."""
    return _band_plot(groups, "eval/q_bias", "Q estimate - true discounted return",
                      "overestimation bias, mean and std (band) over seeds", path, zero_line=True,
                      empty_reason="no evaluated state was both far enough from the time limit to "
                                   "measure its discounted return and in an episode that ended "
                                   "(eval/q_bias_states = 0), or the runs log no Q bias")


def plot_steps_to_threshold(groups: dict, threshold: float, path,
                            key: str = "eval/episode_return") -> pathlib.Path:
    """Bars of the mean env steps to first reach `threshold` over the seeds that reach it, with
    their std as error bars; seeds that never do are counted apart."""
    labels, means, stds, never = [], [], [], []
    for label, run_dirs in groups.items():
        steps, values = group_curves(run_dirs, key)
        hits = steps_to_threshold(steps, values, threshold) if steps.size else np.zeros(0)
        reached = hits[np.isfinite(hits)]
        labels.append(label)
        means.append(reached.mean() if reached.size else 0.0)
        stds.append(reached.std() if reached.size else 0.0)
        never.append(int(hits.size - reached.size))
    fig, ax = _figure()
    colors = group_colors(groups)
    ax.bar(labels, means, yerr=stds, capsize=4, color=[colors[label] for label in labels])
    for i, count in enumerate(never):
        if count:
            ax.annotate(f"{count} never", (i, means[i]), ha="center", va="bottom")
    ax.set_ylabel(f"env steps to return >= {threshold:g}")
    ax.set_title(_titled(groups, "steps to threshold: mean and std over the seeds that reach it"),
                 fontsize=10)
    return _save(fig, path)


def _unwritable_folder(out: pathlib.Path) -> str | None:
    """Why the PNGs cannot be written into the folder `out` (None if they can; made if missing)."""
    if out.exists() and not out.is_dir():
        return "is a file; it must name a folder (made if missing)"
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir():
        return f"cannot be made: {str(existing)!r} is a file"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"cannot be written: {str(existing)!r} is not writable"
    from kdac_jax.run_dir import replaces_run_file

    why = replaces_run_file(out / "learning_curves.png")
    return f"cannot be written: {why}" if why else None


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m kdac_jax.plots", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--group", action="append", default=[], metavar="LABEL=DIR[,DIR...]",
                        help="a label and its run directories")
    parser.add_argument("--sweep", action="append", default=[], metavar="RUN_DIR",
                        help="a sweep's run directory: one group per setting, named by it")
    parser.add_argument("--threshold", type=float, default=None, help="return for steps-to-threshold")
    parser.add_argument("--out", default="plots", help="folder for the PNG files (default: plots)")
    args = parser.parse_args(argv)
    if args.threshold is not None and not math.isfinite(args.threshold):
        parser.error(f"--threshold {args.threshold} is invalid: must be a finite return")
    why = _unwritable_folder(pathlib.Path(args.out))
    if why:
        parser.error(f"--out {args.out!r} {why}")
    groups = {}

    def add(label, dirs, source):
        if label in groups:  # a repeated label would replace a curve without a word
            parser.error(f"{source}: the label {label!r} is given twice; each group needs its own")
        groups[label] = dirs

    for item in args.group:
        label, _, dirs = item.partition("=")
        if not label.strip() or not dirs or "" in dirs.split(","):  # a blank label, an empty DIR
            parser.error(f"--group {item!r} must look like LABEL=DIR[,DIR...], with a label and no empty DIR")
        missing = [d for d in dirs.split(",") if not (pathlib.Path(d) / "metrics.jsonl").is_file()]
        if missing:
            parser.error(f"no metrics.jsonl in {', '.join(missing)}")
        sweeps = [d for d in dirs.split(",") if list(pathlib.Path(d).glob("sweep/*/metrics.jsonl"))]
        if sweeps:  # its own log holds every setting's keys under <setting>/, no plain curve
            parser.error(f"--group {label}: {', '.join(sweeps)} is a sweep's run directory; plot it "
                         f"with --sweep {sweeps[0]} (one curve per setting), or name one setting's "
                         "folder (sweep/<setting>)")
        add(label, dirs.split(","), f"--group {item!r}")
    several = len(args.sweep) > 1
    for sweep_dir in args.sweep:
        settings = sorted(p.parent for p in pathlib.Path(sweep_dir).glob("sweep/*/metrics.jsonl"))
        if not settings:
            parser.error(f"--sweep {sweep_dir!r}: no sweep/<setting>/metrics.jsonl there")
        # with several sweeps a setting's name is prefixed by its sweep's, so equal names stay apart
        name = lambda setting: f"{pathlib.Path(sweep_dir).name}/{setting.name}" if several else setting.name
        for setting in settings:
            add(name(setting), [str(setting)], f"--sweep {sweep_dir!r}")
    if not groups:
        parser.error("give at least one --group or --sweep")
    out = pathlib.Path(args.out)
    written = [plot_learning_curves(groups, out / "learning_curves.png"),
               plot_q_bias(groups, out / "q_bias.png")]
    if args.threshold is not None:
        written.append(plot_steps_to_threshold(groups, args.threshold, out / "steps_to_threshold.png"))
    for path in written:
        print(path)


if __name__ == "__main__":
    main()
