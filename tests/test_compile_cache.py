"""The command line's persistent compilation cache: where it lives and when it stays off."""

from __future__ import annotations

from pathlib import Path

import pytest

from cte_jax import cli


def test_cache_dir_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.compile_cache_dir() == tmp_path / "cte-jax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cli.compile_cache_dir() == Path.home() / ".cache" / "cte-jax" / "jax"


def test_tests_run_with_the_cache_off():
    # tests/conftest.py: nothing under the user's home directory
    assert cli.enable_compile_cache() is None


@pytest.mark.parametrize("value", ["1", "yes"])
def test_env_var_and_option_turn_it_off(monkeypatch, tmp_path, value):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv(cli.NO_CACHE_ENV, value)
    assert cli.enable_compile_cache() is None
    monkeypatch.delenv(cli.NO_CACHE_ENV)
    assert cli.enable_compile_cache(disabled=True) is None
    assert not (tmp_path / "cte-jax").exists()


def test_unwritable_dir_warns_once_and_runs_on(monkeypatch, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    monkeypatch.delenv(cli.NO_CACHE_ENV)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert cli.enable_compile_cache() is None
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("cte-jax: warning: compilation cache off")


def test_every_command_takes_no_compile_cache():
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in cli.COMMANDS:
        assert "--no-compile-cache" in sub.choices[name]._option_string_actions, name
