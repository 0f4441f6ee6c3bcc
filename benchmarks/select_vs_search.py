"""Warm selection and sensitivities against the exhaustive search (issue 21, item 4).

Side by side in one run, each as the whole `cte-jax` command a user types (wall time
from start to exit, setup and compilation included), on the reference network of
Colebank et al. (2021), case d, the commands' defaults otherwise:

1. **the exhaustive search, timed on a subset**: `cte-jax bpa --combos SUBSET --periods
   2` on S treatments spread evenly over C(20, 3) (the recorded optimum 0, 2, 5
   among them). Its whole wall time scaled to all 1140 treatments:
   `wall − run_s + per_treatment_s · 1140` (the chunk-file steady state per treatment;
   setup and compilation counted once, as in a full run);
2. **`cte-jax select --k 3 --method gradient`** (warm: every evaluation continues from
   the untreated periodic state): its whole wall time, its choice, and that choice's
   rank among the subset's rows (by the search's own mPAP) and against the optimum of
   the full exhaustive search recorded in benchmarks/README.md (lesions 0, 2, 5:
   19.41 mmHg, ninth session's 1140-treatment run);
3. **`cte-jax sensitivity`** of the 20 lesion parameters (severity of the rings,
   k_perm of the webs; the default groups): whole wall time.

Prints the figures and the ratios against the goals (select ≤ 1/10 of the search,
sensitivity ≤ 60 s) and, with `--json FILE`, writes them (never over an existing file).

    python benchmarks/select_vs_search.py [--shared DIR] [--subset 16] [--skip-sensitivity]
        [--select-one-device]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECORDED_OPTIMUM = (0, 2, 5)


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _run(label: str, cmd: list[str], log: Path) -> tuple[float, dict]:
    print(f"[{time.strftime('%H:%M:%S')}] {label}: {' '.join(cmd)}", file=sys.stderr,
          flush=True)  # fmt: skip
    t0 = time.perf_counter()
    with open(log, "w") as err:
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        tail = log.read_text()[-1500:]
        raise SystemExit(f"{label} failed (exit {r.returncode}) after {wall:.0f} s:\n{tail}")
    print(f"    {wall:.1f} s", file=sys.stderr, flush=True)
    return wall, json.loads(r.stdout)


def _subset(n_lesions: int, k: int, size: int) -> list[tuple[int, ...]]:
    allc = list(itertools.combinations(range(n_lesions), k))
    rows = {int(round(i)) for i in
            [j * (len(allc) - 1) / max(size - 2, 1) for j in range(size - 1)]}  # fmt: skip
    chosen = [allc[i] for i in sorted(rows)]
    if RECORDED_OPTIMUM not in chosen:
        chosen.append(RECORDED_OPTIMUM)
    return chosen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=os.environ.get("CTE_JAX_SHARED",
                                                       str(HERE.parent.parent / "shared")))
    ap.add_argument("--subset", type=int, default=16, help="treatments of the timed search")
    ap.add_argument("--skip-select", action="store_true")
    ap.add_argument("--select-one-device", action="store_true",
                    help="also run select with --cpu-devices 1 (every evaluation in turn)")
    ap.add_argument("--skip-sensitivity", action="store_true")
    ap.add_argument("--select-args", default="", help="extra options for select")
    ap.add_argument("--json", metavar="FILE", help="write the figures here (not overwritten)")
    args = ap.parse_args()
    if args.json and Path(args.json).exists():
        raise SystemExit(f"--json {args.json} exists; not overwritten")
    data = Path(args.shared) / "data" / "colebank2021"
    if not (data / "inputs" / "normotensive").is_dir():
        raise SystemExit(f"third-party data not found: {data} (set --shared)")
    net = ["--network", str(data / "inputs" / "normotensive"),
           "--inflow", str(data / "inputs" / "QIN.dat"), "--scenario", "d"]  # fmt: skip
    exe = [sys.executable, "-m", "cte_jax.cli"]
    rec: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} cores",
                 "uptime_start": _uptime()}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="cte-select-bench-") as tmp:
        tmp = Path(tmp)
        combos = _subset(20, 3, args.subset)
        with open(tmp / "subset.csv", "w", newline="") as f:
            csv.writer(f).writerows(combos)
        wall, s = _run("search subset", exe + ["bpa", *net, "--combos", str(tmp / "subset.csv"),
                                               "--periods", "2", "--no-figures", "--json",
                                               "--out", str(tmp / "bpa")],
                       tmp / "bpa.log")  # fmt: skip
        per = float(s["per_treatment_s"])
        run_s = float(s["search"].get("run_s", 0.0))
        est = wall - run_s + per * 1140
        from cte_jax.treatment.search import read_results_csv

        res = read_results_csv(tmp / "bpa" / "bpa_results.csv")
        cols = sorted(c for c in res if c.startswith("lesion_"))
        by_lesions = {tuple(sorted(int(res[c][i]) for c in cols)): float(res["mpap"][i])
                      for i in range(len(res["ok"])) if res["ok"][i]}  # fmt: skip
        rec["search"] = {"treatments": len(combos), "wall_s": wall, "setup_s": s["setup_s"],
                         "run_s": run_s, "per_treatment_s": per,
                         "estimated_full_wall_s": est, "n_failed": s["n_failed"]}  # fmt: skip
        print(f"search: {len(combos)} treatments in {wall:.1f} s (setup {s['setup_s']:.1f} s, "
              f"{per:.3f} s per treatment) → all 1140: {est:.0f} s = {est / 60:.1f} min",
              flush=True)  # fmt: skip
        if not args.skip_select:
            extra = args.select_args.split() if args.select_args else []
            wall_sel, sel = _run("select", exe + ["select", *net, "--k", "3", "--method",
                                                  "gradient", "--json", *extra,
                                                  "--out", str(tmp / "sel")],
                                 tmp / "select.log")  # fmt: skip
            chosen = tuple(sorted(int(i) for i in sel["indices"]))
            sub_rank = None
            if chosen in by_lesions:
                sub_rank = 1 + sum(v < by_lesions[chosen] for v in by_lesions.values())
            rec["select"] = {"wall_s": wall_sel, "selected": list(chosen),
                             "simulation_equivalents": sel.get("simulation_equivalents"),
                             "rank_in_subset": sub_rank,
                             "equals_recorded_optimum": chosen == RECORDED_OPTIMUM,
                             "ratio_to_search": wall_sel / est}  # fmt: skip
            print(f"select: {wall_sel:.1f} s, lesions {chosen} (recorded exhaustive optimum "
                  f"{RECORDED_OPTIMUM}: {'same' if chosen == RECORDED_OPTIMUM else 'DIFFERENT'}; "
                  f"rank {sub_rank} of the {len(by_lesions)} subset rows), "
                  f"{sel.get('simulation_equivalents')} simulation equivalents; "
                  f"select / search = {wall_sel / est:.3f} (goal ≤ 0.1)", flush=True)  # fmt: skip
        if args.select_one_device and not args.skip_select:
            # the one-device selection (before `--cpu-devices`): every evaluation in turn
            wall_one, one = _run("select, one device", exe + [
                "select", *net, "--k", "3", "--method", "gradient", "--json",
                "--cpu-devices", "1", "--out", str(tmp / "sel1")], tmp / "select1.log")
            chosen1 = tuple(sorted(int(i) for i in one["indices"]))
            rec["select_one_device"] = {"wall_s": wall_one, "selected": list(chosen1),
                                        "ratio_to_search": wall_one / est,
                                        "devices_vs_one": wall_sel / wall_one}  # fmt: skip
            print(f"select on one device: {wall_one:.1f} s, lesions {chosen1}; select / search "
                  f"= {wall_one / est:.3f}; one device per core / one device = "
                  f"{wall_sel / wall_one:.3f}", flush=True)  # fmt: skip
        if not args.skip_sensitivity:
            wall_sens, sens = _run("sensitivity", exe + ["sensitivity", *net, "--json",
                                                         "--out", str(tmp / "sens")],
                                   tmp / "sens.log")  # fmt: skip
            rec["sensitivity"] = {"wall_s": wall_sens, "n_parameters": sens.get("n_parameters")}
            print(f"sensitivity: {wall_sens:.1f} s for {rec['sensitivity']['n_parameters']} "
                  f"parameters (goal ≤ 60 s: {wall_sens / 60:.2f}× the goal)", flush=True)
    rec["uptime_end"] = _uptime()
    print(f"uptime: {rec['uptime_start']} → {rec['uptime_end']}")
    if args.json:
        with open(args.json, "x") as f:
            json.dump(rec, f, indent=1)


if __name__ == "__main__":
    main()
