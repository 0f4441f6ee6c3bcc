"""`cte-jax sensitivity`, `select` and `infer`: argument errors, and end-to-end on a small case.

The end-to-end tests run the commands on case d of the small synthetic 9-vessel network
of `test_lesion_solver.py` (2 rings, 3 webs, fast structured-tree outlets, dt = T/8192,
32 samples, 2–3 fixed periods) by substituting the network loader of the commands
(`cte_jax.commands.sweep._base`); they compile reverse- and forward-mode runs and are
`slow` on the shared 2-core machine. They check that the selection finds the exhaustive
optimum (computed in the test), that gradients are finite at every 0/1 treatment and at
w = 0 and w = 1, and that inference recovers known parameters from noisy synthetic data
within the reported uncertainty.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_lesion_solver import pulse_inflow, small_network

from cte_jax.commands import infer as infer_cmd
from cte_jax.commands import select as select_cmd
from cte_jax.commands import sensitivity as sens_cmd
from cte_jax.commands._common import CommandError
from cte_jax.scenarios import Lesion

SMALL_LESIONS = (
    Lesion("ring", 0, 0.8),
    Lesion("ring", 6, 0.85),
    Lesion("web", 3, 0.01),
    Lesion("web", 4, 0.02),
    Lesion("web", 7, 0.008),
)
DT = ["--dt", str(0.85 / 8192), "--samples", "32"]


def _parser(mod) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"cte-jax {mod.NAME}")
    mod.add_arguments(p)
    p.set_defaults(_run=mod.run)
    return p


def _main(mod, argv) -> int:
    args = _parser(mod).parse_args(argv)
    return int(args._run(args) or 0)


@pytest.fixture
def small_case(monkeypatch):
    """Substitute the small network for the commands' network loader."""
    from cte_jax.commands import sweep

    monkeypatch.setattr(sweep, "_base", lambda args: (small_network(), SMALL_LESIONS,
                                                      pulse_inflow(), "consistent"))


# ------------------------------------------------------------------ argument errors


def test_argument_errors_are_clear(tmp_path):
    with pytest.raises(SystemExit):
        _parser(sens_cmd).parse_args(["--params", "severity,stiffness"])
    with pytest.raises(SystemExit):
        _parser(select_cmd).parse_args(["--objective", "wss=1"])
    assert select_cmd._weights("mpap=1,kl") == {"mpap": 1.0, "kl": 1.0}
    bad = tmp_path / "t.json"
    bad.write_text("{not json")
    with pytest.raises(CommandError, match="not valid JSON"):
        infer_cmd.read_targets(bad)
    bad.write_text(json.dumps({"targets": {"mpap": {"value": 30}}}))
    with pytest.raises(CommandError, match="'value' and 'sigma'"):
        infer_cmd.read_targets(bad)
    with pytest.raises(CommandError, match="cannot read"):
        infer_cmd.read_targets(tmp_path / "missing.json")
    good = tmp_path / "g.json"
    good.write_text(json.dumps({"targets": {"mpap": {"value": 30, "sigma": 1},
                                            "p_mpa": {"value": [1, 2, 3], "sigma": 0.5}}}))
    meas, params = infer_cmd.read_targets(good)
    assert meas["p_mpa"][0].shape == (3,) and params == {}
    bad.write_text(json.dumps({"targets": {"wss": {"value": 1, "sigma": 1}}}))
    with pytest.raises(CommandError, match="unknown target 'wss'"):
        _main(infer_cmd, ["--targets", str(bad), "--params", "z_trm"])
    with pytest.raises(CommandError, match="unknown parameter 'stiff'"):
        _main(infer_cmd, ["--targets", str(good), "--params", "stiff"])
    with pytest.raises(CommandError, match="no such file"):  # before any simulation
        _main(select_cmd, ["--exhaustive-results", str(tmp_path / "missing.csv")])


# ------------------------------------------------------------------ end to end (slow)


