"""Virtual BPA physics (cte_jax.treatment.bpa): the treated model as a function of w.

A small synthetic network (15 base vessels, 2 ring + 2 web lesions, case d) at a
coarse time step keeps every simulation to a couple of seconds: treatments in one
batch equal the same treatments run one by one, w = 0 is case d, w = 1 equals the
treated inputs built by hand, the gradient in w matches central differences.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax.case_model import case_model, mpa_mean_mmhg, with_lesion_values
from cte_jax.inflow import parametric_inflow
from cte_jax.model import tree_outlet
from cte_jax.network import Network
from cte_jax.outlets import Resistance
from cte_jax.scenarios import Lesion, build_case
from cte_jax.solver import SolverSettings, simulate
from cte_jax.treatment import bpa

STEPS = 4096
SETTINGS = SolverSettings(steps_per_period=STEPS, fixed_periods=2)


def small_base() -> Network:
    """MPA → LPA/RPA → 4 → 8 terminals; coarse grid (h = 0.5 cm) for a cheap CFL."""
    d = [[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14]] + [[]] * 8
    length = [4.0, 3.0, 3.0] + [3.0] * 4 + [2.5] * 8
    radius = [1.4, 1.0, 1.0] + [0.7] * 4 + [0.45] * 8
    return Network.build(length, radius, d, points_per_cm=2)


# ring on the LPA and on one of its daughters (vessels below both), a web whose
# downstream set is two terminals, a web on a terminal (nothing below it)
LESIONS = (Lesion("ring", 1, 0.9), Lesion("ring", 3, 0.9), Lesion("web", 5, 0.009),
           Lesion("web", 14, 0.009))  # fmt: skip


@pytest.fixture(scope="module")
def cm():
    case = build_case(small_base(), "d", LESIONS)
    return case_model(case, inflow=parametric_inflow(), steps_per_period=STEPS)


@pytest.fixture(scope="module")
def plan(cm):
    return bpa.make_plan(cm)


@pytest.fixture(scope="module")
def plan_recompute(cm):
    return bpa.make_plan(cm, outlet_mode="recompute")


@pytest.fixture(scope="module")
def single(plan):
    return jax.jit(lambda w: bpa.treatment_metrics(plan, w, SETTINGS))


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


def test_plan_structure(cm, plan):
    case = cm.case
    # lesion 0 (LPA ring): LPA's daughter 4 and everything below the LPA except ring 3
    below = np.asarray(plan.below) > 0
    assert below.shape == (4, cm.model.n_vessels)
    assert set(np.flatnonzero(below[0])) == {v for v in case.downstream if v in
                                             cm.model.network.topology.downstream(1)}
    assert set(np.flatnonzero(below[1])) <= set(np.flatnonzero(below[0]))  # below both rings
    assert below[1].any() and below[2].any() and not below[3].any()
    np.testing.assert_allclose(np.asarray(plan.severity1), 0.5)
    np.testing.assert_allclose(np.exp(np.asarray(plan.log_k1)), 0.05)
    r_base = np.asarray(case.base_network.radius)[np.asarray(case.base_of)]
    restored = below.any(axis=0)
    np.testing.assert_allclose(np.asarray(plan.radius1)[restored], 0.9 * r_base[restored])
    sig = np.asarray(bpa.restoration(plan, jnp.asarray([0.5, 0.5, 0.0, 0.0])))
    v_both = np.flatnonzero(below[1])[0]
    v_one = np.flatnonzero(below[0] & ~below[1])[0]
    assert sig[v_both] == pytest.approx(0.75) and sig[v_one] == pytest.approx(0.5)


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_weights_zero_is_case_d(cm, plan, single):
    m0 = bpa.treated_model(plan, jnp.zeros(4))
    assert _leaves_equal(m0, cm.model)
    sol = jax.jit(lambda m: simulate(m, settings=SETTINGS))(cm.model)
    out = single(jnp.zeros(4))
    assert int(out["status"]) == 0
    # identical inputs; the two compiled programs may differ in the last bit
    assert float(out["mpap"]) == pytest.approx(float(mpa_mean_mmhg(cm.model, sol)), abs=1e-12)
    np.testing.assert_allclose(np.asarray(out["ffr"]), np.asarray(cm.lesion_ffr(sol)),
                               rtol=0, atol=1e-13)


def _hand_treated(cm, treat: set[int]):
    """Treated inputs built by hand from the case: severity, K_perm, radii, Eh/r0, trees."""
    case, m = cm.case, cm.model
    topo = case.network.topology
    sev = np.asarray(m.rings.severity).copy()
    ls = np.asarray(m.rings.length).copy()
    kp = np.asarray(m.webs.k_perm).copy()
    for k, i in enumerate(m.rings.index):
        if i in treat:
            sev[k], ls[k] = 0.5, 0.25 * 0.5 * float(m.rings.vessel_length[k])
    for k, i in enumerate(m.webs.index):
        if i in treat:
            kp[k] = 0.05
    r = np.asarray(m.network.radius).copy()
    r_base = np.asarray(case.base_network.radius)[np.asarray(case.base_of)]
    down = set(case.downstream)
    for i in treat:
        for v in topo.downstream(case.first_of[case.lesions[i].vessel]):
            if v in down:
                r[v] = 0.9 * r_base[v]
    tr = case.trees
    net = m.network.with_geometry(radius=jnp.asarray(r))
    out = tree_outlet(net, inflow=m.inflow, steps_per_period=STEPS, k_sa=(tr.k1, tr.k2, tr.k3),
                      z_trm=tr.z_trm, alpha=tr.alpha, beta=tr.beta, r_min=tr.r_min,
                      convention=m.convention, poles=m.outlet.poles)  # fmt: skip
    hand = eqx.tree_at(lambda x: (x.network, x.ehr, x.outlet), m,
                       (net, case.stiffness(jnp.asarray(r)), out))  # fmt: skip
    return with_lesion_values(hand, severity=sev, ring_length=ls, k_perm=kp)


@pytest.mark.slow  # 23 s; CI runs it
@pytest.mark.parametrize("treat", [{0, 1, 2}, {1}])
def test_weights_one_match_hand_built_inputs(cm, plan, single, treat):
    w = jnp.asarray([1.0 if i in treat else 0.0 for i in range(4)])
    hand = _hand_treated(cm, treat)
    got = bpa.treated_model(plan, w)
    for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(hand), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-10, atol=1e-14)
    sol = jax.jit(lambda m: simulate(m, settings=SETTINGS))(hand)
    out = single(w)
    assert int(out["status"]) == 0 and int(sol.status) == 0
    assert abs(float(out["mpap"]) - float(mpa_mean_mmhg(hand, sol))) <= 1e-8
    # the treatment did something: the treated rings' FFR rose (a treated web's FFR may
    # fall: its restored downstream vessels draw more flow through it)
    base = single(jnp.zeros(4))
    for i in treat & {0, 1}:
        assert float(out["ffr"][i]) > float(base["ffr"][i])


def test_recompute_and_interpolate_outlets_agree_at_0_and_1(cm, plan, plan_recompute):
    p2 = plan_recompute
    assert _leaves_equal(bpa.treated_model(p2, jnp.zeros(4)), cm.model)  # w = 0: case d
    for w in (jnp.asarray([1.0, 0.0, 1.0, 0.0]), jnp.ones(4)):
        a, b = bpa.treated_model(plan, w).outlet, bpa.treated_model(p2, w).outlet
        np.testing.assert_allclose(np.asarray(a.residues), np.asarray(b.residues),
                                   rtol=1e-9, atol=1e-12 * float(np.abs(a.residues).max()))
    # in between: linear in admittance vs exact tree, close but not equal
    w = jnp.full(4, 0.5)
    a, b = bpa.treated_model(plan, w).outlet, bpa.treated_model(p2, w).outlet
    rel = np.max(np.abs(np.asarray(a.direct) - np.asarray(b.direct)) / np.abs(np.asarray(b.direct)))
    assert 0 < rel < 0.1


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_batch_equals_single_runs_and_compiles_once(plan, single):
    traces = []
    fn = bpa.make_batch_metrics(plan, SETTINGS)

    @jax.jit
    def batch(w):
        traces.append(1)
        return fn(w)

    rows = [[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
            [1, 1, 0, 1], [0.3, 0.7, 0.2, 0.9], [1, 1, 1, 1]]  # fmt: skip
    w = jnp.asarray(rows, dtype=float)
    out = batch(w)
    out2 = batch(w[::-1])
    assert len(traces) == 1
    for b in range(8):
        one = single(w[b])
        assert abs(float(out["mpap"][b]) - float(one["mpap"])) <= 1e-8
        np.testing.assert_allclose(np.asarray(out["ffr"][b]), np.asarray(one["ffr"]), atol=1e-10)
        assert float(out2["mpap"][7 - b]) == pytest.approx(float(out["mpap"][b]), abs=1e-8)
    assert np.all(np.asarray(out["status"]) == 0)
    assert len(set(np.round(np.asarray(out["mpap"]), 6))) == 8  # every treatment differs


def _mpap(plan):
    def mpap(w):
        return bpa.treatment_metrics(plan, w, SETTINGS)["mpap"]

    return mpap


@pytest.mark.slow
def test_directional_derivative_matches_central_differences(plan, single):
    """Forward mode (~2.5 min on 2 cores): d mPAP/dw · v at w = 0, 1 finite, and = FD inside."""
    jvp = jax.jit(lambda w, v: jax.jvp(_mpap(plan), (w,), (v,))[1])
    v = jnp.asarray([0.5, -0.3, 0.7, 0.4])
    for w in (jnp.zeros(4), jnp.ones(4)):
        assert np.isfinite(float(jvp(w, v)))
    w0 = jnp.asarray([0.4, 0.6, 0.3, 0.5])
    eps = 1e-4
    fd = (float(single(w0 + eps * v)["mpap"]) - float(single(w0 - eps * v)["mpap"])) / (2 * eps)
    d = float(jvp(w0, v))
    assert d == pytest.approx(fd, rel=1e-4, abs=1e-7)
    assert abs(d) > 1e-3


@pytest.mark.slow
def test_reverse_mode_gradient_in_w(plan, single):
    """jax.grad of mPAP w.r.t. w (checkpointed reverse mode, ~5 min on 2 cores)."""
    g = jax.jit(jax.grad(_mpap(plan)))
    for w in (jnp.zeros(4), jnp.ones(4)):
        assert np.all(np.isfinite(np.asarray(g(w))))
    w0 = jnp.asarray([0.4, 0.6, 0.3, 0.5])
    grad = np.asarray(g(w0))
    v = np.asarray([0.5, -0.3, 0.7, 0.4])
    eps = 1e-4
    fd = (float(single(w0 + eps * v)["mpap"]) - float(single(w0 - eps * v)["mpap"])) / (2 * eps)
    assert grad @ v == pytest.approx(fd, rel=1e-4, abs=1e-7)
    assert np.abs(grad).max() > 0


def test_plan_errors(cm):
    with pytest.raises(ValueError, match="outlet_mode"):
        bpa.make_plan(cm, outlet_mode="nearest")
    with pytest.raises(ValueError, match="ring_severity"):
        bpa.BPADefinition(ring_severity=1.0)
    res = Resistance(resistance=jnp.full(len(cm.model.network.terminals), 1e4))
    other = dataclasses.replace(cm, model=eqx.tree_at(lambda m: m.outlet, cm.model, res))
    with pytest.raises(ValueError, match="TreePoles"):
        bpa.make_plan(other)


# ----------------------------------------------------------------------------- CLI


def _cli(argv):
    import argparse

    from cte_jax.commands import bpa as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    return cmd.run(p.parse_args(argv))


def _reference_dir(tmp_path):
    """The small base network in the reference text layout, lesions.csv and a QIN file."""
    from cte_jax.io.reference_text import write_reference_inputs

    net = small_base()
    case_dir = tmp_path / "inputs" / "normotensive"
    # the reference reader grids at 8 points/cm: same lengths and radii
    write_reference_inputs(Network.build(np.asarray(net.length), np.asarray(net.radius),
                                         [list(d) for d in net.topology.daughters]), case_dir)
    rows = ["type,vessel,value"] + [f"{les.kind},{les.vessel},{les.value}" for les in LESIONS]
    (tmp_path / "inputs" / "lesions.csv").write_text("\n".join(rows) + "\n")
    q = np.asarray(parametric_inflow().samples)
    (tmp_path / "inputs" / "QIN.dat").write_text("\n".join(f"{x:.17g}" for x in q) + "\n")
    return case_dir, tmp_path / "inputs" / "QIN.dat"


def test_cli_rejects_bad_arguments(tmp_path):
    from cte_jax.commands._common import CommandError

    case_dir, qin = _reference_dir(tmp_path)
    base = ["--network", str(case_dir), "--inflow", str(qin), "--out", str(tmp_path / "o")]
    with pytest.raises(CommandError, match="--k"):
        _cli(base + ["--k", "5"])
    bad = tmp_path / "combos.csv"
    bad.write_text("0,1\n0,4\n")
    with pytest.raises(CommandError, match="combos.csv"):
        _cli(base + ["--k", "2", "--combos", str(bad)])
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_search_resumes_to_the_same_csv(tmp_path):
    import json

    case_dir, qin = _reference_dir(tmp_path)
    combos = tmp_path / "combos.csv"
    combos.write_text("lesion_1,lesion_2\n0,1\n1,2\n2,3\n")
    out = tmp_path / "bpa"
    argv = ["--network", str(case_dir), "--inflow", str(qin), "--k", "2", "--combos",
            str(combos), "--chunk", "2", "--dt", str(0.85 / 12288), "--periods", "1",
            "--pre-max-periods", "3", "--out", str(out)]  # fmt: skip
    assert _cli(argv) == 0
    csv1 = (out / "bpa_results.csv").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_treatments"] == 3 and summary["best"]["score"] is not None
    assert summary["best"]["mpap"]["mpap"] <= min(summary["baseline"]["mpap"] + 1e-9, 1e9)
    for f in ("lesions.png", "mpa_pressure.png", "wia.png"):
        assert (out / "figures" / f).stat().st_size > 0
    # the figures' post-treatment run is the search's member of the best treatment (issue 20)
    fig = summary["figures"]
    assert summary["figures_note"] is None and fig["ok"] and fig["status"] == "ok"
    assert fig["treatment"] == summary["best"]["score"]["treatment"]
    assert fig["mpap"] == pytest.approx(fig["search_mpap"], abs=1e-9)
    assert fig["max_abs_diff_vs_search"] <= 1e-9
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 2
    chunks[0].unlink()
    assert _cli(argv) == 0
    assert (out / "bpa_results.csv").read_text() == csv1
    assert not list(out.glob(".*tmp*"))


# ----------------------------------------------------------------------------- one truth
# The figure run of `cte-jax bpa` and every member of the search are one computation,
# `treatment_solution` (treated model, warm start rescaled to it, simulate). Before,
# the figure run warm-started the treated model from the untreated state without the
# rescaling, failed (NON_FINITE on the built-in network) and was drawn as "post-BPA"
# (issue 20): these tests run a warm-started treatment both ways.

WARM = SolverSettings(steps_per_period=STEPS, fixed_periods=1)


@pytest.fixture(scope="module")
def pre(plan):
    return bpa.pre_treatment_state(plan, SETTINGS)


def _single_vs_search(plan, settings, initial, weights, *, chunk_size, perfusion=None,
                      rtol=1e-10):
    """Every metric and the status of each treatment, single (jit of treatment_solution)
    vs. its `run_search` member (vmapped make_batch_metrics, chunked, last chunk padded)."""
    from cte_jax.treatment import run_search

    fn = bpa.make_batch_metrics(plan, settings, initial=initial, perfusion=perfusion)
    res = run_search(fn, np.asarray(weights, dtype=float), chunk_size=chunk_size,
                     out_dir=None, progress=False)  # fmt: skip
    one = jax.jit(lambda p, w, s0: bpa.treatment_solution(p, w, settings, initial=s0))
    worst = 0.0
    for b, w in enumerate(weights):
        m, sol = one(plan, jnp.asarray(w, dtype=float), initial)
        got = bpa.solution_metrics(plan, m, sol, perfusion=perfusion)
        assert int(got["status"]) == int(res.status[b]) == 0, b
        assert bool(res.ok[b])
        assert set(got) == set(res.metrics) | {"status"}
        for k, v in res.metrics.items():
            x, y = np.asarray(got[k]), np.asarray(v[b])
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=f"row {b}: {k}")
            if np.issubdtype(x.dtype, np.floating):
                worst = max(worst, float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-300))))
    return res, worst


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_single_treatment_solution_equals_its_search_member(plan, pre):
    """Warm-started, 3 treatments in chunks of 2 (the last padded), every metric."""
    weights = [[1, 1, 1, 0], [0, 1, 0, 1], [1, 0, 1, 1]]
    res, worst = _single_vs_search(plan, WARM, pre.final_state, weights, chunk_size=2)
    assert worst <= 1e-10
    assert len(set(np.round(res.metrics["mpap"], 8))) == 3  # the treatments differ


def test_treatment_metrics_is_solution_metrics_of_treatment_solution(plan, pre):
    """The same traced program: treatment_metrics adds nothing to treatment_solution."""
    w = jnp.asarray([1.0, 0.0, 1.0, 0.0])
    a = jax.make_jaxpr(lambda w: bpa.treatment_metrics(plan, w, WARM, initial=pre.final_state))(w)
    b = jax.make_jaxpr(lambda w: bpa.solution_metrics(
        plan, *bpa.treatment_solution(plan, w, WARM, initial=pre.final_state)))(w)
    assert str(a) == str(b)


def _failed(sol, code=2):
    """`sol` as the solver reports a failed run (status NON_FINITE, arrays frozen)."""
    return eqx.tree_at(lambda s: s.status, sol, jnp.asarray(code, dtype=sol.status.dtype))


def _capture_figures(monkeypatch):
    """{file name: figure} of every figure saved (the figures stay inspectable)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    saved = {}
    orig = Figure.savefig

    def savefig(self, fname, *a, **k):
        saved[getattr(fname, "name", str(fname))] = self
        return orig(self, fname, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


@pytest.mark.parametrize("failed", [False, True])
def test_bpa_figures_do_not_draw_a_failed_post_run(tmp_path, monkeypatch, cm, plan, pre, failed):
    from cte_jax.commands import bpa as cmd

    w = jnp.asarray([1.0, 1.0, 0.0, 0.0])
    post_m = bpa.treated_model(plan, w)
    post = _failed(pre) if failed else pre  # pre's arrays stand in for a post run here
    saved = _capture_figures(monkeypatch)
    cmd._figures(tmp_path, plan, pre, post, post_m, {0, 1}, cm, None, None, None, None)
    assert {"lesions.png", "mpa_pressure.png", "wia.png"} <= set(saved)
    ax = saved["mpa_pressure.png"].axes[0]
    labels = [ln.get_label() for ln in ax.get_lines()]
    wia = saved["wia.png"]
    wia_labels = {ln.get_label() for a in wia.axes for ln in a.get_lines()}
    if failed:
        assert labels == ["pre-BPA"]
        assert "FAILED (status non_finite)" in ax.get_title()
        assert "FAILED (status non_finite)" in wia.get_suptitle()
        assert not any("post" in lab for lab in wia_labels)
    else:
        assert labels == ["pre-BPA", "post-BPA"] and "FAILED" not in ax.get_title()
        assert any("post-BPA" in lab for lab in wia_labels)
    assert (tmp_path / "figures" / "mpa_pressure.png").stat().st_size > 0


def test_bpa_figure_run_check_flags_a_failed_or_different_run(plan, pre):
    from cte_jax.commands import bpa as cmd

    row = {k: np.asarray(v)[None] for k, v in
           bpa.solution_metrics(plan, plan.model, pre).items() if k != "status"}  # fmt: skip
    entry, note = cmd._figure_run_check(pre, 0, row, 0, plan, plan.model, None)
    assert entry["ok"] and entry["status"] == "ok" and note is None
    assert entry["max_abs_diff_vs_search"] == 0.0
    entry, note = cmd._figure_run_check(_failed(pre), 0, row, 0, plan, plan.model, None)
    assert not entry["ok"] and entry["status"] == "non_finite" and entry["mpap"] is None
    assert "FAILED (status non_finite)" in note and "not drawn" in note
    other = dict(row, mpap=row["mpap"] + 1e-3)
    entry, note = cmd._figure_run_check(pre, 0, other, 0, plan, plan.model, None)
    assert entry["ok"] and "differs from its search row" in note


@pytest.mark.slow
@pytest.mark.parametrize("network", ["builtin", "reference"])
def test_single_equals_search_member_on_full_networks(request, network):
    """Built-in and reference networks, case d, as `cte-jax bpa --fixed-periods 2` builds
    them (sweep._base, the KL baseline included), at the command's step (`--dt auto`
    for the consistent built-in network, T/16384 for the reference): 3 warm-started
    treatments single vs. batched (chunks of 2), every metric and the status."""
    import argparse

    from cte_jax.case_model import scenario
    from cte_jax.commands import bpa as cmd
    from cte_jax.commands._common import resolve_steps, scenario_cfl_model
    from cte_jax.commands.sweep import _base

    args = argparse.Namespace(network=None, inflow=None, lesions=None, convention=None,
                              dt=None)  # fmt: skip
    if network == "reference":
        d = request.getfixturevalue("colebank_dir")
        args.network, args.inflow = str(d / "inputs" / "normotensive"), str(d / "inputs" / "QIN.dat")
    base, lesions, inflow, conv = _base(args)
    steps = resolve_steps(args, inflow.period, conv,
                          scenario_cfl_model("d", base, lesions, inflow, conv), "bpa")
    cm = scenario("d", base, lesions, inflow=inflow, steps_per_period=steps, convention=conv,
                  outlet_kind="fast")  # fmt: skip
    plan = bpa.make_plan(cm)
    warm_up = SolverSettings(steps_per_period=steps, fixed_periods=3)
    pre = bpa.pre_treatment_state(plan, warm_up)
    assert int(pre.status) == 0
    geo, lungs = cmd._tissue(args, base)
    perfusion, normo = bpa.normotensive_baseline(cm, lungs, base_network=geo, settings=warm_up)
    assert int(normo.status) == 0
    n = len(lesions)
    weights = np.zeros((3, n))
    for b, row in enumerate(([0, 1, 2], [3, n // 2, n - 1], [1, 4, 9])):
        weights[b, row] = 1.0
    settings = SolverSettings(steps_per_period=steps, fixed_periods=2)
    res, worst = _single_vs_search(plan, settings, pre.final_state, weights, chunk_size=2,
                                   perfusion=perfusion, rtol=1e-9)  # fmt: skip
    assert "kl" in res.metrics and np.all(res.metrics["mpap"] < float(
        bpa.solution_metrics(plan, plan.model, pre)["mpap"]))  # treating lowers mPAP
    print(f"{network}: largest relative single/search difference {worst:.2e}")
