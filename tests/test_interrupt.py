"""An interrupt that Python swallows (inside a garbage-collector callback, as JAX's
`_xla_gc_callback` did in CI) still stops the command: no output appears and the
exit status is 130."""

from __future__ import annotations

import gc
import os
import signal

import pytest

from cte_jax import cli
from cte_jax.commands import _interrupt, network
from cte_jax.commands._output import atomic_output_dir
from cte_jax.commands._progress import Progress

# Python reports each dropped KeyboardInterrupt through the unraisable hook
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def _sigint_swallowed_by_gc() -> None:
    """Deliver SIGINT while a gc callback runs; Python prints "Exception ignored" and
    drops the KeyboardInterrupt, exactly as with JAX's gc callback."""

    def cb(phase, info):  # noqa: ARG001
        if phase == "start":
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between these bytecodes
                pass

    gc.callbacks.append(cb)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(cb)


def test_python_itself_drops_the_interrupt_in_a_gc_callback():
    """The premise: with Python's own handler the run would just go on."""
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    _sigint_swallowed_by_gc()  # no KeyboardInterrupt reaches this frame


def test_a_swallowed_interrupt_is_raised_at_the_next_progress_line():
    with _interrupt.installed():
        _sigint_swallowed_by_gc()
        assert _interrupt.pending() == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            Progress("x", quiet=True).line("next step")
    assert _interrupt.pending() is None  # reset once the command is over


def test_a_swallowed_interrupt_stops_the_output_swap(tmp_path):
    out = tmp_path / "run"
    with _interrupt.installed(), pytest.raises(KeyboardInterrupt):
        with atomic_output_dir(out, command="x") as tmp:
            (tmp / "result.txt").write_text("1")
            _sigint_swallowed_by_gc()
    assert list(tmp_path.iterdir()) == []


def _fake_run(install_first: bool):
    def run(args):
        if install_first:
            with atomic_output_dir(args.out, command="network") as tmp:
                (tmp / "network.yaml").write_text("x")
        _sigint_swallowed_by_gc()
        if not install_first:
            with atomic_output_dir(args.out, command="network") as tmp:
                (tmp / "network.yaml").write_text("x")
        return 0

    return run


def test_command_interrupted_before_its_output_exits_130_and_writes_nothing(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(network, "run", _fake_run(install_first=False))
    out = tmp_path / "net"
    assert cli.main(["network", "--out", str(out)]) == cli.EXIT_INTERRUPTED
    assert not out.exists() and list(tmp_path.iterdir()) == []
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == "cte-jax network: interrupted; nothing was written"


def test_command_interrupted_after_its_output_says_it_is_complete(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(network, "run", _fake_run(install_first=True))
    out = tmp_path / "net"
    assert cli.main(["network", "--out", str(out)]) == cli.EXIT_INTERRUPTED
    assert (out / "network.yaml").read_text() == "x"
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == f"cte-jax network: interrupted; {out} had already been written in full"