@pytest.mark.slow
def test_sensitivity_command_writes_tables_and_figure(small_case, tmp_path):
    out = tmp_path / "sens"
    rc = _main(sens_cmd, ["--scenario", "d", "--periods", "2", "--params", "severity,k_perm,z_trm",
                          "--out", str(out)] + DT)
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_parameters"] == 5 + 2 and summary["status"] == "ok"
    assert summary["outputs"][:3] == ["mpap", "r_mpa", "kl"]
    rows = list(csv.DictReader((out / "sensitivity.csv").open()))
    assert len(rows) == (3 + 5) * 7
    d = {(r["output"], r["parameter"]): float(r["derivative"]) for r in rows}
    assert d[("mpap", "severity[0]")] > 0 and d[("mpap", "k_perm[2]")] < 0
    assert d[("ffr[1]", "severity[1]")] < 0
    assert (out / "sensitivity.png").stat().st_size > 0


@pytest.mark.slow
def test_sensitivity_from_the_periodic_state_matches_differences_of_converged_runs(
        small_case, tmp_path):
    """The default: two differentiated periods from the nominal periodic state. Its
    derivative is that of the periodic state: central differences of runs converged
    to 1e-10 mmHg² (measured: within 5e-4 relative for every output)."""
    from cte_jax.sensitivity import case_parameters, model_outputs
    from cte_jax.solver import simulate

    out = tmp_path / "sens"
    rc = _main(sens_cmd, ["--scenario", "d", "--params", "severity,k_perm", "--no-kl",
                          "--check-truncation", "--out", str(out)] + DT)
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["start"] == "periodic" and summary["fixed_periods"] == 2
    # the reported truncation is of the order of the agreement checked below
    assert summary["truncation"]["periods"] == 2
    assert 0 < summary["truncation"]["max_relative"] < 5e-3
    assert "moves with severity" in summary["ring_length"]
    rows = list(csv.DictReader((out / "sensitivity.csv").open()))
    jac = {(r["output"], r["parameter"]): float(r["derivative"]) for r in rows}

    args = sens_cmd.argparse.Namespace(scenario="d", network=None, inflow=None, lesions=None,
                                       convention=None, dt=0.85 / 8192, periods=None,
                                       samples=32, start="periodic")
    cm, _, settings, info = sens_cmd.build_models(args, baseline=False)
    ps = case_parameters(cm, ("severity", "k_perm"), steps_per_period=info["steps_per_period"])
    tight = settings.replace(fixed_periods=None, tol_mmhg2=1e-10, max_periods=60, anderson=2)
    start = simulate(cm.model, settings=settings.replace(fixed_periods=None, anderson=2))

    @jax.jit
    def converged(th):
        m = ps.to_model(th)
        return model_outputs(m, simulate(m, settings=tight, initial=start.final_state), None)

    th0 = jnp.asarray(ps.theta0)
    names = list(summary["outputs"])
    for j in (ps.names.index("severity[0]"), ps.names.index("k_perm[2]")):
        h = 1e-4 * abs(float(th0[j]))
        e = jnp.zeros_like(th0).at[j].set(h)
        fd = (np.asarray(converged(th0 + e)) - np.asarray(converged(th0 - e))) / (2 * h)
        got = np.array([jac[(o, ps.names[j])] for o in names])
        np.testing.assert_allclose(got, fd, rtol=5e-3, atol=5e-3 * np.max(np.abs(fd)))


