"""[`select_lesions`][cte_jax.treatment.select.select_lesions]: argument checks and dispatch by method."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._common import (
    _CURVATURES,
    _METHODS,
    Candidate,
    Curvature,
    Method,
    SCPStep,
    SelectionResult,
    indicator,
)
from ._oracle import _NO_ARGS, _Oracle
from .greedy import greedy_select
from .scp import scp_select


def _start_point(w0: ArrayLike | None, k: int, n: int, milp: bool) -> np.ndarray:
    """The relaxation's starting point: (k/n)·1, or a checked `w0` (Σw = k for `"scp"`)."""
    if w0 is None:
        return np.full(n, k / n)
    w_start = np.asarray(w0, dtype=np.float64).ravel()
    if w_start.shape != (n,):
        raise ValueError(f"w0 must have shape ({n},), got {w_start.shape}")
    if np.any(w_start < -1e-12) or np.any(w_start > 1 + 1e-12):
        raise ValueError("w0 must lie in [0, 1]^n")
    if not milp and abs(w_start.sum() - k) > 1e-8:
        raise ValueError(f"w0 must sum to k={k} for method 'scp', sums to {w_start.sum()}")
    return np.clip(w_start, 0.0, 1.0)


def _radii(
    initial_radius: float | None, max_radius: float | None, k: int, milp: bool
) -> tuple[float, float]:
    """Trust-region defaults: ∞-norm 0.25 ≤ 1 (`"scp"`), ℓ₁ 2 (one swap) ≤ 2k (`"milp"`)."""
    if initial_radius is None:
        initial_radius = 2.0 if milp else 0.25
    if max_radius is None:
        max_radius = 2.0 * k if milp else 1.0
    if not (0 < initial_radius <= max_radius):
        raise ValueError(
            f"need 0 < initial_radius <= max_radius, got {initial_radius}, {max_radius}"
        )
    return initial_radius, max_radius


def _result(
    oracle: _Oracle, candidates: list[Candidate], k: int, n: int, *, method: str,
    w_rel: np.ndarray | None, f_rel: float | None, traj: list[SCPStep], msg: str,
    gradient_cost: float, max_evaluations: int | None, t0: float,
) -> SelectionResult:  # fmt: skip
    """The best candidate found (lesions 0 … k−1 at +∞ if none) with the counts."""
    if oracle.truncated:
        note = f"evaluation budget max_evaluations={max_evaluations} reached"
        msg = f"{msg}; {note}" if msg else note
    if candidates:
        c = min(candidates, key=lambda c: c.objective)
        S, fS = c.indices, c.objective
    else:
        S, fS = tuple(range(k)), math.inf
    return SelectionResult(
        indices=tuple(sorted(int(i) for i in S)),
        objective=float(fS),
        w=indicator(S, n),
        method=method,
        w_relaxed=w_rel,
        relaxed_objective=f_rel,
        trajectory=tuple(traj),
        candidates=tuple(candidates),
        n_objective_evals=oracle.n_obj,
        n_gradient_evals=oracle.n_grad,
        gradient_cost=float(gradient_cost),
        message=msg,
        wall_time_s=time.perf_counter() - t0,
    )


