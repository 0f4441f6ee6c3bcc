r"""The built-in default case: a generated pulmonary arterial network in two lungs.

So that a first run needs no data, cte_jax ships a deterministic, *generated*
network (not derived from any patient or data set) with lung volumes, an inflow
and the paper's normotensive parameters:

- [`default_network`][cte_jax.default_case.default_network]: MPA → LPA/RPA → lobar →
  segmental → subsegmental arteries, about 200 vessels and 100 terminals, with 3D
  end points and centrelines in the two lungs;
- [`default_lungs`][cte_jax.default_case.default_lungs]: two watertight lung-shaped
  surfaces (left, right);
- [`default_lung_points`][cte_jax.default_case.default_lung_points]: tissue points
  inside them (for perfusion maps);
- [`default_case`][cte_jax.default_case.default_case]: all of it together with the
  [`parametric_inflow`][cte_jax.inflow.parametric_inflow] and the normotensive
  parameters of Colebank et al. (2021), Table 2.

**Frame.** Coordinates are in cm in a CT-like patient frame: +x towards the
patient's left, +y posterior, +z superior (DICOM LPS orientation). The right lung
lies at x < 0, the left lung at x > 0; the MPA and the proximal LPA/RPA lie in the
mediastinum between them.

**How the tree is grown.** Each lung is filled with a regular grid of interior
points (spacing [`GRID_SPACING`][cte_jax.default_case.GRID_SPACING]). Every vessel
owns a subset of these points, its perfusion territory, and carries flow
proportional to the territory's size (uniform perfusion). The LPA owns the left
lung, the RPA the right lung; anatomical fissure planes divide them into lobes
(left: upper, lower; right: upper, middle, lower, so the RPA is a trifurcation).
From there a territory is divided recursively by a plane normal to its principal
axis, in the proportions of an asymmetric split (below), until the vessel radius
falls to [`TERMINAL_RADIUS`][cte_jax.default_case.TERMINAL_RADIUS] or less. The first
division of the left upper lobe is a three-way split (a second trifurcation). A
terminal vessel ends at the grid point of its territory nearest to the territory's
centroid; an internal vessel heads from its inlet towards its territory's centroid
for a length set by the length–radius relation (below) and ends at the nearest
lung grid point, where its daughters start. All end points are therefore interior
points of the lung they belong to.

**Radii: a generalised Murray law.** At every junction

$$ r_p^{\gamma} = \sum_i r_i^{\gamma}, \qquad \gamma = 1.85, $$

and every vessel's radius follows from its flow fraction,
r_v = r_MPA (Q_v / Q_MPA)^{1/γ}, so the relation holds to rounding error at every
bifurcation and trifurcation and radii decrease along every path. Murray (1926)
derived γ = 3 for steady laminar flow at minimum work, and West, Brown and Enquist
(1997) argued for area preservation, γ = 2, in large pulsatile arteries. A network
resolved by CT, however, keeps only the branches the segmentation sees, and its
calibre falls faster than either law: the 226-vessel network of Colebank et al.
(2021) has r_MPA = 1.28 cm and 114 terminals of mean radius 0.11 cm, i.e.
r_term ≈ r_MPA·N^{-1/γ} with γ ≈ 1.9. The default network is meant to stand in for
such a CT network (~100 terminals of radius ≈ 0.1 cm, so that the paper's
structured-tree parameters give normotensive pressures: a mean MPA pressure of about
12 mmHg at 5.4 l/min), so it uses γ = 1.85
([`BRANCHING_EXPONENT`][cte_jax.default_case.BRANCHING_EXPONENT]); the structured
trees attached at its terminals (α = 0.88, β = 0.68, for which α^ξ + β^ξ = 1 at
ξ ≈ 3.0) continue it with Murray's exponent.

**Asymmetry.** At a bifurcation the area ratio κ = (r_minor / r_major)² is drawn
from a normal distribution of mean
[`ASYMMETRY_RATIO`][cte_jax.default_case.ASYMMETRY_RATIO] = 0.6 (standard deviation
0.15, clipped to [0.3, 1]). The mean is the asymmetry ratio (β/α)² = (0.68/0.88)²
of the structured-tree scaling of Olufsen et al. (2000) with the pulmonary α, β of
Colebank et al. (2021). The flows (territory sizes) split as κ^{γ/2} : 1.

**Lengths.** The target length of an internal vessel is L* = λ r e^{σz},
z ~ N(0, 1), with λ = [`LENGTH_RADIUS_RATIO`][cte_jax.default_case.LENGTH_RADIUS_RATIO]
= 10 (the median length-to-radius ratio of the CT-derived network of Colebank et al.
2021) and σ = 0.3, capped at 4 cm and then limited to 30–85 % of the distance to the
territory's centroid, so that the vessel stays inside its territory. A terminal's
length is the distance to its territory's centre. The length of every vessel is the
arc length of its (gently curved, ≤ 5 % longer than the chord) centreline, at least
0.3 cm. The MPA is 4.4 cm from valve to bifurcation.

References:

- C. D. Murray (1926). The physiological principle of minimum work: I. The vascular
  system and the cost of blood volume. *Proc. Natl. Acad. Sci. USA* 12: 207–214.
- G. B. West, J. H. Brown, B. J. Enquist (1997). A general model for the origin of
  allometric scaling laws in biology. *Science* 276: 122–126.
- M. S. Olufsen, C. S. Peskin, W. Y. Kim, E. M. Pedersen, A. Nadim, J. Larsen
  (2000). Numerical simulation and experimental validation of blood flow in arteries
  with structured-tree outflow conditions. *Ann. Biomed. Eng.* 28: 1281–1299.
- M. J. Colebank, M. U. Qureshi, S. Rajagopal, R. A. Krasuski, M. S. Olufsen (2021).
  A multiscale model of vascular function in chronic thromboembolic pulmonary
  hypertension. *Am. J. Physiol. Heart Circ. Physiol.* 321: H318–H338.

Generation is host-side numpy with a fixed-seed generator: every call, in every
process, returns the same network (it is cached). It takes well under a second.
"""