@pytest.mark.slow
def test_select_finds_the_exhaustive_optimum_and_gradients_are_finite(small_case, tmp_path):
    out = tmp_path / "sel"
    rc = _main(select_cmd, ["--scenario", "d", "--k", "2", "--method", "gradient", "--periods",
                            "2", "--compare-exhaustive", "--out", str(out)] + DT)
    assert rc == 0
    s = json.loads((out / "selection.json").read_text())
    assert s["n_combinations"] == 10 and s["exhaustive_simulations"] == 10
    assert s["rank"] == 1 and s["indices"] == s["exhaustive_indices"]
    # the objective J = mPAP(w)/mPAP(0) of the exhaustive table, independently:
    rows = list(csv.DictReader((out / "exhaustive.csv").open()))
    best = min(rows, key=lambda r: float(r["objective"]))
    assert [int(x) for x in best["lesions"].split()] == s["indices"]
    assert s["n_objective_evals"] >= 1 and s["n_gradient_evals"] >= 1

    # gradients finite at every 0/1 treatment and at w = 0 and w = 1
    args = sens_cmd.argparse.Namespace(scenario="d", network=None, inflow=None, lesions=None,
                                       convention=None, dt=0.85 / 8192, periods=2, samples=32)
    from cte_jax.treatment.bpa import make_plan

    cm, _, settings, _ = sens_cmd.build_models(args, baseline=False)
    oargs, _ = select_cmd.objective_args(make_plan(cm), settings, {"mpap": 1.0, "r_mpa": 1.0})
    W = [np.zeros(5), np.ones(5)]
    for T in itertools.combinations(range(5), 2):
        w = np.zeros(5)
        w[list(T)] = 1.0
        W.append(w)
    grad = jax.grad(select_cmd.treatment_objective)
    g = eqx.filter_jit(lambda ws: jax.vmap(lambda w: grad(w, oargs))(ws))(jnp.asarray(np.stack(W)))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.slow
def test_infer_recovers_known_parameters_within_uncertainty(small_case, tmp_path, capsys):
    """Synthetic targets (mean/sys/dia MPA pressure, waveform, LPA split) from the model at
    a known ring severity and Z_trm of the unobstructed trees, with noise; the fit
    recovers them within 3 reported standard errors.

    Z_trm is fitted around 1e10 g cm⁻⁴ s⁻¹, not the case's nominal 1e8: on this small
    network Z_trm ≲ 1e9 barely reaches the MPA (×2 moves mPAP by ~0.01 mmHg, σ = 0.3),
    so it would be unidentifiable; at ~1e10 ×2 moves mPAP by ~1 mmHg. Z_trm of the
    trees below the lesions stays fixed: behind case d's obstructions it is not
    identifiable from MPA data (measured: a three-parameter fit returned 7.7e7 ± 4.0e10
    against a true 5e9), which the reported uncertainty rightly says."""
    from cte_jax.sensitivity import SensitivityProblem, case_parameters

    args = sens_cmd.argparse.Namespace(scenario="d", network=None, inflow=None, lesions=None,
                                       convention=None, dt=0.85 / 8192, periods=2, samples=32)
    cm, _, settings, info = sens_cmd.build_models(args, baseline=False)
    ps = case_parameters(cm, ("severity", "z_trm"), steps_per_period=info["steps_per_period"])
    names = ["severity[0]", "z_trm[other]"]
    idx = infer_cmd.select_parameters(ps, names)
    assert [ps.names[i] for i in idx] == names
    start = np.array([ps.theta0[idx[0]], 1e10])
    truth = start * np.array([0.9, 2.0])
    dummy = {"mpap": (0.0, 1.0)}
    _, _, predictions = infer_cmd.make_fit_problem(SensitivityProblem(ps, settings), idx, dummy)
    pred = {k: np.asarray(v) for k, v in jax.jit(predictions)(jnp.asarray(truth)).items()}
    rng = np.random.default_rng(7)
    sig = {"mpap": 0.3, "p_sys": 0.5, "p_dia": 0.5, "p_mpa": 0.5, "lpa_fraction": 0.005}
    targets = {k: {"value": (pred[k] + s * rng.normal(size=np.shape(pred[k]))).tolist(),
                   "sigma": s} for k, s in sig.items()}
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps({"targets": targets, "parameters": {
        "z_trm[other]": {"initial": start[1], "lower": 1e7, "upper": 1e12}}}))
    out = tmp_path / "fit"
    # the synthetic targets come from two periods from rest: fit the same model
    rc = _main(infer_cmd, ["--scenario", "d", "--periods", "2", "--start", "rest",
                           "--targets", str(tfile),
                           "--params", ",".join(names), "--known-sigma", "--out", str(out)] + DT)
    assert rc == 0
    rows = list(csv.DictReader((out / "fit.csv").open()))
    est = np.array([float(r["estimate"]) for r in rows])
    se = np.array([float(r["standard_error"]) for r in rows])
    assert [r["parameter"] for r in rows] == names
    assert np.all(se > 0) and np.all(np.isfinite(se))
    assert np.all(np.abs(est - truth) <= 3 * se), (est, truth, se)
    # the start lay outside the reported uncertainty: the data moved the estimate
    # (measured: severity 0.734 ± 0.008, Z_trm 1.32e10 ± 0.34e10 from 0.8 and 1e10
    # against 0.72 and 2e10; Z_trm's 26 % is what 0.3 mmHg of noise allows)
    assert np.all(np.abs(start - truth) > 2 * se)
    fitj = json.loads((out / "fit.json").read_text())
    assert fitj["converged"] and set(fitj["targets"]) == set(sig)
    # one progress line per Levenberg–Marquardt evaluation, numbered from 1
    evals = [ln for ln in capsys.readouterr().err.splitlines() if ": evaluation " in ln]
    assert evals and ": evaluation 1 (at most" in evals[0]
    assert len(evals) >= fitj["steps"]


