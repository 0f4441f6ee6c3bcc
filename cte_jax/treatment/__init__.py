"""Virtual balloon pulmonary angioplasty (BPA): treatment combinations, search, ranking.

Solver-independent infrastructure of the virtual BPA study (Colebank et al. 2021,
"BPA therapy"; DESIGN.md §6, §8):

- [`cte_jax.treatment.combos`][cte_jax.treatment.combos]: the k-of-n lesion subsets
  (C(20, 3) = 1140 for case d) as index rows and as 0/1 weight vectors, and their CSV;
- [`cte_jax.treatment.search`][cte_jax.treatment.search]: chunked, resumable,
  device-sharded evaluation of any batched metric function over those weights;
- [`cte_jax.treatment.ranking`][cte_jax.treatment.ranking]: Pareto front and weighted
  score of the changes in mean MPA pressure, MPA reflection and perfusion KL;
- [`cte_jax.treatment.bpa`][cte_jax.treatment.bpa]: the physics — the treated case-(d)
  model as a pure JAX function of the weights, and the batched metric function;
- [`cte_jax.treatment.uncertain`][cte_jax.treatment.uncertain]: the treatments under
  posterior draws of the case's parameters, P(best), P(top 3) and intervals.
"""

from . import bpa, combos, ranking, search, uncertain
from .combos import (
    ComboError,
    combination_weights,
    lesion_combinations,
    n_combinations,
    read_combos_csv,
    validate_combos,
    weights_to_combos,
    write_combos_csv,
)
from .ranking import (
    Ranking,
    best_per_criterion,
    criterion_deltas,
    pareto_front,
    pareto_ranks,
    rank_treatments,
    weighted_score,
    write_ranking_csv,
)
from .search import (
    SearchError,
    SearchResult,
    read_results_csv,
    run_search,
)

__all__ = [
    "ComboError",
    "Ranking",
    "SearchError",
    "SearchResult",
    "best_per_criterion",
    "bpa",
    "combination_weights",
    "combos",
    "criterion_deltas",
    "lesion_combinations",
    "n_combinations",
    "pareto_front",
    "pareto_ranks",
    "rank_treatments",
    "ranking",
    "read_combos_csv",
    "read_results_csv",
    "run_search",
    "search",
    "uncertain",
    "validate_combos",
    "weighted_score",
    "weights_to_combos",
    "write_combos_csv",
    "write_ranking_csv",
]