from __future__ import annotations

import dataclasses
import functools
import types
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # imported where used: trimesh and scipy.spatial take ~1 s to import
    import trimesh
    from scipy.spatial import cKDTree

from .inflow import Inflow, parametric_inflow
from .network import Network

__all__ = [
    "ALPHA",
    "ASYMMETRY_RATIO",
    "BETA",
    "BRANCHING_EXPONENT",
    "GRID_SPACING",
    "K_LARGE",
    "K_SMALL",
    "LENGTH_RADIUS_RATIO",
    "MPA_RADIUS",
    "R_MIN",
    "SEED",
    "TERMINAL_RADIUS",
    "VESSEL_NAMES",
    "Z_TERMINAL",
    "DefaultCase",
    "default_case",
    "default_lung_points",
    "default_lungs",
    "default_network",
]

# --------------------------------------------------------------------------------------
# Normotensive parameters (Colebank et al. 2021, Table 2 and the structured-tree section)
# --------------------------------------------------------------------------------------

K_LARGE: tuple[float, float, float] = (2.5e6, -15.0, 6.4e4)
"""Large-artery stiffness (k1, k2, k3) of Eh/r0 = k1 e^{k2 r0} + k3 (paper eq. 8), normotensive
(Table 2): k1, k3 in g cm⁻¹ s⁻² (dyn/cm²), k2 in cm⁻¹."""

K_SMALL: tuple[float, float, float] = (2.5e7, -15.0, 8.0e5)
"""Small-artery (structured-tree) stiffness (k1, k2, k3), normotensive (Table 2): k1, k3 in
g cm⁻¹ s⁻², k2 in cm⁻¹."""

Z_TERMINAL: float = 1.0e5
"""Terminal impedance Z_trm at the end of each structured tree (g cm⁻⁴ s⁻¹), normotensive."""

