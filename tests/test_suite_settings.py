"""The suite's own XLA settings (tests/conftest.py) never stop the suite on a jaxlib that lacks one."""

import os
import shutil
import types

import conftest


def test_an_xla_flag_this_jaxlib_does_not_know_is_left_out_with_a_line(monkeypatch, capsys):
    monkeypatch.setattr(conftest, "SUITE_XLA_FLAGS", {"xla_backend_optimization_level": "1",
                                                      "xla_kdac_no_such_flag": "1"})
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    monkeypatch.delenv(conftest.SUITE_CACHE_VAR, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    config = types.SimpleNamespace(option=types.SimpleNamespace(dist="no"))
    conftest.pytest_configure(config)
    shutil.rmtree(config._kdac_suite_cache)
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=1"
    assert "does not know --xla_kdac_no_such_flag=1" in capsys.readouterr().out


def test_xla_accepts_tells_a_known_flag_from_an_unknown_one():
    assert conftest.xla_accepts("", "--xla_backend_optimization_level=1")
    assert not conftest.xla_accepts("", "--xla_kdac_no_such_flag=1")
