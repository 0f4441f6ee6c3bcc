r"""Bayesian calibration: the posterior of bounded parameters by NUTS, and its diagnostics.

**Measurement model.** Measurements y_k with standard deviations σ_k (a
[`Targets`][cte_jax.treatment.inference.Targets] set) and a model ŷ(θ) give the
whitened residual r(θ) = (ŷ(θ) − y)/σ and the Gaussian likelihood
p(y | θ) ∝ exp(−½‖r(θ)‖²) (independent errors, σ known). With a prior p(θ) the
posterior is p(θ | y) ∝ exp(−½‖r(θ)‖²) p(θ).

**Transform.** The sampler works on the unconstrained u of the
[`BoundTransform`][cte_jax.treatment.inference.BoundTransform] of the bounds, θ = T(u)
(the same maps as [`fit`][cte_jax.treatment.inference.fit]). The density of u carries
the transform's Jacobian, so the potential energy NUTS samples is

$$U(u) = \tfrac12\|r(T(u))\|^2 - \log p(T(u)) - \sum_i \log \frac{d\theta_i}{du_i}
\qquad (1)$$

(log dθ/du in a stable form: log w − softplus(u) − softplus(−u) for a two-sided
logit map of width w, log s − softplus(∓u) for a one-sided one, log s for none).

**Priors** ([`Prior`][cte_jax.treatment.posterior.Prior]), per parameter, up to a
constant (MCMC needs none):

| kind | parameters | log p(θ) | support |
|---|---|---|---|
| `uniform` (default) | lower, upper (default: the bounds) | 0 | the bounds |
| `loguniform` | lower > 0, upper (finite) | −ln θ | the bounds |
| `normal` | loc (mean), scale (SD) | −½((θ − loc)/scale)² | the bounds (truncated) |
| `lognormal` | loc, scale of ln θ | −ln θ − ½((ln θ − loc)/scale)² | the bounds, θ > 0 |

A uniform prior on a one-sided or unbounded parameter is flat and improper; the
posterior is then proper only where the data identify the parameter.

**Gradient.** NUTS takes ∇U by reverse mode. The residual has few inputs (p) and
many outputs through a time-stepped solver, so its Jacobian J_u = ∂r/∂u is computed
by p forward-mode tangents alongside r (the custom JVP rule of `fit`'s steps): the
reverse pass then only transposes J_u, ∇U = J_uᵀ r − ∇ log p − ∇ Σ log dθ/du (2).
Forward mode compiles and runs much faster than reverse mode through the solver here.

**Sampler.** NumPyro's NUTS kernel (multinomial NUTS with Stan's windowed warmup:
dual-averaging step size towards the target acceptance, dense or diagonal mass
matrix from the warmup windows), driven here with the chains vmapped as one
computation (NumPyro's `chain_method="vectorized"`), in blocks of iterations so that
a progress line can be printed after each.

**Diagnostics** (Vehtari, Gelman, Simpson, Carpenter & Bürkner 2021, "Rank-normalization,
folding, and localization: an improved R̂", Bayesian Analysis 16(2)):
[`rhat`][cte_jax.treatment.posterior.rhat] the rank-normalised split R̂ (the larger of
the bulk and the folded one), [`ess_bulk`][cte_jax.treatment.posterior.ess_bulk] the
ESS of the rank-normalised split chains, [`ess_tail`][cte_jax.treatment.posterior.ess_tail]
the smaller ESS of the 5 % and 95 % quantile indicators. The autocorrelation sum is
NumPyro's (`numpyro.diagnostics.effective_sample_size`, Geyer's initial monotone
sequence).

**Draws file layout** (the contract of `cte-jax infer --method nuts` and of readers
such as `cte-jax bpa --posterior`), written by
[`write_draws`][cte_jax.treatment.posterior.write_draws] and read back by
[`read_draws`][cte_jax.treatment.posterior.read_draws]:
`draws.npz` with `names` [p] (str), `theta` [chains, draws, p] (θ, cgs units),
`log_density` [chains, draws] (−U(u) of eq. 1, up to a constant) and `diverging`
[chains, draws] (bool); `draws.csv` with the header `chain,draw,<names…>` and one
row per draw.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .inference import (
    _KIND_BOTH,
    _KIND_LOWER,
    _KIND_UPPER,
    BoundTransform,
    ResidualFn,
    _dense_jvp_residual,
)

PRIOR_KINDS: tuple[str, ...] = ("uniform", "loguniform", "normal", "lognormal")
"""Prior kinds, in the order of their integer codes."""

ProgressFn = Callable[[str, int, int, Mapping[str, float]], None]
"""progress(phase, done, total, info): phase `"warmup"` or `"sampling"`, iterations
done of the phase's total, info {"step_size": mean step size, "accept": mean
acceptance of the block, "divergences": post-warmup divergences so far,
"seconds": wall time of the block}."""


# ----------------------------------------------------------------------------- priors


@dataclasses.dataclass(frozen=True)
class Prior:
    """Prior of one parameter (module docstring, the table of kinds).

    Attributes:
        kind: `"uniform"`, `"loguniform"`, `"normal"` or `"lognormal"`.
        lower: Lower end of a uniform / loguniform prior (None: the parameter's
            lower bound); for the other kinds, an extra truncation bound.
        upper: Upper end, likewise.
        loc: Mean of a normal prior, mean of ln θ of a lognormal one.
        scale: SD of a normal prior (θ units), SD of ln θ of a lognormal one (> 0).
    """

    kind: str = "uniform"
    lower: float | None = None
    upper: float | None = None
    loc: float | None = None
    scale: float | None = None

    def __post_init__(self):
        if self.kind not in PRIOR_KINDS:
            raise ValueError(f"prior kind {self.kind!r} unknown; choose from {', '.join(PRIOR_KINDS)}")
        if self.kind in ("normal", "lognormal"):
            if self.loc is None or self.scale is None:
                raise ValueError(f"a {self.kind} prior needs 'loc' and 'scale'")
            if not (math.isfinite(self.loc) and math.isfinite(self.scale) and self.scale > 0):
                raise ValueError(f"a {self.kind} prior needs a finite loc and a finite scale > 0, "
                                 f"got loc {self.loc}, scale {self.scale}")
        elif self.loc is not None or self.scale is not None:
            raise ValueError(f"a {self.kind} prior takes 'lower' and 'upper', not loc/scale")

    @classmethod
    def from_dict(cls, spec: Mapping[str, Any]) -> Prior:
        """From a targets-file entry such as `{"kind": "lognormal", "loc": 23.0, "scale": 1.0}`.

        Raises:
            ValueError: for an unknown key or kind, or missing or invalid numbers.
        """
        if not isinstance(spec, Mapping):
            raise ValueError(f"a prior must be an object with 'kind', got {spec!r}")
        allowed = {"kind", "lower", "upper", "loc", "scale"}
        extra = sorted(set(spec) - allowed)
        if extra:
            raise ValueError(f"unknown prior key(s) {extra}; allowed: {sorted(allowed)}")
        vals: dict[str, Any] = {"kind": str(spec.get("kind", "uniform"))}
        for k in ("lower", "upper", "loc", "scale"):
            if spec.get(k) is not None:
                try:
                    vals[k] = float(spec[k])
                except (TypeError, ValueError):
                    raise ValueError(f"prior {k!r} must be a number, got {spec[k]!r}") from None
        return cls(**vals)

    def to_dict(self) -> dict[str, Any]:
        """The targets-file form (None entries left out)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


