"""Matplotlib figures of the analysis results, after the paper's Figs. 3, 4, 6, 7 and 8.

Functions of arrays (numpy or JAX), returning a `matplotlib.figure.Figure` built
without pyplot (no global state, any backend; save with `fig.savefig`). Inputs are
in cgs as returned by [`cte_jax.analysis`][cte_jax.analysis]; the figures show
clinical units: pressure in mmHg, flow in ml/s, wall shear stress in dyn/cm², wave
intensity in W m⁻² s⁻² (1 g s⁻⁵ = 10⁻³ W m⁻² s⁻²).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from .analysis.perfusion import PathwayProfile
from .analysis.tree_flow import TreePathways
from .analysis.wia import WaveIntensity, classify_waves
from .units import MMHG

WI_SI = 1e-3
"""Wave intensity: g s⁻⁵ (cgs) → W m⁻² s⁻²."""

CLASS_COLOURS = {"FCW": "tab:red", "FEW": "tab:blue", "BCW": "tab:orange", "BEW": "tab:cyan"}


def plot_wia(
    t: np.ndarray,
    waves: Mapping[str, WaveIntensity],
    *,
    compare: Mapping[str, WaveIntensity] | None = None,
    labels: tuple[str, str] = ("", "compared"),
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """Wave intensities at several vessels (Fig. 8; Fig. 9d with `compare`).

    One panel per entry of `waves` (e.g. MPA, LPA, RPA mid-points): forward
    (≥ 0) and backward (≤ 0) time-normalised intensities (eq. 26), with the
    compression/expansion classes shaded (FCW, FEW, BCW, BEW).

    Arguments:
        t: Sample times (s), [T].
        waves: Panel title → 1-D [`WaveIntensity`][cte_jax.analysis.wia.WaveIntensity]
            (one vessel and location).
        compare: Optional second set with the same keys, drawn dotted (e.g. post-BPA).
        labels: Legend labels of `waves` and `compare`.
        figsize: Figure size (inches).

    Returns:
        The figure.
    """
    n = len(waves)
    fig = Figure(figsize=figsize or (4.0 * n, 3.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n, sharey=False))
    tt = np.asarray(t)
    for ax, (name, w) in zip(axes, waves.items()):
        cls = classify_waves(w)
        for key, arr in (("FCW", cls.fcw), ("FEW", cls.few), ("BCW", cls.bcw), ("BEW", cls.bew)):
            ax.fill_between(
                tt,
                0.0,
                np.asarray(arr) * WI_SI,
                color=CLASS_COLOURS[key],
                alpha=0.45,
                lw=0,
                label=key,
            )
        suffix = f" {labels[0]}" if labels[0] else ""
        ax.plot(tt, np.asarray(w.intensity_forward) * WI_SI, "k-", lw=0.8, label="forward" + suffix)
        ax.plot(tt, np.asarray(w.intensity_backward) * WI_SI, "k-", lw=0.8)
        if compare is not None and name in compare:
            c = compare[name]
            ax.plot(tt, np.asarray(c.intensity_forward) * WI_SI, "k:", lw=1.0, label=labels[1])
            ax.plot(tt, np.asarray(c.intensity_backward) * WI_SI, "k:", lw=1.0)
        ax.axhline(0.0, color="0.5", lw=0.5)
        ax.set_title(name)
        ax.set_xlabel("t (s)")
    axes[0].set_ylabel("wave intensity (W m$^{-2}$ s$^{-2}$)")
    axes[-1].legend(fontsize="small", loc="upper right")
    return fig


def plot_perfusion_maps(
    points: np.ndarray,
    maps: Mapping[str, np.ndarray],
    *,
    grid: np.ndarray | None = None,
    pdfs: Mapping[str, np.ndarray] | None = None,
    kl: Mapping[str, float] | None = None,
    vmax: float | None = None,
    point_size: float = 1.0,
    stride: int = 1,
    view: tuple[float, float] | None = None,
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """3-D perfusion maps side by side, with their flow PDFs below (Figs. 3, 9).

    Arguments:
        points: Tissue points (cm), [N, 3].
        maps: Scenario → perfusion per point [N] (fraction of cardiac output, see
            [`perfusion_map`][cte_jax.analysis.perfusion.perfusion_map]).
        grid: PDF grid [G] (with `pdfs`).
        pdfs: Scenario → density on `grid` [G]; drawn in one panel below the maps.
        kl: Scenario → KL divergence from the baseline, shown in the titles.
        vmax: Upper end of the shared colour scale (default: the largest value).
        point_size: Marker size.
        stride: Draw every `stride`-th point (large clouds).
        view: Camera (elevation, azimuth) in degrees; default matplotlib's.
        figsize: Figure size (inches).

    Returns:
        The figure.
    """
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    n = len(maps)
    rows = 2 if pdfs else 1
    fig = Figure(figsize=figsize or (4.0 * n, 4.0 * rows), layout="constrained")
    gs = fig.add_gridspec(rows, n)
    pts = np.asarray(points)[::stride]
    top = vmax if vmax is not None else max(float(np.max(np.asarray(m))) for m in maps.values())
    sc = None
    for j, (name, values) in enumerate(maps.items()):
        ax = fig.add_subplot(gs[0, j], projection="3d")
        sc = ax.scatter(
            pts[:, 0],
            pts[:, 1],
            pts[:, 2],
            c=np.asarray(values)[::stride],
            s=point_size,
            cmap="jet",
            vmin=0.0,
            vmax=top,
            linewidths=0,
        )
        title = name if not kl or name not in kl else f"{name}\nKL = {kl[name]:.3f}"
        ax.set_title(title)
        ax.set_axis_off()
        if view is not None:
            ax.view_init(elev=view[0], azim=view[1])
    if sc is not None:
        fig.colorbar(sc, ax=fig.axes[:n], shrink=0.6, label="fraction of cardiac output")
    if pdfs:
        ax = fig.add_subplot(gs[1, :])
        top_x = 0.0
        for name, dens in pdfs.items():
            d = np.asarray(dens)
            x = np.asarray(grid) if grid is not None else np.arange(d.size)
            ax.plot(x, d, label=name)
            support = np.flatnonzero(d > 1e-4 * d.max())
            top_x = max(top_x, float(x[support[-1]]) if support.size else float(x[-1]))
        if top_x > 0:
            ax.set_xlim(0.0, top_x)
        ax.set_xlabel("fraction of cardiac output")
        ax.set_ylabel("PDF")
        ax.legend()
    return fig


def plot_pressure_flow_wss(
    t: np.ndarray,
    scenarios: Mapping[str, Mapping[str, np.ndarray]],
    *,
    vessel_labels: Sequence[str],
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """Pressure, flow and wall shear stress in selected vessels for several scenarios (Fig. 4).

    Arguments:
        t: Sample times (s), [T].
        scenarios: Scenario → {"p": dyn/cm², "q": cm³/s, "wss": dyn/cm²}, each
            [T, n] for the n selected vessels (one location each).
        vessel_labels: Column titles, length n.
        figsize: Figure size (inches).

    Returns:
        The figure (rows p, q, WSS; one column per vessel).
    """
    n = len(vessel_labels)
    fig = Figure(figsize=figsize or (3.2 * n, 7.5), layout="constrained")
    axes = np.asarray(fig.subplots(3, n, sharex=True, squeeze=False))
    tt = np.asarray(t)
    rows = (("p", 1.0 / MMHG, "p (mmHg)"), ("q", 1.0, "q (ml/s)"), ("wss", 1.0, "WSS (dyn/cm$^2$)"))
    for name, data in scenarios.items():
        for i, (key, factor, _) in enumerate(rows):
            arr = np.asarray(data[key]).reshape(tt.size, n)
            for j in range(n):
                axes[i, j].plot(tt, arr[:, j] * factor, label=name)
    for i, (_, _, ylabel) in enumerate(rows):
        axes[i, 0].set_ylabel(ylabel)
    for j, lab in enumerate(vessel_labels):
        axes[0, j].set_title(lab)
        axes[-1, j].set_xlabel("t (s)")
    axes[0, -1].legend(fontsize="small")
    return fig


def plot_pathway(
    profiles: Mapping[str, PathwayProfile], *, figsize: tuple[float, float] | None = None
) -> Figure:
    """Mean pressure and flow along a pathway from the MPA to a terminal (Fig. 6).

    Arguments:
        profiles: Scenario → [`PathwayProfile`][cte_jax.analysis.perfusion.PathwayProfile].
        figsize: Figure size (inches).

    Returns:
        The figure (pressure and flow against distance from the MPA inlet).
    """
    fig = Figure(figsize=figsize or (8.0, 3.2), layout="constrained")
    ax_p, ax_q = fig.subplots(1, 2)
    for name, prof in profiles.items():
        x = np.asarray(prof.x)
        ax_p.plot(x, np.asarray(prof.p) / MMHG, "o-", ms=2.5, label=name)
        ax_q.plot(x, np.asarray(prof.q), "o-", ms=2.5, label=name)
    ax_p.set_ylabel("mean p (mmHg)")
    ax_q.set_ylabel("mean q (ml/s)")
    for ax in (ax_p, ax_q):
        ax.set_xlabel("distance from MPA inlet (cm)")
    ax_q.legend(fontsize="small")
    return fig


def plot_tree_pathways(
    pathways: Mapping[str, TreePathways],
    trees: Mapping[str, int],
    *,
    p_offset: float = 0.0,
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """Mean pressure and flow along the α and β pathways of structured trees against
    segment radius (Fig. 7c–d).

    Arguments:
        pathways: Scenario → [`TreePathways`][cte_jax.analysis.tree_flow.TreePathways]
            of all outlets (batch axis first).
        trees: Panel label (e.g. "T1") → outlet index into the batch axis.
        p_offset: Added to every pressure (dyn/cm²), e.g. the model's p0 to show
            absolute pressures.
        figsize: Figure size (inches).

    Returns:
        The figure: one column per tree, rows mean p (mmHg) and mean q (ml/s) on a
        logarithmic radius axis decreasing to the right; α solid, β dashed, one colour
        per scenario.
    """
    n = len(trees)
    fig = Figure(figsize=figsize or (2.6 * n + 0.6, 4.6), layout="constrained")
    axes = np.asarray(fig.subplots(2, n, squeeze=False))
    colours = [f"C{i}" for i in range(len(pathways))]
    for col, (label, k) in enumerate(trees.items()):
        ax_p, ax_q = axes[0, col], axes[1, col]
        for colour, (name, tp) in zip(colours, pathways.items(), strict=True):
            for path, style in (("alpha", "-"), ("beta", "--")):
                ok = np.asarray(getattr(tp, f"exists_{path}")[k])
                r = np.asarray(getattr(tp, f"radius_{path}")[k])[ok] * 1e4  # µm
                p = (np.asarray(getattr(tp, f"pressure_{path}")[k])[ok] + p_offset) / MMHG
                q = np.asarray(getattr(tp, f"flow_{path}")[k])[ok]
                lab = f"{name} ({'α' if path == 'alpha' else 'β'})"
                ax_p.plot(r, p, style, color=colour, lw=1.2, label=lab)
                ax_q.plot(r, q, style, color=colour, lw=1.2, label=lab)
        ax_p.set_title(label)
        for ax in (ax_p, ax_q):
            ax.set_xscale("log")
            ax.invert_xaxis()
        ax_q.set_yscale("log")
        ax_q.set_xlabel("radius (µm)")
        if col == 0:
            ax_p.set_ylabel("mean p (mmHg)")
            ax_q.set_ylabel("mean q (ml/s)")
    axes[0, -1].legend(fontsize="x-small")
    return fig
