"""Benchmark: the CTEPH scenarios and the lesion sweeps (paper Tables 1–3, Fig. 2).

For each scenario (normotensive, a, b, c, d) on the chosen base network: the model
build (scenario builder + structured trees + pole–residue fits), compile time, run
time to the periodic steady state (reference convergence test, fast outlet), periods,
time per period, mean MPA pressure and FFR statistics. Then the two Fig. 2 sweeps of
case a (ring severity with webs absent, web K_perm with rings absent), each one
vmapped batch: compile + run time, per-member time, and the ratio against running the
same members one after the other (estimated from the single case-a run of this
benchmark, same process). The reference solver's recorded costs on a 2-core x86-64
machine (one core per run): normotensive 584 s (7 periods), case a 909 s (10 periods).

Usage:
    python benchmarks/cases.py [--network builtin|reference] [--cases normotensive a b c d]
        [--sweep-values 10] [--no-sweeps] [--dt-steps 16384] [--convention C] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

REFERENCE_SECONDS = {"normotensive": 584.0, "a": 909.0}


def _load() -> float:
    return os.getloadavg()[0]


def _base(network: str, shared: Path):
    import cte_jax
    from cte_jax.case_model import default_lesions
    from cte_jax.default_case import default_case
    from cte_jax.io import read_reference_network
    from cte_jax.scenarios import read_lesions

    if network == "builtin":
        case = default_case()
        return case.network, default_lesions(), case.inflow, "consistent"
    c = shared / "data" / "colebank2021"
    if not (c / "inputs" / "normotensive").exists():
        raise SystemExit(f"third-party data not found under {c}")
    base = read_reference_network(c / "inputs" / "normotensive")
    inflow = cte_jax.read_inflow(c / "inputs" / "QIN.dat", 0.85)
    return base, read_lesions(c / "lesions.csv"), inflow, "colebank2021"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[1].parent / "shared"))
    ap.add_argument("--network", choices=("builtin", "reference"), default="reference")
    ap.add_argument("--cases", nargs="*", default=["normotensive", "a", "b", "c", "d"])
    ap.add_argument("--sweep-values", type=int, default=10)
    ap.add_argument("--no-sweeps", action="store_true")
    ap.add_argument("--dt-steps", type=int, default=16384, help="steps per period")
    ap.add_argument("--convention", choices=("colebank2021", "consistent"), default=None,
                    help="default: colebank2021 on the reference network, consistent on the built-in")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import jax

    from cte_jax.analysis.wia import reflection_index
    from cte_jax.case_model import lesion_sweep, mpa_mean_mmhg, scenario
    from cte_jax.solver import SolverSettings, simulate
    from cte_jax.units import MMHG

    base, lesions, inflow, conv = _base(args.network, Path(args.shared))
    conv = args.convention or conv
    settings = SolverSettings(steps_per_period=args.dt_steps)
    run = jax.jit(lambda m: simulate(m, settings=settings))
    results: dict = {"network": args.network, "convention": conv,
                     "steps_per_period": args.dt_steps, "cases": {}, "sweeps": {}}
    print(f"{args.network} network, {conv}, dt = T/{args.dt_steps}, fast outlet")
    print(f"{'case':>12} {'build s':>8} {'compile s':>9} {'run s':>7} {'periods':>7} "
          f"{'s/period':>8} {'mPAP':>7} {'FFR mean':>8} {'R MPA/LPA/RPA':>15} {'vs ref':>7} "
          f"{'load':>5}")
    for name in args.cases:
        t0 = time.perf_counter()
        cm = scenario(name, base, () if name == "normotensive" else lesions, inflow=inflow,
                      steps_per_period=args.dt_steps, convention=conv)
        jax.block_until_ready(cm.model)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        compiled = run.lower(cm.model).compile()
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(cm.model))
        t_run = time.perf_counter() - t0
        periods = int(sol.periods)
        mpap = float(mpa_mean_mmhg(cm.model, sol))
        ffr = np.asarray(cm.lesion_ffr(sol)) if name != "normotensive" else np.array([])
        # Table 4: R (eq. 27) at the MPA/LPA/RPA mid-points in the run's convention.
        mid = np.s_[:, 1, :3]
        r = np.asarray(reflection_index(
            np.asarray(sol.p_mmhg())[mid] * MMHG, np.asarray(sol.q)[mid],
            np.asarray(sol.area)[mid], np.asarray(cm.model.network.area0)[:3],
            np.asarray(cm.model.ehr)[:3], convention=conv,
        ))  # fmt: skip
        ref = REFERENCE_SECONDS.get(name) if args.network == "reference" else None
        speed = ref / (t_build + t_compile + t_run) if ref else None
        row = dict(build_s=t_build, compile_s=t_compile, run_s=t_run, periods=periods,
                   s_per_period=t_run / periods, mpa_mean_mmHg=mpap, status=int(sol.status),
                   ffr_mean=float(ffr.mean()) if ffr.size else None,
                   ffr_min=float(ffr.min()) if ffr.size else None,
                   ffr_max=float(ffr.max()) if ffr.size else None,
                   reflection=dict(zip(("mpa", "lpa", "rpa"), r.tolist(), strict=True)),
                   flow_fraction_lpa=float(np.mean(np.asarray(sol.q)[:, 1, 1])
                                           / np.mean(np.asarray(sol.q)[:, 1, 0])),
                   speedup_vs_reference_total=speed, load=_load())  # fmt: skip
        results["cases"][name] = row
        print(f"{name:>12} {t_build:8.1f} {t_compile:9.1f} {t_run:7.1f} {periods:7d} "
              f"{t_run / periods:8.2f} {mpap:7.2f} "
              f"{(f'{ffr.mean():.3f}' if ffr.size else '-'):>8} "
              f"{'/'.join(f'{x:.3f}' for x in r):>15} "
              f"{(f'{speed:.1f}x' if speed else '-'):>7} {_load():5.1f}")
    if not args.no_sweeps:
        single = results["cases"].get("a")
        for kind in ("ring", "web"):
            sub = tuple(x for x in lesions if x.kind == kind)
            values = (np.linspace(0.0, 0.9, args.sweep_values) if kind == "ring"
                      else np.geomspace(1.5, 0.003, args.sweep_values))  # fmt: skip
            cm = scenario("a", base, sub, inflow=inflow, steps_per_period=args.dt_steps,
                          convention=conv)
            jax.block_until_ready(cm.model)
            traces: list = []
            t0 = time.perf_counter()
            res = jax.block_until_ready(lesion_sweep(cm.model, values, kind=kind,
                                                     settings=settings, on_trace=traces.append))
            t_all = time.perf_counter() - t0
            periods = np.asarray(res.periods)
            mpa = np.asarray(res.mpa_mean_mmhg)
            row = dict(members=int(values.size), time_s=t_all, per_member_s=t_all / values.size,
                       compilations=len(traces), periods=periods.tolist(),
                       mpa_mean_mmHg=mpa.tolist(), load=_load())  # fmt: skip
            if single is not None:
                # Members one at a time: each at the single case-a cost per period.
                seq = float(np.sum(periods)) * single["s_per_period"] + single["compile_s"]
                row["sequential_estimate_s"] = seq
                row["batch_speedup"] = seq / t_all
            results["sweeps"][kind] = row
            extra = f", {row['batch_speedup']:.2f}x vs one at a time" if single else ""
            print(f"sweep {kind}: {values.size} members in {t_all:.1f} s incl. compile "
                  f"({len(traces)} compilation), mPAP {mpa[0]:.2f} → {mpa[-1]:.2f} mmHg, "
                  f"periods {periods.min()}–{periods.max()}{extra}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
