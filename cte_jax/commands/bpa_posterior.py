"""`cte-jax bpa --posterior DRAWS`: the BPA ranking under parameter uncertainty.

The candidate treatments (all k-subsets, `--combos FILE`, or `--top K` of a previous
nominal search `--from DIR`) are evaluated under S posterior draws
([`cte_jax.treatment.uncertain`][cte_jax.treatment.uncertain]): one batched,
resumable search of the S × C (draw, treatment) members, each warm-started from its
draw's untreated periodic state. Writes into `--out`:

- `uncertain_ranking.csv`: per candidate P(best), P(top 3), the failed count and the
  median / 5 % / 95 % of post-treatment mPAP, R_MPA, KL and each treated lesion's FFR;
- `posterior_results.csv`: one row per (draw, treatment) member (ok, status, metrics);
- `chunks/`, `search.json`: the resumable search state;
- `summary.json`: draws, criterion, failures, the top candidates, times;
- `figures/uncertain_ranking.png`: the top 20 candidates, median mPAP with 90 % bars,
  P(best) annotated.

A run interrupted and started again with the same arguments continues with the
chunks not yet written (like `cte-jax bpa`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from ._common import CommandError, anderson_depth, positive_int, print_json, to_jsonable
from ._output import check_out, claim_resumable_dir, read_marker, write_marker
from ._progress import Progress

NAME = "bpa"
ENTRIES = ("chunks", "search.json", "search_rows.csv", "posterior_results.csv",
           "uncertain_ranking.csv", "summary.json", "figures")  # fmt: skip
"""Everything `cte-jax bpa --posterior` may write into `--out` (besides the marker)."""

POSTERIOR_ONLY = ("draws", "seed", "rank_by", "top", "from_dir")


def add_posterior_arguments(p: argparse.ArgumentParser) -> None:
    """Register the `--posterior` options of `cte-jax bpa`."""
    from ..treatment.uncertain import RANK_BY

    g = p.add_argument_group("ranking under posterior uncertainty (with --posterior)")
    g.add_argument("--posterior", metavar="DRAWS",
                   help="posterior draws (draws.npz or draws.csv of cte-jax infer, or a CSV of "
                   "named parameter columns): rank the treatments under S draws instead of "
                   "the nominal parameters")
    g.add_argument("--draws", type=positive_int, default=None, metavar="S",
                   help="draws used, evenly thinned from the file with a seeded offset "
                   "(default 32; all when the file has fewer)")
    g.add_argument("--seed", type=int, default=None, help="seed of the thinning (default 0)")
    g.add_argument("--rank-by", choices=RANK_BY, default=None,
                   help="ranking criterion per draw: post-treatment mpap (default), r_mpa, kl, "
                   "or score (bpa's weighted score vs the draw's untreated case)")
    g.add_argument("--top", type=positive_int, default=None, metavar="K",
                   help="candidates: the K best of a nominal search (--from DIR) by the "
                   "criterion, instead of all k-subsets")
    g.add_argument("--from", dest="from_dir", metavar="DIR", default=None,
                   help="a finished nominal `cte-jax bpa` output directory (with --top)")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _candidates(args, n: int) -> np.ndarray:
    """Candidate treatments [C, k] (cheap: files only)."""
    from ..treatment import ComboError, lesion_combinations, read_combos_csv
    from ..treatment.search import SearchError, read_results_csv

    if args.top is not None or args.from_dir is not None:
        if args.top is None or args.from_dir is None:
            raise CommandError("--top K and --from DIR go together")
        if args.combos:
            raise CommandError("give --combos or --top/--from, not both")
        d = Path(args.from_dir)
        f = d / "bpa_results.csv"
        if not f.is_file():
            raise CommandError(f"--from {d}: no bpa_results.csv (a finished nominal bpa run)")
        try:
            res = read_results_csv(f)
        except SearchError as exc:
            raise CommandError(str(exc)) from None
        les = sorted((c for c in res if c.startswith("lesion_")), key=lambda c: int(c[7:]))
        if not les:
            raise CommandError(f"{f}: no lesion columns")
        combos = np.stack([res[c] for c in les], axis=1)
        if combos.max() >= n:
            raise CommandError(f"{f}: lesion index {int(combos.max())} out of range for "
                               f"{n} lesions (another case?)")
        ok = np.asarray(res["ok"], dtype=bool)
        crit = args.rank_by or "mpap"
        if crit == "score":
            rk = d / "ranking.csv"
            if not rk.is_file():
                raise CommandError(f"--from {d}: no ranking.csv for --rank-by score")
            import csv

            with open(rk, newline="") as fh:  # best first; infeasible rows have no rank
                order = [int(r["treatment"]) for r in csv.DictReader(fh) if r.get("rank")]
        else:
            col = f"{crit}" if crit in res else None
            if col is None:
                raise CommandError(f"{f}: no {crit} column for --rank-by {crit}")
            v = np.where(ok & np.isfinite(res[col]), res[col], np.inf)
            order = [int(i) for i in np.lexsort((np.arange(len(v)), v)) if np.isfinite(v[i])]
        if not order:
            raise CommandError(f"{f}: no successful treatment to take the top {args.top} of")
        return combos[order[: args.top]]
    if not 1 <= args.k <= n:
        raise CommandError(f"--k must lie in [1, {n}] for {n} lesions, got {args.k}")
    if args.combos:
        try:
            return read_combos_csv(args.combos, n, args.k)
        except (ComboError, ValueError, OSError) as exc:
            raise CommandError(str(exc)) from None
    return lesion_combinations(n, args.k)


def _check_out(args, planned: dict):
    from ..treatment.search import resumable

    out = Path(args.out)
    diff = resumable(out, planned) if out.is_dir() else None

    def same(marker: dict) -> bool:
        return (marker.get("command") == NAME and diff == [] and not args.no_resume
                and "uncertain_ranking.csv" in marker.get("entries", []))  # fmt: skip

    try:
        return check_out(out, overwrite=args.overwrite, allow_run=same)
    except CommandError:
        marker = read_marker(out) if out.is_dir() else None
        if marker is None or args.overwrite or marker.get("command") != NAME:
            raise
        if args.no_resume:
            raise CommandError(f"--out {args.out}: --no-resume would discard the search there; "
                               "add --overwrite") from None
        what = f"differs in {', '.join(diff)}" if diff else "its search.json is unreadable"
        raise CommandError(f"--out {args.out}: holds a different bpa search ({what}); pass "
                           "--overwrite to replace it or name another directory") from None


def run(args: argparse.Namespace) -> int:
    """Execute `cte-jax bpa --posterior` (called by `cte_jax.commands.bpa.run`)."""
    from ..scenarios import build_case
    from ..treatment import combination_weights
    from ..treatment import uncertain as U
    from ._common import resolve_steps, scenario_cfl_model
    from .bpa import _settings, _use_cpu_devices, _write_atomic, default_chunk
    from .sweep import _base

    t_start = time.perf_counter()
    if args.scheduler is not None or args.compile_cache is not None:
        raise CommandError("--posterior runs in this process; --scheduler is not supported")
    if args.chunk is not None and args.chunk < 1:
        raise CommandError(f"--chunk must be ≥ 1, got {args.chunk}")
    _use_cpu_devices(args.cpu_devices)  # before the first JAX operation
    post = Path(args.posterior)
    try:
        draws_all = U.read_draws(post)
    except U.DrawsError as exc:
        raise CommandError(f"--posterior {exc}") from None
    seed = 0 if args.seed is None else args.seed
    rank_by = args.rank_by or "mpap"
    base, lesions, inflow, conv = _base(args)
    n = len(lesions)
    try:
        case0 = build_case(base, args.scenario, lesions)
        U.check_draws(draws_all, case0)
    except U.DrawsError as exc:
        raise CommandError(f"--posterior {exc}") from None
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if rank_by == "kl" and not _has_tissue(args, base):
        raise CommandError("--rank-by kl needs lung tissue and 3D geometry (KL is not computed "
                           "for this network)")
    combos = _candidates(args, n)
    weights = combination_weights(combos, n)
    draws = U.thin_draws(draws_all, args.draws or 32, seed)
    s_n, c_n = len(draws), len(combos)
    import jax

    if args.chunk is None:
        args.chunk = default_chunk(jax.devices())
    steps = resolve_steps(args, inflow.period, conv,
                          scenario_cfl_model(args.scenario, base, lesions, inflow, conv), NAME)
    from ..treatment.search import planned_manifest

    settings_doc = {**_settings(args, steps, conv), "posterior": str(post.resolve()),
                    "posterior_sha256": _sha256(post), "draws": s_n, "seed": seed}  # fmt: skip
    rows = U.draw_rows(weights, s_n)
    target = _check_out(args, planned_manifest(rows, chunk_size=args.chunk,
                                               n_devices=len(jax.devices()),
                                               settings=settings_doc))  # fmt: skip
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario}, {n} lesions, {c_n} treatments × {s_n} "
               f"draws of {post.name} ({len(draws_all)} in the file) = {s_n * c_n} "
               "simulations; the nominal model …")
    from ..case_model import scenario
    from ..solver import SolverSettings, Status
    from ..treatment import bpa

    try:
        cm = scenario(args.scenario, base, lesions, inflow=inflow, steps_per_period=steps,
                      convention=conv, outlet_kind="fast")
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    count = prog.counter(s_n, "draw models (case, trees, plan)")
    count(0)
    plans: list = []
    seen: dict[bytes, int] = {}  # a repeated draw (an MCMC chain that stayed) is built once
    try:
        for s in range(s_n):
            key = np.ascontiguousarray(draws.theta[s]).tobytes()
            if key in seen:
                plans.append(plans[seen[key]])
            else:
                seen[key] = s
                vals = dict(zip(draws.names, (float(x) for x in draws.theta[s]), strict=True))
                try:
                    plan = bpa.make_plan(U.draw_case_model(cm, vals),
                                         outlet_mode=args.outlet_mode)
                    if plans and jax.tree.structure(plan) != jax.tree.structure(plans[0]):
                        raise ValueError("its model has another static structure than draw "
                                         "0's (grid, pole counts, lesion sites)")
                except ValueError as exc:
                    raise CommandError(f"draw {s} (chain {draws.chain[s]}, draw "
                                       f"{draws.draw[s]}): {exc}") from None
                plans.append(plan)
            count(s + 1)
    finally:
        count.close()
    depth = anderson_depth(args, conv)
    conv_settings = SolverSettings(steps_per_period=steps, max_periods=args.pre_max_periods,
                                   anderson=depth)
    geo, lungs = _tissue(args, base)
    perfusion = None
    if lungs is not None:
        prog.line("setup: the normotensive run for the perfusion (KL) baseline (one for "
                  "every draw: no case-d parameter enters it) …")
        perfusion, normo = bpa.normotensive_baseline(cm, lungs, base_network=geo,
                                                     settings=conv_settings)
        if int(normo.status) != 0:
            raise CommandError(f"the normotensive baseline run failed (status "
                               f"{Status(int(normo.status)).name}); try a smaller --dt")
    prog.line(f"setup: the untreated case of each draw to its periodic state (at most "
              f"{args.pre_max_periods} periods) …")
    count = prog.counter(s_n, "untreated runs")
    count(0)
    try:
        states, baselines, pre_status = U.pre_treatment_states(
            plans, conv_settings, perfusion=perfusion, on_draw=lambda i, _n: count(i))
    finally:
        count.close()
    good = pre_status == 0
    if not good.any():
        raise CommandError(f"the untreated run failed in every draw (status "
                           f"{Status(int(pre_status[0])).name}); try a smaller --dt")
    for s in np.flatnonzero(~good):
        print(f"cte-jax bpa: warning: draw {s} (chain {draws.chain[s]}, draw {draws.draw[s]}): "
              f"the untreated run failed (status {Status(int(pre_status[s])).name}); the draw "
              "is left out of the ranking", file=sys.stderr)
    if args.fixed_periods is not None:
        settings = SolverSettings(steps_per_period=steps, fixed_periods=args.fixed_periods)
    else:
        settings = SolverSettings(steps_per_period=steps, max_periods=args.max_periods,
                                  anderson=depth)
    try:
        plan_stack, state_stack = U.DrawStack.build(plans), U.DrawStack.build(states)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    fn = U.make_draw_metrics(plan_stack, state_stack, settings, n_lesions=n,
                             perfusion=perfusion)
    t_setup = time.perf_counter() - t_start
    out = claim_resumable_dir(target, NAME, ENTRIES)
    prog.stage("search", f"search: {s_n * c_n} (draw, treatment) members in chunks of "
               f"{args.chunk} (results in {out}/chunks, resumable); compiling one chunk …")
    counter = prog.counter(s_n * c_n, "members")
    try:
        res = U.run_draw_search(
            fn, weights, combos, s_n, chunk_size=args.chunk, out_dir=out,
            resume=target.resume, settings=settings_doc, on_chunk=counter,
            draw_labels={"chain": draws.chain, "chain_draw": draws.draw},
        )  # fmt: skip
    finally:
        counter.close()
    prog.stage("ranking", "ranking over the draws and the figure …")
    ok = res.ok[good]
    metrics = {k: v[good] for k, v in res.metrics.items()}
    rk = U.rank_over_draws(metrics, ok, [b for b, g in zip(baselines, good) if g], combos,
                           rank_by=rank_by)  # fmt: skip
    U.write_uncertain_csv(out / "uncertain_ranking.csv", rk)
    summary = _summary(args, rk, draws, draws_all, good, pre_status, baselines, res, combos,
                       lesions, base, post, seed, rank_by, perfusion, settings, t_setup,
                       steps, conv)  # fmt: skip
    if not args.no_figures:
        _figure(out, rk, [b for b, g in zip(baselines, good) if g])
    summary["total_s"] = time.perf_counter() - t_start
    _write_atomic(out / "summary.json", json.dumps(to_jsonable(summary), indent=1))
    write_marker(out, NAME, entries=ENTRIES, complete=True)
    if args.json:
        print_json(summary)
    else:
        top = summary["top"][0] if summary["top"] else None
        msg = (f"{c_n} treatments × {int(good.sum())} draws, {int((~res.ok[good]).sum())} "
               f"members failed; total {summary['total_s']:.1f} s; ")
        if top is not None:
            msg += (f"most often best by {rank_by}: lesions {top['lesions']} (P(best) "
                    f"{top['p_best']:.2f}, P(top 3) {top['p_top3']:.2f})")
        print(msg)
    return 0


def _has_tissue(args, base) -> bool:
    from .bpa import _tissue

    return _tissue(args, base)[1] is not None


def _tissue(args, base):
    from .bpa import _tissue as tissue

    return tissue(args, base)


def _summary(args, rk, draws, draws_all, good, pre_status, baselines, res, combos, lesions,
             base, post, seed, rank_by, perfusion, settings, t_setup, steps, conv) -> dict:
    from ._rundir import status_name

    def entry(c: int) -> dict:
        row = {"treatment": int(c), "lesions": [int(x) for x in combos[c]],
               "vessels": [base.topology.labels[lesions[int(x)].vessel] for x in combos[c]],
               "p_best": float(rk.p_best[c]), "p_top3": float(rk.p_top3[c]),
               "n_failed": int(rk.n_failed[c])}  # fmt: skip
        for m, q in rk.quantiles.items():
            row[m] = {"median": float(q[c, 1]), "q05": float(q[c, 0]), "q95": float(q[c, 2])}
        return row

    b_mpap = np.array([float(b["mpap"]) for b, g in zip(baselines, good) if g])
    return {
        "scenario": args.scenario, "convention": conv, "steps_per_period": steps,
        "n_lesions": len(lesions), "k": int(combos.shape[1]), "n_treatments": len(combos),
        "candidates": ("top" if args.top else "combos" if args.combos else "all"),
        "posterior": {"file": str(post), "names": list(draws.names),
                      "n_in_file": len(draws_all), "n_used": len(draws), "seed": seed,
                      "chain": draws.chain.tolist(), "draw": draws.draw.tolist()},
        "rank_by": rank_by, "criterion_note": "P(best), P(top 3): fraction of the ranked draws",
        "n_draws_ranked": int(good.sum()),
        "draws_failed": [{"draw": int(s), "status": status_name(int(pre_status[s]))}
                         for s in np.flatnonzero(~good)],
        "n_members": int(res.ok.size), "n_members_failed": int((~res.ok[good]).sum()),
        "untreated_mpap": {"median": float(np.median(b_mpap)),
                           "q05": float(np.quantile(b_mpap, 0.05)),
                           "q95": float(np.quantile(b_mpap, 0.95))},
        "solver": {"max_periods": settings.max_periods, "fixed_periods": settings.fixed_periods,
                   "warm_start": "each draw's untreated periodic state"},
        "top": [entry(int(c)) for c in rk.order[:10]],
        "search": res.stats, "setup_s": t_setup,
        "per_member_s": res.stats.get("run_s", 0.0) / max(res.stats.get("chunks_computed", 0)
                                                          * res.stats.get("chunk_size", 1), 1),
        "kl_note": None if perfusion is not None else
        "no lung tissue / 3D geometry for this network: KL not computed",
    }  # fmt: skip


def _figure(out: Path, rk, baselines) -> None:
    """figures/uncertain_ranking.png: the top 20, median mPAP with 90 % bars, P(best)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._output import atomic_subdir

    top = [int(c) for c in rk.order[:20]]
    q = rk.quantiles["mpap"][top]
    y = np.arange(len(top))[::-1]
    with atomic_subdir(out / "figures") as fig_dir:
        fig, ax = plt.subplots(figsize=(7, 0.35 * len(top) + 1.5))
        ax.errorbar(q[:, 1], y, xerr=[q[:, 1] - q[:, 0], q[:, 2] - q[:, 1]], fmt="o",
                    color="k", ecolor="0.5", capsize=3)  # fmt: skip
        b = np.array([float(x["mpap"]) for x in baselines])
        if b.size:
            ax.axvspan(np.quantile(b, 0.05), np.quantile(b, 0.95), color="red", alpha=0.12,
                       label="untreated, 90 % interval")  # fmt: skip
        for yi, c, row in zip(y, top, q, strict=True):
            ax.annotate(f"P(best) {rk.p_best[c]:.2f}", (row[2], yi), xytext=(6, -3),
                        textcoords="offset points", fontsize=8)  # fmt: skip
        ax.set_yticks(y, [" ".join(str(int(i)) for i in rk.treatments[c]) for c in top])
        ax.set_ylabel("treated lesions")
        ax.set_xlabel("post-treatment mPAP (mmHg): median and 90 % interval over the draws")
        ax.set_title(f"BPA ranking over {rk.n_draws} posterior draws (by {rk.rank_by})")
        if b.size:
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(fig_dir / "uncertain_ranking.png", dpi=100)
        plt.close(fig)
