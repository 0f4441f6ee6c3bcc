"""`cte-jax bpa`: the virtual BPA search (paper "BPA therapy", Fig. 9).

Every k-subset of the scenario's lesions (C(20, 3) = 1140 for case d), or a given
list, is treated ([`cte_jax.treatment.bpa`][cte_jax.treatment.bpa]) and simulated as
batched, once-compiled chunks warm-started from the pre-treatment periodic state
([`run_search`][cte_jax.treatment.search.run_search]: resumable, atomic chunk files,
progress bar). Writes into `--out`:

- `bpa_results.csv`: one row per treatment (lesion indices, ok, status, metrics);
- `chunks/`, `search.json`: the resumable search state;
- `ranking.csv`: deltas vs case d, Pareto rank, weighted score;
- `summary.json`: baseline, best treatment per criterion and by score, the Pareto
  set, times (total, per treatment);
- `figures/` (Fig. 9 style, for the best treatment by score): `lesions.png` (treated
  lesions red, untreated cyan), `perfusion.png` (pre/post maps and PDFs with the
  normotensive one), `mpa_pressure.png`, `wia.png` (MPA/LPA/RPA, pre solid, post dotted).
  The post-treatment run is the search's own computation of that treatment
  (`treatment_solution`), checked against its row (`summary.json` `figures`,
  `figures_note`); if it failed it is not drawn, and the figures say so.

A search interrupted (Ctrl-C, a crash) and started again with the same arguments
continues with the chunks not yet written.

With `--scheduler local:N` (N worker processes on this machine) or `--scheduler
ADDRESS` (a running Dask scheduler) each chunk is a Dask task
([`cte_jax.treatment.cluster`][cte_jax.treatment.cluster]); this process still does
the setup, writes every chunk file and the results, so resume and the files are those
of the in-process search. The workers share JAX's compilation cache (`--compile-cache`,
default `OUT/.jax-cache`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..conventions import CONVENTIONS
from ._common import (
    CommandError,
    add_anderson_argument,
    add_dt_argument,
    anderson_depth,
    deprecated,
    positive_int,
    print_json,
    resolve_steps,
    scenario_cfl_model,
    to_jsonable,
)
from ._output import add_out_argument, check_out, claim_resumable_dir, read_marker, write_marker
from ._progress import Progress, add_quiet_argument

NAME = "bpa"
HELP = ("virtual balloon pulmonary angioplasty: rank all k-lesion treatments of a CTEPH "
        "case (a-d, default d)")
EXAMPLE = "cte-jax bpa --scenario d --k 3 --periods 2 --out bpa_d/"
RESUMABLE = True
"""An interrupted search continues from its chunk files when rerun."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("--scenario", choices=("a", "b", "c", "d"), default="d",
                   help="untreated scenario (default d, as the paper)")
    p.add_argument("--network", metavar="DIR",
                   help="reference (normotensive) case directory (default: the built-in network)")
    p.add_argument("--inflow", metavar="FILE", help="inflow (required with --network)")
    p.add_argument("--lesions", metavar="FILE",
                   help="lesion CSV; default: the built-in lesions or lesions.csv next to --network")
    p.add_argument("--k", type=positive_int, default=3, help="lesions treated per treatment (default 3)")
    p.add_argument("--combos", metavar="FILE",
                   help="CSV of treatments (0-based lesion indices per row) instead of all k-subsets")
    p.add_argument("--chunk", type=positive_int, default=None,
                   help="treatments per batched chunk (default: one per device on the CPU — "
                   "XLA's CPU kernels gain nothing from a wider batch, measured 15 %% faster "
                   "than 4 per device — and 8 per device on an accelerator)")
    p.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                   help="split the CPU into N JAX devices and shard each chunk over them "
                   "(default 0: one per core; 1: a single device). Ignored on GPU/TPU")
    add_dt_argument(p)
    p.add_argument("--max-periods", type=positive_int, default=10,
                   help="cap of each treatment's warm-started convergence loop (default 10)")
    p.add_argument("--pre-max-periods", type=positive_int, default=20,
                   help="cap of the untreated (pre-treatment) run's convergence loop (default 20)")
    p.add_argument("--periods", dest="fixed_periods", type=positive_int, default=None,
                   metavar="P",
                   help="run exactly P warm-started periods per treatment instead of the "
                   "convergence loop (the vocabulary of every command: --periods fixed, "
                   "--max-periods converge)")
    p.add_argument("--fixed-periods", dest="fixed_periods", metavar="P",
                   type=deprecated(positive_int, "--fixed-periods", "--periods"),
                   help=argparse.SUPPRESS)
    p.add_argument("--convention", choices=sorted(CONVENTIONS), default=None,
                   help="model convention (default: colebank2021 for a reference "
                   "directory, consistent otherwise)")
    p.add_argument("--outlet-mode", choices=("interpolate", "recompute"), default="interpolate",
                   help="treated outlet trees: interpolated fits or recomputed in the batch")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-resume", action="store_true",
                   help="start the search over (an existing run also needs --overwrite)")
    p.add_argument("--scheduler", metavar="local:N|ADDRESS", default=None,
                   help="run each chunk as a task on a Dask cluster: local:N starts N worker "
                   "processes on this machine (one thread each), an address "
                   "(tcp://host:8786) uses a running scheduler whose workers import this "
                   "cte_jax; default: in this process. Needs pip install 'cte_jax[cluster]'")
    p.add_argument("--pin-workers", action="store_true",
                   help="with --scheduler local:N: run each worker on its own cores (measured "
                   "1.7x faster per member on 2 cores; pinned workers compile for their cores "
                   "and agree with the in-process search to round-off, ~1e-13, not bit for bit)")
    p.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="with --scheduler: JAX's persistent compilation cache shared by the "
                   "workers, so a new or restarted worker does not compile again (default "
                   "OUT/.jax-cache; on a cluster a directory every node sees)")
    add_out_argument(p, required=True,
                     help="output directory; rerunning the same search there resumes it")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_anderson_argument(p)
    add_quiet_argument(p)
    from .bpa_posterior import add_posterior_arguments

    add_posterior_arguments(p)