class PriorSet(eqx.Module):
    """Log prior density of θ, vectorised over the parameters (pure jnp).

    Attributes:
        loc: Per parameter: normal mean / lognormal mean of ln θ (0 otherwise).
        scale: Per parameter: normal SD / lognormal SD of ln θ (1 otherwise).
        kinds: Static integer code of each kind (index into
            [`PRIOR_KINDS`][cte_jax.treatment.posterior.PRIOR_KINDS]).
    """

    loc: Float[Array, " p"]
    scale: Float[Array, " p"]
    kinds: tuple[int, ...] = eqx.field(static=True)

    def log_prob(self, theta: Float[Array, " p"]) -> Float[Array, ""]:
        """Σ_i log p_i(θ_i), up to a constant (module docstring)."""
        k = jnp.asarray(self.kinds)
        safe = jnp.where((k == 1) | (k == 3), theta, 1.0)
        log_t = jnp.log(jnp.maximum(safe, 1e-300))
        z_n = (theta - self.loc) / self.scale
        z_ln = (log_t - self.loc) / self.scale
        lp = jnp.where(k == 1, -log_t,
                       jnp.where(k == 2, -0.5 * z_n**2,
                                 jnp.where(k == 3, -log_t - 0.5 * z_ln**2, 0.0)))
        return jnp.sum(lp)


def resolve_priors(
    priors: Sequence[Prior | None] | None,
    lower: ArrayLike | None,
    upper: ArrayLike | None,
    p: int,
) -> tuple[PriorSet, np.ndarray, np.ndarray]:
    """(prior set, sampling lower bounds, upper bounds) from priors and bounds.

    The sampling bounds are the parameter bounds intersected with a prior's own
    `lower`/`upper`.

    Raises:
        ValueError: for a wrong number of priors, an empty intersection, a loguniform
            prior without finite bounds > 0, or a (log)normal-in-ln θ prior whose
            support allows θ ≤ 0 (the message names the parameter index).
    """
    lo = np.full(p, -np.inf) if lower is None else np.broadcast_to(
        np.asarray(lower, dtype=float), (p,)).copy()
    hi = np.full(p, np.inf) if upper is None else np.broadcast_to(
        np.asarray(upper, dtype=float), (p,)).copy()
    pri = [None] * p if priors is None else list(priors)
    if len(pri) != p:
        raise ValueError(f"{len(pri)} priors given for {p} parameters")
    kinds, loc, scale = [], np.zeros(p), np.ones(p)
    for i, pr in enumerate(pri):
        pr = pr or Prior()
        if pr.lower is not None:
            lo[i] = max(lo[i], pr.lower)
        if pr.upper is not None:
            hi[i] = min(hi[i], pr.upper)
        if not lo[i] < hi[i]:
            raise ValueError(f"parameter {i}: the prior's range and the bounds do not overlap "
                             f"({lo[i]} >= {hi[i]})")
        if pr.kind == "loguniform" and not (lo[i] > 0 and np.isfinite(hi[i])):
            raise ValueError(f"parameter {i}: a loguniform prior needs 0 < lower < upper < inf, "
                             f"got ({lo[i]}, {hi[i]})")
        if pr.kind == "lognormal" and not lo[i] >= 0:
            raise ValueError(f"parameter {i}: a lognormal prior needs lower >= 0, got {lo[i]}")
        kinds.append(PRIOR_KINDS.index(pr.kind))
        if pr.kind in ("normal", "lognormal"):
            loc[i], scale[i] = pr.loc, pr.scale
    return PriorSet(jnp.asarray(loc), jnp.asarray(scale), tuple(kinds)), lo, hi


