"""The run directory of `cte-jax simulate --out`: analysis options, files, figures.

Shared by `simulate` (which writes a run directory), `export` and `report` (which
read one). A run directory holds:

| file | contents |
|---|---|
| `summary.json` | scalar results and metrics (see `cte_jax.analysis.summary`) |
| `waveforms.npz` | `t_s` [S], `p_mmHg`, `q_mls`, `A_cm2` [S, 3 (inlet, mid, outlet), V]; p is the reported pressure (with the convention's print offset) |
| `terminals.csv` | per terminal: label, mean flow (ml/s), mean/min/max outlet pressure (mmHg) |
| `model.npz` | what later commands need of the model: topology (daughters, terminals, labels), L, r0, A0, Eh/r0, grid, convention fields, ρ, μ, T, 3D geometry when known |
| `analysis.npz` | terminal mean flows and fractions; with tissue: points, assignment, PDF grid and PDF (and the baseline's PDF) |
| `network/` | the network in the reference text format (`Dimensions.txt`, `connectivity.txt`, `terminal_vessels.txt`) |
| `figures/` | with `--figures`: `wia.png`, `pressure_flow_wss.png`, `pathway.png`, `perfusion.png` (with tissue) |

Host-side (numpy, matplotlib); nothing here is jitted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from ._common import CommandError

FIGURE_DPI = 100
MAX_MAP_POINTS = 8000
"""Largest number of tissue points drawn in a perfusion map (the rest are strided out)."""


# ----------------------------------------------------------------------------- options


def add_analysis_arguments(p: argparse.ArgumentParser) -> None:
    """Register `--baseline`, `--figures`, `--lung-points` and `--centerlines`."""
    g = p.add_argument_group("analysis")
    g.add_argument(
        "--baseline", metavar="DIR",
        help="a previous run's --out directory: adds kl_divergence = D(baseline || this run) "
        "of the perfusion PDFs to summary.json",
    )  # fmt: skip
    g.add_argument(
        "--figures", action="store_true",
        help="write figures/ (WIA, p/q/WSS, pathway, perfusion map and PDF) into --out",
    )  # fmt: skip
    g.add_argument(
        "--lung-points", metavar="FILE",
        help="lung tissue points (x_mm,y_mm,z_mm CSV; default: the built-in lungs, or "
        "lung_points.csv next to a reference case directory)",
    )  # fmt: skip
    g.add_argument(
        "--centerlines", metavar="FILE",
        help="vessel centre-lines (vessel_0based,point_index,x_mm,y_mm,z_mm,r_mm CSV; "
        "default: centerlines.csv next to a reference case directory)",
    )  # fmt: skip


@dataclasses.dataclass
class AnalysisContext:
    """Everything the analysis of a simulate run needs besides the solution.

    Attributes:
        model: The model, its network with 3D geometry attached when known.
        lungs: Tissue points (cm), [N, 3], or None.
        tissue_source: Where the tissue came from, or None.
        notes: Why tissue or geometry is missing (copied into summary.json).
        baseline: The `--baseline` run, or None.
        figures: Write figures.
    """

    model: Any
    lungs: np.ndarray | None = None
    tissue_source: str | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    baseline: Any = None
    figures: bool = False


def _near(case_dir: Path, name: str) -> Path | None:
    for d in (case_dir.parent, case_dir.parent.parent):
        f = d / name
        if f.is_file():
            return f
    return None


def check_analysis_arguments(args: argparse.Namespace) -> Any:
    """Check the analysis options that need no model (cheap; call before building it).

    Returns:
        The `--baseline` run as a `cte_jax.analysis.summary.Baseline`, or None.

    Raises:
        CommandError: for `--figures` without `--out`, an unreadable `--baseline`, or a
            `--lung-points` / `--centerlines` file that does not exist.
    """
    from ..analysis.summary import load_baseline

    if getattr(args, "figures", False) and getattr(args, "out", None) is None:
        raise CommandError("--figures needs --out DIR")
    for opt in ("lung_points", "centerlines"):
        f = getattr(args, opt, None)
        if f is not None and not Path(f).is_file():
            raise CommandError(f"--{opt.replace('_', '-')} {f}: no such file")
    if not getattr(args, "baseline", None):
        return None
    try:
        baseline = load_baseline(args.baseline)
    except ValueError as exc:
        raise CommandError(f"--baseline: {exc}") from None
    # A failed run's flows are its frozen state: a KL against them would read as a result.
    try:
        summary = json.loads((Path(args.baseline) / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None  # the baseline reader above has judged the files it needs
    failed = summary_failure(summary)
    if failed is not None:
        raise CommandError(f"--baseline {args.baseline}: that run {failed}; give an OK run")
    return baseline


def prepare_analysis(args: argparse.Namespace, model: Any) -> AnalysisContext:
    """Resolve tissue, geometry and baseline for `cte-jax simulate` (before simulating).

    Tissue: the built-in network uses `default_lung_points()`; a reference case
    directory uses `lung_points.csv` and `centerlines.csv` found in its parent or
    grand-parent directory (the Colebank 2021 layout `inputs/<case>/` → `../../`),
    unless `--lung-points` / `--centerlines` name files. Files found automatically
    that do not fit the network are skipped with a note; files given explicitly that
    do not fit are an error.

    Raises:
        CommandError: for an unreadable `--baseline`, `--figures` without `--out`, or
            explicit tissue files that cannot be used.
    """
    import equinox as eqx

    from ..io import attach_centerlines, read_centerlines, read_lung_points

    baseline = check_analysis_arguments(args)
    figures = bool(getattr(args, "figures", False))
    ctx = AnalysisContext(model=model, baseline=baseline, figures=figures)
    net = model.network
    source = getattr(args, "network", None)
    case_dir = Path(source) if source is not None and Path(source).is_dir() else None

    cl_file = getattr(args, "centerlines", None)
    cl_explicit = cl_file is not None
    if cl_file is None and case_dir is not None:
        cl_file = _near(case_dir, "centerlines.csv")
    if cl_file is not None:
        try:
            net = attach_centerlines(net, read_centerlines(cl_file))
        except ValueError as exc:
            if cl_explicit:
                raise CommandError(f"--centerlines {cl_file}: {exc}") from None
            ctx.notes.append(f"{cl_file} not used ({exc})")

    lp_file = getattr(args, "lung_points", None)
    lp_explicit = lp_file is not None
    if lp_file is None and case_dir is not None:
        lp_file = _near(case_dir, "lung_points.csv")
    points = None
    if lp_file is not None:
        try:
            points = read_lung_points(lp_file)
        except ValueError as exc:
            if lp_explicit:
                raise CommandError(f"--lung-points {lp_file}: {exc}") from None
            ctx.notes.append(f"{lp_file} not used ({exc})")
        ctx.tissue_source = str(lp_file)
    elif source is None and net.distal is not None:
        from ..default_case import default_lung_points

        points = default_lung_points()
        ctx.tissue_source = "built-in lungs (default_lung_points())"
    if points is not None and net.distal is None:
        msg = "the network has no 3D end points for the tissue assignment"
        if lp_explicit:
            raise CommandError(f"--lung-points: {msg}; give --centerlines FILE")
        ctx.notes.append(f"{lp_file} not used ({msg})")
        points, ctx.tissue_source = None, None
    ctx.lungs = points
    if net is not model.network:
        ctx.model = eqx.tree_at(lambda m: m.network, model, net)
    return ctx


def analyse(ctx: AnalysisContext, solution: Any):
    """Run `cte_jax.analysis.summary.run_analysis` for a context.

    Returns:
        The `RunAnalysis`; its `metrics` gain `tissue_source` and `analysis_notes`.
    """
    from ..analysis.summary import run_analysis

    try:
        res = run_analysis(solution, ctx.model, lungs=ctx.lungs, baseline=ctx.baseline)
    except ValueError as exc:
        raise CommandError(f"analysis: {exc}") from None
    if res.metrics.get("tissue") is not None:
        res.metrics["tissue"]["source"] = ctx.tissue_source
    if ctx.notes:
        res.metrics["analysis_notes"] = list(ctx.notes)
    return res


def write_run_outputs(
    out: Path, ctx: AnalysisContext, solution: Any, analysis: Any, summary: dict[str, Any]
) -> None:
    """Write `model.npz`, `analysis.npz`, `network/` and (with `--figures`) `figures/`.

    Called by `simulate` inside its atomic output directory, before `summary.json`
    is written (notes added here end up in it). Figures are skipped, with a note,
    when the run failed (status not OK).
    """
    rd = run_data_from_solution(solution, ctx.model, analysis, summary, label="this run")
    save_run_data(out, rd)
    if ctx.figures:
        if int(solution.status) != 0:
            summary.setdefault("analysis_notes", []).append("figures skipped: the run failed")
            return
        summary["figures"] = write_figures(out / "figures", rd)


# ----------------------------------------------------------------------------- run data


@dataclasses.dataclass
class RunData:
    """One run, in memory (from a solution or read back from a run directory).

    Attributes:
        label: Name used in legends and tables.
        t: Sample times of the reported period (s), [S].
        p_mmhg: Reported pressure (mmHg, with the print offset), [S, 3, V].
        q: Flow (ml/s), [S, 3, V].
        area: Area (cm²), [S, 3, V].
        network: The network (3D geometry when known).
        ehr: Eh/r0 per vessel (dyn/cm²), [V].
        convention: The model's convention.
        rho: Density (g/cm³).
        mu: Viscosity (g cm⁻¹ s⁻¹).
        period: Cardiac period (s).
        x_locations: Distance of the inlet, mid and outlet samples from each vessel's
            inlet (cm), [3, V].
        summary: summary.json contents.
        terminal_flow: Mean terminal flows (ml/s), [K].
        tissue_points: Tissue points (cm), [N, 3], or None.
        tissue_index: Terminal slot of every tissue point, [N], or None.
        tissue_counts: Points per terminal region, [K], or None.
        pdf_grid: PDF grid, [G], or None.
        pdf: Perfusion PDF, [G], or None.
        baseline_pdf: The baseline's PDF on `pdf_grid`, or None.
    """

    label: str
    t: np.ndarray
    p_mmhg: np.ndarray
    q: np.ndarray
    area: np.ndarray
    network: Any
    ehr: np.ndarray
    convention: Any
    rho: float
    mu: float
    period: float
    x_locations: np.ndarray
    summary: dict[str, Any]
    terminal_flow: np.ndarray
    tissue_points: np.ndarray | None = None
    tissue_index: np.ndarray | None = None
    tissue_counts: np.ndarray | None = None
    pdf_grid: np.ndarray | None = None
    pdf: np.ndarray | None = None
    baseline_pdf: np.ndarray | None = None

    @property
    def terminal_fraction(self) -> np.ndarray:
        """Terminal flow fractions of the total terminal flow, [K]."""
        return self.terminal_flow / self.terminal_flow.sum()

    def key_vessels(self) -> dict[str, int | None]:
        """MPA, LPA, RPA indices (root and its first two daughters)."""
        from ..analysis.summary import key_vessels

        return key_vessels(self.network.topology)


def _x_locations(model: Any) -> np.ndarray:
    n = np.asarray(model.network.topology.n_intervals, dtype=np.float64)
    h = np.asarray(model.grid_spacing(), dtype=np.float64)
    return np.stack([np.zeros_like(n), np.floor(n / 2) * h, n * h])


def run_data_from_solution(
    solution: Any, model: Any, analysis: Any, summary: dict[str, Any], label: str = "run"
) -> RunData:
    """Collect a finished simulation into a `RunData`."""
    a = analysis
    return RunData(
        label=label,
        t=np.asarray(solution.t, dtype=np.float64),
        p_mmhg=np.asarray(solution.p_mmhg(), dtype=np.float64),
        q=np.asarray(solution.q, dtype=np.float64),
        area=np.asarray(solution.area, dtype=np.float64),
        network=model.network,
        ehr=np.asarray(model.ehr, dtype=np.float64),
        convention=model.convention,
        rho=float(model.rho),
        mu=float(model.mu),
        period=float(model.inflow.period),
        x_locations=_x_locations(model),
        summary=summary,
        terminal_flow=np.asarray(a.terminal_flow),
        tissue_points=a.tissue_points,
        tissue_index=None if a.assignment is None else np.asarray(a.assignment.index),
        tissue_counts=None if a.assignment is None else np.asarray(a.assignment.counts),
        pdf_grid=a.grid,
        pdf=a.pdf,
        baseline_pdf=a.baseline_pdf,
    )


def save_run_data(out: Path, rd: RunData) -> None:
    """Write `model.npz`, `analysis.npz` and `network/` of a run into `out`.

    (`summary.json`, `waveforms.npz` and `terminals.csv` are written by `simulate`.)
    """
    from ..io import write_reference_inputs
    from ..network import NetworkError

    net = rd.network
    topo = net.topology
    V = topo.n_vessels
    daughters = np.full((V, 3), -1, dtype=np.int64)
    for v, ds in enumerate(topo.daughters):
        daughters[v, : len(ds)] = ds
    conv = rd.convention
    arrays: dict[str, Any] = {
        "length_cm": np.asarray(net.length, dtype=np.float64),
        "radius_cm": np.asarray(net.radius, dtype=np.float64),
        "area0_cm2": np.asarray(net.area0, dtype=np.float64),
        "ehr_dyn_cm2": rd.ehr,
        "n_intervals": np.asarray(topo.n_intervals, dtype=np.int64),
        "x_locations_cm": rd.x_locations,
        "daughters": daughters,
        "terminals": np.asarray(topo.terminals, dtype=np.int64),
        "labels": np.asarray(topo.labels, dtype=str),
        "points_per_cm": np.int64(topo.points_per_cm),
        "period_s": np.float64(rd.period),
        "rho_g_cm3": np.float64(rd.rho),
        "mu_poise": np.float64(rd.mu),
        "convention": np.asarray(json.dumps({
            "name": conv.name,
            "wia_definition": conv.wia_definition,
            "wia_differencing": conv.wia_differencing,
            "pressure_offset_mmhg": conv.pressure_offset_mmhg,
            "grid_length": conv.grid_length,
        })),
    }  # fmt: skip
    if net.proximal is not None and net.distal is not None:
        arrays["proximal_cm"] = np.asarray(net.proximal, dtype=np.float64)
        arrays["distal_cm"] = np.asarray(net.distal, dtype=np.float64)
    if net.centerlines is not None:
        lines = [np.asarray(c, dtype=np.float64) for c in net.centerlines]
        arrays["centerline_points_cm"] = np.concatenate(lines)
        arrays["centerline_offsets"] = np.cumsum([0] + [c.shape[0] for c in lines])
    np.savez(out / "model.npz", **arrays)

    an: dict[str, Any] = {
        "terminal_index": np.asarray(topo.terminals, dtype=np.int64),
        "terminal_flow_ml_s": rd.terminal_flow,
        "terminal_fraction": rd.terminal_fraction,
    }
    for key, val in (
        ("tissue_points_cm", rd.tissue_points),
        ("tissue_index", rd.tissue_index),
        ("tissue_counts", rd.tissue_counts),
        ("pdf_grid", rd.pdf_grid),
        ("pdf", rd.pdf),
        ("baseline_pdf", rd.baseline_pdf),
    ):
        if val is not None:
            an[key] = np.asarray(val)
    np.savez(out / "analysis.npz", **an)
    try:
        write_reference_inputs(net, out / "network")
    except NetworkError as exc:  # e.g. a root that is not vessel 0
        rd.summary.setdefault("analysis_notes", []).append(f"network/ not written ({exc})")


def read_json_file(path: Path) -> Any:
    """A run's JSON file, or a one-line CommandError naming it (missing, empty, corrupt)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise CommandError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        return json.loads(text)
    except ValueError as exc:
        what = "empty" if not text.strip() else f"not valid JSON ({exc})"
        raise CommandError(f"{path}: {what}; the run is damaged, rerun it") from None


