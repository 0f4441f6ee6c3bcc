"""Every command's `--help` example, executed as written at reduced size.

Each example of `cte-jax COMMAND --help` runs from a scratch directory with the
options of `SMALL` appended (argparse takes the last value of an option, so these
only shrink the run: a coarse time step, one or few periods, a few treatments or
evaluations); paths in the examples (`../shared/…`, `examples/…`) are read from the
checkout. The examples that read earlier outputs (`export run/`, `report
runs/normotensive runs/stiff`) get them from the `simulate` example and from two
built-in runs. A command must exit 0 and write the outputs its help names.

Slow (30 min in all at load 7): CI runs network, tree, simulate, export and bpa (the
list in `.ci/run`); sweep, report, sensitivity, select, infer and gsa are run by
`pytest -m slow`.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SHARED

from cte_jax.cli import COMMANDS, _load

ROOT = Path(__file__).resolve().parents[1]
DT = str(0.85 / 8192)  # both networks' period is 0.85 s (T/8192, twice the reference step)
SMALL: dict[str, list[str]] = {
    "simulate": ["--max-periods", "1", "--dt", DT],
    "sweep": ["--severities", "0.5", "--k-perm", "0.1", "--max-periods", "1", "--dt", DT],
    # case d: its stiff lesion vessels need the default step (T/8192 crosses CFL 1)
    "bpa": ["--combos", "combos.csv", "--periods", "1"],
    "sensitivity": ["--periods", "1", "--samples", "32", "--mode", "fwd"],
    "select": ["--periods", "1", "--samples", "32", "--max-evaluations", "3"],
    "infer": ["--periods", "1", "--samples", "32", "--max-steps", "1"],
    "gsa": ["--n", "2", "--periods", "1"],
    "network": [],
    "tree": [],
    "export": [],
    "report": [],
}
# What each example must leave behind (relative to the scratch directory).
WRITES: dict[str, list[str]] = {
    "simulate": ["run/summary.json", "run/waveforms.npz"],
    "sweep": ["sweep/summary.json", "sweep/sweep.png"],
    "bpa": ["bpa_d/bpa_results.csv"],
    "sensitivity": ["sens/sensitivity.csv"],
    "select": ["select/selection.json"],
    "infer": ["fit/fit.csv", "fit/fit.json"],
    "gsa": ["gsa/sobol.csv", "gsa/gsa.json"],
    "network": [],
    "tree": [],
    "export": ["run.vtu", "run_vtk", "run_csv"],
    "report": ["report/metrics.csv"],
}

pytestmark = pytest.mark.slow


def _argv(name: str) -> list[str]:
    argv = shlex.split(_load(name).EXAMPLE)
    assert argv[:2] == ["cte-jax", name]
    out = [name]
    for a in argv[2:]:
        if a.startswith("../shared/"):
            a = str(SHARED / a[len("../shared/"):])
        elif a.startswith("examples/"):
            a = str(ROOT / a)
        out.append(a)
    return out + SMALL[name]


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), CTE_JAX_NO_COMPILE_CACHE="1")
    code = "from cte_jax.cli import entry; entry()"
    return subprocess.run([sys.executable, "-c", code, *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """The directory every example runs in, with the inputs the chained ones need."""
    d = tmp_path_factory.mktemp("examples")
    (d / "combos.csv").write_text("lesion_1,lesion_2,lesion_3\n0,1,2\n0,2,5\n3,4,7\n")
    return d


def _needs_shared(name: str) -> None:
    if "../shared/" in _load(name).EXAMPLE and not (SHARED / "data" / "colebank2021").is_dir():
        pytest.skip(f"the {name} example reads ../shared/data/colebank2021 (absent)")


def test_every_command_has_a_small_size():
    assert set(SMALL) == set(COMMANDS) == set(WRITES)


ORDER = ["network", "tree", "simulate", "export", "sweep", "report", "bpa", "sensitivity",
         "select", "infer", "gsa"]


@pytest.mark.parametrize("name", ORDER)
def test_help_example_runs(name, scratch):
    _needs_shared(name)
    if name == "export" and not (scratch / "run" / "summary.json").is_file():
        r = _run(_argv("simulate"), scratch)  # run on its own (e.g. with -k export)
        assert r.returncode == 0, r.stderr[-2000:]
    if name == "report":
        for sub, extra in (("normotensive", SMALL["simulate"]),  # built-in, T/8192
                           ("stiff", ["--scenario", "d", "--max-periods", "1"])):
            r = _run(["simulate", "--out", f"runs/{sub}", *extra], scratch)
            assert r.returncode == 0, r.stderr[-2000:]
    r = _run(_argv(name), scratch)
    assert r.returncode == 0, f"{shlex.join(_argv(name))}\n{r.stderr[-3000:]}"
    for rel in WRITES[name]:
        assert (scratch / rel).exists(), f"{name}: {rel} not written"
    if name in ("network", "tree"):  # --json: one JSON document on stdout
        import json

        assert json.loads(r.stdout)
