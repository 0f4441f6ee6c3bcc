r"""Scalar metrics of one simulated run: the numbers `cte-jax simulate` reports.

[`run_metrics`][cte_jax.analysis.summary.run_metrics] turns a
[`Solution`][cte_jax.Solution] and its [`Model`][cte_jax.Model] into a JSON-ready
dictionary; [`run_analysis`][cte_jax.analysis.summary.run_analysis] returns the same
dictionary together with the arrays behind it (terminal flows, the tissue
assignment, the flow PDFs) for writing and plotting. Both are host-side wrappers
(they return Python floats) around the pure functions of
[`wia`][cte_jax.analysis.wia], [`shear`][cte_jax.analysis.shear] and
[`perfusion`][cte_jax.analysis.perfusion]; for gradients or `vmap`, call those.

**Key vessels.** "MPA" is the root of the network, "LPA" and "RPA" its first and
second daughter (`topology.daughters[root]`; vessels 1 and 2 in both the built-in
network and the Colebank et al. 2021 network). Networks whose root has fewer
daughters report `None` for the missing ones.

**Metrics** (keys of the dictionary):

- `reflection` {mpa, lpa, rpa}: wave reflection coefficient R (eq. 27, Table 4) at
  the vessel mid-points, by the definition of the model's
  [`Convention`][cte_jax.Convention] (`wia_definition`, `wia_differencing`, recorded
  as `reflection_definition` and `reflection_differencing`). With the
  `"reference_script"` definition R depends on the absolute pressure, so the
  reported pressure (with the convention's print offset) is used, exactly as for the
  files in `reference/`.
- `wss_mean_dyn_cm2` {mpa, lpa, rpa}: time-mean wall shear stress at the mid-points
  (eq. 6, μ ū/δ with δ = √(νT/2π) from the model's μ, ρ and the inflow period),
  dyn/cm².
- `terminal_flow_fractions` {label: f}: mean flow of each terminal (at its outlet)
  over the sum of the terminal mean flows (= the mean inflow in a periodic steady
  state).
- `tissue` {n_points, n_terminals, empty_regions}: the tissue partition, when
  tissue is known; otherwise `None` and a `perfusion_note`.
- with a `baseline`: `kl_divergence` = D(baseline ‖ this run) (nats, eq. 28
  corrected, DESIGN.md §7) of the perfusion PDFs on the default grid
  ([`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]), or `None` with a `kl_note`
  saying why it could not be computed.

**Which tissue.** The PDF of this run uses its own tissue assignment. A run without
one (e.g. a lesion case whose network no longer matches the centre-line file) may
use the baseline's assignment instead when both have the same number of terminals,
matched in terminal order (`network.terminals`, ascending index; web splitting
shifts indices monotonically, so the order is kept); `kl_note` says so. The
baseline's PDF is its stored one when the baseline carries it, otherwise it is
computed from the baseline's terminal flows with the same assignment.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..units import MMHG
from .perfusion import TissueAssignment, assign_tissue, kl_divergence, pdf_grid, perfusion_pdf
from .perfusion import terminal_end_points as _terminal_end_points
from .shear import mean_wall_shear_stress
from .wia import LOCATIONS, reflection_index

KEY_VESSELS = ("mpa", "lpa", "rpa")
"""Names of the reported vessels: the root and its first two daughters."""


def key_vessels(topology: Any) -> dict[str, int | None]:
    """Indices of the MPA (root), LPA and RPA (its first two daughters).

    Arguments:
        topology: A [`Topology`][cte_jax.Topology] (or a `Network`).

    Returns:
        {"mpa": root, "lpa": daughter 0 or None, "rpa": daughter 1 or None}.
    """
    topo = getattr(topology, "topology", topology)
    root = int(topo.root)
    d = tuple(int(x) for x in topo.daughters[root])
    return {"mpa": root, "lpa": d[0] if d else None, "rpa": d[1] if len(d) > 1 else None}


@dataclasses.dataclass(frozen=True)
class Baseline:
    """What a previous run contributes to the KL divergence (host-side, numpy).

    Attributes:
        terminal_flow: Mean flow of each terminal (ml/s), [K], in terminal order.
        counts: Tissue points per terminal region of the baseline run, [K], or None.
        grid: Grid of `pdf` (fraction of cardiac output), [G], or None.
        pdf: The baseline's perfusion PDF on `grid`, [G], or None.
        source: Where it came from (for notes).
    """

    terminal_flow: np.ndarray
    counts: np.ndarray | None = None
    grid: np.ndarray | None = None
    pdf: np.ndarray | None = None
    source: str = ""


def load_baseline(run_dir: str | os.PathLike) -> Baseline:
    """Read the baseline data of a `cte-jax simulate --out` directory.

    Uses `analysis.npz` (exact terminal flows, tissue counts and PDF) when present,
    else the `mean_flow_ml_s` column of `terminals.csv`.

    Arguments:
        run_dir: The run directory.

    Returns:
        A [`Baseline`][cte_jax.analysis.summary.Baseline].

    Raises:
        ValueError: if the directory holds neither file, or they are malformed.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise ValueError(f"baseline {d}: not a directory (expected a `cte-jax simulate --out` dir)")
    npz = d / "analysis.npz"
    if npz.exists():
        import zipfile

        try:
            with np.load(npz, allow_pickle=False) as z:
                if "terminal_flow_ml_s" not in z:
                    raise ValueError(f"{npz}: no terminal_flow_ml_s array")
                get = {k: np.asarray(z[k]) for k in z.files}
        except EOFError:
            raise ValueError(f"{npz}: empty file (a damaged run)") from None
        except zipfile.BadZipFile as exc:
            raise ValueError(f"{npz}: damaged or truncated ({exc})") from None
        return Baseline(
            terminal_flow=get["terminal_flow_ml_s"].astype(np.float64),
            counts=get.get("tissue_counts"),
            grid=get.get("pdf_grid"),
            pdf=get.get("pdf"),
            source=str(d),
        )
    csv_path = d / "terminals.csv"
    if csv_path.exists():
        import csv

        with csv_path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows or "mean_flow_ml_s" not in rows[0]:
            raise ValueError(f"{csv_path}: expected a mean_flow_ml_s column")
        try:
            q = np.asarray([float(r["mean_flow_ml_s"]) for r in rows], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{csv_path}: non-numeric mean_flow_ml_s ({exc})") from None
        return Baseline(terminal_flow=q, source=str(d))
    raise ValueError(f"baseline {d}: no analysis.npz or terminals.csv (not a simulate run dir)")


@dataclasses.dataclass(frozen=True)
class RunAnalysis:
    """Metrics of one run and the arrays behind them (host-side, numpy).

    Attributes:
        metrics: The JSON-ready dictionary (see the module docstring).
        vessels: Key vessel indices {"mpa", "lpa", "rpa"}.
        terminal_flow: Mean flow of each terminal at its outlet (ml/s), [K].
        terminal_fraction: `terminal_flow` / its sum, [K].
        assignment: Tissue partition used for the PDF, or None.
        tissue_points: Tissue points (cm), [N, 3], when this run's own tissue is known.
        grid: PDF grid (fraction of cardiac output), [G], or None.
        pdf: This run's perfusion PDF on `grid`, [G], or None.
        baseline_pdf: The baseline's PDF on `grid`, [G], or None.
    """

    metrics: dict[str, Any]
    vessels: dict[str, int | None]
    terminal_flow: np.ndarray
    terminal_fraction: np.ndarray
    assignment: TissueAssignment | None = None
    tissue_points: np.ndarray | None = None
    grid: np.ndarray | None = None
    pdf: np.ndarray | None = None
    baseline_pdf: np.ndarray | None = None


def _per_vessel(values: np.ndarray, vessels: dict[str, int | None]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k, v in vessels.items():
        x = None if v is None else float(values[v])
        out[k] = x if x is not None and np.isfinite(x) else None
    return out


def reflection_at_midpoints(solution: Any, model: Any) -> np.ndarray:
    """R at the mid-point of every vessel, by the model's convention (eq. 27), [V].

    Arguments:
        solution: A [`Solution`][cte_jax.Solution] (p in dyn/cm² without the print
            offset, q in ml/s, area in cm², [time, 3, V]).
        model: Its [`Model`][cte_jax.Model] (A0 = π r0², Eh/r0 per vessel, convention).

    Returns:
        R per vessel (dimensionless).
    """
    offset = float(getattr(solution, "pressure_offset_mmhg", 0.0)) * MMHG
    r = _midpoint_reflection(
        jnp.asarray(solution.p), jnp.asarray(solution.q), jnp.asarray(solution.area),
        model.network.area0, model.ehr, model.rho, offset, convention=model.convention,
    )  # fmt: skip
    return np.asarray(r, dtype=np.float64)


@functools.partial(jax.jit, static_argnames=("convention",))
def _midpoint_reflection(p, q, area, area0, ehr, rho, p_offset, *, convention):
    # one compiled program (kept by the persistent cache) instead of ~50 eager ops
    mid = LOCATIONS["mid"]
    return reflection_index(p[:, mid], q[:, mid], area[:, mid], area0, ehr,
                            convention=convention, rho=rho, p_offset=p_offset)


def terminal_mean_flow(solution: Any, network: Any) -> np.ndarray:
    """Mean flow over the reported period at each terminal's outlet (ml/s), [K].

    Arguments:
        solution: A [`Solution`][cte_jax.Solution].
        network: The network (terminal order `network.terminals`).

    Returns:
        q̄_k in terminal order.
    """
    term = np.asarray(network.terminals, dtype=np.int64)
    return np.asarray(solution.q, dtype=np.float64)[:, LOCATIONS["outlet"]][:, term].mean(axis=0)


def tissue_assignment(network: Any, lungs: Any) -> TissueAssignment:
    """Nearest-terminal partition of `lungs` for `network` (host, once).

    Arguments:
        network: A network with 3D end points.
        lungs: Tissue points (cm), [N, 3], or an existing
            [`TissueAssignment`][cte_jax.analysis.perfusion.TissueAssignment] (returned
            as is after a size check).

    Returns:
        The assignment, slots in `network.terminals` order.

    Raises:
        ValueError: if an assignment has a different number of terminals, or the
            network has no 3D geometry (a `NetworkError`).
    """
    k = len(network.terminals)
    if isinstance(lungs, TissueAssignment):
        if lungs.n_terminals != k:
            raise ValueError(
                f"tissue assignment has {lungs.n_terminals} terminal regions, the network {k}"
            )
        return lungs
    return assign_tissue(np.asarray(lungs, dtype=np.float64), _terminal_end_points(network))


def run_analysis(
    solution: Any,
    model: Any,
    *,
    lungs: Any = None,
    baseline: Baseline | None = None,
    grid: np.ndarray | None = None,
) -> RunAnalysis:
    """Metrics of a run and their arrays (see the module docstring).

    Arguments:
        solution: A [`Solution`][cte_jax.Solution] of `model`.
        model: The [`Model`][cte_jax.Model] that was simulated. For `lungs` given as
            points its network needs 3D end points (attach centre-lines first).
        lungs: Tissue points (cm), [N, 3], a
            [`TissueAssignment`][cte_jax.analysis.perfusion.TissueAssignment], or None.
        baseline: A previous run ([`load_baseline`][cte_jax.analysis.summary.load_baseline]),
            or None.
        grid: PDF grid; default the baseline's grid when it carries a PDF, else
            [`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]().

    Returns:
        A [`RunAnalysis`][cte_jax.analysis.summary.RunAnalysis].

    Raises:
        ValueError: for tissue that does not fit the network.
    """
    net = model.network
    topo = net.topology
    vessels = key_vessels(topo)
    conv = model.convention
    metrics: dict[str, Any] = {}

    refl = reflection_at_midpoints(solution, model)
    metrics["reflection"] = _per_vessel(refl, vessels)
    metrics["reflection_definition"] = conv.wia_definition
    metrics["reflection_differencing"] = conv.wia_differencing
    per_location, _ = mean_wall_shear_stress(
        jnp.asarray(solution.q),
        jnp.asarray(solution.area),
        mu=model.mu,
        rho=model.rho,
        period=float(model.inflow.period),
    )
    wss_mid = np.asarray(per_location)[LOCATIONS["mid"]]
    metrics["wss_mean_dyn_cm2"] = _per_vessel(wss_mid, vessels)

    qt = terminal_mean_flow(solution, net)
    frac = qt / qt.sum()
    labels = topo.labels
    metrics["terminal_flow_fractions"] = {labels[t]: float(f) for t, f in zip(topo.terminals, frac)}

    assignment = None
    points = None
    if lungs is not None:
        assignment = tissue_assignment(net, lungs)
        if not isinstance(lungs, TissueAssignment):
            points = np.asarray(lungs, dtype=np.float64)
        counts = np.asarray(assignment.counts)
        metrics["tissue"] = {
            "n_points": assignment.n_points,
            "n_terminals": assignment.n_terminals,
            "empty_regions": int(np.sum(counts == 0)),
        }
    else:
        metrics["tissue"] = None
        metrics["perfusion_note"] = (
            "no tissue known for this network: no perfusion map or PDF "
            "(give lung points and centre-lines)"
        )

    if grid is None:
        use_base_grid = (
            baseline is not None and baseline.pdf is not None and baseline.grid is not None
        )
        g = np.asarray(baseline.grid) if use_base_grid else np.asarray(pdf_grid())
    else:
        g = np.asarray(grid, dtype=np.float64)

    pdf = None
    base_pdf = None
    kl_assignment = assignment
    notes: list[str] = []
    if kl_assignment is None and baseline is not None and baseline.counts is not None:
        if np.asarray(baseline.counts).shape != (qt.size,):
            notes.append(
                f"the baseline's tissue has {np.asarray(baseline.counts).size} terminal "
                f"regions, this run {qt.size} terminals: it cannot stand in for this run's"
            )
        else:
            c = jnp.asarray(np.asarray(baseline.counts, dtype=np.float64))
            kl_assignment = TissueAssignment(
                index=jnp.zeros(0, jnp.int32), counts=c, distance=jnp.zeros(0)
            )
            notes.append(
                "this run has no tissue: the baseline's tissue assignment was used, "
                "terminals matched in order"
            )
    if kl_assignment is not None:
        pdf = np.asarray(perfusion_pdf(jnp.asarray(frac), kl_assignment, jnp.asarray(g)))

    if baseline is not None:
        kl = None
        if pdf is None:
            notes.append(
                "KL not computed: no tissue assignment for this run "
                "(give lung points and centre-lines)"
            )
        elif baseline.pdf is not None and baseline.grid is not None:
            if np.asarray(baseline.grid).shape == g.shape and np.allclose(baseline.grid, g):
                base_pdf = np.asarray(baseline.pdf, dtype=np.float64)
            else:
                notes.append("the baseline's PDF is on another grid")
        if pdf is not None and base_pdf is None:
            bq = np.asarray(baseline.terminal_flow, dtype=np.float64)
            if bq.shape == qt.shape:
                base_pdf = np.asarray(
                    perfusion_pdf(jnp.asarray(bq / bq.sum()), kl_assignment, jnp.asarray(g))
                )
            else:
                notes.append(
                    f"KL not computed: the baseline has {bq.size} terminals and no stored "
                    f"PDF on this grid, this run {qt.size}"
                )
        if pdf is not None and base_pdf is not None:
            kl = float(kl_divergence(jnp.asarray(base_pdf), jnp.asarray(pdf), jnp.asarray(g)))
        metrics["kl_divergence"] = kl
        metrics["kl_direction"] = "D(baseline || this run)"
        metrics["kl_baseline"] = baseline.source
        if notes:
            metrics["kl_note"] = "; ".join(notes)

    return RunAnalysis(
        metrics=metrics,
        vessels=vessels,
        terminal_flow=qt,
        terminal_fraction=frac,
        assignment=assignment,
        tissue_points=points,
        grid=None if pdf is None else g,
        pdf=pdf,
        baseline_pdf=base_pdf,
    )


def run_metrics(
    solution: Any,
    model: Any,
    *,
    lungs: Any = None,
    baseline: Baseline | str | os.PathLike | None = None,
) -> dict[str, Any]:
    """JSON-ready metrics of a run: R, mean WSS, terminal flow fractions, KL.

    Arguments:
        solution: A [`Solution`][cte_jax.Solution] of `model` (the last period).
        model: The simulated [`Model`][cte_jax.Model].
        lungs: Tissue points (cm), [N, 3] (the network needs 3D end points), a
            [`TissueAssignment`][cte_jax.analysis.perfusion.TissueAssignment], or None
            (no perfusion, no KL).
        baseline: A [`Baseline`][cte_jax.analysis.summary.Baseline] or the directory of
            a previous `cte-jax simulate --out` run; adds `kl_divergence` =
            D(baseline ‖ this run).

    Returns:
        The dictionary described in the module docstring (floats, no arrays).

    Raises:
        ValueError: for tissue that does not fit the network, or an unreadable
            baseline directory.
    """
    if baseline is not None and not isinstance(baseline, Baseline):
        baseline = load_baseline(baseline)
    out = run_analysis(solution, model, lungs=lungs, baseline=baseline).metrics
    json.dumps(out)  # the contract: plain JSON types only
    return out