def default_chunk(devices) -> int:
    """Treatments per chunk when `--chunk` is not given: one per device on the CPU, 8 per
    device on an accelerator.

    On the CPU a vmapped batch gains nothing per member (XLA runs the small kernels
    of one member at full speed already; wider batches also run every lesion Newton
    loop until its slowest member converges): reference network, case d, two CPU
    devices, 1.53 / 1.69 / 1.80 s per treatment with 1 / 2 / 4 per device.
    """
    devices = list(devices)
    return len(devices) * (1 if devices[0].platform == "cpu" else 8)


def _use_cpu_devices(n: int) -> int:
    """Ask JAX for `n` CPU devices (0: one per core) before its backend starts.

    XLA runs one simulation's small kernels on one thread, so on a multi-core CPU
    the batch only uses every core when it is sharded over several host devices
    (measured on 2 cores: 2.2–2.7× the throughput of one device). This must happen
    before the first JAX operation; when the backend is already running (the command
    called from Python), the devices it has are used and a note is printed.
    """
    import sys

    import jax

    if n < 0:
        raise CommandError(f"--cpu-devices must be ≥ 0, got {n}")
    want = n or (os.cpu_count() or 1)
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError:
        have = len(jax.devices("cpu"))
        if n and have != want:
            print(f"note: JAX is already running with {have} CPU device(s); --cpu-devices "
                  f"{n} needs a fresh process", file=sys.stderr)
    return want


ENTRIES = ("chunks", "search.json", "bpa_results.csv", "ranking.csv", "summary.json", "figures",
           ".jax-cache")
"""Everything `cte-jax bpa` may write into its `--out` directory (besides the marker)."""


