"""Every example notebook (jupytext percent-format `examples/*.py`) runs top to bottom.

Each runs as a script at reduced size (`CTE_JAX_EXAMPLE_SIZE=small`: coarse Δt, few
periods, small batches) with its figures written to a temporary directory; any error
fails the test. The notebooks assert their own results where they have one (02: case a
against the authors' solver once converged, Fig. 2 monotonicity; 03: the batch of
treatments against one treated run; 06: every convention item switched = the
`colebank2021` result). A notebook that needs third-party data it cannot find prints
a line starting with `SKIP_MARKER` and exits 0: the test then skips with that line.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("[0-9][0-9]_*.py"))
UNCERTAIN = next(p for p in EXAMPLES if p.stem.startswith("07_"))
"""Notebook 07 has its own test (below), which checks its outputs."""
SKIP_MARKER = "CTE_JAX_EXAMPLE_SKIP:"


def _run(path: Path, tmp_path: Path, **env_extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, CTE_JAX_EXAMPLE_SIZE="small", CTE_JAX_EXAMPLE_OUT=str(tmp_path),
               MPLBACKEND="Agg")  # fmt: skip
    env.update(env_extra)
    return subprocess.run([sys.executable, str(path)], env=env, capture_output=True,
                          text=True, timeout=1800, check=False, cwd=tmp_path)  # fmt: skip


# Each takes 1.5–6 min on a 2-core machine (reverse-mode compiles in 04 and 05, ~15
# models in 06): the slow suite, which CI runs as its second command (.ci/run).
@pytest.mark.slow
@pytest.mark.parametrize("path", [p for p in EXAMPLES if p != UNCERTAIN], ids=lambda p: p.stem)
def test_example_runs_at_small_size(path, tmp_path):
    proc = _run(path, tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    skip = [line for line in proc.stdout.splitlines() if line.startswith(SKIP_MARKER)]
    if skip:
        pytest.skip(skip[0][len(SKIP_MARKER):].strip())
    assert any(tmp_path.iterdir()) or "figures" not in path.read_text()


def test_reproduction_notebook_stops_cleanly_without_data(tmp_path):
    """02 without the third-party data: exit 0, the skip marker, nothing computed."""
    path = next(p for p in EXAMPLES if p.stem.startswith("02_"))
    out = tmp_path / "out"
    out.mkdir()
    proc = _run(path, out, CTE_JAX_SHARED=str(tmp_path / "no_such_dir"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert any(line.startswith(SKIP_MARKER) and "no_such_dir" in line
               for line in proc.stdout.splitlines()), proc.stdout  # fmt: skip
    assert not any(out.glob("colebank2021_*"))


def test_uncertain_notebook_stops_cleanly_without_data(tmp_path):
    """07 at full size without the reference network: exit 0, the skip marker, no output."""
    out = tmp_path / "out"
    out.mkdir()
    proc = _run(UNCERTAIN, out, CTE_JAX_EXAMPLE_SIZE="full",
                CTE_JAX_SHARED=str(tmp_path / "no_such_dir"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert any(line.startswith(SKIP_MARKER) and "no_such_dir" in line
               for line in proc.stdout.splitlines()), proc.stdout  # fmt: skip
    assert not any(out.iterdir())


# 4.5–6 min on the 2-core machine with another job running (NUTS 2.5–3 min: each
# leapfrog step refits the outlet trees): over the 4 min of CI's slow list, so .ci/run
# deselects it; run it with `pytest -m slow tests/test_examples.py -k uncertain`.
@pytest.mark.slow
def test_uncertain_bpa_notebook_at_small_size(tmp_path):
    """07 at small size: its files, the posterior against the θ⁰ that made the data, the
    candidates as the nominal ranking's top K, and the probabilities of the ranking."""
    import csv
    import json

    import numpy as np

    proc = _run(UNCERTAIN, tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    post, rank = tmp_path / "posterior", tmp_path / "ranking"
    for f in (post / "draws.npz", post / "draws.csv", post / "trace.png", post / "pair.png",
              post / "posterior.json", rank / "uncertain_ranking.csv",
              rank / "figures" / "uncertain_ranking.png", tmp_path / "targets_case_d_rhc.json"):
        assert f.is_file() and f.stat().st_size > 0, f
    s = json.loads((tmp_path / "nb07_summary.json").read_text())
    names = ["k3_sa[downstream]", "k3_sa[other]", "z_trm[downstream]", "z_trm[other]"]
    assert s["names"] == names
    th0, q05, q95 = (np.asarray(s[k]) for k in ("theta0", "q05", "q95"))
    # The data are the model at θ⁰ and the prior is log-uniform over θ⁰/10 … 10θ⁰, so θ⁰
    # is the posterior median in log space up to the data's pull (tiny: on this network
    # the tree parameters move the MPA data by hundredths of a σ) and the Monte Carlo
    # error of 8 draws a parameter. Every draw stays inside the prior's support.
    assert ((q05 <= th0) & (th0 <= q95)).all(), (q05, th0, q95)
    d = np.load(post / "draws.npz")
    assert [str(x) for x in d["names"]] == names and d["theta"].shape == (2, 4, 4)
    assert ((d["theta"] > th0 / 10) & (d["theta"] < th0 * 10)).all()
    # the targets file holds the model's own values with the stated sigmas
    t = json.loads((tmp_path / "targets_case_d_rhc.json").read_text())["targets"]
    for k in ("p_sys", "p_dia", "mpap"):
        assert t[k]["sigma"] == pytest.approx(np.hypot(2.0, 0.05 * t[k]["value"]), rel=1e-12)
    assert t["lpa_fraction"]["sigma"] == 0.02
    # the candidates are the nominal top 4 by mPAP, in order
    nom = np.asarray(s["nominal_mpap"])
    assert len(s["candidates"]) == 4 and (np.diff(nom) >= 0).all()
    # the ranking: 3 draws, every member OK, P(best) sums to 1, P(top 3) sums to 3
    # (4 candidates), each draw's best is a candidate and P(best) counts them
    assert s["n_draws"] == 3 and s["members_failed"] == 0
    pb, pt = np.asarray(s["p_best"]), np.asarray(s["p_top3"])
    assert pb.sum() == pytest.approx(1.0, abs=1e-12) and pt.sum() == pytest.approx(3.0, abs=1e-12)
    assert (pt >= pb).all()
    best = np.asarray(s["best_per_draw"])
    np.testing.assert_array_equal(pb, np.bincount(best, minlength=4) / 3)
    with open(rank / "uncertain_ranking.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["treatment"]) for r in rows] == s["order"]
    for r in rows:
        c = int(r["treatment"])
        assert [int(r[f"lesion_{j}"]) for j in (1, 2, 3)] == s["candidates"][c]
        assert float(r["p_best"]) == pytest.approx(pb[c], abs=1e-15)
        assert float(r["mpap_q05"]) <= float(r["mpap_median"]) <= float(r["mpap_q95"])
