"""Benchmark: Levenberg–Marquardt steps of `fit` with the dense vs the linearised step Jacobian.

The problem of notebook 05 (`examples/05_inference.py`, whose per-size choices of
θ, truth and bounds `_part` repeats: keep the two in step): case d of the built-in
network, θ = (severity[0], k3), truth θ₀ × (1.03, 1.2) (or `--small`, the
notebook's 9-vessel network, θ = (severity[0], z_trm[other]) around 1e10, truth
× (0.9, 2)); synthetic MPA data (mean, systolic, diastolic pressure, the waveform,
the LPA/RPA split) made at the truth without noise, the fit started at θ₀. Each
configuration runs in its own subprocess so that its peak resident memory is its
own:

- `dense`: `fit(…, step_jacobian="dense")` — each evaluation computes r and the
  m × p Jacobian in one forward-mode pass (p batched tangents);
- `linearize`: `fit(…, step_jacobian="linearize")` — optimistix's `jax.linearize`,
  which stores the tangent linearisation of every time step.

Both run `--max-steps` steps of the solver's jitted loop (`_solve`, compiled ahead
of time so compile and run are timed apart) and report XLA's buffer account of the
compiled loop (temporaries + arguments + outputs, `memory_analysis()`), peak RSS,
and the iterate reached; the two iterates must agree (same steps).

Usage:
    python benchmarks/fit.py [--small] [--periods 2] [--steps 16384] [--samples 256]
        [--max-steps 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _problem(opts):
    import numpy as np

    import cte_jax  # noqa: F401  (float64)
    from cte_jax.case_model import case_model, scenario
    from cte_jax.inflow import Inflow
    from cte_jax.network import Network
    from cte_jax.scenarios import Lesion, build_case
    from cte_jax.solver import SolverSettings

    if opts.small:  # the notebook's reduced size
        period = 0.85
        t = np.arange(128) * period / 128
        inflow = Inflow.from_samples(60.0 + 40.0 * np.sin(2 * np.pi * t / period) ** 3, period)
        net = Network.build([3.0, 2.5, 2.0, 1.5, 1.2, 1.0, 1.1, 1.3, 0.9],
                            [0.8, 0.55, 0.6, 0.3, 0.32, 0.28, 0.58, 0.4, 0.35],
                            [[1, 2], [3, 4, 5], [6], [], [], [], [7, 8], [], []],
                            points_per_cm=4)
        lesions = (Lesion("ring", 0, 0.8), Lesion("ring", 6, 0.85), Lesion("web", 3, 0.01),
                   Lesion("web", 4, 0.02), Lesion("web", 7, 0.008))
        cm = case_model(build_case(net, "d", lesions), inflow=inflow,
                        steps_per_period=opts.steps)
        where = "9-vessel synthetic network"
    else:
        cm = scenario("d", steps_per_period=opts.steps)
        where = "built-in network"
    block = 16 if opts.samples % 16 == 0 else 1
    settings = SolverSettings(steps_per_period=opts.steps, samples_per_period=opts.samples,
                              block_samples=block, fixed_periods=opts.periods)
    return cm, settings, where


def _part(opts) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cte_jax.commands.infer import make_fit_problem, select_parameters
    from cte_jax.sensitivity import SensitivityProblem, case_parameters
    from cte_jax.treatment.inference import BoundTransform, _solve

    cm, settings, where = _problem(opts)
    ps = case_parameters(cm, ("severity", "k_la", "z_trm"), steps_per_period=opts.steps)
    if opts.small:  # the notebook's choices per size
        idx = select_parameters(ps, ["severity[0]", "z_trm[other]"])
        start = np.array([ps.theta0[idx[0]], 1e10])
        truth = start * np.array([0.9, 2.0])
        lower, upper = np.array([0.0, 1e5]), np.array([0.99, 1e12])
    else:
        idx = select_parameters(ps, ["severity[0]", "k3_la"])
        start = ps.theta0[idx]
        truth = start * np.array([1.03, 1.2])
        lower, upper = np.array([0.0, 0.0]), np.array([0.99, np.inf])
    prob = SensitivityProblem(ps, settings)
    _, _, predictions = make_fit_problem(prob, idx, {"mpap": (0.0, 1.0)})
    pred = {k: np.asarray(v) for k, v in jax.jit(predictions)(jnp.asarray(truth)).items()}
    sigma = {"mpap": 0.3, "p_sys": 0.5, "p_dia": 0.5, "p_mpa": 0.5, "lpa_fraction": 0.005}
    residual, targets, _ = make_fit_problem(
        prob, idx, {k: (pred[k], s) for k, s in sigma.items()})
    transform = BoundTransform.from_bounds(lower, upper, start)
    u0 = transform.to_unconstrained(jnp.asarray(start))
    call = (residual, transform, u0, None, 1e-10, 1e-10, opts.max_steps, opts.part, False)
    t0 = time.perf_counter()
    compiled = _solve.lower(*call).compile()
    t_compile = time.perf_counter() - t0
    rss_compile = _peak_rss_mb()
    try:  # XLA's own account of the loop's buffers
        ma = compiled.compiled.memory_analysis() if hasattr(compiled, "compiled") else \
            compiled.memory_analysis()
        xla_mb = (ma.temp_size_in_bytes + ma.argument_size_in_bytes
                  + ma.output_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 - optional diagnostics only
        xla_mb = None
    t0, c0 = time.perf_counter(), time.process_time()
    u, result, steps = jax.block_until_ready(compiled(*call))
    t_run, t_cpu = time.perf_counter() - t0, time.process_time() - c0
    theta = np.asarray(transform.to_theta(u))
    return {"part": opts.part, "network": where, "m": targets.size, "compile_s": t_compile,
            "run_s": t_run, "run_cpu_s": t_cpu, "steps": int(steps),
            "theta": theta.tolist(), "truth": truth.tolist(), "xla_buffers_mb": xla_mb,
            "peak_rss_after_compile_mb": rss_compile, "peak_rss_mb": _peak_rss_mb(),
            "load_avg_1min": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="the notebook's 9-vessel network")
    ap.add_argument("--periods", type=int, default=2, help="fixed periods (default 2)")
    ap.add_argument("--steps", type=int, default=16384, help="steps per period (16384)")
    ap.add_argument("--samples", type=int, default=256, help="samples per period (256)")
    ap.add_argument("--max-steps", type=int, default=3, help="LM steps (default 3)")
    ap.add_argument("--parts", nargs="+", default=["dense", "linearize"],
                    choices=("dense", "linearize"))
    ap.add_argument("--json", default=None)
    ap.add_argument("--part", choices=("dense", "linearize"), default=None,
                    help=argparse.SUPPRESS)
    opts = ap.parse_args()
    if opts.part is not None:
        print(json.dumps(_part(opts)))
        return
    results = {}
    for part in opts.parts:
        cmd = [sys.executable, __file__, "--part", part, "--periods", str(opts.periods),
               "--steps", str(opts.steps), "--samples", str(opts.samples),
               "--max-steps", str(opts.max_steps)] + (["--small"] if opts.small else [])
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if p.returncode:
            sys.exit(f"{part} failed:\n{p.stderr[-3000:]}")
        r = results[part] = json.loads(p.stdout.strip().splitlines()[-1])
        r["wall_s"] = time.perf_counter() - t0
        print(f"{part:>9}: {r['network']}, {opts.periods} periods at T/{opts.steps}, m = {r['m']}:"
              f" {r['steps']} LM steps compile {r['compile_s']:.1f} s, run {r['run_s']:.1f} s "
              f"({r['run_s'] / max(r['steps'], 1):.1f} s/step), XLA buffers "
              f"{r['xla_buffers_mb'] or float('nan'):.0f} MiB, peak RSS {r['peak_rss_mb']:.0f} MiB"
              f" (after compile {r['peak_rss_after_compile_mb']:.0f}); θ {r['theta']} "
              f"(load {r['load_avg_1min']:.1f})")
    if len(results) == 2:
        import numpy as np

        d, lin = results["dense"], results["linearize"]
        rel = float(np.max(np.abs(np.subtract(d["theta"], lin["theta"]))
                           / np.abs(lin["theta"])))
        print(f"linearize / dense: run {lin['run_s'] / d['run_s']:.2f}x, XLA buffers "
              f"{(lin['xla_buffers_mb'] or float('nan')) / (d['xla_buffers_mb'] or float('nan')):.1f}x,"
              f" peak RSS {lin['peak_rss_mb'] / d['peak_rss_mb']:.2f}x; iterates agree to "
              f"{rel:.1e} (relative)")
        results["theta_rel_diff"] = rel
    if opts.json:
        Path(opts.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
