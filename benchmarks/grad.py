"""Benchmark: gradient of mean MPA pressure w.r.t. every lesion parameter vs one forward run.

Case d on the reference network (Colebank et al. 2021: `inputs/normotensive`,
`lesions.csv`, `QIN.dat`; COLEBANK2021 convention, fast tree outlet) or, with
`--builtin`, on the built-in network. Two configurations, each in its own subprocess
so that its peak resident memory is its own:

- `forward`: `jax.jit(simulate)` of `--periods` fixed periods, mean MPA pressure;
- `grad`: `jax.jit(jax.value_and_grad(mPAP))` w.r.t. θ = (ring severities, web
  K_perm) — all lesions — through the same run (reverse mode, the solver's
  two-level checkpointing).

For each: compile time, first call, the best of `--repeat` calls (steady-state
time), peak RSS (which includes XLA's compilation: also reported just after the
compile), XLA's buffer account of the compiled run (temporaries + arguments +
outputs, `memory_analysis()`: the run's own memory) and the machine's load average.
Between compiling and running, the compiler's freed heap is handed back to the OS
(`cte_jax._host.release_host_memory`, as `SensitivityProblem.jacobian` does;
`--no-release` skips it). The ratio grad / forward is the `gradient_cost` of
`cte-jax select` (forward included: value_and_grad).

Usage:
    python benchmarks/grad.py [--shared ../shared] [--builtin] [--periods 2]
        [--steps 16384] [--samples 256] [--checkpoint two-level|samples] [--repeat 2]
        [--no-release] [--json out.json]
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


def _current_rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _case(opts):
    import cte_jax  # noqa: F401
    from cte_jax.case_model import scenario

    if opts.builtin:
        return scenario("d", steps_per_period=opts.steps), "built-in network"
    from cte_jax.commands.sweep import _base

    inputs = Path(opts.shared) / "data" / "colebank2021" / "inputs"
    ns = argparse.Namespace(network=str(inputs / "normotensive"), inflow=str(inputs / "QIN.dat"),
                            lesions=None, convention=None, dt=None)
    base, lesions, inflow, conv = _base(ns)
    cm = scenario("d", base, lesions, inflow=inflow, steps_per_period=opts.steps,
                  convention=conv, outlet_kind="fast")
    return cm, "reference network (Colebank 2021)"


def _part(opts) -> dict:
    import jax
    import jax.numpy as jnp

    from cte_jax.sensitivity import SensitivityProblem, case_parameters
    from cte_jax.solver import SolverSettings

    t0 = time.perf_counter()
    cm, where = _case(opts)
    jax.block_until_ready(cm.model)
    t_build = time.perf_counter() - t0
    block = 32 if opts.samples % 32 == 0 else 1
    settings = SolverSettings(steps_per_period=opts.steps, samples_per_period=opts.samples,
                              block_samples=block, fixed_periods=opts.periods,
                              checkpoint=True if opts.checkpoint == "two-level" else opts.checkpoint)
    ps = case_parameters(cm, ("severity", "k_perm"))
    prob = SensitivityProblem(ps, settings)
    th = jnp.asarray(ps.theta0)
    if opts.part == "forward":
        fn = jax.jit(lambda t: prob.outputs(t)[0])
    else:
        fn = jax.jit(jax.value_and_grad(lambda t: prob.outputs(t)[0]))
    t0 = time.perf_counter()
    compiled = fn.lower(th).compile()
    t_compile = time.perf_counter() - t0
    rss_compile = _peak_rss_mb()
    if opts.release:
        from cte_jax._host import release_host_memory

        release_host_memory()
    rss_released = _current_rss_mb()
    try:  # XLA's own account of the run's buffers (CPU/GPU backends provide it)
        ma = compiled.memory_analysis()
        temp_mb = (ma.temp_size_in_bytes + ma.argument_size_in_bytes
                   + ma.output_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 - optional diagnostics only
        temp_mb = None
    fn = compiled
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(th))
    t_first = time.perf_counter() - t0
    best = best_cpu = float("inf")
    for _ in range(opts.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(th))
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    res = {"part": opts.part, "network": where, "n_vessels": cm.model.n_vessels,
           "n_parameters": ps.size, "build_s": t_build, "compile_s": t_compile,
           "first_call_s": t_first, "run_s": best, "run_cpu_s": best_cpu,
           "checkpoint": opts.checkpoint, "peak_rss_mb": _peak_rss_mb(),
           "peak_rss_after_compile_mb": rss_compile, "rss_before_run_mb": rss_released,
           "released": opts.release, "xla_buffers_mb": temp_mb,
           "load_avg_1min": os.getloadavg()[0]}
    if opts.part == "forward":
        res["mpap_mmhg"] = float(out)
    else:
        res["mpap_mmhg"] = float(out[0])
        g = out[1]
        res["grad_finite"] = bool(jnp.all(jnp.isfinite(g)))
        res["grad_max_abs"] = float(jnp.max(jnp.abs(g)))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--builtin", action="store_true", help="the built-in network instead")
    ap.add_argument("--periods", type=int, default=2, help="fixed periods (default 2)")
    ap.add_argument("--steps", type=int, default=16384, help="steps per period (16384)")
    ap.add_argument("--samples", type=int, default=256, help="samples per period (256)")
    ap.add_argument("--checkpoint", choices=("two-level", "samples"), default="two-level",
                    help="SolverSettings.checkpoint (default two-level)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-release", dest="release", action="store_false",
                    help="keep the compiler's freed heap (no malloc_trim before the run)")
    ap.add_argument("--part", choices=("forward", "grad"), default=None, help=argparse.SUPPRESS)
    opts = ap.parse_args()
    if opts.part is not None:
        print(json.dumps(_part(opts)))
        return
    results = {}
    for part in ("forward", "grad"):
        cmd = [sys.executable, __file__, "--part", part, "--shared", opts.shared, "--periods",
               str(opts.periods), "--steps", str(opts.steps), "--samples", str(opts.samples),
               "--repeat", str(opts.repeat), "--checkpoint", opts.checkpoint]
        cmd += ["--builtin"] if opts.builtin else []
        cmd += [] if opts.release else ["--no-release"]
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if p.returncode:
            sys.exit(f"{part} failed:\n{p.stderr[-3000:]}")
        results[part] = json.loads(p.stdout.strip().splitlines()[-1])
        r = results[part]
        print(f"{part:>8}: {r['network']}, {r['n_vessels']} vessels, {opts.periods} periods at "
              f"T/{opts.steps}: build {r['build_s']:.1f} s, compile {r['compile_s']:.1f} s, "
              f"run {r['run_s']:.2f} s, peak RSS {r['peak_rss_mb']:.0f} MiB (after "
              f"compile {r['peak_rss_after_compile_mb']:.0f}, before the run "
              f"{r['rss_before_run_mb']:.0f}{'' if r['released'] else ' not released'}), XLA buffers "
              f"{r['xla_buffers_mb'] or float('nan'):.0f} MiB (load {r['load_avg_1min']:.1f})")
    f, g = results["forward"], results["grad"]
    ratio = g["run_s"] / f["run_s"]
    ratio_cpu = g["run_cpu_s"] / f["run_cpu_s"]
    print(f"gradient of mPAP w.r.t. {g['n_parameters']} lesion parameters: {ratio:.2f}x the "
          f"forward run wall, {ratio_cpu:.2f}x CPU (goal <= 5x; {opts.checkpoint}), XLA buffers {g['xla_buffers_mb'] or float('nan'):.0f} MiB, "
          f"peak RSS {g['peak_rss_mb']:.0f} MiB (goal <= 2048 MiB); "
          f"mPAP forward {f['mpap_mmhg']:.6f} vs grad pass {g['mpap_mmhg']:.6f} mmHg")
    results["ratio"] = ratio
    results["ratio_cpu"] = ratio_cpu
    if opts.json:
        Path(opts.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
