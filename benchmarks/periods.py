"""Periods to the periodic state: the plain period loop against Anderson mixing.

For each scenario, the convergence loop (`SolverSettings`, tolerance 1e-3 mmHg² on
the MPA inlet pressure over a period) is run with `anderson=0` (the plain loop, the
reference's) and `anderson=2` (the CLI default for the consistent convention), side
by side in one process: periods, run time (compiled, excluding compilation), mPAP,
and the largest pressure difference between the two periodic states.

    python benchmarks/periods.py [--cases normotensive,a,b,c,d] [--shared ../shared]

The built-in network's scenarios always run; with the shared data, also the
reference normotensive network (colebank2021 convention, T/16384).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import numpy as np

import cte_jax
from cte_jax.case_model import mpa_mean_mmhg
from cte_jax.solver import SolverSettings, simulate

MMHG = 1333.22


def _run(model, depth: int, steps: int):
    settings = SolverSettings(steps_per_period=steps, anderson=depth)
    fn = jax.jit(lambda m: simulate(m, settings=settings)).lower(model).compile()
    t = time.perf_counter()
    sol = jax.block_until_ready(fn(model))
    return sol, time.perf_counter() - t


def _compare(label: str, model, steps: int) -> None:
    (s0, t0), (s2, t2) = _run(model, 0, steps), _run(model, 2, steps)
    dp = float(np.max(np.abs(np.asarray(s2.p) - np.asarray(s0.p)))) / MMHG
    ok = int(s0.status) == int(s2.status) == 0 and bool(s0.converged) and bool(s2.converged)
    print(f"{label:<28} {int(s0.periods):>5} {int(s2.periods):>5} {t0:8.1f} {t2:8.1f} "
          f"{t0 / t2:6.2f} {float(mpa_mean_mmhg(model, s0)):10.5f} "
          f"{float(mpa_mean_mmhg(model, s2)):10.5f} {dp:9.1e} {'ok' if ok else 'FAILED'}",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="normotensive,a,b,c,d")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[1] / ".." / "shared"))
    args = ap.parse_args()
    print(f"cte_jax {cte_jax.__version__}, {os.cpu_count()} CPUs, load {os.getloadavg()}")
    print(f"{'case':<28} {'plain':>5} {'mixed':>5} {'t_plain':>8} {'t_mixed':>8} {'ratio':>6} "
          f"{'mPAP_plain':>10} {'mPAP_mixed':>10} {'max|Δp|':>9}")
    builders = {"normotensive": cte_jax.normotensive, "a": cte_jax.cteph_a,
                "b": cte_jax.cteph_b, "c": cte_jax.cteph_c, "d": cte_jax.cteph_d}
    for name in args.cases.split(","):
        cm = builders[name]()
        _compare(f"built-in {name}", cm.model, 16384)
    ref = Path(args.shared) / "data" / "colebank2021" / "inputs" / "normotensive"
    if not ref.is_dir():
        print(f"(skipped the reference network: {ref} not found)")
        return
    from cte_jax.case_model import scenario
    from cte_jax.commands.simulate import _inflow
    from cte_jax.io import read_reference_network

    net = read_reference_network(ref)
    inflow = _inflow(argparse.Namespace(inflow=str(ref.parent / "QIN.dat")), None)
    cm = scenario("normotensive", net, (), inflow=inflow, steps_per_period=16384,
                  convention="colebank2021", outlet_kind="fast")
    _compare("reference normotensive", cm.model, 16384)


if __name__ == "__main__":
    main()