def select_lesions(
    objective: Callable[..., Float[Array, ""]],
    k: int,
    n: int,
    *,
    method: Method = "scp",
    args: Any = _NO_ARGS,
    w0: ArrayLike | None = None,
    curvature: Curvature = "bfgs",
    max_iterations: int = 4,
    initial_radius: float | None = None,
    max_radius: float | None = None,
    min_radius: float = 1e-3,
    eta: float = 0.1,
    ftol: float = 1e-6,
    n_round: int = 3,
    swap_neighbourhood: Literal["drop_add", "gradient"] = "drop_add",
    swap_tries: int = 2,
    n_starts: int = 2,
    max_swap_rounds: int = 10,
    gradient_cost: float = 2.0,
    max_evaluations: int | None = None,
    batch: bool = True,
    solver: str | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    devices: Sequence[Any] | None = None,
) -> SelectionResult:
    """Choose k of n lesions minimising a differentiable objective.

    See the module docstring for the algorithms and the counting of simulations.

    Arguments:
        objective: J(w) → scalar (or J(w, args) when `args` is given), a
            JAX-differentiable function of the treatment weights w ∈ [0,1]ⁿ. It is
            jitted (`equinox.filter_jit`, the function static), differentiated
            with `jax.value_and_grad` and, with `batch`, `jax.vmap`-ped here.
            Passing the data of a case as `args` to one module-level function
            lets later calls reuse the compilation.
        k: Number of lesions to treat, 0 < k < n.
        n: Number of lesions.
        method: `"scp"` (continuous relaxation + rounding + swaps), `"milp"`
            (cardinality MILP subproblems + rounding + swaps), `"greedy"`
            (gradient greedy) or `"greedy_eval"` (evaluation greedy).
        args: Second argument of `objective` (a pytree: model, data, weights).
        w0: Starting point of the SCP (default (k/n)·1). For `"scp"` it must
            lie in the box with Σw = k.
        curvature: Surrogate curvature for `"scp"`: damped BFGS matrix, its
            diagonal, or none (`"linear"`).
        max_iterations: Trust-region iterations of the relaxation phase (each
            costs one value-and-gradient).
        initial_radius: Initial trust-region radius (default 0.25 for the ∞-norm
            of `"scp"`, 2 — one swap — for the ℓ₁ norm of `"milp"`).
        max_radius: Largest radius (default 1 for `"scp"`, 2k for `"milp"`).
        min_radius: Stop when the radius falls below this.
        eta: Acceptance threshold on ρ = actual / predicted decrease.
        ftol: Stop when the predicted decrease is below ftol · max(1, |J|).
        n_round: Number of surrogate-ranked k-subsets evaluated at rounding, in
            addition to the top-k of the relaxed iterate.
        swap_neighbourhood: How swaps are predicted: `"drop_add"` (value and
            gradient at each S∖{i}, k gradients per round) or `"gradient"`
            (one gradient at S, first-order swap estimate).
        swap_tries: Evaluated swaps per round of the swap search (0 disables it).
        n_starts: Local searches, from the best distinct candidates in order.
        max_swap_rounds: Rounds of each local search.
        gradient_cost: Cost of one reverse sweep in forward simulations, for
            `simulation_equivalents`.
        max_evaluations: Hard cap on forward passes (None: no cap). When reached
            the best candidate so far is returned and `message` says so.
        batch: Evaluate candidate sets together with `jax.vmap` (else a loop).
        solver: cvxpy solver for the subproblems (default `cp.HIGHS`).
        progress: Host callback `f(n_evaluations, n_gradients, best_value)` after
            every objective evaluation or batch (for progress output; not traced).
        devices: JAX devices to run independent evaluations on at once, one per
            device (`shard_map`): the candidate batches, the k value-and-gradients
            of a `"drop_add"` swap round, and the next `swap_tries` swaps of a round
            (evaluated together, though the first improvement ends the round).
            Default None (and a single device): one after the other, as before. On a
            CPU split into one JAX device per core (`jax_num_cpu_devices`, as
            `cte-jax select --cpu-devices` does) a single simulation uses one core,
            so this is the way to use the others.

    Returns:
        A [`SelectionResult`][cte_jax.treatment.select.SelectionResult].

    Raises:
        ValueError: On invalid k, n, method, curvature, counts or w0.
    """
    t0 = time.perf_counter()
    k, n = int(k), int(n)
    if not (0 < k < n):
        raise ValueError(f"need 0 < k < n, got k={k}, n={n}")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if curvature not in _CURVATURES:
        raise ValueError(f"curvature must be one of {_CURVATURES}, got {curvature!r}")
    if swap_neighbourhood not in ("drop_add", "gradient"):
        raise ValueError(f"unknown swap_neighbourhood {swap_neighbourhood!r}")
    if gradient_cost < 0:
        raise ValueError(f"gradient_cost must be >= 0, got {gradient_cost}")
    for name, value in (
        ("max_iterations", max_iterations),
        ("n_round", n_round),
        ("swap_tries", swap_tries),
        ("n_starts", n_starts),
        ("max_swap_rounds", max_swap_rounds),
    ):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value}")
    if max_evaluations is not None and max_evaluations < 1:
        raise ValueError(f"max_evaluations must be >= 1, got {max_evaluations}")
    oracle = _Oracle(objective, n, args=args, batch=batch, max_evaluations=max_evaluations,
                     progress=progress, devices=devices)
    candidates: list[Candidate] = []
    done = dict(method=method, gradient_cost=gradient_cost, max_evaluations=max_evaluations,
                t0=t0)  # fmt: skip
    if method in ("greedy", "greedy_eval"):
        greedy_select(oracle, k, n, candidates, by_value=method == "greedy_eval")
        msg = "greedy completed" if candidates else ""
        return _result(oracle, candidates, k, n, w_rel=None, f_rel=None, traj=[], msg=msg, **done)
    milp = method == "milp"
    w_start = _start_point(w0, k, n, milp)
    initial_radius, max_radius = _radii(initial_radius, max_radius, k, milp)
    w_rel, f_rel, traj, msg = scp_select(
        oracle, k, n, w_start, candidates, milp=milp, curvature=curvature,
        max_iterations=int(max_iterations), initial_radius=float(initial_radius),
        max_radius=float(max_radius), min_radius=float(min_radius), eta=float(eta),
        ftol=float(ftol), solver=solver, n_round=n_round,
        swap_neighbourhood=swap_neighbourhood, swap_tries=swap_tries, n_starts=n_starts,
        max_swap_rounds=max_swap_rounds,
    )  # fmt: skip
    return _result(oracle, candidates, k, n, w_rel=w_rel, f_rel=f_rel, traj=traj, msg=msg, **done)
