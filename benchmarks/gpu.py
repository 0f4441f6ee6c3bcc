"""The whole BPA search on one accelerator, against the CPU in the same run (issue 21).

One command that answers "how long does the exhaustive virtual-BPA search take on this
GPU, and does it agree with the CPU?":

1. **device run**: `cte-jax bpa` (a fresh process, as a user runs it) on the default JAX
   backend — the GPU when `pip install -e ".[cuda]"` found one — with every treatment in
   one chunk (`--chunk`, default all: one vmapped batch). A chunk that does not fit in
   the device's memory (XLA's `RESOURCE_EXHAUSTED` / out of memory) is retried at half
   the size, and the script says so, until it fits.
2. **CPU run**: the same command with `JAX_PLATFORMS=cpu` on `--cpu-check K` of those
   treatments (evenly spread over the list, the first and the last included), its
   default chunking over the CPU cores.

Printed (and written with `--json FILE`): the device, the chunk that ran, the command's
wall time, its setup, the search's compile time and run time, treatments/s on the
device and on the CPU (from each search's own run time, compilation excluded) and their
ratio, the largest difference of any metric between the two over the checked
treatments (and of mPAP alone), and the failed treatments of each run (a failed run is
reported as failed; its numbers are not used).

    pip install -e ".[cuda]"                       # once, on the GPU machine
    python benchmarks/gpu.py                       # built-in network, all C(n, 3)
    python benchmarks/gpu.py --network ../shared/data/colebank2021/inputs \\
        --inflow ../shared/data/colebank2021/inputs/QIN.dat --cpu-check 8
    python benchmarks/gpu.py --treatments 64 --chunk 64 --bpa-args "--periods 2"

The options after `--bpa-args` go to both runs unchanged (e.g. `--dt`, `--periods`,
`--scenario`); `--launcher FILE.py` runs `python FILE.py bpa …` instead of
`python -m cte_jax.cli bpa …` (the tests use it to put a small network in place).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OOM_MARKERS = ("RESOURCE_EXHAUSTED", "out of memory", "Out of memory", "OOM")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--network", metavar="DIR", help="reference network directory (bpa --network)")
    ap.add_argument("--inflow", metavar="FILE", help="inflow file (with --network)")
    ap.add_argument("--k", type=int, default=3, help="lesions per treatment (default 3)")
    ap.add_argument("--treatments", type=int, default=None, metavar="N",
                    help="the first N treatments of C(n, k) (default all)")
    ap.add_argument("--combos", metavar="FILE",
                    help="the treatments to run (bpa --combos); overrides --treatments")
    ap.add_argument("--chunk", type=int, default=None,
                    help="treatments per batch on the device (default all in one)")
    ap.add_argument("--cpu-check", type=int, default=8, metavar="K",
                    help="treatments also run on the CPU for the comparison (default 8; 0: none)")
    ap.add_argument("--bpa-args", default="", metavar="'ARGS'",
                    help="more options for both bpa runs, one quoted string")
    ap.add_argument("--launcher", metavar="FILE.py",
                    help="run `python FILE.py bpa …` instead of `python -m cte_jax.cli bpa …`")
    ap.add_argument("--timeout", type=float, default=None, metavar="S",
                    help="give up on a run after S seconds")
    ap.add_argument("--json", metavar="FILE", help="also write the results here (new file)")
    args = ap.parse_args(argv)
    if args.network and not args.inflow:
        ap.error("--network needs --inflow")
    for name in ("treatments", "chunk"):
        v = getattr(args, name)
        if v is not None and v < 1:
            ap.error(f"--{name} must be ≥ 1, got {v}")
    if args.cpu_check < 0:
        ap.error(f"--cpu-check must be ≥ 0, got {args.cpu_check}")
    if args.json and Path(args.json).exists():
        ap.error(f"--json {args.json} exists; not overwriting it")
    if args.launcher and not Path(args.launcher).is_file():
        ap.error(f"--launcher {args.launcher}: no such file")
    return args


def _n_lesions(args: argparse.Namespace) -> int:
    """Lesions of the scenario's network (to list C(n, k) for `--treatments`)."""
    if args.network:
        from cte_jax.scenarios import read_lesions

        p = Path(args.network)
        for d in (p, p.parent, p.parent.parent):
            if (d / "lesions.csv").is_file():
                return len(read_lesions(d / "lesions.csv"))
        raise SystemExit(f"gpu.py: no lesions.csv in or above {p}")
    from cte_jax.case_model import default_lesions

    return len(default_lesions())


def write_combos(path: Path, rows: np.ndarray) -> None:
    k = rows.shape[1]
    head = ",".join(f"lesion_{i + 1}" for i in range(k))
    path.write_text(head + "\n" + "\n".join(",".join(str(int(x)) for x in r) for r in rows) + "\n")


