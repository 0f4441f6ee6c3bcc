"""Benchmark: the reference normotensive network (Colebank et al. 2021).

Side by side, each configuration in its own subprocess (so that its peak resident
memory is its own): the exact structured-tree outlet (block-FFT convolution) and the
fast pole–residue outlet at dt = T/16384 (the reference), the fast outlet without the
harmonic correction, and the fast outlet at the CFL-limited dt = T/8192; for each the
outlet precompute (trees, kernels/fits), compile time, time per period, time to the
periodic steady state (reference convergence test), peak RSS, XLA's temporary buffer
size, the errors against `../shared/reference/normotensive` and against the exact run,
and the speed-up against the reference solver's recorded 9 min 44 s (7 periods, 2-core
x86-64, one core per run). `--grad`: `jax.grad` of the mean MPA mid pressure through a
run of `--grad-periods` fixed periods (checkpointed) with the fast outlet: (a) w.r.t.
the wall stiffness Eh/r0 of every vessel and the outlet's direct terms and residues,
(b) end to end w.r.t. (k3^la, Z_trm, k3^sa) through the tree impedance and the fit.

Each timed run is repeated (`--repeat`, after the compile) and the best time is kept,
as wall-clock and as this process's CPU time (less sensitive to other processes on a
shared machine; XLA runs these small kernels on one thread); the load average is
recorded next to each result. Each forward configuration also times a warm start
(`simulate(..., initial=sol.final_state)`) continuing its converged run.

Usage:
    python benchmarks/simulate.py [--shared ../shared] [--only NAME ...] [--grad]
        [--grad-periods 7] [--repeat 2] [--json results.json]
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

REFERENCE_SECONDS = 9 * 60 + 44
CONFIGS = {
    "exact": dict(kind="exact", steps=16384),
    "fast": dict(kind="fast", steps=16384),
    "fast_pure_iir": dict(kind="fast", steps=16384, n_corrected=0),
    "fast_dt8192": dict(kind="fast", steps=8192),
    "exact_dt8192": dict(kind="exact", steps=8192),
    "resistance_floor": dict(kind="resistance", steps=16384),
}
"""`resistance_floor`: each tree replaced by its DC resistance 1/Y_0 (not the model: the
cost of the solver core without any outlet dynamics; its errors are not meaningful)."""
GRADS = ("grad_solver", "grad_end_to_end")


def peak_rss_mb() -> float:
    """Peak resident set size of this process (MiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _setup(shared: Path):
    import numpy as np

    import cte_jax  # noqa: F401
    from cte_jax.inflow import Inflow
    from cte_jax.io.reference_text import read_reference_inputs

    inputs = shared / "data" / "colebank2021" / "inputs"
    q = np.loadtxt(inputs / "QIN.dat")
    inflow = Inflow.from_samples(q[:-1], 0.85)
    return read_reference_inputs(inputs / "normotensive"), inflow


def _outlet(inp, inflow, steps, **kw):
    from cte_jax.model import tree_outlet

    par = inp.parameters
    return tree_outlet(
        inp.network, inflow=inflow, steps_per_period=steps,
        k_sa=kw.pop("k_sa", (par["fs1"], par["fs2"], par["fs3"])), z_trm=kw.pop("z_trm", par["Z0"]),
        alpha=par["alpha"], beta=par["beta"], r_min=par["rm"], convention="colebank2021", **kw,
    )


def _resistance(inp):
    import jax.numpy as jnp
    import numpy as np

    from cte_jax.conventions import COLEBANK2021
    from cte_jax.outlets import Resistance
    from cte_jax.tree import StructuredTree, root_impedance

    par = inp.parameters
    r = np.asarray(inp.network.radius)[np.asarray(inp.network.terminals)]
    tree = StructuredTree(
        jnp.asarray(r), *(jnp.full(r.shape, par[k]) for k in ("fs1", "fs2", "fs3", "Z0")),
        alpha=par["alpha"], beta=par["beta"], r_min=par["rm"],
    )
    z0 = jnp.real(root_impedance(tree, 1, 0.85, convention=COLEBANK2021)[:, 0])
    return Resistance(z0)


def _temp_mb(compiled) -> float | None:
    try:
        return compiled.memory_analysis().temp_size_in_bytes / 2**20
    except Exception:  # not available on every backend
        return None


def run_config(name: str, shared: Path, repeat: int) -> dict:
    """One forward configuration (in this process)."""
    import jax
    import numpy as np

    from cte_jax.model import reference_model
    from cte_jax.solver import SolverSettings, simulate

    cfg = dict(CONFIGS[name])
    kind, steps = cfg.pop("kind"), cfg.pop("steps")
    inp, inflow = _setup(shared)
    t0 = time.perf_counter()
    if kind == "resistance":
        outlet = jax.block_until_ready(_resistance(inp))
    else:
        outlet = jax.block_until_ready(_outlet(inp, inflow, steps, kind=kind, **cfg))
    t_outlet = time.perf_counter() - t0
    model = reference_model(inp, inflow, steps_per_period=steps, outlet=outlet)
    settings = SolverSettings(steps_per_period=steps)
    fn = jax.jit(lambda m: simulate(m, settings=settings))
    t0 = time.perf_counter()
    compiled = fn.lower(model).compile()
    t_compile = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        sol = jax.block_until_ready(compiled(model))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_run = min(times)
    periods = int(sol.periods)
    # Warm start: continue the converged run from its final state (same compiled
    # structure with an initial-state argument).
    warm_fn = jax.jit(lambda m, s0: simulate(m, settings=settings, initial=s0))
    t0 = time.perf_counter()
    warm_c = warm_fn.lower(model, sol.final_state).compile()
    t_compile_warm = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    warm = jax.block_until_ready(warm_c(model, sol.final_state))
    t_warm, c_warm = time.perf_counter() - t0, time.process_time() - c0
    warm_diff = float(np.abs(np.asarray(warm.p_mmhg()) - np.asarray(sol.p_mmhg())).max())
    p = np.asarray(sol.p_mmhg())
    ref = np.load(shared / "reference" / "normotensive" / "all_vessels_final_period.npz")
    rp = ref["p_mmHg"].astype(float)
    qm = np.asarray(sol.q)[:, 1]
    qr = ref["q_mls"][:, 1].astype(float)
    term = list(model.network.terminals)
    qt = np.asarray(sol.q)[:, 2, term].mean(0)
    qrt = ref["q_mls"][:, 2, term].astype(float).mean(0)
    out = {
        "config": name,
        "outlet": kind,
        "steps_per_period": steps,
        "outlet_precompute_s": t_outlet,
        "compile_s": t_compile,
        "run_s": t_run,
        "run_s_all": times,
        "run_cpu_s_all": cpu,
        "periods": periods,
        "status": int(sol.status),
        "s_per_period": t_run / periods,
        "cpu_s_per_period": min(cpu) / periods,
        "warm_start": {"periods": int(warm.periods), "converged": bool(warm.converged),
                       "run_s": t_warm, "cpu_s": c_warm, "compile_s": t_compile_warm,
                       "max_abs_diff_vs_cold_mmHg": warm_diff},
        "speedup_run_vs_reference": REFERENCE_SECONDS / t_run,
        "speedup_end_to_end_vs_reference": REFERENCE_SECONDS / (t_run + t_compile + t_outlet),
        "peak_rss_mb": peak_rss_mb(),
        "xla_temp_mb": _temp_mb(compiled),
        "mpa_mid_mean_mmHg": float(p[:, 1, 0].mean()),
        "ref_mpa_mid_mean_mmHg": float(rp[:, 1, 0].mean()),
        "rmse_vs_ref_mmHg": [float(np.sqrt(np.mean((p[:, 1, v] - rp[:, 1, v]) ** 2)))
                             for v in (0, 1, 2)],  # fmt: skip
        "lpa_fraction_err": float(abs(qm[:, 1].mean() / qm[:, 0].mean()
                                      - qr[:, 1].mean() / qr[:, 0].mean())),  # fmt: skip
        "terminal_flow_rel_l2": float(np.linalg.norm(qt - qrt) / np.linalg.norm(qrt)),
        "loadavg": os.getloadavg(),
    }
    np.save(Path(os.environ.get("CTE_BENCH_DIR", ".")) / f"bench_p_{name}.npy", p)
    return out


def run_grad(name: str, shared: Path, periods: int, repeat: int, checkpoint: str = "two-level",
             samples: int = 1024) -> dict:
    """Forward and reverse mode through `periods` fixed periods (fast outlet)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from cte_jax.model import Model, reference_model
    from cte_jax.solver import SolverSettings, simulate
    from cte_jax.units import MMHG
    from cte_jax.wall import StiffnessLaw

    inp, inflow = _setup(shared)
    par = inp.parameters
    steps = 16384
    settings = SolverSettings(steps_per_period=steps, fixed_periods=periods,
                              samples_per_period=samples,
                              checkpoint=True if checkpoint == "two-level" else checkpoint)
    outlet0 = _outlet(inp, inflow, steps)
    model0 = reference_model(inp, inflow, steps_per_period=steps, outlet=outlet0)
    if name == "grad_solver":
        theta = (model0.ehr, model0.outlet.direct, model0.outlet.residues)

        def loss(th):
            ehr, d, r = th
            m = eqx.tree_at(lambda m: (m.ehr, m.outlet.direct, m.outlet.residues), model0,
                            (ehr, d, r))
            return jnp.mean(simulate(m, settings=settings).p[:, 1, 0]) / MMHG
    else:
        theta = jnp.array([par["f3"], jnp.log(par["Z0"]), par["fs3"]])
        poles = outlet0.poles

        def loss(th):
            out = _outlet(inp, inflow, steps, k_sa=(par["fs1"], par["fs2"], th[2]),
                          z_trm=jnp.exp(th[1]), poles=poles)
            m = Model.build(inp.network, outlet=out, inflow=inflow,
                            stiffness=StiffnessLaw(par["f1"], par["f2"], th[0]),
                            convention="colebank2021")
            return jnp.mean(simulate(m, settings=settings).p[:, 1, 0]) / MMHG

    fwd = jax.jit(loss).lower(theta).compile()
    t0 = time.perf_counter()
    grad = jax.jit(jax.grad(loss)).lower(theta).compile()
    t_compile_grad = time.perf_counter() - t0
    tf, tg, cf, cg = [], [], [], []
    # Alternate forward and reverse runs so that both see the same machine load.
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fwd(theta))
        tf.append(time.perf_counter() - t0)
        cf.append(time.process_time() - c0)
        if not tg:
            rss_fwd = peak_rss_mb()
        t0, c0 = time.perf_counter(), time.process_time()
        g = jax.block_until_ready(grad(theta))
        tg.append(time.perf_counter() - t0)
        cg.append(time.process_time() - c0)
    finite = all(bool(jnp.all(jnp.isfinite(jnp.abs(x)))) for x in jax.tree_util.tree_leaves(g))
    return {
        "config": name,
        "periods": periods,
        "checkpoint": checkpoint,
        "samples_per_period": samples,
        "forward_s": min(tf),
        "grad_s": min(tg),
        "forward_s_all": tf,
        "grad_s_all": tg,
        "ratio": min(tg) / min(tf),
        "forward_cpu_s_all": cf,
        "grad_cpu_s_all": cg,
        "ratio_cpu": min(cg) / min(cf),
        "compile_grad_s": t_compile_grad,
        "peak_rss_mb_after_forward": rss_fwd,
        "peak_rss_mb": peak_rss_mb(),
        "xla_temp_mb_forward": _temp_mb(fwd),
        "xla_temp_mb_grad": _temp_mb(grad),
        "grad_finite": finite,
        "loadavg": os.getloadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[1].parent / "shared"))
    ap.add_argument("--only", nargs="*", default=None, help=f"subset of {list(CONFIGS)}")
    ap.add_argument("--grad", action="store_true")
    ap.add_argument("--grad-periods", type=int, default=7)
    ap.add_argument("--grad-checkpoint", choices=("two-level", "samples"), default="two-level",
                    help="SolverSettings.checkpoint of the gradient runs")
    ap.add_argument("--grad-samples", type=int, default=1024,
                    help="samples per period of the gradient runs")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", default=None, help="write all results to this file")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    shared = Path(args.shared)
    if args.child is not None:
        if args.child in CONFIGS:
            res = run_config(args.child, shared, args.repeat)
        else:
            res = run_grad(args.child, shared, args.grad_periods, args.repeat,
                           args.grad_checkpoint, args.grad_samples)
        print("RESULT " + json.dumps(res), flush=True)
        return
    import jax

    names = list(args.only) if args.only is not None else list(CONFIGS)
    if args.grad:
        names += [g for g in GRADS if g not in names]
    import tempfile

    import numpy as np

    results = {"jax": jax.__version__, "cpus": os.cpu_count(), "machine": os.uname().machine}
    tmp = tempfile.mkdtemp(prefix="cte_bench_")
    os.environ["CTE_BENCH_DIR"] = tmp
    for name in names:
        cmd = [sys.executable, __file__, "--child", name, "--shared", str(shared),
               "--repeat", str(args.repeat), "--grad-periods", str(args.grad_periods),
               "--grad-checkpoint", args.grad_checkpoint, "--grad-samples", str(args.grad_samples)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not line:
            print(f"{name}: failed\n{proc.stderr[-3000:]}", flush=True)
            continue
        results[name] = json.loads(line[0][7:])
        print(name, json.dumps(results[name]), flush=True)
    exact = Path(tmp) / "bench_p_exact.npy"
    if exact.exists():
        pe = np.load(exact)
        for name in CONFIGS:
            f = Path(tmp) / f"bench_p_{name}.npy"
            if name != "exact" and f.exists() and name in results:
                pf = np.load(f)
                d = pf[:, 1, 0] - pe[:, 1, 0]
                results[name]["vs_exact_16384"] = {
                    "mpa_mean_diff_mmHg": float(d.mean()),
                    "mpa_max_abs_diff_mmHg": float(np.abs(d).max()),
                    "mpa_rmse_mmHg": float(np.sqrt(np.mean(d**2))),
                    "all_vessels_max_abs_diff_mmHg": float(np.abs(pf - pe).max()),
                }
                print(name, "vs exact", json.dumps(results[name]["vs_exact_16384"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