# ------------------------------------------------------------------ infer --method nuts


def test_infer_nuts_argument_errors_come_before_any_sampling(small_case, tmp_path):
    """A bad prior, too few draws, an improper default prior, a start outside the prior
    are one-line errors before any simulation (the improper prior after the case setup)."""
    t = tmp_path / "t.json"
    t.write_text(json.dumps({"targets": {"mpap": {"value": 30, "sigma": 1}}, "parameters": {
        "severity[0]": {"prior": {"kind": "beta", "loc": 1}}}}))
    with pytest.raises(CommandError, match="parameter 'severity\\[0\\]'.*prior kind 'beta'"):
        infer_cmd.read_targets(t)
    t.write_text(json.dumps({"targets": {"mpap": {"value": 30, "sigma": 1}}}))
    with pytest.raises(CommandError, match="--draws must be ≥ 4"):
        _main(infer_cmd, ["--method", "nuts", "--draws", "3", "--targets", str(t),
                          "--params", "z_trm[other]"])
    with pytest.raises(CommandError, match="z_trm\\[other\\]: a uniform prior on \\(0, inf\\) is "
                       "improper"):
        _main(infer_cmd, ["--method", "nuts", "--targets", str(t), "--params", "z_trm[other]",
                          "--start", "rest"] + DT)
    # the same checks, directly (no case setup)
    from cte_jax.treatment.posterior import Prior

    ns = argparse.Namespace(draws=10)
    with pytest.raises(CommandError, match="severity\\[0\\]: the start 0.8 is not inside"):
        infer_cmd._check_nuts(ns, ["severity[0]"], [0.8], [0.0], [0.99], [Prior("uniform", 0.9, 0.95)])
    with pytest.raises(CommandError, match="k3_sa\\[other\\]: a loguniform prior needs"):
        infer_cmd._check_nuts(ns, ["k3_sa[other]"], [1e5], [0.0], [np.inf], [Prior("loguniform")])
    infer_cmd._check_nuts(ns, ["z_trm[other]"], [1e9], [0.0], [np.inf],
                          [Prior("lognormal", loc=20.0, scale=1.0)])  # proper: accepted