def read_npz_file(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Every array of a run's `.npz` file, or a one-line CommandError naming the file.

    Empty, truncated or foreign files (EOFError, BadZipFile, a missing array) are
    reported as damaged, never as a traceback.
    """
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise ValueError("not an .npz archive")
            missing = [k for k in required if k not in z.files]
            if missing:
                raise ValueError(f"no {', '.join(missing)} array")
            return {k: np.asarray(z[k]) for k in z.files}
    except OSError as exc:
        raise CommandError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except EOFError:
        raise CommandError(f"{path}: empty file; the run is damaged, rerun it") from None
    except (zipfile.BadZipFile, ValueError, KeyError) as exc:
        raise CommandError(f"{path}: damaged or truncated ({exc}); rerun the run") from None


def load_run(run_dir: str | Path, label: str | None = None) -> RunData:
    """Read a `cte-jax simulate --out` directory back.

    Raises:
        CommandError: for a directory that is not a complete run directory.
    """
    from ..conventions import CONVENTIONS, Convention
    from ..network import Network

    d = Path(run_dir)
    if not d.is_dir():
        raise CommandError(f"{d}: not a directory (expected a `cte-jax simulate --out` dir)")
    missing = [f for f in ("summary.json", "waveforms.npz", "model.npz") if not (d / f).is_file()]
    if missing:
        raise CommandError(
            f"{d}: not a complete run directory (missing {', '.join(missing)}); "
            "rerun `cte-jax simulate --out`"
        )
    summary = read_json_file(d / "summary.json")
    if not isinstance(summary, dict):
        raise CommandError(f"{d / 'summary.json'}: not a JSON object; rerun `cte-jax simulate`")
    w = read_npz_file(d / "waveforms.npz", ("t_s", "p_mmHg", "A_cm2"))
    if "q_mls" not in w and "q_ml_s" in w:  # the name before 0.2 (runs stay readable)
        w["q_mls"] = w.pop("q_ml_s")
    if "q_mls" not in w:
        raise CommandError(f"{d / 'waveforms.npz'}: damaged or truncated (no q_mls array); "
                           "rerun the run")
    t, p, q, a = (w[k] for k in ("t_s", "p_mmHg", "q_mls", "A_cm2"))
    m = read_npz_file(d / "model.npz", ("daughters", "length_cm", "radius_cm", "terminals",
                                        "labels", "points_per_cm", "convention"))
    an: dict[str, np.ndarray] = {}
    if (d / "analysis.npz").is_file():
        an = read_npz_file(d / "analysis.npz", ())
    daughters = [tuple(int(x) for x in row if x >= 0) for row in m["daughters"]]
    cl = None
    if "centerline_points_cm" in m:
        off = m["centerline_offsets"]
        pts = m["centerline_points_cm"]
        cl = [pts[off[i] : off[i + 1]] for i in range(len(off) - 1)]
    net = Network.build(
        m["length_cm"], m["radius_cm"], daughters,
        terminals=[int(x) for x in m["terminals"]],
        labels=[str(x) for x in m["labels"]],
        points_per_cm=int(m["points_per_cm"]),
        proximal=m.get("proximal_cm"), distal=m.get("distal_cm"), centerlines=cl,
    )  # fmt: skip
    cinfo = json.loads(str(m["convention"]))
    base = CONVENTIONS.get(cinfo["name"], Convention())
    conv = base.replace(**{k: v for k, v in cinfo.items() if k != "name"}, name=cinfo["name"])
    V = net.n_vessels
    qt = q[:, 2][:, list(net.terminals)].mean(axis=0)
    if p.shape[1:] != (3, V):
        raise CommandError(f"{d}: waveforms are {p.shape}, the network has {V} vessels")
    return RunData(
        label=label or d.name,
        t=t, p_mmhg=p, q=q, area=a, network=net, ehr=m["ehr_dyn_cm2"], convention=conv,
        rho=float(m["rho_g_cm3"]), mu=float(m["mu_poise"]), period=float(m["period_s"]),
        x_locations=m["x_locations_cm"], summary=summary,
        terminal_flow=an["terminal_flow_ml_s"] if "terminal_flow_ml_s" in an else qt,
        tissue_points=an.get("tissue_points_cm"), tissue_index=an.get("tissue_index"),
        tissue_counts=an.get("tissue_counts"), pdf_grid=an.get("pdf_grid"), pdf=an.get("pdf"),
        baseline_pdf=an.get("baseline_pdf"),
    )  # fmt: skip


def schematic_network(network: Any) -> Any:
    """The network with a schematic 2-D layout as its geometry (for VTK export).

    Each vessel is a straight segment of its own length: x is the distance from the
    root's inlet along the path, y spreads the terminals evenly (in depth-first
    order) and puts every internal vessel's outlet at the mean y of its terminals;
    z = 0. A daughter starts where its parent ends.

    Returns:
        A copy of `network` with `proximal` and `distal` set.
    """
    from ..network import Network

    topo = network.topology
    L = np.asarray(network.length, dtype=np.float64)
    V = topo.n_vessels
    leaf_y: dict[int, float] = {}
    order: list[int] = []
    stack = [topo.root]
    while stack:
        v = stack.pop()
        order.append(v)
        ds = topo.daughters[v]
        if not ds:
            leaf_y[v] = float(len(leaf_y))
        stack.extend(reversed(ds))
    y = np.zeros(V)
    for v in reversed(order):
        ds = topo.daughters[v]
        y[v] = leaf_y[v] if not ds else float(np.mean([y[c] for c in ds]))
    spread = max(float(L.mean()), 1e-3)
    prox, dist = np.zeros((V, 3)), np.zeros((V, 3))
    for v in order:
        par = topo.parent[v]
        start = dist[par].copy() if par >= 0 else np.array([0.0, y[v] * spread, 0.0])
        end_y = y[v] * spread
        dx = np.sqrt(max(L[v] ** 2 - (end_y - start[1]) ** 2, (0.25 * L[v]) ** 2))
        prox[v] = start
        dist[v] = np.array([start[0] + dx, end_y, 0.0])
    return Network.build(
        L, np.asarray(network.radius), topo.daughters, terminals=topo.terminals,
        labels=topo.labels, points_per_cm=topo.points_per_cm, proximal=prox, distal=dist,
    )  # fmt: skip


# ----------------------------------------------------------------------------- figures


def status_name(status: Any) -> str:
    """Lower-case name of a solver status (`"ok"`, `"non_finite"`, …).

    Accepts a `cte_jax.solver.Status` code (int or 0-d array) or a name as
    `summary.json` stores it; an unknown code reads `"status_<code>"`, a missing one
    `"unknown"`.
    """
    from ..solver import Status

    if status is None:
        return "unknown"
    if isinstance(status, str):
        return status.lower()
    code = int(np.asarray(status))
    try:
        return Status(code).name.lower()
    except ValueError:
        from ..treatment.search import TASK_FAILED

        return "task_failed" if code == TASK_FAILED else f"status_{code}"


def failure_label(status: Any) -> str | None:
    """None for an OK run, else `"FAILED (status non_finite)"` for titles and tables.

    A failed run's arrays are the solver's frozen state at the failing step, not a
    result: every figure, table and summary built from a run checks this first.
    """
    name = status_name(status)
    return None if name == "ok" else f"FAILED (status {name})"


def summary_failure(summary: Any) -> str | None:
    """`failure_label` of a run's `summary.json` contents (a dict).

    None for an OK run, and for a summary that records no status (runs written
    before it was recorded); `"ok": false` wins over a status that reads OK.
    """
    if not isinstance(summary, dict):
        return None
    status = summary.get("status") or "ok"
    if summary.get("ok") is False and status_name(status) == "ok":
        status = "failed"
    return failure_label(status)


def run_wia(rd: RunData, vessel: int):
    """WIA at the mid-point of one vessel of a run (the run's convention)."""
    from ..analysis.wia import wave_intensity_analysis
    from ..units import MMHG

    area0 = np.pi * float(np.asarray(rd.network.radius)[vessel]) ** 2
    return wave_intensity_analysis(
        rd.p_mmhg[:, 1, vessel] * MMHG, rd.q[:, 1, vessel], rd.area[:, 1, vessel],
        area0, float(rd.ehr[vessel]), convention=rd.convention, period=rd.period, rho=rd.rho,
    )  # fmt: skip


def phase(rd: RunData) -> np.ndarray:
    """Time within the reported period (s), starting at 0."""
    return rd.t - rd.t[0]


def named_vessels(rd: RunData) -> dict[str, int]:
    """{"MPA": i, "LPA": j, "RPA": k} for the key vessels the network has."""
    return {k.upper(): v for k, v in rd.key_vessels().items() if v is not None}


def wss(rd: RunData) -> np.ndarray:
    """Wall shear stress (dyn/cm², eq. 6) of a run, [S, 3, V]."""
    from ..analysis.shear import wall_shear_stress

    return np.asarray(wall_shear_stress(rd.q, rd.area, mu=rd.mu, rho=rd.rho, period=rd.period))


def pathway_terminal(rd: RunData) -> int:
    """The terminal farthest from the root inlet along the network (cm)."""
    topo = rd.network.topology
    L = np.asarray(rd.network.length)
    dist = {t: float(sum(L[v] for v in topo.path_to_root(t))) for t in topo.terminals}
    return max(topo.terminals, key=lambda t: (dist[t], -t))


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path, dpi=FIGURE_DPI)


