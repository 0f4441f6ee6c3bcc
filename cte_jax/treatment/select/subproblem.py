r"""The SCP's convex pieces: trust-region subproblems (cvxpy QP / MILP) and the surrogate.

[`solve_subproblem`][cte_jax.treatment.select.solve_subproblem] solves one
subproblem of the relaxation (`method="scp"`, a QP) or of its cardinality variant
(`method="milp"`); `_damped_bfgs` keeps the surrogate's curvature B positive
definite; `_surrogate_at_subsets` evaluates m(d) = f + gᵀd + ½dᵀBd at 0/1 vertices
for the rounding step (no simulation).
"""

from __future__ import annotations

import itertools
import math

import cvxpy as cp
import numpy as np
from jaxtyping import ArrayLike

from ._common import _MAX_ENUMERATED, SubproblemSolution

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