def _settings(args: argparse.Namespace, steps: int, conv: str) -> dict:
    """What besides the treatments determines a search's results (kept in search.json)."""

    def where(f):
        return None if f is None else str(Path(f).resolve())

    return {
        "scenario": args.scenario, "network": where(args.network), "inflow": where(args.inflow),
        "lesions": where(args.lesions), "convention": conv, "steps_per_period": int(steps),
        "max_periods": args.max_periods, "pre_max_periods": args.pre_max_periods,
        "fixed_periods": args.fixed_periods, "outlet_mode": args.outlet_mode,
        # recorded only when on, so that searches written before it existed resume
        **({"anderson": depth} if (depth := anderson_depth(args, conv)) else {}),
    }  # fmt: skip


def _check_out(args: argparse.Namespace, planned: dict):
    """The `--out` rule for a resumable search: the same search resumes, another needs
    `--overwrite`, anything not a cte-jax run is refused (before any model is built)."""
    from ..treatment.search import resumable

    out = Path(args.out)
    diff = resumable(out, planned) if out.is_dir() else None

    def same(marker: dict) -> bool:
        return marker.get("command") == NAME and diff == [] and not args.no_resume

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


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _tissue(args, base):
    """(base network with 3D geometry or None, lung points cm or None)."""
    if args.network is None:
        if base.distal is None:
            return None, None
        from ..default_case import default_lung_points

        return base, default_lung_points()
    from ..io import attach_centerlines, read_centerlines, read_lung_points
    from ._rundir import _near

    path = Path(args.network)
    cl, lp = _near(path, "centerlines.csv"), _near(path, "lung_points.csv")
    if cl is None or lp is None:
        return None, None
    return attach_centerlines(base, read_centerlines(cl)), read_lung_points(lp)


def run(args: argparse.Namespace) -> int:
    """Execute the command (in this process, or its chunks on a Dask cluster)."""
    from . import bpa_posterior

    if getattr(args, "posterior", None) is not None:
        return bpa_posterior.run(args)
    given = [o for o in bpa_posterior.POSTERIOR_ONLY if getattr(args, o, None) is not None]
    if given:
        opt = "--" + given[0].replace("from_dir", "from").replace("_", "-")
        raise CommandError(f"{opt} is an option of the ranking under uncertainty; it needs "
                           "--posterior DRAWS")
    if args.scheduler is None:
        if args.compile_cache is not None:
            raise CommandError("--compile-cache is for the workers of --scheduler")
        return _run(args, None)
    from ..treatment import cluster

    try:
        cluster.parse_scheduler(args.scheduler)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if args.cpu_devices < 0:
        raise CommandError(f"--cpu-devices must be ≥ 0, got {args.cpu_devices}")
    try:
        opened = cluster.open_client(args.scheduler)
        client = opened.__enter__()
    except ImportError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"--scheduler {args.scheduler}: {exc}") from None
    with contextlib.ExitStack() as stack:
        stack.push(opened.__exit__)
        # a worker is one thread: one JAX CPU device unless --cpu-devices says otherwise
        # (local:N: each worker pinned to its own cores, cluster.local_setup)
        setup = cluster.local_setup(args.scheduler, cpu_devices=args.cpu_devices or 1,
                                    pin=args.pin_workers)
        return _run(args, cluster.DaskChunks(client, setup))


