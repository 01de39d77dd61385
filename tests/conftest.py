import collections
import contextlib
import dataclasses
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import warnings

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
SUITE_CACHE_VAR = "JAX_COMPILATION_CACHE_DIR"
SUITE_XLA_FLAGS = {"xla_backend_optimization_level": "1", "xla_cpu_use_fusion_emitters": "false"}
"""XLA settings for the CPU programs the suite compiles, most of its time being compiling tiny
programs: LLVM's -O1, which compiles in about three quarters of the default's time and runs about
as fast (a point_mass learning run: compile 8.5 -> 6.3 s, its 7k steps 1.7 -> 1.8 s; -O0 compiles
faster still but runs 2-3x slower), and XLA's older CPU fusion emitters, which compile the tiny
KDAC's init and training chunk in 5.5-5.9 s against 9.2-10.7 s (3 runs each, one core), its
chunks running as fast. Neither is a fast-math option; after 600 updates the tiny KDAC's critic is
bit for bit the same with and without the emitters' option, SAC's within 4e-5 relative (an
elementwise function rounded otherwise), and the tests compare runs made under the same options.
A flag already in XLA_FLAGS is left as it is."""


def pytest_configure(config):
    """One JAX persistent compilation cache for the whole suite, in a temporary folder made by the
    main pytest process and inherited by its xdist workers and every subprocess a test starts:
    the many tests that compile the same tiny programs compile them once (about half the suite's
    time on 2 cores). The programs and their results are the same; only compiling is skipped.
    A test that sets its own cache dir (--compilation_cache_dir) uses that one. Every program is
    kept, however fast it compiled (JAX's default skips those under 1 s: most of these).
    Under `-n N` the tests are handed out one at a time, and the tests of one `xdist_group` (those
    that share a trained run: the `mjx_run` fixture) go to one worker."""
    if getattr(config.option, "dist", "no") == "load":  # plain `-n N`
        config.option.dist = "loadgroup"
    if os.environ.get("PYTEST_XDIST_WORKER") or SUITE_CACHE_VAR in os.environ:
        return
    given = os.environ.get("XLA_FLAGS", "")
    wanted = [f"--{name}={value}" for name, value in SUITE_XLA_FLAGS.items() if name not in given]
    # one probe when XLA knows them all (the usual case), else one per flag
    added = (wanted if not wanted or xla_accepts(given, " ".join(wanted))
             else [flag for flag in wanted if xla_accepts(given, flag)])
    for flag in sorted(set(wanted) - set(added)):
        print(f"tests: this jaxlib's XLA does not know {flag}; the suite runs without it")
    os.environ["XLA_FLAGS"] = " ".join([given, *added]).strip()
    os.environ[SUITE_CACHE_VAR] = tempfile.mkdtemp(prefix="kdac-test-jax-cache-")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    config._kdac_suite_cache = os.environ[SUITE_CACHE_VAR]


def xla_accepts(given: str, flags: str) -> bool:
    """Whether this jaxlib's XLA starts with `flags` added to XLA_FLAGS: XLA aborts the process on a
    flag it does not know (a newer jaxlib dropped `xla_cpu_use_fusion_emitters`; pytest then died
    while collecting, without a message), so they are tried once in a CPU-only subprocess."""
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices('cpu')"],
                           env={**os.environ, "XLA_FLAGS": f"{given} {flags}".strip(),
                                "JAX_PLATFORMS": "cpu"}, capture_output=True)
    return probe.returncode == 0


SLOW_MODULES = {"test_mjx_smoke", "test_notebooks", "test_faults", "test_run_lifecycle",
                "test_bad_input_catalogue", "test_gym", "test_sweep", "test_seeds", "test_bench",
                "test_evaluate", "test_api", "test_checkpoint", "test_sharding", "test_packaging",
                "test_trainer", "test_wandb", "test_pacing", "test_baseline_runs"}
"""Modules that train real runs (subprocesses, MJX, notebooks): `pytest -m "not slow"` leaves them out."""


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
    # the long tests first (longest-first scheduling; measured no faster or slower on 2 workers)
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True)
def _trainers_of_this_test_only():
    """`make_train` shares the jitted functions of runs of one program shape within a process
    (`trainer.program_config`); a test's monkeypatched devices or envs must not reach the next
    test through them."""
    yield
    if "kdac_jax.trainer" in sys.modules:
        sys.modules["kdac_jax.trainer"]._shared_programs.cache_clear()