ALPHA: float = 0.88
"""Structured-tree radius scaling of the larger daughter, r_d1 = α r_p (dimensionless)."""

BETA: float = 0.68
"""Structured-tree radius scaling of the smaller daughter, r_d2 = β r_p (dimensionless)."""

R_MIN: float = 0.00075
"""Minimum radius at which the structured trees end (cm)."""

# --------------------------------------------------------------------------------------
# Generation constants
# --------------------------------------------------------------------------------------

SEED: int = 20210701
"""Seed of the numpy generator that draws the network's random choices."""

BRANCHING_EXPONENT: float = 1.85
"""γ of the generalised Murray law r_p^γ = Σ r_i^γ (Murray 1926 has γ = 3).

1.85 reproduces the calibre of CT-resolved pulmonary trees: the 226-vessel network of
Colebank et al. (2021) has r_MPA = 1.28 cm and 114 terminals of mean radius 0.11 cm,
i.e. r_term ≈ r_MPA · N^{-1/γ} with γ ≈ 1.9 (the segmentation resolves fewer small
branches than the full tree has). With it the built-in normotensive case gives a mean
MPA pressure of about 12 mmHg at 5.4 l/min."""

ASYMMETRY_RATIO: float = 0.6
"""Mean area ratio κ = (r_minor/r_major)² at a bifurcation; (β/α)² = (0.68/0.88)² ≈ 0.60."""

MPA_RADIUS: float = 1.3
"""Radius of the main pulmonary artery (cm)."""

TERMINAL_RADIUS: float = 0.14
"""A vessel whose radius is at most this (cm) is terminal; larger ones divide again."""

LENGTH_RADIUS_RATIO: float = 10.0
"""λ of the target length L* = λ r of internal vessels (dimensionless)."""

GRID_SPACING: float = 0.35
"""Spacing (cm) of the lung interior grid on which territories are partitioned."""

VESSEL_NAMES: Mapping[int, str] = types.MappingProxyType(
    {
        0: "MPA",
        1: "LPA",
        2: "RPA",
        3: "left upper lobe artery",
        4: "left lower lobe artery",
        5: "right upper lobe artery",
        6: "right middle lobe artery",
        7: "right lower lobe artery",
    }
)
"""Anatomical names of the central vessels of the default network, by vessel index (read-only)."""

_ASYMMETRY_SD = 0.15
_LENGTH_SD = 0.3
_MIN_CHORD = 0.3  # cm: every vessel's end points are at least this far apart
_MAX_TARGET_LENGTH = 4.0  # cm: cap of the target length L* of internal vessels
_SURFACE_MARGIN = 0.2  # cm: growth points keep this distance from the lung surface
_POINT_MARGIN = 0.1  # cm: tissue points keep this distance from the lung surface
_MPA_CHORD = 4.4  # cm, valve to bifurcation
_BIFURCATION = np.array([1.0, -0.5, 2.0])  # MPA bifurcation (cm)
_MPA_DIRECTION = np.array([0.3, 0.55, 0.78])  # valve → bifurcation: left, posterior, up
_ICOSPHERE_SUBDIVISIONS = 4


