r"""Global (variance-based, Sobol') sensitivity of model outputs over parameter ranges.

Where [`cte_jax.sensitivity`][cte_jax.sensitivity] gives the local derivative
∂y/∂θ at one θ, this module asks how much of the **variance** of an output y over a
whole box of parameters is due to each parameter (Sobol' 2001):

- first-order index S1_j = V[E(y | x_j)] / V(y) (eq. G1): the share of V(y) that
  x_j explains alone;
- total index ST_j = E[V(y | x_~j)] / V(y) (eq. G2): the share that involves x_j
  in any way (alone or with others). ST_j ≥ S1_j; ST_j − S1_j is the interaction
  share; ST_j ≈ 0 means y does not depend on x_j over the box (x_j can be fixed).

**Sampling** ([`SobolDesign`][cte_jax.gsa.SobolDesign]): Saltelli's scheme on a
scrambled Sobol' sequence (`SALib.sample.sobol.sample`): N base points of two
independent matrices A and B in [0, 1)^p and, for each parameter j, the matrix
A_B^(j) (A with column j from B); N(p + 2) runs without second-order indices
(the default), N(2p + 2) with them. N must be a power of 2 (the balance
properties of the Sobol' sequence). The unit-cube rows u are mapped to parameters
per coordinate: uniform θ = lo + u (hi − lo), or log-uniform θ = lo (hi/lo)^u
(eq. G3; for positive scale parameters such as Z_trm, K_perm, k1, k3: a factor
up or down is as likely as the same factor down or up).

**Estimators** (`SALib.analyze.sobol.analyze`, y standardised first):
S1_j = mean(y_B (y_{A_B^(j)} − y_A)) / V (Saltelli et al. 2010, eq. G4),
ST_j = mean((y_A − y_{A_B^(j)})²) / 2V (Jansen 1999, eq. G5), V the variance of
[y_A, y_B]. Confidence intervals: `num_resamples` bootstrap resamples of the N
base points (with replacement), half-width z_{(1+c)/2} × standard deviation of
the resampled index (`conf_level` c, default 0.95). The Monte-Carlo error decays
like N^{-1/2} (quasi-random: typically faster).

**Failed runs**: the estimators need every row of a base point's block (y_A,
y_B and every y_{A_B^(j)}); [`sobol_indices`][cte_jax.gsa.sobol_indices]
refuses (raises [`GSAError`][cte_jax.gsa.GSAError] naming the failed rows) when any
member failed, unless `drop_failed`: then each base point with a failed member is
dropped as a whole block and the result records how many — the indices are then
those of the box **conditional on the model running**, which is a different
(biased) question; the result and `cte-jax gsa` say so.

**Evaluation**: [`gsa_metric_fn`][cte_jax.gsa.gsa_metric_fn] maps unit rows to θ
and runs a [`SensitivityProblem`][cte_jax.sensitivity.SensitivityProblem] vmapped;
[`run_gsa`][cte_jax.gsa.run_gsa] evaluates any member-wise function of unit rows
through [`run_search`][cte_jax.treatment.search.run_search] (chunked, resumable,
failures flagged, sharded over devices or on a Dask executor).

Units: parameters in cgs (as [`cte_jax.sensitivity`][cte_jax.sensitivity]);
indices dimensionless.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .sensitivity import SensitivityProblem, default_bounds, model_outputs
from .solver import SolverSettings, simulate

__all__ = [
    "DISTRIBUTIONS",
    "GSAError",
    "GSA_RESULTS_CSV",
    "SobolDesign",
    "SobolResult",
    "default_range",
    "design_record",
    "gsa_metric_fn",
    "ishigami",
    "model_output_columns",
    "run_gsa",
    "sobol_design",
    "sobol_indices",
]

DISTRIBUTIONS: tuple[str, ...] = ("uniform", "loguniform")
"""Marginal distributions of a parameter over its bounds (eq. G3)."""

GSA_RESULTS_CSV = "gsa_results.csv"
"""File name of the per-sample results written by [`run_gsa`][cte_jax.gsa.run_gsa]."""

DEFAULT_FACTOR = 1.5
"""Default half-width of a parameter's range as a factor: θ⁰/F … θ⁰·F."""