def read_combos(path: Path) -> np.ndarray:
    rows = []
    for ln in Path(path).read_text().splitlines():
        s = ln.strip()
        if not s or s.startswith("#") or not s.split(",")[0].strip().lstrip("-").isdigit():
            continue
        rows.append(sorted(int(x) for x in s.split(",")))
    return np.asarray(rows, dtype=np.int64)


def check_rows(n_rows: int, k: int) -> np.ndarray:
    """`k` row indices evenly spread over `n_rows`, first and last included."""
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, n_rows - 1, min(k, n_rows))).astype(np.int64))


def _command(args: argparse.Namespace) -> list[str]:
    head = [sys.executable, args.launcher] if args.launcher else [sys.executable, "-m", "cte_jax.cli"]
    cmd = [*head, "bpa", "--k", str(args.k), "--no-figures"]
    if args.network:
        cmd += ["--network", args.network, "--inflow", args.inflow]
    return cmd + shlex.split(args.bpa_args)


def run_bpa(cmd: list[str], out: Path, env: dict, timeout: float | None) -> dict:
    """One `cte-jax bpa` run: its wall time, return code, stderr tail and summary."""
    t0 = time.perf_counter()
    try:
        r = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, env=env,
                           timeout=timeout)  # fmt: skip
        rc, err = r.returncode, r.stderr
    except subprocess.TimeoutExpired:
        rc, err = None, f"gave up after {timeout} s (--timeout)"
    wall = time.perf_counter() - t0
    res = {"returncode": rc, "wall_s": wall, "stderr_tail": err[-3000:]}
    summary = out / "summary.json"
    if rc == 0 and summary.is_file():
        res["summary"] = json.loads(summary.read_text())
    return res


def _results(out: Path) -> dict[str, np.ndarray]:
    from cte_jax.treatment.search import read_results_csv

    return read_results_csv(out / "bpa_results.csv")


def compare(dev: dict[str, np.ndarray], cpu: dict[str, np.ndarray]) -> dict:
    """Largest differences between two results tables, rows matched by their lesions
    (only rows that succeeded in both; the others are counted, not compared)."""
    les = sorted(c for c in cpu if c.startswith("lesion_"))
    key = lambda t, i: tuple(int(t[c][i]) for c in les)  # noqa: E731
    where = {key(dev, i): i for i in range(len(dev["ok"]))}
    skip = {"treatment", "ok", "status", *les}
    cols = [c for c in cpu if c not in skip and c in dev]
    worst: dict[str, float] = {}
    compared = failed = missing = 0
    for j in range(len(cpu["ok"])):
        i = where.get(key(cpu, j))
        if i is None:
            missing += 1
            continue
        if not (cpu["ok"][j] and dev["ok"][i]):
            failed += 1
            continue
        compared += 1
        for c in cols:
            d = abs(float(dev[c][i]) - float(cpu[c][j]))
            if math.isfinite(d) or c not in worst:
                worst[c] = max(worst.get(c, 0.0), d) if math.isfinite(d) else d
    top = max(worst, key=lambda c: worst[c]) if worst else None
    return {"rows_compared": compared, "rows_failed": failed, "rows_missing": missing,
            "max_abs_diff": worst.get(top, float("nan")) if top else float("nan"),
            "max_abs_diff_column": top, "max_abs_diff_mpap": worst.get("mpap", float("nan")),
            "per_column": worst}  # fmt: skip


