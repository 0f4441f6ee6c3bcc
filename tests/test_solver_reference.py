"""Reference normotensive run (Colebank et al. 2021) against `../shared/reference/`."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from cte_jax.inflow import Inflow
from cte_jax.model import reference_model
from cte_jax.solver import SolverSettings, Status, simulate

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
INPUTS = SHARED / "data" / "colebank2021" / "inputs"
REF = SHARED / "reference" / "normotensive"


@pytest.mark.slow
def test_reference_normotensive_exact_outlet():
    """Exact one-period convolution, dt = T/16384, reference convention (~3.5 min:
    ~110 s structured-tree kernel + ~40 s for 7 periods)."""
    for p in (INPUTS / "normotensive", INPUTS / "QIN.dat", REF):
        if not p.exists():
            pytest.skip(f"third-party data not available: {p} (see README, 'Data')")
    q = np.loadtxt(INPUTS / "QIN.dat")
    inflow = Inflow.from_samples(q[:-1], 0.85)  # 16385 samples on [0, T] inclusive
    model = reference_model(INPUTS / "normotensive", inflow)
    sol = jax.jit(lambda m: simulate(m, settings=SolverSettings()))(model)
    ref = np.load(REF / "all_vessels_final_period.npz")
    assert int(sol.status) == Status.OK
    assert abs(int(sol.periods) - 7) <= 1
    p = np.asarray(sol.p_mmhg())
    assert abs(p[:, 1, 0].mean() - ref["p_mmHg"][:, 1, 0].mean()) < 0.05
    for v in (0, 1, 2):
        rmse = np.sqrt(np.mean((p[:, 1, v] - ref["p_mmHg"][:, 1, v]) ** 2))
        assert rmse <= 0.1, (v, rmse)
    qm = np.asarray(sol.q)[:, 1]
    qr = ref["q_mls"][:, 1]
    for v in (1, 2):
        assert abs(qm[:, v].mean() / qm[:, 0].mean() - qr[:, v].mean() / qr[:, 0].mean()) < 0.005
    term = list(model.network.terminals)
    qt = np.asarray(sol.q)[:, 2, term].mean(0)
    qrt = ref["q_mls"][:, 2, term].mean(0)
    assert np.linalg.norm(qt - qrt) / np.linalg.norm(qrt) <= 0.02
