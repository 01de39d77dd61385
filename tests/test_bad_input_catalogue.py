"""The catalogue of bad inputs: each is a one-line `error: ...` on stderr, exit code 2, no traceback,
and every file that already existed is left byte-for-byte as it was.

Every case runs through `kdac_jax.cli.main`, the function train.py calls, in the test process (a
fresh interpreter per case would spend most of its time importing jax); a few run through the real
script as well.
"""

import contextlib
import io
import pathlib
import shutil
import subprocess
import sys

import pytest

from conftest import cli_flags, flags_for
from kdac_jax import cli

ROOT = pathlib.Path(__file__).resolve().parent.parent
BASE = cli_flags(total_steps=600, episode_length=20, actor_hidden=(16,), critic_hidden=(16,),
                 num_quantiles=4, mc_samples=2, update_ratio=0.25, eval_episodes=2,
                 buffer_size=2000, checkpoint_every=200)  # test_run_lifecycle's sizes: shared programs


def run(args):
    """train.py ARGS in a fresh interpreter: (exit code, stderr)."""
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stderr


def run_in_process(args):
    """`cli.main(ARGS)` here, as train.py calls it: (exit code, stderr)."""
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        try:
            code = cli.main(list(args))
        except SystemExit as stop:  # argparse's own errors
            code = stop.code
    return code, stderr.getvalue()


