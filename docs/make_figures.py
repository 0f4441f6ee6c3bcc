"""Regenerate the figures of docs/analysis.md from real runs of the built-in case.

    python docs/make_figures.py            # writes docs/figures/*.png (a few minutes)

1. `cte-jax simulate --figures --out RUN` on the built-in normotensive case (exact
   structured-tree outlets, dt = T/16384): its `figures/` become `docs/figures/wia.png`,
   `pressure_flow_wss.png`, `pathway.png` and `perfusion.png`.
2. The same case with the left upper lobe artery (vessel 3) narrowed to 0.3 of its
   radius (its Eh/r0 follows the k^la law of the new radius), a stand-in for a
   proximal lesion. It is simulated through the library and written as a run
   directory with the normotensive run as its baseline (KL); then `cte-jax report`
   on both runs gives `docs/figures/report_*.png` and the metrics table printed at
   the end.

Every PNG is checked to stay below 300 kB.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FIGURES = HERE / "figures"
MAX_BYTES = 300_000
NARROWED = 3  # left upper lobe artery (cte_jax.default_case.VESSEL_NAMES)
RADIUS_FACTOR = 0.3


def _command(name: str, argv: list[str]) -> int:
    """Run a `cte_jax.commands` module as `cte-jax NAME ARGV` (registered or not)."""
    import importlib

    from cte_jax import cli

    if name in cli.COMMANDS:
        return cli.main([name, *argv])
    mod = importlib.import_module(f"cte_jax.commands.{name}")
    p = argparse.ArgumentParser(prog=f"cte-jax {name}")
    mod.add_arguments(p)
    args = p.parse_args(argv)
    args.command = name
    return int(mod.run(args) or 0)


def _narrowed_run(out: Path, baseline: Path) -> None:
    """Simulate the built-in case with vessel 3 narrowed; write a run directory."""
    import equinox as eqx
    import jax

    from cte_jax.analysis.summary import load_baseline
    from cte_jax.commands._common import write_json
    from cte_jax.commands._rundir import AnalysisContext, analyse, write_run_outputs
    from cte_jax.default_case import default_case, default_lung_points
    from cte_jax.model import Model, tree_outlet
    from cte_jax.solver import SolverSettings, Status, simulate
    from cte_jax.wall import StiffnessLaw

    case = default_case()
    steps = 16384
    outlet = tree_outlet(
        case.network, inflow=case.inflow, steps_per_period=steps, k_sa=tuple(case.k_small),
        z_trm=case.z_terminal, alpha=case.alpha, beta=case.beta, r_min=case.r_min,
    )  # fmt: skip
    net = eqx.tree_at(
        lambda n: n.radius, case.network, case.network.radius.at[NARROWED].multiply(RADIUS_FACTOR)
    )
    model = Model.build(
        net, outlet=outlet, inflow=case.inflow, stiffness=StiffnessLaw(*case.k_large)
    )
    sol = jax.block_until_ready(
        jax.jit(lambda m: simulate(m, settings=SolverSettings(steps_per_period=steps)))(model)
    )
    p = np.asarray(sol.p_mmhg())
    qm = np.asarray(sol.q).mean(axis=0)
    summary = {
        "mpa_mean_mmHg": float(p[:, 1, 0].mean()),
        "mpa_systolic_mmHg": float(p[:, 1, 0].max()),
        "mpa_diastolic_mmHg": float(p[:, 1, 0].min()),
        "flow_fraction_lpa": float(qm[1, 1] / qm[1, 0]),
        "flow_fraction_rpa": float(qm[1, 2] / qm[1, 0]),
        "periods": int(sol.periods),
        "converged": bool(sol.converged),
        "status": Status(int(sol.status)).name.lower(),
        "convention": model.convention.name,
        "n_vessels": net.n_vessels,
        "modification": f"vessel {NARROWED} radius x {RADIUS_FACTOR}",
    }
    ctx = AnalysisContext(
        model=model, lungs=default_lung_points(), tissue_source="built-in lungs",
        baseline=load_baseline(baseline),
    )  # fmt: skip
    res = analyse(ctx, sol)
    summary.update(res.metrics)
    out.mkdir(parents=True)
    write_run_outputs(out, ctx, sol, res, summary)
    write_json(out / "summary.json", summary)
    np.savez(
        out / "waveforms.npz", t_s=np.asarray(sol.t), p_mmHg=p, q_mls=np.asarray(sol.q),
        A_cm2=np.asarray(sol.area),
    )  # fmt: skip


def main() -> int:
    """Run both cases, copy the figures, print the metrics."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        normo, narrow, report = work / "normotensive", work / "narrowed", work / "report"
        if _command("simulate", ["--figures", "--out", str(normo)]) != 0:
            print("make_figures: the normotensive run failed", file=sys.stderr)
            return 1
        _narrowed_run(narrow, normo)
        if _command("report", [str(normo), str(narrow), "--out", str(report),
                               "--labels", "normotensive,LUL artery r x0.3"]) != 0:  # fmt: skip
            return 1
        staged = work / "figures"
        staged.mkdir()
        for f in (normo / "figures").glob("*.png"):
            shutil.copy(f, staged / f.name)
        for f in report.glob("*.png"):
            shutil.copy(f, staged / f"report_{f.name}")
        too_big = [f"{f.name} ({f.stat().st_size} B)" for f in staged.glob("*.png")
                   if f.stat().st_size > MAX_BYTES]  # fmt: skip
        if too_big:
            print(f"make_figures: figures over {MAX_BYTES} B: {', '.join(too_big)}",
                  file=sys.stderr)  # fmt: skip
            return 1
        FIGURES.mkdir(exist_ok=True)
        for f in sorted(staged.glob("*.png")):
            shutil.copy(f, FIGURES / f.name)
            print(f"docs/figures/{f.name}: {f.stat().st_size / 1000:.0f} kB")
        print((report / "metrics.md").read_text())
        print((normo / "summary.json").read_text())
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
