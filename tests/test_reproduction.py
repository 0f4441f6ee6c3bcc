"""docs/reproduce.py (the "Reproducing Colebank 2021" page) at reduced size.

The page's library numbers must be what the library computes: the generator's
normotensive mean MPA pressure is recomputed here through an independent route (the
reference input reader, `reference_model`, instead of the scenario builder) with the
same settings; the rendered page shows exactly the generator's numbers; the
authors'-solver column is read from the reference files.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "docs" / "reproduce.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_reproduction_page_small(colebank_dir, reference_dir):
    for p in (colebank_dir / "inputs" / "normotensive", colebank_dir / "lung_points.csv",
              reference_dir / "case_a"):  # fmt: skip
        if not p.exists():
            pytest.skip(f"third-party data not available: {p}")
    rep = _load()
    res = rep.compute("small", colebank_dir.parents[1], log=lambda m: None,
                      scenarios=("normotensive",))  # fmt: skip
    got = res["conventions"]["colebank2021"]["normotensive"]
    assert got["status"] == 0 and got["kl"] == pytest.approx(0.0, abs=1e-12)

    from cte_jax.inflow import Inflow
    from cte_jax.model import reference_model
    from cte_jax.solver import SolverSettings, simulate

    q = np.loadtxt(colebank_dir / "inputs" / "QIN.dat")
    model = reference_model(colebank_dir / "inputs" / "normotensive",
                            Inflow.from_samples(q[:-1], 0.85), steps_per_period=8192)  # fmt: skip
    sol = jax.jit(lambda m: simulate(m, settings=SolverSettings(steps_per_period=8192,
                                                                fixed_periods=2)))(model)  # fmt: skip
    p = np.asarray(sol.p_mmhg())[:, 1, 0]
    assert got["mpa_mean"] == pytest.approx(float(p.mean()), abs=1e-9)
    assert got["mpa_sys"] == pytest.approx(float(p.max()), abs=1e-9)

    ref = res["reference_solver"]
    summ = json.loads((reference_dir / "case_a" / "summary.json").read_text())
    assert ref["a"]["mpa_mean"] == summ["MPA_mid_p_mean_mmHg"]
    assert ref["a"]["ring_ffr_mean"] == pytest.approx(summ["ring_FFR_local_mean"], abs=1e-6)
    assert ref["normotensive"]["r_mpa"] == pytest.approx(0.466, abs=1e-3)  # docs/analysis.md

    page = rep.render(res)
    assert "Reduced-size run" in page
    assert f"| {got['mpa_mean']:.2f} |" in page.split("## Normotensive")[1].split("\n")[4]
    assert "22.5 (Results: case (a) mean MPA pressure)" not in page  # case a was not run
    assert "## Case (a)" not in page
    # the discrepancy notes quote the reference files, not typed numbers
    assert f"gives {summ['MPA_mid_p_mean_mmHg']:.2f} mmHg" in page
    assert f"({ref['normotensive']['r_rpa']:.3f} on the reference waveforms)" in page
