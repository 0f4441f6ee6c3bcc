"""`cte-jax report`: compare several simulate runs in one set of figures and a table."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import numpy as np

from ._common import CommandError, print_json, write_json
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._rundir import (
    FIGURE_DPI,
    MAX_MAP_POINTS,
    RunData,
    load_run,
    named_vessels,
    phase,
    summary_failure,
)

NAME = "report"
HELP = "compare simulate runs: p/q/WSS overlaid, WIA, perfusion PDFs, a metrics table"
EXAMPLE = "cte-jax report runs/normotensive runs/stiff --out report/"

COLUMNS = (
    ("run", "run"),
    ("status", "status"),
    ("ok", "ok"),
    ("periods", "periods"),
    ("mpa_mean_mmHg", "MPA mean (mmHg)"),
    ("mpa_systolic_mmHg", "MPA sys (mmHg)"),
    ("mpa_diastolic_mmHg", "MPA dia (mmHg)"),
    ("flow_fraction_lpa", "LPA flow fraction"),
    ("flow_fraction_rpa", "RPA flow fraction"),
    ("reflection_mpa", "R MPA"),
    ("reflection_lpa", "R LPA"),
    ("reflection_rpa", "R RPA"),
    ("wss_mpa_dyn_cm2", "WSS MPA (dyn/cm²)"),
    ("wss_lpa_dyn_cm2", "WSS LPA (dyn/cm²)"),
    ("wss_rpa_dyn_cm2", "WSS RPA (dyn/cm²)"),
    ("kl_divergence", "KL vs its --baseline"),
    ("kl_vs_first", "KL vs first run"),
    ("convention", "convention"),
    ("run_dir", "directory"),
)
"""(CSV column, Markdown header) of the metrics table."""

RESULT_COLUMNS = tuple(k for k, _ in COLUMNS
                       if k not in ("run", "status", "ok", "periods", "convention", "run_dir"))
"""Columns holding results: blank for a failed run (its arrays are a frozen state)."""


def run_failure(rd: RunData) -> str | None:
    """`"FAILED (status …)"` for a run whose summary.json records a failure, else None."""
    return summary_failure(rd.summary)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("runs", nargs="+", metavar="DIR", help="`cte-jax simulate --out` directories")
    add_out_argument(p, required=True, help="output directory")
    p.add_argument(
        "--labels", metavar="A,B,...",
        help="comma-separated names of the runs (default: the directory names)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the metrics table as JSON")


def _labels(args: argparse.Namespace) -> list[str]:
    if args.labels is None:
        names = [Path(d).resolve().name for d in args.runs]
    else:
        names = [s.strip() for s in args.labels.split(",")]
        if len(names) != len(args.runs):
            raise CommandError(f"--labels gives {len(names)} names for {len(args.runs)} runs")
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}_{k + 1}")
    return out


def _resample(rd: RunData, x: np.ndarray, n: int) -> np.ndarray:
    """Periodic linear resampling of [S, ...] samples onto n uniform phases."""
    s = x.shape[0]
    if s == n:
        return x
    src = np.arange(s + 1) / s
    dst = np.arange(n) / n
    xx = np.concatenate([x, x[:1]], axis=0).reshape(s + 1, -1)
    out = np.stack([np.interp(dst, src, xx[:, j]) for j in range(xx.shape[1])], axis=1)
    return out.reshape((n,) + x.shape[1:])


def kl_against_first(runs: list[RunData]) -> list[float | None]:
    """D(first ‖ run) of the stored perfusion PDFs, where both share a grid (else None)."""
    import jax.numpy as jnp

    from ..analysis.perfusion import kl_divergence

    first = runs[0]
    out: list[float | None] = []
    for rd in runs:
        ok = (
            run_failure(first) is None and run_failure(rd) is None
            and first.pdf is not None and rd.pdf is not None
            and first.pdf_grid is not None and rd.pdf_grid is not None
            and first.pdf_grid.shape == rd.pdf_grid.shape
            and np.allclose(first.pdf_grid, rd.pdf_grid)
        )  # fmt: skip
        if not ok:
            out.append(None)
        elif rd is first:
            out.append(0.0)  # exactly, not the quadrature's ±1e-30
        else:
            kl = float(kl_divergence(jnp.asarray(first.pdf), jnp.asarray(rd.pdf),
                                     jnp.asarray(first.pdf_grid)))
            out.append(max(kl, 0.0))  # D ≥ 0 (Gibbs); a negative value is rounding
    return out


def metrics_rows(runs: list[RunData], kl_first: list[float | None]) -> list[dict[str, Any]]:
    """One row of summary metrics per run (keys: the CSV columns of `COLUMNS`).

    A failed run (summary.json `ok` false or a status other than OK) keeps its name,
    status, periods and convention, `ok` false, and no results (`RESULT_COLUMNS` None).
    """
    rows = []
    for rd, klf in zip(runs, kl_first):
        s = rd.summary
        refl = s.get("reflection") or {}
        w = s.get("wss_mean_dyn_cm2") or {}
        row: dict[str, Any] = {
            "run": rd.label,
            "status": s.get("status"),
            "periods": s.get("periods"),
            "mpa_mean_mmHg": s.get("mpa_mean_mmHg"),
            "mpa_systolic_mmHg": s.get("mpa_systolic_mmHg"),
            "mpa_diastolic_mmHg": s.get("mpa_diastolic_mmHg"),
            "flow_fraction_lpa": s.get("flow_fraction_lpa"),
            "flow_fraction_rpa": s.get("flow_fraction_rpa"),
            "kl_divergence": s.get("kl_divergence"),
            "kl_vs_first": klf,
            "convention": s.get("convention"),
        }
        for k in ("mpa", "lpa", "rpa"):
            row[f"reflection_{k}"] = refl.get(k)
            row[f"wss_{k}_dyn_cm2"] = w.get(k)
        row["ok"] = run_failure(rd) is None
        if not row["ok"]:
            row.update(dict.fromkeys(RESULT_COLUMNS))
        rows.append(row)
    return rows


def _fmt(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def write_tables(out: Path, rows: list[dict[str, Any]], dirs: list[str]) -> None:
    """Write `metrics.csv` and `metrics.md`."""
    for r, d in zip(rows, dirs):
        r["run_dir"] = d
    keys = [k for k, _ in COLUMNS]
    with (out / "metrics.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r.get(k) is None else r.get(k) for k in keys])
    md_keys = [(k, h) for k, h in COLUMNS if k != "run_dir"]
    lines = [
        "| " + " | ".join(h for _, h in md_keys) + " |",
        "|" + "---|" * len(md_keys),
    ]
    def cell(r: dict[str, Any], k: str) -> str:
        if k == "status" and r.get("ok") is False:  # visible in the rendered table
            return f"**FAILED** ({_fmt(r.get(k))})"
        return _fmt(r.get(k))

    lines += ["| " + " | ".join(cell(r, k) for k, _ in md_keys) + " |" for r in rows]
    lines += ["", "R: wave reflection coefficient at the vessel mid-points (each run's "
              "convention); WSS: time-mean wall shear stress at the mid-points (eq. 6); "
              "KL: D(baseline ‖ run) of the perfusion PDFs (nats). A FAILED run has no "
              "results (–) and is not drawn."]  # fmt: skip
    (out / "metrics.md").write_text("\n".join(lines) + "\n")


def _pressure_flow_wss(out: Path, runs: list[RunData]) -> str | None:
    """`pressure_flow_wss.png` of the OK runs (None when no run is OK)."""
    from ..plots_analysis import plot_pressure_flow_wss
    from ..units import MMHG
    from ._rundir import wss

    failed = [f"{rd.label} {run_failure(rd)}" for rd in runs if run_failure(rd) is not None]
    runs = [rd for rd in runs if run_failure(rd) is None]
    if not runs:
        return None
    names = named_vessels(runs[0])
    n = runs[0].t.size
    t = phase(runs[0])
    scen = {}
    for rd in runs:
        vs = [named_vessels(rd).get(k) for k in names]
        if any(v is None for v in vs):
            continue
        tau = wss(rd)
        scen[rd.label] = {
            "p": _resample(rd, rd.p_mmhg[:, 1, vs] * MMHG, n),
            "q": _resample(rd, rd.q[:, 1, vs], n),
            "wss": _resample(rd, tau[:, 1, vs], n),
        }
    fig = plot_pressure_flow_wss(t, scen, vessel_labels=list(names))
    if failed:
        fig.suptitle("not drawn: " + "; ".join(failed), color="red", fontsize="small")
    fig.savefig(out / "pressure_flow_wss.png", dpi=FIGURE_DPI)
    return "pressure_flow_wss.png"


def _wia_grid(out: Path, runs: list[RunData]) -> str:
    from matplotlib.figure import Figure

    from ..analysis.summary import KEY_VESSELS
    from ..analysis.wia import classify_waves
    from ..plots_analysis import CLASS_COLOURS, WI_SI
    from ._rundir import run_wia

    cols = [k.upper() for k in KEY_VESSELS]
    fig = Figure(figsize=(3.6 * len(cols), 2.4 * len(runs) + 0.6), layout="constrained")
    axes = np.asarray(fig.subplots(len(runs), len(cols), squeeze=False, sharex=True))
    for i, rd in enumerate(runs):
        names = named_vessels(rd)
        t = phase(rd)
        refl = rd.summary.get("reflection") or {}
        failed = run_failure(rd)
        if failed is not None:  # the row says so instead of drawing the frozen state
            for j in range(len(cols)):
                axes[i, j].set_axis_off()
            axes[i, 0].set_title(f"{rd.label}: {failed}, not drawn", color="red",
                                 fontsize="small", loc="left")  # fmt: skip
            continue
        for j, name in enumerate(cols):
            ax = axes[i, j]
            if name not in names:
                ax.set_axis_off()
                continue
            w = run_wia(rd, names[name])
            cls = classify_waves(w)
            for key, arr in (("FCW", cls.fcw), ("FEW", cls.few), ("BCW", cls.bcw),
                             ("BEW", cls.bew)):  # fmt: skip
                ax.fill_between(t, 0.0, np.asarray(arr) * WI_SI, color=CLASS_COLOURS[key],
                                alpha=0.5, lw=0, label=key)  # fmt: skip
            ax.plot(t, np.asarray(w.intensity_forward) * WI_SI, "k-", lw=0.6)
            ax.plot(t, np.asarray(w.intensity_backward) * WI_SI, "k-", lw=0.6)
            ax.axhline(0.0, color="0.5", lw=0.5)
            r = refl.get(name.lower())
            ax.set_title(f"{rd.label}: {name}" + ("" if r is None else f" (R = {r:.3f})"),
                         fontsize="small")  # fmt: skip
        axes[i, 0].set_ylabel("WI (W m$^{-2}$ s$^{-2}$)")
    for j in range(len(cols)):
        axes[-1, j].set_xlabel("t (s)")
    drawn = [i for i, rd in enumerate(runs) if run_failure(rd) is None]
    if drawn:
        axes[drawn[0], -1].legend(fontsize="x-small", loc="upper right")
    fig.savefig(out / "wia.png", dpi=FIGURE_DPI)
    return "wia.png"


def _perfusion(out: Path, runs: list[RunData], kl_first: list[float | None]) -> str | None:
    from matplotlib.figure import Figure

    from ..plots_analysis import plot_perfusion_maps

    have = [(rd, k) for rd, k in zip(runs, kl_first)
            if rd.pdf is not None and run_failure(rd) is None]  # fmt: skip
    if not have:
        return None
    maps_ok = all(rd.tissue_points is not None and rd.tissue_index is not None for rd, _ in have)
    if maps_ok and len({rd.tissue_points.shape for rd, _ in have}) == 1 and len(have) <= 4:
        pts = have[0][0].tissue_points
        stride = max(1, int(np.ceil(pts.shape[0] / MAX_MAP_POINTS)))
        fig = plot_perfusion_maps(
            pts,
            {rd.label: rd.terminal_fraction[rd.tissue_index] for rd, _ in have},
            grid=have[0][0].pdf_grid,
            pdfs={rd.label: rd.pdf for rd, _ in have},
            kl={rd.label: k for rd, k in have[1:] if k is not None},
            stride=stride, point_size=2.0,
            figsize=(4.0 * len(have), 7.0),
        )  # fmt: skip
    else:
        fig = Figure(figsize=(6.0, 3.5), layout="constrained")
        ax = fig.subplots()
        for rd, k in have:
            lab = rd.label if k is None or rd is runs[0] else f"{rd.label} (KL = {k:.3f})"
            ax.plot(rd.pdf_grid, rd.pdf, label=lab)
        ax.set_xlabel("fraction of cardiac output")
        ax.set_ylabel("PDF")
        ax.legend(fontsize="small")
    fig.savefig(out / "perfusion.png", dpi=FIGURE_DPI)
    return "perfusion.png"


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    check_out_args(args)
    labels = _labels(args)
    runs = [load_run(d, label=lab) for d, lab in zip(args.runs, labels)]
    kl_first = kl_against_first(runs)
    rows = metrics_rows(runs, kl_first)
    notes = []
    with atomic_output_dir(args.out, command=NAME, overwrite=args.overwrite) as out:
        assert out is not None
        write_tables(out, rows, [str(Path(d)) for d in args.runs])
        files = ["metrics.csv", "metrics.md"]
        for rd in runs:
            if run_failure(rd) is not None:
                notes.append(f"run {rd.label} {run_failure(rd)}: no results tabulated, not drawn")
        pfw = _pressure_flow_wss(out, runs)
        if pfw is None:
            notes.append("no run is OK: pressure_flow_wss.png not written")
        else:
            files.append(pfw)
        files.append(_wia_grid(out, runs))
        perf = _perfusion(out, runs, kl_first)
        if perf is None:
            notes.append("no run has a perfusion PDF (no tissue): perfusion.png not written")
        else:
            files.append(perf)
        if len({rd.t.size for rd in runs}) > 1:
            notes.append("runs have different sample counts: waveforms resampled to the first's")
        write_json(out / "report.json", {"runs": rows, "files": files, "notes": notes})
    if args.json:
        print_json(rows)
    else:
        print(f"wrote {', '.join(files)} to {args.out}")
        for n in notes:
            print(f"note: {n}")
    return 0
