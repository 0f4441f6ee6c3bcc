"""The cost of notebook 07 (calibrate Z_trm, k3 per region; rank BPA under the posterior).

    python benchmarks/uncertain_example_cost.py [--shared DIR] [--skip-gradient]

Measures, on the reference network of Colebank et al. (2021) (`DIR/data/colebank2021`,
default `../shared`; case d, `colebank2021` convention, Δt = T/16384, fast outlet
trees, one CPU device), the pieces of `examples/07_uncertain_bpa.py` at full size:

1. the case model and its periodic state (convergence loop);
2. one forward prediction of the targets with the `z_trm,k3_sa` parameters (2 periods
   from the periodic state, the outlet trees refitted inside, as `infer`): compile + run,
   then a second run;
3. one uncertain-ranking batch: a draw's case model and plan (host tree refits), its
   untreated run to the periodic state, and 2 (draw, treatment) members of the search
   (one per chunk: the first compiles);
4. one gradient of the NUTS potential for 1 chain (compile + run, then a second run) —
   last, because on the built-in network the vmapped gradient hung inside XLA.

Prints one line per stage and writes `uncertain_example_cost.json` next to this file
(times in s, `uptime` before and after). Estimates are for the notebook's full-size
settings (4 chains × 500 iterations × leapfrog steps per iteration; top 20 × 32 draws).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=os.environ.get("CTE_JAX_SHARED", str(HERE.parent.parent / "shared")))
    ap.add_argument("--skip-gradient", action="store_true")
    args = ap.parse_args()
    import cte_jax  # noqa: F401  (float64)
    from cte_jax import read_inflow
    from cte_jax.case_model import scenario
    from cte_jax.commands.infer import make_fit_problem, select_parameters
    from cte_jax.io import read_reference_network
    from cte_jax.scenarios import read_lesions
    from cte_jax.sensitivity import SensitivityProblem, case_parameters
    from cte_jax.solver import SolverSettings, simulate
    from cte_jax.treatment import bpa, combination_weights
    from cte_jax.treatment import uncertain as U
    from cte_jax.treatment.inference import BoundTransform
    from cte_jax.treatment.posterior import Prior, potential_energy, resolve_priors

    data = Path(args.shared) / "data" / "colebank2021"
    if not (data / "inputs" / "normotensive").exists():
        raise SystemExit(f"third-party data not found: {data}")
    rec: dict = {"uptime_start": _uptime(), "devices": len(jax.devices())}
    out = HERE / "uncertain_example_cost.json"

    def note(key, value):
        rec[key] = value
        print(f"{key}: {value}", flush=True)
        out.write_text(json.dumps(rec, indent=1) + "\n")

    steps = 16384
    t0 = time.perf_counter()
    base = read_reference_network(data / "inputs" / "normotensive")
    lesions = read_lesions(data / "lesions.csv")
    inflow = read_inflow(data / "inputs" / "QIN.dat", 0.85)
    cm = scenario("d", base, lesions, inflow=inflow, steps_per_period=steps,
                  convention="colebank2021", outlet_kind="fast")  # fmt: skip
    note("case_model_s", time.perf_counter() - t0)
    settings = SolverSettings(steps_per_period=steps, samples_per_period=256, block_samples=32,
                              fixed_periods=2)  # fmt: skip
    t0 = time.perf_counter()
    pre = jax.jit(lambda m: simulate(m, settings=settings.replace(fixed_periods=None)))(cm.model)
    note("periodic_start_s", time.perf_counter() - t0)
    note("periodic_start_periods", int(pre.periods))
    ps = case_parameters(cm, ("k3_sa", "z_trm"), steps_per_period=steps)
    idx = select_parameters(ps, ("z_trm", "k3_sa"))
    theta0 = np.asarray(ps.theta0[idx])
    note("parameters", [ps.names[i] for i in idx])
    note("n_outlets", len(base.terminals))
    prob = SensitivityProblem(ps, settings, initial=pre.final_state)
    _, _, predictions = make_fit_problem(prob, idx, {"mpap": (0.0, 1.0)})
    predict = jax.jit(predictions)
    t0 = time.perf_counter()
    y = jax.block_until_ready(predict(jnp.asarray(theta0)))
    note("prediction_first_s", time.perf_counter() - t0)
    t0 = time.perf_counter()
    jax.block_until_ready(predict(jnp.asarray(theta0 * 1.01)))
    note("prediction_second_s", time.perf_counter() - t0)
    note("nominal", {k: float(y[k]) for k in ("mpap", "p_sys", "p_dia", "lpa_fraction")})

    # one uncertain-ranking batch: one draw, 2 treatments
    vals = {ps.names[i]: float(ps.theta0[i]) * f for i, f in zip(idx, (1.5, 0.7, 2.0, 0.5))}
    t0 = time.perf_counter()
    plan = bpa.make_plan(U.draw_case_model(cm, vals))
    note("draw_model_and_plan_s", time.perf_counter() - t0)
    pre_settings = SolverSettings(steps_per_period=steps, max_periods=20)
    t0 = time.perf_counter()
    states, base_m, status = U.pre_treatment_states([plan], pre_settings)
    note("draw_untreated_run_s", time.perf_counter() - t0)
    note("draw_untreated_status", int(status[0]))
    treat = SolverSettings(steps_per_period=steps, max_periods=10)
    combos = np.array([[0, 1, 2], [0, 1, 8]])
    fn = U.make_draw_metrics(U.DrawStack.build([plan]), U.DrawStack.build(states), treat,
                             n_lesions=len(lesions))  # fmt: skip
    t0 = time.perf_counter()
    res = U.run_draw_search(fn, combination_weights(combos, len(lesions)), combos, 1,
                            chunk_size=1, progress=False)  # fmt: skip
    note("search_2_members_s", time.perf_counter() - t0)
    note("search_stats", {k: v for k, v in res.stats.items() if isinstance(v, (int, float))})

    if not args.skip_gradient:
        meas = {k: (float(y[k]), 2.0) for k in ("mpap", "p_sys", "p_dia")}
        meas["lpa_fraction"] = (float(y["lpa_fraction"]), 0.02)
        residual, _, _ = make_fit_problem(prob, idx, meas)
        pri = [Prior("loguniform", lower=t / 10, upper=t * 10) for t in theta0]
        pset, lo, hi = resolve_priors(pri, None, None, len(idx))
        tr = BoundTransform.from_bounds(lo, hi, theta0)
        u0 = tr.to_unconstrained(jnp.asarray(theta0))
        g = jax.jit(jax.vmap(jax.value_and_grad(
            lambda u: potential_energy(residual, u, tr, pset, None))))  # fmt: skip
        t0 = time.perf_counter()
        jax.block_until_ready(g(u0[None]))
        note("gradient_1chain_first_s", time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(g(u0[None] + 0.01))
        note("gradient_1chain_second_s", time.perf_counter() - t0)
    note("uptime_end", _uptime())


if __name__ == "__main__":
    main()
