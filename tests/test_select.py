"""Gradient-driven lesion selection (cte_jax.treatment.select) against exhaustive search.

Two synthetic families of smooth, non-separable objectives J(w), w ∈ [0,1]ⁿ, stand
in for the simulation (generated here, seeded):

- *saturation* (as in the brief): lesions sit on P paths; each path's benefit is a
  sigmoid of the treated "benefit mass" on it (diminishing returns of treating a
  second lesion on the same path), plus a convex quadratic with interactions and
  a linear per-lesion term;
- *series network*: paths of lesions in series feed parallel territories; J is the
  mean pressure of the parallel network plus a KL heterogeneity of the flow split
  (complementarity: one treated lesion of a series barely helps).

The exhaustive optimum over all C(n, k) subsets is computed in each test.
"""

from __future__ import annotations

import itertools
import math

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

import cte_jax  # noqa: F401  (float64)
from cte_jax.treatment.select import (
    exhaustive_search,
    indicator,
    select_lesions,
    solve_subproblem,
)

K = 3


def _saturation(w, prm):
    x = prm["P"] @ (prm["b"] * w)
    x0, s = 0.5, 0.35
    sat = prm["cap"] * (jax.nn.sigmoid((x - x0) / s) - jax.nn.sigmoid(-x0 / s))
    return 10.0 + prm["h"] @ w + 0.5 * w @ prm["Q"] @ w - jnp.sum(sat)