def snapshot(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("good")
    code, stderr = run([*BASE, "--output_dir", str(out), "--run_name", "run"])
    assert code == 0, stderr
    return out / "run"


def corrupt(run_dir: pathlib.Path, how: str, newest_only: bool = False):
    """Zeroes or halves the state files of every checkpoint (or of the newest one)."""
    steps = sorted((p for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()),
                   key=lambda p: int(p.name))
    for step in steps[-1:] if newest_only else steps:
        for path in (step / "state").rglob("*"):
            if path.is_file() and path.stat().st_size > 16:
                data = path.read_bytes()
                path.write_bytes(data[: len(data) // 2] if how == "truncate" else b"\x00" * len(data))


EXTEND = ["--total_steps", "800", "--resume"]  # a finished run's resume would be a no-op


def write(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_text(text)
    return path


def write_bytes(path: pathlib.Path, data: bytes) -> pathlib.Path:
    path.write_bytes(data)
    return path


def saved_config(folder: pathlib.Path, data: bytes) -> pathlib.Path:
    """A run dir (killed before its first checkpoint: its config.yaml and lock file) whose
    config.yaml holds `data`."""
    (folder / "odd").mkdir()
    write_bytes(folder / "odd" / "config.yaml", data)
    (folder / "odd" / ".lock").touch()
    return folder / "odd"


def bad_log_line(folder: pathlib.Path, line: bytes) -> pathlib.Path:
    """The finished run, with `line` as the second line of its metrics.jsonl."""
    log = folder / "run" / "metrics.jsonl"
    first, rest = log.read_bytes().split(b"\n", 1)
    log.write_bytes(first + b"\n" + line + b"\n" + rest)
    return folder / "run"


def user_folder(folder: pathlib.Path) -> pathlib.Path:
    """A folder of the user's own files (no run in it) where a run is asked to go."""
    (folder / "mydata" / "sub").mkdir(parents=True)
    write(folder / "mydata" / "notes.txt", "mine")
    write(folder / "mydata" / "sub" / "results.csv", "1,2,3\n")
    return folder


def user_config_folder(folder: pathlib.Path) -> pathlib.Path:
    """A folder of the user's own holding only a config.yaml of theirs: it looks like a run dir
    stopped while compiling, but has no lock file of this package's, so it is the user's."""
    (folder / "mine").mkdir()
    write(folder / "mine" / "config.yaml", "my: settings\n")
    return folder


def swapped(folder: pathlib.Path, name: str) -> pathlib.Path:
    """The finished run with its file `name` replaced by a folder, or its folder by a file."""
    path = folder / "run" / name
    if path.is_dir():
        shutil.rmtree(path)
        write(path, "")
    else:
        path.unlink()
        (path / "inner").mkdir(parents=True)
    return folder / "run"


def without_checkpoints(folder: pathlib.Path, as_file: bool) -> pathlib.Path:
    """The finished run with checkpoints/ deleted, or replaced by a file."""
    shutil.rmtree(folder / "run" / "checkpoints")
    if as_file:
        write(folder / "run" / "checkpoints", "")
    return folder / "run"


# (id, extra args or a function of the case's folder returning them, expected message)
CASES = [
    ("output_dir_holds_user_files",
     lambda d: ["--output_dir", str(user_folder(d)), "--run_name", "mydata"],
     "mydata' exists and holds files that are not a run (notes.txt, sub); nothing was changed"),
    ("output_dir_through_a_missing_folder_and_dot_dot",
     lambda d: ["--output_dir", str(user_folder(d) / "missing" / ".."), "--run_name", "mydata"],
     "mydata' exists and holds files that are not a run (notes.txt, sub); nothing was changed"),
    ("output_dir_holds_only_a_user_config", lambda d: ["--output_dir", str(user_config_folder(d)), "--run_name", "mine"],
     "mine' exists and holds files that are not a run (config.yaml); nothing was changed"),
    ("run_name_with_separator", ["--run_name", "../escape"],
     "run_name='../escape' is invalid: must be one plain folder name"),
    ("run_name_dot_dot", ["--run_name", ".."], "run_name='..' is invalid: must be one plain folder name"),
    ("compilation_cache_dir_under_a_file",
     lambda d: ["--compilation_cache_dir", str(write(d / "notes.txt", "mine\n") / "cache")],
     "notes.txt/cache' cannot be used: Not a directory; give a folder this process can write"),
    ("sweep_values_equal_in_float32", ["--sweep", "eta=0.5,0.50000001"],
     "axis eta repeats a value (values equal in float32"),
    ("eta_beyond_float32", ["--eta", "1e300"], "eta=1e+300 is invalid: must be finite in float32"),
    ("unknown_algorithm", ["--algorithm", "ppo"],
     "algorithm='ppo' is invalid: must be one of kdac, ddpg, td3, sac, tqc"),
    ("sac_with_exploration_noise", ["--algorithm", "sac", "--explore_noise", "0.1"],
     "explore_noise=0.1 is invalid: must be 0 for algorithm=sac"),
    ("resume_tb_is_a_file", lambda d: ["--resume", str(swapped(d, "tb"))],
     "tb is a file, where the run keeps its TensorBoard events folder; nothing was changed"),
    ("resume_log_is_a_folder", lambda d: ["--resume", str(swapped(d, "metrics.jsonl"))],
     "metrics.jsonl is a folder, where the run keeps its file; nothing was changed"),
    ("resume_checkpoints_replaced_by_a_file",
     lambda d: ["--resume", str(without_checkpoints(d, as_file=True))],
     "but there is no checkpoint to resume from (checkpoints is not a folder); nothing was changed"),
    ("resume_finished_run_without_checkpoints",
     lambda d: ["--resume", str(without_checkpoints(d, as_file=False))],
     "but there is no checkpoint to resume from (checkpoints/ is missing)"),
    ("unknown_env", ["--env", "antt"], "env='antt' is unknown (did you mean ant?); available: ant,"),
    ("unknown_flag", ["--etaa", "1"], "unrecognized arguments: --etaa 1 ('etaa': did you mean eta?)"),
    ("misspelt_flag", ["--num_env", "4"], "unrecognized arguments: --num_env 4 ('num_env': did you mean num_envs?)"),
    ("unknown_yaml_key", lambda d: ["--config", str(write(d / "c.yaml", "k_strat: 0.1\n"))],
     "unknown keys ['k_strat']"),
    ("invalid_yaml", lambda d: ["--config", str(write(d / "c.yaml", "eta: [1\n"))], "not valid YAML"),
    ("missing_config_file", lambda d: ["--config", str(d / "nope.yaml")], "does not exist"),
    ("wrong_type_int", ["--num_quantiles", "ten"], "num_quantiles='ten' has the wrong type: expected int"),
    ("wrong_type_float", ["--eta", "big"], "eta='big' has the wrong type: expected float"),
    ("wrong_type_list", ["--actor_hidden", "[a, b]"], "actor_hidden=('a', 'b') has the wrong type"),
    ("wrong_type_bool", ["--kl_regularization", "maybe"], "kl_regularization='maybe' has the wrong type"),
    ("zero_num_envs", ["--num_envs", "0"], "num_envs=0 is invalid: must be a positive integer"),
    ("negative_total_steps", ["--total_steps", "-1"], "total_steps=-1 is invalid"),
    ("zero_batch", ["--batch_size", "0"], "batch_size=0 is invalid"),
    ("zero_quantiles", ["--num_quantiles", "0"], "num_quantiles=0 is invalid"),
    ("k_start_below_k_end", ["--k_start", "0.01", "--k_end", "0.2"], "must be <= k_start=0.01"),
    ("k_equals_n", ["--k_start", "1.0"], "k_start=1.0 is invalid: must be in [0, 1)"),
    ("zero_eta", ["--eta", "0"], "eta=0.0 is invalid: must be > 0"),
    ("negative_eta", ["--eta", "-2"], "eta=-2.0 is invalid: must be > 0"),
    ("infinite_eta", ["--eta", ".inf"], "eta=inf is invalid: must be finite"),
    ("infinite_update_ratio", ["--update_ratio", ".inf"], "update_ratio=inf is invalid: must be finite"),
    ("steps_past_int32", ["--total_steps", "3e9"], "total_steps=3000000000 is invalid: must be <="),
    ("huber_kappa_zero_in_float32", ["--huber_kappa", "1e-50"],
     "huber_kappa=1e-50 is invalid: must be at least 1.2e-38 (smaller is 0 or subnormal"),
    ("target_smoothing_zero_in_float32", ["--target_smoothing", "1e-50"],
     "target_smoothing=1e-50 is invalid: must be at least 1.2e-38 (smaller"),
    ("eta_subnormal_in_float32", ["--eta", "1e-40"], "eta=1e-40 is invalid: must be at least 1.2e-38 (smaller"),
    ("sac_alpha_zero_in_float32", ["--algorithm", "sac", "--init_alpha", "1e-45"],
     "init_alpha=1e-45 is invalid: must be at least 1.2e-38 (smaller"),
    ("mc_noise_mean_zero_in_float32", ["--mc_noise_mean", "1e-50"],
     "mc_noise_mean=1e-50 is invalid: must be 0 or at least 1.2e-38 in magnitude"),
    ("tqc_dropping_every_atom", ["--algorithm", "tqc", "--num_quantiles", "2", "--drop_share", "0.9"],
     "drop_share=0.9 is invalid: must leave atoms in the target: round(drop_share x num_quantiles) = 2"),
    ("policy_delay_past_int32", ["--algorithm", "td3", "--policy_delay", "3000000000"],
     "policy_delay=3000000000 is invalid: must be <= 2,147,483,647 in magnitude"),
    ("episode_length_past_int32", ["--episode_length", "3000000000"],
     "episode_length=3000000000 is invalid: must be <= 2,147,483,647 in magnitude"),
    ("seed_past_int32", ["--seed", "99999999999999999999"], "seed=99999999999999999999 is invalid"),
    ("zero_mc_samples", ["--mc_samples", "0"], "mc_samples=0 is invalid"),
    ("cache_dir_is_a_file", lambda d: ["--compilation_cache_dir", str(write(d / "f", "x"))],
     "is invalid: must be a directory"),
    ("gym_unknown_task", ["--env", "gym:Nope-v0"], "not a registered gymnasium environment"),
    ("gym_mistyped_version", ["--env", "gym:HalfCheetah-v9"],
     "not a registered gymnasium environment (did you mean gym:HalfCheetah-v5?)"),
    ("batch_over_buffer", ["--batch_size", "64", "--buffer_size", "32"],
     "buffer_size=32 is invalid: must be >= batch_size=64"),
    ("batch_over_warmup", ["--batch_size", "512"], "warmup_steps=200 is invalid: must be >= batch_size=512"),
    ("fractional_updates", ["--update_ratio", "0.3"], "update_ratio=0.3 is invalid"),
    ("discount_above_one", ["--discount", "1.5"], "discount=1.5 is invalid"),
    ("replay_buffer_cannot_fit", ["--num_seeds", "16", "--buffer_size", "2000000000"],
     "buffer_size=2,000,000,000 is too large here: the replay buffers of 16 agents"),
    ("too_many_devices", ["--num_devices", "64"], "num_devices=64 is invalid: only 1 local device"),
    ("unknown_sort_kernel", ["--sort_kernel", "triton"], "sort_kernel='triton' is invalid: must be one of auto, xla, network, cuda"),
    ("cuda_sort_without_gpu", ["--sort_kernel", "cuda"], "sort_kernel='cuda' is invalid here: it runs on a CUDA GPU"),
    ("resume_missing_dir", lambda d: ["--resume", str(d / "no_such_run")], "no run there"),
    ("resume_dir_without_config", lambda d: (d.joinpath("empty").mkdir(), ["--resume", str(d / "empty")])[-1],
     "no run there (config.yaml missing)"),
    ("resume_with_bad_saved_config", lambda d: ["--resume", str(saved_config(d, b"etaa: 1\n"))],
     "has unknown keys ['etaa']"),
    ("resume_a_users_folder_with_a_config_file",
     lambda d: (d.joinpath("mine").mkdir(), write(d / "mine" / "config.yaml", "eta: 1\n"),
                write(d / "mine" / "notes.txt", "x"), ["--resume", str(d / "mine")])[-1],
     "exists and holds files that are not a run (notes.txt); nothing was changed"),
    ("resume_with_config_file", lambda d: ["--resume", str(d / "run"), "--config", "x.yaml"],
     "--config cannot be combined with --resume"),
    ("resume_incompatible", lambda d: ["--resume", str(d / "run"), "--num_quantiles", "8"],
     "cannot resume: the checkpoint was made with a different num_quantiles (4 -> 8)"),
    ("resume_changing_a_finished_warmup", lambda d: ["--resume", str(d / "run"), "--warmup_steps", "350"],
     "cannot resume: the checkpoint was made with a different warmup_steps (200 -> 350)"),
    ("resume_setting_another_algorithms_field", lambda d: ["--resume", str(d / "run"), "--init_alpha", "5"],
     "init_alpha=5.0 is invalid: it belongs to sac and tqc, and algorithm='kdac' does not read it"),
    ("resume_setting_another_algorithms_field_at_its_default",
     lambda d: ["--resume", str(d / "run"), "--init_alpha", "1.0"],
     "init_alpha=1.0 is invalid: it belongs to sac and tqc, and algorithm='kdac' does not read it"),
    ("resume_with_another_algorithm", lambda d: ["--resume", str(d / "run"), "--algorithm", "td3"],
     "--algorithm td3 cannot be given with --resume here: the run trains kdac, and an algorithm "
     "cannot change on resume"),
    ("resume_corrupt", lambda d: (corrupt(d / "run", "zero"), [*EXTEND, str(d / "run")])[-1],
     "no checkpoint can be restored: checkpoint 600 in"),
    ("resume_truncated", lambda d: (corrupt(d / "run", "truncate"), [*EXTEND, str(d / "run")])[-1],
     "no checkpoint can be restored: checkpoint 600 in"),
    ("output_dir_not_writable", lambda d: ["--output_dir", str(write(d / "f", "x") / "runs")],
     "cannot write run directory"),
    ("output_dir_holds_run", lambda d: ["--output_dir", str(d), "--run_name", "run"],
     "already holds a run"),
    ("run_name_is_a_file", lambda d: ["--output_dir", str(d), "--run_name", write(d / "f", "x").name],
     "f' is a file, not a folder; pick another --run_name"),
    ("run_name_too_long", ["--run_name", "r" * 300], "cannot write run directory"),
    ("output_path_past_the_path_limit", lambda d: ["--output_dir", str(d / "/".join(["p" * 200] * 20))],
     "bytes long, and the run's deepest files need about 161 more, past this file system's path limit"),
    ("config_is_a_directory", lambda d: ["--config", str(d)], "is a directory, not a YAML file"),
    ("config_not_utf8", lambda d: ["--config", str(write_bytes(d / "c.yaml", b"eta: \xff\n"))],
     "is not UTF-8 text (byte 5)"),
    ("config_mixed_key_types", lambda d: ["--config", str(write(d / "c.yaml", "1: 2\nfoo: 3\n"))],
     "unknown keys [1, 'foo']"),
    ("resume_empty_path", ["--resume", ""], "--resume needs a run directory"),
    ("resume_with_run_name", lambda d: ["--resume", str(d / "run"), "--run_name", "x"],
     "--run_name cannot be combined with --resume"),
    ("resume_with_output_dir", lambda d: ["--resume", str(d / "run"), "--output_dir", str(d)],
     "--output_dir cannot be combined with --resume"),
    ("resume_empty_saved_config", lambda d: ["--resume", str(saved_config(d, b""))],
     "must hold a mapping of field: value (it is empty)"),
    ("resume_list_saved_config", lambda d: ["--resume", str(saved_config(d, b"- 1\n"))],
     "must hold a mapping of field: value"),
    ("resume_non_utf8_saved_config", lambda d: ["--resume", str(saved_config(d, b"eta: \xfe\n"))],
     "is not UTF-8 text"),
    ("resume_log_with_a_list_line", lambda d: ["--resume", str(bad_log_line(d, b"[1, 2]"))],
     "metrics.jsonl' line 2 is not a JSON object with an integer env_steps"),
    ("resume_log_with_non_utf8_line", lambda d: ["--resume", str(bad_log_line(d, b"\xff"))],
     "metrics.jsonl' line 2 is not a JSON line (UnicodeDecodeError)"),
]


THROUGH_THE_SCRIPT = ["unknown_flag", "zero_eta", "resume_incompatible", "output_dir_holds_run",
                      "output_dir_holds_user_files"]


def check_refused(case, finished_run, tmp_path, launch):
    _, extra, message = case
    shutil.copytree(finished_run, tmp_path / "run")  # every case starts with a finished run beside it
    args = extra(tmp_path) if callable(extra) else extra
    before = snapshot(tmp_path)
    if "--resume" in args:
        code, stderr = launch(args)
    elif "--output_dir" in args:
        code, stderr = launch([*flags_for(BASE, args), *args])
    else:
        code, stderr = launch([*flags_for(BASE, args), "--output_dir", str(tmp_path / "new"), *args])
    assert code == 2, (code, stderr)
    assert "Traceback" not in stderr
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and message in errors[0], stderr
    assert snapshot(tmp_path) == before  # nothing written, nothing changed
    assert not (tmp_path / "new").exists() and not (tmp_path / "missing").exists()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, finished_run, tmp_path):
    check_refused(case, finished_run, tmp_path, run_in_process)


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in THROUGH_THE_SCRIPT],
                         ids=[c[0] for c in CASES if c[0] in THROUGH_THE_SCRIPT])
def test_bad_input_through_the_script(case, finished_run, tmp_path):
    check_refused(case, finished_run, tmp_path, run)


def test_catalogue_has_at_least_20_cases():
    assert len(CASES) >= 20
    assert {c[0] for c in CASES} >= set(THROUGH_THE_SCRIPT)
