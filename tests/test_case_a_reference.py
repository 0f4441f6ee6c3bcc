"""CTEPH case (a) of the reference solver against `../shared/reference/case_a/`.

Reference network (226 vessels → 237 with 9 rings shortened and 11 webs split), lesion
list `lesions.csv`, COLEBANK2021, dt = T/16384, fast structured-tree outlets,
convergence loop. Issue tolerances: MPA mid mean within 0.5 mmHg, LPA/RPA flow
fractions within 0.01, every lesion's FFR within 0.03. Measured (2-core CPU): mean
19.48541 vs 19.48534 mmHg, MPA/LPA/RPA mid RMSE ≤ 9.1e-5 mmHg, flow fractions to 6e-7,
FFR to 8.3e-6, 10 periods as the reference; ~1 min. The tighter bounds guard that.
"""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest

from cte_jax.analysis.wia import reflection_index
from cte_jax.case_model import case_model
from cte_jax.conventions import COLEBANK2021
from cte_jax.inflow import Inflow
from cte_jax.io import read_reference_network
from cte_jax.scenarios import build_case, read_lesions
from cte_jax.solver import SolverSettings, Status, simulate
from cte_jax.units import MMHG


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_reference_case_a_fast_outlet(colebank_dir, reference_dir):
    ref_dir = reference_dir / "case_a"
    for p in (colebank_dir / "inputs" / "normotensive", colebank_dir / "lesions.csv", ref_dir):
        if not p.exists():
            pytest.skip(f"third-party data not available: {p} (see README, 'Data')")
    base = read_reference_network(colebank_dir / "inputs" / "normotensive")
    case = build_case(base, "a", read_lesions(colebank_dir / "lesions.csv"))
    q = np.loadtxt(colebank_dir / "inputs" / "QIN.dat")
    cm = case_model(case, inflow=Inflow.from_samples(q[:-1], 0.85), convention=COLEBANK2021)
    sol = jax.jit(lambda m: simulate(m, settings=SolverSettings()))(cm.model)
    assert int(sol.status) == Status.OK
    assert abs(int(sol.periods) - 10) <= 1
    ref = np.load(ref_dir / "all_vessels_final_period.npz")
    p, rp = np.asarray(sol.p_mmhg()), ref["p_mmHg"].astype(float)
    d_mean = abs(p[:, 1, 0].mean() - rp[:, 1, 0].mean())
    rmse = max(float(np.sqrt(np.mean((p[:, 1, v] - rp[:, 1, v]) ** 2))) for v in (0, 1, 2))
    qm, qr = np.asarray(sol.q)[:, 1], ref["q_mls"][:, 1].astype(float)
    d_frac = max(abs(qm[:, v].mean() / qm[:, 0].mean() - qr[:, v].mean() / qr[:, 0].mean())
                 for v in (1, 2))  # fmt: skip
    rows = list(csv.DictReader(open(ref_dir / "lesions_FFR.csv")))
    table = cm.lesion_table(sol)
    assert [r["type"] for r in table] == [r["type"] for r in rows]
    assert [les.vessel + 1 for les in case.lesions] == [int(r["orig_vessel_1based"]) for r in rows]
    d_ffr = np.abs(np.asarray(cm.lesion_ffr(sol)) - [float(r["FFR_local"]) for r in rows])
    print("Δmean", d_mean, "RMSE", rmse, "Δfrac", d_frac, "ΔFFR", d_ffr.max())
    assert d_mean < 0.5 and d_frac < 0.01 and d_ffr.max() < 0.03
    assert d_mean < 1e-3 and rmse < 1e-3 and d_frac < 1e-5 and d_ffr.max() < 1e-4
    # Reflection coefficients (eq. 27, the authors' WIA definition) of the own run
    # against those of the reference waveforms (issue: within 0.03; Table 4 case a
    # prints 0.74 / 0.88 / 0.86 for a case the driver does not reproduce).
    a0, ehr = np.asarray(cm.model.network.area0)[:3], np.asarray(cm.model.ehr)[:3]
    mid = np.s_[:, 1, :3]
    r_own = np.asarray(reflection_index(p[mid] * MMHG, np.asarray(sol.q)[mid],
                                        np.asarray(sol.area)[mid], a0, ehr,
                                        convention=COLEBANK2021))  # fmt: skip
    r_ref = np.asarray(reflection_index(rp[mid] * MMHG, ref["q_mls"][mid].astype(float),
                                        ref["A_cm2"][mid].astype(float), a0, ehr,
                                        convention=COLEBANK2021))  # fmt: skip
    print("R own", r_own, "R reference waveforms", r_ref)
    np.testing.assert_allclose(r_own, r_ref, atol=0.03)
    np.testing.assert_allclose(r_ref, [0.686, 0.874, 0.843], atol=2e-3)
