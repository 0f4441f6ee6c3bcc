"""Boileau et al. (2015) benchmark: cca, uta, ibif with RCR outlets against the 3D
reference (B3D_*), no worse than the benchmark's own 1D finite-volume solution (FV_*)."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax.model import Model
from cte_jax.network import Network
from cte_jax.outlets import Windkessel
from cte_jax.solver import SolverSettings, simulate

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BOILEAU = SHARED / "data" / "boileau2015"

# case: (yaml, 3D file, FV file, vessel index, period samples, block samples)
CASES = {
    "cca": ("cca/cca.yaml", "cca/cca_ref/B3D_commoncarotid.txt", "cca/cca_ref/FV_carotid.dat", 0),
    "uta": ("uta/uta.yaml", "uta/uta_ref/B3D_aortic.txt", "uta/uta_ref/FV_aortic.dat", 0),
    "ibif_aorta": ("ibif/ibif.yaml", "ibif/ibif_ref/B3D_AortaMid.txt", "ibif/ibif_ref/FV_aorta-bif.dat", 0),
    "ibif_iliac": ("ibif/ibif.yaml", "ibif/ibif_ref/B3D_IliacMid.txt", "ibif/ibif_ref/FV_iliac-bif.dat", 1),
}


def _require():
    if not BOILEAU.exists():
        pytest.skip(f"third-party data not available: {BOILEAU} (see README, 'Data')")


def rel_rms(x: np.ndarray, ref: np.ndarray) -> float:
    """RMS error over the cycle relative to the reference's range."""
    return float(np.sqrt(np.mean((x - ref) ** 2)) / (np.max(ref) - np.min(ref)))


def align(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Columns of `x` circularly shifted by the lag that best matches the flow (col 2)."""
    lags = np.arange(x.shape[0])
    err = [np.sum((np.roll(x[:, 2], k) - ref[:, 2]) ** 2) for k in lags]
    return np.roll(x, int(np.argmin(err)), axis=0)


def fv_last_cycle(fv: np.ndarray, period: float, n: int) -> np.ndarray:
    """The FV file's last whole cycle [kT, (k+1)T), resampled at the 3D sample times."""
    t = fv[:, 0]
    k = int(np.floor((t[-1] + 1e-9) / period)) - 1
    t0 = k * period
    ts = t0 + np.arange(n) * period / n
    return np.stack([np.interp(ts, t, fv[:, c]) for c in range(fv.shape[1])], axis=1)


def run_case(yaml_rel: str, points_per_cm: int = 8, steps_per_sample: int = 8):
    """Simulate one benchmark case to periodic steady state; returns (solution, meta)."""
    from cte_jax.io.openbf import read_openbf

    case = read_openbf(BOILEAU / yaml_rel)
    net0 = case.network
    topo = net0.topology
    net = Network.build(
        np.asarray(net0.length), np.asarray(net0.radius), topo.daughters,
        points_per_cm=points_per_cm, labels=topo.labels,
    )
    # The benchmark's A0 is the area at its initial (diastolic) pressure, the first
    # pressure of its 1D solution file; the Windkessel outflow pressure is 0.
    fv_first = np.loadtxt(BOILEAU / CASES[[k for k, v in CASES.items() if v[0] == yaml_rel][0]][2], max_rows=1)
    p0 = fv_first[1] * 1e4  # kPa → dyn/cm²
    wk = [case.windkessel[t] for t in net.terminals]
    out = Windkessel(
        r1=jnp.asarray([w[0] for w in wk]),
        r2=jnp.asarray([w[1] for w in wk]),
        compliance=jnp.asarray([w[2] for w in wk]),
    )
    model = Model.build(
        net, outlet=out, inflow=case.inflow, ehr=case.ehr, rho=case.rho, mu=case.mu,
        gamma_profile=case.gamma_profile, p0=p0, convention="consistent",
    )
    period = case.inflow.period
    n = int(round(period / 1e-3))  # the 3D files are sampled at 1 ms
    block = next(b for b in (25, 20, 11, 5, 1) if n % b == 0)
    s = SolverSettings(
        steps_per_period=n * steps_per_sample, samples_per_period=n, block_samples=block,
        max_periods=40, tol_mmhg2=1e-4,
    )
    return simulate(model, settings=s), model, period, n


def errors(name: str, sol, model, period: float, n: int) -> dict[str, tuple[float, float]]:
    """(ours, FV) relative RMS errors of P, Q, Δr against the 3D midpoint data."""
    yaml_rel, b3d_rel, fv_rel, v = CASES[name]
    b3d = np.loadtxt(BOILEAU / b3d_rel)[:n]
    fv = fv_last_cycle(np.loadtxt(BOILEAU / fv_rel), period, n)
    # Our samples are at (k+1)·T/n; roll by one to the 3D times k·T/n.
    p = np.roll(np.asarray(sol.p[:, 1, v]) / 1e4, 1)  # kPa
    q = np.roll(np.asarray(sol.q[:, 1, v]), 1)  # ml/s
    r = np.sqrt(np.roll(np.asarray(sol.area[:, 1, v]), 1) / np.pi)
    dr = (r - float(model.network.radius[v])) * 10.0  # mm
    ours = align(np.stack([b3d[:, 0], p, q, dr], axis=1), b3d)
    fv = align(fv[:, :4], b3d)
    out = {}
    for key, col in (("P", 1), ("Q", 2), ("dr", 3)):
        out[key] = (rel_rms(ours[:, col], b3d[:, col]), rel_rms(fv[:, col], b3d[:, col]))
    return out


KNOWN_GAP = pytest.mark.xfail(
    strict=True,
    reason="open: P and Δr errors above FV (cca P 1.0 % vs 0.7 %, Δr 1.6 % vs 1.1 %; "
    "ibif P 3.1 % vs 0.7 %, Δr 6.9 % vs 2.5 %), grid-converged; pulse pressure 10 % high "
    "in ibif — a modelling difference still to find (docs/solver.md)",
)


@pytest.mark.parametrize(
    "name", [pytest.param("cca", marks=KNOWN_GAP), "uta", pytest.param("ibif", marks=KNOWN_GAP)]
)
def test_boileau_against_3d_no_worse_than_fv(name):
    _require()
    sol, model, period, n = run_case(CASES["ibif_aorta" if name == "ibif" else name][0])
    assert int(sol.status) == 0 and bool(sol.converged)
    for sub in (["ibif_aorta", "ibif_iliac"] if name == "ibif" else [name]):
        err = errors(sub, sol, model, period, n)
        for key, (ours, fv) in err.items():
            assert ours <= fv, (sub, key, ours, fv, err)