@dataclasses.dataclass(frozen=True)
class _LungShape:
    """A star-shaped lung: surface c + R(u)·u over unit directions u.

    R is an ellipsoid's radial function modulated by a narrower apex, a domed base
    (diaphragm), a flattened medial face and, for the left lung, the cardiac notch.
    Being a radial graph, the surface is watertight and never self-intersects, and
    "inside" has the exact test |p − c| < R((p − c)/|p − c|).
    """

    centre: tuple[float, float, float]
    semi_axes: tuple[float, float, float]
    medial: float  # +1: the medial face points to +x (right lung); −1 (left lung)
    notch_depth: float

    def radial(self, u: np.ndarray) -> np.ndarray:
        """Surface distance R(u) (cm) from the centre along unit directions u [..., 3]."""
        a, b, c = self.semi_axes
        ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
        r = 1.0 / np.sqrt((ux / a) ** 2 + (uy / b) ** 2 + (uz / c) ** 2)
        apex = ((1.0 + uz) / 2.0) ** 3 * (1.0 - uz**2)
        base = np.clip(-uz, 0.0, None) ** 4
        medial = np.clip(self.medial * ux, 0.0, None) ** 3
        n = np.array([0.75 * self.medial, -0.55, -0.35])
        n = n / np.linalg.norm(n)
        notch = np.exp(-(1.0 - u @ n) / 0.06)
        return (
            r
            * (1.0 - 0.25 * apex)
            * (1.0 - 0.15 * base)
            * (1.0 - 0.15 * medial)
            * (1.0 - self.notch_depth * notch)
        )

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points [n, 3] lie inside, at least `margin` (cm) from the surface."""
        v = np.asarray(points, dtype=np.float64) - np.asarray(self.centre)
        rho = np.linalg.norm(v, axis=-1)
        u = v / np.where(rho > 0.0, rho, 1.0)[..., None]
        u[rho == 0.0] = (0.0, 0.0, 1.0)
        return rho < self.radial(u) - margin

    def grid(self, spacing: float, margin: float) -> np.ndarray:
        """Regular grid points (cm) inside, `margin` from the surface, in raster order."""
        c = np.asarray(self.centre)
        ext = max(self.semi_axes) + spacing
        # Grid aligned to multiples of `spacing` in the global frame (shared by both lungs).
        lo = np.floor((c - ext) / spacing) * spacing
        axes = [lo[k] + spacing * np.arange(int(np.ceil(2 * ext / spacing)) + 2) for k in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return g[self.contains(g, margin)]

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (cm) and faces of the surface triangulated on an icosphere."""
        import trimesh

        sphere = trimesh.creation.icosphere(subdivisions=_ICOSPHERE_SUBDIVISIONS, radius=1.0)
        u = np.asarray(sphere.vertices, dtype=np.float64)
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        verts = np.asarray(self.centre) + self.radial(u)[:, None] * u
        return verts, np.asarray(sphere.faces, dtype=np.int64)


# Left lung: narrower (cardiac notch), taller; right lung: wider and shorter (liver).
_LEFT = _LungShape(
    centre=(7.0, 1.5, -1.0), semi_axes=(4.5, 7.6, 10.5), medial=-1.0, notch_depth=0.3
)
_RIGHT = _LungShape(
    centre=(-7.2, 1.0, -0.5), semi_axes=(5.2, 8.0, 10.0), medial=1.0, notch_depth=0.1
)


@functools.lru_cache(maxsize=1)
def _lung_arrays() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    out = []
    for shape in (_LEFT, _RIGHT):
        v, f = shape.mesh_arrays()
        v.setflags(write=False)
        f.setflags(write=False)
        out.append((v, f))
    return out[0], out[1]


def default_lungs() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The two lung volumes of the default case, as watertight triangle meshes.

    Deformed ellipsoids (apex taper, domed base, flattened medial face); the left lung
    is smaller than the right and carries the cardiac notch. Volumes: left 1.22 l,
    right 1.43 l. Frame: cm, +x patient left, +y posterior, +z superior.

    Returns:
        `(left, right)`: new `trimesh.Trimesh` objects (a fresh copy on every call, so
        they may be modified freely), vertices in cm.
    """
    import trimesh

    meshes = []
    for v, f in _lung_arrays():
        meshes.append(trimesh.Trimesh(vertices=v.copy(), faces=f.copy(), process=False))
    return meshes[0], meshes[1]


@functools.lru_cache(maxsize=8)
def _lung_points(n: int) -> np.ndarray:
    import trimesh

    shapes = (_LEFT, _RIGHT)
    vol = sum(float(trimesh.Trimesh(*a, process=False).volume) for a in _lung_arrays())
    # A grid a little finer than the target density, then a fixed-seed subset of size n.
    # The margin keeps the points inside the triangulated surface, which lies up to
    # 0.05 cm inside the smooth one.
    h = 0.9 * (vol / n) ** (1.0 / 3.0)
    while True:
        grid = np.concatenate([s.grid(h, margin=_POINT_MARGIN) for s in shapes])
        if grid.shape[0] >= n:
            break
        h *= 0.9
    rng = np.random.default_rng(SEED + n)
    idx = np.sort(rng.choice(grid.shape[0], size=n, replace=False))
    pts = grid[idx]
    pts.setflags(write=False)
    return pts


def default_lung_points(n: int = 20000) -> np.ndarray:
    """Deterministic tissue points inside the two default lungs.

    A regular grid (spacing ≈ 0.9 (V/n)^{1/3}) clipped to the lung interiors (at least
    0.1 cm inside the surface), thinned to exactly `n` points by a fixed-seed draw:
    roughly uniform density, the same points on every call.

    Arguments:
        n: Number of points (≥ 100).

    Returns:
        Array [n, 3] of points (cm): the left lung's points first, then the right
        lung's (left points have x > 0). A new, writable array on every call.

    Raises:
        ValueError: if `n` is not an integer ≥ 100.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 100:
        raise ValueError(f"n must be an integer ≥ 100, got {n!r}")
    return _lung_points(int(n)).copy()


