"""Run logs -> plots: curves across seeds, steps to threshold, PNG files."""

import json
import subprocess
import sys

import numpy as np

from kdac_jax import plots

from conftest import small_filesystem


def fake_run(folder, curves: dict[int, list]):
    """A run directory whose metrics.jsonl has eval records at steps 100, 200, ... per seed."""
    folder.mkdir(parents=True)
    lines = []
    n = len(next(iter(curves.values())))
    for t in range(n):
        record = {"env_steps": 100 * (t + 1), "training/critic_loss": 1.0}
        values = [curves[s][t] for s in sorted(curves)]
        record["eval/episode_return"] = float(np.mean(values))
        record["eval/q_bias"] = 0.5 * float(np.mean(values))
        if len(curves) > 1:
            for s in sorted(curves):
                record[f"eval/episode_return/seed_{s}"] = curves[s][t]
                record[f"eval/q_bias/seed_{s}"] = 0.5 * curves[s][t]
        lines.append(json.dumps(record))
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_group_curves_pool_runs_and_seeds(tmp_path):
    a = fake_run(tmp_path / "a", {0: [1, 2, 3], 1: [3, 4, 5]})
    b = fake_run(tmp_path / "b", {0: [2, 3, 4]})
    steps, values = plots.group_curves([a, b], "eval/episode_return")
    np.testing.assert_array_equal(steps, [100, 200, 300])
    np.testing.assert_array_equal(values, [[1, 2, 3], [3, 4, 5], [2, 3, 4]])


def test_steps_to_threshold():
    steps = np.array([100, 200, 300])
    values = np.array([[1.0, 5.0, 9.0], [0.0, 0.0, 2.0], [7.0, 7.0, 7.0]])
    np.testing.assert_array_equal(plots.steps_to_threshold(steps, values, 5.0), [200, np.nan, 100])


