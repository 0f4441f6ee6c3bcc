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
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable
from typing import Any, Literal

import cvxpy as cp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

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


# ----------------------------------------------------------------------------- oracle


_NO_ARGS = object()


@eqx.filter_jit
def _jit_value(objective: Callable, w: Array, args: Any) -> Array:
    return _call(objective, w, args)


@eqx.filter_jit
def _jit_value_and_grad(objective: Callable, w: Array, args: Any) -> tuple[Array, Array]:
    return jax.value_and_grad(lambda v: _call(objective, v, args))(w)


@eqx.filter_jit
def _jit_batch(objective: Callable, W: Array, args: Any) -> Array:
    return jax.vmap(lambda v: _call(objective, v, args))(W)


def _call(objective: Callable, w: Array, args: Any) -> Array:
    return objective(w) if args is _NO_ARGS else objective(w, args)


class _Oracle:
    """Counts and caches every evaluation of the objective."""

    def __init__(
        self,
        objective: Callable,
        n: int,
        *,
        args: Any,
        batch: bool,
        max_evaluations: int | None,
        progress: Callable[[int, int, float], None] | None = None,
    ) -> None:
        self.n = n
        self.progress = progress
        self.objective = objective
        self.args = args
        self.batch = batch
        self.max_evaluations = max_evaluations
        self.n_obj = 0
        self.n_grad = 0
        self.truncated = False
        self._values: dict[bytes, float] = {}
        self._grads: dict[bytes, np.ndarray] = {}

    @staticmethod
    def _key(w: np.ndarray) -> bytes:
        return np.round(np.asarray(w, dtype=np.float64), 12).tobytes()

    def remaining(self) -> float:
        if self.max_evaluations is None:
            return math.inf
        return self.max_evaluations - self.n_obj

    def afford(self, m: int) -> bool:
        """Whether m more forward passes fit the budget (marks truncation if not)."""
        if m > self.remaining():
            self.truncated = True
            return False
        return True

    def _charge(self, m: int) -> None:
        if m > self.remaining():
            self.truncated = True
            raise _BudgetExhausted(f"max_evaluations={self.max_evaluations} reached")
        self.n_obj += m

    def evaluated(self) -> list[tuple[np.ndarray, float]]:
        return [(np.frombuffer(key, dtype=np.float64).copy(), v) for key, v in self._values.items()]

    def known(self, w: np.ndarray) -> float | None:
        return self._values.get(self._key(w))

    def value_and_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        key = self._key(w)
        if key in self._grads:
            return self._values[key], self._grads[key]
        self._charge(1)
        self.n_grad += 1
        f, g = _jit_value_and_grad(self.objective, jnp.asarray(w, dtype=jnp.float64), self.args)
        f = float(f)
        g = np.asarray(g, dtype=np.float64)
        f = f if np.isfinite(f) else math.inf
        if not np.all(np.isfinite(g)):
            g = np.where(np.isfinite(g), g, 0.0)
            f = math.inf
        self._values[key] = f
        self._grads[key] = g
        self._report()
        return f, g

    def _report(self) -> None:
        """Host-side progress: evaluations so far, of which gradients, best value."""
        if self.progress is not None:
            best = min(self._values.values(), default=math.inf)
            self.progress(self.n_obj, self.n_grad, best)

    def values(self, ws: np.ndarray) -> np.ndarray:
        ws = np.atleast_2d(np.asarray(ws, dtype=np.float64))
        out = np.empty(len(ws))
        todo = []
        for i, w in enumerate(ws):
            v = self.known(w)
            if v is None:
                todo.append(i)
            else:
                out[i] = v
        # Duplicates inside one batch are simulated once.
        unique: dict[bytes, list[int]] = {}
        for i in todo:
            unique.setdefault(self._key(ws[i]), []).append(i)
        if unique:
            first = [idx[0] for idx in unique.values()]
            self._charge(len(first))
            batch = jnp.asarray(ws[first])
            if self.batch:
                vals = np.asarray(_jit_batch(self.objective, batch, self.args), dtype=np.float64)
            else:
                vals = np.array([float(_jit_value(self.objective, b, self.args)) for b in batch])
            for (key, idx), v in zip(unique.items(), vals):
                v = float(v) if np.isfinite(v) else math.inf
                self._values[key] = v
                out[idx] = v
            self._report()
        return out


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


