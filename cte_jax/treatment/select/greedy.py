"""The greedy baselines: `method="greedy"` (by gradient) and `method="greedy_eval"` (by value).

From S = ∅, k times: `"greedy"` takes the gradient at 1_S and adds the lesion with
the most negative component (k gradients + one final evaluation); `"greedy_eval"`
simulates every S ∪ {j} and adds the best j (n + (n−1) + … + (n−k+1) evaluations).
"""

from __future__ import annotations

import numpy as np

from ._common import Candidate, _BudgetExhausted, indicator
from ._oracle import _Oracle


def _add_by_gradient(oracle: _Oracle, S: tuple[int, ...], rest: list[int], n: int) -> tuple[int, ...]:
    """S plus the lesion j ∉ S with the most negative ∂J/∂w_j at 1_S."""
    _, g = oracle.value_and_grad(indicator(S, n))
    j = rest[int(np.argmin(g[rest]))]
    return tuple(sorted(S + (j,)))


def _add_by_value(oracle: _Oracle, S: tuple[int, ...], rest: list[int], n: int) -> tuple[int, ...]:
    """The best simulated S ∪ {j} over j ∉ S (one batch)."""
    Ts = [tuple(sorted(S + (j,))) for j in rest]
    vals = oracle.values(np.stack([indicator(T, n) for T in Ts]))
    return Ts[int(np.argmin(vals))]


def greedy_select(
    oracle: _Oracle, k: int, n: int, candidates: list[Candidate], *, by_value: bool
) -> None:
    """Grow S from ∅ to k lesions, then evaluate it; the result is appended to `candidates`.

    Stops quietly (no candidate) when the evaluation budget runs out.
    """
    add = _add_by_value if by_value else _add_by_gradient
    S: tuple[int, ...] = ()
    try:
        for _ in range(k):
            S = add(oracle, S, [j for j in range(n) if j not in S], n)
        fS = float(oracle.values(indicator(S, n))[0])
        candidates.append(Candidate(S, fS, "greedy"))
    except _BudgetExhausted:
        pass