def saturation_params(seed: int, n: int = 12, paths: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    path = rng.permutation(np.arange(n) % paths)
    P = np.zeros((paths, n))
    P[path, np.arange(n)] = 1.0
    b = rng.uniform(0.4, 1.6, n)
    cap = rng.uniform(1.0, 3.0, paths)
    M = rng.normal(size=(n, n)) / np.sqrt(n)
    h = rng.uniform(-0.2, 0.4, n)
    return {"P": P, "b": b, "cap": cap, "Q": 0.3 * M @ M.T, "h": h}


def _series_network(w, prm):
    G = 1.0 / (prm["R0"] + prm["P"] @ (prm["r"] * (1.0 - 0.8 * w)))
    q = G / jnp.sum(G)
    share = prm["share"]
    return 1.0 / jnp.sum(G) + 0.5 * jnp.sum(share * jnp.log(share / q))


def series_network_params(seed: int, n: int = 12, paths: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    path = rng.permutation(np.arange(n) % paths)
    P = np.zeros((paths, n))
    P[path, np.arange(n)] = 1.0
    r = rng.uniform(0.5, 3.0, n)
    R0 = rng.uniform(0.5, 1.5, paths)
    share = rng.dirichlet(np.ones(paths) * 3)
    return {"P": P, "r": r, "R0": R0, "share": share}


def saturation_problem(seed: int, n: int = 12, paths: int = 4):
    """J(w) as a closure (for tests that need a plain one-argument objective)."""
    prm = saturation_params(seed, n, paths)
    return lambda w: _saturation(w, prm)


def gap(j0: float, found: float, best: float) -> float:
    """Shortfall as a fraction of the best achievable improvement over no treatment."""
    return (found - best) / (j0 - best)


# ----------------------------------------------------------------------------- optimality


@pytest.mark.parametrize("seed", range(5))
def test_scp_finds_exhaustive_optimum_n12(seed):
    """Within 1 % of the optimal improvement with ≤ 10 % of the 220 exhaustive evaluations."""
    n = 12
    prm = saturation_params(seed, n)
    ex = exhaustive_search(_saturation, K, n, args=prm)
    assert ex.n_objective_evals == math.comb(n, K) == 220
    budget = ex.n_objective_evals // 10  # 22 forward simulations
    res = select_lesions(_saturation, K, n, args=prm, max_evaluations=budget)
    g = gap(float(_saturation(jnp.zeros(n), prm)), res.objective, ex.objective)
    print(
        f"seed {seed}: {res.summary()} | exhaustive {list(ex.indices)} J = {ex.objective:.6g} "
        f"({ex.n_objective_evals}) | gap {g:.2e} exact={res.indices == ex.indices}"
    )
    assert len(res.indices) == K and len(set(res.indices)) == K
    assert res.objective == pytest.approx(float(_saturation(jnp.asarray(res.w), prm)), rel=1e-12)
    assert g <= 0.01
    assert res.n_objective_evals <= budget


@pytest.mark.parametrize("seed", range(3))
def test_scp_paper_size_n20(seed):
    """n = 20, k = 3 as in the paper: ≤ 10 % of 1140 simulations, gradients included."""
    n = 20
    prm = saturation_params(seed, n, paths=6)
    ex = exhaustive_search(_saturation, K, n, args=prm)
    res = select_lesions(_saturation, K, n, args=prm)
    g = gap(float(_saturation(jnp.zeros(n), prm)), res.objective, ex.objective)
    print(f"seed {seed}: {res.summary()} | exhaustive J = {ex.objective:.6g} | gap {g:.2e}")
    assert g <= 0.01
    assert res.simulation_equivalents <= 0.1 * math.comb(n, K)


def test_series_network_family_success_rate():
    """Complementary (series) lesions are hard for any local method: measured rate."""
    n, hits, evals, greedy_hits = 12, 0, [], 0
    for seed in range(10):
        prm = series_network_params(seed, n)
        j0 = float(_series_network(jnp.zeros(n), prm))
        ex = exhaustive_search(_series_network, K, n, args=prm)
        res = select_lesions(_series_network, K, n, args=prm, max_evaluations=22)
        gr = select_lesions(_series_network, K, n, args=prm, method="greedy_eval")
        hits += gap(j0, res.objective, ex.objective) <= 0.01
        greedy_hits += gap(j0, gr.objective, ex.objective) <= 0.01
        evals.append(res.n_objective_evals)
    print(
        f"series network: SCP within 1 % in {hits}/10 (evals {min(evals)}–{max(evals)}), "
        f"evaluation-greedy ({gr.n_objective_evals} evals) in {greedy_hits}/10"
    )
    assert hits >= 7
    assert hits >= greedy_hits
    assert max(evals) <= 22


# ----------------------------------------------------------------------------- counting


def test_counts_are_independent_and_jit_is_used():
    n = 12
    base = saturation_problem(7, n)
    runs = {"n": 0}
    traces = {"n": 0}

    def bump(_):
        runs["n"] += 1

    def J(w):
        traces["n"] += 1  # Python side effect: runs at trace time only
        jax.debug.callback(bump, w)  # runs once per simulated w (also under vmap)
        return base(w)

    res = select_lesions(J, K, n)
    assert runs["n"] == res.n_objective_evals
    assert res.n_gradient_evals >= 1
    assert res.simulation_equivalents == res.n_objective_evals + 2.0 * res.n_gradient_evals
    # jit + value_and_grad + vmap: a handful of traces for many evaluations.
    assert traces["n"] <= 4 < res.n_objective_evals
    # Every reported candidate's objective is the true one at its 0/1 point.
    for c in res.candidates:
        assert c.objective == pytest.approx(float(base(jnp.asarray(indicator(c.indices, n)))))
    # Accepted steps never increase the objective; radii stay positive.
    objs = [res.trajectory[0].objective] + [s.objective for s in res.trajectory]
    assert all(b <= a + 1e-12 for a, b in zip(objs, objs[1:]))
    assert all(s.radius > 0 for s in res.trajectory)
    for s in res.trajectory:
        assert np.all(s.w >= -1e-9) and np.all(s.w <= 1 + 1e-9)
        assert s.w.sum() == pytest.approx(K, abs=1e-7)


def test_budget_cap_is_respected():
    n = 12
    J = saturation_problem(1, n)
    res = select_lesions(J, K, n, max_evaluations=6)
    assert res.n_objective_evals <= 6
    assert len(res.indices) == K and math.isfinite(res.objective)
    assert "max_evaluations" in res.message


def test_progress_reports_every_evaluation_and_the_best_value():
    n = 12
    prm = saturation_params(2, n)
    seen = []
    res = select_lesions(_saturation, K, n, args=prm, max_evaluations=22,
                         progress=lambda n_obj, n_grad, best: seen.append((n_obj, n_grad, best)))
    counts = [c for c, _, _ in seen]
    assert counts == sorted(counts) and counts[-1] == res.n_objective_evals
    assert seen[-1][1] == res.n_gradient_evals
    bests = [b for _, _, b in seen]
    assert all(b2 <= b1 for b1, b2 in zip(bests, bests[1:]))  # the best so far never rises
    assert bests[-1] <= res.objective + 1e-12


def test_baselines_counts():
    n = 12
    J = saturation_problem(2, n)
    g = select_lesions(J, K, n, method="greedy")
    assert g.n_gradient_evals == K and g.n_objective_evals == K + 1
    e = select_lesions(J, K, n, method="greedy_eval")
    assert e.n_gradient_evals == 0 and e.n_objective_evals == 12 + 11 + 10
    m = select_lesions(J, K, n, method="milp")
    assert len(m.indices) == K
    assert m.trajectory
    for s in m.trajectory:  # MILP trial points have at most k treated lesions
        assert np.count_nonzero(s.trial_w > 1e-9) <= K
    print(g.summary(), e.summary(), m.summary(), sep="\n")


def test_nan_region_is_rejected():
    n = 10
    base = saturation_problem(3, n)

    def J(w):  # undefined when lesion 0 is more than half treated
        return jnp.where(w[0] > 0.5, jnp.nan, base(w))

    res = select_lesions(J, K, n)
    assert 0 not in res.indices and math.isfinite(res.objective)


def test_invalid_arguments():
    J = saturation_problem(0, 12)
    with pytest.raises(ValueError, match="0 < k < n"):
        select_lesions(J, 12, 12)
    with pytest.raises(ValueError, match="method"):
        select_lesions(J, K, 12, method="anneal")
    with pytest.raises(ValueError, match="sum to k"):
        select_lesions(J, K, 12, w0=np.full(12, 0.5))


# ----------------------------------------------------------------------------- subproblems


def _lp_given_support(g, w, support, radius):
    """min g·x over 0 ≤ x ≤ 1_S, ‖x − w‖₁ ≤ Δ as a scipy LP in (x, t)."""
    n = g.size
    ub = np.zeros(n)
    ub[list(support)] = 1.0
    c = np.concatenate([g, np.zeros(n)])
    eye = np.eye(n)
    A = np.block([[eye, -eye], [-eye, -eye], [np.zeros((1, n)), np.ones((1, n))]])
    b = np.concatenate([w, -w, [radius]])
    res = linprog(c, A_ub=A, b_ub=b, bounds=[(0, u) for u in ub] + [(0, None)] * n)
    return res.fun if res.status == 0 else math.inf


@pytest.mark.parametrize("case", range(4))
def test_milp_subproblem_respects_cardinality_and_is_optimal(case):
    rng = np.random.default_rng(100 + case)
    n = 8
    g = rng.normal(size=n)
    if case % 2 == 0:  # a 0/1 iterate with k treated lesions
        w = indicator(rng.choice(n, K, replace=False), n)
    else:  # a fractional iterate with at most k non-zeros
        w = np.zeros(n)
        w[rng.choice(n, K, replace=False)] = rng.uniform(0.2, 0.9, K)
    radius = [2.0, 1.3, 0.7, math.inf][case]
    sol = solve_subproblem(g, w, K, radius, cardinality=True)
    assert sol.z is not None and int(sol.z.sum()) == K  # exactly k, integral
    assert set(np.unique(sol.z)) <= {0, 1}
    assert np.all(sol.w <= sol.z + 1e-9) and np.count_nonzero(sol.w > 1e-9) <= K
    assert np.all(sol.w >= 0) and np.all(sol.w <= 1)
    if math.isfinite(radius):
        assert np.abs(sol.w - w).sum() <= radius + 1e-7
    # Brute force over all supports: the MILP value is the best LP over supports.
    r_lp = radius if math.isfinite(radius) else 2.0 * n
    brute = min(_lp_given_support(g, w, S, r_lp) for S in itertools.combinations(range(n), K))
    assert float(g @ sol.w) == pytest.approx(brute, abs=1e-7)
    assert sol.predicted == pytest.approx(-(g @ (sol.w - w)), abs=1e-9)
    assert sol.solver == cp.HIGHS


def test_relaxation_subproblem_against_scipy_lp_and_kkt():
    rng = np.random.default_rng(5)
    n = 12
    g = rng.normal(size=n)
    w = np.full(n, K / n)
    radius = 0.4
    sol = solve_subproblem(g, w, K, radius)
    assert sol.z is None and sol.w.sum() == pytest.approx(K)
    assert np.all(np.abs(sol.w - w) <= radius + 1e-9)
    bounds = [(max(0.0, wi - radius), min(1.0, wi + radius)) for wi in w]
    ref = linprog(g, A_eq=np.ones((1, n)), b_eq=[K], bounds=bounds)
    assert float(g @ sol.w) == pytest.approx(ref.fun, abs=1e-8)
    # Quadratic model: projected-gradient fixed point (KKT) of the QP solution.
    A = rng.normal(size=(n, n))
    B = A @ A.T / n
    q = solve_subproblem(g, w, K, radius, hessian=B)
    x = q.w
    grad = g + B @ (x - w)
    lo = np.maximum(0.0, w - radius)
    hi = np.minimum(1.0, w + radius)
    free = (x > lo + 1e-6) & (x < hi - 1e-6)
    assert free.any()
    lam = -np.mean(grad[free])  # multiplier of Σx = k
    np.testing.assert_allclose(grad[free] + lam, 0.0, atol=1e-5)
    assert np.all(grad[x <= lo + 1e-6] + lam >= -1e-5)
    assert np.all(grad[x >= hi - 1e-6] + lam <= 1e-5)
    d = x - w
    assert q.predicted == pytest.approx(-(g @ d + 0.5 * d @ B @ d), rel=1e-9)


def test_rank_among_a_bpa_results_file(tmp_path):
    """`select --exhaustive-results`: J per row from the metric columns, failed rows not
    ranked, rank = 1 + rows strictly better, clear errors for a wrong file."""
    from cte_jax.commands.select import comparison_with_results

    rows = ["treatment,lesion_1,lesion_2,ok,status,mpap,r_mpa",
            "0,0,1,1,0,20.0,0.9", "1,0,2,1,0,18.0,0.8", "2,1,2,0,3,nan,nan",
            "3,0,3,1,0,19.0,1.0", "4,1,3,1,0,21.0,0.7"]
    f = tmp_path / "bpa_results.csv"
    f.write_text("\n".join(rows) + "\n")
    m0 = {"mpap": 25.0, "r_mpa": 1.0}
    c = comparison_with_results((3, 0), 2.5, {"mpap": 1.0}, m0, f)
    assert c["rank"] == 2 and c["exhaustive_indices"] == [0, 2]
    assert c["exhaustive_simulations"] == 4 and c["simulations_saved"] == 1.5
    np.testing.assert_allclose(c["selected_objective_in_results"], 19.0 / 25.0)
    np.testing.assert_allclose(c["objective_gap"], 1.0 / 25.0)
    # a second metric changes the order: J = mpap/25 + 2 r_mpa
    c = comparison_with_results((1, 3), 1.0, {"mpap": 1.0, "r_mpa": 2.0}, m0, f)
    assert c["rank"] == 1 and c["exhaustive_indices"] == [1, 3]
    with pytest.raises(ValueError, match="failed"):
        comparison_with_results((1, 2), 1.0, {"mpap": 1.0}, m0, f)
    with pytest.raises(ValueError, match="no row"):
        comparison_with_results((2, 3), 1.0, {"mpap": 1.0}, m0, f)
    with pytest.raises(ValueError, match="missing"):
        comparison_with_results((0, 1), 1.0, {"kl": 1.0}, {"kl": 1.0}, f)
    with pytest.raises(ValueError, match="lesion_2 present"):
        comparison_with_results((0,), 1.0, {"mpap": 1.0}, m0, f)