def write_figures(directory: Path, rd: RunData) -> list[str]:
    """Write the figures of one run into `directory` (created).

    Returns:
        File names written.
    """
    from ..analysis.perfusion import pathway_profile
    from ..plots_analysis import plot_pathway, plot_perfusion_maps, plot_pressure_flow_wss, plot_wia
    from ..units import MMHG

    directory.mkdir(parents=True, exist_ok=True)
    written = []
    names = named_vessels(rd)
    t = phase(rd)
    waves = {n: run_wia(rd, v) for n, v in names.items()}
    fig = plot_wia(t, waves)
    r = rd.summary.get("reflection", {})
    fig.suptitle(
        "wave intensity at the mid-points ("
        + ", ".join(f"R_{n} = {r[n.lower()]:.3f}" for n in names if r.get(n.lower()) is not None)
        + f"; {rd.convention.wia_definition})",
        fontsize="medium",
    )
    _save(fig, directory / "wia.png")
    written.append("wia.png")

    vs = list(names.values())
    tau = wss(rd)
    fig = plot_pressure_flow_wss(
        t,
        {rd.label: {"p": rd.p_mmhg[:, 1, vs] * MMHG, "q": rd.q[:, 1, vs], "wss": tau[:, 1, vs]}},
        vessel_labels=list(names),
    )
    _save(fig, directory / "pressure_flow_wss.png")
    written.append("pressure_flow_wss.png")

    term = pathway_terminal(rd)
    path = rd.network.topology.path_to_root(term)
    prof = pathway_profile(
        path, rd.p_mmhg.mean(axis=0) * MMHG, rd.q.mean(axis=0),
        np.asarray(rd.network.length), x_locations=rd.x_locations,
    )  # fmt: skip
    fig = plot_pathway({rd.label: prof})
    fig.suptitle(
        f"MPA → terminal {rd.network.topology.labels[term]} ({len(path)} vessels)",
        fontsize="medium",
    )
    _save(fig, directory / "pathway.png")
    written.append("pathway.png")

    if rd.tissue_points is not None and rd.pdf is not None and rd.tissue_index is not None:
        values = rd.terminal_fraction[rd.tissue_index]
        pdfs = {rd.label: rd.pdf}
        if rd.baseline_pdf is not None:
            pdfs["baseline"] = rd.baseline_pdf
        kl = rd.summary.get("kl_divergence")
        fig = plot_perfusion_maps(
            rd.tissue_points, {rd.label: values}, grid=rd.pdf_grid, pdfs=pdfs,
            kl=None if kl is None else {rd.label: kl},
            stride=max(1, int(np.ceil(rd.tissue_points.shape[0] / MAX_MAP_POINTS))),
            point_size=2.0, figsize=(6.0, 7.0),
        )  # fmt: skip
        _save(fig, directory / "perfusion.png")
        written.append("perfusion.png")
    return written
