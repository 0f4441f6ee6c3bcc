"""Sobol' global sensitivity (`cte_jax.gsa`, `cte-jax gsa`).

The estimators are checked through the same path the command uses (the design's unit
rows → `run_search` chunks → `sobol_indices`) on functions whose indices are known in
closed form: the Ishigami function (a = 7, b = 0.1) and an additive linear model with
uniform and log-uniform inputs (S1 = ST = c_i² var_i / Σ c_k² var_k). Resume is
checked against an uninterrupted search; failed members must refuse the analysis. The
command runs end to end on the small 9-vessel case d of `test_science_cli.py`
(`slow`).
"""

from __future__ import annotations

import argparse
import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import gsa
from cte_jax.commands import gsa as gsa_cmd
from cte_jax.commands._common import CommandError

PI = np.pi


def ishigami_indices(a: float = 7.0, b: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (S1, ST) of the Ishigami function on [−π, π]³ (Sobol' & Levitan 1999):
    V1 = bπ⁴/5 + b²π⁸/50 + 1/2, V2 = a²/8, V13 = b²π⁸ (1/18 − 1/50), V = V1 + V2 + V13."""
    v1 = b * PI**4 / 5 + b**2 * PI**8 / 50 + 0.5
    v2 = a**2 / 8
    v13 = b**2 * PI**8 * (1 / 18 - 1 / 50)
    v = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v


def _ishigami_design(n: int, seed: int = 0) -> gsa.SobolDesign:
    return gsa.sobol_design(["x1", "x2", "x3"], [-PI] * 3, [PI] * 3, n=n, seed=seed)


def _ishigami_fn(design):
    return lambda u: {"y": gsa.ishigami(design.to_values(u))}


# ------------------------------------------------------------------ known indices


def test_ishigami_indices_through_run_search_match_the_analytic_values():
    s1, st = ishigami_indices()
    assert np.allclose(s1, [0.3139, 0.4424, 0.0], atol=1e-4)  # the literature's values
    assert np.allclose(st, [0.5576, 0.4424, 0.2437], atol=1e-4)
    d = _ishigami_design(2048, seed=1)
    res = gsa.run_gsa(_ishigami_fn(d), d, chunk_size=4096)  # 3 chunks of run_search
    assert res.stats["n_chunks"] == 3 and res.ok.all()
    r = gsa.sobol_indices(d, res.metrics, res.ok)
    # Monte-Carlo error ~ N^-1/2 ≈ 0.02 at N = 2048 (quasi-random: less); the bootstrap
    # half-widths (≈ 0.04) must cover the truth.
    assert np.all(np.abs(r.S1[0] - s1) <= r.S1_conf[0]), (r.S1, r.S1_conf)
    assert np.all(np.abs(r.ST[0] - st) <= r.ST_conf[0]), (r.ST, r.ST_conf)
    assert np.max(np.abs(r.S1[0] - s1)) < 0.03 and np.max(np.abs(r.ST[0] - st)) < 0.03
    assert np.all(r.S1_conf[0] < 0.08) and r.n_base == 2048 and r.n_dropped == 0


def test_linear_model_indices_with_uniform_and_loguniform_inputs():
    c = np.array([1.0, -2.0, 0.5, 0.0])
    lo, hi = np.array([0.0, 1.0, 0.1, 2.0]), np.array([1.0, 2.0, 10.0, 3.0])
    dist = ["uniform", "uniform", "loguniform", "uniform"]
    d = gsa.sobol_design(["a", "b", "c", "d"], lo, hi, n=1024, distributions=dist, seed=2)
    var = (hi - lo) ** 2 / 12
    la = np.log(hi[2] / lo[2])  # log-uniform on [l, h]: E x = (h−l)/ln(h/l), E x² = (h²−l²)/2ln
    var[2] = (hi[2] ** 2 - lo[2] ** 2) / (2 * la) - ((hi[2] - lo[2]) / la) ** 2
    exact = c**2 * var / np.sum(c**2 * var)

    def fn(u):
        return {"y": d.to_values(u) @ jnp.asarray(c)}

    res = gsa.run_gsa(fn, d, chunk_size=1000)
    x = np.asarray(d.to_values(d.unit_samples()))
    assert np.all((x >= lo) & (x <= hi))
    r = gsa.sobol_indices(d, res.metrics)
    assert np.all(np.abs(r.S1[0] - exact) <= r.S1_conf[0] + 1e-12), (r.S1, exact)
    assert np.all(np.abs(r.ST[0] - exact) <= r.ST_conf[0] + 1e-12), (r.ST, exact)
    assert np.max(np.abs(r.ST[0] - exact)) < 0.02
    assert r.ST[0, 3] == 0.0 and r.S1_conf[0, 3] < 1e-12  # d does not enter y


def test_design_maps_the_unit_cube_under_jit_vmap_grad():
    d = gsa.sobol_design(["u", "g"], [2.0, 1e-3], [4.0, 1e-1], n=4,
                         distributions=["uniform", "loguniform"])
    u = jnp.array([0.25, 0.5])
    th = jax.jit(d.to_values)(u)
    assert np.allclose(th, [2.5, 1e-2], rtol=1e-14)  # 1e-3 · 100^0.5
    J = jax.jacfwd(d.to_values)(u)  # dθ/du: (hi − lo), θ ln(hi/lo)
    assert np.allclose(np.diag(J), [2.0, 1e-2 * np.log(100.0)], rtol=1e-12)
    assert np.allclose(J[0, 1], 0) and np.allclose(J[1, 0], 0)
    rows = d.unit_samples()
    assert rows.shape == (4 * 4, 2) and np.all((rows >= 0) & (rows < 1))
    batch = jax.vmap(d.to_values)(jnp.asarray(rows))
    assert np.allclose(d.to_unit(np.asarray(batch)), rows, atol=1e-12)
    # the Saltelli blocks: row 1 is A with column 0 from B, the last row is B
    blk = rows[: d.block]
    assert blk[1, 1] == blk[0, 1] and blk[1, 0] == blk[-1, 0]


# ------------------------------------------------------------------ failures, resume


def test_failed_members_refuse_the_analysis_unless_dropped():
    d = _ishigami_design(256)
    bad = np.zeros(d.n_runs, dtype=bool)
    bad[[5, 6, 40]] = True  # rows of base samples 1 (5, 6) and 8 (40); block = 5

    def fn(u):
        y = gsa.ishigami(d.to_values(u))
        # a status-failed member: flagged by run_search (ok = 0, outputs NaN)
        fail = jnp.any(jnp.all(u[:, None, :] == jnp.asarray(d.unit_samples()[bad])[None],
                               axis=-1), axis=1)
        return {"y": y, "status": fail.astype(jnp.int32) * 3}

    res = gsa.run_gsa(fn, d, chunk_size=512)
    assert sorted(res.failed) == [5, 6, 40] and np.isnan(res.metrics["y"][5])
    with pytest.raises(gsa.GSAError, match=r"3 of 1280 runs failed \(rows 5, 6, 40\)"):
        gsa.sobol_indices(d, res.metrics, res.ok)
    r = gsa.sobol_indices(d, res.metrics, res.ok, drop_failed=True)
    assert r.n_dropped == 2 and r.n_base == 254
    s1, st = ishigami_indices()
    assert np.all(np.abs(r.ST[0] - st) < 3 * r.ST_conf[0])
    y = np.array(res.metrics["y"])
    y[7] = np.inf  # a non-finite output is a failure too, even with ok = 1
    with pytest.raises(gsa.GSAError, match="runs failed"):
        gsa.sobol_indices(d, {"y": y})


class _Stop(Exception):
    pass


def test_an_interrupted_search_resumes_to_the_same_results(tmp_path):
    d = _ishigami_design(64, seed=4)
    fn = _ishigami_fn(d)
    full = gsa.run_gsa(fn, d, chunk_size=48, out_dir=tmp_path / "full")
    calls = []

    def stop_after_two(done, note=""):
        calls.append(done)
        if len(calls) == 3:  # the initial call, then two chunks
            raise _Stop

    part = tmp_path / "part"
    with pytest.raises(_Stop):
        gsa.run_gsa(fn, d, chunk_size=48, out_dir=part, on_chunk=stop_after_two)
    assert len(list((part / "chunks").glob("chunk_*.npz"))) == 2
    assert not (part / gsa.GSA_RESULTS_CSV).exists()
    again = gsa.run_gsa(fn, d, chunk_size=48, out_dir=part)
    assert again.stats["chunks_resumed"] == 2 and again.stats["chunks_computed"] == 5
    a = (tmp_path / "full" / gsa.GSA_RESULTS_CSV).read_text()
    assert (part / gsa.GSA_RESULTS_CSV).read_text() == a
    assert a.splitlines()[0].startswith("sample,w_0,w_1,w_2,ok,status")
    ra, rb = (gsa.sobol_indices(d, x.metrics, x.ok) for x in (full, again))
    assert np.array_equal(ra.S1, rb.S1) and np.array_equal(ra.ST_conf, rb.ST_conf)
    # another design (seed) in the same directory is a different search
    from cte_jax.treatment.search import SearchError

    with pytest.raises(SearchError, match="different search"):
        d2 = _ishigami_design(64, seed=5)
        gsa.run_gsa(_ishigami_fn(d2), d2, chunk_size=48, out_dir=part)


def ishigami_builder(design: gsa.SobolDesign):
    """Builder of the Ishigami batch function (module level: Dask workers import it)."""
    return _ishigami_fn(design)


def test_dask_executor_gives_the_in_process_results(tmp_path):
    pytest.importorskip("distributed")
    from cte_jax.treatment.cluster import DaskChunks, Recipe, WorkerSetup, open_client

    d = _ishigami_design(32, seed=6)
    ref = gsa.run_gsa(_ishigami_fn(d), d, chunk_size=40, out_dir=tmp_path / "ref",
                      devices=jax.devices()[:1])
    with open_client("local:1") as client:
        ex = DaskChunks(client, WorkerSetup(None))
        ex.prepare(Recipe(ishigami_builder, (d,)))
        res = gsa.run_gsa(_ishigami_fn(d), d, chunk_size=40, out_dir=tmp_path / "dask",
                          executor=ex)
    assert res.stats["executor"]["tasks"] == 4 and res.stats["chunks_failed"] == []
    name = gsa.GSA_RESULTS_CSV
    assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "ref" / name).read_bytes()
    a, b = (gsa.sobol_indices(d, x.metrics, x.ok) for x in (ref, res))
    assert np.array_equal(a.ST, b.ST) and np.array_equal(a.S1_conf, b.S1_conf)


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize("kwargs, match", [
    ({"n": 48}, "power of 2"),
    ({"n": 1}, "power of 2"),
    ({"lower": [1.0, 0.0], "upper": [0.5, 1.0]}, "not below"),
    ({"upper": [np.inf, 1.0]}, "finite"),
    ({"distributions": ["loguniform", "uniform"]}, "positive lower bound"),
    ({"distributions": ["normal", "uniform"]}, "unknown distribution"),
    ({"names": ["a", "a"]}, "repeated"),
    ({"seed": -1}, "seed"),
])
def test_bad_designs_are_refused(kwargs, match):
    args = {"names": ["a", "b"], "lower": [0.0, 0.0], "upper": [1.0, 1.0], "n": 8, **kwargs}
    with pytest.raises(gsa.GSAError, match=match):
        gsa.sobol_design(**args)


def test_default_ranges():
    assert gsa.default_range("severity[3]", 0.8) == (0.0, 0.99, "uniform")
    lo, hi, dist = gsa.default_range("z_trm[other]", 100.0, 2.0)
    assert (lo, hi, dist) == (50.0, 200.0, "loguniform")
    assert gsa.default_range("k2_la", -20.0, 2.0) == (-40.0, -10.0, "uniform")
    with pytest.raises(gsa.GSAError, match="nominal value 0"):
        gsa.default_range("k_perm[2]", 0.0)
    with pytest.raises(gsa.GSAError, match="> 1"):
        gsa.default_range("k3_la", 1.0, 1.0)


def _parser():
    p = argparse.ArgumentParser(prog="cte-jax gsa")
    gsa_cmd.add_arguments(p)
    return p


def test_command_argument_errors_before_any_work(tmp_path):
    p = _parser()
    with pytest.raises(SystemExit):
        p.parse_args(["--outputs", "mpap,wss", "--out", str(tmp_path / "o")])
    base = ["--out", str(tmp_path / "o")]
    for argv, match in [
        (["--n", "48"], "power of 2"),
        (["--params", "stiffness"], "unknown parameter 'stiffness'"),
        (["--params", "k_sa,k3_sa"], "not both"),
        (["--bounds", "severity=0.9:0.3"], "LO < HI"),
        (["--bounds", "z_trm=0:5:log"], "LO > 0"),
        (["--bounds", "z_trm=1:5:normal"], "log or uniform"),
        (["--bounds", "z_trm"], "NAME=LO:HI"),
        (["--range", "1"], "--range must be > 1"),
        (["--conf", "1.5"], "--conf"),
        (["--scheduler", "local:0"], "local:N"),
    ]:
        with pytest.raises(CommandError, match=match):
            gsa_cmd.run(p.parse_args(base + argv))
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(CommandError, match="not a cte-jax run"):
        gsa_cmd.run(p.parse_args(["--out", str(tmp_path / "mine")]))
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def _small_case(monkeypatch):
    from test_lesion_solver import pulse_inflow, small_network
    from test_science_cli import SMALL_LESIONS

    from cte_jax.commands import sweep

    monkeypatch.setattr(sweep, "_base", lambda args: (small_network(), SMALL_LESIONS,
                                                      pulse_inflow(), "consistent"))


def test_command_reports_failed_runs_and_refuses_unless_dropped(tmp_path, monkeypatch):
    """The command's failure path with a stand-in for the model runs (no simulation:
    `--start rest`, no KL): runs with u_0 < 0.2 fail (status 4); mPAP = 10 + 5·s0 − 2·s1."""
    _small_case(monkeypatch)

    def fake_metric_fn(problem, design, index, settings=None):
        del problem, index, settings

        def member(u):
            th = design.to_values(u)
            return {"mpap": 10 + 5 * th[0] - 2 * th[1], "r_mpa": th[0] * th[1],
                    "ffr": jnp.stack([1 - th[0], 1 - th[1]] + [0.9] * 3),
                    "status": jnp.where(u[0] < 0.2, 4, 0).astype(jnp.int32),
                    "last_sse_mmhg2": jnp.zeros(()), "converged": jnp.asarray(True),
                    "periods": jnp.asarray(2, jnp.int32)}  # fmt: skip

        return jax.vmap(member)

    monkeypatch.setattr(gsa, "gsa_metric_fn", fake_metric_fn)
    from cte_jax.commands import sensitivity as sens_cmd

    built = {}  # the case is built once for both runs (the same arguments)
    real = sens_cmd.build_models

    def build_once(args, *, baseline):
        if "case" not in built:
            built["case"] = real(args, baseline=baseline)
        cm, bl, settings, info = built["case"]
        return cm, bl, settings, dict(info)

    monkeypatch.setattr(sens_cmd, "build_models", build_once)
    out = tmp_path / "g"
    argv = ["--dt", str(0.85 / 1024), "--samples", "32", "--start", "rest", "--periods", "2",
            "--params", "severity", "--outputs", "mpap,ffr[0]", "--n", "16", "--chunk", "8",
            "--out", str(out), "--quiet"]  # fmt: skip
    with pytest.raises(CommandError, match=r"runs failed \(rows .*--drop-failed"):
        gsa_cmd.run(_parser().parse_args(argv))
    summary = json.loads((out / "gsa.json").read_text())
    runs = list(csv.DictReader((out / "gsa_results.csv").open()))
    bad = [int(r["sample"]) for r in runs if r["ok"] == "0"]
    assert bad and [f["sample"] for f in summary["failed"]] == bad
    assert {f["status"] for f in summary["failed"]} == {"newton_residual"}
    assert all(float(runs[i]["w_0"]) < 0.2 and runs[i]["mpap"] == "nan" for i in bad)
    assert summary["analysis"].startswith("refused") and "indices" not in summary
    assert not (out / "sobol.csv").exists() and not (out / "sobol.png").exists()
    # the same runs, analysed without the failed base samples (no run is repeated)
    assert gsa_cmd.run(_parser().parse_args(argv + ["--drop-failed"])) == 0
    summary = json.loads((out / "gsa.json").read_text())
    assert summary["search"]["chunks_computed"] == 0
    n_drop = len({i // 4 for i in bad})  # block = p + 2 = 4 rows per base sample
    assert summary["n_base_used"] == 16 - n_drop and "conditional" in summary["analysis"]
    ind = summary["indices"]
    # additive in the uniform severities: ST of s0 : s1 = 25 : 4; ffr[0] = 1 − s0 only
    assert ind["mpap"]["severity[0]"]["ST"] > ind["mpap"]["severity[1]"]["ST"]
    assert ind["ffr[0]"]["severity[1]"]["ST"] == 0.0
    assert (out / "sobol.csv").is_file() and (out / "sobol.png").is_file()


# ------------------------------------------------------------------ end to end (slow)


@pytest.mark.slow  # the small case d: setup ≈ 1 min, 16 runs of ≤ 4 periods: ≈ 3 min on 2 loaded cores
def test_command_on_the_small_case_writes_plausible_indices(tmp_path, monkeypatch):
    _small_case(monkeypatch)
    out = tmp_path / "gsa"
    argv = ["--dt", str(0.85 / 8192), "--samples", "32", "--max-periods", "4",
            "--params", "severity", "--bounds", "severity=0.3:0.9",
            "--outputs", "mpap,ffr", "--n", "4", "--chunk", "4", "--out", str(out), "--quiet"]
    assert gsa_cmd.run(_parser().parse_args(argv)) == 0
    for f in ("samples.csv", "gsa_results.csv", "sobol.csv", "gsa.json", "sobol.png",
              "search.json", "cte-jax-run.json"):
        assert (out / f).is_file(), f
    summary = json.loads((out / "gsa.json").read_text())
    assert summary["analysis"] == "ok" and summary["n_runs"] == 16 and summary["n_failed"] == 0
    runs = list(csv.DictReader((out / "gsa_results.csv").open()))
    periods = [int(float(r["periods"])) for r in runs]
    assert len(runs) == 16 and all(1 <= k <= 5 for k in periods)  # the loop: cap + 1
    assert summary["n_not_converged"] == sum(r["converged"] == "0" for r in runs)
    samples = list(csv.DictReader((out / "samples.csv").open()))
    th = np.array([[float(r["severity[0]"]), float(r["severity[1]"])] for r in samples])
    assert th.shape == (16, 2) and np.all((th >= 0.3) & (th <= 0.9))
    rows = {(r["output"], r["parameter"]): r for r in csv.DictReader((out / "sobol.csv").open())}
    assert {o for o, _ in rows} == {"mpap", "ffr[0]", "ffr[1]", "ffr[2]", "ffr[3]", "ffr[4]"}
    st = {k: float(v["ST"]) for k, v in rows.items()}
    # the FFR of a ring is set by its own severity: ST of the other ring's is ~0 ...
    assert st[("ffr[1]", "severity[1]")] > 0.9 and st[("ffr[1]", "severity[0]")] < 0.02
    assert st[("ffr[0]", "severity[0]")] > 0.5
    # ... and the root ring (lesion 0) dominates mPAP
    assert st[("mpap", "severity[0]")] > st[("mpap", "severity[1]")]
    # N = 4 is noisy: the truth lies in [0, 1], so each interval must reach into it
    for k in ("S1", "ST"):
        assert all(float(v[k]) - float(v[k + "_conf"]) <= 1 and
                   float(v[k]) + float(v[k + "_conf"]) >= 0 for v in rows.values()), k
    # the same command again resumes every chunk; other outputs of the same runs too
    first = (out / "gsa_results.csv").read_text()
    (out / "chunks" / "chunk_00000.npz").unlink()
    argv2 = [a if a != "mpap,ffr" else "mpap" for a in argv]
    assert gsa_cmd.run(_parser().parse_args(argv2)) == 0
    s2 = json.loads((out / "gsa.json").read_text())
    assert s2["search"]["chunks_resumed"] == 3 and s2["search"]["chunks_computed"] == 1
    assert (out / "gsa_results.csv").read_text() == first
    assert s2["outputs"] == ["mpap"]
    assert s2["indices"]["mpap"] == summary["indices"]["mpap"]
    # a different design there needs --overwrite
    with pytest.raises(CommandError, match="different gsa search"):
        gsa_cmd.run(_parser().parse_args(argv2 + ["--seed", "3"]))
