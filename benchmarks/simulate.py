"""Benchmark: the reference normotensive network (Colebank et al. 2021).

Measures compile time, time per period, time to steady state and peak memory of
`simulate` with the structured-tree outlet, and the speed-up against the reference
solver's recorded 9 min 44 s (7 periods, 2-core x86-64 machine, one core per run).
Optionally (`--grad`) the cost of `jax.grad` of the mean MPA pressure through a run of
`--grad-periods` fixed periods.

Usage: python benchmarks/simulate.py [--shared ../shared] [--grad] [--grad-periods 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import cte_jax  # noqa: F401
from cte_jax.inflow import Inflow
from cte_jax.model import reference_model
from cte_jax.solver import SolverSettings, simulate
from cte_jax.units import MMHG

REFERENCE_SECONDS = 9 * 60 + 44


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[1].parent / "shared"))
    ap.add_argument("--grad", action="store_true")
    ap.add_argument("--grad-periods", type=int, default=1)
    args = ap.parse_args()
    inputs = Path(args.shared) / "data" / "colebank2021" / "inputs"
    q = np.loadtxt(inputs / "QIN.dat")
    inflow = Inflow.from_samples(q[:-1], 0.85)
    t0 = time.perf_counter()
    model = jax.block_until_ready(reference_model(inputs / "normotensive", inflow))
    t_tree = time.perf_counter() - t0
    out = {"tree_kernel_s": t_tree}
    for name, settings in [
        ("exact, 1 period", SolverSettings(fixed_periods=1)),
        ("exact, to steady state", SolverSettings()),
    ]:
        fn = jax.jit(lambda m, s=settings: simulate(m, settings=s))
        t0 = time.perf_counter()
        compiled = fn.lower(model).compile()
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(model))
        t_r = time.perf_counter() - t0
        out[name] = {
            "compile_s": t_c,
            "run_s": t_r,
            "periods": int(sol.periods),
            "s_per_period": t_r / int(sol.periods),
            "speedup_vs_reference": REFERENCE_SECONDS / t_r,
            "speedup_incl_compile_and_tree": REFERENCE_SECONDS / (t_r + t_c + t_tree),
            "peak_rss_mb": peak_rss_mb(),
        }
        print(name, json.dumps(out[name]), flush=True)
    if args.grad:
        s = SolverSettings(fixed_periods=args.grad_periods)

        def mpa(ehr):
            m = eqx_replace(model, ehr)
            return jnp.mean(simulate(m, settings=s).p[:, 1, 0]) / MMHG

        fwd = jax.jit(mpa)
        g = jax.jit(jax.grad(mpa))
        jax.block_until_ready(fwd(model.ehr))
        jax.block_until_ready(g(model.ehr))
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(model.ehr))
        t_f = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(g(model.ehr))
        t_g = time.perf_counter() - t0
        out["grad"] = {"periods": args.grad_periods, "forward_s": t_f, "grad_s": t_g,
                       "ratio": t_g / t_f, "peak_rss_mb": peak_rss_mb()}
        print("grad", json.dumps(out["grad"]), flush=True)


def eqx_replace(model, ehr):
    import equinox as eqx

    return eqx.tree_at(lambda m: m.ehr, model, ehr)


if __name__ == "__main__":
    main()
