r"""Gradient-driven choice of k lesions to treat: sequential convex programming (SCP).

A treatment is a weight vector w ∈ [0, 1]ⁿ (DESIGN.md §8): w_i = 1 treats lesion i,
w_i = 0 leaves it, fractional values interpolate smoothly. The objective J(w) — for
example a weighted sum of mean MPA pressure, the MPA reflection coefficient and the
perfusion KL index — is a differentiable JAX function that costs one simulation per
evaluation. The goal is the k-subset S minimising J(1_S) with far fewer simulations
than the C(n, k) of an exhaustive search (1140 for the paper's n = 20, k = 3).

**Algorithm** ([`select_lesions`][cte_jax.treatment.select.select_lesions],
`method="scp"`):

1. *Relaxation.* Start at w₀ = (k/n)·1 and run a few (`max_iterations`, 4)
   trust-region SCP iterations on the continuous relaxation
   {w ∈ [0,1]ⁿ, Σw = k}. At the iterate w with value f and gradient g (one
   `jax.value_and_grad` call) the surrogate is
   $m(d) = f + g^\top d + \tfrac12 d^\top B d$, B a damped-BFGS curvature estimate
   (or its diagonal, or 0 for a linear model); the subproblem
   $\min_d m(d)$ s.t. $0 \le w + d \le 1$, $\mathbf 1^\top d = 0$,
   $\|d\|_\infty \le \Delta$ is a convex QP, built with **cvxpy** and solved by
   HiGHS ([`solve_subproblem`][cte_jax.treatment.select.solve_subproblem]).
   The step is accepted when the ratio ρ of actual to predicted decrease exceeds
   η (0.1); Δ (initially 0.25) halves when ρ < ¼ and doubles (up to 1) when
   ρ > ¾ and the step hit the trust region. The BFGS pair (s, y) is used after
   every trial, accepted or not (the gradient at the trial point was computed
   anyway); Powell damping keeps B positive definite, so every subproblem stays
   convex although J is not.
2. *Rounding.* The candidates are the top-k entries of the final relaxed iterate
   (ties broken by the gradient) and the `n_round` (3) k-subsets that the final
   surrogate predicts best (evaluated at every 0/1 vertex — free, no
   simulation). They are simulated together (one batch, `jax.vmap`). Every 0/1
   k-point already simulated on the way is a candidate too, at no cost.
3. *Local search.* From the best candidate S, a first-improvement 1-swap search
   (i ∈ S out, j ∉ S in). With `swap_neighbourhood="drop_add"` (default) each
   round takes value and gradient at S∖{i} for every i ∈ S (k gradients) and
   predicts $J(S∖\{i\}∪\{j\}) \approx J(S∖\{i\}) + \partial_j J(S∖\{i\})$ —
   a first-order model taken where lesion j is actually added, which sees
   diminishing returns on a shared path; `"gradient"` uses one gradient at S,
   $\Delta J \approx g_j - g_i$. The `swap_tries` (2) best-predicted swaps are
   simulated; the first improvement moves S, and the search stops when a round
   brings none. It is repeated from the next-best untried candidate
   (`n_starts`, 2).

`method="milp"` replaces step 1 by the cardinality-constrained variant: binary
z ∈ {0,1}ⁿ, w ≤ z, Σz = k (at most k treated lesions, fractional doses allowed on
them), a linear surrogate and an ℓ₁ trust region ‖w − w_k‖₁ ≤ Δ — a MILP solved by
HiGHS. From a 0/1 iterate, Δ = 2 allows exactly one swap (local branching). HiGHS
solves LPs, QPs and MILPs but not MIQPs, hence the linear model. The first
subproblem is solved without trust region (the k most negative gradient entries).

`method="greedy"` (baseline): starting from S = ∅, take the gradient at 1_S and add
the lesion with the most negative component, k times (k gradients + one final
evaluation). `method="greedy_eval"`: add the lesion whose simulated objective is
best, k times (n + (n−1) + … + (n−k+1) evaluations).
[`exhaustive_search`][cte_jax.treatment.select.exhaustive_search] evaluates all
C(n, k) subsets for comparison.

**Counting simulations.** Every call of the objective is counted; nothing is
hidden. `n_objective_evals` counts forward passes (objective values, including the
forward pass inside each `value_and_grad`), `n_gradient_evals` counts reverse
sweeps. One reverse sweep costs `gradient_cost` forward simulations on top of its
forward pass (default 2: for a checkpointed `lax.scan` solver the backward pass
recomputes the forward once and then runs the adjoint, ≈ 2 forward costs; the
cheap-gradient principle bounds it by ≈ 4). The total in simulation units is
`simulation_equivalents = n_objective_evals + gradient_cost · n_gradient_evals`.
A point already evaluated is looked up, not re-simulated (a value from a
`value_and_grad` call serves a later value request; a gradient request at a point
whose value alone is known costs a new forward + reverse pass). `max_evaluations`
caps the forward passes; the best candidate found within the cap is returned.

Non-finite objective values (or gradients) are treated as J = +∞: a trial step
giving NaN is rejected (and the trust region shrinks), a candidate giving NaN is
never chosen.
All subproblems and bookkeeping run on the host (cvxpy); only the objective is
jitted (`equinox.filter_jit` with the objective static, so a module-level
objective called with new `args` reuses its compilation; each distinct batch
size of the candidate evaluation compiles once).

**Layout** (one module per method): `_common` (result types, 0/1 helpers),
`_oracle` (the counted, cached, jitted objective), `subproblem` (cvxpy QP/MILP
subproblems, damped BFGS, surrogate), `scp` (`"scp"` and `"milp"`: relaxation,
rounding, local search), `swap` (the 1-swap search), `greedy` (`"greedy"`,
`"greedy_eval"`), `exhaustive` (the C(n, k) baseline) and `_driver`
(`select_lesions`: checks and dispatch). The public names are re-exported here;
import them from `cte_jax.treatment.select`.
"""

from ._common import (
    Candidate,
    Curvature,
    Method,
    SCPStep,
    SelectionResult,
    SubproblemSolution,
    indicator,
)
from ._driver import select_lesions
from .exhaustive import exhaustive_search
from .subproblem import solve_subproblem

__all__ = [
    "Candidate",
    "Curvature",
    "Method",
    "SCPStep",
    "SelectionResult",
    "SubproblemSolution",
    "exhaustive_search",
    "indicator",
    "select_lesions",
    "solve_subproblem",
]
