"""The import map of docs/DESIGN.md: every module imports only modules above it in one order
(lazy imports inside functions included), so there is no circle and no import running back up."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).parent.parent / "kdac_jax"
ORDER = ["files", "settings", "algorithms.kdac_settings", "algorithms.td3_settings",
         "algorithms.sac_settings", "algorithms.tqc_settings", "algorithms.sdpg_settings", "algorithms",
         "config", "kernels", "kernels.cuda_ffi", "kernels.cuda_sort", "kernels.fused_target",
         "kernels.pallas_target", "kernels.sorting_network", "losses",
         "networks", "replay_buffer", "host_envs", "envs", "learner", "algorithms.kdac",
         "algorithms.td3", "algorithms.sac", "algorithms.tqc", "algorithms.sdpg",
         "evaluation", "sharding", "agent", "host_trainer", "mjx_trainer", "trainer", "checkpoint",
         "metrics_log", "run_dir", "records", "pacing", "runner", "api", "evaluate", "cli", "plots", "__init__"]
"""Modules by their dotted name inside kdac_jax; a subpackage's own name is its __init__."""


def module_path(module: str) -> pathlib.Path:
    path = PACKAGE.joinpath(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" and len(parts) > 1 else parts)


def imported_modules(path: pathlib.Path) -> set[str]:
    """The kdac_jax modules a file imports: `from kdac_jax.a import b` is the module a.b where there
    is one, else a (the name b is defined in a)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "kdac_jax":
            base = node.module.split(".")[1:]
            for alias in node.names:
                candidate = ".".join([*base, alias.name])
                names.add(candidate if candidate in ORDER else ".".join(base))
        elif isinstance(node, ast.Import):
            names.update(".".join(a.name.split(".")[1:]) for a in node.names if a.name.startswith("kdac_jax."))
    return names & set(ORDER)


def test_every_module_is_in_the_order():
    assert sorted(module_name(p) for p in PACKAGE.rglob("*.py")) == sorted(ORDER)


def test_imports_only_run_downwards():
    upward = [(module, other) for module in ORDER
              for other in imported_modules(module_path(module))
              if ORDER.index(other) >= ORDER.index(module)]
    assert upward == []


KDAC_NAMES = {"num_clipped", "q_clip", "k_start", "k_end", "k_decay", "clipped_at", "eta",
              "kl_regularization", "target_kernel", "sort_kernel", "mc_samples", "quantile_head",
              "kdac", "fused_target", "cuda_sort", "target_mlp", "pallas_target",
              "sorting_network", "network_sort"}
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
    found = {module: sorted(identifiers(module_path(module)) & KDAC_NAMES)
             for module in ALGORITHM_FREE}
    assert {m: names for m, names in found.items() if names} == {}


def test_the_algorithm_names_are_the_same_everywhere():
    """config.ALGORITHMS (names and traced fields) and algorithms.ALGORITHMS (the learners) name the
    same algorithms, and a name outside them is refused clearly."""
    import pytest

    from kdac_jax import algorithms, config

    assert list(config.ALGORITHMS) == list(algorithms.ALGORITHMS)
    with pytest.raises(config.ConfigError, match="algorithm='no_such_algorithm' is invalid: must be one of kdac, ddpg"):
        config.make_config({"algorithm": "no_such_algorithm"})
