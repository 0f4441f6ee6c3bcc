"""Reference normotensive run (Colebank et al. 2021) against `../shared/reference/`.

The reference network (226 vessels, 114 structured trees), COLEBANK2021, dt = T/16384,
convergence loop. Tolerances of the issue: MPA mid mean within 0.25 mmHg, MPA/LPA/RPA
mid pressure RMSE ≤ 0.5 mmHg, LPA/RPA flow fractions within 0.005, terminal mean flows
relative L2 ≤ 2 %, periods within ±1 of the reference's 7. Measured (fast outlet):
mean 12.577591 vs 12.577589 mmHg, RMSE ≤ 5e-5 mmHg, flow fraction to 1e-7, terminal
flows 1.2e-7, 8 periods; the tighter bounds below guard that agreement.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from cte_jax.inflow import Inflow
from cte_jax.model import reference_model
from cte_jax.outlets import TreeConvolution, TreePoles
from cte_jax.solver import SolverSettings, Status, simulate


def _run_and_compare(colebank_dir: Path, reference_dir: Path, kind: str, tight: float) -> None:
    inputs = colebank_dir / "inputs"
    ref_dir = reference_dir / "normotensive"
    for p in (inputs / "normotensive", inputs / "QIN.dat", ref_dir):
        if not p.exists():
            pytest.skip(f"third-party data not available: {p} (see README, 'Data')")
    q = np.loadtxt(inputs / "QIN.dat")
    inflow = Inflow.from_samples(q[:-1], 0.85)  # 16385 samples on [0, T] inclusive
    model = reference_model(inputs / "normotensive", inflow, outlet_kind=kind)
    assert isinstance(model.outlet, TreePoles if kind == "fast" else TreeConvolution)
    sol = jax.jit(lambda m: simulate(m, settings=SolverSettings()))(model)
    ref = np.load(ref_dir / "all_vessels_final_period.npz")
    assert int(sol.status) == Status.OK
    assert abs(int(sol.periods) - 7) <= 1
    p = np.asarray(sol.p_mmhg())
    rp = ref["p_mmHg"].astype(float)
    d_mean = abs(p[:, 1, 0].mean() - rp[:, 1, 0].mean())
    rmse = [float(np.sqrt(np.mean((p[:, 1, v] - rp[:, 1, v]) ** 2))) for v in (0, 1, 2)]
    qm = np.asarray(sol.q)[:, 1]
    qr = ref["q_mls"][:, 1].astype(float)
    d_frac = [abs(qm[:, v].mean() / qm[:, 0].mean() - qr[:, v].mean() / qr[:, 0].mean())
              for v in (1, 2)]  # fmt: skip
    term = list(model.network.terminals)
    qt = np.asarray(sol.q)[:, 2, term].mean(0)
    qrt = ref["q_mls"][:, 2, term].astype(float).mean(0)
    l2 = float(np.linalg.norm(qt - qrt) / np.linalg.norm(qrt))
    print(kind, "periods", int(sol.periods), "Δmean", d_mean, "RMSE", rmse, "Δfrac", d_frac,
          "terminal L2", l2)
    # The tolerances …
    assert d_mean < 0.25
    assert max(rmse) <= 0.5
    assert max(d_frac) < 0.005
    assert l2 <= 0.02
    # … and the agreement actually reached (regression guard).
    assert d_mean < tight and max(rmse) < tight
    assert max(d_frac) < 1e-4 and l2 < 1e-4


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_reference_normotensive_fast_outlet(colebank_dir, reference_dir):
    """Fast (pole–residue) outlet, dt = T/16384, reference convention (default suite;
    ~1–1.5 min on 2 cores: ~20 s trees and fits, ~8 s compile, 8 periods)."""
    _run_and_compare(colebank_dir, reference_dir, "fast", tight=0.01)


@pytest.mark.slow
def test_reference_normotensive_exact_outlet(colebank_dir, reference_dir):
    """Exact one-period convolution (block-FFT), dt = T/16384, reference convention
    (~1.5 min: ~15 s structured-tree kernels of the 18 distinct trees + 7 periods)."""
    _run_and_compare(colebank_dir, reference_dir, "exact", tight=0.01)
