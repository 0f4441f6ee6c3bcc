"""Wall shear stress (eq. 6), VTK/CSV export round trips and the analysis figures."""

from __future__ import annotations

import csv
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import Network, NetworkError
from cte_jax import export as E
from cte_jax.analysis import shear as S
from cte_jax.analysis import wia as W
from cte_jax.analysis.perfusion import pathway_profile
from cte_jax.units import MMHG, MU_BLOOD, PERIOD, RHO_BLOOD

# ------------------------------------------------------------------ wall shear stress


def test_boundary_layer_thickness_value():
    # δ = √(νT/2π), ν = μ/ρ = 0.0303 cm²/s, T = 0.85 s → 0.0641 cm (DESIGN.md §3)
    assert S.boundary_layer_thickness() == pytest.approx(0.0641, abs=5e-5)
    nu = MU_BLOOD / RHO_BLOOD
    assert S.boundary_layer_thickness() == pytest.approx(math.sqrt(nu * PERIOD / (2 * math.pi)))


def test_wss_eq6_profile_and_poiseuille_units():
    """τ = −μ ∂u/∂r at the wall of the eq. 5 profile = μ ū/δ, in dyn/cm²."""
    r, q = 1.28, 100.0  # cm, ml/s: an MPA-like vessel
    area = math.pi * r**2
    ubar = q / area
    delta = S.boundary_layer_thickness()

    # eq. 5: flat core, linear boundary layer; differentiate it numerically at r = R
    def profile(x):
        return jnp.where(x <= r - delta, ubar, ubar * (r - x) / delta)

    dudr = jax.grad(profile)(r - 1e-9)
    tau = float(S.wall_shear_stress(q, area))
    assert tau == pytest.approx(-MU_BLOOD * float(dudr), rel=1e-12)
    assert tau == pytest.approx(0.032 * 19.4286 / 0.0641, rel=2e-3)  # ≈ 9.7 dyn/cm² ≈ 0.97 Pa
    # a parabolic (Poiseuille) profile has wall gradient 4ū/R: eq. 6 with δ = R/4 gives the
    # Poiseuille wall shear stress 4 μ Q / (π R³) — the same units and magnitude chain
    pois = 4 * MU_BLOOD * q / (math.pi * r**3)
    assert float(S.wall_shear_stress(q, area, delta=r / 4)) == pytest.approx(pois, rel=1e-12)
    # the sign follows the flow, and it scales as 1/δ
    assert float(S.wall_shear_stress(-q, area)) == pytest.approx(-tau)
    assert float(S.wall_shear_stress(q, area, mu=0.064)) == pytest.approx(
        2 * tau / math.sqrt(2), rel=1e-12
    )


def test_mean_wss_shapes_and_grad():
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.uniform(0, 10, (64, 3, 5)))
    a = jnp.asarray(rng.uniform(0.1, 1.0, (64, 3, 5)))
    per_loc, per_vessel = S.mean_wall_shear_stress(q, a)
    assert per_loc.shape == (3, 5) and per_vessel.shape == (5,)
    np.testing.assert_allclose(per_vessel, np.mean(S.wall_shear_stress(q, a), axis=(0, 1)))
    g = jax.grad(lambda s: jnp.sum(S.mean_wall_shear_stress(s * q, a)[1]))(1.0)
    np.testing.assert_allclose(g, jnp.sum(per_vessel), rtol=1e-12)


# ------------------------------------------------------------------ export


def y_network():
    lines = [
        np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]),
        np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.5], [1.0, 0.0, 3.0], [1.5, 0.0, 3.5]]),
        np.array([[0.0, 0.0, 2.0], [-1.0, 0.0, 3.0]]),
    ]
    return Network.build(
        [2.0, 2.12, 1.41],
        [0.5, 0.3, 0.3],
        [(1, 2), (), ()],
        proximal=np.stack([c[0] for c in lines]),
        distal=np.stack([c[-1] for c in lines]),
        centerlines=lines,
    )


@pytest.mark.parametrize("ext", [".vtu", ".vtk"])
def test_vtk_round_trip(tmp_path, ext):
    import meshio

    net = y_network()
    loc = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])  # [3 locations, V]
    mean_p = np.array([12.5, 11.0, 10.0])
    path = E.write_vtk(
        tmp_path / f"net{ext}",
        net,
        cell_data={"p_mean_mmHg": mean_p},
        point_data={"q_mls": loc},
        scale=10.0,
    )
    m = meshio.read(path)
    pts, segs, pv, ps, sv = E.network_lines(net, scale=10.0)
    np.testing.assert_allclose(m.points, pts, rtol=1e-12)
    assert pts.shape == (9, 3) and segs.shape == (6, 2)
    assert [b.type for b in m.cells] == ["line"]
    np.testing.assert_array_equal(m.cells[0].data, segs)
    np.testing.assert_array_equal(m.cell_data["vessel"][0], [0, 0, 1, 1, 1, 2])
    np.testing.assert_array_equal(m.cell_data["terminal"][0], [0, 0, 1, 1, 1, 1])
    np.testing.assert_allclose(m.cell_data["p_mean_mmHg"][0], mean_p[sv])
    # point data: location values at s = 0, ½, 1 and linear in arc length between
    q = m.point_data["q_mls"]
    np.testing.assert_allclose(m.point_data["s"], ps, rtol=1e-12)
    np.testing.assert_allclose(q[:3], [1.0, 4.0, 7.0])  # vessel 0 at s = 0, ½, 1
    np.testing.assert_allclose(q[3:7], [2.0, 4.0, 6.0, 8.0])  # vessel 1 at s = 0, ⅓, ⅔, 1
    np.testing.assert_allclose(q[7:], [3.0, 9.0])
    with pytest.raises(ValueError, match="point data"):
        E.write_vtk(tmp_path / "bad.vtu", net, point_data={"x": np.ones((2, 3))})
    assert not (tmp_path / "bad.vtu").exists()


