"""`select_lesions(..., devices=…)` and `cte-jax select --cpu-devices`: independent
evaluations one per device give the selection of the one-device run.

Both run in a child process: the CPU must be split into two JAX devices before JAX
starts (`jax_num_cpu_devices`), and this test process has one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

ANALYTIC = """
import json
import jax
jax.config.update("jax_num_cpu_devices", 2)
import jax.numpy as jnp
import numpy as np
import cte_jax  # noqa: F401
from cte_jax.treatment.select import exhaustive_search, select_lesions
from cte_jax.treatment.select import _oracle

n, k = 9, 3
rng = np.random.default_rng(3)
M = rng.normal(size=(n, n))
A, b = jnp.asarray(M @ M.T / n), jnp.asarray(rng.normal(size=n))

def J(w):  # smooth and not convex: the relaxation does not land on a vertex
    return 0.5 * w @ A @ w + b @ w + 0.3 * jnp.sum(jnp.sin(3.0 * w))

calls = []
orig = _oracle._Sharded.__call__
def counted(self, rows):
    calls.append(len(rows))
    return orig(self, rows)
_oracle._Sharded.__call__ = counted

one = select_lesions(J, k, n)
n_one = len(calls)
two = select_lesions(J, k, n, devices=jax.devices())
exh = exhaustive_search(J, k, n)
vertex = lambda T: jnp.asarray(np.isin(np.arange(n), T), dtype=float)
print(json.dumps({
    "devices": len(jax.devices()), "sharded_calls_one": n_one, "rows": calls,
    "one": [list(one.indices), one.objective, one.n_gradient_evals],
    "two": [list(two.indices), two.objective, two.n_gradient_evals],
    "exh": [list(exh.indices), exh.objective],
    "traj_one": [s.objective for s in one.trajectory],
    "traj_two": [s.objective for s in two.trajectory],
    "cand_err": max(abs(c.objective - float(J(vertex(c.indices)))) for c in two.candidates),
}))
"""


def _child(code: str, *argv: str, timeout: float = 600) -> str:
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_two_devices_select_what_one_selects():
    """On a smooth non-convex J of 9 weights (k = 3): the same relaxation trajectory,
    the same chosen set (the exhaustive optimum) and value, every candidate's value
    equal to J at its vertex, and the evaluations went through the 2-device program
    (with more than one row per call where the algorithm had independent ones)."""
    r = json.loads(_child(ANALYTIC).strip().splitlines()[-1])
    assert r["devices"] == 2
    assert r["sharded_calls_one"] == 0  # no devices: the one-device code path
    assert r["one"][:2] == r["exh"] == r["two"][:2]
    assert r["traj_one"] == pytest.approx(r["traj_two"], rel=1e-12, abs=1e-12)
    assert r["cand_err"] < 1e-12
    assert r["rows"] and max(r["rows"]) == 2  # pairs: the drops of a swap round, batches


CLI = """
import sys
sys.path.insert(0, {tests!r})
from cte_jax.commands import sweep

def small(args):  # imported here: the test modules make arrays, which starts JAX
    from test_lesion_solver import pulse_inflow, small_network
    from test_science_cli import SMALL_LESIONS
    return small_network(), SMALL_LESIONS, pulse_inflow(), "consistent"

sweep._base = small
from cte_jax.cli import entry
entry(sys.argv[1:])
"""


@pytest.mark.slow  # two small selections with their compilations: ~2 min on 2 cores
def test_select_cli_on_two_cpu_devices_equals_one(tmp_path):
    """`cte-jax select --cpu-devices 2` (the default on 2 cores) against `--cpu-devices 1`
    on the small 9-vessel case d: the same lesions, J to round-off, the device count in
    selection.json."""
    code = CLI.format(tests=str(TESTS))
    out = {}
    for n in (1, 2):
        out[n] = tmp_path / f"d{n}"
        _child(code, "select", "--scenario", "d", "--k", "2", "--periods", "2", "--dt",
               str(0.85 / 8192), "--samples", "32", "--cpu-devices", str(n),
               "--no-compile-cache", "--out", str(out[n]))  # fmt: skip
    one, two = (json.loads((out[n] / "selection.json").read_text()) for n in (1, 2))
    assert one["n_devices"] == 1 and two["n_devices"] == 2
    assert one["indices"] == two["indices"]
    assert two["objective"] == pytest.approx(one["objective"], rel=1e-11)
