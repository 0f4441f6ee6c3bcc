r"""Gradient-based least-squares parameter fitting with Laplace (Gauss–Newton) uncertainty.

[`fit`][cte_jax.treatment.inference.fit] minimises $\tfrac12\|r(\theta)\|^2$ for a
residual function r (typically (model − data)/σ, see
[`Targets`][cte_jax.treatment.inference.Targets]) with **optimistix**
Levenberg–Marquardt (QR linear solves from lineax), subject to box bounds.

**Bounds by smooth transforms.** The solver works on an unconstrained vector u and
θ = T(u) elementwise ([`BoundTransform`][cte_jax.treatment.inference.BoundTransform]),
with a scale s > 0 per parameter:

| bounds | θ = T(u) | dθ/du |
|---|---|---|
| lo < θ < hi | lo + (hi − lo)·σ(u) (scaled logit) | (hi − lo) σ(u)(1 − σ(u)) |
| lo < θ | lo + s·softplus(u) | s·σ(u) |
| θ < hi | hi − s·softplus(−u) | s·σ(−u) |
| none | s·u | s |

σ the logistic function. The default s is |θ₀ − lo| (resp. |hi − θ₀|, or
max(|θ₀|, 1)), so that u₀ = O(1) whatever the parameter's units (Z_trm ~ 10⁸ dyn s
cm⁻⁵ and a radius factor ~ 1 are equally conditioned). Bounds are never violated,
even by a failed step; an estimate that runs into a bound shows up as a tiny
dθ/du (`at_bound`).

**Uncertainty (Laplace approximation).** At the fit θ̂ with Jacobian
J = ∂r/∂θ (forward mode, one JVP per parameter) the Gauss–Newton covariance is

$$\Sigma_\theta = s^2\,(J^\top J)^{-1},\qquad s^2 = \frac{\|r(\hat\theta)\|^2}{m - p}$$

(the residual variance; with `scale_covariance=False`, s² = 1, appropriate when r is
already whitened by known σ). It is the inverse Hessian of the negative
log-likelihood $\tfrac{1}{2s^2}\|r\|^2$ without the second-derivative term
Σ r_i ∇²r_i, i.e. the Laplace approximation of the posterior under a flat prior.
In the unconstrained space Σ_u = s²(J_uᵀJ_u)⁻¹ with J_u = J·D, D = diag(dθ/du),
and the delta method gives back Σ_θ = D Σ_u D — for the Gauss–Newton
approximation the two routes agree exactly, so Σ_θ is computed directly in θ
(stable also where D → 0 near a bound) and Σ_u = D⁻¹ Σ_θ D⁻¹ is reported too.
(JᵀJ)⁻¹ is a pseudo-inverse by SVD of J with unit-norm columns (scale-free; singular
values below `rcond`·σ_max dropped),
so unidentifiable directions show as `rank` < p and are not silently inverted.
Standard errors are √diag Σ_θ, the correlation matrix Σ_ij/(SE_i SE_j).
[`FitResult.intervals`][cte_jax.treatment.inference.FitResult.intervals] gives
Wald intervals in θ or, mapped through T, in u (those respect the bounds).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

ResidualFn = Callable[[Float[Array, " p"], Any], Float[Array, "..."]]
"""r(θ, args) → residual array (any shape; flattened)."""

_KIND_BOTH, _KIND_LOWER, _KIND_UPPER, _KIND_NONE = 0, 1, 2, 3


# ----------------------------------------------------------------------------- transforms


def _softplus_inv(y: Array) -> Array:
    # log(expm1(y)) = y + log(1 - exp(-y)), stable for large and small y > 0.
    return y + jnp.log(-jnp.expm1(-y))


class BoundTransform(eqx.Module):
    """Elementwise smooth bijection between unconstrained u and bounded θ.

    Attributes:
        lower: Lower bounds, shape [p] (−∞ where none).
        upper: Upper bounds, shape [p] (+∞ where none).
        scale: Per-parameter scale s > 0 of the one-sided and unbounded maps.
        kinds: Static per-parameter kind: 0 two-sided (scaled logit), 1 lower
            only (softplus), 2 upper only (softplus), 3 unbounded (affine).
    """

    lower: Float[Array, " p"]
    upper: Float[Array, " p"]
    scale: Float[Array, " p"]
    kinds: tuple[int, ...] = eqx.field(static=True)

    @classmethod
    def from_bounds(
        cls,
        lower: ArrayLike | None,
        upper: ArrayLike | None,
        theta0: ArrayLike,
        *,
        scale: ArrayLike | None = None,
    ) -> BoundTransform:
        """Build the transform for bounds and a starting point.

        Arguments:
            lower: Lower bounds, scalar or shape [p]; None or −∞ for none.
            upper: Upper bounds, scalar or shape [p]; None or +∞ for none.
            theta0: Starting point, shape [p]; must lie strictly inside.
            scale: Scales s (default from θ₀, see the module docstring).

        Returns:
            The transform.

        Raises:
            ValueError: If shapes disagree, lower ≥ upper, or θ₀ is not strictly
                inside the bounds (the message names the parameter).
        """
        th = np.asarray(theta0, dtype=np.float64)
        if th.ndim != 1:
            raise ValueError(f"theta0 must be a 1-D array, got shape {th.shape}")
        p = th.size
        lo = np.full(p, -np.inf) if lower is None else np.asarray(lower, dtype=np.float64)
        hi = np.full(p, np.inf) if upper is None else np.asarray(upper, dtype=np.float64)
        try:
            lo = np.broadcast_to(lo, (p,)).copy()
            hi = np.broadcast_to(hi, (p,)).copy()
        except ValueError as e:
            raise ValueError(f"bounds do not match theta0 of {p} parameters") from e
        lo = np.where(np.isnan(lo), -np.inf, lo)
        hi = np.where(np.isnan(hi), np.inf, hi)
        for i in range(p):
            if not lo[i] < hi[i]:
                raise ValueError(f"parameter {i}: lower bound {lo[i]} >= upper bound {hi[i]}")
            if not (lo[i] < th[i] < hi[i]):
                raise ValueError(
                    f"parameter {i}: theta0 = {th[i]} is not strictly inside ({lo[i]}, {hi[i]})"
                )
        kinds = tuple(
            _KIND_BOTH
            if np.isfinite(lo[i]) and np.isfinite(hi[i])
            else _KIND_LOWER
            if np.isfinite(lo[i])
            else _KIND_UPPER
            if np.isfinite(hi[i])
            else _KIND_NONE
            for i in range(p)
        )
        if scale is None:
            s = np.where(
                np.array(kinds) == _KIND_LOWER,
                np.abs(th - np.where(np.isfinite(lo), lo, 0.0)),
                np.where(
                    np.array(kinds) == _KIND_UPPER,
                    np.abs(np.where(np.isfinite(hi), hi, 0.0) - th),
                    np.maximum(np.abs(th), 1.0),
                ),
            )
        else:
            s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (p,)).copy()
        if np.any(~np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"transform scales must be finite and > 0, got {s}")
        return cls(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(s), kinds)

    def _select(self, both: Array, low: Array, up: Array, none: Array) -> Array:
        k = jnp.asarray(self.kinds)
        return jnp.where(
            k == _KIND_BOTH,
            both,
            jnp.where(k == _KIND_LOWER, low, jnp.where(k == _KIND_UPPER, up, none)),
        )

    def _safe(self) -> tuple[Array, Array, Array]:
        # Replace infinite bounds by 0 where unused, so no inf·0 enters gradients.
        k = jnp.asarray(self.kinds)
        lo = jnp.where((k == _KIND_BOTH) | (k == _KIND_LOWER), self.lower, 0.0)
        hi = jnp.where((k == _KIND_BOTH) | (k == _KIND_UPPER), self.upper, 1.0)
        width = jnp.where(k == _KIND_BOTH, hi - lo, 1.0)
        return lo, hi, width

    def to_theta(self, u: Float[Array, " p"]) -> Float[Array, " p"]:
        """θ = T(u).

        Arguments:
            u: Unconstrained parameters, shape [p].

        Returns:
            Bounded parameters, shape [p].
        """
        lo, hi, width = self._safe()
        s = self.scale
        return self._select(
            lo + width * jax.nn.sigmoid(u),
            lo + s * jax.nn.softplus(u),
            hi - s * jax.nn.softplus(-u),
            s * u,
        )

    def to_unconstrained(self, theta: ArrayLike) -> Float[Array, " p"]:
        """u = T⁻¹(θ) (θ strictly inside the bounds).

        Arguments:
            theta: Bounded parameters, shape [p].

        Returns:
            Unconstrained parameters, shape [p].
        """
        th = jnp.asarray(theta, dtype=jnp.float64)
        lo, hi, width = self._safe()
        s = self.scale
        k = jnp.asarray(self.kinds)
        frac = jnp.where(k == _KIND_BOTH, (th - lo) / width, 0.5)
        above = jnp.where(k == _KIND_LOWER, (th - lo) / s, 1.0)
        below = jnp.where(k == _KIND_UPPER, (hi - th) / s, 1.0)
        return self._select(
            jnp.log(frac) - jnp.log1p(-frac),
            _softplus_inv(above),
            -_softplus_inv(below),
            th / s,
        )

    def derivative(self, u: Float[Array, " p"]) -> Float[Array, " p"]:
        """dθ/du, the diagonal of the transform's Jacobian D.

        Arguments:
            u: Unconstrained parameters, shape [p].

        Returns:
            dθ_i/du_i, shape [p].
        """
        _, _, width = self._safe()
        s = self.scale
        sg = jax.nn.sigmoid(u)
        return self._select(width * sg * (1.0 - sg), s * sg, s * jax.nn.sigmoid(-u), s)


# ----------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What [`fit`][cte_jax.treatment.inference.fit] returns (host arrays).

    Attributes:
        theta: Estimate θ̂, shape [p].
        theta_unconstrained: u = T⁻¹(θ̂), shape [p].
        covariance: Σ_θ, Gauss–Newton/Laplace covariance in θ, shape [p, p].
        standard_errors: √diag Σ_θ, shape [p].
        correlation: Correlation matrix of θ̂, shape [p, p].
        covariance_unconstrained: Σ_u = D⁻¹ Σ_θ D⁻¹, shape [p, p].
        jacobian: J = ∂r/∂θ at θ̂, shape [m, p].
        residuals: r(θ̂) flattened, shape [m].
        cost: ½‖r(θ̂)‖².
        residual_variance: s² used to scale the covariance (‖r‖²/(m − p), or 1).
        dof: m − p.
        rank: Numerical rank of J (p when every parameter is identifiable).
        condition_number: σ_max/σ_min of J with unit-norm columns (scale-free; ∞ if rank-deficient).
        gradient_norm: ‖Jᵀr‖∞ at θ̂ (≈ 0 at an interior minimum).
        at_bound: Per parameter, whether dθ/du < 1e-6·(dθ/du at a mid-point),
            i.e. the estimate sits against a bound and its Laplace interval is
            not meaningful.
        converged: Whether optimistix reported success.
        message: optimistix's message ("" on success).
        num_steps: Levenberg–Marquardt steps taken.
        transform: The [`BoundTransform`][cte_jax.treatment.inference.BoundTransform].
    """

    theta: np.ndarray
    theta_unconstrained: np.ndarray
    covariance: np.ndarray
    standard_errors: np.ndarray
    correlation: np.ndarray
    covariance_unconstrained: np.ndarray
    jacobian: np.ndarray
    residuals: np.ndarray
    cost: float
    residual_variance: float
    dof: int
    rank: int
    condition_number: float
    gradient_norm: float
    at_bound: np.ndarray
    converged: bool
    message: str
    num_steps: int
    transform: BoundTransform

    def intervals(
        self, level: float = 0.95, *, space: Literal["theta", "unconstrained"] = "theta"
    ) -> np.ndarray:
        """Wald confidence (Laplace credible) intervals.

        Arguments:
            level: Coverage, 0 < level < 1.
            space: `"theta"`: θ̂ ± z·SE (may cross a bound); `"unconstrained"`:
                û ± z·SE_u mapped through T (asymmetric, inside the bounds).

        Returns:
            Array [p, 2] of (low, high).

        Raises:
            ValueError: On a level outside (0, 1) or an unknown space.
        """
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level}")
        from scipy.stats import norm

        z = float(norm.ppf(0.5 + level / 2))
        if space == "theta":
            return np.stack(
                [self.theta - z * self.standard_errors, self.theta + z * self.standard_errors], 1
            )
        if space == "unconstrained":
            se_u = np.sqrt(np.maximum(np.diag(self.covariance_unconstrained), 0.0))
            lo = np.asarray(
                self.transform.to_theta(jnp.asarray(self.theta_unconstrained - z * se_u))
            )
            hi = np.asarray(
                self.transform.to_theta(jnp.asarray(self.theta_unconstrained + z * se_u))
            )
            return np.stack([np.minimum(lo, hi), np.maximum(lo, hi)], 1)
        raise ValueError(f"space must be 'theta' or 'unconstrained', got {space!r}")

    def summary(self, names: Sequence[str] | None = None) -> str:
        """A small table of estimates, standard errors and convergence.

        Arguments:
            names: Parameter names (default θ0, θ1, …).

        Returns:
            Multi-line text.
        """
        names = list(names) if names is not None else [f"theta{i}" for i in range(self.theta.size)]
        lines = [f"{'parameter':>12} {'estimate':>13} {'std. error':>13}"]
        for nm, t, se, b in zip(names, self.theta, self.standard_errors, self.at_bound):
            lines.append(f"{nm:>12} {t:13.6g} {se:13.6g}" + ("  (at bound)" if b else ""))
        lines.append(
            f"cost {self.cost:.6g}, s^2 {self.residual_variance:.4g} (dof {self.dof}), "
            f"rank {self.rank}, cond {self.condition_number:.3g}, steps {self.num_steps}, "
            f"converged {self.converged}" + (f" ({self.message})" if self.message else "")
        )
        return "\n".join(lines)


