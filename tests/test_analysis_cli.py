"""The analysis on the command line: `simulate` metrics and run directories, `export`, `report`.

The default tests run `cte-jax simulate` on a tiny synthetic case written to a
temporary directory in the reference text format (7 vessels, 4 structured-tree
outlets, centre-lines and lung points next to it in the Colebank 2021 layout), at
dt = T/4096. The slow test simulates the reference normotensive network and
compares its reflection coefficients with those of the reference waveforms.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from conftest import error_lines

from cte_jax import cli
from cte_jax.analysis.summary import Baseline, key_vessels, load_baseline, run_metrics
from cte_jax.analysis.wia import reflection_index
from cte_jax.commands._common import CommandError
from cte_jax.commands._rundir import load_run, schematic_network
from cte_jax.conventions import COLEBANK2021
from cte_jax.units import MMHG, MU_BLOOD, PERIOD, RHO_BLOOD

DT = 0.85 / 4096
LENGTHS = (3.0, 2.0, 2.0, 1.5, 1.5, 1.5, 1.5)
RADII = (1.0, 0.7, 0.7, 0.3, 0.3, 0.3, 0.3)


def run_cli(*argv: str) -> int:
    """`cte-jax ARGV` in process (commands not yet registered in `cli.COMMANDS` too)."""
    if argv[0] in cli.COMMANDS:
        return cli.main(list(argv))
    mod = importlib.import_module(f"cte_jax.commands.{argv[0]}")
    parser = argparse.ArgumentParser(prog=f"cte-jax {argv[0]}")
    mod.add_arguments(parser)
    args = parser.parse_args(list(argv[1:]))
    args.command = argv[0]
    try:
        return int(mod.run(args) or 0)
    except (CommandError, ValueError, OSError) as exc:
        print(f"cte-jax {argv[0]}: error: {exc}", file=sys.stderr)
        return 1


def make_case(root: Path, *, r_terminal0: float = 0.3, tissue: bool = True) -> Path:
    """A 7-vessel case in the reference text format; tissue files at `root` (= ../../)."""
    case = root / "inputs" / "tiny"
    case.mkdir(parents=True)
    r = list(RADII)
    r[3] = r_terminal0
    (case / "Dimensions.txt").write_text("".join(f"{a} {b} {b}\n" for a, b in zip(LENGTHS, r)))
    (case / "connectivity.txt").write_text("0 1 2 0\n1 3 4 0\n2 5 6 0\n")
    (case / "terminal_vessels.txt").write_text("3 4 5 6\n")
    (case / "pars.txt").write_text(
        "2500000 -15 64000 25000000 -15 800000 0.88 0.68 0 0.00075 100000 0 7 4 0 0 8 1\n"
    )
    t = np.linspace(0.0, 0.85, 341)
    q = 10.0 + 120.0 * np.where(t < 0.3, np.sin(np.pi * t / 0.3), 0.0)
    (root / "inflow.dat").write_text("".join(f"{a:.17g} {b:.17g}\n" for a, b in zip(t, q)))
    if tissue:
        top = (0.0, 0.0, 30.0)
        ends = {
            0: ((0.0, 0.0, 0.0), top),
            1: (top, (20.0, 0.0, 30.0)),
            2: (top, (-20.0, 0.0, 30.0)),
        }
        ends[3] = (ends[1][1], (30.0, 0.0, 42.0))
        ends[4] = (ends[1][1], (30.0, 0.0, 18.0))
        ends[5] = (ends[2][1], (-30.0, 0.0, 42.0))
        ends[6] = (ends[2][1], (-30.0, 0.0, 18.0))
        rows = ["vessel_0based,point_index,x_mm,y_mm,z_mm,r_mm"]
        for v, (a, b) in ends.items():
            a, b = np.asarray(a), np.asarray(b)
            for k, s in enumerate(np.linspace(0.0, 1.0, 5)):
                x = a + s * (b - a)
                rows.append(f"{v},{k},{x[0]},{x[1]},{x[2]},{10 * r[v]}")
        (root / "centerlines.csv").write_text("\n".join(rows) + "\n")
        g = np.linspace(-40.0, 40.0, 17)
        pts = [
            (x, y, z) for x in g for y in g[::4] for z in np.linspace(10.0, 50.0, 9) if abs(x) > 15
        ]
        (root / "lung_points.csv").write_text(
            "x_mm,y_mm,z_mm\n" + "".join(f"{x},{y},{z}\n" for x, y, z in pts)
        )
    return case


def simulate_case(case: Path, out: Path, *extra: str) -> dict:
    root = case.parent.parent
    code = run_cli(
        "simulate", "--network", str(case), "--inflow", str(root / "inflow.dat"),
        "--dt", repr(DT), "--out", str(out), *extra,
    )  # fmt: skip
    assert code == 0
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Three runs of the tiny case: A (with figures), B (terminal 3 narrowed, baseline A)
    and A again with baseline A."""
    base = tmp_path_factory.mktemp("analysis_cli")
    case_a = make_case(base / "a")
    case_b = make_case(base / "b", r_terminal0=0.24)
    out = {"a": base / "run_a", "b": base / "run_b", "a2": base / "run_a2"}
    simulate_case(case_a, out["a"], "--figures")
    simulate_case(case_b, out["b"], "--baseline", str(out["a"]))
    simulate_case(case_a, out["a2"], "--baseline", str(out["a"]))
    return out


