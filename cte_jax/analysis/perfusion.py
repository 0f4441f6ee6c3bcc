r"""Lung perfusion maps, flow PDFs and the KL heterogeneity index (paper eq. 28, Fig. 3).

Pipeline (paper, "Perfusion"; DESIGN.md §7):

1. **Tissue** — lung tissue points in the network's frame (cm): a point cloud
   (e.g. [`cte_jax.io.read_lung_points`][cte_jax.io.read_lung_points]) or points
   sampled deterministically inside a closed surface mesh
   ([`tissue_points_from_mesh`][cte_jax.analysis.perfusion.tissue_points_from_mesh]).
2. **Assignment** — each tissue point is assigned to the terminal vessel whose
   distal end is nearest ([`assign_tissue`][cte_jax.analysis.perfusion.assign_tissue],
   a `scipy.spatial.cKDTree` query on the host, done once: it depends on geometry
   only, so it is a fixed integer index array for every scenario).
3. **Map** — the flow of a tissue point
   ([`perfusion_map`][cte_jax.analysis.perfusion.perfusion_map]). Mode
   `"terminal_fraction"` (what the paper does, the default): every point takes its
   terminal's mean flow as a fraction of cardiac output, f_k = q̄_k / CO. Mode
   `"per_point"`: that fraction divided by the number n_k of points of the region,
   f_k / n_k (the fraction of cardiac output delivered to the point itself; the map
   then sums to 1 over the tissue — its values are ~1/N, so the PDF needs a
   bandwidth and grid on that scale).
4. **PDF** — Gaussian kernel density estimate over the tissue points with
   reflection at 0 (support [0, ∞), like MATLAB `ksdensity(…, 'Support', 'positive',
   'BoundaryCorrection', 'reflection')`), bandwidth h = 0.009 (Fig. 3):
   $\hat f(x) = \frac{1}{N h}\sum_i [\varphi(\frac{x - v_i}{h}) + \varphi(\frac{x + v_i}{h})]$,
   φ the standard normal density. Points of one region share one value, so the sum
   runs over the K terminals with weights n_k/N — identical to the sum over the N
   points and K/N times cheaper.
5. **KL** — on a fixed grid, the densities become discrete distributions
   a_w = f̂_A(x_w) Δ_w / Σ f̂_A Δ (trapezoid weights Δ_w) and
   $D(\mathcal A\|\mathcal B) = \sum_w a_w \log(a_w / b_w) \ge 0$, 𝒜 the baseline
   (normotensive). The paper's printed eq. 28 has the ratio inverted (it would be
   ≤ 0); `reverse=True` gives D(𝓑‖𝓐).

**Grid.** [`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]: 4001 uniform points on
[0, 0.5] (Δx = 1.25·10⁻⁴ = h/72) by default, fixed so that baseline and case share
it. It covers terminal fractions up to 0.5 − 6h; the KL is converged on it
(DESIGN.md notes ~10 % changes between 100- and 2000-point grids of the kind
`ksdensity` uses by default; see docs/analysis.md for the measured values).

**NaN safety.** Terms with a_w = 0 are exactly 0 (double `where`: the log sees 1
there), and b_w is floored at `eps` = 10⁻³⁰ inside the log, so the value and the
gradient with respect to the terminal flows are finite even where densities
underflow; where 𝒜 has mass and 𝓑 has none the divergence is then large but
finite (a_w · log(a_w/eps)).

Everything from step 3 on is pure JAX (jit/vmap/grad in the terminal flows).
The pathway helpers at the end give mean p and q along the path from the MPA to a
terminal (Fig. 6).
"""

from __future__ import annotations

import os
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..network import Network, NetworkError, Topology

PerfusionMode = Literal["terminal_fraction", "per_point"]

BANDWIDTH: float = 0.009
"""Default KDE bandwidth (fraction of cardiac output), paper Fig. 3."""


# ----------------------------------------------------------------------------- tissue


