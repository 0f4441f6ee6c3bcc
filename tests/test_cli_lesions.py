"""`cte-jax simulate --scenario/--lesions` and `cte-jax sweep` on the built-in network.

Coarse runs (Δt = T/8192, the convergence cap at 2 periods): what is checked is the
plumbing — outputs keyed by the base network, the lesion table in input order, FFR
from the run's own pressures, the sweep as one compiled batch, one-line errors — the
physics is checked in test_lesion_solver.py and test_case_a_reference.py.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import error_lines

from cte_jax.case_model import default_lesions
from cte_jax.cli import main
from cte_jax.default_case import default_network

COARSE = ("--dt", "0.0001", "--max-periods", "2")


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_simulate_scenario_a_builtin(capsys, tmp_path):
    out = tmp_path / "a"
    code, _, err = run_cli(capsys, "simulate", "--scenario", "a", *COARSE, "--out", str(out))
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    net = default_network()
    les = default_lesions()
    assert s["scenario"] == "a" and s["n_vessels"] == net.topology.n_vessels
    assert s["n_vessels_simulated"] == net.topology.n_vessels + sum(x.kind == "web" for x in les)
    assert [r["index"] for r in s["lesions"]] == list(range(len(les)))
    assert [r["type"] for r in s["lesions"]] == [x.kind for x in les]
    assert [r["vessel"] for r in s["lesions"]] == [net.topology.labels[x.vessel] for x in les]
    w = np.load(out / "waveforms.npz")
    assert w["p_mmHg"].shape[1:] == (3, net.topology.n_vessels)
    # FFR of a ring: its daughters' inlet over its own outlet pressure (eq. 14), read
    # back from the base-keyed waveforms the command wrote.
    p = w["p_mmHg"].mean(axis=0)
    labels = list(net.topology.labels)
    for r in s["lesions"]:
        v = labels.index(r["vessel"])
        if r["type"] == "ring":
            d = net.topology.daughters[v][0]
            assert abs(p[0, d] / p[2, v] - r["ffr"]) < 1e-9
        assert 0.0 < r["ffr"] < 1.0
    # Lesions raise the MPA pressure above the normotensive run of the same network.
    code, _, err = run_cli(capsys, "simulate", "--scenario", "normotensive", *COARSE,
                           "--out", str(tmp_path / "n"))  # fmt: skip
    assert code == 0, err
    n = json.loads((tmp_path / "n" / "summary.json").read_text())
    assert n["lesions"] == [] and s["mpa_mean_mmHg"] > n["mpa_mean_mmHg"] + 1.0


def test_scenario_option_errors(capsys, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("type,vessel,value\nring,99999,0.9\n")
    code, _, err = run_cli(capsys, "simulate", "--scenario", "a", "--lesions", str(bad))
    assert code == 1 and "99999" in err and len(error_lines(err)) == 1
    code, _, err = run_cli(capsys, "simulate", "--lesions", str(bad))
    assert code == 1 and "--scenario" in err
    code, _, err = run_cli(capsys, "sweep", "--severities", "0,1.2")
    assert code == 1 and "severities" in err


@pytest.mark.slow  # two batches on the built-in network (~1.5 min); lesion_sweep itself
# is checked in the default suite (test_lesion_solver.py)
def test_sweep_builtin_one_batch_per_kind(capsys, tmp_path):
    out = tmp_path / "sw"
    code, _, err = run_cli(capsys, "sweep", "--severities", "0,0.9", "--k-perm", "1.5,0.003",
                           *COARSE, "--out", str(out))  # fmt: skip
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    for kind, n in (("ring", 9), ("web", 11)):
        sw = s["sweeps"][kind]
        assert sw["compilations"] == 1 and sw["batch_size"] == 2 and sw["status"] == ["ok"] * 2
        rows = list(csv.DictReader(open(out / f"sweep_{kind}.csv")))
        assert len(rows) == 2 and sum(k.startswith("ffr_lesion_") for k in rows[0]) == n
        mpa = [float(r["mpa_mean_mmHg"]) for r in rows]
        ffr = np.array([[float(r[k]) for k in r if k.startswith("ffr_lesion_")] for r in rows])
        # Tighter lesions: higher MPA pressure, lower FFR everywhere.
        assert mpa[1] > mpa[0] and np.all(ffr[1] < ffr[0])
        # Severity 0 / an open web: no loss, but the default (consistent) junction keeps
        # p + ½ρu² continuous, so the static pressures of eq. 14 differ by the branches'
        # dynamic pressures (≤ 0.7 % here; static continuity, colebank2021, would make
        # them equal).
        np.testing.assert_allclose(ffr[0], 1.0, atol=0.02 if kind == "web" else 0.01)
    assert (out / "sweep.png").stat().st_size > 10_000
