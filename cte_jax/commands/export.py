"""`cte-jax export`: a simulate run directory to VTK (via meshio) and CSV."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ._common import CommandError, positive_float, positive_int, print_json, write_json
from ._output import add_out_argument, atomic_output_dir, check_out_args
from ._rundir import RunData, load_run, schematic_network

NAME = "export"
HELP = "export a simulate run directory to VTK (network + per-vessel data) and CSV"
EXAMPLE = "cte-jax export run/ --vtk run.vtu --series run_vtk/ --csv run_csv/"

LOCATION_FRACTIONS = (0.0, 0.5, 1.0)
"""x/L of the inlet, mid and outlet samples used to place them along each centre-line."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("run_dir", metavar="RUN_DIR", help="a `cte-jax simulate --out` directory")
    p.add_argument(
        "--vtk", metavar="OUT.vtu",
        help="one file with period means (p, q, A, WSS at the points; R, r0, Eh/r0 per "
        "vessel); the extension picks the format (.vtu, .vtk)",
    )  # fmt: skip
    add_out_argument(p, option="--series", overwrite=False,
                     help="time series: one .vtu per sample plus a ParaView .vtu.series index")
    add_out_argument(p, option="--csv",
                     help="waveforms.csv (long table: t, vessel, location, p, q, A, WSS) and "
                     "vessels.csv")
    p.add_argument(
        "--stride", type=positive_int, default=8,
        help="write every N-th time sample for --series and --csv (default 8: 128 of 1024)",
    )  # fmt: skip
    p.add_argument(
        "--scale", type=positive_float, default=1.0,
        help="coordinate factor (default 1: cm; 10 for mm)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print what was written as JSON")


def _geometry(rd: RunData) -> tuple[Any, bool]:
    net = rd.network
    if net.centerlines is not None or (net.proximal is not None and net.distal is not None):
        return net, False
    return schematic_network(net), True


def vessel_table(rd: RunData) -> dict[str, np.ndarray]:
    """Per-vessel columns of a run: means at the mid-point, R, Eh/r0, terminal fraction.

    Returns:
        Column name (with unit) → [V] array.
    """
    from ..analysis.wia import reflection_index
    from ..units import MMHG
    from ._rundir import wss

    V = rd.network.n_vessels
    r = np.asarray(
        reflection_index(
            rd.p_mmhg[:, 1] * MMHG, rd.q[:, 1], rd.area[:, 1],
            np.asarray(rd.network.area0), rd.ehr, convention=rd.convention, rho=rd.rho,
        )
    )  # fmt: skip
    frac = np.zeros(V)
    frac[list(rd.network.terminals)] = rd.terminal_fraction
    return {
        "p_mean_mmHg": rd.p_mmhg[:, 1].mean(axis=0),
        "p_max_mmHg": rd.p_mmhg[:, 1].max(axis=0),
        "p_min_mmHg": rd.p_mmhg[:, 1].min(axis=0),
        "q_mean_ml_s": rd.q[:, 1].mean(axis=0),
        "A_mean_cm2": rd.area[:, 1].mean(axis=0),
        "wss_mean_dyn_cm2": wss(rd)[:, 1].mean(axis=0),
        "reflection": r,
        "ehr_dyn_cm2": np.asarray(rd.ehr, dtype=np.float64),
        "terminal_flow_fraction": frac,
    }


def _check_vtk_file(args: argparse.Namespace) -> None:
    """`--vtk FILE`: an existing file is replaced only with `--overwrite`, never a directory."""
    if not args.vtk:
        return
    f = Path(args.vtk)
    if f.is_dir():
        raise CommandError(f"--vtk {f}: is a directory; name a file")
    if f.exists() and not args.overwrite:
        raise CommandError(f"--vtk {f}: exists; pass --overwrite to replace it")
    for other in (args.series, args.csv):
        if other is not None and Path(other).resolve() in f.resolve().parents:
            raise CommandError(f"--vtk {f}: lies inside the output directory {other}")


def run(args: argparse.Namespace) -> int:
    """Execute the command."""
    from .. import export as E
    from ..units import MMHG
    from ._rundir import wss

    if not (args.vtk or args.series or args.csv):
        raise CommandError("nothing to do: give --vtk FILE, --series DIR and/or --csv DIR")
    if args.stride < 1:
        raise CommandError(f"--stride must be a positive integer, got {args.stride}")
    if not args.scale > 0:
        raise CommandError(f"--scale must be positive, got {args.scale}")
    check_out_args(args, "series", "csv")
    _check_vtk_file(args)
    rd = load_run(args.run_dir)
    net, schematic = _geometry(rd)
    p_dyn = rd.p_mmhg * MMHG
    tau = wss(rd)
    written: dict[str, Any] = {"run_dir": str(Path(args.run_dir)), "schematic_layout": schematic}
    if args.vtk:
        table = vessel_table(rd)
        cell = {k: table[k] for k in ("reflection", "ehr_dyn_cm2", "terminal_flow_fraction")}
        cell["radius_cm"] = np.asarray(net.radius)
        cell["length_cm"] = np.asarray(net.length)
        point = {
            "p_mean_mmHg": p_dyn.mean(axis=0) / MMHG,
            "p_max_mmHg": p_dyn.max(axis=0) / MMHG,
            "p_min_mmHg": p_dyn.min(axis=0) / MMHG,
            "q_mean_ml_s": rd.q.mean(axis=0),
            "A_mean_cm2": rd.area.mean(axis=0),
            "wss_mean_dyn_cm2": tau.mean(axis=0),
        }
        try:
            path = E.write_vtk(
                args.vtk, net, cell_data=cell, point_data=point, scale=args.scale,
                location_fractions=LOCATION_FRACTIONS,
            )  # fmt: skip
        except ImportError:
            raise CommandError("VTK export needs meshio (pip install meshio)") from None
        written["vtk"] = str(path)
    if args.series:
        with atomic_output_dir(args.series, command=NAME, overwrite=args.overwrite,
                               option="--series") as out:
            index = E.write_vtk_series(
                out, net, rd.t, p_dyn, rd.q, rd.area, wss=tau, stride=args.stride,
                scale=args.scale, location_fractions=LOCATION_FRACTIONS,
            )  # fmt: skip
            name = index.name
        written["series"] = str(Path(args.series) / name)
    if args.csv:
        with atomic_output_dir(args.csv, command=NAME, overwrite=args.overwrite,
                               option="--csv") as out:
            E.write_waveforms_csv(
                out / "waveforms.csv", rd.network, rd.t, p_dyn, rd.q, rd.area, wss=tau,
                stride=args.stride,
            )  # fmt: skip
            E.write_vessel_csv(out / "vessels.csv", rd.network, vessel_table(rd))
            write_json(out / "units.json", {
                "p_mmHg": "reported pressure (mmHg), including the convention's print offset "
                f"({rd.convention.pressure_offset_mmhg} mmHg)",
                "q_mls": "flow (ml/s)", "A_cm2": "area (cm^2)",
                "wss_dyn_cm2": "wall shear stress, eq. 6 (dyn/cm^2)",
                "location": "inlet, mid (grid point N//2), outlet of each vessel",
            })  # fmt: skip
        written["csv"] = [str(Path(args.csv) / n) for n in ("waveforms.csv", "vessels.csv")]
    if args.json:
        print_json(written)
    else:
        for key in ("vtk", "series", "csv"):
            if key in written:
                val = written[key]
                print(f"wrote {', '.join(val) if isinstance(val, list) else val}")
        if schematic:
            print("note: the run has no 3-D geometry; the VTK files use a schematic 2-D layout")
    return 0