# --------------------------------------------------------------------------------------
# Tree generation
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Vessel:
    parent: int
    lung: int  # 0 left, 1 right, −1 mediastinum (MPA)
    territory: np.ndarray  # indices into the lung's growth points
    proximal: np.ndarray
    distal: np.ndarray | None = None
    daughters: list[int] = dataclasses.field(default_factory=list)
    centreline: np.ndarray | None = None


def _principal_split(
    points: np.ndarray, idx: np.ndarray, fractions: np.ndarray
) -> list[np.ndarray]:
    """Split `idx` by planes normal to the principal axis into parts of the given fractions."""
    x = points[idx]
    c = x.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((x - c).T))
    axis = v[:, int(np.argmax(w))]
    axis = axis * np.sign(axis[int(np.argmax(np.abs(axis)))])  # fix the eigenvector's sign
    order = idx[np.argsort((x - c) @ axis, kind="stable")]
    cuts = np.rint(np.cumsum(fractions)[:-1] * idx.size).astype(int)
    cuts = np.clip(cuts, 1, idx.size - 1)
    return np.split(order, cuts)


def _lobes(points: np.ndarray, shape: _LungShape, right: bool) -> list[np.ndarray]:
    """Lobe territories from fissure planes (lung-normalised coordinates).

    The oblique fissure runs from posterior-superior to anterior-inferior and separates
    the lower lobe; in the right lung the horizontal fissure separates the middle lobe
    (anterior, below ẑ = −0.1) from the upper lobe.
    """
    y = (points[:, 1] - shape.centre[1]) / shape.semi_axes[1]
    z = (points[:, 2] - shape.centre[2]) / shape.semi_axes[2]
    lower = z < -0.325 + 0.75 * y
    idx = np.arange(points.shape[0])
    if not right:
        return [idx[~lower], idx[lower]]
    middle = ~lower & (z < -0.1)
    return [idx[~lower & ~middle], idx[middle], idx[lower]]