def _run(args: argparse.Namespace, executor) -> int:
    import jax
    import jax.numpy as jnp

    from ..case_model import scenario
    from ..solver import SolverSettings, Status
    from ..treatment import (
        ComboError,
        bpa,
        combination_weights,
        lesion_combinations,
        rank_treatments,
        read_combos_csv,
        run_search,
        write_ranking_csv,
    )
    from .sweep import _base

    if args.chunk is not None and args.chunk < 1:
        raise CommandError(f"--chunk must be ≥ 1, got {args.chunk}")
    _use_cpu_devices(args.cpu_devices)
    if args.chunk is None and executor is None:
        import jax

        args.chunk = default_chunk(jax.devices())
    elif args.chunk is None:  # the workers' devices
        args.chunk = executor.n_devices * (1 if executor.platform == "cpu" else 8)
    n_devices = len(jax.devices()) if executor is None else executor.n_devices
    t_start = time.perf_counter()
    base, lesions, inflow, conv = _base(args)
    n = len(lesions)
    if not 1 <= args.k <= n:
        raise CommandError(f"--k must lie in [1, {n}] for {n} lesions, got {args.k}")
    if args.combos:
        try:
            combos = read_combos_csv(args.combos, n, args.k)
        except (ComboError, ValueError, OSError) as exc:
            raise CommandError(str(exc)) from None
    else:
        combos = lesion_combinations(n, args.k)
    weights = combination_weights(combos, n)
    steps = resolve_steps(args, inflow.period, conv,
                          scenario_cfl_model(args.scenario, base, lesions, inflow, conv), NAME)
    from ..treatment.search import planned_manifest

    search_settings = _settings(args, steps, conv)
    target = _check_out(args, planned_manifest(weights, chunk_size=args.chunk,
                                               n_devices=n_devices,
                                               settings=search_settings))
    prog = Progress(NAME, quiet=args.quiet)
    prog.stage("setup", f"setup: case {args.scenario} with {n} lesions, {len(combos)} "
               "treatments; building the model and fitting its outlet trees …")
    try:
        cm = scenario(args.scenario, base, lesions, inflow=inflow, steps_per_period=steps,
                      convention=conv, outlet_kind="fast")
        plan = bpa.make_plan(cm, outlet_mode=args.outlet_mode)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    depth = anderson_depth(args, conv)
    conv_settings = SolverSettings(steps_per_period=steps, max_periods=args.pre_max_periods,
                                   anderson=depth)
    prog.line(f"setup: the untreated case {args.scenario} to its periodic state (at most "
              f"{args.pre_max_periods} periods) …")
    try:
        pre = bpa.pre_treatment_state(plan, conv_settings)
    except ValueError as exc:
        raise CommandError(f"case {args.scenario}: {exc}") from None
    if int(pre.status) != 0:
        raise CommandError(f"the untreated case {args.scenario} failed (status "
                           f"{Status(int(pre.status)).name}); try a smaller --dt")
    geo, lungs = _tissue(args, base)
    perfusion, normo = None, None
    if lungs is not None:
        prog.line("setup: the normotensive run for the perfusion (KL) baseline …")
        perfusion, normo = bpa.normotensive_baseline(cm, lungs, base_network=geo,
                                                     settings=conv_settings)
        if int(normo.status) != 0:  # its PDF is every treatment's KL reference
            raise CommandError(f"the normotensive baseline run failed (status "
                               f"{Status(int(normo.status)).name}); try a smaller --dt")
    baseline = {k: np.asarray(v) for k, v in
                bpa.solution_metrics(plan, plan.model, pre, perfusion=perfusion).items()}
    if args.fixed_periods is not None:
        settings = SolverSettings(steps_per_period=steps, fixed_periods=args.fixed_periods)
    else:
        settings = SolverSettings(steps_per_period=steps, max_periods=args.max_periods,
                                  anderson=depth)
    fn = bpa.make_batch_metrics(plan, settings, initial=pre.final_state, perfusion=perfusion)
    t_setup = time.perf_counter() - t_start
    out = claim_resumable_dir(target, NAME, ENTRIES)
    if executor is None:
        prog.stage("search", f"search: compiling one chunk of {args.chunk}, then every chunk "
                   f"(results in {out}/chunks, resumable) …")
    else:
        _prepare_workers(args, executor, out, plan, settings, pre, perfusion)
        prog.stage("search", f"search: chunks of {args.chunk} as tasks on {args.scheduler} "
                   f"(results in {out}/chunks, resumable; compilation cache "
                   f"{executor.setup.compile_cache}) …")
    counter = prog.counter(len(combos), "treatments")
    try:
        res = run_search(fn, weights, chunk_size=args.chunk, out_dir=out, resume=target.resume,
                         treatments=combos, settings=search_settings, on_chunk=counter,
                         executor=executor)
    finally:
        counter.close()
    lost = res.stats.get("chunks_failed") or []
    for c in lost:
        print(f"cte-jax bpa: warning: chunk {c['chunk']} (treatments {c['rows'][0]}–"
              f"{c['rows'][1] - 1}) failed on every try: {c['error']}", file=sys.stderr)
    prog.stage("figures", "ranking and figures …")
    criteria = ("mpap", "r_mpa", "kl") if perfusion is not None else ("mpap", "r_mpa")
    base_vals = {c: float(baseline[c]) for c in criteria}
    rk = rank_treatments(res.metrics, base_vals, ok=res.ok, criteria=criteria)
    write_ranking_csv(out / "ranking.csv", rk, res.treatments)

    def describe(i):
        if i is None:
            return None
        row = {"treatment": int(i), "lesions": [int(x) for x in combos[i]],
               "vessels": [base.topology.labels[lesions[int(x)].vessel] for x in combos[i]],
               "types": [lesions[int(x)].kind for x in combos[i]]}  # fmt: skip
        for k, v in res.metrics.items():
            row[k] = np.asarray(v[i]).tolist()
        return row

    t_total = time.perf_counter() - t_start
    summary = {
        "scenario": args.scenario, "convention": conv, "steps_per_period": steps,
        "n_lesions": n, "k": args.k, "n_treatments": int(weights.shape[0]),
        "outlet_mode": args.outlet_mode,
        "solver": {"max_periods": settings.max_periods, "fixed_periods": settings.fixed_periods,
                   "warm_start": "pre-treatment periodic state"},
        "baseline": {k: np.asarray(v).tolist() for k, v in baseline.items()},
        "criteria": list(criteria),
        "best": {c: describe(i) for c, i in rk.best.items()},
        "pareto": [describe(int(i)) for i in np.flatnonzero(rk.front)],
        "n_failed": int(np.sum(~res.ok)),
        "search": res.stats,
        "setup_s": t_setup,
        "total_s": t_total,
        "per_treatment_s": (res.stats.get("run_s", 0.0) / max(res.stats.get("chunks_computed", 0)
                            * res.stats.get("chunk_size", 1), 1)),
        "kl_note": None if perfusion is not None else
        "no lung tissue / 3D geometry for this network: KL not computed",
    }  # fmt: skip
    best = rk.best.get("score")
    summary["figures"], summary["figures_note"] = None, None
    if not args.no_figures and best is not None:
        # The search's own computation of the member (treatment_solution: treated model,
        # rescaled warm start, simulate), so the treatment drawn is the treatment ranked;
        # a re-derivation without the rescaling failed (issue 20).
        post_m, post = jax.jit(
            lambda p, w, s0: bpa.treatment_solution(p, w, settings, initial=s0)
        )(plan, jnp.asarray(weights[best]), pre.final_state)
        summary["figures"], summary["figures_note"] = _figure_run_check(
            post, int(best), res.metrics, int(res.status[best]), plan, post_m, perfusion)
        if summary["figures_note"] is not None:
            print(f"cte-jax bpa: warning: {summary['figures_note']}", file=sys.stderr)
        _figures(out, plan, pre, post, post_m, set(int(x) for x in combos[best]), cm, geo,
                 lungs, perfusion, normo)
    _write_atomic(out / "summary.json", __import__("json").dumps(to_jsonable(summary), indent=1))
    write_marker(out, NAME, entries=ENTRIES, complete=not lost)
    if lost:
        rows = sum(c["rows"][1] - c["rows"][0] for c in lost)
        raise CommandError(f"{len(lost)} chunk(s) failed on every try: their {rows} "
                           "treatment(s) have status task_failed in bpa_results.csv; rerun "
                           "the same command to compute them")
    if args.json:
        print_json(summary)
    else:
        b = summary["best"].get("score")
        msg = (f"{weights.shape[0]} treatments, {summary['n_failed']} failed; setup "
               f"{t_setup:.1f} s, compile {res.stats.get('compile_s', 0.0):.1f} s, search "
               f"{res.stats.get('run_s', 0.0):.1f} s, total {time.perf_counter() - t_start:.1f} s; ")
        if b is not None:
            msg += (f"best by score: lesions {b['lesions']}, mPAP {base_vals['mpap']:.2f} → "
                    f"{b['mpap']:.2f} mmHg")
        print(msg)
    return 0


