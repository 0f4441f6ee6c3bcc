"""Treatment ranking over posterior draws (cte_jax.treatment.uncertain, `bpa --posterior`).

The small case-(d) network of test_bpa_physics (15 base vessels, 2 rings + 2 webs) at
a coarse step, one warm-started period per treatment: a zero-width posterior gives the
nominal search bit for bit; the probabilities equal a brute-force loop over the
draws (each draw's model built from its lesion list, run alone, ranked by sorting);
bad draws files fail in one line before anything is simulated.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_bpa_physics import LESIONS, STEPS, small_base

from cte_jax.case_model import CaseModel, case_model, with_lesion_values
from cte_jax.inflow import parametric_inflow
from cte_jax.scenarios import build_case
from cte_jax.solver import SolverSettings, simulate
from cte_jax.treatment import bpa, combination_weights, run_search
from cte_jax.treatment import uncertain as U

PRE = SolverSettings(steps_per_period=STEPS, fixed_periods=2)  # untreated run
TREAT = SolverSettings(steps_per_period=STEPS, fixed_periods=1)  # warm-started treatments
COMBOS = np.array([[0, 1], [1, 2], [2, 3]])
W = combination_weights(COMBOS, 4)


@pytest.fixture(scope="module")
def cm():
    return case_model(build_case(small_base(), "d", LESIONS), inflow=parametric_inflow(),
                      steps_per_period=STEPS)  # fmt: skip


@pytest.fixture(scope="module")
def nominal(cm):
    """The nominal bpa computation: make_plan, pre_treatment_state, make_batch_metrics."""
    plan = bpa.make_plan(cm)
    pre = bpa.pre_treatment_state(plan, PRE)
    fn = bpa.make_batch_metrics(plan, TREAT, initial=pre.final_state)
    res = run_search(fn, W, chunk_size=1, out_dir=None, progress=False, treatments=COMBOS)
    base = bpa.solution_metrics(plan, plan.model, pre)
    return plan, pre, res, {k: np.asarray(v) for k, v in base.items()}


def _search(cm, thetas, names):
    """The batched (draw, treatment) search of `thetas` [S, p]."""
    plans = [bpa.make_plan(U.draw_case_model(cm, dict(zip(names, t, strict=True))))
             for t in thetas]  # fmt: skip
    states, base, status = U.pre_treatment_states(plans, PRE)
    assert (status == 0).all()
    fn = U.make_draw_metrics(U.DrawStack.build(plans), U.DrawStack.build(states), TREAT,
                             n_lesions=4)  # fmt: skip
    res = U.run_draw_search(fn, W, COMBOS, len(thetas), chunk_size=1, progress=False)
    return plans, base, res


def _draws(cm, factors: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    nom = U.nominal_values(cm.case)
    names = ("severity[0]", "severity[1]", "k_perm[2]")
    return names, np.array([[nom[n] for n in names]]) * factors


@pytest.mark.slow  # compiles the solver 2-3 times: 1-2 min on 2 loaded cores
def test_zero_width_posterior_is_the_nominal_search(cm, nominal):
    plan0, pre0, res0, base0 = nominal
    names, th = _draws(cm, np.ones((2, 3)))
    plans, base, res = _search(cm, th, names)
    # θ⁰ rebuilds the nominal plan exactly, every leaf
    la, lb = jax.tree_util.tree_leaves(plans[1]), jax.tree_util.tree_leaves(plan0)
    assert jax.tree_util.tree_structure(plans[1]) == jax.tree_util.tree_structure(plan0)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(la, lb, strict=True))
    assert U.DrawStack.build(plans).n_varying == 0
    for k, v in base0.items():
        assert np.array_equal(base[0][k], v) and np.array_equal(base[1][k], v), k
    assert res0.ok.all() and res.ok.all()
    for k, v in res0.metrics.items():  # bit for bit, both draws
        got = res.metrics[k]
        assert np.array_equal(got[0], v) and np.array_equal(got[1], v), k
    assert np.array_equal(res.metrics["draw"], np.repeat([[0], [1]], 3, axis=1))
    r = U.rank_over_draws(res.metrics, res.ok, base, COMBOS)
    best = int(np.argmin(res0.metrics["mpap"]))
    assert r.p_best[best] == 1.0 and r.p_best.sum() == 1.0 and (r.p_top3 == 1.0).all()
    assert r.order[0] == best
    for c in range(3):  # zero-width intervals at the nominal value
        assert (r.quantiles["mpap"][c] == res0.metrics["mpap"][c]).all()
        for j in range(2):
            assert (r.quantiles[f"ffr_lesion_{j + 1}"][c]
                    == res0.metrics["ffr"][c, COMBOS[c, j]]).all()  # fmt: skip


@pytest.mark.slow  # compiles the solver 2-3 times: 1-2 min on 2 loaded cores
def test_probabilities_equal_a_brute_force_loop(cm):
    rng = np.random.default_rng(7)
    fac = np.exp(rng.normal(0.0, 0.08, (3, 3)))
    fac[:, :2] = np.minimum(fac[:, :2], 1.05)  # severities stay below 1
    names, th = _draws(cm, fac)
    _, base, res = _search(cm, th, names)
    assert res.ok.all()
    got = res.metrics
    r = U.rank_over_draws(got, res.ok, base, COMBOS, top=2)
    run_pre = jax.jit(lambda m: simulate(m, settings=PRE))
    run_one = jax.jit(lambda p, w, s0: bpa.treatment_metrics(p, w, TREAT, initial=s0))
    first, top2 = np.zeros(3), np.zeros(3)
    for s, t in enumerate(th):
        # the draw by hand: severities 0, 1 with the length rule, K_perm of web 2 (lesion
        # list order: rings 0, 1, webs 2, 3), the grid kept
        m = cm.model
        ls = 0.25 * t[:2] * np.asarray(m.rings.vessel_length)
        m = with_lesion_values(m, severity=t[:2], ring_length=ls,
                               k_perm=[t[2], float(m.webs.k_perm[1])])  # fmt: skip
        plan = bpa.make_plan(CaseModel(model=m, case=cm.case))
        pre = run_pre(plan.model)
        mp = []
        for c in range(3):
            out = run_one(plan, jnp.asarray(W[c]), pre.final_state)
            for k in ("mpap", "r_mpa", "ffr"):  # batched members = single runs
                np.testing.assert_allclose(got[k][s, c], np.asarray(out[k]), rtol=1e-11,
                                           atol=1e-12)  # fmt: skip
            mp.append(float(out["mpap"]))
        ranked = sorted(range(3), key=lambda c: mp[c])
        first[ranked[0]] += 1
        for c in ranked[:2]:
            top2[c] += 1
    np.testing.assert_array_equal(r.p_best, first / 3)
    np.testing.assert_array_equal(r.p_top3, top2 / 3)
    assert 0 < r.p_best.max() <= 1


def test_draws_files_and_their_errors(cm, tmp_path):
    case = cm.case
    nom = U.nominal_values(case)
    from cte_jax.sensitivity import case_parameters

    ps = case_parameters(cm, ("severity", "k_perm", "k_la", "k3_sa", "z_trm"))
    for n, v in zip(ps.names, ps.theta0, strict=True):  # the names infer writes
        assert nom[n] == v, n
    names = ("z_trm[downstream]", "severity[0]")
    th = np.array([[[1e8, 0.9], [2e8, 0.8]], [[3e8, 0.7], [4e8, 0.6]]])  # [2 chains, 2, p]
    np.savez(tmp_path / "draws.npz", names=np.array(names), theta=th,
             log_density=np.zeros((2, 2)), diverging=np.zeros((2, 2), bool))  # fmt: skip
    d = U.read_draws(tmp_path / "draws.npz")
    assert d.names == names and d.theta.shape == (4, 2) and list(d.chain) == [0, 0, 1, 1]
    U.check_draws(d, case)
    lines = ["chain,draw," + ",".join(names)] + [
        f"{c},{i},{float(th[c, i, 0])!r},{float(th[c, i, 1])!r}" for c in range(2) for i in range(2)]
    (tmp_path / "draws.csv").write_text("\n".join(lines) + "\n")
    dc = U.read_draws(tmp_path / "draws.csv")
    assert dc.names == names and np.array_equal(dc.theta, d.theta)
    (tmp_path / "plain.csv").write_text("severity[0]\n0.9\n0.8\n0.7\n")
    assert U.read_draws(tmp_path / "plain.csv").theta.shape == (3, 1)
    t = U.thin_draws(d, 2, seed=3)  # one draw from each half
    assert t.theta.shape == (2, 2) and t.chain[0] == 0 and t.chain[1] == 1
    assert len(U.thin_draws(d, 10)) == 4
    bad = {
        "unknown parameter(s) z_trm[upstream]": ("names", ("z_trm[upstream]", "severity[0]")),
        "expected [chains, draws, p]": ("theta", th[0]),
        "severity[0] outside [0, 1)": ("theta", th * np.array([1, 2.0])),
        "not supported": ("names", ("radius[3]", "severity[0]")),
    }
    for msg, (key, val) in bad.items():
        arrays = {"names": np.array(names), "theta": th, key: np.asarray(val)}
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(U.DrawsError, match=re.escape(msg)) as e:
            U.check_draws(U.read_draws(tmp_path / "bad.npz"), case)
        assert "\n" not in str(e.value)
    # a severity draw keeps the static structure (grid N) and moves the ring length
    m1 = U.draw_case_model(cm, {"severity[1]": 0.7, "k_perm[3]": 0.02}).model
    assert jax.tree_util.tree_structure(m1) == jax.tree_util.tree_structure(cm.model)
    v, L = int(cm.model.rings.vessel[1]), float(cm.model.rings.vessel_length[1])
    assert float(m1.network.length[v]) == pytest.approx(L - 0.25 * 0.7 * L, rel=1e-14)
    assert float(m1.network.length[int(cm.model.rings.vessel[0])]) == float(
        cm.model.network.length[int(cm.model.rings.vessel[0])])
    assert np.asarray(m1.webs.k_perm).tolist() == [0.009, 0.02]
    assert U.draw_case_model(cm, {"severity[1]": 0.9}).model is cm.model  # θ⁰: untouched
    (tmp_path / "ragged.csv").write_text("severity[0],k_perm[2]\n0.9,0.01\n0.8\n")
    with pytest.raises(U.DrawsError, match="ragged.csv:3"):
        U.read_draws(tmp_path / "ragged.csv")


@pytest.mark.slow  # compiles the solver 2-3 times: 1-2 min on 2 loaded cores
def test_draw_metric_function_under_jit_equals_single_runs(cm):
    """A draw with other Z_trm and k3^sa (trees refitted at the nominal poles) and the
    nominal draw, as one jitted vmapped batch vs jitted single runs per draw."""
    nom = U.nominal_values(cm.case)
    vals = [{}, {"z_trm[downstream]": 0.7 * nom["z_trm[downstream]"],
                 "k3_sa[other]": 1.3 * nom["k3_sa[other]"]}]  # fmt: skip
    plans = [bpa.make_plan(U.draw_case_model(cm, v)) for v in vals]
    assert not np.array_equal(np.asarray(plans[0].model.outlet.residues),
                              np.asarray(plans[1].model.outlet.residues))  # fmt: skip
    assert np.array_equal(np.asarray(plans[0].model.outlet.poles),
                          np.asarray(plans[1].model.outlet.poles))  # fmt: skip
    states, _, status = U.pre_treatment_states(plans, PRE)
    assert (status == 0).all()
    stack = U.DrawStack.build(plans)
    assert 0 < stack.n_varying
    fn = jax.jit(U.make_draw_metrics(stack, U.DrawStack.build(states), TREAT, n_lesions=4))
    rows = U.draw_rows(W[:1], 2)
    out = fn(jnp.asarray(rows))
    one = jax.jit(lambda p, w, s0: bpa.treatment_metrics(p, w, TREAT, initial=s0))
    for s in range(2):
        ref = one(plans[s], jnp.asarray(W[0]), states[s])
        assert int(out["draw"][s]) == s and int(out["status"][s]) == 0
        for k in ("mpap", "r_mpa", "ffr", "split_lpa"):
            np.testing.assert_allclose(np.asarray(out[k][s]), np.asarray(ref[k]), rtol=1e-11,
                                       atol=1e-12)  # fmt: skip
    assert abs(float(out["mpap"][1]) - float(out["mpap"][0])) > 1e-6  # the draws differ


# ------------------------------------------------------------------------------ the CLI


@pytest.fixture
def small_cli(tmp_path, monkeypatch):
    """`bpa --posterior` arguments on the small network (substituted in process)."""
    from cte_jax.commands import sweep

    monkeypatch.setattr(sweep, "_base", lambda args: (small_base(), LESIONS,
                                                      parametric_inflow(), "consistent"))
    combos = tmp_path / "combos.csv"
    combos.write_text("lesion_1,lesion_2\n0,1\n1,2\n2,3\n")
    return ["bpa", "--k", "2", "--combos", str(combos), "--chunk", "1", "--cpu-devices", "1",
            "--dt", repr(0.85 / STEPS), "--periods", "1", "--pre-max-periods", "2"]


def test_cli_bad_draws_fail_in_one_line_before_any_model(small_cli, tmp_path, capsys,
                                                         monkeypatch):
    from conftest import error_lines

    from cte_jax import case_model as cmod
    from cte_jax import cli

    def no_model(*a, **k):
        raise AssertionError("a model was built before the draws were checked")

    monkeypatch.setattr(cmod, "scenario", no_model)
    out = tmp_path / "o"
    np.savez(tmp_path / "u.npz", names=np.array(["z_trm[upstream]"]), theta=np.ones((1, 2, 1)))
    np.savez(tmp_path / "s.npz", names=np.array(["severity[0]", "k_perm[2]"]),
             theta=np.ones((2, 2, 3)))  # fmt: skip
    (tmp_path / "r.csv").write_text("chain,draw,severity[0]\n0,0,0.9\n0,1\n")
    cases = {"u.npz": "unknown parameter(s) z_trm[upstream]", "s.npz": "expected [chains",
             "r.csv": "r.csv:3", "missing.npz": "file not found"}  # fmt: skip
    for f, msg in cases.items():
        assert cli.main([*small_cli, "--posterior", str(tmp_path / f), "--out", str(out)]) == 1
        err = error_lines(capsys.readouterr().err)
        assert len(err) == 1 and msg in err[0], (f, err)
        assert not out.exists()
    assert cli.main([*small_cli, "--draws", "3", "--out", str(out)]) == 1
    assert "needs --posterior" in capsys.readouterr().err
    assert cli.main([*small_cli, "--posterior", str(tmp_path / "u.npz"), "--top", "2",
                     "--out", str(out)]) == 1  # fmt: skip
    assert not out.exists()


@pytest.mark.slow
def test_cli_posterior_run_and_resume(small_cli, tmp_path, capsys):
    import json

    from cte_jax import cli
    from cte_jax.treatment.search import read_results_csv

    cm = case_model(build_case(small_base(), "d", LESIONS), inflow=parametric_inflow(),
                    steps_per_period=STEPS)  # fmt: skip
    nom = U.nominal_values(cm.case)
    names = ["severity[0]", "z_trm[downstream]"]
    rows = [[nom[n] * f for n, f in zip(names, fs, strict=True)]
            for fs in ((1.0, 1.0), (0.95, 1.2), (1.05, 0.8), (1.0, 0.9))]  # fmt: skip
    lines = ["chain,draw," + ",".join(names)] + [
        f"{i // 2},{i % 2}," + ",".join(repr(x) for x in r) for i, r in enumerate(rows)]
    (tmp_path / "draws.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "u"
    argv = [*small_cli, "--posterior", str(tmp_path / "draws.csv"), "--draws", "2",
            "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    rk = (out / "uncertain_ranking.csv").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_draws_ranked"] == 2 and summary["n_treatments"] == 3
    res = read_results_csv(out / "posterior_results.csv")
    assert len(res["treatment"]) == 6 and set(res["draw"]) == {0, 1}
    assert (out / "figures" / "uncertain_ranking.png").stat().st_size > 0
    assert not (out / "search_rows.csv").exists()
    p = np.genfromtxt(out / "uncertain_ranking.csv", delimiter=",", names=True)
    assert p["p_best"].sum() == pytest.approx(1.0) and p["p_top3"].max() == 1.0
    # the per-treatment quantiles are those of the raw rows
    for row in np.atleast_1d(p):
        v = res["mpap"][res["candidate"] == row["treatment"]]
        assert row["mpap_median"] == pytest.approx(np.median(v), abs=1e-12)
    capsys.readouterr()
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    chunks[0].unlink()
    assert cli.main(argv) == 0  # resumes: recomputes one chunk, same ranking
    assert (out / "uncertain_ranking.csv").read_text() == rk


def test_rank_over_draws_counts_like_a_loop_and_excludes_failures():
    rng = np.random.default_rng(3)
    s_n, c_n, n = 40, 6, 5
    combos = np.array([[0, 1], [0, 2], [1, 3], [2, 4], [3, 4], [1, 4]])
    metrics = {"mpap": rng.normal(30, 2, (s_n, c_n)), "r_mpa": rng.normal(0.5, 0.05, (s_n, c_n)),
               "ffr": rng.uniform(0.5, 1, (s_n, c_n, n))}  # fmt: skip
    metrics["mpap"][:, 2] -= 1.5  # a likely winner
    ok = rng.uniform(size=(s_n, c_n)) > 0.15
    ok[5] = False  # a draw where everything failed
    metrics["mpap"][~ok] = np.nan  # as run_search reports failed members
    base = [{"mpap": 35.0 + s, "r_mpa": 0.6} for s in range(s_n)]
    for crit in ("mpap", "r_mpa"):
        r = U.rank_over_draws(metrics, ok, base, combos, rank_by=crit)
        first, top = np.zeros(c_n), np.zeros(c_n)
        for s in range(s_n):
            feas = sorted((metrics[crit][s, c], c) for c in range(c_n) if ok[s, c])
            if feas:
                first[feas[0][1]] += 1
            for _, c in feas[:3]:
                top[c] += 1
        np.testing.assert_array_equal(r.p_best, first / s_n)
        np.testing.assert_array_equal(r.p_top3, top / s_n)
        assert r.best[5] == -1
    # score: mean of the min-max normalised deltas of mpap and r_mpa over the feasible
    r = U.rank_over_draws(metrics, ok, base, combos, rank_by="score")
    first = np.zeros(c_n)
    for s in range(s_n):
        cs = [c for c in range(c_n) if ok[s, c]]
        if not cs:
            continue
        sc = np.zeros(len(cs))
        for crit in ("mpap", "r_mpa"):
            d = np.array([metrics[crit][s, c] - base[s][crit] for c in cs])
            sc += (d - d.min()) / (d.max() - d.min()) / 2
        first[cs[int(np.argmin(sc))]] += 1
    np.testing.assert_allclose(r.p_best, first / s_n, rtol=0, atol=0)
    np.testing.assert_array_equal(r.n_failed, (~ok).sum(axis=0))
    for c in range(c_n):
        v = metrics["mpap"][ok[:, c], c]
        np.testing.assert_array_equal(r.quantiles["mpap"][c], np.quantile(v, [0.05, 0.5, 0.95]))
        f = metrics["ffr"][ok[:, c], c, combos[c, 1]]
        np.testing.assert_array_equal(r.quantiles["ffr_lesion_2"][c],
                                      np.quantile(f, [0.05, 0.5, 0.95]))  # fmt: skip
    # best first: by P(best), then P(top 3)
    assert np.all(np.diff(r.p_best[r.order]) <= 0)
    with pytest.raises(ValueError, match="unknown ranking criterion"):
        U.rank_over_draws(metrics, ok, base, combos, rank_by="cost")


@pytest.mark.slow  # a forward-mode compile of the solver: about a minute on 2 loaded cores
def test_draw_metric_function_is_differentiable_in_w(cm):
    """d mPAP / dw of a (draw, treatment) member by forward mode = central differences."""
    nom = U.nominal_values(cm.case)
    plans = [bpa.make_plan(U.draw_case_model(cm, v))
             for v in ({}, {"severity[0]": 0.85, "z_trm[downstream]": 1.2 * nom["z_trm[downstream]"]})]  # fmt: skip
    states, _, _ = U.pre_treatment_states(plans, PRE)
    fn = U.make_draw_metrics(U.DrawStack.build(plans), U.DrawStack.build(states), TREAT,
                             n_lesions=4)  # fmt: skip

    def mpap(w):
        return fn(jnp.concatenate([w, jnp.array([0.0, 1.0])])[None])["mpap"][0]

    w0 = jnp.array([0.5, 0.3, 0.0, 0.2])
    v = jnp.array([1.0, -0.5, 0.25, 0.0])
    _, d = jax.jit(lambda w: jax.jvp(mpap, (w,), (v,)))(w0)
    f = jax.jit(mpap)
    h = 1e-4
    fd = (float(f(w0 + h * v)) - float(f(w0 - h * v))) / (2 * h)
    assert abs(float(d)) > 1e-3
    assert float(d) == pytest.approx(fd, rel=1e-4)


def test_top_k_of_a_nominal_search(tmp_path):
    """`--top K --from DIR`: the K best successful rows of bpa_results.csv by the criterion."""
    import argparse

    from cte_jax.commands._common import CommandError
    from cte_jax.commands.bpa_posterior import _candidates

    d = tmp_path / "nominal"
    d.mkdir()
    rows = [("0,1", 1, 0, 30.0), ("0,2", 1, 0, 28.0), ("1,2", 0, 2, "nan"), ("1,3", 1, 0, 29.0),
            ("2,3", 1, 0, 31.0)]  # fmt: skip
    (d / "bpa_results.csv").write_text(
        "treatment,lesion_1,lesion_2,ok,status,mpap\n"
        + "".join(f"{i},{les},{ok},{st},{m}\n" for i, (les, ok, st, m) in enumerate(rows)))
    args = argparse.Namespace(top=3, from_dir=str(d), combos=None, rank_by=None, k=2)
    assert _candidates(args, 4).tolist() == [[0, 2], [1, 3], [0, 1]]
    args.rank_by = "kl"
    with pytest.raises(CommandError, match="no kl column"):
        _candidates(args, 4)
    args.rank_by, args.from_dir = None, str(tmp_path)
    with pytest.raises(CommandError, match="no bpa_results.csv"):
        _candidates(args, 4)
