"""BPA search chunks in process vs on a Dask `LocalCluster` (issue 24).

One process builds case d of the built-in network, its treatment plan and warm start
(as `cte-jax bpa` does), then evaluates the same treatments

1. **in process**: `run_search` over this process's CPU devices (one per core, chunks
   of one treatment per device: `cte-jax bpa`'s default);
2. **cluster, cold cache**: `local:W` worker processes (one thread, one CPU device
   each, chunks of one treatment), an empty compilation cache: every worker compiles;
3. **cluster, warm cache**: the workers restarted (fresh processes), the same cache:
   every worker loads the program instead of compiling it.

Reported: treatments/s (in process: treatments / seconds computing, compilation
excluded; cluster: treatments / wall time of the search, worker start-up included, and
the steady state without the start-up), the ratio to in process (goal ≥ 0.9), worker
start-up (building the chunk program: compile or cache load), and the scheduling
overhead per chunk: worker seconds not spent computing or starting up, per chunk,
`(W · wall − Σ compute − Σ start-up) / chunks`. The results must equal the in-process
ones: bit for bit when each process has the same devices and chunk (here in process
one chunk of two over two devices, on the workers one treatment on one device: the
largest difference of any metric is reported; `tests/test_cluster.py` checks the bit
identity with `--cpu-devices 1 --chunk 1`).

    python benchmarks/cluster.py [--treatments 16] [--steps 16384] [--periods 1] [--workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--treatments", type=int, default=16, help="first rows of C(20, 3)")
    ap.add_argument("--steps", type=int, default=16384, help="steps per period (the reference)")
    ap.add_argument("--periods", type=int, default=1, help="fixed warm periods per treatment")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", metavar="FILE", help="also write the results here")
    ap.add_argument("--no-pin", dest="pin_first", action="store_false",
                    help="cold and warm runs with unpinned workers (default: pinned, as "
                    "`--scheduler local:N` does)")
    ap.add_argument("--compare-pinning", action="store_true",
                    help="then a third, warm-cache run with the other choice")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)
    import numpy as np

    from cte_jax.case_model import default_lesions, scenario
    from cte_jax.solver import SolverSettings
    from cte_jax.treatment import bpa, combination_weights, lesion_combinations, run_search
    from cte_jax.treatment.cluster import DaskChunks, Recipe, local_setup, open_client

    res: dict = {"machine": platform.processor() or platform.machine(),
                 "nproc": os.cpu_count(), "load_avg_start": os.getloadavg(),
                 "jax": jax.__version__, "steps_per_period": args.steps,
                 "periods": args.periods, "workers": args.workers}  # fmt: skip
    t0 = time.perf_counter()
    cm = scenario("d", None, default_lesions(), steps_per_period=args.steps, outlet_kind="fast")
    plan = bpa.make_plan(cm)
    pre = bpa.pre_treatment_state(plan, SolverSettings(steps_per_period=args.steps,
                                                       max_periods=4))  # fmt: skip
    settings = SolverSettings(steps_per_period=args.steps, fixed_periods=args.periods)
    fn = bpa.make_batch_metrics(plan, settings, initial=pre.final_state)
    n = plan.n_lesions
    w = combination_weights(lesion_combinations(n, 3), n)[: args.treatments]
    res["setup_s"] = time.perf_counter() - t0
    res["treatments"] = len(w)
    _log(f"setup {res['setup_s']:.1f} s; in process on {len(jax.devices())} devices …")

    with tempfile.TemporaryDirectory(prefix="cte-jax-cluster-bench-") as tmp:
        tmp = Path(tmp)
        ref = run_search(fn, w, chunk_size=len(jax.devices()), out_dir=tmp / "ref",
                         progress=False)  # fmt: skip
        res["in_process"] = {"devices": len(jax.devices()), "chunk": ref.stats["chunk_size"],
                             "compile_s": ref.stats["compile_s"], "run_s": ref.stats["run_s"],
                             "failed": int(ref.stats["n_failed"]),
                             "treatments_per_s": len(w) / ref.stats["run_s"]}  # fmt: skip
        _log(json.dumps(res["in_process"]))
        recipe = Recipe(bpa.make_batch_metrics, (plan, settings), {"initial": pre.final_state})
        with open_client(f"local:{args.workers}") as client:
            pinned = local_setup(f"local:{args.workers}", compile_cache=str(tmp / "cache"), pin=True)
            unpinned = dataclasses.replace(pinned, pin_cores=0)
            ex = DaskChunks(client, pinned if args.pin_first else unpinned)
            ex.prepare(recipe)
            labels = ["cold_cache", "warm_cache"] + (["warm_cache_other"] if args.compare_pinning else [])
            for label in labels:
                if label == "warm_cache_other":
                    ex.prepare(recipe, unpinned if args.pin_first else pinned)
                if label != "cold_cache":
                    client.restart()  # fresh worker processes; the cache stays
                ex.tasks = []
                out = tmp / label
                r = run_search(fn, w, chunk_size=1, out_dir=out, executor=ex, progress=False)
                same = (out / "bpa_results.csv").read_bytes() == ref.path.read_bytes()
                diff = max(float(np.nanmax(np.abs(r.metrics[k] - ref.metrics[k])))
                           for k in ref.metrics if ref.metrics[k].dtype.kind == "f")  # fmt: skip
                ok = [t for t in ex.tasks if "compute_s" in t]
                starts = [t["build_s"] for t in ok if t["build_s"] > 0]
                wall = r.stats["run_s"]
                compute = sum(t["compute_s"] for t in ok)
                n_workers = len({t["pid"] for t in ok})
                steady = wall - float(np.mean(starts)) if starts else wall
                entry = {
                    "pin_cores": ex.setup.pin_cores,
                    "wall_s": wall, "compute_s": compute, "workers_used": n_workers,
                    "startup_s": starts,
                    "treatments_per_s": len(w) / wall,
                    "steady_treatments_per_s": len(w) / steady,
                    "overhead_s_per_chunk": (n_workers * wall - compute - sum(starts)) / len(ok),
                    "identical_csv": same, "max_abs_diff": diff,
                    "failed": int(r.stats["n_failed"]),
                }  # fmt: skip
                entry["ratio_to_in_process"] = (entry["treatments_per_s"]
                                                / res["in_process"]["treatments_per_s"])
                entry["steady_ratio_to_in_process"] = (entry["steady_treatments_per_s"]
                                                       / res["in_process"]["treatments_per_s"])
                res[label] = entry
                _log(f"{label}: {json.dumps(entry)}")
    res["load_avg_end"] = os.getloadavg()
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