_FALLBACKS = {False: ("CLARABEL", "OSQP", "SCS"), True: ("SCIPY",)}


def _solve(prob: cp.Problem, solver: str | None, mixed_integer: bool) -> str:
    """Solve with `solver` (default HiGHS), falling back to other installed solvers."""
    order = [cp.HIGHS if solver is None else solver]
    if solver is None:
        order += [s for s in _FALLBACKS[mixed_integer] if s in cp.installed_solvers()]
    last = "not solved"
    for name in order:
        try:
            prob.solve(solver=name)
        except cp.error.SolverError as e:
            last = f"{name}: {e}"
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return name
        last = f"{name}: status {prob.status}"
    raise ValueError(f"subproblem not solved ({last})")


def solve_subproblem(
    gradient: ArrayLike,
    w: ArrayLike,
    k: int,
    radius: float,
    *,
    hessian: ArrayLike | None = None,
    cardinality: bool = False,
    solver: str | None = None,
) -> SubproblemSolution:
    r"""Solve one trust-region subproblem of the SCP with cvxpy.

    Continuous relaxation (`cardinality=False`), a convex QP (LP if `hessian` is
    None):

    $$\min_x\ g^\top(x-w) + \tfrac12 (x-w)^\top B (x-w)\quad
      \text{s.t.}\ 0\le x\le 1,\ \mathbf 1^\top x = k,\ \|x-w\|_\infty\le\Delta.$$

    Cardinality-constrained variant (`cardinality=True`), a MILP:

    $$\min_{x,z}\ g^\top(x-w)\quad
      \text{s.t.}\ 0\le x\le z,\ z\in\{0,1\}^n,\ \mathbf 1^\top z = k,\
      \|x-w\|_1\le\Delta.$$

    If the ℓ₁ ball around w contains no point with at most k non-zeros the radius
    is enlarged to the ℓ₁ distance of that set (the sum of the n − k smallest
    |w_i|) so that the MILP is feasible.

    The gradient (and B) are scaled by 1/‖g‖∞ before solving, for the solver's
    tolerances; the predicted decrease is computed afterwards in the objective's
    units.

    Arguments:
        gradient: g = ∇J(w), shape [n].
        w: Linearisation point, shape [n]. For the relaxation it must satisfy
            0 ≤ w ≤ 1 and Σw = k.
        k: Number of lesions to treat.
        radius: Trust-region radius Δ > 0 (`math.inf` for none).
        hessian: Symmetric positive semi-definite curvature B, shape [n, n]
            (relaxation only; ignored by the MILP, which HiGHS cannot solve
            with a quadratic objective).
        cardinality: Solve the MILP variant instead of the relaxation.
        solver: cvxpy solver name. Default: `cp.HIGHS`, falling back to
            Clarabel, OSQP or SCS (relaxation) or SciPy's HiGHS-based `milp`
            (MILP) if HiGHS reports a failure.

    Returns:
        A [`SubproblemSolution`][cte_jax.treatment.select.SubproblemSolution].

    Raises:
        ValueError: On inconsistent shapes, a non-positive radius or an infeasible
            subproblem.
    """
    g = np.asarray(gradient, dtype=np.float64).ravel()
    w = np.asarray(w, dtype=np.float64).ravel()
    n = g.size
    if w.size != n:
        raise ValueError(f"gradient has {n} entries, w has {w.size}")
    if not (0 < k < n):
        raise ValueError(f"need 0 < k < n, got k={k}, n={n}")
    if not radius > 0:
        raise ValueError(f"trust-region radius must be > 0, got {radius}")
    B = None
    if hessian is not None and not cardinality:
        B = np.asarray(hessian, dtype=np.float64)
        if B.shape != (n, n):
            raise ValueError(f"hessian must have shape {(n, n)}, got {B.shape}")
        B = 0.5 * (B + B.T)
        if not np.any(B != 0):
            B = None
    scale = float(np.max(np.abs(g)))
    if B is not None:
        scale = max(scale, float(np.max(np.abs(B))))
    scale = scale if scale > 0 and np.isfinite(scale) else 1.0
    gs = g / scale
    x = cp.Variable(n)
    d = x - w
    cons: list = [x >= 0, x <= 1]
    z = None
    if cardinality:
        z = cp.Variable(n, boolean=True)
        cons += [x <= z, cp.sum(z) == k]
        if math.isfinite(radius):
            need = float(np.sum(np.sort(np.abs(w))[: n - k]))
            r = max(radius, need * (1 + 1e-9) + 1e-12)
            t = cp.Variable(n)
            cons += [t >= d, t >= -d, cp.sum(t) <= r]
        obj = gs @ x
    else:
        cons += [cp.sum(x) == k]
        if math.isfinite(radius):
            cons += [d <= radius, d >= -radius]
        obj = gs @ x
        if B is not None:
            obj = obj + 0.5 * cp.quad_form(d, cp.psd_wrap(B / scale))
    prob = cp.Problem(cp.Minimize(obj), cons)
    used = _solve(prob, solver, cardinality)
    if x.value is None:
        raise ValueError(f"subproblem not solved: status {prob.status!r}")
    xv = np.clip(np.asarray(x.value, dtype=np.float64), 0.0, 1.0)
    zv = None
    if cardinality:
        zv = np.round(np.asarray(z.value)).astype(np.int64)
        xv = np.where(zv > 0, xv, 0.0)
    else:
        # Restore Σx = k exactly after clipping (solver tolerance level only).
        xv = xv + (k - xv.sum()) / n
        xv = np.clip(xv, 0.0, 1.0)
    step = xv - w
    pred = -float(g @ step)
    if B is not None:
        pred -= 0.5 * float(step @ B @ step)
    return SubproblemSolution(w=xv, predicted=max(pred, 0.0), z=zv, status=prob.status, solver=used)


