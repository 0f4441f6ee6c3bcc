"""Shared pieces of the lesion selection: result types, constants, 0/1 helpers."""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

Method = Literal["scp", "milp", "greedy", "greedy_eval"]
Curvature = Literal["bfgs", "diagonal", "linear"]

_METHODS = ("scp", "milp", "greedy", "greedy_eval")
_CURVATURES = ("bfgs", "diagonal", "linear")
_MAX_ENUMERATED = 200_000
"""Largest number of k-subsets the surrogate ranking enumerates."""


class _BudgetExhausted(RuntimeError):
    """Raised inside the drivers when `max_evaluations` forward passes are used up."""


# ----------------------------------------------------------------------------- results


@dataclasses.dataclass(frozen=True)
class SCPStep:
    """One trust-region iteration of the relaxation (or MILP) phase.

    Attributes:
        iteration: 0-based iteration number.
        objective: Objective at the iterate after this step (accepted or not).
        trial_objective: Objective at the trial point (+∞ if non-finite).
        radius: Trust-region radius used for this step (∞-norm for `"scp"`,
            ℓ₁ for `"milp"`; ∞ for an unconstrained first MILP step).
        w: Iterate after the step, shape [n].
        trial_w: Trial point w + d of this step, shape [n].
        predicted: Predicted decrease m(0) − m(d) of the surrogate.
        actual: Actual decrease J(w) − J(w + d).
        ratio: actual / predicted.
        accepted: Whether the trial point became the iterate.
    """

    iteration: int
    objective: float
    trial_objective: float
    radius: float
    w: np.ndarray
    trial_w: np.ndarray
    predicted: float
    actual: float
    ratio: float
    accepted: bool


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A 0/1 treatment whose objective was evaluated.

    Attributes:
        indices: Treated lesions (0-based, sorted).
        objective: J at the indicator vector of `indices` (+∞ if non-finite).
        stage: Which stage proposed it: `"rounding"`, `"swap"`, `"greedy"`,
            `"iterate"` or `"exhaustive"`.
    """

    indices: tuple[int, ...]
    objective: float
    stage: str


@dataclasses.dataclass(frozen=True)
class SelectionResult:
    """What [`select_lesions`][cte_jax.treatment.select.select_lesions] returns.

    Attributes:
        indices: Chosen lesions (0-based, sorted, length k).
        objective: J at their indicator vector.
        w: The indicator vector, shape [n].
        method: Method used.
        w_relaxed: Final iterate of the relaxation / MILP phase (None for the
            greedy methods and the exhaustive search).
        relaxed_objective: J at `w_relaxed` (None where `w_relaxed` is).
        trajectory: One [`SCPStep`][cte_jax.treatment.select.SCPStep] per
            trust-region iteration.
        candidates: Every 0/1 treatment evaluated, in order.
        n_objective_evals: Forward passes (simulations), including those inside
            `value_and_grad`.
        n_gradient_evals: Reverse sweeps (gradients).
        gradient_cost: Cost of one reverse sweep in forward simulations.
        message: Why the relaxation stopped (or a note for the baselines).
        wall_time_s: Wall-clock time of the whole selection (host + device).
    """

    indices: tuple[int, ...]
    objective: float
    w: np.ndarray
    method: str
    w_relaxed: np.ndarray | None
    relaxed_objective: float | None
    trajectory: tuple[SCPStep, ...]
    candidates: tuple[Candidate, ...]
    n_objective_evals: int
    n_gradient_evals: int
    gradient_cost: float
    message: str
    wall_time_s: float

    @property
    def simulation_equivalents(self) -> float:
        """Total cost in forward simulations: evals + gradient_cost · gradients."""
        return self.n_objective_evals + self.gradient_cost * self.n_gradient_evals

    def summary(self) -> str:
        """One line: chosen lesions, objective and the simulation counts.

        Returns:
            A human-readable summary.
        """
        return (
            f"{self.method}: lesions {list(self.indices)}  J = {self.objective:.6g}  "
            f"({self.n_objective_evals} evaluations, {self.n_gradient_evals} gradients, "
            f"{self.simulation_equivalents:g} simulation equivalents)"
        )


@dataclasses.dataclass(frozen=True)
class SubproblemSolution:
    """Solution of one trust-region subproblem.

    Attributes:
        w: New point w + d, shape [n].
        predicted: Predicted decrease m(0) − m(d) ≥ 0 (in the objective's units).
        z: Binary support indicator (MILP variant only, else None).
        status: cvxpy status string.
        solver: Solver that produced it (HiGHS unless it failed and a fallback
            was used).
    """

    w: np.ndarray
    predicted: float
    z: np.ndarray | None
    status: str
    solver: str


# ----------------------------------------------------------------------------- helpers


def indicator(indices: tuple[int, ...] | list[int] | np.ndarray, n: int) -> np.ndarray:
    """0/1 treatment vector of a set of lesions.

    Arguments:
        indices: Treated lesions (0-based).
        n: Number of lesions.

    Returns:
        Float array of shape [n] with ones at `indices`.
    """
    w = np.zeros(n)
    w[np.asarray(indices, dtype=int)] = 1.0
    return w


def _subset(w: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(np.asarray(w) > 0.5))


def _top_k(w: np.ndarray, k: int, tie: np.ndarray | None = None) -> tuple[int, ...]:
    """Indices of the k largest entries of w (ties: smaller `tie`, i.e. gradient, first)."""
    tie = np.zeros_like(w) if tie is None else tie
    order = np.lexsort((tie, -np.round(w, 9)))
    return tuple(sorted(int(i) for i in order[:k]))