def pytest_unconfigure(config):
    made = getattr(config, "_kdac_suite_cache", None)
    if made:
        shutil.rmtree(made, ignore_errors=True)
warnings.filterwarnings("ignore", message="Some donated buffers were not usable")

from kdac_jax.config import ALGORITHMS, RunConfig, foreign_fields  # noqa: E402

TINY = dict(env="point_mass", num_envs=4, total_steps=4000, episode_length=50,
            actor_hidden=(32, 32), critic_hidden=(32, 32), num_quantiles=8, mc_samples=4,
            batch_size=32, warmup_steps=200, buffer_size=4000, update_ratio=0.5,
            log_every=200, eval_every=1000, eval_episodes=4, sort_kernel="xla")
"""The suite's tiny sizes. KDAC sorts with XLA's sort here, not the sorting network that
`sort_kernel: auto` picks on a CPU: the network's steps cost more to trace and compile than they
save in these short runs (the modules of tiny KDAC runs: 191 s against 179 s with XLA's sort, one
run each). The network is tested in tests/test_sorting_network.py and trains KDAC's cartpole
learning test (`sort_kernel="auto"`, tests/test_trainer.py)."""


class TraceCounter(collections.Counter):
    """`make_train(config, on_trace=TraceCounter())`: how often each jitted function was traced."""

    def __call__(self, name: str) -> None:
        self[name] += 1


def tiny(overrides: dict) -> dict:
    """TINY with `overrides`, less TINY's sizes that the chosen algorithm does not read (KDAC's
    Monte-Carlo samples for TD3), which its config would refuse."""
    foreign = foreign_fields(overrides.get("algorithm", RunConfig.algorithm))
    return {**{k: v for k, v in TINY.items() if k not in foreign}, **overrides}


def critic_updates(train_state):
    """Gradient steps a learner state has taken: its critic's Adam step count (every learner steps
    its critic on every gradient step)."""
    import optax

    return optax.tree_utils.tree_get(train_state.critic_opt_state, "count")


def tiny_config(**overrides) -> RunConfig:
    """Tiny sizes that compile and run in seconds on a CPU."""
    return RunConfig(**tiny(overrides)).validate()


MJX_SMOKE = dict(backend="mjx", num_envs=2, total_steps=100, warmup_steps=40, batch_size=16,
                 episode_length=30, actor_hidden=(16,), critic_hidden=(16,), num_quantiles=4,
                 mc_samples=2, update_ratio=0.5, log_every=20, eval_episodes=2, buffer_size=100)
"""The MJX smoke run's sizes: few envs, few steps, tiny nets."""


@dataclasses.dataclass(frozen=True)
class MjxRun:
    """A short real-MJX run made once per test process: three training chunks from the reset,
    checkpointed in a run dir (config.yaml, one checkpoint) that a notebook can restore."""
    config: RunConfig
    trainer: object
    traces: TraceCounter
    carry: object
    metrics: dict
    run_dir: pathlib.Path


@pytest.fixture(scope="session")
def mjx_run(tmp_path_factory):
    """`mjx_run(env)`: the env's `MjxRun`, trained by the first test of this process that asks.
    Each compile of an MJX program costs 10-40 s of CPU, so the tests that need a trained MJX
    checkpoint share this one; they are put in one xdist_group, so that they share a worker."""
    import jax

    from kdac_jax import checkpoint, runner
    from kdac_jax.trainer import make_train

    made = {}

    def run(env: str) -> MjxRun:
        if env not in made:
            config = tiny_config(env=env, output_dir=str(tmp_path_factory.mktemp("mjx")),
                                 run_name=env, **MJX_SMOKE)
            traces = TraceCounter()
            trainer = make_train(config, traces)
            carry = trainer.init(jax.random.PRNGKey(0))
            for _ in range(3):
                carry, metrics = trainer.train_chunk(carry)
            run_dir = runner.new_run_dir(config)
            saver = checkpoint.Checkpointer(run_dir, config)
            saver.save(carry)
            saver.close()
            made[env] = MjxRun(config, trainer, traces, carry, metrics, run_dir)
        return made[env]

    return run


