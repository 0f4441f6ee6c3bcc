"""`cte-jax sweep`: the paper's Fig. 2 — mean MPA pressure and lesion FFR vs lesion severity.

Two sweeps, each **one** vmapped, once-compiled batch
([`lesion_sweep`][cte_jax.case_model.lesion_sweep]): every ring lesion's severity
from 0 to 0.9 with the web lesions absent, and every web lesion's K_perm from 1.5 down
to 0.003 cm² with the ring lesions absent. Writes `sweep_ring.csv`, `sweep_web.csv`,
`summary.json` and the figure `sweep.png` (mean MPA pressure over box plots of the
FFRs, one column per lesion type).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from ..conventions import CONVENTIONS
from ._common import (
    CommandError,
    add_anderson_argument,
    add_dt_argument,
    anderson_depth,
    positive_int,
    print_json,
    resolve_steps,
    scenario_cfl_model,
    write_json,
)
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._progress import Progress, add_quiet_argument

NAME = "sweep"
HELP = "lesion severity sweeps (paper Fig. 2): mean MPA pressure and FFR of every lesion"
EXAMPLE = (
    "cte-jax sweep --network ../shared/data/colebank2021/inputs/normotensive "
    "--inflow ../shared/data/colebank2021/inputs/QIN.dat --out sweep/"
)

DEFAULT_SEVERITIES = tuple(round(0.1 * i, 10) for i in range(10))
"""Ring severities of the default sweep: 0, 0.1, …, 0.9 (paper Fig. 2)."""

DEFAULT_K_PERM = tuple(float(x) for x in np.geomspace(1.5, 0.003, 10))
"""Web permeabilities of the default sweep (cm²): 10 values, geometric, 1.5 → 0.003."""


def _floats(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one value")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("--network", metavar="DIR",
                   help="reference (normotensive) case directory (default: the built-in network)")
    p.add_argument("--inflow", metavar="FILE",
                   help="inflow (required with --network; default: the built-in inflow)")
    p.add_argument("--lesions", metavar="FILE",
                   help="lesion CSV (type,vessel,value[,length]); default: the built-in "
                   "network's lesions or lesions.csv next to the reference directory")
    p.add_argument("--scenario", choices=("a", "b", "c", "d"), default="a",
                   help="scenario whose parameters the sweep uses (default a: lesions only)")
    p.add_argument("--convention", choices=sorted(CONVENTIONS), default=None,
                   help="model convention (default: colebank2021 for a reference "
                   "directory, consistent otherwise)")
    p.add_argument("--outlet", choices=("exact", "fast"), default="fast",
                   help="structured-tree outlet (default fast)")
    p.add_argument("--severities", type=_floats, default=DEFAULT_SEVERITIES,
                   help="ring severities, comma separated (default 0,0.1,…,0.9)")
    p.add_argument("--k-perm", type=_floats, default=DEFAULT_K_PERM,
                   help="web K_perm values in cm², comma separated (default: 10 values "
                   "from 1.5 to 0.003, geometric)")
    p.add_argument("--only", choices=("ring", "web"), default=None,
                   help="run one sweep only")
    add_dt_argument(p)
    p.add_argument("--max-periods", type=positive_int, default=20, help="cap of the convergence loop")
    add_out_argument(p, help="write sweep_ring.csv, sweep_web.csv, summary.json, sweep.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_anderson_argument(p)
    add_quiet_argument(p)


def _base(args):
    """(base network, lesions, inflow, convention name) from the arguments."""
    from pathlib import Path

    from ..case_model import default_lesions
    from ..default_case import default_case
    from ..io import read_reference_network
    from ..scenarios import read_lesions
    from .simulate import _inflow

    lesions = read_lesions(args.lesions) if args.lesions else None
    if args.network is None:
        case = default_case()
        return (case.network, default_lesions() if lesions is None else lesions,
                _inflow(args, case.inflow), args.convention or "consistent")
    path = Path(args.network)
    if not path.is_dir():
        raise CommandError(f"{path}: give a reference (normotensive) case directory")
    if args.inflow is None:
        raise CommandError("--inflow is required with a reference case directory")
    if lesions is None:
        found = [d / "lesions.csv" for d in (path, path.parent, path.parent.parent)
                 if (d / "lesions.csv").exists()]
        if not found:
            raise CommandError(f"no lesions.csv next to {path}; give --lesions FILE")
        lesions = read_lesions(found[0])
    return (read_reference_network(path), lesions, _inflow(args, None),
            args.convention or "colebank2021")


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    import jax

    from ..case_model import lesion_sweep, scenario
    from ..solver import SolverSettings, Status

    sev = np.asarray(args.severities, dtype=float)
    kp = np.asarray(args.k_perm, dtype=float)
    if np.any((sev < 0) | (sev >= 1)):
        raise CommandError(f"--severities must lie in [0, 1), got {args.severities}")
    if np.any(kp <= 0):
        raise CommandError(f"--k-perm values must be positive, got {args.k_perm}")
    base, lesions, inflow, conv = _base(args)
    steps = resolve_steps(args, inflow.period, conv,
                          scenario_cfl_model(args.scenario, base, lesions, inflow, conv), NAME)
    settings = SolverSettings(steps_per_period=steps, max_periods=args.max_periods,
                              anderson=anderson_depth(args, conv))
    summary: dict = {"scenario": args.scenario, "convention": conv, "outlet": args.outlet,
                     "steps_per_period": steps, "sweeps": {}}
    results = {}
    kinds = ("ring", "web") if args.only is None else (args.only,)
    prog = Progress(NAME, quiet=args.quiet)
    for kind in kinds:
        sub = tuple(les for les in lesions if les.kind == kind)
        if not sub:
            raise CommandError(f"the lesion list has no {kind} lesions")
        index = [i for i, les in enumerate(lesions) if les.kind == kind]
        values = sev if kind == "ring" else kp
        t0 = time.perf_counter()
        prog.stage(f"setup {kind}", f"setup: case {args.scenario} with its {len(sub)} {kind} "
                   "lesions …")
        cm = scenario(args.scenario, base, sub, inflow=inflow, steps_per_period=steps,
                      convention=conv, outlet_kind=args.outlet)
        jax.block_until_ready(cm.model)
        t_build = time.perf_counter() - t0
        traces = []
        t0 = time.perf_counter()
        prog.stage(f"sweep {kind}", f"sweep: {values.size} {kind} values as one batch "
                   f"(compile, then at most {args.max_periods} periods) …")
        res = jax.block_until_ready(
            lesion_sweep(cm.model, values, kind=kind, settings=settings,
                         on_trace=traces.append)
        )
        t_run = time.perf_counter() - t0
        status = [Status(int(s)).name.lower() for s in np.asarray(res.status)]
        # A failed member's values are its frozen state, not a result: NaN here, null in
        # summary.json, blank in the CSV, not drawn.
        ok = np.asarray(res.status) == 0
        mpa = np.where(ok, np.asarray(res.mpa_mean_mmhg, dtype=float), np.nan)
        ffr = np.where(ok[:, None], np.asarray(res.ffr, dtype=float), np.nan)
        summary["sweeps"][kind] = {
            "values": values.tolist(),
            "value_name": "severity" if kind == "ring" else "K_perm_cm2",
            "lesion_index": index,
            "lesion_vessel": [base.topology.labels[lesions[i].vessel] for i in index],
            "mpa_mean_mmHg": _nulls(mpa),
            "ffr_min": _nulls(ffr.min(axis=1)),
            "ffr_mean": _nulls(ffr.mean(axis=1)),
            "ffr_max": _nulls(ffr.max(axis=1)),
            "status": status,
            "ok": ok.tolist(),
            "n_failed": int(np.sum(~ok)),
            "periods": np.asarray(res.periods).tolist(),
            "batch_size": int(values.size),
            "compilations": len(traces),
            "build_time_s": t_build,
            "run_time_s": t_run,
        }
        results[kind] = (values, mpa, ffr, index, status, res.periods)
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        if out is not None:
            for kind, (values, mpa, ffr, index, status, periods) in results.items():
                name = "severity" if kind == "ring" else "K_perm_cm2"
                head = [name, "mpa_mean_mmHg", "status", "periods"]
                head += [f"ffr_lesion_{i}" for i in index]
                rows = [",".join(head)]
                for b in range(values.size):
                    rows.append(",".join(
                        [f"{values[b]:.6g}", _cell(mpa[b]), status[b], str(int(periods[b]))]
                        + [_cell(x) for x in ffr[b]]
                    ))  # fmt: skip
                (out / f"sweep_{kind}.csv").write_text("\n".join(rows) + "\n")
            write_json(out / "summary.json", summary)
            _figure(out / "sweep.png", results)
    if args.json:
        print_json(summary)
    else:
        for kind, s in summary["sweeps"].items():
            good = [b for b, k in enumerate(s["ok"]) if k]
            if not good:
                print(f"{kind}: every member FAILED")
                continue
            a, b = good[0], good[-1]  # the ends of the sweep that gave results
            print(f"{kind}: mPAP {s['mpa_mean_mmHg'][a]:.2f} → {s['mpa_mean_mmHg'][b]:.2f} mmHg, "
                  f"FFR mean {s['ffr_mean'][b]:.3f} [{s['ffr_min'][b]:.3f}, "
                  f"{s['ffr_max'][b]:.3f}] at {s['values'][b]:g}, {s['batch_size']} members "
                  f"in {s['run_time_s']:.1f} s ({s['compilations']} compilation)")
    failed = [f"{kind} {s['values'][b]:g} ({st})" for kind, s in summary["sweeps"].items()
              for b, st in enumerate(s["status"]) if st != "ok"]  # fmt: skip
    if failed:
        print(f"cte-jax sweep: {len(failed)} member(s) FAILED, not reported as results: "
              + ", ".join(failed), file=sys.stderr)
    return 0 if not failed else 1


def _nulls(x: np.ndarray) -> list[float | None]:
    """Floats for summary.json, None where NaN (a failed member)."""
    return [None if np.isnan(v) else float(v) for v in np.asarray(x, dtype=float)]


def _cell(x: float) -> str:
    """A CSV cell: blank for a failed member (NaN)."""
    return "" if np.isnan(x) else f"{x:.8g}"


def _figure(path, results) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(results)
    fig, ax = plt.subplots(2, len(kinds), figsize=(5.5 * len(kinds), 6), sharex="col",
                           squeeze=False)
    for c, kind in enumerate(kinds):
        values, mpa, ffr, _, status, _ = results[kind]
        pos = np.arange(values.size)
        bad = np.asarray([st != "ok" for st in status])
        ax[0, c].plot(pos, mpa, "o-", color="k")  # NaN (failed) members break the line
        ax[0, c].set_ylabel("mean MPA pressure (mmHg)")
        good = [b for b in range(values.size) if not bad[b]]
        if good:
            ax[1, c].boxplot([ffr[b] for b in good], positions=pos[good], widths=0.6)
        for a in ax[:, c]:  # mark failed members at the bottom of each panel, no value
            if bad.any():
                a.plot(pos[bad], np.zeros(int(bad.sum())), "x", color="red", ms=9, clip_on=False,
                       transform=a.get_xaxis_transform(), label="FAILED")
        ax[1, c].set_ylabel("FFR")
        ax[1, c].set_ylim(0, 1.05)
        labels = [f"{v:g}" for v in (values * 100 if kind == "ring" else values)]
        ax[1, c].set_xticks(pos, labels, rotation=45 if kind == "web" else 0)
        ax[1, c].set_xlabel("area reduction (%)" if kind == "ring" else "K_perm (cm²)")
        title = "ring-like lesions" if kind == "ring" else "web-like lesions"
        if bad.any():
            names = sorted({st for st in status if st != "ok"})
            title += f" — {int(bad.sum())} FAILED ({', '.join(names)}), ✗: not drawn"
        ax[0, c].set_title(title, color="red" if bad.any() else "k")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
