"""Progress output of long commands: timestamped lines off a terminal, honest totals."""

from __future__ import annotations

import io
import re

from cte_jax.commands._progress import Progress

LINE = re.compile(r"^\[\s*[0-9.:]+( s)?\] cte-jax simulate: .+$")


def test_lines_are_timestamped_and_stages_are_timed():
    buf = io.StringIO()
    p = Progress("simulate", stream=buf, tty=False)
    p.stage("setup")
    p.stage("compile", "compile: the solver …")
    p.end_stage()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and all(LINE.match(x) for x in lines), lines
    assert set(p.marks) == {"setup", "compile"} and all(v >= 0 for v in p.marks.values())


def test_convergence_reports_change_against_tolerance_not_a_fraction_of_the_cap():
    buf = io.StringIO()
    p = Progress("simulate", stream=buf, tty=False)
    cb = p.convergence(cap=20, tol=1e-3)
    for k, change in enumerate([float("inf"), 0.2, 4e-4], start=1):  # the solver's order
        cb(k, change)
    cb.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3
    assert "period 1 (cap 20): first period" in lines[0]
    assert "period 2 (cap 20)" in lines[1] and "above the tolerance" in lines[1]
    assert "period 3 (cap 20)" in lines[-1] and "below the tolerance" in lines[-1]
    assert "%" not in buf.getvalue()  # never "3/21, 14 %"


def test_the_period_after_the_cap_is_named_as_the_reported_one():
    buf = io.StringIO()
    p = Progress("simulate", stream=buf, tty=False)
    cb = p.convergence(cap=1, tol=1e-3)
    cb(1, float("inf"))
    cb(2, 5.0)  # the solver runs and reports one period past the cap
    lines = buf.getvalue().splitlines()
    assert "period 1 (cap 1)" in lines[0]
    assert "period 2 (the reported period after the cap of 1)" in lines[1], lines[1]


def test_counter_throttles_lines_and_always_reports_the_end():
    buf = io.StringIO()
    p = Progress("bpa", stream=buf, tty=False, min_interval=3600.0)
    cb = p.counter(10, "treatments")
    cb(4)  # resumed from disk
    for done in range(5, 11):
        cb(done, "1 failed" if done > 8 else "")
    lines = buf.getvalue().splitlines()
    assert "4/10 treatments done before this run" in lines[0]
    # throttled: one line per interval, but the last one always comes
    assert len(lines) == 3, lines
    assert "10/10 treatments (100 %)" in lines[-1] and "1 failed" in lines[-1]


def test_quiet_prints_nothing():
    buf = io.StringIO()
    p = Progress("simulate", quiet=True, stream=buf, tty=False)
    p.stage("setup")
    p.convergence(5, 1e-3)(0, 1.0)
    p.counter(3, "x")(1)
    assert buf.getvalue() == ""