def device_facts() -> dict:
    """The default backend's devices (in a child process: this one stays JAX-free)."""
    code = ("import jax, json; d = jax.devices(); s = {}\n"
            "try:\n    s = d[0].memory_stats() or {}\nexcept Exception:\n    pass\n"
            "print(json.dumps({'platform': d[0].platform, 'kind': d[0].device_kind, "
            "'count': len(d), 'bytes_limit': s.get('bytes_limit'), 'jax': jax.__version__}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    try:
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"error": r.stderr[-500:]}


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    res: dict = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                 "load_avg_start": os.getloadavg(), "device": device_facts()}  # fmt: skip
    _log(f"device: {json.dumps(res['device'])}")
    with tempfile.TemporaryDirectory(prefix="cte-jax-gpu-bench-") as tmp:
        tmp = Path(tmp)
        if args.combos:
            rows = read_combos(Path(args.combos))
        else:
            from itertools import combinations

            n = _n_lesions(args)
            rows = np.asarray(list(combinations(range(n), args.k)), dtype=np.int64)
            if args.treatments is not None:
                rows = rows[: args.treatments]
        if len(rows) == 0:
            raise SystemExit("gpu.py: no treatments to run")
        combos = tmp / "combos.csv"
        write_combos(combos, rows)
        res["treatments"] = len(rows)
        base = _command(args)
        chunk = min(args.chunk or len(rows), len(rows))
        tries = []
        while True:
            out = tmp / f"device_chunk{chunk}"
            _log(f"device run: {len(rows)} treatments in chunks of {chunk} …")
            r = run_bpa([*base, "--combos", str(combos), "--chunk", str(chunk)], out,
                        dict(os.environ), args.timeout)  # fmt: skip
            tries.append({"chunk": chunk, "returncode": r["returncode"], "wall_s": r["wall_s"]})
            oom = r["returncode"] not in (0, None) and any(m in r["stderr_tail"] for m in OOM_MARKERS)
            if oom and chunk > 1:
                chunk = (chunk + 1) // 2
                _log(f"the chunk did not fit in the device's memory; retrying with {chunk}")
                continue
            break
        res["device_tries"] = tries
        if r["returncode"] != 0 or "summary" not in r:
            res["device_run"] = {"failed": True, "returncode": r["returncode"],
                                 "stderr_tail": r["stderr_tail"]}  # fmt: skip
            _log(f"device run FAILED (exit {r['returncode']}):\n{r['stderr_tail'][-1500:]}")
            _finish(res, args)
            return res
        s = r["summary"]
        res["device_run"] = {
            "chunk": chunk, "wall_s": r["wall_s"], "setup_s": s["setup_s"],
            "compile_s": s["search"]["compile_s"], "run_s": s["search"]["run_s"],
            "treatments_per_s": s["search"]["treatments_per_s"], "n_failed": s["n_failed"],
            "steps_per_period": s["steps_per_period"],
        }  # fmt: skip
        _log(f"device run: {json.dumps(res['device_run'])}")
        dev_tab = _results(out)
        picks = check_rows(len(rows), args.cpu_check)
        if len(picks):
            cpu_combos = tmp / "cpu_combos.csv"
            write_combos(cpu_combos, rows[picks])
            env = {**os.environ, "JAX_PLATFORMS": "cpu"}
            _log(f"CPU run: {len(picks)} of the treatments …")
            rc = run_bpa([*base, "--combos", str(cpu_combos)], tmp / "cpu", env, args.timeout)
            if rc["returncode"] != 0 or "summary" not in rc:
                res["cpu_run"] = {"failed": True, "returncode": rc["returncode"],
                                  "stderr_tail": rc["stderr_tail"]}  # fmt: skip
                _log(f"CPU run FAILED (exit {rc['returncode']}):\n{rc['stderr_tail'][-1500:]}")
            else:
                c = rc["summary"]
                res["cpu_run"] = {
                    "treatments": len(picks), "wall_s": rc["wall_s"], "setup_s": c["setup_s"],
                    "compile_s": c["search"]["compile_s"], "run_s": c["search"]["run_s"],
                    "treatments_per_s": c["search"]["treatments_per_s"],
                    "n_devices": c["search"]["n_devices"], "n_failed": c["n_failed"],
                }  # fmt: skip
                res["device_over_cpu_throughput"] = (res["device_run"]["treatments_per_s"]
                                                     / res["cpu_run"]["treatments_per_s"])
                res["cpu_time_for_all_s"] = len(rows) / res["cpu_run"]["treatments_per_s"]
                res["comparison"] = compare(dev_tab, _results(tmp / "cpu"))
                _log(f"CPU run: {json.dumps(res['cpu_run'])}")
    _finish(res, args)
    return res


def _finish(res: dict, args: argparse.Namespace) -> None:
    res["load_avg_end"] = os.getloadavg()
    text = json.dumps(res, indent=1, default=float)
    print(text)
    d = res.get("device_run", {})
    if not d.get("failed"):
        lines = [f"{res['treatments']} treatments on {res['device'].get('kind')} "
                 f"({res['device'].get('platform')}), chunk {d['chunk']}: wall {d['wall_s']:.1f} s "
                 f"(setup {d['setup_s']:.1f} s, compile {d['compile_s']:.1f} s, run "
                 f"{d['run_s']:.1f} s), {d['treatments_per_s']:.2f} treatments/s, "
                 f"{d['n_failed']} failed"]  # fmt: skip
        if "comparison" in res:
            c = res["comparison"]
            lines.append(f"CPU ({res['cpu_run']['n_devices']} devices): "
                         f"{res['cpu_run']['treatments_per_s']:.3f} treatments/s → device/CPU "
                         f"{res['device_over_cpu_throughput']:.1f}×; largest difference over "
                         f"{c['rows_compared']} treatments: {c['max_abs_diff']:.3g} "
                         f"({c['max_abs_diff_column']}), mPAP {c['max_abs_diff_mpap']:.3g} mmHg")
        _log("\n".join(lines))
    if args.json:
        with open(args.json, "x") as f:  # never overwrites (checked up front too)
            f.write(text + "\n")


if __name__ == "__main__":
    out = main()
    failed = out.get("device_run", {}).get("failed") or out.get("cpu_run", {}).get("failed")
    sys.exit(1 if failed else 0)