@pytest.mark.slow
def test_infer_nuts_writes_the_draws_contract(small_case, tmp_path, capsys):
    """`infer --method nuts` at tiny size on the small case: the files and their layout
    (the contract `bpa --posterior` reads), the progress lines and the exit code of the
    status rule. Targets from the model at a known severity, a normal prior. At this
    size (2 chains x 10 draws) the status is whatever R-hat says, and the test checks
    that branch (measured: failed, R-hat 1.20, exit 1, `draws_failed.*`; 8 min at load
    6–7, 13 s per iteration of 2 chains at T/8192 x 2 periods). The ok branch's files
    are checked on a cheap problem in `test_posterior.py`."""
    from cte_jax.sensitivity import SensitivityProblem, case_parameters
    from cte_jax.treatment.posterior import read_draws

    args = sens_cmd.argparse.Namespace(scenario="d", network=None, inflow=None, lesions=None,
                                       convention=None, dt=0.85 / 8192, periods=2, samples=32)
    cm, _, settings, info = sens_cmd.build_models(args, baseline=False)
    ps = case_parameters(cm, ("severity",), steps_per_period=info["steps_per_period"])
    idx = infer_cmd.select_parameters(ps, ["severity[0]"])
    _, _, predictions = infer_cmd.make_fit_problem(SensitivityProblem(ps, settings), idx,
                                                   {"mpap": (0.0, 1.0)})
    pred = {k: float(v) for k, v in jax.jit(predictions)(jnp.asarray([0.78])).items()
            if k in ("mpap", "p_sys", "p_dia")}
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps({
        "targets": {k: {"value": v + 0.1, "sigma": 0.5} for k, v in pred.items()},
        "parameters": {"severity[0]": {"prior": {"kind": "normal", "loc": 0.8, "scale": 0.05}}}}))
    out = tmp_path / "post"
    rc = _main(infer_cmd, ["--method", "nuts", "--scenario", "d", "--periods", "2", "--start",
                           "rest", "--targets", str(tfile), "--params", "severity[0]",
                           "--chains", "2", "--warmup", "15", "--draws", "10",
                           "--max-tree-depth", "3", "--seed", "1", "--out", str(out)] + DT)
    post = json.loads((out / "posterior.json").read_text())
    assert rc == (1 if post["status"] == "failed" else 0)
    assert post["method"] == "nuts" and post["parameters"] == ["severity[0]"]
    assert post["settings"]["chains"] == 2 and post["settings"]["draws"] == 10
    for k in ("rhat", "ess_bulk", "ess_tail", "divergences", "warmup_time_s", "sampling_time_s",
              "status_rule", "priors"):
        assert k in post, k
    stem = "draws_failed" if post["status"] == "failed" else "draws"
    with np.load(out / f"{stem}.npz") as z:
        assert sorted(z.files) == ["diverging", "log_density", "names", "theta"]
        assert z["names"].tolist() == ["severity[0]"]
        assert z["theta"].shape == (2, 10, 1) and z["log_density"].shape == (2, 10)
        assert z["diverging"].shape == (2, 10) and z["diverging"].dtype == bool
        assert np.all((z["theta"] > 0) & (z["theta"] < 0.99))
    names, th = read_draws(out / f"{stem}.csv")
    assert names == ("severity[0]",) and th.shape == (2, 10, 1)
    assert (out / f"{stem}.csv").read_text().splitlines()[0] == "chain,draw,severity[0]"
    assert (out / "trace.png").stat().st_size > 0
    if post["status"] != "failed":
        assert not (out / "draws_failed.npz").exists() and (out / "pair.png").stat().st_size > 0
        assert 0.6 < post["mean"][0] < 0.95 and len(post["q05"]) == 1
        assert set(post["targets"]) == set(pred)
    else:
        assert not (out / "draws.npz").exists() and "mean" not in post
    err = capsys.readouterr().err
    assert "warmup 15/15 iterations (2 chains)" in err and "sampling 10/10 iterations" in err
    assert "ETA" in err