# ----------------------------------------------------------------------------- fitting


def _dense_jvp_residual(
    f: Callable[[Array, Any], Array], u: Array, ctx: Any
) -> Array:
    """f(u, ctx) with a JVP rule in u that materialises ∂f/∂u by p forward tangents.

    optimistix linearises the residual once per Levenberg–Marquardt evaluation
    (`jax.linearize`) and applies the linear map column by column in its QR solves.
    For a time-stepped model that linearisation stores the tangent residuals of
    every time step (memory ∝ steps × state, 7.5 GB for a T/16384, six-period run of
    the built-in network) and every application replays it. Here the JVP rule
    computes r and the m × p Jacobian J in one forward-mode pass and returns J u̇:
    under `jax.linearize` J is primal (known) data, so the stored linearisation is J
    itself and each application a matrix product. `ctx` (data, the bound
    transform) is passed explicitly rather than closed over, since the solver traces
    the residual under its own transformations; it is not differentiated.
    """
    dyn, static = eqx.partition(ctx, eqx.is_array)

    @jax.custom_jvp
    def g(v: Array, d: Any) -> Array:
        return f(v, eqx.combine(d, static))

    @g.defjvp
    def g_jvp(primals: tuple[Array, Any], tangents: tuple[Array, Any]) -> tuple[Array, Array]:
        (v, d), (dv, _) = primals, tangents

        def both(w: Array) -> tuple[Array, Array]:
            r = f(w, eqx.combine(d, static))
            return r, r

        J, r = jax.jacfwd(both, has_aux=True)(v)
        return r, J @ dv

    return g(u, dyn)