def random_transitions(key, batch: int, obs_size: int, action_size: int):
    """A fixed random batch of transitions; every fourth one terminates."""
    import jax
    import jax.numpy as jnp

    from kdac_jax.replay_buffer import Transition

    k = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k[0], (batch, obs_size)),
                      action=jax.random.uniform(k[1], (batch, action_size), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (batch,)),
                      next_obs=jax.random.normal(k[3], (batch, obs_size)),
                      terminated=(jnp.arange(batch) % 4 == 0).astype(jnp.float32))


def cli_flags(**overrides) -> list[str]:
    """`train.py` flags for the tiny config (with overrides), progress bar off."""
    def text(value):
        if isinstance(value, bool):
            return str(value).lower()
        if isinstance(value, tuple):
            return "[" + ", ".join(map(str, value)) + "]"
        return str(value)

    values = tiny(overrides)
    return [item for name, value in values.items() for item in (f"--{name}", text(value))] + [
        "--no_progress"]


def flags_for(flags: list[str], args: list[str]) -> list[str]:
    """`flags` (of `cli_flags`) for the algorithm that `args` name with --algorithm: without the
    `--field value` pairs of fields it does not read, which its config would refuse."""
    algorithm = args[args.index("--algorithm") + 1] if "--algorithm" in args else RunConfig.algorithm
    if algorithm not in ALGORITHMS:
        return flags
    foreign = {f"--{name}" for name in foreign_fields(algorithm)}
    return [flag for i, flag in enumerate(flags) if flag not in foreign and (i == 0 or flags[i - 1] not in foreign)]


# numpy references of the paper's math (eqs. 25 and 27), shared by the loss and learner tests
def np_boltzmann(values, eta, axis):
    z = eta * values
    w = np.exp(z - z.max(axis=axis, keepdims=True))
    w /= w.sum(axis=axis, keepdims=True)
    return (w * values).sum(axis=axis)


def np_target(q_sa, q_s_mc, q_next_mc, reward, discount, eta):
    b_s = np_boltzmann(np.sort(q_s_mc, -1), eta, 1)
    b_n = np_boltzmann(np.sort(q_next_mc, -1), eta, 1)
    return np.sort(q_sa, -1) - b_s + reward[:, None] + discount[:, None] * b_n


@contextlib.contextmanager
def small_filesystem(path, size: str = "1m", read_only: bool = False):
    """A real tmpfs of `size` mounted at `path` (read-only if asked), unmounted after; the test is
    skipped with the reason where this machine allows no mount (not root, no CAP_SYS_ADMIN)."""
    import pytest

    os.makedirs(path, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {made.stderr.strip() or made.returncode}")
    try:
        yield pathlib.Path(path)
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def memory_cgroup(limit_bytes: int):
    """A real child memory cgroup of this process's own, limited to `limit_bytes` (v1 or v2):
    yields a `preexec_fn` that moves a subprocess into it; removed after. The test is skipped with
    the reason where this machine lets no cgroup be made (not root, a read-only cgroupfs)."""
    import pytest

    for line in pathlib.Path("/proc/self/cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        if controllers == "" and pathlib.Path("/sys/fs/cgroup/cgroup.controllers").is_file():
            root, limit_file = pathlib.Path("/sys/fs/cgroup"), "memory.max"
        elif "memory" in controllers.split(","):
            root, limit_file = pathlib.Path("/sys/fs/cgroup/memory"), "memory.limit_in_bytes"
        else:
            continue
        group = root / path.lstrip("/") / f"kdac-test-{os.getpid()}"
        try:
            group.mkdir()
            (group / limit_file).write_text(str(limit_bytes))
        except OSError as err:
            if group.is_dir():
                group.rmdir()
            pytest.skip(f"cannot make a memory cgroup here: {err}")
        try:
            yield lambda: (group / "cgroup.procs").write_text(str(os.getpid()))
        finally:
            group.rmdir()
        return
    pytest.skip("this process has no memory cgroup controller")