def _damped_bfgs(B: np.ndarray | None, s: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    """Powell-damped BFGS update; B = None means "no curvature yet"."""
    ss = float(s @ s)
    if ss < 1e-24:
        return B
    sy = float(s @ y)
    if B is None:
        yy = float(y @ y)
        scale = yy / sy if sy > 1e-12 * math.sqrt(ss * yy) else math.sqrt(yy / ss)
        if not (np.isfinite(scale) and scale > 0):
            return B
        B = scale * np.eye(s.size)
    Bs = B @ s
    sBs = float(s @ Bs)
    if sBs <= 0:
        return B
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    r = theta * y + (1 - theta) * Bs
    sr = float(s @ r)
    if sr <= 1e-16 * sBs:
        return B
    Bn = B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / sr
    return 0.5 * (Bn + Bn.T)


def _model_hessian(B: np.ndarray | None, curvature: str) -> np.ndarray | None:
    if B is None or curvature == "linear":
        return None
    if curvature == "diagonal":
        return np.diag(np.maximum(np.diag(B), 0.0))
    return B


def _all_subsets(n: int, k: int, w: np.ndarray) -> np.ndarray:
    """Index array [m, k] of the k-subsets the surrogate ranking considers."""
    if math.comb(n, k) <= _MAX_ENUMERATED:
        pool = np.arange(n)
    else:
        size = k
        while size < n and math.comb(size + 1, k) <= _MAX_ENUMERATED:
            size += 1
        pool = np.sort(np.argsort(-w, kind="stable")[:size])
    return np.array(list(itertools.combinations(pool.tolist(), k)), dtype=np.int64)


def _surrogate_at_subsets(
    subsets: np.ndarray, n: int, w: np.ndarray, f: float, g: np.ndarray, B: np.ndarray | None
) -> np.ndarray:
    X = np.zeros((len(subsets), n))
    np.put_along_axis(X, subsets, 1.0, axis=1)
    D = X - w
    pred = f + D @ g
    if B is not None:
        pred = pred + 0.5 * np.einsum("mi,ij,mj->m", D, B, D)
    return pred


# ----------------------------------------------------------------------------- phases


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
            for i in S:
                R = tuple(x for x in S if x != i)
                fR, gR = oracle.value_and_grad(indicator(R, n))
                for j in outside:
                    moves.append((fR + gR[j], i, j))
        moves.sort(key=lambda m: m[0])
        moved = False
        n_tried = 0
        for _pred, i, j in moves:
            if n_tried >= swap_tries or not oracle.afford(1):
                break
            T = tuple(sorted((set(S) - {i}) | {j}))
            if T in tried:
                continue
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


# ----------------------------------------------------------------------------- drivers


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
                     progress=progress)
    candidates: list[Candidate] = []

    def best() -> tuple[tuple[int, ...], float]:
        if not candidates:
            return tuple(range(k)), math.inf
        c = min(candidates, key=lambda c: c.objective)
        return c.indices, c.objective

    def finish(w_rel, f_rel, traj, msg) -> SelectionResult:
        if oracle.truncated:
            note = f"evaluation budget max_evaluations={max_evaluations} reached"
            msg = f"{msg}; {note}" if msg else note
        S, fS = best()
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

    if method in ("greedy", "greedy_eval"):
        S: tuple[int, ...] = ()
        try:
            for _ in range(k):
                rest = [j for j in range(n) if j not in S]
                if method == "greedy":
                    _, g = oracle.value_and_grad(indicator(S, n))
                    j = rest[int(np.argmin(g[rest]))]
                    S = tuple(sorted(S + (j,)))
                else:
                    Ts = [tuple(sorted(S + (j,))) for j in rest]
                    vals = oracle.values(np.stack([indicator(T, n) for T in Ts]))
                    S = Ts[int(np.argmin(vals))]
            fS = float(oracle.values(indicator(S, n))[0])
            candidates.append(Candidate(S, fS, "greedy"))
        except _BudgetExhausted:
            pass
        return finish(None, None, [], "greedy completed" if candidates else "")

    milp = method == "milp"
    if w0 is None:
        w_start = np.full(n, k / n)
    else:
        w_start = np.asarray(w0, dtype=np.float64).ravel()
        if w_start.shape != (n,):
            raise ValueError(f"w0 must have shape ({n},), got {w_start.shape}")
        if np.any(w_start < -1e-12) or np.any(w_start > 1 + 1e-12):
            raise ValueError("w0 must lie in [0, 1]^n")
        if not milp and abs(w_start.sum() - k) > 1e-8:
            raise ValueError(f"w0 must sum to k={k} for method 'scp', sums to {w_start.sum()}")
        w_start = np.clip(w_start, 0.0, 1.0)
    if initial_radius is None:
        initial_radius = 2.0 if milp else 0.25
    if max_radius is None:
        max_radius = 2.0 * k if milp else 1.0
    if not (0 < initial_radius <= max_radius):
        raise ValueError(
            f"need 0 < initial_radius <= max_radius, got {initial_radius}, {max_radius}"
        )

    msg = ""
    w_rel = f_rel = None
    traj: list[SCPStep] = []
    try:
        st = _relax(
            oracle,
            k,
            n,
            w_start,
            milp=milp,
            curvature=curvature,
            max_iterations=int(max_iterations),
            initial_radius=float(initial_radius),
            max_radius=float(max_radius),
            min_radius=float(min_radius),
            eta=float(eta),
            ftol=float(ftol),
            solver=solver,
        )
        msg, traj = st.message, st.trajectory
        w_rel, f_rel = st.w.copy(), st.f
        # Binary k-points met on the way (iterates and trial points) are
        # candidates at no extra cost.
        for wk, fk in oracle.evaluated():
            if np.all(np.abs(wk - np.round(wk)) < 1e-9) and abs(wk.sum() - k) < 1e-6:
                T = _subset(wk)
                if T not in {c.indices for c in candidates}:
                    candidates.append(Candidate(T, fk, "iterate"))
        # Rounding: top-k of the relaxed iterate + surrogate-ranked vertices.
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
        # Local searches from the best distinct candidates.
        if swap_tries > 0:
            started: set[tuple[int, ...]] = set()
            for _ in range(n_starts):
                pool = sorted(
                    (
                        c
                        for c in candidates
                        if c.indices not in started and math.isfinite(c.objective)
                    ),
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
                    neighbourhood=swap_neighbourhood,
                    swap_tries=swap_tries,
                    max_rounds=max_swap_rounds,
                    candidates=candidates,
                )
                started.add(S)
    except _BudgetExhausted:
        pass
    return finish(w_rel, f_rel, traj, msg)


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
