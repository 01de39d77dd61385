"""The import map of docs/DESIGN.md: every module imports only modules above it in one order
(lazy imports inside functions included), so there is no circle and no import running back up."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).parent.parent / "kdac_jax"
ORDER = ["config", "cuda_ffi", "cuda_sort", "fused_target", "losses", "networks", "replay_buffer", "host_envs", "envs", "learner", "kdac", "td3", "sac", "tqc", "sdpg", "algorithms",
         "evaluation", "sharding", "agent", "host_trainer", "mjx_trainer", "trainer", "checkpoint",
         "metrics_log", "run_dir", "records", "pacing", "runner", "api", "evaluate", "cli", "plots", "__init__"]


def imported_modules(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "kdac_jax":
                names.update(alias.name for alias in node.names)
            elif node.module.startswith("kdac_jax."):
                names.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            names.update(a.name.split(".")[1] for a in node.names if a.name.startswith("kdac_jax."))
    return names & set(ORDER)


def test_every_module_is_in_the_order():
    assert sorted(p.stem for p in PACKAGE.glob("*.py")) == sorted(ORDER)


def test_imports_only_run_downwards():
    upward = [(module, other) for module in ORDER
              for other in imported_modules(PACKAGE / f"{module}.py")
              if ORDER.index(other) >= ORDER.index(module)]
    assert upward == []


KDAC_NAMES = {"num_clipped", "q_clip", "k_start", "k_end", "k_decay", "clipped_at", "eta",
              "kl_regularization", "target_kernel", "sort_kernel", "mc_samples", "quantile_head",
              "kdac", "fused_target", "cuda_sort"}
"""Identifiers of KDAC's own math and settings (its learner module and config hold them)."""
ALGORITHM_FREE = ["learner", "evaluation", "agent", "host_trainer", "mjx_trainer", "trainer",
                  "checkpoint", "records", "pacing", "runner", "api", "evaluate", "plots"]


def identifiers(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.keyword) and node.arg:
            names.add(node.arg)
        elif isinstance(node, ast.alias):
            names.add(node.name.split(".")[-1])
    return names


def test_no_kdac_name_outside_the_kdac_learner():
    """Everything between the config and the learners uses the `Learner` interface alone, so a
    baseline trains, resumes, evaluates and plots through the same code (docs/DESIGN.md)."""
    found = {module: sorted(identifiers(PACKAGE / f"{module}.py") & KDAC_NAMES)
             for module in ALGORITHM_FREE}
    assert {m: names for m, names in found.items() if names} == {}


def test_the_algorithm_names_are_the_same_everywhere():
    """config.ALGORITHMS (names and traced fields) and algorithms.ALGORITHMS (the learners) name the
    same algorithms, each baseline has its preset, and a name outside them is refused clearly."""
    import pytest

    from kdac_jax import algorithms, config

    assert list(config.ALGORITHMS) == list(algorithms.ALGORITHMS)
    for name in config.ALGORITHMS:
        assert name == "kdac" or (config.CONFIG_DIR / "algorithms" / f"{name}.yaml").is_file(), name
    with pytest.raises(config.ConfigError, match="algorithm='redq' is invalid: must be one of kdac, ddpg"):
        config.make_config({"algorithm": "redq"})