def test_plots_write_pngs_from_the_command_line(tmp_path):
    a = fake_run(tmp_path / "a", {0: [1, 2, 3], 1: [3, 4, 5]})
    b = fake_run(tmp_path / "b", {0: [2, 3, 4]})
    out = tmp_path / "plots"
    proc = subprocess.run([sys.executable, "-m", "kdac_jax.plots", "--group", f"KDAC={a}",
                           "--group", f"noKL={b}", "--threshold", "3", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in ("learning_curves.png", "q_bias.png", "steps_to_threshold.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    bad = subprocess.run([sys.executable, "-m", "kdac_jax.plots", "--group", f"x={tmp_path / 'none'}"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no metrics.jsonl" in bad.stderr


def test_group_without_the_key_is_left_out_of_that_plot(tmp_path):
    a = fake_run(tmp_path / "a", {0: [1, 2, 3]})
    sac = tmp_path / "sac"
    sac.mkdir()
    (sac / "metrics.jsonl").write_text('{"env_steps": 100, "eval/episode_return": 1.0}\n')
    steps, values = plots.group_curves([sac], "eval/q_bias")
    assert steps.size == 0
    assert plots.plot_q_bias({"KDAC": [a], "SAC": [sac]}, tmp_path / "q.png").stat().st_size > 0


def test_plots_skip_what_they_cannot_use_and_say_so(tmp_path):
    good = fake_run(tmp_path / "good", {0: [1, 2, 3, 4], 1: [3, 4, 5, 6]})
    (good / "config.yaml").write_text("env: ant\n")
    short = fake_run(tmp_path / "short", {0: [2, 3, 4]})
    with open(short / "metrics.jsonl", "ab") as f:
        f.write(b'[1, 2]\n{"eval/episode_return": 1.0}\n\xff\n')
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.jsonl").write_text("")
    no_eval = tmp_path / "no_eval"
    no_eval.mkdir()
    (no_eval / "metrics.jsonl").write_text('{"env_steps": 100, "training/critic_loss": 1.0}\n')
    out = tmp_path / "plots"
    proc = subprocess.run([sys.executable, "-m", "kdac_jax.plots", "--group", f"A={good},{short}",
                           "--group", f"B={empty},{no_eval}", "--threshold", "3", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    warnings = proc.stderr.splitlines()
    log = short / "metrics.jsonl"
    for n, why in ((4, "not a JSON object with an integer env_steps"),
                   (5, "not a JSON object with an integer env_steps"), (6, "not a JSON line")):
        assert any(w.startswith(f"warning: {log} line {n} is {why}") for w in warnings), proc.stderr
    assert f"warning: {empty}: no record has eval/episode_return" in proc.stderr
    assert "warning: no eval/episode_return for B" in proc.stderr
    for name in ("learning_curves.png", "q_bias.png", "steps_to_threshold.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert plots.env_names({"A": [good, short]}) == "ant"
    assert plots.common_end_note([good, short], "eval/episode_return") == (
        "; runs cut to their common end, 300 of 400 steps")
    assert plots.common_end_note([good], "eval/episode_return") == ""


def test_steps_to_threshold_bars_use_the_seeds_that_reach_it(tmp_path, monkeypatch):
    run = fake_run(tmp_path / "a", {0: [1, 5, 9], 1: [0, 0, 2], 2: [7, 7, 7]})
    bars = {}

    def bar(self, labels, means, yerr, capsize, color):
        bars.update(labels=list(labels), means=list(means), stds=list(yerr))

    import matplotlib.axes

    monkeypatch.setattr(matplotlib.axes.Axes, "bar", bar)
    plots.plot_steps_to_threshold({"A": [run]}, 5.0, tmp_path / "s.png")
    assert bars == {"labels": ["A"], "means": [150.0], "stds": [50.0]}  # seeds at 200 and 100


def test_out_naming_a_file_is_refused_and_equal_setting_names_of_two_sweeps_stay_apart(tmp_path,
                                                                                      monkeypatch):
    run = fake_run(tmp_path / "a", {0: [1, 2, 3]})
    (tmp_path / "file").write_text("mine")
    bad = subprocess.run([sys.executable, "-m", "kdac_jax.plots", "--group", f"x={run}", "--out",
                          str(tmp_path / "file")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "is a file; it must name a folder" in bad.stderr
    assert (tmp_path / "file").read_text() == "mine"
    for sweep in ("A", "B"):
        fake_run(tmp_path / sweep / "sweep" / "eta=1", {0: [1, 2, 3]})
    seen = {}
    monkeypatch.setattr(plots, "plot_learning_curves", lambda groups, path: seen.update(groups) or path)
    monkeypatch.setattr(plots, "plot_q_bias", lambda groups, path: path)
    plots.main(["--sweep", str(tmp_path / "A"), "--sweep", str(tmp_path / "B"), "--out",
                str(tmp_path / "p")])
    assert sorted(seen) == ["A/eta=1", "B/eta=1"]


def test_a_sparse_q_bias_curve_says_where_the_rest_are(tmp_path):
    run = fake_run(tmp_path / "a", {0: [1, 2, 3, 4]})
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    for record in lines[1:3]:
        record["eval/q_bias"] = None  # no state with an exact discounted return at those
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    assert plots.sparse_note([run], "eval/q_bias") == "; at 2 of 4 evaluations, the others unmeasurable"
    assert plots.sparse_note([run], "eval/episode_return") == ""


def _refused(args, capsys) -> str:
    import pytest

    with pytest.raises(SystemExit) as stop:
        plots.main(args)
    assert stop.value.code == 2
    return capsys.readouterr().err


def test_no_curve_is_silently_dropped_and_bad_outputs_are_refused_up_front(tmp_path, capsys):
    a, b = fake_run(tmp_path / "a", {0: [1, 2, 3]}), fake_run(tmp_path / "b", {0: [4, 5, 6]})
    out = ["--out", str(tmp_path / "p")]
    assert "the label 'A' is given twice" in _refused(["--group", f"A={a}", "--group", f"A={b}", *out], capsys)
    for blank in (f"={a}", f" ={a}", f"A={a},", f"A={a},,{b}"):  # no label, or an empty DIR (the cwd)
        assert "with a label and no empty DIR" in _refused(["--group", blank, *out], capsys), blank
    fake_run(tmp_path / "s" / "sweep" / "eta=1", {0: [1, 2, 3]})
    (tmp_path / "s" / "metrics.jsonl").write_text((a / "metrics.jsonl").read_text())
    err = _refused(["--group", f"S={tmp_path / 's'}", *out], capsys)
    assert "is a sweep's run directory; plot it with --sweep" in err
    assert "the label 's/eta=1' is given twice" in _refused(
        ["--sweep", str(tmp_path / "s"), "--sweep", str(tmp_path / "s"), *out], capsys)
    assert "--threshold nan is invalid: must be a finite return" in _refused(
        ["--group", f"A={a}", "--threshold", "nan", *out], capsys)
    (a / "config.yaml").write_text("env: point_mass\n")  # a is now a run dir: its tb/ is the run's
    said = _refused(["--group", f"A={a}", "--out", str(a / "tb")], capsys)
    assert f"--out {str(a / 'tb')!r} cannot be written: it is 'tb" in said and "which no output may replace" in said
    assert not (tmp_path / "p").exists() and not (a / "tb").exists()


def test_a_read_only_out_folder_is_refused_up_front(tmp_path, capsys):
    a = fake_run(tmp_path / "a", {0: [1, 2, 3]})
    with small_filesystem(tmp_path / "ro", read_only=True) as locked:
        err = _refused(["--group", f"A={a}", "--out", str(locked / "p")], capsys)
        assert f"--out '{locked / 'p'}' cannot be written: {str(locked)!r} is not writable" in err, err
        assert "Traceback" not in err


def test_each_label_keeps_its_colour_and_the_note_stays_off_the_axes(tmp_path, monkeypatch):
    """A group with nothing to show in one figure (SAC has no Q bias) takes no other label's
    colour there; the note saying so sits below the axes, inside the figure."""
    sac = tmp_path / "sac"
    sac.mkdir()
    (sac / "metrics.jsonl").write_text('{"env_steps": 100, "eval/episode_return": 1.0}\n')
    groups = {"SAC": [sac], "KDAC": [fake_run(tmp_path / "k", {0: [1, 2, 3]})],
              "TD3": [fake_run(tmp_path / "t", {0: [2, 3, 4]})]}
    saved = []
    real_save = plots._save

    def keep(fig, path, caption=""):
        saved.append({"lines": {line.get_label().split(" ")[0]: line.get_color()
                                for ax in fig.axes for line in ax.get_lines() if line.get_label()[0] != "_"},
                      "bars": [p.get_facecolor() for ax in fig.axes for p in ax.patches],
                      "caption": caption, "texts_in_axes": [t.get_text() for t in fig.axes[0].texts]})
        return real_save(fig, path, caption)

    monkeypatch.setattr(plots, "_save", keep)
    plots.plot_learning_curves(groups, tmp_path / "l.png")
    plots.plot_q_bias(groups, tmp_path / "q.png")
    plots.plot_steps_to_threshold(groups, 2.0, tmp_path / "s.png")
    curves, q_bias, bars = saved
    assert curves["lines"] == {"SAC": "C0", "KDAC": "C1", "TD3": "C2"}
    assert q_bias["lines"] == {"KDAC": "C1", "TD3": "C2"}
    import matplotlib.colors

    assert [matplotlib.colors.to_hex(c) for c in bars["bars"]] == [
        matplotlib.colors.to_hex(f"C{i}") for i in range(3)]
    assert curves["caption"] == "" and q_bias["caption"].startswith("no eval/q_bias for SAC: ")
    assert q_bias["texts_in_axes"] == []
    # where _save puts a caption: below the axes (legend included), inside the figure
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([0, 1], [0, 1], label="x" * 40)
    ax.legend()
    real_save(fig, tmp_path / "n.png", caption="a long note " * 30)
    note, axes = fig.texts[0].get_window_extent(), ax.get_window_extent()
    assert note.y1 <= axes.y0 and note.x0 >= 0 and note.x1 <= fig.bbox.x1 and note.y0 >= 0
