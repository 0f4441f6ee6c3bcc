"""`cte-jax select`: choose k lesions to treat from gradients of the treated model.

The treated patient is [`treated_model`][cte_jax.treatment.bpa.treated_model] of
the BPA weights w ∈ [0, 1]ⁿ (DESIGN.md §6, §8); each objective evaluation is one
fixed-period run warm-started from the untreated periodic state
([`pre_treatment_state`][cte_jax.treatment.bpa.pre_treatment_state]). The objective
is a weighted sum of metrics relative to the untreated case,

$$J(w) = \\sum_c a_c\\, \\frac{m_c(w)}{m_c(0)},\\qquad c \\in \\{\\text{mpap}, \\text{r\\_mpa},
\\text{kl}\\},$$

(`--objective mpap=1,r_mpa=0.5`; default `mpap=1`). `--method gradient` (= `scp`) runs
[`select_lesions`][cte_jax.treatment.select.select_lesions] (relaxation by SCP with
cvxpy/HiGHS, rounding, gradient-informed swaps); `milp`, `greedy`, `greedy_eval`
and `exhaustive` are the variants and baselines. `--compare-exhaustive` also
evaluates all C(n, k) treatments and reports the rank of the selection and the
simulations saved; `--exhaustive-results bpa_results.csv` ranks it among the rows of a
`cte-jax bpa` search of the same case instead (no extra simulations).

Writes `selection.json` (chosen lesions, objective, counts of simulations and
gradients, simulation equivalents, message), `trajectory.csv` (SCP iterations),
`candidates.csv` (every 0/1 treatment simulated), with `--compare-exhaustive`
`exhaustive.csv`, and the figure `selection.png`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ._common import (
    CommandError,
    add_anderson_argument,
    anderson_depth,
    positive_int,
    print_json,
    write_json,
)
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._progress import Progress, add_quiet_argument
from .sensitivity import add_model_arguments, build_models

NAME = "select"
HELP = "choose k lesions to treat (virtual BPA) by gradient-based optimisation"
EXAMPLE = "cte-jax select --scenario d --k 3 --method gradient --periods 4 --out select/"

METRICS = ("mpap", "r_mpa", "kl")
"""Metrics the objective may weight."""


def _weights(text: str) -> dict[str, float]:
    out = {}
    for part in text.split(","):
        if not part.strip():
            continue
        name, _, val = part.partition("=")
        name = name.strip()
        if name not in METRICS:
            raise argparse.ArgumentTypeError(f"unknown metric {name!r}; choose from {METRICS}")
        try:
            out[name] = float(val) if val.strip() else 1.0
        except ValueError:
            raise argparse.ArgumentTypeError(f"bad weight in {part!r}") from None
    if not out or all(v == 0 for v in out.values()):
        raise argparse.ArgumentTypeError("give at least one non-zero metric weight")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    add_model_arguments(p)
    p.add_argument("--k", type=positive_int, default=3, help="number of lesions to treat (default 3)")
    p.add_argument("--method", default="gradient",
                   choices=("gradient", "scp", "milp", "greedy", "greedy_eval", "exhaustive"),
                   help="selection method (gradient = scp, the default)")
    p.add_argument("--objective", type=_weights, default={"mpap": 1.0},
                   help="metric weights a_c of J = Σ a_c m_c(w)/m_c(0), e.g. "
                   "mpap=1,r_mpa=1,kl=1 (default mpap=1)")
    p.add_argument("--gradient-cost", type=float, default=2.0,
                   help="cost of one gradient in forward simulations, for the "
                   "simulation-equivalent count (default 2; benchmarks/grad.py measures it)")
    p.add_argument("--max-evaluations", type=positive_int, default=None,
                   help="cap on forward simulations of the selection")
    p.add_argument("--compare-exhaustive", action="store_true",
                   help="also evaluate all C(n, k) treatments: rank and simulations saved")
    p.add_argument("--exhaustive-results", metavar="CSV",
                   help="bpa_results.csv of `cte-jax bpa` on the same case (all k-subsets): "
                   "rank the selection among its rows instead of re-simulating them")
    add_out_argument(p, help="write selection.json, trajectory.csv, candidates.csv, "
                     "selection.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                   help="split the CPU into N JAX devices and run independent evaluations "
                   "(candidate batches, a swap round's gradients) one per device (default 0: "
                   "one per core; 1: one after the other). Ignored on GPU/TPU")
    add_anderson_argument(p)
    add_quiet_argument(p)


def treatment_objective(w, args):
    """J(w, args) = Σ_c a_c m_c(w) / m_c(0) (module docstring); args from `objective_args`."""
    import jax.numpy as jnp

    from ..treatment.bpa import treatment_metrics

    plan, settings, initial, perfusion, weights, norms = args
    m = treatment_metrics(plan, w, settings, initial=initial, perfusion=perfusion)
    return sum(jnp.asarray(a) * m[c] / norms[c] for c, a in weights.items())


def objective_args(plan, settings, weights, *, perfusion=None, warm_start=True):
    """(args of `treatment_objective`, untreated metrics) — two runs on the host.

    The untreated periodic state (a convergence-loop run) is the warm start of every
    evaluation; the untreated metrics m_c(0) (one fixed-period run from it) normalise J.

    Raises:
        ValueError: if the objective weights KL without a perfusion baseline, or the
            untreated run fails.
    """
    import jax

    from ..solver import Status
    from ..treatment.bpa import pre_treatment_state, treatment_metrics

    if weights.get("kl", 0.0) and perfusion is None:
        raise ValueError("the objective weights kl, but there is no perfusion baseline")
    initial = None
    if warm_start:
        pre = pre_treatment_state(plan, settings.replace(fixed_periods=None))
        if int(pre.status) != Status.OK:
            raise ValueError(f"the untreated run failed: {Status(int(pre.status)).name}")
        initial = pre.final_state
    n = plan.n_lesions
    m0 = jax.jit(lambda w: treatment_metrics(plan, w, settings, initial=initial,
                                             perfusion=perfusion))(np.zeros(n))
    norms = {c: float(m0[c]) for c in weights}
    w = {c: float(a) for c, a in weights.items() if a}
    return (plan, settings, initial, perfusion, w, norms), {c: float(m0[c]) for c in m0
                                                              if np.ndim(m0[c]) == 0}


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    from math import comb
    from pathlib import Path

    from ..treatment.bpa import make_plan
    from ..treatment.select import exhaustive_search, select_lesions

    if args.exhaustive_results and not Path(args.exhaustive_results).is_file():
        # checked before the selection's simulations, not after them
        raise CommandError(f"--exhaustive-results: no such file {args.exhaustive_results}")
    if args.objective.get("kl", 0.0) and args.network is not None:
        raise CommandError("kl in --objective needs lung tissue: only the built-in network has it")
    from .bpa import _use_cpu_devices

    _use_cpu_devices(args.cpu_devices)  # before the first JAX operation
    t0 = time.perf_counter()
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario}, the treatment plan and the untreated "
               "metrics …")
    cm, _, settings, info = build_models(args, baseline=False)
    # the untreated periodic state (the warm start of every evaluation) by the loop
    settings = settings.replace(anderson=anderson_depth(args, info["convention"]))
    n = len(cm.case.lesions)
    if not 0 < args.k < n:
        raise CommandError(f"--k must satisfy 0 < k < {n} (the number of lesions), got {args.k}")
    plan = make_plan(cm)
    perfusion = None
    if args.objective.get("kl", 0.0):
        if cm.case.base_network.distal is None or args.network is not None:
            raise CommandError("kl in --objective needs lung tissue: only the built-in "
                               "network has it")
        from ..default_case import default_lung_points
        from ..treatment.bpa import normotensive_baseline

        perfusion, _ = normotensive_baseline(cm, default_lung_points())
    try:
        oargs, m0 = objective_args(plan, settings, args.objective, perfusion=perfusion,
                                   warm_start=args.start == "periodic")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    t_setup = time.perf_counter() - t0
    method = "scp" if args.method == "gradient" else args.method
    import jax

    devices = jax.devices()
    n_devices = len(devices) if method != "exhaustive" else 1
    prog.stage("select", f"select: {method}, k = {args.k} of {n} lesions (the first "
               "evaluations compile) …")
    t_last = [time.perf_counter()]

    def report(n_obj: int, n_grad: int, best: float) -> None:
        now = time.perf_counter()
        prog.line(f"evaluation {n_obj} ({n_grad} with gradient): best objective so far "
                  f"{best:.6g}; {now - t_last[0]:.1f} s since the last")
        t_last[0] = now

    if method == "exhaustive":
        res = exhaustive_search(treatment_objective, args.k, n, args=oargs, batch_size=32,
                                gradient_cost=args.gradient_cost)
    else:
        res = select_lesions(treatment_objective, args.k, n, method=method, args=oargs,
                             gradient_cost=args.gradient_cost,
                             max_evaluations=args.max_evaluations, progress=report,
                             devices=devices if len(devices) > 1 else None)
    prog.end_stage()
    labels = cm.case.base_network.topology.labels
    chosen = [{"index": i, "type": cm.case.lesions[i].kind,
               "vessel": labels[cm.case.lesions[i].vessel]} for i in res.indices]
    total = comb(n, args.k)
    summary = dict(info)
    summary.update({
        "k": args.k, "n": n, "method": res.method, "objective_weights": args.objective,
        "untreated_metrics": m0, "chosen": chosen, "indices": list(res.indices),
        "objective": res.objective, "n_objective_evals": res.n_objective_evals,
        "n_gradient_evals": res.n_gradient_evals, "gradient_cost": res.gradient_cost,
        "simulation_equivalents": res.simulation_equivalents,
        "setup_simulations": 2, "n_combinations": total, "message": res.message,
        "n_devices": n_devices,
        "selection_time_s": res.wall_time_s, "setup_time_s": t_setup,
        "relaxed_w": res.w_relaxed, "relaxed_objective": res.relaxed_objective,
    })  # fmt: skip
    exh = None
    if args.exhaustive_results:
        try:
            summary.update(comparison_with_results(res.indices, res.simulation_equivalents,
                                                   args.objective, m0, args.exhaustive_results))
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    if args.compare_exhaustive and method != "exhaustive":
        exh = exhaustive_search(treatment_objective, args.k, n, args=oargs, batch_size=32)
        summary.update(comparison(res, exh))
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            write_json(out / "selection.json", summary)
            rows = ["iteration,objective,trial_objective,radius,predicted,actual,ratio,accepted,w"]
            for s in res.trajectory:
                rows.append(",".join([str(s.iteration)] + [f"{x:.10g}" for x in (
                    s.objective, s.trial_objective, s.radius, s.predicted, s.actual, s.ratio)]
                    + [str(bool(s.accepted)).lower(), " ".join(f"{x:.4f}" for x in s.w)]))
            (out / "trajectory.csv").write_text("\n".join(rows) + "\n")
            rows = ["order,stage,lesions,objective"]
            rows += [f"{j},{c.stage},{' '.join(map(str, c.indices))},{c.objective:.10g}"
                     for j, c in enumerate(res.candidates)]
            (out / "candidates.csv").write_text("\n".join(rows) + "\n")
            if exh is not None:
                rows = ["lesions,objective"] + [f"{' '.join(map(str, c.indices))},{c.objective:.10g}"
                                                for c in exh.candidates]
                (out / "exhaustive.csv").write_text("\n".join(rows) + "\n")
            _figure(out / "selection.png", res, exh)
    if args.json:
        print_json(summary)
    else:
        print(f"chosen lesions {list(res.indices)} "
              f"({', '.join(c['type'] + ' ' + str(c['vessel']) for c in chosen)}): "
              f"J = {res.objective:.6g}; {res.n_objective_evals} simulations + "
              f"{res.n_gradient_evals} gradients = {res.simulation_equivalents:g} "
              f"simulation equivalents of C({n},{args.k}) = {total}")
        if exh is not None or args.exhaustive_results:
            print(f"exhaustive optimum {summary['exhaustive_indices']} "
                  f"J = {summary['exhaustive_objective']:.6g}; "
                  f"rank of the selection {summary['rank']} of {summary['exhaustive_simulations']}")
    return 0


def _ranking(objectives, selected: float, best_indices, best_objective: float,
             n_simulations: int, simulation_equivalents: float) -> dict:
    """Rank (1 + subsets strictly better; NaN never better), gap and simulations saved."""
    tol = 1e-12 * max(1.0, abs(selected))
    return {
        "exhaustive_indices": [int(x) for x in best_indices],
        "exhaustive_objective": float(best_objective),
        "rank": int(np.sum(np.asarray(objectives) < selected - tol)) + 1,
        "objective_gap": selected - float(best_objective),
        "exhaustive_simulations": n_simulations,
        "simulations_saved": n_simulations - simulation_equivalents,
        "fraction_of_exhaustive": simulation_equivalents / n_simulations,
    }  # fmt: skip


def comparison(res, exh) -> dict:
    """Rank of a selection among all subsets, gap to the optimum and simulations saved."""
    vals = np.array([c.objective for c in exh.candidates])
    return _ranking(vals, res.objective, exh.indices, exh.objective, exh.n_objective_evals,
                    res.simulation_equivalents)


def comparison_with_results(
    indices, simulation_equivalents: float, weights: dict[str, float], m0: dict[str, float],
    path,
) -> dict:
    """Rank of a selection among the rows of a `cte-jax bpa` results file.

    Each row's objective is J = Σ_c a_c m_c / m_c(0) from its metric columns, with this
    selection's untreated metrics m_c(0); failed rows are not ranked. The rank counts
    the rows strictly better than the row of the selected lesion set.

    Raises:
        ValueError: for an unreadable file, a missing metric or lesion column, or a
            file without the selected lesion set.
    """
    from ..treatment.search import SearchError, read_results_csv

    try:
        tab = read_results_csv(path)
    except SearchError as exc:
        raise ValueError(str(exc)) from None
    k = len(indices)
    cols = [f"lesion_{j + 1}" for j in range(k)]
    missing = [c for c in cols + list(weights) if c not in tab]
    if missing or f"lesion_{k + 1}" in tab:
        raise ValueError(f"{path}: not a results file of {k}-lesion treatments with the "
                         f"objective's metrics (missing {missing or 'nothing'}; "
                         f"lesion_{k + 1} present: {f'lesion_{k + 1}' in tab})")
    les = np.sort(np.stack([tab[c] for c in cols], axis=1), axis=1)
    J = sum(a * tab[c] / m0[c] for c, a in weights.items())
    J = np.where(tab["ok"] & np.isfinite(J), J, np.nan)
    hit = np.flatnonzero(np.all(les == np.sort(np.asarray(indices)), axis=1))
    if hit.size == 0:
        raise ValueError(f"{path}: no row treats lesions {sorted(indices)}")
    j_sel = float(J[hit[0]])
    if not np.isfinite(j_sel):
        raise ValueError(f"{path}: the row of lesions {sorted(indices)} failed")
    best = int(np.nanargmin(J))
    out = {"exhaustive_source": str(path), "selected_objective_in_results": j_sel}
    out.update(_ranking(J, j_sel, les[best], J[best], int(np.sum(np.isfinite(J))),
                        simulation_equivalents))
    return out


def _figure(path, res, exh) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    vals = [c.objective for c in res.candidates]
    ax[0].plot(np.arange(len(vals)), vals, "o", color="k", ms=4, label="0/1 candidates")
    ax[0].plot(np.arange(len(vals)), np.minimum.accumulate(vals) if vals else [], "-", color="C3",
               label="best so far")
    if res.trajectory:
        ax[0].plot([-1] * len(res.trajectory), [s.objective for s in res.trajectory], "s",
                   color="C0", ms=4, label="relaxed iterates")
    ax[0].set_xlabel("candidate (order simulated)")
    ax[0].set_ylabel("J")
    ax[0].legend()
    if exh is not None:
        v = np.sort([c.objective for c in exh.candidates])
        ax[1].plot(np.arange(1, v.size + 1), v, color="k")
        ax[1].axhline(res.objective, color="C3", ls="--", label="selected")
        ax[1].set_xscale("log")
        ax[1].set_xlabel("rank among all subsets")
        ax[1].set_ylabel("J")
        ax[1].legend()
    else:
        ax[1].bar(np.arange(res.w.size), res.w_relaxed if res.w_relaxed is not None else res.w,
                  color="0.6", label="relaxed w")
        ax[1].plot(np.arange(res.w.size), res.w, "k^", label="selected")
        ax[1].set_xlabel("lesion")
        ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
