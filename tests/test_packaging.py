"""A non-editable install carries the presets: `pip install .` runs halfcheetah with the paper's eta."""

import os
import pathlib
import subprocess
import sys

import pytest

from kdac_jax import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_non_editable_install_finds_the_presets(tmp_path):
    target = tmp_path / "site"
    build = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                            "--no-build-isolation", "--no-index", "--target", str(target),
                            str(ROOT)], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-2000:]
    assert (target / "kdac_jax" / "configs" / "halfcheetah.yaml").is_file()
    probe = ("import kdac_jax, kdac_jax.config as c; "
             "print(kdac_jax.__file__); print(c.make_config({'env': 'halfcheetah'}).eta)")
    env = {**os.environ, "PYTHONPATH": str(target)}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    module_file, eta = out.stdout.split()[-2:]
    assert module_file.startswith(str(target)), module_file  # the installed copy, not the checkout
    assert float(eta) == 0.5


def test_a_missing_preset_of_a_preset_env_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr(config_lib, "CONFIG_DIR", tmp_path)
    with pytest.raises(config_lib.ConfigError, match="env='halfcheetah': its preset .* is missing"):
        config_lib.make_config({"env": "halfcheetah"})
    # an env with no preset of its own runs with the defaults
    assert config_lib.make_config({"env": "hopper"}).eta == config_lib.RunConfig.eta


def test_extras_name_what_the_readme_tells_users_to_install():
    import tomllib

    root = pathlib.Path(__file__).resolve().parent.parent
    extras = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    manual = (root / "docs" / "USAGE.md").read_text()  # the README links to it for the extras
    assert "docs/USAGE.md" in (root / "README.md").read_text()
    assert any(dep.startswith("tensorboard>=") for dep in extras["viz"])  # the viewer, not only tensorboardX
    assert any(dep.startswith("wandb>=") for dep in extras["wandb"])
    for extra in ("viz", "gym", "wandb", "notebooks", "cuda"):
        assert extra in extras and f'".[{extra}' in manual, extra