def log_abs_det_jacobian(transform: BoundTransform, u: Float[Array, " p"]) -> Float[Array, " p"]:
    """log dθ_i/du_i of the transform, elementwise, in a form stable for any u (eq. 1)."""
    lo, hi, width = transform._safe()
    k = jnp.asarray(transform.kinds)
    log_s = jnp.log(transform.scale)
    sp, sm = jax.nn.softplus(u), jax.nn.softplus(-u)
    return jnp.where(
        k == _KIND_BOTH, jnp.log(width) - sp - sm,
        jnp.where(k == _KIND_LOWER, log_s - sm, jnp.where(k == _KIND_UPPER, log_s - sp, log_s)))


def potential_energy(
    residual_fn: ResidualFn,
    u: Float[Array, " p"],
    transform: BoundTransform,
    priors: PriorSet,
    args: Any = None,
) -> Float[Array, ""]:
    """U(u) of eq. 1; its gradient is eq. 2 (J_u by p forward-mode tangents).

    Arguments:
        residual_fn: r(θ, args), whitened residuals (model − data)/σ.
        u: Unconstrained parameters, [p].
        transform: θ = T(u).
        priors: The prior set.
        args: Passed to `residual_fn` (not differentiated).

    Returns:
        U(u) (dimensionless; −log density of u up to a constant).
    """

    def r_of(v: Array, ctx: Any) -> Array:
        tr, a = ctx
        return jnp.ravel(residual_fn(tr.to_theta(v), a))

    r = _dense_jvp_residual(r_of, u, (transform, args))
    theta = transform.to_theta(u)
    return (0.5 * jnp.sum(r**2) - priors.log_prob(theta)
            - jnp.sum(log_abs_det_jacobian(transform, u)))


# ----------------------------------------------------------------------------- diagnostics


