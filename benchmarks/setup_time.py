"""Wall clock of whole `cte-jax` commands: this checkout against an earlier commit.

Issue 21 item 7: the setup (reading, model and outlet trees), the compilations and the
imports are part of what a user waits for. Each case is run as a fresh process
(`python -m cte_jax.cli …`, wall clock from start to exit):

- `old`: the code of `--old-rev` (default 7790494, before this work), exported with
  `git archive` into a temporary directory;
- `cold`: each code with an empty cache directory (`XDG_CACHE_HOME` pointed at a fresh
  temporary directory: the persistent compilation cache, and the structured-tree
  cache where the code has one);
- `warm`: the same command again, reading what its cold run left there.

Cases that end early (`bpa`, `select`, `sensitivity`, `infer`: their setup stage
only) are stopped with SIGTERM at the first progress line after the setup stage;
their time is that line's timestamp. The four runs of a case alternate between the
codes (old cold, new cold, old warm, new warm), so a change of machine load hits both
alike; the figures printed are seconds and the ratios new/old.

    python benchmarks/setup_time.py                      # every case
    python benchmarks/setup_time.py --cases ref,builtin  # some
    python benchmarks/setup_time.py --one-core           # children pinned to CPU 0

The reference network is read from ../shared/data/colebank2021 (cases `ref`,
`ref-quiet`); without it those cases are skipped with a message.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "colebank2021" / "inputs"
STAGE = re.compile(r"^\[\s*([0-9.]+) s\] cte-jax \w+: (\w+)[: ]")


def cases() -> dict[str, tuple[list[str], bool]]:
    """name → (command line after `cte-jax`, stop after the setup stage)."""
    ref = ["--network", str(DATA / "normotensive"), "--inflow", str(DATA / "QIN.dat"),
           "--convention", "colebank2021"]
    return {
        "ref": (["simulate", *ref], False),
        "ref-quiet": (["simulate", *ref, "--quiet"], False),
        "builtin": (["simulate"], False),
        "bpa": (["bpa", "--scenario", "d", "--k", "3", "--periods", "2"], True),
        "select": (["select", "--scenario", "d", "--k", "3", "--periods", "4"], True),
        "sensitivity": (["sensitivity", "--scenario", "d", "--periods", "6"], True),
        "infer": (["infer", "--scenario", "d", "--targets",
                   str(ROOT / "examples" / "targets_case_d.json"), "--params", "z_trm,k3_sa"],
                  True),
    }


def run_once(code: Path, argv: list[str], stop_after_setup: bool, cache_home: Path | None,
             one_core: bool) -> dict[str, float]:
    """Run one command; return its wall clock (s) and, if reported, its stage times."""
    env = dict(os.environ, PYTHONPATH=str(code))
    env.pop("CTE_JAX_NO_COMPILE_CACHE", None)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if cache_home is not None:
        env["XDG_CACHE_HOME"] = str(cache_home)
    out = Path(tempfile.mkdtemp(prefix="cte-bench-out-")) / "run"
    cmd = [sys.executable, "-m", "cte_jax.cli", *argv, "--out", str(out)]
    pre = (lambda: os.sched_setaffinity(0, {0})) if one_core else None
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=pre, cwd=tempfile.gettempdir())
    result: dict[str, float] = {}
    stages: list[tuple[str, float]] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        m = STAGE.match(line)
        if not m:
            continue
        stages.append((m.group(2), float(m.group(1))))
        if stop_after_setup and len(stages) >= 2 and stages[0][0] == "setup":
            result["setup_s"] = stages[1][1] - stages[0][1]
            result["wall_s"] = time.perf_counter() - t0
            proc.send_signal(signal.SIGTERM)
            break
    stdout, _ = proc.communicate()
    result.setdefault("wall_s", time.perf_counter() - t0)
    shutil.rmtree(out.parent, ignore_errors=True)
    if stop_after_setup:
        if "setup_s" not in result:
            raise RuntimeError(f"{' '.join(argv)}: no stage after setup (exit {proc.returncode})")
        return result
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: exit status {proc.returncode}")
    m = re.search(r"setup ([0-9.]+) s, compile ([0-9.]+) s, run ([0-9.]+) s", stdout)
    if m:
        result.update(setup_s=float(m.group(1)), compile_s=float(m.group(2)),
                      run_s=float(m.group(3)))
    return result


def export_rev(rev: str) -> Path:
    """The tree of commit `rev`, exported into a temporary directory."""
    dest = Path(tempfile.mkdtemp(prefix=f"cte-jax-{rev[:7]}-"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def machine() -> str:
    """CPU model, cores and load average, one line."""
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return f"{model}, {os.cpu_count()} cores, load average {load}"


def fmt(r: dict[str, float], key: str) -> str:
    return f"{r[key]:6.1f}" if key in r else "     -"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default=",".join(cases()),
                        help=f"comma-separated, of: {', '.join(cases())}")
    parser.add_argument("--old-rev", default="7790494", help="the code to compare with")
    parser.add_argument("--one-core", action="store_true", help="pin the commands to CPU 0")
    args = parser.parse_args(argv)
    table = cases()
    chosen = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in chosen if c not in table]
    if unknown:
        parser.error(f"unknown case(s) {unknown}")
    if not DATA.exists():
        for c in ("ref", "ref-quiet"):
            if c in chosen:
                print(f"{c}: skipped, the reference data is not at {DATA}")
                chosen.remove(c)
    old = export_rev(args.old_rev)
    print(f"machine: {machine()}")
    print(f"old = {args.old_rev} (exported to {old}); new = {ROOT}\n")
    rows = []
    try:
        for name in chosen:
            argv_c, stop = table[name]
            # each code its own empty cache (XDG_CACHE_HOME), filled by its first run:
            # an old code that has a persistent cache is timed cold and warm as well
            caches = [Path(tempfile.mkdtemp(prefix="cte-bench-cache-")) for _ in range(2)]
            try:
                r_old = run_once(old, argv_c, stop, caches[0], args.one_core)
                r_cold = run_once(ROOT, argv_c, stop, caches[1], args.one_core)
                r_old_warm = run_once(old, argv_c, stop, caches[0], args.one_core)
                r_warm = run_once(ROOT, argv_c, stop, caches[1], args.one_core)
            except RuntimeError as exc:  # a case that fails is reported, the others run on
                print(f"{name:12s} FAILED: {exc}", flush=True)
                continue
            finally:
                for c in caches:
                    shutil.rmtree(c, ignore_errors=True)
            rows.append((name, r_old, r_old_warm, r_cold, r_warm))
            key = "setup_s" if stop else "wall_s"
            what = "setup stage" if stop else "whole command"
            print(f"{name:12s} {what:13s} cold: old {r_old[key]:6.1f} s, new {r_cold[key]:6.1f} s "
                  f"({r_cold[key] / r_old[key]:.2f}×) | warm: old {r_old_warm[key]:6.1f} s, new "
                  f"{r_warm[key]:6.1f} s ({r_warm[key] / r_old_warm[key]:.2f}×)", flush=True)
    finally:
        shutil.rmtree(old, ignore_errors=True)
    print("\nstages (s): setup / compile / run as the command reports them; wall = to exit")
    print(f"{'case':12s} {'run':9s} {'wall':>6s} {'setup':>6s} {'compile':>7s} {'run':>6s}")
    for name, *rs in rows:
        for label, r in zip(("old cold", "old warm", "new cold", "new warm"), rs):
            print(f"{name:12s} {label:9s} {fmt(r, 'wall_s')} {fmt(r, 'setup_s')}  "
                  f"{fmt(r, 'compile_s')} {fmt(r, 'run_s')}")
    print(f"\nmachine at the end: {machine()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