def _load_geometry(mesh: Any) -> Any:
    import trimesh

    obj = mesh
    if isinstance(mesh, (str, os.PathLike)):
        obj = trimesh.load(os.fspath(mesh))
    if isinstance(obj, trimesh.Scene):
        obj = obj.to_geometry()
    return obj


def _inside_columns(
    vertices: np.ndarray, faces: np.ndarray, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray
) -> np.ndarray:
    """Grid points (xs × ys × zs) inside a closed triangle mesh, by ray parity along z.

    For each (x, y) column a vertical ray is intersected with the triangles whose
    xy bounding box holds it; a grid point is inside when an odd number of
    intersections lie below it.
    """
    tri = vertices[faces]  # [F, 3, 3]
    x0, y0 = xs[0], ys[0]
    hx = xs[1] - xs[0] if xs.size > 1 else 1.0
    hy = ys[1] - ys[0] if ys.size > 1 else 1.0
    i_lo = np.clip(np.ceil((tri[:, :, 0].min(1) - x0) / hx), 0, xs.size).astype(np.int64)
    i_hi = np.clip(np.floor((tri[:, :, 0].max(1) - x0) / hx), -1, xs.size - 1).astype(np.int64)
    j_lo = np.clip(np.ceil((tri[:, :, 1].min(1) - y0) / hy), 0, ys.size).astype(np.int64)
    j_hi = np.clip(np.floor((tri[:, :, 1].max(1) - y0) / hy), -1, ys.size - 1).astype(np.int64)
    ni = np.maximum(i_hi - i_lo + 1, 0)
    nj = np.maximum(j_hi - j_lo + 1, 0)
    count = ni * nj
    f = np.repeat(np.arange(tri.shape[0]), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    ci = i_lo[f] + k // np.maximum(nj[f], 1)
    cj = j_lo[f] + k % np.maximum(nj[f], 1)
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    px, py = xs[ci], ys[cj]
    # barycentric coordinates of (px, py) in the xy projection
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(det) > 1e-300
    det = np.where(ok, det, 1.0)
    l1 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / det
    l2 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / det
    l3 = 1.0 - l1 - l2
    hit = ok & (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
    zhit = (l1 * a[:, 2] + l2 * b[:, 2] + l3 * c[:, 2])[hit]
    col = (ci * ys.size + cj)[hit]
    # count intersections below each grid z, per column, by a sorted composite key
    zmin, zmax = (
        min(zs.min(), zhit.min(initial=zs.min())),
        max(zs.max(), zhit.max(initial=zs.max())),
    )
    scale = 0.5 / (zmax - zmin + 1.0)
    key_hit = np.sort(col + (zhit - zmin) * scale)
    cols = (np.arange(xs.size)[:, None] * ys.size + np.arange(ys.size)[None, :]).reshape(-1)
    key_pt = cols[:, None] + (zs[None, :] - zmin) * scale
    below = np.searchsorted(key_hit, key_pt) - np.searchsorted(key_hit, cols)[:, None]
    return (below % 2 == 1).reshape(xs.size, ys.size, zs.size)


def tissue_points_from_mesh(
    mesh: str | os.PathLike | Any,
    *,
    spacing: float | None = None,
    n_points: int | None = None,
    seed: int = 0,
    scale: float = 1.0,
) -> np.ndarray:
    """Lung tissue points from a mesh or point-cloud file (host, numpy).

    A point cloud (a PLY/OBJ without faces, or a `trimesh.PointCloud`) is returned
    as is. For a closed triangle surface (STL/OBJ/PLY, or a `trimesh.Trimesh`),
    interior points are sampled deterministically: the cell centres of a regular
    grid with the given `spacing`, shifted by a tiny irrational fraction of a cell
    so that no ray runs exactly along a mesh edge, kept when inside (ray parity
    along z). With `n_points` instead of `spacing`, the spacing is chosen from the
    mesh volume so that about `n_points` points fall inside; with `seed` ≠ 0 the
    grid origin is additionally shifted by a seeded random fraction of a cell.

    Arguments:
        mesh: Path of a file trimesh can load (STL, OBJ, PLY, …) or a trimesh object.
        spacing: Grid spacing in the mesh's units.
        n_points: Approximate number of interior points (default 20000 when
            `spacing` is not given).
        seed: Seed of the grid offset (0: no random offset).
        scale: Factor applied to the returned coordinates (e.g. 0.1 for mm → cm).

    Returns:
        Points [n, 3] (mesh units × `scale`).

    Raises:
        ValueError: for a surface that is not closed (watertight), or no point inside.
    """
    import trimesh

    obj = _load_geometry(mesh)
    if isinstance(obj, trimesh.PointCloud):
        return np.asarray(obj.vertices, dtype=np.float64) * scale
    if not isinstance(obj, trimesh.Trimesh):
        raise ValueError(f"cannot read tissue from a {type(obj).__name__}")
    if len(obj.faces) == 0:
        return np.asarray(obj.vertices, dtype=np.float64) * scale
    if not obj.is_watertight:
        raise ValueError(
            "the tissue surface is not closed (watertight); cannot decide which grid points "
            "are inside — repair it or pass a point cloud"
        )
    lo, hi = obj.bounds
    if spacing is None:
        target = 20000 if n_points is None else int(n_points)
        if target < 1:
            raise ValueError(f"n_points must be positive, got {n_points}")
        spacing = float(np.cbrt(abs(obj.volume) / target))
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    shift = np.array([np.sqrt(2.0), np.sqrt(3.0), np.sqrt(5.0)]) * 1e-4
    if seed:
        shift = shift + np.random.default_rng(seed).uniform(-0.5, 0.5, 3)
    axes = [
        np.arange(lo[d] + (0.5 + shift[d]) * spacing, hi[d], spacing, dtype=np.float64)
        for d in range(3)
    ]
    if any(a.size == 0 for a in axes):
        raise ValueError(f"spacing {spacing} is larger than the mesh")
    inside = _inside_columns(
        np.asarray(obj.vertices, dtype=np.float64), np.asarray(obj.faces), *axes
    )
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([gx[inside], gy[inside], gz[inside]], axis=1)
    if pts.shape[0] == 0:
        raise ValueError("no grid point falls inside the mesh; use a smaller spacing")
    return pts * scale


def terminal_end_points(network: Network) -> np.ndarray:
    """Distal end points of the terminal vessels (cm), [K, 3], in `network.terminals` order.

    Raises:
        NetworkError: if the network carries no 3D geometry (see
            [`cte_jax.io.attach_centerlines`][cte_jax.io.attach_centerlines]).
    """
    if network.distal is None:
        raise NetworkError(
            "the network has no 3D end points; attach centrelines first "
            "(cte_jax.io.attach_centerlines)"
        )
    return np.asarray(network.distal)[np.asarray(network.terminals)]


class TissueAssignment(eqx.Module):
    """Nearest-terminal partition of the tissue points.

    Attributes:
        index: Terminal slot (0…K−1, the order of the terminal points given) of each
            tissue point, [N].
        counts: Number of tissue points n_k of each terminal region, [K] (float).
        distance: Distance of each tissue point to its terminal end (input units), [N].
    """

    index: Int[Array, " N"]
    counts: Float[Array, " K"]
    distance: Float[Array, " N"]

    @property
    def n_points(self) -> int:
        """Number of tissue points N."""
        return int(self.index.shape[0])

    @property
    def n_terminals(self) -> int:
        """Number of terminals K."""
        return int(self.counts.shape[0])


def assign_tissue(
    tissue_points: Float[ArrayLike, "N 3"], terminal_points: Float[ArrayLike, "K 3"]
) -> TissueAssignment:
    """Assign every tissue point to its nearest terminal end (host, `cKDTree`, once).

    Arguments:
        tissue_points: Lung tissue points (cm), [N, 3].
        terminal_points: Distal ends of the K terminal vessels (cm), [K, 3] (e.g.
            [`terminal_end_points`][cte_jax.analysis.perfusion.terminal_end_points]).

    Returns:
        A [`TissueAssignment`][cte_jax.analysis.perfusion.TissueAssignment]; ties go
        to the lower terminal slot.

    Raises:
        ValueError: for arrays that are not [n, 3], empty or non-finite.
    """
    from scipy.spatial import cKDTree

    tissue = np.asarray(tissue_points, dtype=np.float64)
    ends = np.asarray(terminal_points, dtype=np.float64)
    for name, x in (("tissue_points", tissue), ("terminal_points", ends)):
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
            raise ValueError(f"{name} must be a non-empty [n, 3] array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains non-finite coordinates")
    dist, idx = cKDTree(ends).query(tissue, k=1)
    counts = np.bincount(idx, minlength=ends.shape[0]).astype(np.float64)
    return TissueAssignment(
        index=jnp.asarray(idx, dtype=jnp.int32),
        counts=jnp.asarray(counts),
        distance=jnp.asarray(dist),
    )


# ----------------------------------------------------------------------------- maps


def flow_fractions(
    terminal_flow: Float[ArrayLike, "... K"],
    cardiac_output: Float[ArrayLike, "..."] | None = None,
) -> Array:
    """Terminal mean flows as fractions of cardiac output, f_k = q̄_k / CO.

    Arguments:
        terminal_flow: Mean flow of each terminal (cm³/s), last axis K.
        cardiac_output: CO (cm³/s); default Σ_k q̄_k (equal to the mean inflow in a
            periodic steady state, by mass conservation).

    Returns:
        f, same shape as `terminal_flow`.
    """
    q = jnp.asarray(terminal_flow)
    co = (
        jnp.sum(q, axis=-1, keepdims=True)
        if cardiac_output is None
        else (jnp.asarray(cardiac_output)[..., None])
    )
    return q / co


def region_values(
    fractions: Float[ArrayLike, "... K"],
    assignment: TissueAssignment,
    *,
    mode: PerfusionMode = "terminal_fraction",
) -> Array:
    """Flow value of each terminal region (what each of its points receives).

    Arguments:
        fractions: Flow fractions f_k of cardiac output, last axis K.
        assignment: The tissue partition.
        mode: `"terminal_fraction"`: f_k; `"per_point"`: f_k / n_k (0 for an empty
            region).

    Returns:
        Values per terminal, same shape as `fractions`.
    """
    f = jnp.asarray(fractions)
    if mode == "terminal_fraction":
        return f
    if mode == "per_point":
        n = assignment.counts
        return jnp.where(n > 0, f / jnp.where(n > 0, n, 1.0), 0.0)
    raise ValueError(f"mode must be 'terminal_fraction' or 'per_point', got {mode!r}")


def perfusion_map(
    fractions: Float[ArrayLike, "... K"],
    assignment: TissueAssignment,
    *,
    mode: PerfusionMode = "terminal_fraction",
) -> Array:
    """Perfusion of every tissue point (paper step 3, Fig. 3).

    Arguments:
        fractions: Flow fractions of cardiac output per terminal, last axis K
            (see [`flow_fractions`][cte_jax.analysis.perfusion.flow_fractions]).
        assignment: The tissue partition.
        mode: `"terminal_fraction"` (paper): each point takes its terminal's fraction;
            `"per_point"`: the fraction divided by the number of points of the region.

    Returns:
        Values per tissue point, shape `fractions.shape[:-1] + (N,)`.
    """
    return jnp.take(region_values(fractions, assignment, mode=mode), assignment.index, axis=-1)


# ----------------------------------------------------------------------------- PDF, KL


def pdf_grid(x_max: float = 0.5, n: int = 4001) -> Array:
    """The fixed evaluation grid of the flow PDFs: `n` uniform points on [0, x_max].

    Arguments:
        x_max: Upper end (fraction of cardiac output).
        n: Number of points.

    Returns:
        Grid [n].
    """
    if n < 2 or not x_max > 0:
        raise ValueError(f"need n ≥ 2 and x_max > 0, got n={n}, x_max={x_max}")
    return jnp.linspace(0.0, x_max, n)


def _kernel_sum(x: Array, s: Array, w: Array, h: float | Array, reflect: bool) -> Array:
    d = x[:, None] - s[..., None, :]
    k = jnp.exp(-0.5 * (d / h) ** 2)
    if reflect:
        k = k + jnp.exp(-0.5 * ((x[:, None] + s[..., None, :]) / h) ** 2)
    return jnp.sum(k * w[..., None, :], axis=-1)


def gaussian_kde(
    samples: Float[ArrayLike, "... n"],
    grid: Float[ArrayLike, " G"],
    *,
    bandwidth: float | Float[ArrayLike, ""] = BANDWIDTH,
    weights: Float[ArrayLike, "... n"] | None = None,
    reflect: bool = True,
    chunk: int = 2048,
) -> Array:
    """Gaussian kernel density estimate on a grid, optionally reflected at 0.

    f̂(x) = (1/h) Σ_i w_i [φ((x − v_i)/h) + φ((x + v_i)/h)], Σ w_i = 1, φ the
    standard normal density; without reflection the second term is dropped. With
    reflection the estimate is a density on [0, ∞) (grids should start at 0).
    More than `chunk` samples are summed in chunks (`lax.scan`), so memory stays
    O(G · chunk).

    Arguments:
        samples: Sample values v_i, last axis n (leading axes are a batch).
        grid: Evaluation points, [G].
        bandwidth: Kernel standard deviation h.
        weights: Non-negative sample weights (normalised here); default uniform.
        reflect: Reflect the kernels at 0.
        chunk: Samples per chunk.

    Returns:
        Density on the grid, shape `samples.shape[:-1] + (G,)`.
    """
    s = jnp.asarray(samples)
    x = jnp.asarray(grid)
    w = jnp.ones_like(s) if weights is None else jnp.broadcast_to(jnp.asarray(weights), s.shape)
    w = w / jnp.sum(w, axis=-1, keepdims=True)
    n = s.shape[-1]
    if n <= chunk:
        total = _kernel_sum(x, s, w, bandwidth, reflect)
    else:
        m = -(-n // chunk)
        pad = m * chunk - n
        widths = [(0, 0)] * (s.ndim - 1) + [(0, pad)]
        sp = jnp.moveaxis(jnp.pad(s, widths).reshape(*s.shape[:-1], m, chunk), -2, 0)
        wp = jnp.moveaxis(jnp.pad(w, widths).reshape(*s.shape[:-1], m, chunk), -2, 0)

        def body(acc, sw):
            return acc + _kernel_sum(x, sw[0], sw[1], bandwidth, reflect), None

        total, _ = jax.lax.scan(body, jnp.zeros(s.shape[:-1] + x.shape, s.dtype), (sp, wp))
    return total / (bandwidth * jnp.sqrt(2.0 * jnp.pi))


def perfusion_pdf(
    fractions: Float[ArrayLike, "... K"],
    assignment: TissueAssignment,
    grid: Float[ArrayLike, " G"] | None = None,
    *,
    bandwidth: float | Float[ArrayLike, ""] = BANDWIDTH,
    mode: PerfusionMode = "terminal_fraction",
    reflect: bool = True,
) -> Array:
    """Flow PDF over the tissue points (paper step 4): KDE of the perfusion map.

    Equal to [`gaussian_kde`][cte_jax.analysis.perfusion.gaussian_kde] of
    [`perfusion_map`][cte_jax.analysis.perfusion.perfusion_map] over all N points,
    computed over the K regions with weights n_k/N.

    Arguments:
        fractions: Flow fractions of cardiac output per terminal, last axis K.
        assignment: The tissue partition.
        grid: Evaluation grid (default [`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]()).
        bandwidth: Kernel standard deviation (default 0.009, Fig. 3).
        mode: Perfusion mode, see `perfusion_map`.
        reflect: Reflect at 0 (default, paper Fig. 3).

    Returns:
        Density on the grid, shape `fractions.shape[:-1] + (G,)`.
    """
    g = pdf_grid() if grid is None else grid
    v = region_values(fractions, assignment, mode=mode)
    return gaussian_kde(v, g, bandwidth=bandwidth, weights=assignment.counts, reflect=reflect)


def grid_masses(pdf: Float[ArrayLike, "... G"], grid: Float[ArrayLike, " G"]) -> Array:
    """Discrete distribution of a density on a grid: f(x_w) Δ_w / Σ f Δ (trapezoid Δ_w).

    Arguments:
        pdf: Density values on the grid, last axis G.
        grid: Grid points (ascending), [G].

    Returns:
        Probability masses summing to 1 along the last axis.
    """
    x = jnp.asarray(grid)
    dx = jnp.diff(x)
    wq = 0.5 * (jnp.concatenate([dx, jnp.zeros(1)]) + jnp.concatenate([jnp.zeros(1), dx]))
    m = jnp.asarray(pdf) * wq
    return m / jnp.sum(m, axis=-1, keepdims=True)


def trapezoid(pdf: Float[ArrayLike, "... G"], grid: Float[ArrayLike, " G"]) -> Array:
    """Trapezoid integral of a density over its grid (≈ 1 for a KDE covering its data)."""
    x = jnp.asarray(grid)
    f = jnp.asarray(pdf)
    return jnp.sum(0.5 * (f[..., 1:] + f[..., :-1]) * jnp.diff(x), axis=-1)


def kl_divergence(
    pdf_a: Float[ArrayLike, "... G"],
    pdf_b: Float[ArrayLike, "... G"],
    grid: Float[ArrayLike, " G"],
    *,
    eps: float = 1e-30,
    reverse: bool = False,
) -> Array:
    """Kullback–Leibler divergence D(𝒜‖𝓑) = Σ_w a_w log(a_w / b_w) (eq. 28, corrected).

    Arguments:
        pdf_a: Baseline (normotensive) density on `grid`.
        pdf_b: Compared density on `grid` (broadcasts against `pdf_a`).
        grid: The shared grid.
        eps: Floor of b_w inside the log (see the module docstring).
        reverse: Compute D(𝓑‖𝒜) instead.

    Returns:
        D ≥ 0 (nats), broadcast leading shape.
    """
    a = grid_masses(pdf_a, grid)
    b = grid_masses(pdf_b, grid)
    if reverse:
        a, b = b, a
    pos = a > 0
    a_safe = jnp.where(pos, a, 1.0)
    terms = jnp.where(pos, a * (jnp.log(a_safe) - jnp.log(jnp.maximum(b, eps))), 0.0)
    return jnp.sum(terms, axis=-1)


def perfusion_kl(
    fractions_a: Float[ArrayLike, "... K"],
    fractions_b: Float[ArrayLike, "... K"],
    assignment: TissueAssignment,
    grid: Float[ArrayLike, " G"] | None = None,
    *,
    bandwidth: float | Float[ArrayLike, ""] = BANDWIDTH,
    mode: PerfusionMode = "terminal_fraction",
    reverse: bool = False,
    eps: float = 1e-30,
) -> Array:
    """Flow-heterogeneity index: KL divergence of two perfusion PDFs (paper steps 1–5).

    Arguments:
        fractions_a: Baseline terminal flow fractions (normotensive), last axis K.
        fractions_b: Compared terminal flow fractions (disease / treatment).
        assignment: The tissue partition.
        grid: Evaluation grid (default `pdf_grid()`).
        bandwidth: KDE bandwidth.
        mode: Perfusion mode.
        reverse: Compute D(𝓑‖𝒜).
        eps: Floor of the compared masses in the log.

    Returns:
        D(𝒜‖𝓑) (nats).
    """
    g = pdf_grid() if grid is None else jnp.asarray(grid)
    pa = perfusion_pdf(fractions_a, assignment, g, bandwidth=bandwidth, mode=mode)
    pb = perfusion_pdf(fractions_b, assignment, g, bandwidth=bandwidth, mode=mode)
    return kl_divergence(pa, pb, g, eps=eps, reverse=reverse)


# ----------------------------------------------------------------------------- pathways


def pathway(topology: Topology | Network, terminal: int) -> tuple[int, ...]:
    """Vessels from the root (MPA) down to vessel `terminal`, inclusive (host, static).

    Arguments:
        topology: A [`Topology`][cte_jax.Topology] or [`Network`][cte_jax.Network].
        terminal: Vessel index (usually a terminal; any vessel is accepted).

    Returns:
        The path as a tuple of vessel indices.

    Raises:
        NetworkError: for an index outside the network.
    """
    topo = topology.topology if isinstance(topology, Network) else topology
    if not 0 <= int(terminal) < topo.n_vessels:
        raise NetworkError(f"vessel index {terminal} is outside 0..{topo.n_vessels - 1}")
    return topo.path_to_root(int(terminal))


class PathwayProfile(eqx.Module):
    """Mean pressure and flow along a pathway, three locations per vessel (Fig. 6).

    Attributes:
        vessel: Vessel index of each entry, [3P].
        location: 0/1/2 (inlet, mid, outlet) of each entry, [3P].
        x: Distance from the root's inlet along the path (cm), [3P].
        p: Mean pressure (units of the input, cgs: dyn/cm²), [3P].
        q: Mean flow (cm³/s), [3P].
    """

    vessel: Int[Array, " n"]
    location: Int[Array, " n"]
    x: Float[Array, " n"]
    p: Float[Array, "... n"]
    q: Float[Array, "... n"]


def pathway_profile(
    path: tuple[int, ...],
    p_mean: Float[ArrayLike, "... 3 V"],
    q_mean: Float[ArrayLike, "... 3 V"],
    length: Float[ArrayLike, " V"],
    *,
    x_locations: Float[ArrayLike, "3 V"] | None = None,
) -> PathwayProfile:
    """Mean p, q at the inlet, mid-point and outlet of each vessel of a path (Fig. 6).

    Arguments:
        path: Vessel indices from the root (see [`pathway`][cte_jax.analysis.perfusion.pathway]).
        p_mean: Time-mean pressure [..., 3 (inlet, mid, outlet), V] (dyn/cm²).
        q_mean: Time-mean flow [..., 3, V] (cm³/s).
        length: Vessel lengths (cm), [V] — the simulated ones.
        x_locations: Position of the three locations from each vessel's inlet (cm),
            [3, V]; default (0, L/2, L).

    Returns:
        A [`PathwayProfile`][cte_jax.analysis.perfusion.PathwayProfile].
    """
    idx = np.asarray(path, dtype=np.int64)
    L = jnp.asarray(length)
    xl = (
        jnp.stack([jnp.zeros_like(L), 0.5 * L, L])
        if x_locations is None
        else jnp.asarray(x_locations)
    )
    start = jnp.concatenate([jnp.zeros(1, L.dtype), jnp.cumsum(L[idx])[:-1]])
    x = (start[:, None] + xl[:, idx].T).reshape(-1)
    p = jnp.asarray(p_mean)[..., :, idx]
    q = jnp.asarray(q_mean)[..., :, idx]
    p = jnp.swapaxes(p, -1, -2).reshape(*p.shape[:-2], -1)
    q = jnp.swapaxes(q, -1, -2).reshape(*q.shape[:-2], -1)
    return PathwayProfile(
        vessel=jnp.asarray(np.repeat(idx, 3)),
        location=jnp.asarray(np.tile(np.arange(3), idx.size)),
        x=x,
        p=p,
        q=q,
    )
