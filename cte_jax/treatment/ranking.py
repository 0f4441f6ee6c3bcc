r"""Ranking of virtual BPA treatments.

The paper chooses the optimal treatment from the mean MPA pressure, the MPA wave
reflection coefficient and the flow heterogeneity (KL divergence of the perfusion PDF
from the normotensive one) and "want[s] to minimize all three" (Colebank et al. 2021,
"BPA therapy", Fig. 9). Here each treatment t gets the changes relative to the
untreated baseline (case d, all weights 0),

$$\Delta_c(t) = m_c(t) - m_c(\text{baseline}),\qquad
  c \in \{\bar p_{MPA}\ [\mathrm{mmHg}],\ R_{MPA}\ [-],\ KL\ [\mathrm{nats}]\},$$

all to be minimised (negative = improvement). Only **feasible** treatments are ranked:
`ok` (status 0, finite outputs) and every Δ finite; the others get no rank, no score
and are never on the front.

- **Pareto front**: t is dominated if some feasible s has Δ_c(s) ≤ Δ_c(t) for every
  criterion and Δ_c(s) < Δ_c(t) for at least one. The front is the set of feasible,
  non-dominated treatments. Ties: treatments with identical Δ vectors do not dominate
  each other, so they are on (or off) the front together. Pareto ranks repeat this:
  rank 0 is the front, rank 1 the front of the rest, and so on.
- **Weighted score**: each Δ is min–max normalised over the feasible treatments,
  $n_c(t) = (\Delta_c(t) - \min_s \Delta_c(s)) / (\max_s \Delta_c(s) - \min_s \Delta_c(s))$
  (0 = best feasible value, 1 = worst; a criterion with zero spread contributes 0), and
  $S(t) = \sum_c w_c n_c(t) / \sum_c w_c \in [0, 1]$, lower is better; default
  w_c = 1. Normalising by the spread makes the criteria commensurable (mmHg, a ratio
  and nats have very different ranges) and the score independent of their units. With
  every w_c > 0 the minimiser of S is on the Pareto front.
- **Best per criterion**: the feasible treatment with the lowest Δ_c (lowest index
  on ties).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .combos import atomic_write_bytes, combo_header

__all__ = [
    "DEFAULT_CRITERIA",
    "Ranking",
    "best_per_criterion",
    "criterion_deltas",
    "pareto_front",
    "pareto_ranks",
    "rank_treatments",
    "weighted_score",
    "write_ranking_csv",
]

DEFAULT_CRITERIA = ("mpap", "r_mpa", "kl")
"""Metric names ranked by default: mean MPA pressure (mmHg), MPA reflection
coefficient R (–) and perfusion KL divergence from the normotensive PDF (nats)."""


def _objectives(
    objectives: np.ndarray, feasible: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(objectives, dtype=np.float64)
    if f.ndim == 1:
        f = f[:, None]
    if f.ndim != 2:
        raise ValueError(f"objectives must be [C, m], got shape {f.shape}")
    ok = np.all(np.isfinite(f), axis=1)
    if feasible is not None:
        feasible = np.asarray(feasible, dtype=bool)
        if feasible.shape != ok.shape:
            raise ValueError(f"feasible has shape {feasible.shape}, expected {ok.shape}")
        ok &= feasible
    return f, ok


def criterion_deltas(
    metrics: Mapping[str, np.ndarray],
    baseline: Mapping[str, float],
    criteria: Sequence[str] = DEFAULT_CRITERIA,
) -> np.ndarray:
    """Changes of the ranking criteria relative to the untreated baseline.

    Arguments:
        metrics: `name -> [C]` arrays, one value per treatment (e.g.
            [`SearchResult.metrics`][cte_jax.treatment.search.SearchResult] or
            [`read_results_csv`][cte_jax.treatment.search.read_results_csv]).
        baseline: `name -> value` of the untreated scenario (all weights 0), same units.
        criteria: Metric names, all minimised.

    Returns:
        Float64 array `[C, len(criteria)]`, Δ = metric − baseline.

    Raises:
        KeyError: for a criterion missing from `metrics` or `baseline`.
        ValueError: for a criterion that is not one value per treatment.
    """
    cols = []
    for c in criteria:
        if c not in metrics:
            raise KeyError(f"criterion {c!r} not among the metrics {sorted(metrics)}")
        if c not in baseline:
            raise KeyError(f"criterion {c!r} missing from the baseline")
        m = np.asarray(metrics[c], dtype=np.float64)
        if m.ndim != 1:
            raise ValueError(
                f"criterion {c!r} must be one value per treatment, got shape {m.shape}"
            )
        b = np.asarray(baseline[c], dtype=np.float64)
        if b.size != 1:
            raise ValueError(f"baseline {c!r} must be a scalar, got shape {b.shape}")
        cols.append(m - b.reshape(()))
    return np.stack(cols, axis=1)


def pareto_front(objectives: np.ndarray, feasible: np.ndarray | None = None) -> np.ndarray:
    """Non-dominated treatments under minimisation of every objective.

    Arguments:
        objectives: `[C, m]` (or `[C]`) values to minimise, e.g. the Δs of
            [`criterion_deltas`][cte_jax.treatment.ranking.criterion_deltas].
        feasible: Optional bool `[C]`; rows that are false or hold a non-finite value
            are excluded (never on the front, never dominating).

    Returns:
        Bool array `[C]`, true on the Pareto front. Rows with identical objective
        vectors are kept together.
    """
    f, ok = _objectives(objectives, feasible)
    idx = np.flatnonzero(ok)
    front = np.zeros(f.shape[0], dtype=bool)
    if idx.size == 0:
        return front
    pts = f[idx]
    # A dominating point precedes the point it dominates in lexicographic order, so one
    # pass in that order against the front found so far decides every point.
    order = np.lexsort(pts.T[::-1])
    kept = np.empty_like(pts)
    n_kept = 0
    for j in order:
        p = pts[j]
        cand = kept[:n_kept]
        if n_kept and np.any(np.all(cand <= p, axis=1) & np.any(cand < p, axis=1)):
            continue
        kept[n_kept] = p
        n_kept += 1
        front[idx[j]] = True
    return front


def pareto_ranks(objectives: np.ndarray, feasible: np.ndarray | None = None) -> np.ndarray:
    """Non-dominated sorting: 0 for the front, 1 for the front of the rest, ….

    Arguments:
        objectives: `[C, m]` values to minimise.
        feasible: Optional bool `[C]` (see
            [`pareto_front`][cte_jax.treatment.ranking.pareto_front]).

    Returns:
        Int64 array `[C]`; −1 for infeasible rows.
    """
    f, remaining = _objectives(objectives, feasible)
    ranks = np.full(f.shape[0], -1, dtype=np.int64)
    r = 0
    while remaining.any():
        layer = pareto_front(f, remaining)
        ranks[layer] = r
        remaining &= ~layer
        r += 1
    return ranks


def weighted_score(
    objectives: np.ndarray,
    weights: Sequence[float] | None = None,
    feasible: np.ndarray | None = None,
) -> np.ndarray:
    """Weighted sum of min–max normalised objectives (lower is better).

    Each column is mapped to [0, 1] over the feasible rows (0 = best); a column with
    zero spread contributes 0. The score is Σ_c w_c n_c / Σ_c w_c.

    Arguments:
        objectives: `[C, m]` values to minimise.
        weights: Non-negative `[m]` criterion weights, not all zero (default all 1).
        feasible: Optional bool `[C]` (see
            [`pareto_front`][cte_jax.treatment.ranking.pareto_front]).

    Returns:
        Float64 array `[C]` in [0, 1]; NaN for infeasible rows.

    Raises:
        ValueError: for weights of the wrong length, negative, non-finite or all zero.
    """
    f, ok = _objectives(objectives, feasible)
    m = f.shape[1]
    wts = np.ones(m) if weights is None else np.asarray(weights, dtype=np.float64)
    if wts.shape != (m,):
        raise ValueError(f"{wts.size} criterion weights for {m} criteria")
    if not np.all(np.isfinite(wts)) or np.any(wts < 0) or not np.any(wts > 0):
        raise ValueError(f"criterion weights {wts.tolist()} must be finite, ≥ 0, not all zero")
    score = np.full(f.shape[0], np.nan)
    if not ok.any():
        return score
    g = f[ok]
    lo, hi = g.min(axis=0), g.max(axis=0)
    spread = hi - lo
    norm = np.where(spread > 0, (g - lo) / np.where(spread > 0, spread, 1.0), 0.0)
    score[ok] = norm @ wts / wts.sum()
    return score


def best_per_criterion(
    objectives: np.ndarray,
    criteria: Sequence[str],
    feasible: np.ndarray | None = None,
) -> dict[str, int | None]:
    """Index of the feasible row with the lowest value of each objective.

    Arguments:
        objectives: `[C, m]` values to minimise.
        criteria: The `m` column names.
        feasible: Optional bool `[C]`.

    Returns:
        `criterion -> row index` (lowest index on ties; `None` if nothing is feasible).
    """
    f, ok = _objectives(objectives, feasible)
    if len(criteria) != f.shape[1]:
        raise ValueError(f"{len(criteria)} criterion names for {f.shape[1]} columns")
    out: dict[str, int | None] = {}
    for j, c in enumerate(criteria):
        col = np.where(ok, f[:, j], np.inf)
        out[c] = int(np.argmin(col)) if ok.any() else None
    return out


@dataclasses.dataclass(frozen=True)
class Ranking:
    """Ranking of a set of treatments (see the module docstring for definitions).

    Attributes:
        criteria: Names of the minimised metrics.
        weights: Criterion weights of the score.
        deltas: `[C, m]` changes relative to the baseline (units of each metric).
        feasible: Bool `[C]`: ok and every Δ finite.
        front: Bool `[C]`: on the Pareto front.
        pareto_rank: Int `[C]`: non-dominated sorting layer, −1 if infeasible.
        score: Float `[C]` weighted normalised score in [0, 1], NaN if infeasible.
        order: Int `[C]`: row indices best first (by score, then Pareto rank, then
            index); infeasible rows last.
        best: `criterion -> row index` of the lowest Δ, plus `"score"` for the lowest
            score (`None` when nothing is feasible).
    """

    criteria: tuple[str, ...]
    weights: tuple[float, ...]
    deltas: np.ndarray
    feasible: np.ndarray
    front: np.ndarray
    pareto_rank: np.ndarray
    score: np.ndarray
    order: np.ndarray
    best: dict[str, int | None]


def rank_treatments(
    metrics: Mapping[str, np.ndarray],
    baseline: Mapping[str, float],
    *,
    ok: np.ndarray | None = None,
    criteria: Sequence[str] = DEFAULT_CRITERIA,
    weights: Sequence[float] | None = None,
) -> Ranking:
    """Rank treatments by their changes in the criteria relative to the baseline.

    Arguments:
        metrics: `name -> [C]` per-treatment metrics (failed members may hold NaN).
        baseline: `name -> value` of the untreated scenario.
        ok: Bool `[C]` success flags (default `metrics["ok"]` if present, else all
            true), e.g. [`SearchResult.ok`][cte_jax.treatment.search.SearchResult].
        criteria: Metric names to minimise (default mean MPA pressure, MPA
            reflection coefficient, KL divergence).
        weights: Criterion weights of the score (default all 1).

    Returns:
        A [`Ranking`][cte_jax.treatment.ranking.Ranking].
    """
    criteria = tuple(criteria)
    d = criterion_deltas(metrics, baseline, criteria)
    if ok is None:
        ok = np.asarray(metrics["ok"], dtype=bool) if "ok" in metrics else np.ones(len(d), bool)
    feasible = np.asarray(ok, dtype=bool) & np.all(np.isfinite(d), axis=1)
    wts = tuple(float(x) for x in (np.ones(len(criteria)) if weights is None else weights))
    score = weighted_score(d, wts, feasible)
    ranks = pareto_ranks(d, feasible)
    sort_score = np.where(feasible, score, np.inf)
    sort_rank = np.where(feasible, ranks, np.iinfo(np.int64).max)
    order = np.lexsort((np.arange(len(d)), sort_rank, sort_score))
    best = best_per_criterion(d, criteria, feasible)
    best["score"] = int(order[0]) if feasible.any() else None
    return Ranking(
        criteria=criteria,
        weights=wts,
        deltas=d,
        feasible=feasible,
        front=ranks == 0,
        pareto_rank=ranks,
        score=score,
        order=order,
        best=best,
    )


def write_ranking_csv(
    path: str | os.PathLike, ranking: Ranking, treatments: np.ndarray | None = None
) -> Path:
    """Write a ranking as a CSV, best treatment first (atomically).

    Columns: `rank` (1-based; empty for infeasible), `treatment` (row index),
    `lesion_1 … lesion_k` if `treatments` is given, `feasible`, `on_front`,
    `pareto_rank`, `score`, then `delta_<criterion>` for each criterion.

    Arguments:
        path: Output file.
        ranking: From [`rank_treatments`][cte_jax.treatment.ranking.rank_treatments].
        treatments: Optional int `[C, k]` lesion indices per row.

    Returns:
        The path written.
    """
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    k = 0 if treatments is None else np.asarray(treatments).shape[1]
    wr.writerow(
        ["rank", "treatment", *combo_header(k), "feasible", "on_front", "pareto_rank", "score"]
        + [f"delta_{c}" for c in ranking.criteria]
    )
    for pos, t in enumerate(ranking.order):
        feas = bool(ranking.feasible[t])
        lesions = [] if treatments is None else [int(i) for i in treatments[t]]
        wr.writerow(
            [pos + 1 if feas else "", int(t), *lesions, int(feas), int(ranking.front[t]),
             int(ranking.pareto_rank[t]), repr(float(ranking.score[t]))]
            + [repr(float(x)) for x in ranking.deltas[t]]
        )  # fmt: skip
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue().encode())
    return path