# ------------------------------------------------------------------ simulate


def test_simulate_summary_and_run_directory(runs):
    s = json.loads((runs["a"] / "summary.json").read_text())
    for key in ("mpa_mean_mmHg", "reflection", "wss_mean_dyn_cm2", "terminal_flow_fractions"):
        assert key in s
    assert set(s["reflection"]) == set(s["wss_mean_dyn_cm2"]) == {"mpa", "lpa", "rpa"}
    assert s["reflection_definition"] == "reference_script"  # the reference directory's default
    assert all(0.2 < v < 1.5 for v in s["reflection"].values())
    assert sum(s["terminal_flow_fractions"].values()) == pytest.approx(1.0, abs=1e-12)
    assert list(s["terminal_flow_fractions"]) == ["3", "4", "5", "6"]
    # tissue found next to the case directory (../../lung_points.csv, ../../centerlines.csv)
    assert s["tissue"]["n_points"] == 450 and s["tissue"]["n_terminals"] == 4
    assert s["tissue"]["source"].endswith("lung_points.csv")
    assert "kl_divergence" not in s  # no baseline given
    for name in ("model.npz", "analysis.npz", "waveforms.npz", "terminals.csv",
                 "network/Dimensions.txt", "network/connectivity.txt"):  # fmt: skip
        assert (runs["a"] / name).is_file(), name
    assert sorted(s["figures"]) == ["pathway.png", "perfusion.png", "pressure_flow_wss.png",
                                    "wia.png"]  # fmt: skip
    for f in s["figures"]:
        size = (runs["a"] / "figures" / f).stat().st_size
        assert 5_000 < size < 300_000, (f, size)
    assert not (runs["b"] / "figures").exists()
    # the network written in the reference text format reads back to the simulated one
    from cte_jax.io import read_reference_network

    net = read_reference_network(runs["a"] / "network")
    np.testing.assert_array_equal(np.asarray(net.radius), RADII)
    assert net.topology.daughters[:3] == ((1, 2), (3, 4), (5, 6))