def _curve(p: np.ndarray, d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A gently curved centreline p → d: a quadratic Bézier with a small random bow."""
    chord = d - p
    length = float(np.linalg.norm(chord))
    t = chord / length
    # A unit vector normal to the chord, in a random direction.
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    e1 = np.cross(t, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t, e1)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    bow = rng.uniform(0.0, 0.08) * length
    ctrl = 0.5 * (p + d) + bow * (np.cos(phi) * e1 + np.sin(phi) * e2)
    n = max(3, int(np.ceil(length / 0.25)) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    out = (1 - s) ** 2 * p + 2 * s * (1 - s) * ctrl + s**2 * d
    out[0], out[-1] = p, d  # exact end points
    return out


def _nearest_far_from(
    tree: cKDTree, pts: np.ndarray, target: np.ndarray, origin: np.ndarray
) -> np.ndarray:
    """The point of `pts` nearest to `target` among those ≥ _MIN_CHORD from `origin`."""
    k = min(32, pts.shape[0])
    _, ii = tree.query(target, k=k)
    for i in np.atleast_1d(ii):
        if np.linalg.norm(pts[i] - origin) >= _MIN_CHORD:
            return pts[i].copy()
    far = np.linalg.norm(pts - origin, axis=1) >= _MIN_CHORD
    cand = pts[far]
    return cand[int(np.argmin(np.linalg.norm(cand - target, axis=1)))].copy()


@functools.lru_cache(maxsize=1)
def _generate() -> Network:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(SEED)
    gamma = BRANCHING_EXPONENT
    shapes = (_LEFT, _RIGHT)
    pts = [s.grid(GRID_SPACING, _SURFACE_MARGIN) for s in shapes]
    trees = [cKDTree(p) for p in pts]
    n_total = pts[0].shape[0] + pts[1].shape[0]

    def radius(n_points: int) -> float:
        return MPA_RADIUS * (n_points / n_total) ** (1.0 / gamma)

    direction = _MPA_DIRECTION / np.linalg.norm(_MPA_DIRECTION)
    vessels = [
        _Vessel(
            parent=-1,
            lung=-1,
            territory=np.arange(0),
            proximal=_BIFURCATION - _MPA_CHORD * direction,
            distal=_BIFURCATION.copy(),
        )
    ]
    # LPA and RPA: from the bifurcation to a hilum point just inside each lung's medial face.
    hila = []
    for side, shape in enumerate(shapes):
        c = np.asarray(shape.centre)
        target = c + np.array([shape.medial * 0.8 * shape.semi_axes[0], -0.5, 1.5])
        hila.append(_nearest_far_from(trees[side], pts[side], target, _BIFURCATION))
        vessels.append(
            _Vessel(
                parent=0,
                lung=side,
                territory=np.arange(pts[side].shape[0]),
                proximal=_BIFURCATION.copy(),
                distal=hila[side],
            )
        )
    vessels[0].daughters = [1, 2]

    i = 0
    while i < len(vessels):
        v = vessels[i]
        if i == 0:
            v.centreline = _curve(v.proximal, v.distal, rng)
            i += 1
            continue
        side = v.lung
        p_all = pts[side]
        terr = v.territory
        r = radius(terr.size)
        if i in (1, 2):
            parts = _lobes(p_all, shapes[side], right=side == 1)
        elif r <= TERMINAL_RADIUS:
            parts = []
        else:
            if i == 3:  # left upper lobe: three-way division (second trifurcation)
                f = rng.uniform(0.6, 1.0, size=3)
            else:
                kappa = float(np.clip(rng.normal(ASYMMETRY_RATIO, _ASYMMETRY_SD), 0.3, 1.0))
                minor = kappa ** (gamma / 2.0)
                f = np.array([minor, 1.0]) if rng.integers(2) else np.array([1.0, minor])
            parts = _principal_split(p_all, terr, f / f.sum())
        if v.distal is None:
            centroid = p_all[terr].mean(axis=0)
            if not parts:
                # Terminal: ends at its territory's centre (nearest own grid point).
                sub = p_all[terr]
                v.distal = _nearest_far_from(cKDTree(sub), sub, centroid, v.proximal)
            else:
                d = float(np.linalg.norm(centroid - v.proximal))
                target_len = LENGTH_RADIUS_RATIO * r * float(np.exp(_LENGTH_SD * rng.normal()))
                ell = float(np.clip(min(target_len, _MAX_TARGET_LENGTH), 0.3 * d, 0.85 * d))
                aim = v.proximal + ell * (centroid - v.proximal) / max(d, 1e-12)
                v.distal = _nearest_far_from(trees[side], p_all, aim, v.proximal)
        v.centreline = _curve(v.proximal, v.distal, rng)
        for part in parts:
            v.daughters.append(len(vessels))
            vessels.append(_Vessel(parent=i, lung=side, territory=part, proximal=v.distal))
        i += 1

    proximal = np.stack([v.proximal for v in vessels])
    distal = np.stack([v.distal for v in vessels])
    centrelines = [v.centreline for v in vessels]
    length = np.array([np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)) for c in centrelines])
    n_points = np.array([n_total] + [v.territory.size for v in vessels[1:]])
    radii = MPA_RADIUS * (n_points / n_total) ** (1.0 / gamma)
    daughters = [tuple(v.daughters) for v in vessels]
    return Network.build(
        length, radii, daughters, proximal=proximal, distal=distal, centerlines=centrelines
    )


def default_network() -> Network:
    """The generated pulmonary arterial network of the default case.

    197 vessels (MPA, LPA, RPA, 5 lobar arteries, then segmental and subsegmental
    generations, down to generation 9) ending in 100 terminals of radius
    0.07–0.14 cm (mean 0.11 cm); 97 junctions, two of them trifurcations (the RPA
    into the three right lobar arteries, and the left upper lobe artery). Lengths
    0.5–4.7 cm, total volume 90 ml. Vessels are numbered breadth first:
    0 = MPA, 1 = LPA, 2 = RPA, 3–4 the left and 5–7 the right lobar arteries
    (see [`VESSEL_NAMES`][cte_jax.default_case.VESSEL_NAMES]). The module docstring
    describes the scaling laws. Deterministic and cached: every call returns the
    same (immutable) object.

    Returns:
        A [`Network`][cte_jax.Network] with lengths and radii in cm, 3D `proximal`,
        `distal` end points and `centerlines` (cm) in the frame of
        [`default_lungs`][cte_jax.default_case.default_lungs]. Each daughter's
        proximal point equals its parent's distal point; every vessel below the
        LPA (RPA) ends inside the left (right) lung.
    """
    return _generate()


@dataclasses.dataclass(frozen=True, eq=False)
class DefaultCase:
    """Everything a first simulation needs, with no data files.

    Attributes:
        network: The generated [`Network`][cte_jax.Network] (cm).
        inflow: The MPA inflow, [`parametric_inflow`][cte_jax.inflow.parametric_inflow]
            with its defaults (ml/s).
        lungs: `(left, right)` lung meshes (cm).
        k_large: Large-artery stiffness (k1 g cm⁻¹ s⁻², k2 cm⁻¹, k3 g cm⁻¹ s⁻²).
        k_small: Small-artery stiffness, same units.
        z_terminal: Terminal impedance Z_trm of the structured trees (g cm⁻⁴ s⁻¹).
        alpha: Structured-tree scaling of the larger daughter (dimensionless).
        beta: Structured-tree scaling of the smaller daughter (dimensionless).
        r_min: Radius at which the structured trees end (cm).
    """

    network: Network
    inflow: Inflow
    lungs: tuple[trimesh.Trimesh, trimesh.Trimesh]
    k_large: tuple[float, float, float] = K_LARGE
    k_small: tuple[float, float, float] = K_SMALL
    z_terminal: float = Z_TERMINAL
    alpha: float = ALPHA
    beta: float = BETA
    r_min: float = R_MIN


def default_case() -> DefaultCase:
    """The default case: generated network, lungs, parametric inflow, normotensive parameters.

    The parameters are the normotensive column of Colebank et al. (2021), Table 2
    ([`K_LARGE`][cte_jax.default_case.K_LARGE], [`K_SMALL`][cte_jax.default_case.K_SMALL],
    [`Z_TERMINAL`][cte_jax.default_case.Z_TERMINAL]) and their structured-tree
    scaling ([`ALPHA`][cte_jax.default_case.ALPHA], [`BETA`][cte_jax.default_case.BETA],
    [`R_MIN`][cte_jax.default_case.R_MIN]).

    Returns:
        A frozen [`DefaultCase`][cte_jax.default_case.DefaultCase]; the network and
        the inflow are shared (immutable), the lung meshes are fresh copies.
    """
    return DefaultCase(network=default_network(), inflow=parametric_inflow(), lungs=default_lungs())
