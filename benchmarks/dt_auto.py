"""The Courant-number time step (`--dt auto`) against the reference step T/16384.

For each scenario (consistent convention, Anderson depth 2: the CLI defaults), side by
side in one process: the convergence loop at dt = T/16384 and at the automatic
dt = T/n ([`courant_steps`][cte_jax.timestep.courant_steps]): n, the rest and the run's
largest Courant numbers at each step (their ratio is the run margin the rule assumes,
`RUN_MARGIN`), periods, run time (compiled, compilation excluded), and the MPA mean,
systolic and diastolic pressures with their differences.

    python benchmarks/dt_auto.py [--cases normotensive,a,b,c,d] [--shared ../shared]
    python benchmarks/dt_auto.py --boileau-only

The built-in network's scenarios always run; with the shared data, also the
reference normotensive network (in the consistent convention, where auto is the
default; colebank2021 keeps T/16384) and the Boileau et al. (2015) cases (RCR outlets:
errors against the 3D solution at the test suite's step and at the automatic one).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import numpy as np

import cte_jax
from cte_jax.solver import SolverSettings, simulate
from cte_jax.timestep import RUN_MARGIN, courant_steps, placeholder_outlet, rest_courant

REF = 16384


def _run(build, steps: int):
    model = build(steps)
    settings = SolverSettings(steps_per_period=steps, anderson=2)
    fn = jax.jit(lambda m: simulate(m, settings=settings)).lower(model).compile()
    t = time.perf_counter()
    sol = jax.block_until_ready(fn(model))
    run_s = time.perf_counter() - t
    p = np.asarray(sol.p_mmhg())[:, 1, model.network.topology.root]
    return model, sol, run_s, (p.mean(), p.max(), p.min())


def _compare(label: str, build, cheap) -> dict:
    n = courant_steps(cheap())
    rows = {}
    for steps in (REF, n):
        model, sol, run_s, pr = _run(build, steps)
        rest = rest_courant(model, steps)
        rows[steps] = dict(rest=rest, run=float(sol.stats.max_cfl), periods=int(sol.periods),
                           run_s=run_s, p=pr, ok=int(sol.status) == 0 and bool(sol.converged))
    a, b = rows[REF], rows[n]
    dp = [b["p"][i] - a["p"][i] for i in range(3)]
    print(f"{label:<26} {n:>6} {a['rest']:6.3f} {a['run']:6.3f} {a['run'] / a['rest']:6.3f} "
          f"{b['rest']:6.3f} {b['run']:6.3f} {a['periods']:>3} {b['periods']:>3} "
          f"{a['run_s']:7.1f} {b['run_s']:7.1f} {a['run_s'] / b['run_s']:5.2f} "
          f"{a['p'][0]:8.3f} {dp[0]:+8.4f} {dp[1]:+8.4f} {dp[2]:+8.4f} "
          f"{'ok' if a['ok'] and b['ok'] else 'FAILED'}", flush=True)
    return {"n": n, "ref": a, "auto": b}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="normotensive,a,b,c,d")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[1] / ".." / "shared"))
    ap.add_argument("--boileau-only", action="store_true", help="only the Boileau cases")
    args = ap.parse_args()
    if args.boileau_only:
        _boileau(Path(args.shared) / "data" / "boileau2015")
        return
    print(f"cte_jax {cte_jax.__version__}, {os.cpu_count()} CPUs, load {os.getloadavg()}, "
          f"RUN_MARGIN {RUN_MARGIN}")
    print(f"{'case':<26} {'n_auto':>6} {'rest':>6} {'run':>6} {'margin':>6} {'rest_n':>6} "
          f"{'run_n':>6} {'P16k':>3} {'Pn':>3} {'t16k_s':>7} {'tn_s':>7} {'ratio':>5} "
          f"{'mPAP16k':>8} {'ΔmPAP':>8} {'Δsys':>8} {'Δdia':>8}")
    from cte_jax.case_model import case_model, scenario
    from cte_jax.scenarios import build_case

    for name in args.cases.split(","):
        def build(steps, name=name):
            return scenario(name, steps_per_period=steps).model

        def cheap(name=name):
            from cte_jax.case_model import default_lesions
            from cte_jax.default_case import default_network
            from cte_jax.inflow import parametric_inflow

            les = () if name == "normotensive" else default_lesions()
            case = build_case(default_network(), name, les)
            return case_model(case, inflow=parametric_inflow(),
                              outlet=placeholder_outlet(len(case.network.topology.terminals))).model

        _compare(f"built-in {name}", build, cheap)
    ref = Path(args.shared) / "data" / "colebank2021" / "inputs"
    if (ref / "normotensive").is_dir():
        from cte_jax.inflow import read_inflow
        from cte_jax.io.reference_text import read_reference_inputs
        from cte_jax.model import reference_model
        from cte_jax.units import PERIOD

        inflow = read_inflow(ref / "QIN.dat", period=PERIOD)  # one column: one reference period
        inputs = read_reference_inputs(ref / "normotensive")

        def build_ref(steps):
            return reference_model(inputs, inflow, steps_per_period=steps, convention="consistent")

        def cheap_ref():
            return reference_model(inputs, inflow, convention="consistent", outlet=placeholder_outlet(
                len(inputs.network.topology.terminals)))

        _compare("reference normotensive", build_ref, cheap_ref)
    else:
        print(f"(reference network skipped: {ref} absent)")
    _boileau(Path(args.shared) / "data" / "boileau2015")


def _boileau(root: Path) -> None:
    """The Boileau et al. (2015) cases (RCR outlets) at the test suite's step
    (8 steps per 1-ms sample) and at the automatic one (a multiple of the samples per
    period): relative RMS errors of P, Q, Δr against the 3D solution."""
    if not root.is_dir():
        print(f"(Boileau cases skipped: {root} absent)")
        return
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import test_solver_boileau as tb

    print(f"\n{'Boileau case':<12} {'n_test':>7} {'n_auto':>7} {'CFL_test':>8} {'CFL_auto':>8} "
          "rel. RMS vs 3D, test step → auto step (P, Q, Δr)")
    for name in ("cca", "uta", "ibif"):
        yaml_rel = tb.CASES["ibif_aorta" if name == "ibif" else name][0]
        sol0, model, period, n = tb.run_case(yaml_rel)
        n_auto = courant_steps(model, multiple=n)
        block = next(b for b in (25, 20, 11, 5, 1) if n % b == 0)
        settings = SolverSettings(steps_per_period=n_auto, samples_per_period=n,
                                  block_samples=block, max_periods=40, tol_mmhg2=1e-4)
        sol1 = simulate(model, settings=settings)
        subs = ["ibif_aorta", "ibif_iliac"] if name == "ibif" else [name]
        for sub in subs:
            e0, e1 = tb.errors(sub, sol0, model, period, n), tb.errors(sub, sol1, model, period, n)
            text = ", ".join(f"{k} {e0[k][0]:.4f} → {e1[k][0]:.4f}" for k in ("P", "Q", "dr"))
            ok = int(sol0.status) == int(sol1.status) == 0 and bool(sol1.converged)
            print(f"{sub:<12} {8 * n:>7} {n_auto:>7} {float(sol0.stats.max_cfl):8.3f} "
                  f"{float(sol1.stats.max_cfl):8.3f} {text} {'ok' if ok else 'FAILED'}",
                  flush=True)


if __name__ == "__main__":
    main()