def test_reflection_and_wss_match_the_saved_waveforms(runs):
    """R and mean WSS of summary.json against the library called on the files."""
    s = json.loads((runs["b"] / "summary.json").read_text())
    w = np.load(runs["b"] / "waveforms.npz")
    m = np.load(runs["b"] / "model.npz")
    p, q, a = w["p_mmHg"][:, 1, :3], w["q_mls"][:, 1, :3], w["A_cm2"][:, 1, :3]
    r = np.asarray(
        reflection_index(p * MMHG, q, a, m["area0_cm2"][:3], m["ehr_dyn_cm2"][:3],
                         convention=COLEBANK2021)
    )  # fmt: skip
    got = [s["reflection"][k] for k in ("mpa", "lpa", "rpa")]
    np.testing.assert_allclose(got, r, rtol=1e-10)
    # Eh/r0 saved per vessel is the k^la law of pars.txt
    r0 = np.asarray(RADII)
    r0[3] = 0.24  # run B's narrowed terminal
    np.testing.assert_allclose(m["ehr_dyn_cm2"], 2.5e6 * np.exp(-15 * r0) + 6.4e4, rtol=1e-13)
    delta = np.sqrt(MU_BLOOD / RHO_BLOOD * PERIOD / (2 * np.pi))
    wss = (MU_BLOOD * q / a / delta).mean(axis=0)
    np.testing.assert_allclose([s["wss_mean_dyn_cm2"][k] for k in ("mpa", "lpa", "rpa")], wss,
                               rtol=1e-12)  # fmt: skip
    # the narrowed terminal 3 draws less flow, so LPA and RPA differ; run A is symmetric
    assert s["flow_fraction_lpa"] < 0.49
    sa = json.loads((runs["a"] / "summary.json").read_text())
    assert sa["reflection"]["lpa"] == pytest.approx(sa["reflection"]["rpa"], rel=1e-9)
    assert s["reflection"]["lpa"] != pytest.approx(s["reflection"]["rpa"], rel=1e-3)


def test_baseline_kl_zero_against_itself_positive_against_a_change(runs):
    s_self = json.loads((runs["a2"] / "summary.json").read_text())
    s_mod = json.loads((runs["b"] / "summary.json").read_text())
    assert s_self["kl_direction"] == "D(baseline || this run)"
    assert abs(s_self["kl_divergence"]) <= 1e-12
    assert s_mod["kl_divergence"] > 0.1
    # independent check: D(A||B) of the stored PDFs, by hand on the trapezoid masses
    za, zb = np.load(runs["a"] / "analysis.npz"), np.load(runs["b"] / "analysis.npz")
    x = za["pdf_grid"]
    wq = np.full(x.size, x[1] - x[0])  # trapezoid weights of the uniform grid
    wq[0] = wq[-1] = (x[1] - x[0]) / 2
    ma, mb = za["pdf"] * wq, zb["pdf"] * wq
    ma, mb = ma / ma.sum(), mb / mb.sum()
    pos = ma > 0
    kl = np.sum(ma[pos] * (np.log(ma[pos]) - np.log(np.maximum(mb[pos], 1e-30))))
    assert s_mod["kl_divergence"] == pytest.approx(kl, rel=1e-9)
    np.testing.assert_array_equal(zb["baseline_pdf"], za["pdf"])


def test_run_metrics_without_tissue_notes_and_baseline_fallback(runs):
    """Library level: no tissue → a note; with a baseline carrying tissue counts, its
    assignment is used (terminals in order) and the KL against itself is 0."""
    rd = load_run(runs["a"])
    offset = rd.convention.pressure_offset_mmhg
    sol = types.SimpleNamespace(
        t=rd.t, p=(rd.p_mmhg - offset) * MMHG, q=rd.q, area=rd.area,
        pressure_offset_mmhg=offset,
    )  # fmt: skip
    model = types.SimpleNamespace(
        network=rd.network, ehr=rd.ehr, convention=rd.convention, rho=rd.rho, mu=rd.mu,
        inflow=types.SimpleNamespace(period=rd.period),
    )  # fmt: skip
    m = run_metrics(sol, model)
    s = json.loads((runs["a"] / "summary.json").read_text())
    assert m["tissue"] is None and "no tissue" in m["perfusion_note"]
    for k in ("mpa", "lpa", "rpa"):
        assert m["reflection"][k] == pytest.approx(s["reflection"][k], rel=1e-10)
    m2 = run_metrics(sol, model, baseline=runs["a"])
    assert abs(m2["kl_divergence"]) <= 1e-12 and "baseline's tissue" in m2["kl_note"]
    b = load_baseline(runs["a"])
    m3 = run_metrics(sol, model, baseline=Baseline(terminal_flow=b.terminal_flow))
    assert m3["kl_divergence"] is None and "KL not computed" in m3["kl_note"]
    assert key_vessels(rd.network) == {"mpa": 0, "lpa": 1, "rpa": 2}


