"""Throughput of batched simulations on a multi-core CPU: one device vs one per core.

XLA runs one simulation's small kernels on a single thread, so a vmapped batch on one
CPU device uses one core. Split into several host devices (`jax_num_cpu_devices`,
what `cte-jax bpa --cpu-devices` sets) and sharded with `shard_map`, the batch runs on
every core. Each configuration runs in its own process (the device count is fixed
when JAX starts): one period (16384 steps) of the built-in normotensive network,
batch members differing in wall stiffness; compile time, run time (second call) and
time per member, and the largest difference of mean MPA pressure against the
one-device batch.

    python benchmarks/cpu_devices.py [--configs 1x0 1x2 1x4 2x2 2x4 2x8]

`DxB`: D CPU devices, batch B (B = 0: a single unbatched run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def child(n_dev: int, batch: int) -> dict:
    import jax

    jax.config.update("jax_num_cpu_devices", n_dev)
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    from cte_jax.case_model import scenario
    from cte_jax.solver import SolverSettings, simulate

    m = scenario("normotensive", steps_per_period=16384).model
    st = SolverSettings(steps_per_period=16384, samples_per_period=256, fixed_periods=1)

    def f(s):
        sol = simulate(eqx.tree_at(lambda q: q.ehr, m, m.ehr * s), settings=st)
        return sol.p_mean_mmhg()[1, m.network.topology.root]

    if batch == 0:
        g, x = jax.jit(f), jnp.asarray(1.0)
    else:
        mesh = Mesh(np.array(jax.devices()), ("b",))
        g = jax.jit(jax.shard_map(jax.vmap(f), mesh=mesh, in_specs=P("b"), out_specs=P("b"),
                                  check_vma=False))
        x = jax.device_put(jnp.linspace(0.95, 1.05, batch), NamedSharding(mesh, P("b")))
    t0 = time.perf_counter()
    c = g.lower(x).compile()
    tc = time.perf_counter() - t0
    jax.block_until_ready(c(x))
    t0 = time.perf_counter()
    r = jax.block_until_ready(c(x))
    tr = time.perf_counter() - t0
    return {"devices": n_dev, "batch": batch, "compile_s": tc, "run_s": tr,
            "per_member_s": tr / max(batch, 1), "mpap": np.atleast_1d(np.asarray(r)).tolist(),
            "loadavg": os.getloadavg()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="*", default=["1x0", "1x2", "1x4", "2x2", "2x4", "2x8"])
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        d, b = map(int, args.child.split("x"))
        print("RESULT " + json.dumps(child(d, b)), flush=True)
        return
    res = {}
    for cfg in args.configs:
        proc = subprocess.run([sys.executable, __file__, "--child", cfg], capture_output=True,
                              text=True)  # fmt: skip
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not line:
            print(f"{cfg}: failed\n{proc.stderr[-2000:]}", flush=True)
            continue
        res[cfg] = json.loads(line[0][7:])
    single = next((r["per_member_s"] for r in res.values() if r["batch"] == 0), None)
    print("| devices | batch | compile (s) | run (s) | s per member | throughput vs single |")
    print("|---|---|---|---|---|---|")
    for r in res.values():
        ratio = f"{single / r['per_member_s']:.2f}×" if single else "–"
        print(f"| {r['devices']} | {r['batch'] or '1 (unbatched)'} | {r['compile_s']:.1f} | "
              f"{r['run_s']:.2f} | {r['per_member_s']:.2f} | {ratio} |")
    ref = {r["batch"]: r["mpap"] for r in res.values() if r["devices"] == 1}
    diffs = [max(abs(a - b) for a, b in zip(r["mpap"], ref[r["batch"]], strict=True))
             for r in res.values() if r["devices"] > 1 and r["batch"] in ref]
    if diffs:
        print(f"max |Δ mean MPA pressure| sharded vs one device: {max(diffs):.1e} mmHg")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
