"""Virtual BPA search (issue 6): batched treatments vs one-at-a-time `simulate`.

Measures, in one run on this machine:

1. building case d, the treatment plan (both outlet modes) and the pre-treatment
   periodic state (the warm start);
2. one chunk of `--chunk` treatments (the first rows of C(n, 3)) through the batched,
   vmapped metric function, warm-started, compiled once (compile time separate);
3. `--single` of the same treatments one at a time (jitted `simulate` of the treated
   model, same warm start and settings);
4. the same chunk with `outlet_mode="recompute"` (trees refitted inside the batch);

and extrapolates the full C(n, 3) search from the measured per-treatment time of the
batch (labelled as an extrapolation). The reference solver takes ~10 min per scenario.

    python benchmarks/bpa.py                       # built-in network, dt = T/16384
    python benchmarks/bpa.py --network ../shared/data/colebank2021/inputs/normotensive \
        --inflow ../shared/data/colebank2021/inputs/QIN.dat
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax
import numpy as np


def _log(msg: str) -> None:
    import sys

    print(msg, file=sys.stderr, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--network")
    ap.add_argument("--inflow")
    ap.add_argument("--steps", type=int, default=16384)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--single", type=int, default=2)
    ap.add_argument("--max-periods", type=int, default=8,
                    help="cap of the warm-started convergence loop")
    ap.add_argument("--no-recompute", action="store_true")
    ap.add_argument("--fixed-periods", type=int, nargs="*", default=[],
                    help="also run the chunk with these numbers of fixed warm periods (what "
                    "`cte-jax bpa --fixed-periods` does) and compare with the converged chunk")
    ap.add_argument("--rows", default=None,
                    help="comma-separated rows of C(n, 3) to run (default the first --chunk)")
    args = ap.parse_args()

    import jax.numpy as jnp

    from cte_jax.case_model import default_lesions, scenario
    from cte_jax.solver import SolverSettings, simulate
    from cte_jax.treatment import bpa, combination_weights, lesion_combinations

    res: dict = {"machine": platform.processor() or platform.machine(),
                 "cpus": os.cpu_count(), "jax": jax.__version__,
                 "steps_per_period": args.steps}  # fmt: skip
    t0 = time.perf_counter()
    if args.network:
        from cte_jax.inflow import read_inflow
        from cte_jax.io import read_reference_network
        from cte_jax.scenarios import read_lesions
        from cte_jax.units import PERIOD

        base = read_reference_network(args.network)
        from pathlib import Path

        p = Path(args.network)
        les = read_lesions(next(d / "lesions.csv" for d in (p, p.parent, p.parent.parent)
                                if (d / "lesions.csv").exists()))
        cm = scenario("d", base, les, inflow=read_inflow(args.inflow, period=PERIOD),
                      steps_per_period=args.steps, convention="colebank2021")
        res["network"] = "reference (Colebank 2021), convention colebank2021"
    else:
        cm = scenario("d", None, default_lesions(), steps_per_period=args.steps)
        res["network"] = "built-in, convention consistent"
    res["n_vessels"] = cm.model.n_vessels
    res["build_case_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    plan = bpa.make_plan(cm)
    res["plan_s"] = time.perf_counter() - t0
    n = plan.n_lesions
    settings = SolverSettings(steps_per_period=args.steps, max_periods=args.max_periods)
    t0 = time.perf_counter()
    pre = jax.block_until_ready(bpa.pre_treatment_state(plan, SolverSettings(steps_per_period=args.steps)))
    res["pre_treatment_s"] = time.perf_counter() - t0
    res["pre_treatment_periods"] = int(pre.periods)
    res["pre_treatment_mpap"] = float(pre.p_mean_mmhg()[1, cm.model.network.topology.root])
    init = pre.final_state
    w_all = combination_weights(lesion_combinations(n, 3), n)
    rows = ([int(r) for r in args.rows.split(",")] if args.rows else list(range(args.chunk)))
    args.chunk = len(rows)
    res["rows"] = rows
    w = jnp.asarray(w_all[rows])

    def timed_batch(p, label, settings=settings):
        fn = jax.jit(bpa.make_batch_metrics(p, settings, initial=init))
        t0 = time.perf_counter()
        comp = fn.lower(w).compile()
        tc = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(comp(w))
        tr = time.perf_counter() - t0
        res[f"{label}_compile_s"] = tc
        res[f"{label}_run_s"] = tr
        res[f"{label}_per_treatment_s"] = tr / args.chunk
        res[f"{label}_periods"] = np.asarray(out["periods"]).tolist()
        res[f"{label}_status"] = np.asarray(out["status"]).tolist()
        return out

    _log(f"setup done: {json.dumps(res)}")
    out = timed_batch(plan, "batch")
    _log(f"batch done: {res['batch_run_s']:.1f} s")
    res["batch_mpap"] = np.asarray(out["mpap"]).tolist()
    for fp in args.fixed_periods:
        fixed = SolverSettings(steps_per_period=args.steps, fixed_periods=fp)
        out_f = timed_batch(plan, f"fixed{fp}", fixed)
        for key in ("mpap", "r_mpa", "p_sys", "ffr"):
            d = np.abs(np.asarray(out_f[key]) - np.asarray(out[key]))
            res[f"fixed{fp}_vs_converged_max_abs_d{key}"] = float(np.max(d))
        dm = np.asarray(out["mpap"]) - np.asarray(out["mpap"])[0]
        df = np.asarray(out_f["mpap"]) - np.asarray(out_f["mpap"])[0]
        res[f"fixed{fp}_vs_converged_max_abs_d_relative_mpap"] = float(np.max(np.abs(df - dm)))
        res[f"fixed{fp}_mpap"] = np.asarray(out_f["mpap"]).tolist()
        res[f"fixed{fp}_order"] = np.argsort(np.asarray(out_f["mpap"])).tolist()
        _log(f"fixed {fp} done: {json.dumps({k: v for k, v in res.items() if 'fixed' in k})}")
    res["converged_order"] = np.argsort(np.asarray(out["mpap"])).tolist()
    # one at a time: the same treated models through a jitted simulate
    def treated(b):  # the same treated model and rescaled warm start as the batch member
        m = bpa.treated_model(plan, w[b])
        return m, bpa.rescale_state(plan, m, init)

    times, diffs, stat = [], [], []
    if args.single:
        f1 = jax.jit(lambda m, s0: simulate(m, settings=settings, initial=s0))
        t0 = time.perf_counter()
        comp = f1.lower(*treated(0)).compile()
        res["single_compile_s"] = time.perf_counter() - t0
    for b in range(args.single):
        m, s0 = treated(b)
        t0 = time.perf_counter()
        sol = jax.block_until_ready(comp(m, s0))
        times.append(time.perf_counter() - t0)
        stat.append([int(sol.status), int(sol.periods)])
        diffs.append(abs(float(sol.p_mean_mmhg()[1, m.network.topology.root]) - res["batch_mpap"][b]))
    res["single_run_s"] = times
    res["single_status_periods"] = stat
    res["single_per_treatment_s"] = float(np.mean(times)) if times else float("nan")
    res["single_vs_batch_max_abs_dmpap"] = max(diffs) if diffs else float("nan")
    if not args.no_recompute:
        p2 = bpa.make_plan(cm, outlet_mode="recompute")
        out2 = timed_batch(p2, "recompute")
        res["recompute_vs_interpolate_max_abs_dmpap"] = float(
            np.max(np.abs(np.asarray(out2["mpap"]) - np.asarray(out["mpap"]))))
    total = math.comb(n, 3)
    res["n_treatments"] = total
    res["extrapolated_full_search_s"] = total * res["batch_per_treatment_s"] + res["batch_compile_s"]
    res["extrapolated_full_search_one_at_a_time_s"] = total * res["single_per_treatment_s"]
    res["speedup_batch_vs_single"] = res["single_per_treatment_s"] / res["batch_per_treatment_s"]
    res["reference_solver_per_scenario_s"] = 600.0
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