def test_vtk_series_and_csv(tmp_path):
    import meshio

    net = y_network()
    rng = np.random.default_rng(1)
    T = 8
    t = np.arange(1, T + 1) * PERIOD / T
    p = rng.uniform(5, 25, (T, 3, 3)) * MMHG
    q = rng.uniform(0, 50, (T, 3, 3))
    a = rng.uniform(0.2, 1.0, (T, 3, 3))
    index = E.write_vtk_series(tmp_path / "series", net, t, p, q, a, stride=2)
    meta = json.loads(index.read_text())
    assert [f["time"] for f in meta["files"]] == pytest.approx(t[::2].tolist())
    m = meshio.read(index.parent / meta["files"][1]["name"])  # sample k = 2
    np.testing.assert_allclose(m.point_data["p_mmHg"][:3], p[2, :, 0] / MMHG, rtol=1e-12)
    wss = np.asarray(S.wall_shear_stress(q[2, :, 0], a[2, :, 0]))
    np.testing.assert_allclose(m.point_data["wss_dyn_cm2"][:3], wss, rtol=1e-12)

    path = E.write_waveforms_csv(tmp_path / "w.csv", net, t, p, q, a)
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == T * 3 * 3
    r = next(
        x
        for x in rows
        if x["vessel"] == "2"
        and x["location"] == "outlet"
        and float(x["t_s"]) == pytest.approx(t[5])
    )
    assert float(r["p_mmHg"]) == p[5, 2, 2] / MMHG
    assert float(r["q_mls"]) == q[5, 2, 2] and float(r["A_cm2"]) == a[5, 2, 2]
    with pytest.raises(ValueError, match="waveforms"):
        E.write_waveforms_csv(tmp_path / "x.csv", net, t, p[:, :2], q, a)

    vpath = E.write_vessel_csv(tmp_path / "v.csv", net, {"wss_mean_dyn_cm2": np.array([1.0, 2, 3])})
    with vpath.open() as fh:
        vrows = list(csv.DictReader(fh))
    assert [int(x["terminal"]) for x in vrows] == [0, 1, 1]
    assert float(vrows[2]["wss_mean_dyn_cm2"]) == 3.0


def test_export_needs_geometry(tmp_path):
    net = Network.build([1.0, 1.0, 1.0], [0.5, 0.3, 0.3], [(1, 2), (), ()])
    with pytest.raises(NetworkError, match="3D"):
        E.write_vtk(tmp_path / "n.vtu", net)


# ------------------------------------------------------------------ figures


def test_figures_build():
    from matplotlib.figure import Figure

    from cte_jax import plots_analysis as PA

    n = 128
    t = np.arange(1, n + 1) * PERIOD / n
    a0, ehr = np.pi, 6.4e4
    p = (10 + 8 * np.sin(2 * np.pi * t / PERIOD) ** 2) * MMHG
    q = 100 * np.sin(np.pi * t / PERIOD) ** 4
    area = np.full(n, a0)
    waves = {v: W.wave_intensity_analysis(p, q, area, a0, ehr) for v in ("MPA", "LPA", "RPA")}
    fig = PA.plot_wia(t, waves, compare=waves)
    assert isinstance(fig, Figure) and len(fig.axes) == 3

    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 1, (200, 3))
    maps = {"normotensive": rng.uniform(0, 0.05, 200), "case a": rng.uniform(0, 0.1, 200)}
    grid = np.linspace(0, 0.2, 50)
    fig = PA.plot_perfusion_maps(
        pts, maps, grid=grid, pdfs={k: np.ones(50) for k in maps}, kl={"case a": 0.83}
    )
    assert len([ax for ax in fig.axes if ax.name == "3d"]) == 2

    sc = {
        k: {"p": np.stack([p, p], 1), "q": np.stack([q, q], 1), "wss": np.stack([q, q], 1)}
        for k in ("normotensive", "case a")
    }
    fig = PA.plot_pressure_flow_wss(t, sc, vessel_labels=["MPA", "LPA"])
    assert len(fig.axes) == 6

    prof = pathway_profile((0, 1), jnp.ones((3, 3)) * MMHG, jnp.ones((3, 3)), jnp.ones(3))
    fig = PA.plot_pathway({"normotensive": prof})
    assert len(fig.axes) == 2
    fig.savefig(__import__("io").BytesIO(), format="png")