def _as_chains(x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[1] < 4:
        raise ValueError(f"draws must have shape [chains, draws ≥ 4, ...], got {a.shape}")
    return a


def split_chains(x: ArrayLike) -> np.ndarray:
    """[C, N, ...] → [2C, N // 2, ...]: each chain's first and second half (the middle
    draw of an odd N dropped)."""
    a = _as_chains(x)
    h = a.shape[1] // 2
    return np.concatenate([a[:, :h], a[:, a.shape[1] - h:]], axis=0)


def rank_normalize(x: ArrayLike) -> np.ndarray:
    """z = Φ⁻¹((rank − 3/8)/(S + 1/4)) over the S pooled draws of each trailing entry
    (average ranks for ties; Vehtari et al. 2021, eq. 14)."""
    from scipy.stats import norm, rankdata

    a = np.asarray(x, dtype=np.float64)
    c, n = a.shape[:2]
    flat = a.reshape(c * n, -1)
    r = rankdata(flat, axis=0, method="average")
    z = norm.ppf((r - 0.375) / (c * n + 0.25))
    return z.reshape(a.shape)


def _rhat_basic(x: np.ndarray) -> np.ndarray:
    from numpyro.diagnostics import gelman_rubin

    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(gelman_rubin(x), dtype=np.float64)


def _ess_basic(x: np.ndarray) -> np.ndarray:
    from numpyro.diagnostics import effective_sample_size

    n = x.shape[0] * x.shape[1]
    var = x.reshape(n, -1).var(axis=0).reshape(x.shape[2:])
    with np.errstate(invalid="ignore", divide="ignore"):
        ess = np.asarray(effective_sample_size(x), dtype=np.float64)
        # Stan's bound τ ≥ 1/log10(n), i.e. ESS ≤ n·log10(n): numpyro leaves it out, and
        # for very short chains (4 draws: split halves of 2) its τ can be ≤ 0, i.e. a
        # negative or infinite ESS
        tau = np.maximum(n / ess, 1.0 / np.log10(n))
        ess = n / tau
    return np.where(var > 0, ess, np.nan)


def rhat(x: ArrayLike) -> np.ndarray:
    """Rank-normalised split R̂: max(bulk R̂, folded R̂) (Vehtari et al. 2021, sec. 4.2).

    Arguments:
        x: Draws [chains, draws ≥ 4, ...] (trailing axes: parameters).

    Returns:
        R̂ per trailing entry (→ 1 for mixed chains; ≥ 1.01 signals trouble).
    """
    s = split_chains(x)
    bulk = _rhat_basic(rank_normalize(s))
    fold = _rhat_basic(rank_normalize(np.abs(s - np.median(s.reshape(-1, *s.shape[2:]), axis=0))))
    return np.fmax(bulk, fold)


def ess_bulk(x: ArrayLike) -> np.ndarray:
    """Bulk effective sample size: the ESS of the rank-normalised split chains.

    Arguments:
        x: Draws [chains, draws ≥ 4, ...].

    Returns:
        ESS per trailing entry (≈ chains × draws for independent draws).
    """
    return _ess_basic(rank_normalize(split_chains(x)))


def ess_tail(x: ArrayLike) -> np.ndarray:
    """Tail effective sample size: min of the ESS of I(x ≤ q₀.₀₅) and I(x ≤ q₀.₉₅)
    over the split chains (Vehtari et al. 2021, sec. 4.3).

    Arguments:
        x: Draws [chains, draws ≥ 4, ...].

    Returns:
        ESS per trailing entry.
    """
    s = split_chains(x)
    pooled = s.reshape(-1, *s.shape[2:])
    out = []
    for q in (0.05, 0.95):
        ind = (s <= np.quantile(pooled, q, axis=0)).astype(np.float64)
        out.append(_ess_basic(ind))
    return np.fmin(out[0], out[1])


# ----------------------------------------------------------------------------- sampler


@functools.lru_cache(maxsize=8)
def _kernels(residual_fn: ResidualFn, num_warmup: int, dense: bool, target: float,
             max_depth: int, block: int) -> tuple[Callable, Callable]:
    """(init, run_block) of NUTS for one residual function and settings (jitted once;
    the data, transform and priors are arguments, so new data reuse the compilation)."""
    from numpyro.infer.hmc import hmc

    def gen(ctx):
        tr, pri, args = ctx
        return lambda u: potential_energy(residual_fn, u, tr, pri, args)

    init_kernel, sample_kernel = hmc(potential_fn_gen=gen, algo="NUTS")

    @eqx.filter_jit
    def init(u0s: Array, keys: Array, ctx: Any) -> Any:
        def one(u, k):
            return init_kernel(u, num_warmup, dense_mass=dense, target_accept_prob=target,
                               max_tree_depth=max_depth, model_args=(ctx,), rng_key=k)

        return jax.vmap(one)(u0s, keys)

    @eqx.filter_jit
    def run_block(state: Any, ctx: Any, n: Array) -> tuple[Any, dict[str, Array]]:
        step = jax.vmap(lambda s: sample_kernel(s, model_args=(ctx,)))
        c, p = state.z.shape
        bufs = {"z": jnp.zeros((block, c, p)), "pe": jnp.zeros((block, c)),
                "div": jnp.zeros((block, c), bool), "acc": jnp.zeros((block, c)),
                "steps": jnp.zeros((block, c), jnp.int32)}

        def body(i, carry):
            s, b = carry
            s = step(s)
            b = {"z": b["z"].at[i].set(s.z), "pe": b["pe"].at[i].set(s.potential_energy),
                 "div": b["div"].at[i].set(s.diverging), "acc": b["acc"].at[i].set(s.accept_prob),
                 "steps": b["steps"].at[i].set(s.num_steps.astype(jnp.int32))}
            return s, b

        return jax.lax.fori_loop(0, n, body, (state, bufs))

    return init, run_block


@dataclasses.dataclass(frozen=True)
class PosteriorResult:
    """What [`sample_posterior`][cte_jax.treatment.posterior.sample_posterior] returns (host arrays).

    Attributes:
        names: Parameter names, [p].
        theta: Draws of θ, [chains, draws, p].
        unconstrained: Draws of u = T⁻¹(θ), [chains, draws, p].
        log_density: −U(u) of eq. 1 at each draw (up to a constant), [chains, draws].
        diverging: Whether the draw's trajectory diverged, [chains, draws].
        accept_prob: NUTS acceptance statistic of each draw, [chains, draws].
        num_steps: Leapfrog steps (gradient evaluations) of each draw, [chains, draws].
        step_size: Adapted step size per chain, [chains].
        inverse_mass_matrix: Adapted inverse mass matrix per chain (u space),
            [chains, p, p] (diagonal matrices for `dense_mass=False`).
        rhat: Rank-normalised split R̂ per parameter, [p].
        ess_bulk: Bulk ESS per parameter, [p].
        ess_tail: Tail ESS per parameter, [p].
        divergences: Post-warmup divergent transitions, all chains.
        acceptance: Mean acceptance statistic of the draws.
        warmup_time_s: Wall time of the warmup (compilation included).
        sampling_time_s: Wall time of the sampling.
        settings: Chains, warmup, draws, seed, dense_mass, target_accept,
            max_tree_depth, init_jitter.
        transform: The [`BoundTransform`][cte_jax.treatment.inference.BoundTransform].
        priors: The [`Prior`][cte_jax.treatment.posterior.Prior] of each parameter.
    """

    names: tuple[str, ...]
    theta: np.ndarray
    unconstrained: np.ndarray
    log_density: np.ndarray
    diverging: np.ndarray
    accept_prob: np.ndarray
    num_steps: np.ndarray
    step_size: np.ndarray
    inverse_mass_matrix: np.ndarray
    rhat: np.ndarray
    ess_bulk: np.ndarray
    ess_tail: np.ndarray
    divergences: int
    acceptance: float
    warmup_time_s: float
    sampling_time_s: float
    settings: dict[str, Any]
    transform: BoundTransform
    priors: tuple[Prior, ...]

    @property
    def flat(self) -> np.ndarray:
        """All draws pooled, [chains · draws, p]."""
        return self.theta.reshape(-1, self.theta.shape[-1])

    @property
    def mean(self) -> np.ndarray:
        """Posterior mean of θ, [p]."""
        return self.flat.mean(axis=0)

    @property
    def sd(self) -> np.ndarray:
        """Posterior SD of θ, [p]."""
        return self.flat.std(axis=0, ddof=1)

    @property
    def covariance(self) -> np.ndarray:
        """Posterior covariance of θ, [p, p]."""
        return np.atleast_2d(np.cov(self.flat, rowvar=False))

    def quantiles(self, q: Sequence[float] = (0.05, 0.5, 0.95)) -> np.ndarray:
        """Posterior quantiles of θ, [len(q), p]."""
        return np.quantile(self.flat, np.asarray(q), axis=0)

    def status(self, *, rhat_ok: float = 1.01, rhat_warn: float = 1.05,
               ess_min: float = 100.0, divergence_warn: float = 0.01) -> tuple[str, str]:
        """(`"ok"` | `"warn"` | `"failed"`, reason) by the rule of `cte-jax infer --method nuts`.

        ok: every R̂ ≤ `rhat_ok`, no divergence, every bulk and tail ESS ≥ `ess_min`.
        failed: a non-finite draw or density, some R̂ > `rhat_warn`, or more than
        `divergence_warn` of the draws divergent. warn: anything between.
        """
        why = []
        if not (np.all(np.isfinite(self.theta)) and np.all(np.isfinite(self.log_density))):
            return "failed", "non-finite draws or log density"
        r = np.nan_to_num(self.rhat, nan=np.inf)
        n = self.diverging.size
        if np.any(r > rhat_warn):
            why.append(f"R-hat {np.max(r):.3f} > {rhat_warn}")
        if self.divergences > divergence_warn * n:
            why.append(f"{self.divergences} divergences (> {100 * divergence_warn:g} % of {n} draws)")
        if why:
            return "failed", "; ".join(why)
        if np.any(r > rhat_ok):
            why.append(f"R-hat {np.max(r):.3f} > {rhat_ok}")
        if self.divergences:
            why.append(f"{self.divergences} divergences")
        ess = np.nan_to_num(np.fmin(self.ess_bulk, self.ess_tail), nan=0.0)
        if np.any(ess < ess_min):
            why.append(f"ESS {np.min(ess):.0f} < {ess_min:g}")
        return ("warn", "; ".join(why)) if why else ("ok", "")

    def summary(self) -> str:
        """A table of mean, SD, 5/50/95 % quantiles, R̂ and ESS, and the sampler's statistics."""
        q = self.quantiles()
        lines = [f"{'parameter':>18} {'mean':>11} {'sd':>10} {'5%':>11} {'50%':>11} {'95%':>11}"
                 f" {'R-hat':>6} {'ESS bulk':>8} {'ESS tail':>8}"]
        for i, nm in enumerate(self.names):
            lines.append(f"{nm:>18} {self.mean[i]:11.5g} {self.sd[i]:10.4g} {q[0, i]:11.5g} "
                         f"{q[1, i]:11.5g} {q[2, i]:11.5g} {self.rhat[i]:6.3f} "
                         f"{self.ess_bulk[i]:8.0f} {self.ess_tail[i]:8.0f}")
        c, d = self.diverging.shape
        lines.append(f"{c} chains x {d} draws, {self.divergences} divergences, acceptance "
                     f"{self.acceptance:.2f}, step size {np.mean(self.step_size):.3g}, "
                     f"{np.mean(self.num_steps):.1f} leapfrog steps per draw, warmup "
                     f"{self.warmup_time_s:.1f} s, sampling {self.sampling_time_s:.1f} s")
        return "\n".join(lines)


def sample_posterior(
    residual_fn: ResidualFn,
    theta0: ArrayLike,
    *,
    bounds: tuple[ArrayLike | None, ArrayLike | None] = (None, None),
    priors: Sequence[Prior | None] | None = None,
    args: Any = None,
    chains: int = 4,
    warmup: int = 500,
    draws: int = 500,
    seed: int = 0,
    names: Sequence[str] | None = None,
    dense_mass: bool = True,
    target_accept: float = 0.8,
    max_tree_depth: int = 10,
    init_jitter: float = 0.2,
    block: int | None = None,
    progress: ProgressFn | None = None,
) -> PosteriorResult:
    """Draw from p(θ | y) ∝ exp(−½‖r(θ)‖²) p(θ) by NUTS in the unconstrained space.

    Arguments:
        residual_fn: r(θ, args) → whitened residuals (model − data)/σ, JAX-differentiable.
            The compiled sampler is cached per function object and settings: new
            `args` (data) or bounds or prior parameters reuse it.
        theta0: Centre of the chains' starting points, [p], strictly inside the bounds.
        bounds: (lower, upper) as for [`fit`][cte_jax.treatment.inference.fit].
        priors: One [`Prior`][cte_jax.treatment.posterior.Prior] (or None: uniform on
            the bounds) per parameter.
        args: Passed to `residual_fn` (not differentiated).
        chains: Chains, run vmapped as one computation.
        warmup: Warmup (adaptation) iterations per chain, discarded.
        draws: Kept iterations per chain (≥ 4).
        seed: PRNG seed (starting points and the sampler).
        names: Parameter names (default θ0, θ1, …).
        dense_mass: Adapt a dense (True) or diagonal mass matrix.
        target_accept: Target mean acceptance of the step-size adaptation.
        max_tree_depth: NUTS tree depth limit (≤ 2^depth − 1 leapfrog steps a draw).
        init_jitter: SD of the N(0, ·) jitter of each chain's start in u (over-dispersed
            starts make R̂ meaningful).
        block: Iterations per compiled block (default: about a tenth of the warmup);
            `progress` is called after each.
        progress: Host callback, see [`ProgressFn`][cte_jax.treatment.posterior.ProgressFn].

    Returns:
        A [`PosteriorResult`][cte_jax.treatment.posterior.PosteriorResult].

    Raises:
        ValueError: for invalid settings, priors or bounds, θ₀ outside the bounds, or a
            non-finite potential at a chain's start.
    """
    th0 = np.asarray(theta0, dtype=np.float64)
    if th0.ndim != 1 or th0.size == 0:
        raise ValueError(f"theta0 must be a non-empty 1-D array, got shape {th0.shape}")
    p = th0.size
    for nm, v, least in (("chains", chains, 1), ("warmup", warmup, 1), ("draws", draws, 4),
                         ("max_tree_depth", max_tree_depth, 1)):
        if int(v) != v or v < least:
            raise ValueError(f"{nm} must be an integer ≥ {least}, got {v}")
    if not 0 < target_accept < 1:
        raise ValueError(f"target_accept must be in (0, 1), got {target_accept}")
    names = tuple(names) if names is not None else tuple(f"theta{i}" for i in range(p))
    if len(names) != p:
        raise ValueError(f"{len(names)} names for {p} parameters")
    prior_list = tuple(pr or Prior() for pr in (priors if priors is not None else [None] * p))
    pset, lo, hi = resolve_priors(prior_list, bounds[0], bounds[1], p)
    transform = BoundTransform.from_bounds(lo, hi, th0)
    ctx = (transform, pset, args)
    u0 = transform.to_unconstrained(jnp.asarray(th0))
    block = int(block) if block is not None else max(1, min(int(warmup), max(10, warmup // 10)))
    init, run_block = _kernels(residual_fn, int(warmup), bool(dense_mass), float(target_accept),
                               int(max_tree_depth), block)
    key = jax.random.PRNGKey(int(seed))
    k_start, k_chain = jax.random.split(key)
    u0s = u0[None, :] + init_jitter * jax.random.normal(k_start, (int(chains), p))
    keys = jax.random.split(k_chain, int(chains))
    t0 = time.perf_counter()
    state = init(u0s, keys, ctx)
    pe0 = np.asarray(state.potential_energy)
    if not np.all(np.isfinite(pe0)):
        bad = np.flatnonzero(~np.isfinite(pe0)).tolist()
        raise ValueError(f"the potential (eq. 1) is not finite at the start of chain(s) {bad} "
                         "(theta0 jittered by init_jitter in u): a failed run or bad data there")
    div_so_far = 0
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("z", "pe", "div", "acc", "steps")}
    times = {}
    for phase, total in (("warmup", int(warmup)), ("sampling", int(draws))):
        tp = time.perf_counter()
        done = 0
        while done < total:
            n = min(block, total - done)
            tb = time.perf_counter()
            state, b = run_block(state, ctx, jnp.asarray(n, dtype=jnp.int32))
            b = {k: np.asarray(v)[:n] for k, v in b.items()}
            done += n
            if phase == "sampling":
                for k, v in b.items():
                    out[k].append(v)
                div_so_far += int(b["div"].sum())
            if progress is not None:
                progress(phase, done, total, {
                    "step_size": float(np.mean(np.asarray(state.adapt_state.step_size))),
                    "accept": float(b["acc"].mean()), "divergences": float(div_so_far),
                    "seconds": time.perf_counter() - tb})
        times[phase] = time.perf_counter() - (t0 if phase == "warmup" else tp)
    st = {k: np.swapaxes(np.concatenate(v, axis=0), 0, 1) for k, v in out.items()}
    u = st["z"]
    theta = np.asarray(jax.vmap(jax.vmap(transform.to_theta))(jnp.asarray(u)))
    imm = np.asarray(state.adapt_state.inverse_mass_matrix)
    if imm.ndim == 2:
        imm = np.stack([np.diag(m) for m in imm])
    return PosteriorResult(
        names=names, theta=theta, unconstrained=u, log_density=-st["pe"],
        diverging=st["div"].astype(bool), accept_prob=st["acc"], num_steps=st["steps"],
        step_size=np.asarray(state.adapt_state.step_size, dtype=np.float64),
        inverse_mass_matrix=imm, rhat=rhat(theta), ess_bulk=ess_bulk(theta),
        ess_tail=ess_tail(theta), divergences=int(st["div"].sum()),
        acceptance=float(st["acc"].mean()), warmup_time_s=float(times["warmup"]),
        sampling_time_s=float(times["sampling"]),
        settings={"chains": int(chains), "warmup": int(warmup), "draws": int(draws),
                  "seed": int(seed), "dense_mass": bool(dense_mass),
                  "target_accept": float(target_accept), "max_tree_depth": int(max_tree_depth),
                  "init_jitter": float(init_jitter), "block": block},
        transform=transform, priors=prior_list,
    )  # fmt: skip


# ----------------------------------------------------------------------------- calibration


def sample_prior(priors: Sequence[Prior | None], lower: ArrayLike | None, upper: ArrayLike | None,
                 n: int, rng: np.random.Generator) -> np.ndarray:
    """n independent draws of θ from the priors restricted to the bounds, [n, p].

    Exact inverse-CDF sampling of each truncated kind (host numpy/scipy): uniform and
    loguniform on their range, normal and lognormal truncated to the bounds.

    Raises:
        ValueError: as [`resolve_priors`][cte_jax.treatment.posterior.resolve_priors], or
            for an improper (unbounded uniform) prior.
    """
    from scipy.stats import norm

    p = len(priors)
    _, lo, hi = resolve_priors(priors, lower, upper, p)
    out = np.empty((int(n), p))
    for i, pr in enumerate(priors):
        pr = pr or Prior()
        v = rng.random(int(n))
        if pr.kind in ("uniform", "loguniform"):
            if not (np.isfinite(lo[i]) and np.isfinite(hi[i])):
                raise ValueError(f"parameter {i}: cannot sample an improper uniform prior")
            if pr.kind == "uniform":
                out[:, i] = lo[i] + (hi[i] - lo[i]) * v
            else:
                out[:, i] = np.exp(np.log(lo[i]) + (np.log(hi[i]) - np.log(lo[i])) * v)
        else:
            log = pr.kind == "lognormal"
            with np.errstate(divide="ignore"):
                a = np.log(lo[i]) if log else lo[i]
                b = np.log(hi[i]) if log else hi[i]
            ca, cb = norm.cdf((a - pr.loc) / pr.scale), norm.cdf((b - pr.loc) / pr.scale)
            x = pr.loc + pr.scale * norm.ppf(ca + (cb - ca) * v)
            out[:, i] = np.exp(x) if log else x
    return out


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """What [`calibrate`][cte_jax.treatment.posterior.calibrate] returns.

    Attributes:
        ranks: Rank of the true value among the L thinned draws, [datasets, p], in 0…L.
        truths: The true θ of each data set, [datasets, p].
        draws: Number L of thinned draws per data set.
        ok: Whether each data set's run was not `failed` (failed runs are excluded from
            the ranks' statistics, never counted as calibrated).
        chi2: χ² of the rank histogram against uniform per parameter, [p].
        p_value: Its p-value (df = bins − 1), [p].
        bins: Histogram bins.
        max_rhat: Largest R̂ of each data set, [datasets].
        seconds: Wall time of each data set's sampling, [datasets].
    """

    ranks: np.ndarray
    truths: np.ndarray
    draws: int
    ok: np.ndarray
    chi2: np.ndarray
    p_value: np.ndarray
    bins: int
    max_rhat: np.ndarray
    seconds: np.ndarray


def rank_uniformity(ranks: ArrayLike, draws: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(χ², p-value) per column of ranks in 0…`draws` against the discrete uniform law,
    in `bins` equal groups of rank values ((draws + 1) must be divisible by bins)."""
    from scipy.stats import chi2 as chi2_dist

    r = np.asarray(ranks, dtype=int)
    if (draws + 1) % bins:
        raise ValueError(f"draws + 1 = {draws + 1} must be divisible by bins = {bins}")
    width = (draws + 1) // bins
    counts = np.stack([np.bincount(r[:, j] // width, minlength=bins) for j in range(r.shape[1])])
    expect = r.shape[0] / bins
    c2 = ((counts - expect) ** 2 / expect).sum(axis=1)
    return c2, chi2_dist.sf(c2, bins - 1)


def calibrate(
    residual_fn: ResidualFn,
    simulate: Callable[[np.ndarray, np.random.Generator], Any],
    priors: Sequence[Prior | None],
    *,
    bounds: tuple[ArrayLike | None, ArrayLike | None],
    datasets: int,
    draws: int = 99,
    bins: int = 10,
    seed: int = 0,
    theta0: ArrayLike | None = None,
    chain_draws: int = 100,
    progress: Callable[[int, int, float], None] | None = None,
    **sampler: Any,
) -> CalibrationResult:
    """Simulation-based calibration (Talts, Betancourt, Simpson, Vehtari & Gelman 2018).

    For each data set: θ* from the prior ([`sample_prior`][cte_jax.treatment.posterior.sample_prior]),
    data `simulate(θ*, rng)` (passed to `residual_fn` as `args`), posterior draws by
    [`sample_posterior`][cte_jax.treatment.posterior.sample_posterior] (one compilation for
    all data sets), thinned evenly to `draws` draws, and the rank of θ*_i among them.
    With a correct sampler (and likelihood) the ranks are uniform on 0…`draws`.

    Arguments:
        residual_fn: r(θ, data).
        simulate: (θ*, rng) → data.
        priors: Prior per parameter (proper).
        bounds: (lower, upper).
        datasets: Number of data sets.
        draws: Thinned draws L per data set (`sampler` must yield ≥ L draws).
        bins: Histogram bins of the χ² test ((L + 1) divisible by bins).
        seed: Seed of the θ*, the data and the samplers.
        theta0: Centre of the chains' starts, the same for every data set (default: the
            prior median, by 4001 prior draws).
        chain_draws: Draws per chain of each run (chains × chain_draws ≥ `draws`).
        progress: f(done, total, seconds of the last data set).
        **sampler: Further keyword arguments of `sample_posterior` (chains, warmup, …).

    Returns:
        A [`CalibrationResult`][cte_jax.treatment.posterior.CalibrationResult].

    Raises:
        ValueError: if (draws + 1) is not divisible by bins, for an improper prior, or
            when a run yields fewer than `draws` draws.
    """
    if (int(draws) + 1) % int(bins):
        raise ValueError(f"draws + 1 = {int(draws) + 1} must be divisible by bins = {bins}")
    rng = np.random.default_rng(int(seed))
    truths = sample_prior(priors, bounds[0], bounds[1], int(datasets), rng)
    if theta0 is None:
        theta0 = np.median(sample_prior(priors, bounds[0], bounds[1], 4001, rng), axis=0)
    ranks = np.zeros(truths.shape, dtype=int)
    ok = np.zeros(int(datasets), bool)
    mx = np.zeros(int(datasets))
    secs = np.zeros(int(datasets))
    for k, th in enumerate(truths):
        data = simulate(th, rng)
        t = time.perf_counter()
        res = sample_posterior(residual_fn, theta0, bounds=bounds, priors=priors, args=data,
                               draws=int(chain_draws), seed=int(seed) * 100003 + k, **sampler)
        secs[k] = time.perf_counter() - t
        flat = res.flat
        if flat.shape[0] < draws:
            raise ValueError(f"{flat.shape[0]} draws per data set cannot be thinned to {draws}")
        pick = np.round(np.linspace(0, flat.shape[0] - 1, int(draws))).astype(int)
        ranks[k] = np.sum(flat[pick] < th[None, :], axis=0)
        ok[k] = res.status()[0] != "failed"
        mx[k] = float(np.nanmax(res.rhat))
        if progress is not None:
            progress(k + 1, int(datasets), secs[k])
    c2, pv = rank_uniformity(ranks[ok], int(draws), int(bins)) if ok.any() else (
        np.full(truths.shape[1], np.nan), np.full(truths.shape[1], np.nan))
    return CalibrationResult(ranks=ranks, truths=truths, draws=int(draws), ok=ok, chi2=c2,
                             p_value=pv, bins=int(bins), max_rhat=mx, seconds=secs)


# ----------------------------------------------------------------------------- files


def write_draws(directory: str | Path, names: Sequence[str], theta: ArrayLike,
                log_density: ArrayLike, diverging: ArrayLike, *, stem: str = "draws") -> None:
    """Write `<stem>.npz` and `<stem>.csv` in the layout of the module docstring.

    Arguments:
        directory: Existing directory.
        names: Parameter names, [p].
        theta: Draws, [chains, draws, p].
        log_density: [chains, draws].
        diverging: [chains, draws].
        stem: File name stem.

    Raises:
        ValueError: if the shapes do not match.
    """
    th = np.asarray(theta, dtype=np.float64)
    ld = np.asarray(log_density, dtype=np.float64)
    dv = np.asarray(diverging, dtype=bool)
    names = [str(n) for n in names]
    if th.ndim != 3 or th.shape[2] != len(names) or ld.shape != th.shape[:2] or dv.shape != th.shape[:2]:
        raise ValueError(f"draws of shape {th.shape} do not match {len(names)} names, "
                         f"log_density {ld.shape}, diverging {dv.shape}")
    d = Path(directory)
    np.savez(d / f"{stem}.npz", names=np.asarray(names, dtype=str), theta=th, log_density=ld,
             diverging=dv)
    c, n, _ = th.shape
    rows = ["chain,draw," + ",".join(names)]
    for i in range(c):
        for j in range(n):
            rows.append(f"{i},{j}," + ",".join(f"{x:.17g}" for x in th[i, j]))
    (d / f"{stem}.csv").write_text("\n".join(rows) + "\n")


def read_draws(path: str | Path) -> tuple[tuple[str, ...], np.ndarray]:
    """(names [p], θ draws [chains, draws, p]) from a `draws.npz` or `draws.csv`.

    Raises:
        ValueError: for a file not in the layout of the module docstring.
    """
    f = Path(path)
    if f.suffix == ".npz":
        with np.load(f, allow_pickle=False) as z:
            missing = [k for k in ("names", "theta") if k not in z]
            if missing:
                raise ValueError(f"{f}: lacks {missing} (not a cte-jax draws file)")
            names = tuple(str(x) for x in z["names"])
            theta = np.asarray(z["theta"], dtype=np.float64)
        if theta.ndim != 3 or theta.shape[2] != len(names):
            raise ValueError(f"{f}: theta of shape {theta.shape} does not match {len(names)} names")
        return names, theta
    lines = f.read_text().splitlines()
    head = lines[0].split(",") if lines else []
    if head[:2] != ["chain", "draw"] or len(head) < 3:
        raise ValueError(f"{f}: the header must be 'chain,draw,<parameter names…>'")
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    chain, draw = data[:, 0].astype(int), data[:, 1].astype(int)
    c, n = chain.max() + 1, draw.max() + 1
    if data.shape[0] != c * n:
        raise ValueError(f"{f}: {data.shape[0]} rows are not {c} chains x {n} draws")
    theta = np.full((c, n, len(head) - 2), np.nan)
    theta[chain, draw] = data[:, 2:]
    return tuple(head[2:]), theta


__all__ = [
    "PRIOR_KINDS",
    "CalibrationResult",
    "calibrate",
    "rank_uniformity",
    "sample_prior",
    "PosteriorResult",
    "Prior",
    "PriorSet",
    "ProgressFn",
    "ess_bulk",
    "ess_tail",
    "log_abs_det_jacobian",
    "potential_energy",
    "read_draws",
    "rank_normalize",
    "resolve_priors",
    "rhat",
    "sample_posterior",
    "split_chains",
    "write_draws",
]