class GSAError(ValueError):
    """A bad design or analysis request (bounds, N, failed members)."""


# ----------------------------------------------------------------------------- design


@dataclasses.dataclass(frozen=True)
class SobolDesign:
    """Which parameters vary, over which ranges and distributions, and how many samples.

    Attributes:
        names: Parameter names (p).
        lower: Lower bounds, [p] (cgs units of each parameter).
        upper: Upper bounds, [p] (> lower).
        distributions: `"uniform"` or `"loguniform"` per parameter (eq. G3).
        n: Base samples N (a power of 2); the design has N(p + 2) rows, N(2p + 2)
            with `second_order`.
        second_order: Also second-order indices S2 (more runs).
        seed: Seed of the scrambled Sobol' sequence (and, + 1, of the bootstrap).
    """

    names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    distributions: tuple[str, ...]
    n: int
    second_order: bool = False
    seed: int = 0

    @property
    def size(self) -> int:
        """Number of parameters p."""
        return len(self.names)

    @property
    def block(self) -> int:
        """Rows per base sample: p + 2 (2p + 2 with second order)."""
        return (2 * self.size + 2) if self.second_order else (self.size + 2)

    @property
    def n_runs(self) -> int:
        """Rows of the design, N × block."""
        return self.n * self.block

    def problem(self) -> dict[str, Any]:
        """The SALib problem on the unit cube (the rows are mapped to θ here)."""
        return {"num_vars": self.size, "names": list(self.names),
                "bounds": [[0.0, 1.0]] * self.size}  # fmt: skip

    def unit_samples(self) -> np.ndarray:
        """The Saltelli design in [0, 1)^p, [n_runs, p] (SALib row order: per base
        sample A, A_B^(1) … A_B^(p), (B_A^(1) … B_A^(p)), B)."""
        from SALib.sample import sobol as sobol_sample

        return np.asarray(sobol_sample.sample(self.problem(), self.n,
                                              calc_second_order=self.second_order,
                                              seed=self.seed), dtype=np.float64)  # fmt: skip

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lo = np.asarray(self.lower, dtype=np.float64)
        hi = np.asarray(self.upper, dtype=np.float64)
        log = np.asarray([d == "loguniform" for d in self.distributions])
        return lo, hi, log

    def to_values(self, u: Float[ArrayLike, "... p"]) -> Float[Array, "... p"]:
        """Unit-cube rows → parameters (eq. G3; pure jnp, traceable under jit/vmap/grad).

        Arguments:
            u: Rows in [0, 1]^p, [..., p].

        Returns:
            θ, [..., p] (cgs).
        """
        lo, hi, log = self._arrays()
        u = jnp.asarray(u, dtype=jnp.float64)
        lin = lo + u * (hi - lo)
        safe_lo = np.where(log, lo, 1.0)
        safe_hi = np.where(log, hi, 1.0)
        geo = safe_lo * jnp.exp(u * np.log(safe_hi / safe_lo))
        return jnp.where(log, geo, lin)

    def to_unit(self, theta: Float[ArrayLike, "... p"]) -> np.ndarray:
        """Parameters → unit-cube rows (the inverse of `to_values`; host)."""
        lo, hi, log = self._arrays()
        th = np.asarray(theta, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            geo = np.log(th / np.where(log, lo, 1.0)) / np.log(np.where(log, hi / lo, 2.0))
        return np.where(log, geo, (th - lo) / (hi - lo))


def _is_power_of_two(n: int) -> bool:
    return n >= 2 and (n & (n - 1)) == 0


def sobol_design(
    names: Sequence[str],
    lower: Sequence[float],
    upper: Sequence[float],
    *,
    n: int,
    distributions: Sequence[str] | None = None,
    second_order: bool = False,
    seed: int = 0,
) -> SobolDesign:
    """A checked [`SobolDesign`][cte_jax.gsa.SobolDesign].

    Arguments:
        names: Parameter names (distinct).
        lower, upper: Finite bounds per parameter, lower < upper.
        n: Base samples N, a power of 2 (≥ 2).
        distributions: Per parameter (default all uniform).
        second_order: Also second-order indices.
        seed: Sobol' scrambling seed (≥ 0).

    Returns:
        The design.

    Raises:
        GSAError: for no parameters, repeated names, mismatched lengths, N not a power
            of 2, non-finite or inverted bounds, an unknown distribution, or a
            log-uniform parameter whose lower bound is not positive.
    """
    nm = tuple(str(x) for x in names)
    if not nm:
        raise GSAError("no parameters to vary")
    if len(set(nm)) != len(nm):
        raise GSAError(f"repeated parameter names in {list(nm)}")
    dist = tuple(distributions) if distributions is not None else ("uniform",) * len(nm)
    lo, hi = (tuple(float(x) for x in v) for v in (lower, upper))
    if not len(lo) == len(hi) == len(dist) == len(nm):
        raise GSAError(f"{len(nm)} parameters but {len(lo)} lower, {len(hi)} upper bounds "
                       f"and {len(dist)} distributions")
    if isinstance(n, bool) or int(n) != n or not _is_power_of_two(int(n)):
        raise GSAError(f"N = {n!r} must be a power of 2 (≥ 2), e.g. 64, 128, 256")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise GSAError(f"seed {seed!r} must be a non-negative integer")
    for k, a, b, d in zip(nm, lo, hi, dist):
        if d not in DISTRIBUTIONS:
            raise GSAError(f"{k}: unknown distribution {d!r}; choose from {list(DISTRIBUTIONS)}")
        if not (math.isfinite(a) and math.isfinite(b)):
            raise GSAError(f"{k}: bounds [{a:g}, {b:g}] must be finite")
        if not a < b:
            raise GSAError(f"{k}: lower bound {a:g} is not below upper bound {b:g}")
        if d == "loguniform" and a <= 0:
            raise GSAError(f"{k}: a log-uniform range needs a positive lower bound, got {a:g}")
    return SobolDesign(nm, lo, hi, dist, int(n), bool(second_order), int(seed))


def default_range(
    name: str, value: float, factor: float = DEFAULT_FACTOR
) -> tuple[float, float, str]:
    """Default (lower, upper, distribution) of a model parameter for the GSA.

    Severities vary uniformly over their whole [`default_bounds`][cte_jax.sensitivity.default_bounds]
    (0, 0.99). Every other parameter varies by a factor around its nominal value:
    θ⁰/F … θ⁰·F, log-uniform for the positive scale parameters (K_perm, k1, k3,
    Z_trm, k3^sa, radius), uniform for k2 (a decay rate, either sign; the interval
    keeps its sign). The range is clipped to `default_bounds`.

    Arguments:
        name: Parameter name (e.g. `z_trm[downstream]`, `k2_la`, `severity[3]`).
        value: Its nominal value θ⁰ (cgs).
        factor: F > 1.

    Returns:
        (lower, upper, distribution).

    Raises:
        GSAError: for F ≤ 1 or a zero nominal value (no scale: give the bounds).
    """
    if not factor > 1:
        raise GSAError(f"the range factor must be > 1, got {factor:g}")
    kind = name.split("[")[0]
    blo, bhi = default_bounds(name, value)
    if kind == "severity":
        return float(blo), float(bhi), "uniform"
    if value == 0:
        raise GSAError(f"{name}: nominal value 0 has no scale; give its bounds")
    a, b = sorted((value / factor, value * factor))
    a, b = max(a, blo), min(b, bhi)
    dist = "uniform" if kind in ("k2_la", "k2_sa") else "loguniform"
    return float(a), float(b), dist


# ----------------------------------------------------------------------------- evaluation


def model_output_columns(
    metrics: Mapping[str, np.ndarray], output_names: Sequence[str]
) -> dict[str, np.ndarray]:
    """{`mpap`, `r_mpa`, `kl`, `ffr[i]`: [R]} from the outputs of
    [`gsa_metric_fn`][cte_jax.gsa.gsa_metric_fn] (`ffr` is [R, lesions]).

    Arguments:
        metrics: `SearchResult.metrics` (or the chunk outputs).
        output_names: [`SensitivityProblem.output_names`][cte_jax.sensitivity.SensitivityProblem]
            (the order the `ffr` columns follow).

    Returns:
        One column per output name.
    """
    ffr = [o for o in output_names if o.startswith("ffr[")]
    out = {}
    for o in output_names:
        if o.startswith("ffr["):
            out[o] = np.asarray(metrics["ffr"])[:, ffr.index(o)]
        else:
            out[o] = np.asarray(metrics[o])
    return out


def gsa_metric_fn(
    problem: SensitivityProblem,
    design: SobolDesign,
    index: Sequence[int],
    settings: SolverSettings | None = None,
) -> Callable[[Array], dict[str, Array]]:
    """The member-wise batch function of unit rows for [`run_search`][cte_jax.treatment.search.run_search].

    Row u [p] → θ = θ⁰ with the entries `index` set to `design.to_values(u)` → one
    run of the model at θ from `problem.initial` (the nominal periodic state, or
    rest) → outputs ([`model_outputs`][cte_jax.sensitivity.model_outputs]). Module
    level and built from data, so a Dask worker can rebuild it
    ([`Recipe`][cte_jax.treatment.cluster.Recipe]).

    Arguments:
        problem: θ → outputs (its `parameters.names[index]` are the design's names).
        design: The design.
        index: Positions in θ of the design's parameters, [p].
        settings: Solver settings of each run instead of `problem.settings` (e.g. the
            warm-started convergence loop, `fixed_periods=None, max_periods=M`: each
            run to its own periodic state rather than `problem`'s fixed periods).

    Returns:
        `u[B, p] -> {mpap [B] (mmHg), r_mpa [B], kl [B] (nats, with a baseline),
        ffr [B, lesions] (when the model has lesions), status [B] (solver
        [`Status`][cte_jax.Status]), last_sse_mmhg2 [B] (mmHg², change between the
        last two periods), converged [B] (bool), periods [B]}`.

    Raises:
        GSAError: when `index` does not name the design's parameters.
    """
    idx = np.asarray(index, dtype=int)
    names = tuple(problem.parameters.names[i] for i in idx)
    if names != design.names:
        raise GSAError(f"the design varies {list(design.names)} but index names {list(names)}")
    theta0 = jnp.asarray(problem.parameters.theta0, dtype=jnp.float64)
    sel = jnp.asarray(idx)
    outs = problem.output_names
    has_kl = problem.baseline is not None
    n_ffr = sum(o.startswith("ffr[") for o in outs)

    def member(u: Array) -> dict[str, Array]:
        theta = theta0.at[sel].set(design.to_values(u))
        if settings is None:
            y, sol = problem.run(theta)
        else:
            m = problem.parameters.to_model(theta)
            sol = simulate(m, settings=settings, initial=problem.initial)
            y = model_outputs(m, sol, problem.baseline)
        out = {"mpap": y[0], "r_mpa": y[1], "status": sol.status.astype(jnp.int32),
               "last_sse_mmhg2": sol.stats.last_sse_mmhg2,
               "converged": jnp.asarray(sol.converged, dtype=bool),
               "periods": jnp.asarray(sol.periods, dtype=jnp.int32)}  # fmt: skip
        if has_kl:
            out["kl"] = y[2]
        if n_ffr:
            out["ffr"] = y[2 + has_kl:]
        return out

    return jax.vmap(member)


def run_gsa(
    metric_fn: Callable[[Array], Mapping[str, Array]],
    design: SobolDesign,
    *,
    chunk_size: int,
    out_dir: str | os.PathLike | None = None,
    resume: bool = True,
    settings: Mapping[str, Any] | None = None,
    on_chunk: Callable[..., None] | None = None,
    executor: Any = None,
    progress: bool = False,
    devices: Sequence[jax.Device] | None = None,
    results_name: str = GSA_RESULTS_CSV,
):
    """Evaluate `metric_fn` on every row of the design through `run_search`.

    The rows are the design's unit-cube samples (`design.unit_samples()`): chunked,
    resumable chunk files in `out_dir/chunks`, failed members flagged (`ok`),
    sharded over `devices` or run by `executor`; the results CSV has a `sample`
    index and `w_0 … w_{p−1}` unit coordinates.

    Arguments:
        metric_fn: Member-wise `u[B, p] -> {name: [B, ...]}` (see `run_search`).
        design: The design.
        chunk_size, out_dir, resume, settings, on_chunk, executor, progress,
            devices, results_name: As [`run_search`][cte_jax.treatment.search.run_search]
            (the design itself is recorded in `settings["design"]`).

    Returns:
        The [`SearchResult`][cte_jax.treatment.search.SearchResult].
    """
    from .treatment.search import run_search

    recorded = {**dict(settings or {}), "design": design_record(design)}
    return run_search(
        metric_fn, design.unit_samples(), chunk_size=chunk_size, out_dir=out_dir,
        resume=resume, progress=progress, devices=devices, results_name=results_name,
        settings=recorded, on_chunk=on_chunk, executor=executor, index_column="sample",
        progress_label="GSA",
    )  # fmt: skip


def design_record(design: SobolDesign) -> dict[str, Any]:
    """JSON form of a design (for manifests and summaries)."""
    return {"names": list(design.names), "lower": list(design.lower),
            "upper": list(design.upper), "distributions": list(design.distributions),
            "n": design.n, "second_order": design.second_order, "seed": design.seed,
            "n_runs": design.n_runs}  # fmt: skip


# ----------------------------------------------------------------------------- analysis


@dataclasses.dataclass(frozen=True)
class SobolResult:
    """Sobol' indices of several outputs (host arrays, [outputs, p]).

    Attributes:
        output_names: Outputs analysed.
        parameter_names: Parameters (design order).
        S1, S1_conf: First-order indices (eq. G4) and their bootstrap half-widths.
        ST, ST_conf: Total indices (eq. G5) and half-widths.
        S2, S2_conf: Second-order indices [outputs, p, p] (upper triangle) or None.
        n_base: Base samples used (N, fewer when blocks were dropped).
        n_dropped: Base samples dropped for a failed member (`drop_failed`).
        conf_level: Confidence level of the intervals.
        num_resamples: Bootstrap resamples.
        variance: Sample variance of each output over A and B rows (its unit²).
        constant: Outputs whose samples are all equal (their indices are NaN).
    """

    output_names: tuple[str, ...]
    parameter_names: tuple[str, ...]
    S1: np.ndarray
    S1_conf: np.ndarray
    ST: np.ndarray
    ST_conf: np.ndarray
    S2: np.ndarray | None
    S2_conf: np.ndarray | None
    n_base: int
    n_dropped: int
    conf_level: float
    num_resamples: int
    variance: np.ndarray
    constant: tuple[str, ...]

    def rows(self) -> list[dict[str, Any]]:
        """One row per (output, parameter): the table `sobol.csv` holds."""
        return [{"output": o, "parameter": p, "S1": self.S1[i, j],
                 "S1_conf": self.S1_conf[i, j], "ST": self.ST[i, j],
                 "ST_conf": self.ST_conf[i, j]}
                for i, o in enumerate(self.output_names)
                for j, p in enumerate(self.parameter_names)]  # fmt: skip


def _blocks_ok(ok: np.ndarray, design: SobolDesign) -> np.ndarray:
    return ok.reshape(design.n, design.block).all(axis=1)


def sobol_indices(
    design: SobolDesign,
    outputs: Mapping[str, ArrayLike],
    ok: ArrayLike | None = None,
    *,
    num_resamples: int = 100,
    conf_level: float = 0.95,
    drop_failed: bool = False,
) -> SobolResult:
    """First-order and total Sobol' indices with bootstrap intervals (SALib).

    Arguments:
        design: The design the outputs were evaluated on (its row order).
        outputs: {name: [n_runs]} per output.
        ok: [n_runs] member succeeded (default: every output finite).
        num_resamples: Bootstrap resamples (≥ 2).
        conf_level: Interval level in (0, 1).
        drop_failed: Drop the blocks of base samples with a failed member instead of
            refusing (the indices are then conditional on the model running).

    Returns:
        The [`SobolResult`][cte_jax.gsa.SobolResult].

    Raises:
        GSAError: for outputs of the wrong length, bad `num_resamples`/`conf_level`,
            failed members without `drop_failed`, or no complete block left.
    """
    from SALib.analyze import sobol as sobol_analyze

    if not outputs:
        raise GSAError("no outputs to analyse")
    if int(num_resamples) != num_resamples or num_resamples < 2:
        raise GSAError(f"num_resamples must be an integer ≥ 2, got {num_resamples!r}")
    if not 0 < conf_level < 1:
        raise GSAError(f"conf_level must lie in (0, 1), got {conf_level!r}")
    names = tuple(outputs)
    Y = {}
    for k in names:
        y = np.asarray(outputs[k], dtype=np.float64).reshape(-1)
        if y.size != design.n_runs:
            raise GSAError(f"output {k!r} has {y.size} values; the design has {design.n_runs} rows")
        Y[k] = y
    good = (np.ones(design.n_runs, bool) if ok is None
            else np.asarray(ok, dtype=bool).reshape(-1).copy())  # fmt: skip
    if good.size != design.n_runs:
        raise GSAError(f"ok has {good.size} entries; the design has {design.n_runs} rows")
    for y in Y.values():
        good &= np.isfinite(y)
    keep = _blocks_ok(good, design)
    if not keep.all() and not drop_failed:
        bad = np.flatnonzero(~good)
        shown = ", ".join(map(str, bad[:8])) + (", …" if bad.size > 8 else "")
        raise GSAError(f"{bad.size} of {design.n_runs} runs failed (rows {shown}); the Sobol' "
                       "estimators need every row of each base sample: fix the failures "
                       "(e.g. narrower bounds, a smaller dt) or drop their blocks "
                       "(drop_failed / --drop-failed; biased: conditional on success)")
    n_keep = int(keep.sum())
    if n_keep < 2:
        raise GSAError(f"only {n_keep} complete base sample(s) left of {design.n}")
    rows = np.repeat(keep, design.block)
    p, m = design.size, len(names)
    S1, S1c, ST, STc = (np.full((m, p), np.nan) for _ in range(4))
    S2 = np.full((m, p, p), np.nan) if design.second_order else None
    S2c = np.full((m, p, p), np.nan) if design.second_order else None
    var = np.full(m, np.nan)
    constant = []
    for i, k in enumerate(names):
        y = Y[k][rows]
        ab = y.reshape(n_keep, design.block)[:, [0, -1]]
        var[i] = float(np.var(ab))
        if np.ptp(y) <= np.finfo(float).eps * max(1.0, float(np.max(np.abs(y)))):
            constant.append(k)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = sobol_analyze.analyze(design.problem(), y,
                                        calc_second_order=design.second_order,
                                        num_resamples=int(num_resamples),
                                        conf_level=float(conf_level),
                                        seed=design.seed + 1)  # fmt: skip
        S1[i], S1c[i], ST[i], STc[i] = (np.asarray(res[x]) for x in
                                        ("S1", "S1_conf", "ST", "ST_conf"))  # fmt: skip
        if S2 is not None:
            S2[i], S2c[i] = np.asarray(res["S2"]), np.asarray(res["S2_conf"])
    return SobolResult(names, design.names, S1, S1c, ST, STc, S2, S2c, n_keep,
                       int(design.n - n_keep), float(conf_level), int(num_resamples), var,
                       tuple(constant))  # fmt: skip


# ----------------------------------------------------------------------------- reference


def ishigami(x: Float[ArrayLike, "... 3"], a: float = 7.0, b: float = 0.1) -> Float[Array, "..."]:
    """The Ishigami function y = sin x₁ + a sin² x₂ + b x₃⁴ sin x₁ (x ∈ [−π, π]³),
    the standard test of Sobol' estimators (its indices are known in closed form)."""
    x = jnp.asarray(x, dtype=jnp.float64)
    return jnp.sin(x[..., 0]) + a * jnp.sin(x[..., 1]) ** 2 + b * x[..., 2] ** 4 * jnp.sin(x[..., 0])