def test_a_run_written_with_the_old_flow_name_is_still_read(runs, tmp_path):
    """`waveforms.npz` called flow `q_ml_s` before 0.2; such runs load unchanged."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(runs["a"], old)
    with np.load(old / "waveforms.npz") as z:
        arrays = {("q_ml_s" if k == "q_mls" else k): z[k] for k in z.files}
    np.savez(old / "waveforms.npz", **arrays)
    np.testing.assert_array_equal(load_run(old).q, load_run(runs["a"]).q)


def test_simulate_errors_are_one_line(capsys, tmp_path, runs):
    case = make_case(tmp_path / "c", tissue=False)
    inflow = str(case.parent.parent / "inflow.dat")
    code = run_cli("simulate", "--network", str(case), "--inflow", inflow, "--figures")
    _, err = capsys.readouterr()
    assert code == 1 and "--figures needs --out" in err and err.count("\n") == 1
    code = run_cli("simulate", "--network", str(case), "--inflow", inflow,
                   "--baseline", str(tmp_path / "nope"))  # fmt: skip
    _, err = capsys.readouterr()
    assert code == 1 and "--baseline" in err and err.count("\n") == 1
    code = run_cli("simulate", "--network", str(case), "--inflow", inflow,
                   "--lung-points", str(runs["a"].parent / "a" / "lung_points.csv"))  # fmt: skip
    _, err = capsys.readouterr()
    assert code == 1 and "--centerlines" in err and len(error_lines(err)) == 1


# ------------------------------------------------------------------ export


def test_export_round_trips_through_meshio(runs, tmp_path):
    meshio = pytest.importorskip("meshio")
    vtu, series, csv_dir = tmp_path / "a.vtu", tmp_path / "series", tmp_path / "csv"
    code = run_cli("export", str(runs["a"]), "--vtk", str(vtu), "--series", str(series),
                   "--csv", str(csv_dir), "--stride", "256")  # fmt: skip
    assert code == 0
    mesh = meshio.read(vtu)
    n_pts = 5  # centre-line points per vessel
    assert mesh.points.shape == (7 * n_pts, 3)
    lines = mesh.cells_dict["line"]
    assert lines.shape == (7 * (n_pts - 1), 2)
    vessel = np.asarray(mesh.cell_data["vessel"][0])
    np.testing.assert_array_equal(vessel, np.repeat(np.arange(7), n_pts - 1))
    np.testing.assert_allclose(mesh.points[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(mesh.points[n_pts - 1], [0.0, 0.0, 3.0])  # mm → cm
    w = np.load(runs["a"] / "waveforms.npz")
    pm = np.asarray(mesh.point_data["p_mean_mmHg"])
    first = np.arange(7) * n_pts
    np.testing.assert_allclose(pm[first], w["p_mmHg"][:, 0].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(pm[first + n_pts - 1], w["p_mmHg"][:, 2].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(pm[first + n_pts // 2], w["p_mmHg"][:, 1].mean(axis=0), rtol=1e-12)
    s = json.loads((runs["a"] / "summary.json").read_text())
    seg_r = np.asarray(mesh.cell_data["reflection"][0])
    assert seg_r[0] == pytest.approx(s["reflection"]["mpa"], rel=1e-10)
    np.testing.assert_allclose(np.asarray(mesh.cell_data["radius_cm"][0])[:: n_pts - 1], RADII)
    # time series: 1024 / 256 = 4 files and a ParaView index
    index = json.loads((series / "network.vtu.series").read_text())
    assert [f["name"] for f in index["files"]] == [
        f"network_{k:05d}.vtu" for k in (0, 256, 512, 768)
    ]
    m = meshio.read(series / "network_00256.vtu")
    np.testing.assert_allclose(np.asarray(m.point_data["q_mls"])[first], w["q_mls"][256, 0],
                               rtol=1e-12)  # fmt: skip
    assert index["files"][1]["time"] == pytest.approx(float(w["t_s"][256]))
    with (csv_dir / "waveforms.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 * 7 * 3
    assert float(rows[3]["p_mmHg"]) == pytest.approx(w["p_mmHg"][0, 0, 1], rel=1e-12)
    with (csv_dir / "vessels.csv").open() as fh:
        vrows = list(csv.DictReader(fh))
    assert len(vrows) == 7 and float(vrows[0]["reflection"]) == pytest.approx(
        s["reflection"]["mpa"], rel=1e-10
    )
    # nothing temporary left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.vtu", "csv", "series"]


def test_export_without_geometry_uses_a_schematic_layout(runs, tmp_path, capsys):
    meshio = pytest.importorskip("meshio")
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(runs["b"], bare)
    with np.load(bare / "model.npz") as z:
        keep = {k: z[k] for k in z.files if not k.startswith(("centerline", "proximal", "distal"))}
    np.savez(bare / "model.npz", **keep)
    code = run_cli("export", str(bare), "--vtk", str(tmp_path / "b.vtk"))
    out, _ = capsys.readouterr()
    assert code == 0 and "schematic" in out
    mesh = meshio.read(tmp_path / "b.vtk")
    assert mesh.points.shape == (14, 3) and np.all(mesh.points[:, 2] == 0)
    net = schematic_network(load_run(bare).network)
    prox, dist = np.asarray(net.proximal), np.asarray(net.distal)
    for v, par in enumerate(net.topology.parent):
        if par >= 0:
            np.testing.assert_allclose(prox[v], dist[par])  # daughters start at the parent's end
    seg = np.linalg.norm(dist - prox, axis=1)
    np.testing.assert_allclose(seg, LENGTHS, rtol=1e-12)


def test_export_errors(capsys, tmp_path, runs):
    code = run_cli("export", str(tmp_path / "missing"), "--vtk", str(tmp_path / "x.vtu"))
    _, err = capsys.readouterr()
    assert code == 1 and "not a directory" in err and err.count("\n") == 1
    code = run_cli("export", str(runs["a"]))
    _, err = capsys.readouterr()
    assert code == 1 and "nothing to do" in err
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "summary.json").write_text("{}")
    code = run_cli("export", str(tmp_path / "half"), "--csv", str(tmp_path / "c"))
    _, err = capsys.readouterr()
    assert code == 1 and "missing waveforms.npz, model.npz" in err
    assert not (tmp_path / "c").exists()


# ------------------------------------------------------------------ report


def test_report_writes_its_files(runs, tmp_path, capsys):
    out = tmp_path / "report"
    code = run_cli("report", str(runs["a"]), str(runs["b"]), "--out", str(out),
                   "--labels", "base,narrowed", "--json")  # fmt: skip
    printed = json.loads(capsys.readouterr()[0])
    assert code == 0
    for f in ("metrics.csv", "metrics.md", "pressure_flow_wss.png", "wia.png", "perfusion.png",
              "report.json"):  # fmt: skip
        assert (out / f).is_file(), f
    for f in out.glob("*.png"):
        assert f.stat().st_size < 300_000
    with (out / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["run"] for r in rows] == ["base", "narrowed"] == [r["run"] for r in printed]
    sb = json.loads((runs["b"] / "summary.json").read_text())
    assert float(rows[1]["reflection_lpa"]) == pytest.approx(sb["reflection"]["lpa"], rel=1e-12)
    assert float(rows[0]["kl_vs_first"]) == 0.0  # the first run against itself, exactly
    # B's own baseline is A, on the same grid: the two KL columns agree
    assert float(rows[1]["kl_vs_first"]) == pytest.approx(sb["kl_divergence"], rel=1e-12)
    md = (out / "metrics.md").read_text()
    assert sum(line.startswith("| ") for line in md.splitlines()) == 3 and "narrowed" in md
    code = run_cli("report", str(runs["a"]), "--out", str(tmp_path / "r2"), "--labels", "x,y")
    assert code == 1 and "--labels gives 2 names for 1 runs" in capsys.readouterr()[1]


# ------------------------------------------------------------------ failed runs
# A failed run's arrays are the solver's frozen state at the failing step: every summary,
# table and figure built from one says it failed and draws or tabulates nothing of it
# (issue 20). The failure is forced by wrapping the solver (status NON_FINITE at a
# known step), so the tests do not depend on where a too-large dt happens to fail.


def _failing_simulate(mp: pytest.MonkeyPatch, code: int = 2, step: int = 1234) -> None:
    import equinox as eqx
    import jax.numpy as jnp

    import cte_jax.solver as solver

    real = solver.simulate
    real_stepwise = solver.compile_stepwise

    def fail(sol):
        return eqx.tree_at(lambda s: (s.status, s.stats.failed_step), sol,
                           (jnp.asarray(code, sol.status.dtype),
                            jnp.asarray(step, sol.stats.failed_step.dtype)))  # fmt: skip

    def failing(model, *, settings=None, initial=None):
        return fail(real(model, settings=settings, initial=initial))

    def failing_stepwise(model, *, settings=None, initial=None):  # `simulate`'s own loop
        run = real_stepwise(model, settings=settings, initial=initial)
        return lambda on_period=None: fail(run(on_period))

    mp.setattr(solver, "simulate", failing)
    mp.setattr(solver, "compile_stepwise", failing_stepwise)


@pytest.fixture(scope="module")
def failed_run(tmp_path_factory) -> tuple[Path, int, str]:
    """(run dir, exit code, stderr) of `simulate --figures` of the tiny case, forced to fail."""
    base = tmp_path_factory.mktemp("failed_run")
    case = make_case(base / "a")
    out = base / "failed"
    err = __import__("io").StringIO()
    with pytest.MonkeyPatch.context() as mp:
        _failing_simulate(mp)
        mp.setattr(sys, "stderr", err)
        code = run_cli("simulate", "--network", str(case), "--inflow",
                       str(case.parent.parent / "inflow.dat"), "--dt", repr(DT), "--figures",
                       "--out", str(out))  # fmt: skip
    return out, code, err.getvalue()


def _capture_figures(monkeypatch) -> dict:
    """{file name: figure} of every figure saved from now on."""
    from matplotlib.figure import Figure

    saved = {}
    orig = Figure.savefig

    def savefig(self, fname, *a, **k):
        saved[Path(str(fname)).name] = self
        return orig(self, fname, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


def test_simulate_reports_a_failed_run_as_failed(failed_run, runs, capsys):
    out, code, err = failed_run
    assert code == 1 and len(error_lines(err)) == 1, err
    assert "error: the run FAILED (status non_finite) at step 1234 (period 1)" in err
    assert "--dt" in err and str(out) in err
    s = json.loads((out / "summary.json").read_text())
    assert s["ok"] is False and s["status"] == "non_finite"
    assert s["failure"] == {"status": "non_finite", "failed_step": 1234, "failed_period": 1}
    for key in ("mpa_mean_mmHg", "mpa_systolic_mmHg", "flow_fraction_lpa"):
        assert s[key] is None, key
    for key in ("reflection", "wss_mean_dyn_cm2", "terminal_flow_fractions", "figures"):
        assert key not in s, key
    assert any("the run failed" in n for n in s["analysis_notes"])
    assert any("figures skipped" in n for n in s["analysis_notes"])
    assert not (out / "figures").exists() and not (out / "pressure_flow.png").exists()
    assert (out / "waveforms.npz").is_file()  # the frozen state, kept for diagnosis
    ok = json.loads((runs["a"] / "summary.json").read_text())
    assert ok["ok"] is True and ok["status"] == "ok" and "failure" not in ok
    # a failed run is no --baseline
    case = runs["a"].parent / "a" / "inputs" / "tiny"
    code = run_cli("simulate", "--network", str(case), "--inflow",
                   str(case.parent.parent / "inflow.dat"), "--baseline", str(out))  # fmt: skip
    _, err = capsys.readouterr()
    assert code == 1 and "FAILED (status non_finite)" in err and len(error_lines(err)) == 1


def test_report_shows_a_failed_run_as_failed(failed_run, runs, tmp_path, capsys, monkeypatch):
    saved = _capture_figures(monkeypatch)
    rep = tmp_path / "report"
    code = run_cli("report", str(runs["a"]), str(failed_run[0]), "--out", str(rep),
                   "--labels", "base,broken")  # fmt: skip
    printed = capsys.readouterr()[0]
    assert code == 0 and "broken FAILED (status non_finite)" in printed
    with (rep / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["ok"] for r in rows] == ["True", "False"]
    assert rows[1]["status"] == "non_finite"
    for key in ("mpa_mean_mmHg", "reflection_mpa", "wss_mpa_dyn_cm2", "kl_vs_first"):
        assert rows[0][key] != "" and rows[1][key] == "", key
    md = (rep / "metrics.md").read_text()
    assert "**FAILED** (non_finite)" in md
    notes = json.loads((rep / "report.json").read_text())["notes"]
    assert any("broken FAILED" in n and "not drawn" in n for n in notes)
    # drawn: the OK run only, the failed one named as not drawn
    pfw = saved["pressure_flow_wss.png"]
    labels = {ln.get_label() for ax in pfw.axes for ln in ax.get_lines()}
    assert "broken" not in labels and "not drawn: broken FAILED" in pfw.get_suptitle()
    wia = saved["wia.png"]
    rows_axes = [ax for ax in wia.axes if "broken" in ax.get_title(loc="left")]
    assert rows_axes and "FAILED" in rows_axes[0].get_title(loc="left")
    assert all(not ax.get_lines() for ax in wia.axes[3:])  # the failed run's row is empty
    perf = saved["perfusion.png"]  # the OK run has tissue; the failed one is left out
    texts = [ax.get_title() for ax in perf.axes]
    texts += [t.get_text() for ax in perf.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert any("base" in t for t in texts) and not any("broken" in t for t in texts)
    # only failed runs: no overlay figure, a note, still a table
    code = run_cli("report", str(failed_run[0]), "--out", str(tmp_path / "r2"))
    assert code == 0 and not (tmp_path / "r2" / "pressure_flow_wss.png").exists()
    assert "no run is OK" in capsys.readouterr()[0]


def test_sweep_does_not_draw_or_tabulate_failed_members(tmp_path, capsys, monkeypatch):
    """The sweep's outputs for a batch with one failed member (the batch itself faked:
    the command's handling is what is tested; lesion_sweep has its own tests)."""
    import types

    import jax.numpy as jnp

    import cte_jax.case_model as case_model

    def fake_sweep(model, values, *, kind, settings=None, on_trace=None):
        if on_trace is not None:
            on_trace(1)
        v = jnp.asarray(values, dtype=float)
        return case_model.SweepResult(
            values=v, mpa_mean_mmhg=20.0 + jnp.arange(v.size, dtype=float),
            ffr=jnp.full((v.size, 2), 0.5), status=jnp.asarray([0, 2, 0], dtype=jnp.int32),
            periods=jnp.full(v.size, 3, dtype=jnp.int32), lesion_index=(0, 1),
        )  # fmt: skip

    monkeypatch.setattr(case_model, "lesion_sweep", fake_sweep)
    monkeypatch.setattr(case_model, "scenario", lambda *a, **k: types.SimpleNamespace(model=None))
    saved = _capture_figures(monkeypatch)
    case = make_case(tmp_path / "c", tissue=False)
    les = tmp_path / "lesions.csv"
    les.write_text("type,vessel,value\nring,1,0.9\nring,2,0.8\n")
    out = tmp_path / "sweep"
    code = run_cli("sweep", "--network", str(case), "--inflow",
                   str(case.parent.parent / "inflow.dat"), "--lesions", str(les), "--only",
                   "ring", "--severities", "0,0.5,0.9", "--out", str(out))  # fmt: skip
    stdout, err = capsys.readouterr()
    assert code == 1 and "1 member(s) FAILED" in err and "ring 0.5 (non_finite)" in err
    assert "mPAP 20.00 → 22.00 mmHg" in stdout  # the ends that gave results
    s = json.loads((out / "summary.json").read_text())["sweeps"]["ring"]
    assert s["ok"] == [True, False, True] and s["n_failed"] == 1
    assert s["mpa_mean_mmHg"] == [20.0, None, 22.0] and s["ffr_mean"][1] is None
    with (out / "sweep_ring.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows[1]["status"] == "non_finite" and rows[1]["mpa_mean_mmHg"] == ""
    assert rows[1]["ffr_lesion_0"] == "" and rows[0]["ffr_lesion_0"] == "0.5"
    fig = saved["sweep.png"]
    top, bottom = fig.axes[0], fig.axes[1]
    y = top.get_lines()[0].get_ydata()
    assert np.isnan(y[1]) and y[0] == 20.0
    assert "1 FAILED (non_finite)" in top.get_title()
    failed_marks = [ln for ln in top.get_lines() if ln.get_label() == "FAILED"]
    assert failed_marks and list(failed_marks[0].get_xdata()) == [1]
    boxes = [ln for ln in bottom.get_lines()
             if ln.get_label() != "FAILED" and len(ln.get_xdata())]  # fmt: skip
    assert {round(float(np.mean(ln.get_xdata()))) for ln in boxes} == {0, 2}


# ------------------------------------------------------------------ reference (slow)


@pytest.mark.slow
def test_reflection_of_own_normotensive_run_matches_reference(colebank_dir, reference_dir):
    """R at the MPA/LPA/RPA mid-points of the library's own normotensive run (reference
    network, exact structured-tree outlets, dt = T/16384, COLEBANK2021; ~3.5 min) is
    within 0.03 of R from the reference waveforms (docs/analysis.md)."""
    import jax

    from cte_jax.inflow import Inflow
    from cte_jax.model import reference_model
    from cte_jax.solver import SolverSettings, Status, simulate

    q = np.loadtxt(colebank_dir / "inputs" / "QIN.dat")
    inflow = Inflow.from_samples(q[:-1], 0.85)
    model = reference_model(colebank_dir / "inputs" / "normotensive", inflow)
    sol = jax.jit(lambda m: simulate(m, settings=SolverSettings()))(model)
    assert int(sol.status) == Status.OK
    own = run_metrics(sol, model)["reflection"]
    d = np.genfromtxt(reference_dir / "normotensive" / "waveforms_MPA_LPA_RPA.csv",
                      delimiter=",", names=True)  # fmt: skip
    p, qq, a = (np.stack([d[f"{v}_mid_{k}"] for v in ("MPA", "LPA", "RPA")], axis=1)
                for k in ("p_mmHg", "q_mls", "A_cm2"))  # fmt: skip
    ref = np.asarray(reflection_index(
        p * MMHG, qq, a, np.asarray(model.network.area0)[:3], np.asarray(model.ehr)[:3],
        convention=COLEBANK2021,
    ))  # fmt: skip
    got = np.array([own[k] for k in ("mpa", "lpa", "rpa")])
    print("R own run", got, "R reference waveforms", ref)
    np.testing.assert_allclose(got, ref, atol=0.03)  # the criterion
    np.testing.assert_allclose(got, ref, atol=1e-5)  # measured: 3e-8 (waveforms agree to 1e-5 mmHg)
    np.testing.assert_allclose(ref, [0.466, 0.758, 0.696], atol=6e-4)
