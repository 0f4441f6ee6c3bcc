r"""Treatment ranking under parameter uncertainty: virtual BPA over posterior draws.

A nominal BPA search ([`cte_jax.treatment.bpa`][cte_jax.treatment.bpa]) ranks the
treatments of one case-(d) model. With a posterior over the case's parameters (draws
θ_s, s = 1 … S, e.g. from `cte-jax infer`) the ranking is itself uncertain; this
module evaluates C candidate treatments under every draw **in one batched search**
and summarises, per treatment,

- $P(\text{best}) = \frac{1}{S'} \sum_s [\,c \text{ is first in draw } s\,]$ and
  $P(\text{top 3})$, by the ranking criterion (post-treatment mPAP by default, or R_MPA,
  KL, or the weighted score of [`rank_treatments`][cte_jax.treatment.ranking.rank_treatments]
  against the draw's own untreated baseline), S' the draws whose untreated run is OK;
- the posterior median and 90 % interval (5 %, 95 % quantiles) of post-treatment mPAP
  (mmHg), R_MPA (–, eq. 27), KL (nats, eq. 28) and the FFR (eq. 14) of each treated
  lesion, over the draws where the treatment's run is OK.

**Per-draw model** ([`draw_case_model`][cte_jax.treatment.uncertain.draw_case_model],
host), as [`ParameterSet.to_model`][cte_jax.sensitivity.ParameterSet] maps θ (the
model `cte-jax infer` fits): global k^la, k^sa and per-region k3^sa, Z_trm scale the
case's per-vessel / per-outlet values by θ/θ⁰ (the remodelling factors kept) and the
model is built by the nominal code path, changed trees refitted with the nominal
poles fixed, unchanged ones keeping the nominal outlet; severities and K_perm are set
with [`with_lesion_values`][cte_jax.case_model.with_lesion_values] (the ring's grid
N kept, its length by the length rule). Then [`make_plan`][cte_jax.treatment.bpa.make_plan].
At θ_s = θ⁰ nothing is changed (a step runs only where a value differs), so the
draw's plan *is* the nominal plan.

**Batch.** The S plans and the S pre-treatment periodic states are stacked
([`DrawStack`][cte_jax.treatment.uncertain.DrawStack]: a leaf equal in every draw is
kept once, a varying one gets a leading draw axis). A row of the search is
$[w \,|\, e_s]$ ($w \in \{0,1\}^n$ the treatment, $e_s$ the one-hot draw indicator,
so rows stay in [0, 1] as [`run_search`][cte_jax.treatment.search.run_search] wants);
the member function picks draw s's plan and warm start and calls
[`treatment_metrics`][cte_jax.treatment.bpa.treatment_metrics], exactly what the
nominal search calls. S × C simulations in chunks, resumable, per-member status.

**KL baseline.** The normotensive perfusion the KL divergence compares with is a run
of the *normotensive* scenario on the base network: no case-(d) parameter enters it,
so it is one baseline for every draw (as in `cte-jax bpa`).

**Failures.** A draw whose untreated run fails is left out (reported, none of its
rows is run); a (draw, treatment) member with status ≠ 0 or a non-finite output is
excluded from that draw's ranking (it cannot be first or in the top 3) and from the
treatment's quantiles, and counted per treatment (`n_failed`).

Units: cgs inside; mmHg, –, nats at the edges.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..case_model import CaseModel, case_model, case_network
from ..scenarios import Case
from ..solver import SolverSettings, simulate
from . import bpa
from .combos import atomic_write_bytes, combo_header
from .ranking import DEFAULT_CRITERIA, rank_treatments

__all__ = [
    "RANK_BY",
    "DrawSearch",
    "DrawStack",
    "DrawsError",
    "PosteriorDraws",
    "UncertainRanking",
    "check_draws",
    "draw_case",
    "draw_case_model",
    "draw_rows",
    "make_draw_metrics",
    "nominal_values",
    "pre_treatment_states",
    "rank_over_draws",
    "read_draws",
    "run_draw_search",
    "thin_draws",
    "write_uncertain_csv",
]

RANK_BY: tuple[str, ...] = ("mpap", "r_mpa", "kl", "score")
"""Ranking criteria: a metric to minimise, or the weighted score of the bpa ranking."""

QUANTILES: tuple[float, float, float] = (0.05, 0.5, 0.95)
"""Quantiles reported per metric (the 90 % interval and the median)."""


class DrawsError(ValueError):
    """An unreadable posterior draws file, or draws that do not fit the case."""


# ------------------------------------------------------------------------ the draws


@dataclasses.dataclass(frozen=True)
class PosteriorDraws:
    """Posterior draws θ flattened over chains.

    Attributes:
        names: Parameter names ([`ParameterSet`][cte_jax.sensitivity.ParameterSet]
            names, e.g. `z_trm[downstream]`, `severity[3]`), [p].
        theta: Draws, [N, p] (cgs units of each parameter).
        chain: Chain of each draw, [N] (0 when the file has none).
        draw: Index of each draw within its chain, [N].
        source: The file read (for messages).
    """

    names: tuple[str, ...]
    theta: np.ndarray
    chain: np.ndarray
    draw: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return int(self.theta.shape[0])


def _read_npz(p: Path) -> PosteriorDraws:
    try:
        with np.load(p, allow_pickle=False) as z:
            keys = set(z.files)
            for k in ("names", "theta"):
                if k not in keys:
                    raise DrawsError(f"{p}: no {k!r} array (keys: {', '.join(sorted(keys))})")
            names = tuple(x.decode() if isinstance(x, bytes) else str(x)
                          for x in np.asarray(z["names"]).reshape(-1).tolist())  # fmt: skip
            theta = np.asarray(z["theta"])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, DrawsError):
            raise
        raise DrawsError(f"{p}: cannot read as .npz ({' '.join(str(exc).split())})") from None
    if not np.issubdtype(theta.dtype, np.number):
        raise DrawsError(f"{p}: theta has dtype {theta.dtype}, expected floats")
    if theta.ndim != 3 or theta.shape[2] != len(names) or theta.shape[0] * theta.shape[1] == 0:
        raise DrawsError(f"{p}: theta has shape {theta.shape}; expected [chains, draws, p] "
                         f"with p = {len(names)} names")  # fmt: skip
    c, d, n = theta.shape
    chain, draw = np.repeat(np.arange(c), d), np.tile(np.arange(d), c)
    return PosteriorDraws(names, theta.reshape(c * d, n).astype(np.float64), chain, draw, str(p))


def _read_csv(p: Path) -> PosteriorDraws:
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DrawsError(f"{p}: cannot read ({exc})") from None
    rows = [(i, r) for i, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")
            for r in csv.reader([line])]  # fmt: skip
    if not rows:
        raise DrawsError(f"{p}: empty draws file")
    header = [h.strip() for h in rows[0][1]]
    lead = 2 if header[:2] == ["chain", "draw"] else 0
    names = tuple(header[lead:])
    if not names:
        raise DrawsError(f"{p}:{rows[0][0]}: no parameter columns in the header")
    if len(rows) == 1:
        raise DrawsError(f"{p}: no draws (a header only)")
    vals = np.empty((len(rows) - 1, len(header)))
    for j, (line, r) in enumerate(rows[1:]):
        if len(r) != len(header):
            raise DrawsError(f"{p}:{line}: {len(r)} values for {len(header)} columns")
        try:
            vals[j] = [float(t) for t in r]
        except ValueError:
            raise DrawsError(f"{p}:{line}: a non-numeric value") from None
    if lead:
        chain, draw = vals[:, 0].astype(np.int64), vals[:, 1].astype(np.int64)
    else:
        chain, draw = np.zeros(len(vals), np.int64), np.arange(len(vals))
    return PosteriorDraws(names, vals[:, lead:], chain, draw, str(p))


def read_draws(path: str | os.PathLike) -> PosteriorDraws:
    """Read posterior draws: `draws.npz`, `draws.csv`, or a CSV of named columns.

    Formats (those `cte-jax infer --method nuts` writes):

    - `.npz` with `names` [p] (strings) and `theta` [chains, draws, p] (other arrays,
      e.g. `log_density`, `diverging`, are ignored);
    - `.csv` with the header `chain,draw,<names…>`, one draw per row;
    - `.csv` with a header of parameter names only, one draw per row (chain 0).

    Lines starting with `#` and blank lines of a CSV are skipped.

    Arguments:
        path: The file.

    Returns:
        The [`PosteriorDraws`][cte_jax.treatment.uncertain.PosteriorDraws] (not yet
        checked against a case: [`check_draws`][cte_jax.treatment.uncertain.check_draws]).

    Raises:
        DrawsError: one line naming the file (and line) for a missing or unreadable
            file, missing arrays, a wrong shape, a ragged or non-numeric row.
    """
    p = Path(path)
    if not p.is_file():
        raise DrawsError(f"{p}: file not found")
    out = _read_npz(p) if p.suffix.lower() == ".npz" else _read_csv(p)
    if len(set(out.names)) != len(out.names):
        dup = next(n for n in out.names if out.names.count(n) > 1)
        raise DrawsError(f"{p}: parameter {dup!r} appears twice")
    return out


def thin_draws(draws: PosteriorDraws, s: int | None, seed: int = 0) -> PosteriorDraws:
    """S draws evenly spaced over the file, with a seeded random offset.

    Index $i_j = \\lfloor (j + u) N / S \\rfloor$, j = 0 … S − 1, u ~ U[0, 1) from
    `seed` (systematic thinning: one draw from each of S equal blocks of the N draws,
    chains in file order). All draws (in order) when S is None or S ≥ N.

    Arguments:
        draws: The draws.
        s: Number of draws to keep (≥ 1), or None for all.
        seed: Seed of the offset u.

    Returns:
        The kept draws.

    Raises:
        DrawsError: for s < 1.
    """
    n = len(draws)
    if s is not None and s < 1:
        raise DrawsError(f"the number of draws must be ≥ 1, got {s}")
    if s is None or s >= n:
        idx = np.arange(n)
    else:
        u = float(np.random.default_rng(seed).uniform())
        idx = np.floor((np.arange(s) + u) * n / s).astype(np.int64)
    return dataclasses.replace(draws, theta=draws.theta[idx], chain=draws.chain[idx],
                               draw=draws.draw[idx])  # fmt: skip


def _regions(case: Case) -> tuple[np.ndarray, tuple[str, ...]]:
    """Outlet region per terminal and region names (as `sensitivity.case_regions`)."""
    down = set(case.downstream)
    is_down = np.array([t in down for t in case.network.terminals])
    names = [n for n, present in (("downstream", is_down.any()), ("other", (~is_down).any()))
             if present]  # fmt: skip
    region = np.where(is_down, names.index("downstream") if "downstream" in names else 0,
                      names.index("other") if "other" in names else 0)  # fmt: skip
    return region.astype(int), tuple(names)


def nominal_values(case: Case) -> dict[str, float]:
    """θ⁰ of every parameter a posterior may hold for this case, by name.

    The names and nominal values of [`case_parameters`][cte_jax.sensitivity.case_parameters]
    (groups `severity`, `k_perm`, `k_la`, `k_sa` or `k3_sa`, `z_trm`; not `radius`):
    `severity[i]`, `k_perm[i]` (i = lesion index), `k1_la` … `k3_la` and `k1_sa` …
    `k3_sa` (medians of the per-vessel / per-outlet values), `k3_sa[region]`,
    `z_trm[region]` (the region's value; regions `downstream`, `other`).

    Arguments:
        case: The case (cheap: no trees are computed).

    Returns:
        `name -> nominal value` (cgs).
    """
    out: dict[str, float] = {}
    for i, les in enumerate(case.lesions):
        out[f"{'severity' if les.kind == 'ring' else 'k_perm'}[{i}]"] = float(les.value)
    for j, k in enumerate((case.k1, case.k2, case.k3)):
        out[f"k{j + 1}_la"] = float(np.median(np.asarray(k, dtype=float)))
    tr = case.trees
    for j, k in enumerate((tr.k1, tr.k2, tr.k3)):
        out[f"k{j + 1}_sa"] = float(np.median(np.asarray(k, dtype=float)))
    region, names = _regions(case)
    for r, nm in enumerate(names):
        first = int(np.flatnonzero(region == r)[0])
        out[f"k3_sa[{nm}]"] = float(np.asarray(tr.k3, dtype=float)[first])
        out[f"z_trm[{nm}]"] = float(np.asarray(tr.z_trm, dtype=float)[first])
    return out


def check_draws(draws: PosteriorDraws, case: Case) -> None:
    """Check draws against a case before anything is simulated.

    Raises:
        DrawsError: one line, for a name the case does not have (listing the ones it
            has), `k3_sa` both global and per region, a non-finite value, a severity
            outside [0, 1), or a non-positive K_perm, Z_trm, k1 or k3.
    """
    known = nominal_values(case)
    src = draws.source or "draws"
    bad = [n for n in draws.names if n not in known]
    if bad:
        hint = ", ".join(sorted(known))
        if any(n.startswith("radius[") for n in bad):
            raise DrawsError(f"{src}: radius parameters ({bad[0]}, …) are not supported by the "
                             "BPA ranking (the plan's trees need the nominal radii)")
        raise DrawsError(f"{src}: unknown parameter(s) {', '.join(bad)} for this case; "
                         f"known: {hint}")
    if "k3_sa" in draws.names and any(n.startswith("k3_sa[") for n in draws.names):
        raise DrawsError(f"{src}: k3_sa both global and per region; give one of them")
    th = draws.theta
    if th.ndim != 2 or th.shape[1] != len(draws.names) or th.shape[0] == 0:
        raise DrawsError(f"{src}: theta has shape {th.shape}, expected [N ≥ 1, "
                         f"{len(draws.names)}]")
    if not np.all(np.isfinite(th)):
        r, c = np.argwhere(~np.isfinite(th))[0]
        raise DrawsError(f"{src}: draw {r} has a non-finite {draws.names[c]}")
    for j, nm in enumerate(draws.names):
        col = th[:, j]
        if nm.startswith("severity[") and np.any((col < 0) | (col >= 1)):
            raise DrawsError(f"{src}: {nm} outside [0, 1) (min {col.min():.4g}, max "
                             f"{col.max():.4g})")
        positive = nm.startswith(("k_perm[", "z_trm[", "k3_sa", "k1_la", "k3_la", "k1_sa"))
        if positive and np.any(col <= 0):
            raise DrawsError(f"{src}: {nm} must be positive (min {col.min():.4g})")


# ------------------------------------------------------------------ per-draw models


def draw_case(case: Case, values: Mapping[str, float]) -> Case:
    """The case with the stiffness and tree parameters of `values` (host).

    k^la and k^sa factors θ/θ⁰ scale the per-vessel (per-outlet) values, `k3_sa[r]`,
    `z_trm[r]` those of region r (names of
    [`nominal_values`][cte_jax.treatment.uncertain.nominal_values]; absent names stay
    nominal, and at θ⁰ every array is the input's). Lesion values are not applied
    here (the case's lesion list stays nominal; see
    [`draw_case_model`][cte_jax.treatment.uncertain.draw_case_model]).
    """
    nominal = nominal_values(case)

    def factor(name: str) -> float:
        return float(values[name]) / nominal[name] if name in values else 1.0

    def scaled(arr, name):
        f = factor(name)
        return np.asarray(arr) if f == 1.0 else np.asarray(arr) * f

    k1, k2, k3 = (scaled(k, f"k{j + 1}_la") for j, k in enumerate((case.k1, case.k2, case.k3)))
    tr = case.trees
    t1, t2, t3 = (scaled(k, f"k{j + 1}_sa") for j, k in enumerate((tr.k1, tr.k2, tr.k3)))
    z = np.asarray(tr.z_trm)
    region, names = _regions(case)
    f3 = np.array([factor(f"k3_sa[{nm}]") for nm in names])[region]
    fz = np.array([factor(f"z_trm[{nm}]") for nm in names])[region]
    if np.any(f3 != 1.0):
        t3 = np.asarray(t3, dtype=float) * f3
    if np.any(fz != 1.0):
        z = z.astype(float) * fz
    trees = dataclasses.replace(tr, k1=t1, k2=t2, k3=t3, z_trm=z)
    return dataclasses.replace(case, k1=k1, k2=k2, k3=k3, trees=trees)


def _same_trees(a, b) -> bool:
    return all(np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
               for f in ("k1", "k2", "k3", "z_trm", "r_root"))  # fmt: skip


def _with_draw_lesions(cm: CaseModel, model: Any, values: Mapping[str, float]) -> Any:
    """`model` with the draw's severities and K_perm (only where they differ from θ⁰).

    As [`ParameterSet.to_model`][cte_jax.sensitivity.ParameterSet] does: through
    [`with_lesion_values`][cte_jax.case_model.with_lesion_values], so the grid N of a
    ring vessel is kept (a rebuilt case could change it, and the draws must share
    one static structure); a changed ring's length follows the convention's rule
    unless the lesion list gives its length; unchanged lesions keep their leaves.
    """
    from ..case_model import with_lesion_values
    from ..lesions import ring_length

    m = model
    lesions = cm.case.lesions
    if m.rings is not None:
        sev0 = np.asarray(m.rings.severity, dtype=float)
        sev = np.array([float(values.get(f"severity[{i}]", sev0[k]))
                        for k, i in enumerate(m.rings.index)])  # fmt: skip
        changed = sev != sev0
        if changed.any():
            ls0 = np.asarray(m.rings.length, dtype=float)
            rule = np.asarray(ring_length(sev, np.asarray(m.rings.vessel_length),
                                          m.convention.ring_length_rule))  # fmt: skip
            fixed = np.array([lesions[i].length is not None for i in m.rings.index])
            ls = np.where(changed & ~fixed, rule, ls0)
            m = with_lesion_values(m, severity=sev, ring_length=ls)
    if m.webs is not None:
        k0 = np.asarray(m.webs.k_perm, dtype=float)
        kp = np.array([float(values.get(f"k_perm[{i}]", k0[k]))
                       for k, i in enumerate(m.webs.index)])  # fmt: skip
        if np.any(kp != k0):
            m = with_lesion_values(m, k_perm=kp)
    return m


def draw_case_model(cm: CaseModel, values: Mapping[str, float]) -> CaseModel:
    """The case model at parameter values `values` (host; see the module docstring).

    Stiffness and tree parameters through [`draw_case`][cte_jax.treatment.uncertain.draw_case]
    and the nominal [`case_model`][cte_jax.case_model.case_model] (the outlet is the
    nominal one when the trees are unchanged, else refitted with the nominal poles
    fixed); then the lesion values as `ParameterSet.to_model` applies them (grid kept).

    Arguments:
        cm: The nominal case model (fast tree outlet).
        values: `name -> value` (cgs); absent names stay nominal.

    Returns:
        The [`CaseModel`][cte_jax.case_model.CaseModel]; its `case` lesion list keeps
        the nominal values (the model carries the draw's).
    """
    from ..model import tree_outlet

    case = draw_case(cm.case, values)
    m = cm.model
    same_wall = all(np.array_equal(np.asarray(getattr(case, f)), np.asarray(getattr(cm.case, f)))
                    for f in ("k1", "k2", "k3"))  # fmt: skip
    if same_wall and _same_trees(case.trees, cm.case.trees):
        model = m
    else:
        steps = int(m.outlet.n_steps)
        outlet = m.outlet
        if not _same_trees(case.trees, cm.case.trees):
            tr = case.trees
            outlet = tree_outlet(
                case_network(case, m.convention), inflow=m.inflow, steps_per_period=steps,
                k_sa=(tr.k1, tr.k2, tr.k3), z_trm=tr.z_trm, alpha=tr.alpha, beta=tr.beta,
                r_min=tr.r_min, convention=m.convention, kind="fast",
                poles=np.asarray(m.outlet.poles),
            )  # fmt: skip
        model = case_model(case, inflow=m.inflow, steps_per_period=steps,
                           convention=m.convention, outlet=outlet).model  # fmt: skip
    return CaseModel(model=_with_draw_lesions(cm, model, values), case=case)


class DrawStack(eqx.Module):
    """S pytrees of one structure as one: shared leaves once, varying ones stacked.

    Build with [`DrawStack.build`][cte_jax.treatment.uncertain.DrawStack.build]; `pick(i)`
    is draw i's pytree (traceable in i: under vmap a gather of the varying leaves).

    Attributes:
        shared: Leaves equal in every draw (None where varying).
        stacked: Varying leaves with a leading draw axis [S, …] (None where shared).
        treedef: The common tree structure, static.
        n: Number of draws S, static.
    """

    shared: tuple
    stacked: tuple
    treedef: Any = eqx.field(static=True)
    n: int = eqx.field(static=True)

    @staticmethod
    def build(items: Sequence[Any]) -> DrawStack:
        """Stack pytrees of identical structure (static fields included).

        Raises:
            ValueError: if the structures or a leaf's shape or dtype differ.
        """
        items = list(items)
        if not items:
            raise ValueError("no pytrees to stack")
        flat = [jax.tree_util.tree_flatten(x) for x in items]
        treedef = flat[0][1]
        for i, (_, td) in enumerate(flat[1:], start=1):
            if td != treedef:
                raise ValueError(f"draw {i} has another static structure than draw 0 "
                                 "(pole counts, lesion sites, grid)")
        shared, stacked = [], []
        for j, first in enumerate(flat[0][0]):
            col = [np.asarray(f[0][j]) for f in flat]
            if any(c.shape != col[0].shape or c.dtype != col[0].dtype for c in col):
                raise ValueError(f"leaf {j} differs in shape or dtype between draws")
            if all(np.array_equal(c, col[0]) for c in col[1:]):
                shared.append(first)
                stacked.append(None)
            else:
                shared.append(None)
                stacked.append(jnp.asarray(np.stack(col)))
        return DrawStack(tuple(shared), tuple(stacked), treedef, len(items))

    @property
    def n_varying(self) -> int:
        """Number of leaves that differ between draws."""
        return sum(s is not None for s in self.stacked)

    def pick(self, i: Any) -> Any:
        """Draw i's pytree (i an int or a traced integer scalar)."""
        leaves = [sh if st is None else st[i] for sh, st in zip(self.shared, self.stacked)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


_untreated = jax.jit(lambda model, settings: simulate(model, settings=settings),
                     static_argnums=1)  # fmt: skip
"""One compiled untreated run for every draw (the computation of `bpa.pre_treatment_state`)."""


def pre_treatment_states(
    plans: Sequence[bpa.TreatmentPlan],
    settings: SolverSettings,
    *,
    perfusion: bpa.PerfusionBaseline | None = None,
    on_draw: Callable[[int, int], None] | None = None,
) -> tuple[list[Any], list[dict[str, np.ndarray]], np.ndarray]:
    """The untreated periodic state of every draw (one compiled program, run per draw).

    Arguments:
        plans: The draws' plans.
        settings: The untreated run's settings (bpa: the convergence loop).
        perfusion: KL baseline, or None.
        on_draw: Progress callback `f(draws done, draws)`.

    Returns:
        (final states, baseline metrics per draw as `bpa.solution_metrics`, status [S]).
        A plan object given twice (a repeated draw) is run once.
    """
    states, base, status = [], [], []
    done: dict[int, int] = {}  # the same plan object twice (a repeated draw) runs once
    for s, plan in enumerate(plans):
        if id(plan) in done:
            j = done[id(plan)]
            states.append(states[j])
            base.append(base[j])
            status.append(status[j])
        else:
            done[id(plan)] = s
            sol = _untreated(plan.model, settings)
            states.append(sol.final_state)
            base.append({k: np.asarray(v) for k, v in
                         bpa.solution_metrics(plan, plan.model, sol, perfusion=perfusion).items()})
            status.append(int(sol.status))
        if on_draw is not None:
            on_draw(s + 1, len(plans))
    return states, base, np.asarray(status, dtype=np.int64)


def draw_rows(weights: Float[np.ndarray, "C n"], n_draws: int) -> np.ndarray:
    """Search rows $[w_c \\,|\\, e_s]$ for every (draw s, treatment c), draw-major.

    Row s·C + c holds treatment c's weights and the one-hot indicator of draw s.

    Returns:
        Float array [S·C, n + S].
    """
    w = np.asarray(weights, dtype=np.float64)
    c = w.shape[0]
    eye = np.eye(n_draws)
    return np.concatenate([np.tile(w, (n_draws, 1)), np.repeat(eye, c, axis=0)], axis=1)


def make_draw_metrics(
    plans: DrawStack,
    states: DrawStack,
    settings: SolverSettings,
    *,
    n_lesions: int,
    perfusion: bpa.PerfusionBaseline | None = None,
) -> Callable[[Float[Array, "B m"]], dict[str, Array]]:
    """The member-wise batched metric function of the (draw, treatment) search.

    Row $x = [w \\,|\\, e_s]$ ([`draw_rows`][cte_jax.treatment.uncertain.draw_rows]);
    the member is [`treatment_metrics`][cte_jax.treatment.bpa.treatment_metrics] of
    draw s's plan and warm start (`plans.pick(s)`, `states.pick(s)`), plus `draw`
    (int, s). Pure: jit/vmap (and grad in w).

    Arguments:
        plans: Stacked [`TreatmentPlan`][cte_jax.treatment.bpa.TreatmentPlan]s.
        states: Stacked untreated final states (the warm starts).
        settings: The treatments' solver settings.
        n_lesions: n, the width of w.
        perfusion: KL baseline (shared by the draws), or None.

    Returns:
        `x[B, n + S] -> {name: [B, …]}` (not jitted; `run_search` compiles it).
    """
    n = int(n_lesions)

    def member(x: Array) -> dict[str, Array]:
        s = jnp.argmax(x[n:])
        out = dict(bpa.treatment_metrics(plans.pick(s), x[:n], settings,
                                         initial=states.pick(s), perfusion=perfusion))
        out["draw"] = s.astype(jnp.int32)
        return out

    def fn(x: Array) -> dict[str, Array]:
        return jax.vmap(member)(x)

    return fn


@dataclasses.dataclass(frozen=True)
class DrawSearch:
    """The (draw, treatment) search reshaped per draw.

    Attributes:
        metrics: `name -> [S, C, …]` (floating-point outputs NaN where failed).
        status: Int [S, C] (0 = OK).
        ok: Bool [S, C].
        stats: `run_search`'s statistics.
        path: The per-(draw, treatment) CSV, or None.
    """

    metrics: dict[str, np.ndarray]
    status: np.ndarray
    ok: np.ndarray
    stats: dict[str, Any]
    path: Path | None


RESULTS_CSV = "posterior_results.csv"
"""Per-(draw, treatment) results in a posterior search's `out_dir`."""
SEARCH_ROWS_CSV = "search_rows.csv"
"""run_search's own CSV of the rows (lesion columns include n + s; replaced by
`posterior_results.csv` and removed once that is written)."""


def run_draw_search(
    metric_fn: Callable[[Array], Mapping[str, Array]],
    weights: np.ndarray,
    treatments: np.ndarray,
    n_draws: int,
    *,
    chunk_size: int,
    out_dir: str | os.PathLike | None = None,
    draw_labels: Mapping[str, np.ndarray] | None = None,
    **search_kw: Any,
) -> DrawSearch:
    """[`run_search`][cte_jax.treatment.search.run_search] over every (draw, treatment) row.

    Arguments:
        metric_fn: From [`make_draw_metrics`][cte_jax.treatment.uncertain.make_draw_metrics].
        weights: Treatment weights [C, n].
        treatments: Lesion indices [C, k].
        n_draws: S.
        chunk_size: Rows per chunk (as `run_search`).
        out_dir: Output directory (chunks, `search.json`, `posterior_results.csv`), or
            None (in memory).
        draw_labels: Extra per-draw columns of the CSV (e.g. `chain`, `chain_draw`),
            `name -> [S]`.
        **search_kw: Passed to `run_search` (`resume`, `settings`, `on_chunk`, …).

    Returns:
        The [`DrawSearch`][cte_jax.treatment.uncertain.DrawSearch]. The CSV has one row
        per (draw, treatment), draw-major: `treatment` (row), `lesion_1 … lesion_k`,
        `ok`, `status`, `draw`, `candidate`, the draw labels, then every metric.
    """
    from .search import _results_csv, run_search

    w = np.asarray(weights, dtype=np.float64)
    c = w.shape[0]
    res = run_search(metric_fn, draw_rows(w, n_draws), chunk_size=chunk_size, out_dir=out_dir,
                     results_name=SEARCH_ROWS_CSV, **search_kw)  # fmt: skip
    path = None
    if out_dir is not None:
        lead = {"candidate": np.tile(np.arange(c), n_draws)}
        for k, v in (draw_labels or {}).items():
            lead[k] = np.repeat(np.asarray(v), c)
        table = {"draw": res.metrics["draw"], **lead,
                 **{k: v for k, v in res.metrics.items() if k != "draw"}}  # fmt: skip
        path = Path(out_dir) / RESULTS_CSV
        text = _results_csv(np.tile(w, (n_draws, 1)), np.tile(np.asarray(treatments),
                                                                (n_draws, 1)),
                            table, res.status, res.ok)  # fmt: skip
        atomic_write_bytes(path, text.encode())
        (Path(out_dir) / SEARCH_ROWS_CSV).unlink(missing_ok=True)
    shape = (n_draws, c)
    return DrawSearch({k: v.reshape(*shape, *v.shape[1:]) for k, v in res.metrics.items()},
                      res.status.reshape(shape), res.ok.reshape(shape), res.stats, path)


# ------------------------------------------------------------------------ summaries


@dataclasses.dataclass(frozen=True)
class UncertainRanking:
    """Per-treatment summary over the draws.

    Attributes:
        treatments: Lesion indices per candidate, [C, k].
        rank_by: The criterion (one of [`RANK_BY`][cte_jax.treatment.uncertain.RANK_BY]).
        n_draws: Draws ranked S' (those whose untreated run is OK).
        p_best: P(first), [C].
        p_top3: P(in the top 3), [C].
        n_failed: Draws in which the treatment's run failed, [C].
        best: Candidate first in each ranked draw (-1: none feasible), [S'].
        quantiles: `metric -> [C, 3]` (5 %, 50 %, 95 %) over the draws where the
            treatment is OK (NaN when none); FFR of treated lesion j as `ffr_lesion_j`
            (j = 1 … k).
        order: Candidates by P(best), then P(top 3), then median criterion, [C].
    """

    treatments: np.ndarray
    rank_by: str
    n_draws: int
    p_best: np.ndarray
    p_top3: np.ndarray
    n_failed: np.ndarray
    best: np.ndarray
    quantiles: dict[str, np.ndarray]
    order: np.ndarray


def rank_over_draws(
    metrics: Mapping[str, np.ndarray],
    ok: np.ndarray,
    baselines: Sequence[Mapping[str, Any]],
    treatments: np.ndarray,
    *,
    rank_by: str = "mpap",
    top: int = 3,
) -> UncertainRanking:
    """Rank the candidates in every draw and count (host).

    In draw s the feasible candidates (ok) are ordered by
    [`rank_treatments`][cte_jax.treatment.ranking.rank_treatments] against the draw's
    untreated baseline, with criteria `(rank_by,)` or, for `"score"`, bpa's criteria
    (mPAP, R_MPA and KL when present) and their weighted score; ties go to the lower
    candidate index.

    Arguments:
        metrics: `name -> [S, C, …]` (NaN where failed).
        ok: Bool [S, C].
        baselines: Per draw, the untreated metrics (`mpap`, `r_mpa`, `kl`).
        treatments: Int [C, k].
        rank_by: Criterion.
        top: Size of the "top" set (P(top 3) for 3).

    Returns:
        The [`UncertainRanking`][cte_jax.treatment.uncertain.UncertainRanking].

    Raises:
        ValueError: for an unknown criterion or one the metrics lack.
    """
    if rank_by not in RANK_BY:
        raise ValueError(f"unknown ranking criterion {rank_by!r}; choose from {list(RANK_BY)}")
    ok = np.asarray(ok, dtype=bool)
    s_n, c_n = ok.shape
    if rank_by == "score":
        criteria = tuple(c for c in DEFAULT_CRITERIA if c in metrics)
    else:
        if rank_by not in metrics:
            raise ValueError(f"criterion {rank_by!r} is not among the metrics "
                             f"({', '.join(sorted(metrics))})")
        criteria = (rank_by,)
    first = np.zeros(c_n)
    in_top = np.zeros(c_n)
    best = np.full(s_n, -1, dtype=np.int64)
    for s in range(s_n):
        ms = {c: np.asarray(metrics[c][s], dtype=float) for c in criteria}
        base = {c: float(np.asarray(baselines[s][c])) for c in criteria}
        rk = rank_treatments(ms, base, ok=ok[s], criteria=criteria)
        feas = rk.order[rk.feasible[rk.order]]
        if feas.size:
            best[s] = feas[0]
            first[feas[0]] += 1
            in_top[feas[:top]] += 1
    denom = max(s_n, 1)
    k = np.asarray(treatments).shape[1]
    quant: dict[str, np.ndarray] = {}

    def q(values: np.ndarray) -> np.ndarray:  # values [S, C], NaN = excluded
        out = np.full((c_n, 3), np.nan)
        for c in range(c_n):
            v = values[:, c][ok[:, c] & np.isfinite(values[:, c])]
            if v.size:
                out[c] = np.quantile(v, QUANTILES)
        return out

    for name in ("mpap", "r_mpa", "kl"):
        if name in metrics:
            quant[name] = q(np.asarray(metrics[name], dtype=float))
    if "ffr" in metrics:
        ffr = np.asarray(metrics["ffr"], dtype=float)  # [S, C, n]
        tr = np.asarray(treatments)
        for j in range(k):
            quant[f"ffr_lesion_{j + 1}"] = q(ffr[:, np.arange(c_n), tr[:, j]])
    p_best, p_top = first / denom, in_top / denom
    med = quant.get(rank_by, np.zeros((c_n, 3)))[:, 1] if rank_by != "score" else np.zeros(c_n)
    order = np.lexsort((np.arange(c_n), np.where(np.isfinite(med), med, np.inf), -p_top, -p_best))
    return UncertainRanking(
        treatments=np.asarray(treatments), rank_by=rank_by, n_draws=s_n, p_best=p_best,
        p_top3=p_top, n_failed=(~ok).sum(axis=0).astype(np.int64), best=best,
        quantiles=quant, order=order,
    )  # fmt: skip


def write_uncertain_csv(path: str | os.PathLike, r: UncertainRanking) -> Path:
    """Write `uncertain_ranking.csv`, best first (atomically).

    Columns: `rank`, `treatment` (candidate index), `lesion_1 … lesion_k`, `p_best`,
    `p_top3`, `n_draws`, `n_failed`, then `<metric>_median`, `<metric>_q05`,
    `<metric>_q95` for mpap (mmHg), r_mpa, kl (nats) and `ffr_lesion_j` (FFR of the
    row's j-th treated lesion).
    """
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    k = r.treatments.shape[1]
    names = list(r.quantiles)
    wr.writerow(["rank", "treatment", *combo_header(k), "p_best", "p_top3", "n_draws",
                 "n_failed"] + [f"{m}_{s}" for m in names for s in ("median", "q05", "q95")])
    for pos, c in enumerate(r.order):
        vals = []
        for m in names:
            lo, mid, hi = r.quantiles[m][c]
            vals += [repr(float(mid)), repr(float(lo)), repr(float(hi))]
        wr.writerow([pos + 1, int(c), *[int(x) for x in r.treatments[c]],
                     repr(float(r.p_best[c])), repr(float(r.p_top3[c])), r.n_draws,
                     int(r.n_failed[c]), *vals])  # fmt: skip
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue().encode())
    return path
