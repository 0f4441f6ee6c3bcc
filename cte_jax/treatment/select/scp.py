r"""The gradient methods: trust-region relaxation, rounding and local search.

`method="scp"` (sequential convex programming on the continuous relaxation, QP
subproblems) and `method="milp"` (cardinality-constrained MILP subproblems) share
everything but the subproblem: `_relax` (step 1 of the module docstring of
[`cte_jax.treatment.select`][cte_jax.treatment.select]), `_iterate_candidates`
and `_round` (step 2), and `_local_searches` (step 3, with
`swap._swap_search`). `scp_select`
runs the three in order.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._common import Candidate, SCPStep, _BudgetExhausted, _subset, _top_k, indicator
from ._oracle import _Oracle
from .subproblem import (
    _all_subsets,
    _damped_bfgs,
    _model_hessian,
    _surrogate_at_subsets,
    solve_subproblem,
)
from .swap import _swap_search


@dataclasses.dataclass
class _State:
    w: np.ndarray
    f: float
    g: np.ndarray
    B: np.ndarray | None
    trajectory: list[SCPStep]
    message: str


def _relax(
    oracle: _Oracle,
    k: int,
    n: int,
    w0: np.ndarray,
    *,
    milp: bool,
    curvature: str,
    max_iterations: int,
    initial_radius: float,
    max_radius: float,
    min_radius: float,
    eta: float,
    ftol: float,
    solver: str | None,
) -> _State:
    f, g = oracle.value_and_grad(w0)
    st = _State(w=w0.copy(), f=f, g=g, B=None, trajectory=[], message="max_iterations reached")
    radius = initial_radius
    for it in range(max_iterations):
        if milp and it == 0:
            step_radius = math.inf
        else:
            step_radius = radius
        hess = None if milp else _model_hessian(st.B, curvature)
        sub = solve_subproblem(
            st.g, st.w, k, step_radius, hessian=hess, cardinality=milp, solver=solver
        )
        d = sub.w - st.w
        if sub.predicted <= ftol * max(1.0, abs(st.f)) or np.max(np.abs(d)) < 1e-9:
            st.message = "predicted decrease below ftol"
            break
        if not oracle.afford(1):
            st.message = "evaluation budget reached"
            break
        ft, gt = oracle.value_and_grad(sub.w)
        actual = st.f - ft
        ratio = actual / sub.predicted if math.isfinite(ft) else -math.inf
        accepted = ratio > eta
        if math.isfinite(ft):
            st.B = _damped_bfgs(st.B, d, gt - st.g)
        dist = float(np.sum(np.abs(d))) if milp else float(np.max(np.abs(d)))
        if milp and it == 0:
            radius = initial_radius
        elif ratio < 0.25:
            radius = 0.5 * min(radius, max(dist, min_radius))
        elif ratio > 0.75 and dist >= 0.99 * radius:
            radius = min(2.0 * radius, max_radius)
        if accepted:
            st.w, st.f, st.g = sub.w.copy(), ft, gt
        st.trajectory.append(
            SCPStep(
                iteration=it,
                objective=st.f,
                trial_objective=ft,
                radius=step_radius,
                w=st.w.copy(),
                trial_w=sub.w.copy(),
                predicted=sub.predicted,
                actual=actual if math.isfinite(ft) else -math.inf,
                ratio=ratio,
                accepted=accepted,
            )
        )
        if radius < min_radius:
            st.message = "trust region below min_radius"
            break
    return st


def _iterate_candidates(oracle: _Oracle, k: int, candidates: list[Candidate]) -> None:
    """Binary k-points met on the way (iterates and trial points): candidates at no cost."""
    for wk, fk in oracle.evaluated():
        if np.all(np.abs(wk - np.round(wk)) < 1e-9) and abs(wk.sum() - k) < 1e-6:
            T = _subset(wk)
            if T not in {c.indices for c in candidates}:
                candidates.append(Candidate(T, fk, "iterate"))


def _round(
    oracle: _Oracle, st: _State, k: int, n: int, candidates: list[Candidate], *,
    n_round: int, milp: bool, curvature: str,
) -> None:  # fmt: skip
    """Rounding: simulate the top-k of the relaxed iterate and the surrogate's best vertices.

    The surrogate m is evaluated at every 0/1 k-vertex (no simulation); the
    `n_round` best-predicted subsets, with the top-k entries of st.w (ties by the
    gradient), are simulated in one batch — those not already candidates, and no
    more than the evaluation budget allows.
    """
    proposals = [_top_k(st.w, k, st.g)]
    if n_round > 0:
        subs = _all_subsets(n, k, st.w)
        hess = None if milp else _model_hessian(st.B, curvature)
        pred = _surrogate_at_subsets(subs, n, st.w, st.f, st.g, hess)
        for idx in np.argsort(pred, kind="stable"):
            T = tuple(int(i) for i in subs[idx])
            if T not in proposals:
                proposals.append(T)
            if len(proposals) >= 1 + n_round:
                break
    seen = {c.indices for c in candidates}
    proposals = [T for T in proposals if T not in seen]
    room = oracle.remaining()
    if len(proposals) > room:
        oracle.truncated = True
        proposals = proposals[: int(room)]
    if proposals:
        vals = oracle.values(np.stack([indicator(T, n) for T in proposals]))
        candidates.extend(Candidate(T, float(v), "rounding") for T, v in zip(proposals, vals))


def _local_searches(
    oracle: _Oracle, n: int, candidates: list[Candidate], *, n_starts: int,
    neighbourhood: str, swap_tries: int, max_rounds: int,
) -> None:  # fmt: skip
    """`n_starts` swap searches, each from the best finite candidate not yet started from."""
    started: set[tuple[int, ...]] = set()
    for _ in range(n_starts):
        pool = sorted(
            (c for c in candidates if c.indices not in started and math.isfinite(c.objective)),
            key=lambda c: c.objective,
        )
        if not pool:
            break
        start = pool[0]
        started.add(start.indices)
        S, _ = _swap_search(
            oracle,
            start.indices,
            start.objective,
            n,
            neighbourhood=neighbourhood,
            swap_tries=swap_tries,
            max_rounds=max_rounds,
            candidates=candidates,
        )
        started.add(S)


def scp_select(
    oracle: _Oracle,
    k: int,
    n: int,
    w_start: np.ndarray,
    candidates: list[Candidate],
    *,
    milp: bool,
    curvature: str,
    max_iterations: int,
    initial_radius: float,
    max_radius: float,
    min_radius: float,
    eta: float,
    ftol: float,
    solver: str | None,
    n_round: int,
    swap_neighbourhood: str,
    swap_tries: int,
    n_starts: int,
    max_swap_rounds: int,
) -> tuple[np.ndarray | None, float | None, list[SCPStep], str]:
    """Relaxation, rounding and local search; the candidates are appended to `candidates`.

    Stops quietly when the oracle's evaluation budget runs out (what was found so
    far stays in `candidates`).

    Returns:
        (final relaxed iterate, its objective, trajectory, stop message); None,
        None, [], "" when the budget ran out inside the relaxation.
    """
    msg = ""
    w_rel = f_rel = None
    traj: list[SCPStep] = []
    try:
        st = _relax(
            oracle, k, n, w_start, milp=milp, curvature=curvature,
            max_iterations=max_iterations, initial_radius=initial_radius,
            max_radius=max_radius, min_radius=min_radius, eta=eta, ftol=ftol, solver=solver,
        )  # fmt: skip
        msg, traj = st.message, st.trajectory
        w_rel, f_rel = st.w.copy(), st.f
        _iterate_candidates(oracle, k, candidates)
        _round(oracle, st, k, n, candidates, n_round=n_round, milp=milp, curvature=curvature)
        if swap_tries > 0:
            _local_searches(
                oracle, n, candidates, n_starts=n_starts, neighbourhood=swap_neighbourhood,
                swap_tries=swap_tries, max_rounds=max_swap_rounds,
            )  # fmt: skip
    except _BudgetExhausted:
        pass
    return w_rel, f_rel, traj, msg