def _prepare_workers(args, executor, out: Path, plan, settings, pre, perfusion) -> None:
    """Give the workers the recipe of the chunk function and the compilation cache.

    The recipe is data the driver computed (plan, settings, warm start, KL baseline),
    not the command's arguments: the workers need neither the input files nor the
    setup runs, and compute from exactly the driver's warm start.
    """
    from ..treatment import bpa, cluster

    cache = Path(args.compile_cache).resolve() if args.compile_cache else out / ".jax-cache"
    cache.mkdir(parents=True, exist_ok=True)
    recipe = cluster.Recipe(bpa.make_batch_metrics, (plan, settings),
                            {"initial": pre.final_state, "perfusion": perfusion})
    executor.prepare(recipe, dataclasses.replace(executor.setup, compile_cache=str(cache)))


FIGURE_RUN_ATOL = 1e-6
"""Largest |figure run − search row| of any metric (mmHg, –, nats) accepted silently: the
two are one computation, compiled once unbatched and once batched (round-off only)."""


def _figure_run_check(
    post, best: int, search: dict[str, np.ndarray], search_status: int, plan, post_m, perfusion
) -> tuple[dict, str | None]:
    """Check the figure run of treatment `best` against its row of the search.

    Arguments:
        post: The figure run's solution (`treatment_solution` of the best treatment).
        best: Its row in the search.
        search: `SearchResult.metrics` (floating-point outputs NaN where a member failed).
        search_status: `SearchResult.status[best]`.
        plan, post_m, perfusion: The plan, the treated model, the KL baseline or None.

    Returns:
        (`summary["figures"]`: treatment, status, ok, mPAP of the figure run and of the
        search (mmHg), largest metric difference; the note for `summary["figures_note"]`,
        None when the run is OK and matches the search).
    """
    from ..treatment import bpa
    from ._rundir import failure_label, status_name

    got = {k: np.asarray(v) for k, v in
           bpa.solution_metrics(plan, post_m, post, perfusion=perfusion).items()}  # fmt: skip
    diffs = [float(np.max(np.abs(np.asarray(got[k], dtype=float) - np.asarray(v[best], float))))
             for k, v in search.items()
             if k in got and np.issubdtype(np.asarray(v).dtype, np.floating)]  # fmt: skip
    entry = {
        "treatment": best, "status": status_name(post.status), "ok": int(post.status) == 0,
        "mpap": float(got["mpap"]), "search_mpap": float(search["mpap"][best]),
        "search_status": status_name(search_status),
        "max_abs_diff_vs_search": max(diffs) if diffs else None,
    }  # fmt: skip
    failed = failure_label(post.status)
    if failed is not None:  # its values are the frozen state: not recorded as a result
        entry["mpap"] = entry["max_abs_diff_vs_search"] = None
        return entry, (f"the figure run of treatment {best} {failed}, while its search row "
                       f"is {entry['search_status']}: post-BPA not drawn")
    if diffs and not max(diffs) <= FIGURE_RUN_ATOL:
        return entry, (f"the figure run of treatment {best} differs from its search row by "
                       f"{max(diffs):.3g} (> {FIGURE_RUN_ATOL:g})")
    return entry, None


