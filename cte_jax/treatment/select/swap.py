"""First-improvement 1-swap local search (module docstring of
[`cte_jax.treatment.select`][cte_jax.treatment.select], step 3)."""

from __future__ import annotations

import numpy as np

from ._common import Candidate, indicator
from ._oracle import _Oracle


def _swap_search(
    oracle: _Oracle,
    S: tuple[int, ...],
    fS: float,
    n: int,
    *,
    neighbourhood: str,
    swap_tries: int,
    max_rounds: int,
    candidates: list[Candidate],
) -> tuple[tuple[int, ...], float]:
    """First-improvement 1-swap local search from S (module docstring, step 3)."""
    tried: set[tuple[int, ...]] = {c.indices for c in candidates}
    for _ in range(max_rounds):
        outside = [j for j in range(n) if j not in S]
        moves = []
        if neighbourhood == "gradient":
            if not oracle.afford(2):
                break
            _, g = oracle.value_and_grad(indicator(S, n))
            for i in S:
                for j in outside:
                    moves.append((fS + g[j] - g[i], i, j))
        else:  # "drop_add": exact value and gradient with lesion i dropped
            if not oracle.afford(len(S) + 1):
                break
            # the k drops are independent: all at once (one per device with devices)
            oracle.values_and_grads(
                np.stack([indicator(tuple(x for x in S if x != i), n) for i in S]))
            for i in S:
                R = tuple(x for x in S if x != i)
                fR, gR = oracle.value_and_grad(indicator(R, n))
                for j in outside:
                    moves.append((fR + gR[j], i, j))
        moves.sort(key=lambda m: m[0])
        order = []  # the untried swaps in the order of their predicted value
        for _pred, i, j in moves:
            T = tuple(sorted((set(S) - {i}) | {j}))
            if T not in tried and T not in order:
                order.append(T)
        moved = False
        n_tried = 0
        for pos, T in enumerate(order):
            if n_tried >= swap_tries or not oracle.afford(1):
                break
            if oracle.width > 1 and oracle.known(indicator(T, n)) is None:
                # this swap and the next ones up to the tries left, one per device: the
                # same wall time as this one alone
                ahead = order[pos : pos + min(oracle.width, swap_tries - n_tried)]
                ahead = ahead[: max(1, int(min(len(ahead), oracle.remaining())))]
                oracle.values(np.stack([indicator(U, n) for U in ahead]))
            fT = float(oracle.values(indicator(T, n))[0])
            n_tried += 1
            tried.add(T)
            candidates.append(Candidate(T, fT, "swap"))
            if fT < fS:
                S, fS, moved = T, fT, True
                break
        if not moved:
            break
    return S, fS