@eqx.filter_jit
def _solve(
    residual_fn: ResidualFn,
    transform: BoundTransform,
    u0: Array,
    args: Any,
    rtol: float,
    atol: float,
    max_steps: int,
    step_jacobian: str,
    verbose: bool,
    progress: Callable[[Array], None] | None = None,
) -> tuple[Array, Any, Array]:
    def r_of(u, ctx):
        tr, a = ctx
        return jnp.ravel(residual_fn(tr.to_theta(u), a))

    def fn(u, a):
        if step_jacobian == "dense":
            r = _dense_jvp_residual(r_of, u, (transform, a))
        else:
            r = r_of(u, (transform, a))
        if progress is not None:
            jax.debug.callback(progress, 0.5 * jnp.sum(r**2))
        return r

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=verbose)
    sol = optx.least_squares(fn, solver, u0, args, max_steps=max_steps, throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


@eqx.filter_jit
def _linearise(residual_fn: ResidualFn, theta: Array, args: Any, mode: str) -> tuple[Array, Array]:
    def fn(t):
        return jnp.ravel(residual_fn(t, args))

    r = fn(theta)
    J = jax.jacfwd(fn)(theta) if mode == "fwd" else jax.jacrev(fn)(theta)
    return r, J


def fit(
    residual_fn: ResidualFn,
    theta0: ArrayLike,
    *,
    bounds: tuple[ArrayLike | None, ArrayLike | None] = (None, None),
    args: Any = None,
    scale: ArrayLike | None = None,
    scale_covariance: bool = True,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 256,
    jacobian: Literal["fwd", "rev"] = "fwd",
    rcond: float = 1e-10,
    step_jacobian: Literal["dense", "linearize"] = "dense",
    verbose: bool = False,
    progress: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Bounded nonlinear least squares with Gauss–Newton (Laplace) uncertainty.

    Minimises ½‖r(θ, args)‖² over lo < θ < hi with optimistix
    Levenberg–Marquardt in the unconstrained variables u, θ = T(u) (module
    docstring). The solve is jitted with `residual_fn` static: repeated fits with
    the same function object and new `args` (e.g. new data) reuse one compilation.

    Arguments:
        residual_fn: r(θ, args) → residuals (any shape), typically
            (model − data)/σ. Must be JAX-differentiable in θ.
        theta0: Starting point, shape [p], strictly inside the bounds.
        bounds: (lower, upper), each None, a scalar or shape [p]; ±∞ (or None)
            where a side is unbounded (the scipy `least_squares` convention).
        args: Passed to `residual_fn` (data, a model pytree, …).
        scale: Scales s of the one-sided/unbounded transforms (default from θ₀).
        scale_covariance: Scale (JᵀJ)⁻¹ by the residual variance ‖r‖²/(m − p)
            (True) or take s² = 1 (False: residuals whitened by known σ).
        rtol: Relative tolerance of the Levenberg–Marquardt termination
            (optimistix's Cauchy test: every parameter and every residual change
            below atol + rtol·|value|).
        atol: Absolute tolerance of the termination. For residuals from a
            time-stepped simulation take ~1e-8: the default 1e-10 can sit at their
            round-off floor, so the solve stalls without terminating (notebook 05's
            full size, measured).
        max_steps: Maximum Levenberg–Marquardt steps.
        jacobian: Jacobian for the covariance by forward (`"fwd"`, p JVPs: the
            right choice for few parameters) or reverse mode (`"rev"`, m VJPs).
        rcond: Relative cut-off of singular values of J (columns scaled to unit norm) in the pseudo-inverse.
        step_jacobian: How each Levenberg–Marquardt evaluation differentiates r:
            `"dense"` (default) computes the m × p Jacobian by p batched
            forward-mode tangents alongside r, so memory is that of one forward
            run and the solver's linear algebra works on J; `"linearize"` is
            optimistix's own `jax.linearize`, which stores the linearisation of the
            whole computation (for a time-stepped model memory grows with the
            number of steps; each application of J replays it). Both give the same
            steps up to rounding.
        verbose: Print optimistix's per-step log (step, accepted steps, loss, step
            size, iterate u) from inside the jitted loop, to follow a long fit.
        progress: Host callback `f(evaluation, cost)` after each residual evaluation
            of the solve (one per Levenberg–Marquardt step, accepted or not; cost =
            ½‖r‖²), for progress lines; it is a static argument (a new function
            compiles the solve anew).

    Returns:
        A [`FitResult`][cte_jax.treatment.inference.FitResult]. A fit that did not
        converge is returned with `converged=False` and the message, not raised.

    Raises:
        ValueError: On invalid bounds or θ₀ outside them, on fewer residuals than
            parameters, or on non-finite residuals at θ₀.
    """
    lower, upper = bounds
    transform = BoundTransform.from_bounds(lower, upper, theta0, scale=scale)
    th0 = jnp.asarray(theta0, dtype=jnp.float64)
    r0 = np.asarray(jnp.ravel(residual_fn(th0, args)))
    p = th0.size
    m = r0.size
    if m < p:
        raise ValueError(f"{m} residuals cannot determine {p} parameters")
    if not np.all(np.isfinite(r0)):
        bad = np.flatnonzero(~np.isfinite(r0))[:5].tolist()
        raise ValueError(f"residuals are not finite at theta0 (entries {bad} …)")
    if jacobian not in ("fwd", "rev"):
        raise ValueError(f"jacobian must be 'fwd' or 'rev', got {jacobian!r}")
    if step_jacobian not in ("dense", "linearize"):
        raise ValueError(
            f"step_jacobian must be 'dense' or 'linearize', got {step_jacobian!r}"
        )
    u0 = transform.to_unconstrained(th0)
    host = None
    if progress is not None:
        count = [0]

        def host(cost):
            count[0] += 1
            progress(count[0], float(cost))

    u, result, steps = _solve(
        residual_fn, transform, u0, args, float(rtol), float(atol), int(max_steps),
        step_jacobian, bool(verbose), host,
    )
    converged = bool(result == optx.RESULTS.successful)
    message = "" if converged else optx.RESULTS[result]
    theta = transform.to_theta(u)
    r, J = _linearise(residual_fn, theta, args, jacobian)
    r = np.asarray(r, dtype=np.float64)
    J = np.asarray(J, dtype=np.float64).reshape(m, p)
    chi2 = float(r @ r)
    dof = m - p
    s2 = chi2 / dof if (scale_covariance and dof > 0) else 1.0
    # Equilibrate the columns before the SVD: parameters of very different scales
    # (a severity ~1 next to Z_trm ~1e8 g cm⁻⁴ s⁻¹) give singular values many decades
    # apart, and a cut-off relative to the largest would drop well-determined
    # directions and report ~0 variance for them. cov = C (J_cᵀ J_c)⁺ C, J_c = J C,
    # is the same matrix for full rank; rcond then judges conditioning, not units.
    cnorm = np.linalg.norm(J, axis=0)
    col = np.where(cnorm > 0, 1.0 / np.where(cnorm > 0, cnorm, 1.0), 1.0)
    U, sv, Vt = np.linalg.svd(J * col[None, :], full_matrices=False)
    keep = sv > rcond * (sv[0] if sv.size and sv[0] > 0 else 1.0)
    rank = int(np.sum(keep))
    inv_s2 = np.where(keep, 1.0 / np.where(keep, sv, 1.0) ** 2, 0.0)
    cov = s2 * col[:, None] * ((Vt.T * inv_s2) @ Vt) * col[None, :]
    cov = 0.5 * (cov + cov.T)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr = np.where(np.outer(se, se) > 0, corr, np.nan)
    np.fill_diagonal(corr, np.where(se > 0, 1.0, np.nan))
    D = np.asarray(transform.derivative(u))
    D_mid = np.asarray(transform.derivative(jnp.zeros_like(u)))
    with np.errstate(invalid="ignore", divide="ignore"):
        Dinv = np.where(D > 0, 1.0 / D, np.inf)
        cov_u = cov * np.outer(Dinv, Dinv)
    cond = float(sv[0] / sv[-1]) if rank == p and sv[-1] > 0 else math.inf
    return FitResult(
        theta=np.asarray(theta, dtype=np.float64),
        theta_unconstrained=np.asarray(u, dtype=np.float64),
        covariance=cov,
        standard_errors=se,
        correlation=corr,
        covariance_unconstrained=cov_u,
        jacobian=J,
        residuals=r,
        cost=0.5 * chi2,
        residual_variance=float(s2),
        dof=int(dof),
        rank=rank,
        condition_number=cond,
        gradient_norm=float(np.max(np.abs(J.T @ r))) if p else 0.0,
        at_bound=D < 1e-6 * D_mid,
        converged=converged,
        message=str(message),
        num_steps=int(steps),
        transform=transform,
    )


# ----------------------------------------------------------------------------- targets


@dataclasses.dataclass(frozen=True)
class Targets:
    """Measurements {name: (value, σ)} turned into whitened residuals.

    The residual of a target is (model − value)/σ, flattened; targets are
    concatenated in the order given. A value may be a scalar (mean, systolic,
    diastolic MPA pressure, the LPA/RPA flow split) or an array (an MPA pressure
    waveform); σ is a scalar or an array broadcastable to the value.

    Attributes:
        names: Target names, in residual order.
        values: Measured values (numpy arrays).
        sigmas: Standard deviations, broadcast to the values' shapes.
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    sigmas: tuple[np.ndarray, ...]

    @classmethod
    def from_dict(cls, measurements: Mapping[str, tuple[ArrayLike, ArrayLike]]) -> Targets:
        """Build from `{name: (value, sigma)}`.

        Arguments:
            measurements: Mapping of target name to (value, σ).

        Returns:
            The targets.

        Raises:
            ValueError: If it is empty, an entry is not a (value, σ) pair, a value
                is not finite, or a σ is not finite and > 0 or does not broadcast.
        """
        if not measurements:
            raise ValueError("no measurements given")
        names, values, sigmas = [], [], []
        for name, entry in measurements.items():
            try:
                value, sigma = entry
            except (TypeError, ValueError) as e:
                raise ValueError(f"measurement {name!r} must be a (value, sigma) pair") from e
            v = np.asarray(value, dtype=np.float64)
            s = np.asarray(sigma, dtype=np.float64)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"measurement {name!r} has non-finite values")
            try:
                s = np.broadcast_to(s, v.shape).copy()
            except ValueError as e:
                raise ValueError(
                    f"sigma of {name!r} (shape {s.shape}) does not broadcast to {v.shape}"
                ) from e
            if not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(f"sigma of {name!r} must be finite and > 0")
            names.append(str(name))
            values.append(v)
            sigmas.append(s)
        return cls(tuple(names), tuple(values), tuple(sigmas))

    @property
    def size(self) -> int:
        """Total number of residuals."""
        return int(sum(v.size for v in self.values))

    @property
    def slices(self) -> dict[str, slice]:
        """Where each target sits in the flattened residual vector."""
        out, start = {}, 0
        for name, v in zip(self.names, self.values):
            out[name] = slice(start, start + v.size)
            start += v.size
        return out

    def residuals(self, outputs: Mapping[str, ArrayLike]) -> Float[Array, " m"]:
        """Whitened residuals (model − value)/σ of a model's outputs.

        Arguments:
            outputs: Mapping containing (at least) every target name; extra
                entries are ignored.

        Returns:
            Flattened residuals, shape [size].

        Raises:
            KeyError: If a target is missing from `outputs`.
            ValueError: If an output's shape differs from its measurement's.
        """
        parts = []
        for name, v, s in zip(self.names, self.values, self.sigmas):
            if name not in outputs:
                raise KeyError(f"model output lacks target {name!r} (has {sorted(outputs)})")
            y = jnp.asarray(outputs[name])
            if y.shape != v.shape:
                raise ValueError(f"output {name!r} has shape {y.shape}, measurement {v.shape}")
            parts.append(jnp.ravel((y - v) / s))
        return jnp.concatenate(parts)

    def residual_fn(
        self, model_fn: Callable[[Float[Array, " p"], Any], Mapping[str, ArrayLike]]
    ) -> ResidualFn:
        """Residual function r(θ, args) for [`fit`][cte_jax.treatment.inference.fit].

        Arguments:
            model_fn: (θ, args) → {name: prediction}.

        Returns:
            r(θ, args) = `self.residuals(model_fn(θ, args))`.
        """

        def residual(theta: Array, args: Any) -> Array:
            return self.residuals(model_fn(theta, args))

        return residual

    def split(self, r: ArrayLike) -> dict[str, np.ndarray]:
        """Split a flattened residual vector back into targets (reshaped).

        Arguments:
            r: Residuals, shape [size].

        Returns:
            {name: residual array of the measurement's shape}.
        """
        r = np.asarray(r)
        return {n: r[sl].reshape(v.shape) for (n, sl), v in zip(self.slices.items(), self.values)}


def make_residual_fn(
    measurements: Mapping[str, tuple[ArrayLike, ArrayLike]],
    model_fn: Callable[[Float[Array, " p"], Any], Mapping[str, ArrayLike]],
) -> tuple[ResidualFn, Targets]:
    """Residuals from a dict of measurements and a model returning the same names.

    Arguments:
        measurements: {name: (value, σ)}, e.g. `{"p_mean": (22.0, 1.0),
            "p_mpa": (waveform, 1.5), "lpa_fraction": (0.45, 0.03)}`.
        model_fn: (θ, args) → {name: prediction}.

    Returns:
        (residual_fn, targets): r(θ, args) for
        [`fit`][cte_jax.treatment.inference.fit] and the
        [`Targets`][cte_jax.treatment.inference.Targets] (for `split`, `slices`).
    """
    targets = Targets.from_dict(measurements)
    return targets.residual_fn(model_fn), targets


__all__ = [
    "BoundTransform",
    "FitResult",
    "ResidualFn",
    "Targets",
    "fit",
    "make_residual_fn",
]
