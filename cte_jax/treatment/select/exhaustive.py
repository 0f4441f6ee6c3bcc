"""Exhaustive search over all C(n, k) subsets: the baseline the other methods are measured against."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._common import Candidate, SelectionResult, indicator
from ._oracle import _NO_ARGS, _jit_batch


def exhaustive_search(
    objective: Callable[..., Float[Array, ""]],
    k: int,
    n: int,
    *,
    args: Any = _NO_ARGS,
    batch_size: int = 256,
    gradient_cost: float = 2.0,
) -> SelectionResult:
    """Evaluate every k-subset (the C(n, k) baseline the SCP is measured against).

    Arguments:
        objective: J(w) → scalar, or J(w, args) (jitted and vmapped here).
        k: Number of lesions to treat, 0 < k < n.
        n: Number of lesions.
        args: Second argument of `objective`, as in
            [`select_lesions`][cte_jax.treatment.select.select_lesions].
        batch_size: Subsets per vmapped batch.
        gradient_cost: Stored in the result (no gradients are taken).

    Returns:
        A [`SelectionResult`][cte_jax.treatment.select.SelectionResult] whose
        `candidates` are all C(n, k) subsets in lexicographic order.

    Raises:
        ValueError: On invalid k, n or batch_size.
    """
    t0 = time.perf_counter()
    if not (0 < k < n):
        raise ValueError(f"need 0 < k < n, got k={k}, n={n}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    subs = list(itertools.combinations(range(n), k))
    vals = []
    for start in range(0, len(subs), batch_size):
        chunk = subs[start : start + batch_size]
        W = np.zeros((batch_size, n))  # fixed batch shape: one compilation
        for r, T in enumerate(chunk):
            W[r, list(T)] = 1.0
        out = np.asarray(_jit_batch(objective, jnp.asarray(W), args), dtype=np.float64)
        vals.append(out[: len(chunk)])
    v = np.concatenate(vals)
    v = np.where(np.isfinite(v), v, np.inf)
    i = int(np.argmin(v))
    cands = tuple(Candidate(T, float(x), "exhaustive") for T, x in zip(subs, v))
    return SelectionResult(
        indices=subs[i],
        objective=float(v[i]),
        w=indicator(subs[i], n),
        method="exhaustive",
        w_relaxed=None,
        relaxed_objective=None,
        trajectory=(),
        candidates=cands,
        n_objective_evals=len(subs),
        n_gradient_evals=0,
        gradient_cost=float(gradient_cost),
        message="all subsets evaluated",
        wall_time_s=time.perf_counter() - t0,
    )