def _figures(out, plan, pre, post, post_m, treated, cm, geo, lungs, perfusion, normo) -> None:
    """Fig. 9-style figures into out/figures (atomically, as a directory).

    `pre` must be OK (checked by `run`); a failed `post` (status ≠ 0) is not drawn: its
    arrays are the solver's frozen state, not a treated patient. Its panels then show
    the pre-BPA curves only, titled "post-BPA FAILED (status …)".
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..analysis.wia import solution_wia
    from ..plots_analysis import plot_perfusion_maps, plot_wia
    from ._output import atomic_subdir
    from ._rundir import failure_label, schematic_network

    case = cm.case
    failed = failure_label(post.status)  # None when the post-treatment run is OK
    note = None if failed is None else f"post-BPA {failed}: not drawn"
    with atomic_subdir(out / "figures") as fig_dir:
        # treated lesions on the network
        net = geo if geo is not None else schematic_network(case.base_network)
        prox, dist = np.asarray(net.proximal), np.asarray(net.distal)
        ax_xy = (0, 2) if geo is not None else (0, 1)
        fig, ax = plt.subplots(figsize=(6, 6))
        for v in range(net.n_vessels):
            ax.plot([prox[v, ax_xy[0]], dist[v, ax_xy[0]]], [prox[v, ax_xy[1]], dist[v, ax_xy[1]]],
                    color="0.6", lw=1)
        for i, les in enumerate(case.lesions):
            v = les.vessel
            mid = 0.5 * (prox[v] + dist[v])
            ax.plot(mid[ax_xy[0]], mid[ax_xy[1]], "o" if les.kind == "ring" else "s",
                    color="red" if i in treated else "c", ms=8)
        ax.set_title("lesions: treated (red), untreated (cyan); ring ○, web □")
        ax.set_aspect("equal")
        ax.set_axis_off()
        fig.savefig(fig_dir / "lesions.png", dpi=100)
        plt.close(fig)
        # MPA pressure pre/post
        root = plan.model.network.topology.root
        t = np.linspace(0, float(plan.model.inflow.period), pre.p.shape[0], endpoint=False)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(t, np.asarray(pre.p_mmhg())[:, 1, root], color="red", label="pre-BPA")
        if failed is None:
            ax.plot(t, np.asarray(post.p_mmhg())[:, 1, root], color="k", label="post-BPA")
        else:
            ax.set_title(note, color="red")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("MPA pressure (mmHg)")
        ax.legend()
        fig.savefig(fig_dir / "mpa_pressure.png", dpi=100)
        plt.close(fig)
        # WIA pre (solid) / post (dotted)
        topo = plan.model.network.topology
        names = {"MPA": root}
        for nm, dd in zip(("LPA", "RPA"), topo.daughters[root], strict=False):
            names[nm] = dd
        waves = {k: solution_wia(pre, plan.model.network.area0, plan.model.ehr, vessel=v,
                                 convention=plan.model.convention) for k, v in names.items()}
        comp = None
        if failed is None:
            comp = {k: solution_wia(post, post_m.network.area0, post_m.ehr, vessel=v,
                                    convention=post_m.convention) for k, v in names.items()}
        f = plot_wia(t, waves, compare=comp, labels=("pre-BPA", "post-BPA"))
        if failed is not None:
            f.suptitle(f"pre-BPA only; {note}", color="red")
        f.savefig(fig_dir / "wia.png", dpi=100)
        # perfusion maps and PDFs
        if perfusion is not None and lungs is not None:
            from ..analysis.perfusion import (
                assign_tissue,
                perfusion_map,
                perfusion_pdf,
                terminal_end_points,
            )

            a = assign_tissue(np.asarray(lungs), terminal_end_points(geo))
            term = list(plan.terminals)
            maps, pdfs = {}, {"normotensive": np.asarray(perfusion.pdf)}
            runs = (("pre-BPA", pre),) if failed is not None else (("pre-BPA", pre),
                                                                    ("post-BPA", post))
            for name, sol in runs:
                q = np.asarray(sol.q_mean)[2, term]
                frac = q / q.sum()
                maps[name] = np.asarray(perfusion_map(frac, a))
                pdfs[name] = np.asarray(perfusion_pdf(frac, a, perfusion.grid))
            stride = max(1, len(lungs) // 8000)
            f = plot_perfusion_maps(np.asarray(lungs), maps, grid=np.asarray(perfusion.grid),
                                    pdfs=pdfs, stride=stride)
            if failed is not None:
                f.suptitle(note, color="red")
            f.savefig(fig_dir / "perfusion.png", dpi=100)
    del normo
