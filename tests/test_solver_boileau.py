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


# The benchmark's wall (Boileau et al. 2015, Tables 2, 4, 5; from Xiao et al. 2014):
# radius R_d and wall thickness h_d at the diastolic pressure P_d, with A0 = πR_d² at
# p0 = P_d in P = p0 + β(√A − √A0), β = (4/3)√π E h_d/A0. The openBF YAML files give
# instead the radius at zero pressure, R0 = R_d − P_d/(dP/dr) with dP/dr = (4/3)E h_d/R_d²
# (checked below to 0.1 %), and a rounded h0 that does not keep dP/dr (12 % stiffer in
# ibif); the 1D FV solution's own P–Δr relation has exactly the slope (4/3)E h_d/R_d².
# Per vessel, in YAML order: (R_d cm, h_d cm).
BENCHMARK_WALL = {
    "cca": [(0.30, 0.030)],
    "uta": [(1.20, 0.120)],
    "ibif": [(0.86, 0.1032), (0.60, 0.072), (0.60, 0.072)],
}


def run_case(yaml_rel: str, points_per_cm: int = 8, steps_per_sample: int = 8):
    """Simulate one benchmark case to periodic steady state; returns (solution, model, T, n)."""
    from cte_jax.io.openbf import read_openbf

    case = read_openbf(BOILEAU / yaml_rel)
    net0 = case.network
    topo = net0.topology
    # p0 = P_d: the first pressure of the benchmark's 1D solution file (at rest, A = A0).
    fv_rel = next(v[2] for v in CASES.values() if v[0] == yaml_rel)
    p0 = np.loadtxt(BOILEAU / fv_rel, max_rows=1)[1] * 1e4  # kPa → dyn/cm²
    wall = BENCHMARK_WALL[yaml_rel.split("/")[0]]
    r_d = np.array([w[0] for w in wall])
    e_young = np.array([v.E for v in case.vessels])
    ehr = e_young * np.array([w[1] for w in wall]) / r_d
    # The YAML's R0 is the zero-pressure radius of this wall.
    r_zero = r_d - p0 / ((4.0 / 3.0) * ehr / r_d)
    np.testing.assert_allclose(np.asarray(net0.radius), r_zero, rtol=1e-3)
    net = Network.build(
        np.asarray(net0.length), r_d, topo.daughters,
        points_per_cm=points_per_cm, labels=topo.labels,
    )
    wk = [case.windkessel[t] for t in net.terminals]
    out = Windkessel(
        r1=jnp.asarray([w[0] for w in wk]),
        r2=jnp.asarray([w[1] for w in wk]),
        compliance=jnp.asarray([w[2] for w in wk]),
    )
    period = case.inflow.period
    n = int(round(period / 1e-3))  # the 3D files are sampled at 1 ms
    # 100 inlet samples per beat (11 ms apart): resampled once by a periodic spline.
    model = Model.build(
        net, outlet=out, inflow=case.inflow.resample(n), ehr=jnp.asarray(ehr), rho=case.rho,
        mu=case.mu, gamma_profile=case.gamma_profile, p0=p0, convention="consistent",
    )
    block = next(b for b in (25, 20, 11, 5, 1) if n % b == 0)
    s = SolverSettings(
        steps_per_period=n * steps_per_sample, samples_per_period=n, block_samples=block,
        max_periods=40, tol_mmhg2=1e-4,
    )
    return simulate(model, settings=s), model, period, n


def errors(name: str, sol, model, period: float, n: int) -> dict[str, tuple[float, float, float]]:
    """(ours vs 3D, FV vs 3D, ours vs FV) relative RMS errors of P, Q, Δr (3D range)."""
    yaml_rel, b3d_rel, fv_rel, v = CASES[name]
    b3d = np.loadtxt(BOILEAU / b3d_rel)[:n]
    fv = fv_last_cycle(np.loadtxt(BOILEAU / fv_rel), period, n)
    # Our samples are at (k+1)·T/n; roll by one to the 3D times k·T/n.
    p = np.roll(np.asarray(sol.p[:, 1, v]) / 1e4, 1)  # kPa
    q = np.roll(np.asarray(sol.q[:, 1, v]), 1)  # ml/s
    r = np.sqrt(np.roll(np.asarray(sol.area[:, 1, v]), 1) / np.pi)
    dr = (r - float(model.network.radius[v])) * 10.0  # mm, from R_d at P_d
    ours = align(np.stack([b3d[:, 0], p, q, dr], axis=1), b3d)
    fv = align(fv[:, :4], b3d)
    out = {}
    for key, col in (("P", 1), ("Q", 2), ("dr", 3)):
        span = np.max(b3d[:, col]) - np.min(b3d[:, col])
        out[key] = (
            rel_rms(ours[:, col], b3d[:, col]),
            rel_rms(fv[:, col], b3d[:, col]),
            float(np.sqrt(np.mean((ours[:, col] - fv[:, col]) ** 2)) / span),
        )
    return out


# Our solution and the benchmark's FV solution are the same 1D model solved by two
# schemes; where they differ from each other by ~0.1 % of the 3D range, which of the two
# is nearer the 3D data is decided at that level. Allowed: FV's error + 0.05 % of range.
SCHEME_SPREAD = 5e-4


@pytest.mark.parametrize("name", ["cca", "uta", "ibif"])
def test_boileau_against_3d_no_worse_than_fv(name):
    _require()
    sol, model, period, n = run_case(CASES["ibif_aorta" if name == "ibif" else name][0])
    assert int(sol.status) == 0 and bool(sol.converged)
    for sub in (["ibif_aorta", "ibif_iliac"] if name == "ibif" else [name]):
        err = errors(sub, sol, model, period, n)
        for key, (ours, fv, ours_fv) in err.items():
            assert ours <= fv + SCHEME_SPREAD, (sub, key, ours, fv, err)
            assert ours_fv <= 6e-3, (sub, key, ours_fv, err)
