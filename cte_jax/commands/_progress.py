"""Feedback during long work: stages, convergence loops and counted work on stderr.

On a terminal a tqdm bar; otherwise (a batch job, a notebook cell, redirected output)
plain timestamped lines, one per stage, period or throttled step, with an ETA where
the total is known; nothing with `--quiet`. A convergence loop is never shown as a
fraction of its cap (a run that converges after 7 of at most 20 periods is done, not
"35 %"): it reports the periods done and the last change against the tolerance.

Host-side only; callbacks from the solver arrive through `jax.debug.callback`.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, TextIO

from . import _interrupt


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 60}:{s % 60:02d}" if s >= 60 else f"{seconds:.1f} s"


def _with_close(callback: Any, state: dict[str, Any]) -> Any:
    """Give a progress callback a `close()` that ends its tqdm bar (if one was opened)."""

    def close() -> None:
        if state["bar"] is not None:
            state["bar"].close()
            state["bar"] = None

    callback.close = close
    return callback


class Progress:
    """Progress reporting of one command.

    Arguments:
        command: Name shown in each line (e.g. `"simulate"`).
        quiet: Report nothing.
        stream: Where to write (default stderr).
        tty: Force bar (True) or line (False) mode; default: whether `stream` is a
            terminal.
        min_interval: Shortest time (s) between two plain lines of counted work.
    """

    def __init__(
        self,
        command: str,
        *,
        quiet: bool = False,
        stream: TextIO | None = None,
        tty: bool | None = None,
        min_interval: float = 2.0,
    ):
        self.command = command
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.min_interval = min_interval
        self.t0 = time.perf_counter()
        self.marks: dict[str, float] = {}
        self._stage: tuple[str, float] | None = None

    # ------------------------------------------------------------------ plain lines

    def line(self, text: str, *, checkpoint: bool = True) -> None:
        """One timestamped line (elapsed time since the command started).

        Also a checkpoint: an interrupt swallowed by a callback is raised here — except
        with `checkpoint=False`, for lines written from inside a running computation
        (a `jax.debug.callback`), where an exception would not reach the command.
        """
        if checkpoint:
            _interrupt.check()
        if self.quiet:
            return
        self.stream.write(f"[{_clock(time.perf_counter() - self.t0):>7}] cte-jax "
                          f"{self.command}: {text}\n")
        self.stream.flush()

    def stage(self, name: str, text: str | None = None) -> None:
        """Start a named stage (`"setup"`, `"compile"`, `"run"`, …); the previous one
        ends and its duration is recorded in `marks`."""
        self.end_stage()
        self._stage = (name, time.perf_counter())
        self.line(text or f"{name} …")

    def end_stage(self) -> None:
        """End the current stage (its duration goes to `marks[name]`)."""
        if self._stage is not None:
            name, t = self._stage
            self.marks[name] = self.marks.get(name, 0.0) + time.perf_counter() - t
            self._stage = None

    # ------------------------------------------------------------ convergence loop

    def convergence(self, cap: int, tol: float, unit: str = "mmHg²") -> Any:
        """A callback `f(period, change)` for `SolverSettings(progress=...)`.

        `period` counts from 1 (the solver's convention); `change` is the periodic
        convergence measure (inf for the first period). Shows periods done and the
        last change against `tol`, never a fraction of `cap` (the loop usually stops
        earlier, one period after the test first passes).
        """
        state: dict[str, Any] = {"bar": None, "t": None}

        def callback(k: int, change: float) -> None:
            if self.quiet:
                return
            now = time.perf_counter()
            # the first period's time is unknown here (the run began after the compile)
            per = "" if state["t"] is None else f"; {now - state['t']:.1f} s per period"
            state["t"] = now
            if change == float("inf"):  # the first period has nothing to compare with
                how = "first period"
            else:
                below = "below" if change < tol else "above"
                how = f"change {change:.2e} {unit}, {below} the tolerance {tol:.1e}"
            # the solver runs one more period after the loop ends (converged or capped)
            # and reports that one, so k can exceed the cap by one
            where = f"cap {cap}" if k <= cap else f"the reported period after the cap of {cap}"
            text = f"period {k} ({where}): {how}{per}"
            if self.tty:
                if state["bar"] is None:
                    from tqdm import tqdm

                    state["bar"] = tqdm(total=None, unit=" period", file=self.stream,
                                        desc=f"cte-jax {self.command}", dynamic_ncols=True,
                                        bar_format="{desc}: {n} periods, {elapsed} {postfix}")
                state["bar"].update(1)
                state["bar"].set_postfix_str(f"change {change:.2e} {unit} (tol {tol:.1e})")
            else:
                self.line(text, checkpoint=False)  # called from inside the solver

        return _with_close(callback, state)

    # ------------------------------------------------------------------ counted work

    def counter(self, total: int, unit: str) -> Any:
        """A callback `f(done, note="")` for counted work (chunks, treatments, steps):
        `done` of `total` finished so far (work resumed from disk included); the ETA
        comes from the rate of this call's work."""
        # "last" starts at -inf: perf_counter's origin is arbitrary (boot on Linux), so 0
        # would silence the first lines for min_interval on a freshly started machine
        state: dict[str, Any] = {"start": None, "t0": time.perf_counter(), "last": -math.inf,
                                 "bar": None}

        def callback(done: int, note: str = "") -> None:
            _interrupt.check()
            if self.quiet:
                return
            now = time.perf_counter()
            if state["start"] is None:  # the first report: what was already done
                state["start"], state["t0"] = done, now
                if self.tty:
                    from tqdm import tqdm

                    state["bar"] = tqdm(total=total, initial=done, unit=f" {unit}",
                                        file=self.stream, desc=f"cte-jax {self.command}",
                                        dynamic_ncols=True)
                else:
                    self.line(f"{done}/{total} {unit} done before this run" if done else
                              f"0/{total} {unit}")
                return
            if self.tty:
                bar = state["bar"]
                bar.update(done - bar.n)
                if note:
                    bar.set_postfix_str(note, refresh=False)
                return
            if done < total and now - state["last"] < self.min_interval:
                return
            state["last"] = now
            rate = (done - state["start"]) / max(now - state["t0"], 1e-9)
            eta = (total - done) / rate if rate > 0 else float("nan")
            extra = f", {note}" if note else ""
            self.line(f"{done}/{total} {unit} ({100.0 * done / total:.0f} %), "
                      f"ETA {_clock(eta) if eta == eta else '?'}{extra}")

        return _with_close(callback, state)


def add_quiet_argument(p: Any) -> None:
    """Register `--quiet`."""
    p.add_argument("--quiet", action="store_true",
                   help="no progress output on stderr (errors are still reported)")
