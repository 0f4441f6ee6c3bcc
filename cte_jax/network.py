"""Arterial network: static topology and differentiable vessel geometry.

A [`Network`][cte_jax.Network] splits into

- a static, hashable [`Topology`][cte_jax.Topology]: parent and daughters of every
  vessel (bifurcations, trifurcations and 1-to-1 joints), the terminal vessels, the
  number of grid intervals N = max(1, floor(L/h)) per vessel and the packed ragged
  grid layout (all vessels' grid points in one flat array);
- dynamic geometry as pytree leaves: length L (cm), reference radius r0 (cm) and,
  optionally, 3D proximal/distal end points and centrelines (cm).

Because the grid sizes are fixed at construction, lengths and radii can be
differentiated and vmapped without retracing; changing the topology or the grid
sizes builds a new `Network` (and a new compilation).

Vessels are indexed 0…V−1 in input order; vessel 0 need not be the root, but
exactly one vessel has no parent. `labels` keep the input's own vessel ids.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from functools import cached_property

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._host import device_array
from .units import GRID_POINTS_PER_CM

MAX_DAUGHTERS = 3


class NetworkError(ValueError):
    """An invalid network (topology or geometry); the message names the vessel."""


@dataclasses.dataclass(frozen=True)
class Topology:
    """Static connectivity and grid layout of a network (hashable, never traced).

    Attributes:
        parent: Parent index of each vessel, −1 for the root.
        daughters: Daughter indices of each vessel (empty for terminals), 1–3 each.
        terminals: Indices of terminal vessels (no daughters), ascending.
        n_intervals: Grid intervals N of each vessel.
        labels: The input's identifier of each vessel (for messages and output).
        points_per_cm: Target grid resolution 1/h (cm⁻¹).
    """

    parent: tuple[int, ...]
    daughters: tuple[tuple[int, ...], ...]
    terminals: tuple[int, ...]
    n_intervals: tuple[int, ...]
    labels: tuple[str, ...]
    points_per_cm: int = GRID_POINTS_PER_CM

    @property
    def n_vessels(self) -> int:
        """Number of vessels V."""
        return len(self.parent)

    @property
    def root(self) -> int:
        """Index of the inlet vessel (the one without a parent)."""
        return self.parent.index(-1)

    @property
    def junctions(self) -> tuple[tuple[int, tuple[int, ...]], ...]:
        """(parent, daughters) of every internal node, in vessel order."""
        return tuple((v, d) for v, d in enumerate(self.daughters) if d)

    def junctions_of_degree(self, n: int) -> tuple[tuple[int, tuple[int, ...]], ...]:
        """Junctions with exactly `n` daughters (1: joint, 2: bifurcation, 3: trifurcation)."""
        return tuple(j for j in self.junctions if len(j[1]) == n)

    @property
    def n_nodes(self) -> int:
        """Total grid points of the packed layout, Σ (N_v + 1)."""
        return int(sum(self.n_intervals)) + self.n_vessels

    @cached_property
    def offsets(self) -> np.ndarray:
        """Index of each vessel's first grid point in the packed layout, shape [V]."""
        sizes = np.asarray(self.n_intervals, dtype=np.int64) + 1
        return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    @cached_property
    def node_vessel(self) -> np.ndarray:
        """Vessel index of every packed grid point, shape [n_nodes]."""
        sizes = np.asarray(self.n_intervals, dtype=np.int64) + 1
        return np.repeat(np.arange(self.n_vessels), sizes)

    @cached_property
    def order(self) -> tuple[int, ...]:
        """Vessels in breadth-first order from the root (parents before daughters)."""
        out = [self.root]
        i = 0
        while i < len(out):
            out.extend(self.daughters[out[i]])
            i += 1
        return tuple(out)

    @cached_property
    def generation(self) -> tuple[int, ...]:
        """Number of junctions between the root and each vessel (root: 0)."""
        gen = [0] * self.n_vessels
        for v in self.order:
            for d in self.daughters[v]:
                gen[d] = gen[v] + 1
        return tuple(gen)

    def path_to_root(self, v: int) -> tuple[int, ...]:
        """Vessels from the root down to vessel `v`, inclusive."""
        path = [v]
        while self.parent[path[-1]] >= 0:
            path.append(self.parent[path[-1]])
        return tuple(reversed(path))

    def downstream(self, v: int) -> tuple[int, ...]:
        """All vessels distal to `v` (excluding `v`), breadth first."""
        out: list[int] = []
        stack = list(self.daughters[v])
        while stack:
            u = stack.pop(0)
            out.append(u)
            stack.extend(self.daughters[u])
        return tuple(out)

    def index_of(self, label: str | int) -> int:
        """Vessel index of an input label.

        Raises:
            NetworkError: if no vessel carries that label.
        """
        try:
            return self.labels.index(str(label))
        except ValueError:
            raise NetworkError(f"no vessel with id {label!r} in the network") from None


def _label(labels: Sequence[str], v: int) -> str:
    return f"vessel {labels[v]}" if labels[v] == str(v) else f"vessel {labels[v]} (index {v})"


def validate_topology(
    n_vessels: int,
    daughters: Sequence[Sequence[int]],
    terminals: Iterable[int] | None,
    labels: Sequence[str],
) -> tuple[tuple[int, ...], tuple[tuple[int, ...], ...], tuple[int, ...]]:
    """Check a connectivity description and return (parent, daughters, terminals).

    Arguments:
        n_vessels: Number of vessels V.
        daughters: Daughters of each vessel (length V).
        terminals: The terminal list given with the network, or None to derive it.
        labels: Vessel labels for messages.

    Raises:
        NetworkError: naming the vessel, for: a daughter index out of range, a vessel
            that is its own daughter, a repeated daughter, more than three daughters,
            two parents, no or several roots, a cycle, a vessel unreachable from the
            root, or a terminal list that does not match the vessels without daughters.
    """
    if n_vessels < 1:
        raise NetworkError("the network has no vessels")
    if len(daughters) != n_vessels:
        raise NetworkError(f"daughter list has {len(daughters)} entries for {n_vessels} vessels")
    parent = [-1] * n_vessels
    clean: list[tuple[int, ...]] = []
    for v, ds in enumerate(daughters):
        ds = tuple(int(d) for d in ds)
        if len(ds) > MAX_DAUGHTERS:
            raise NetworkError(
                f"{_label(labels, v)} has {len(ds)} daughters; at most {MAX_DAUGHTERS} "
                "(bifurcation or trifurcation) are supported"
            )
        if len(set(ds)) != len(ds):
            raise NetworkError(f"{_label(labels, v)} lists the same daughter twice: {ds}")
        for d in ds:
            if not 0 <= d < n_vessels:
                raise NetworkError(
                    f"{_label(labels, v)} has daughter index {d}, outside 0..{n_vessels - 1}"
                )
            if d == v:
                raise NetworkError(f"{_label(labels, v)} is listed as its own daughter (a cycle)")
            if parent[d] != -1:
                raise NetworkError(
                    f"{_label(labels, d)} has two parents: {labels[parent[d]]} and {labels[v]}"
                )
            parent[d] = v
        clean.append(ds)
    roots = [v for v in range(n_vessels) if parent[v] == -1]
    if not roots:
        raise NetworkError("every vessel has a parent: the connectivity contains a cycle")
    # Walk from the root; anything not reached is either in a cycle or disconnected.
    reached = np.zeros(n_vessels, dtype=bool)
    root = 0 if 0 in roots else roots[0]
    stack = [root]
    while stack:
        u = stack.pop()
        reached[u] = True
        stack.extend(clean[u])
    missing = np.flatnonzero(~reached)
    if missing.size:
        v = int(missing[0])
        # A vessel with a parent that is never reached sits on a cycle detached from the root.
        u, seen = v, set()
        while parent[u] != -1 and u not in seen:
            seen.add(u)
            u = parent[u]
        if u in seen:
            raise NetworkError(f"{_label(labels, v)} lies on a cycle of the connectivity")
        raise NetworkError(
            f"{_label(labels, v)} is not reachable from the inlet {_label(labels, root)}"
            + (
                f" (the network has {len(roots)} vessels without a parent)"
                if len(roots) > 1
                else ""
            )
        )
    derived = tuple(v for v in range(n_vessels) if not clean[v])
    if terminals is not None:
        given = [int(t) for t in terminals]
        for t in given:
            if not 0 <= t < n_vessels:
                raise NetworkError(f"terminal index {t} is outside 0..{n_vessels - 1}")
        if len(set(given)) != len(given):
            dup = next(t for t in given if given.count(t) > 1)
            raise NetworkError(f"{_label(labels, dup)} is listed twice as a terminal")
        extra = sorted(set(given) - set(derived))
        if extra:
            raise NetworkError(
                f"{_label(labels, extra[0])} is listed as terminal but has daughters "
                f"{[labels[d] for d in clean[extra[0]]]}"
            )
        lacking = sorted(set(derived) - set(given))
        if lacking:
            raise NetworkError(
                f"{_label(labels, lacking[0])} has no daughters but is missing from the terminal list"
            )
    return tuple(parent), tuple(clean), derived


def grid_intervals(length: np.ndarray, points_per_cm: int) -> tuple[int, ...]:
    """N = max(1, floor(L·points_per_cm)) grid intervals per vessel (DESIGN.md §3)."""
    n = np.floor(np.asarray(length, dtype=np.float64) * points_per_cm).astype(np.int64)
    return tuple(int(x) for x in np.maximum(n, 1))


class Network(eqx.Module):
    """A 1D arterial network: static topology plus differentiable geometry.

    Attributes:
        length: Vessel length L (cm), shape [V].
        radius: Reference (unstressed) radius r0 (cm), shape [V]; vessels are untapered.
        topology: Static [`Topology`][cte_jax.Topology].
        proximal: Optional 3D inlet point of each vessel (cm), shape [V, 3].
        distal: Optional 3D outlet point of each vessel (cm), shape [V, 3].
        centerlines: Optional centreline polyline of each vessel (cm), proximal → distal.

    Build one with [`Network.build`][cte_jax.Network.build], which validates the input.
    """

    length: Float[Array, " V"]
    radius: Float[Array, " V"]
    topology: Topology = eqx.field(static=True)
    proximal: Float[Array, "V 3"] | None = None
    distal: Float[Array, "V 3"] | None = None
    centerlines: tuple[Float[Array, "n 3"], ...] | None = None

    @classmethod
    def build(
        cls,
        length: Sequence[float] | np.ndarray,
        radius: Sequence[float] | np.ndarray,
        daughters: Sequence[Sequence[int]] | Mapping[int, Sequence[int]],
        *,
        terminals: Iterable[int] | None = None,
        labels: Sequence[str | int] | None = None,
        points_per_cm: int = GRID_POINTS_PER_CM,
        proximal: np.ndarray | None = None,
        distal: np.ndarray | None = None,
        centerlines: Sequence[np.ndarray] | None = None,
    ) -> Network:
        """Validate a network description and build a `Network`.

        Arguments:
            length: Vessel lengths (cm).
            radius: Vessel reference radii (cm).
            daughters: Daughters of every vessel, as a list of length V or a mapping
                parent → daughters (vessels not in the mapping are terminals).
            terminals: Terminal vessels as given with the data; checked against the
                connectivity when present.
            labels: Vessel identifiers for messages (default: the indices).
            points_per_cm: Grid resolution 1/h (cm⁻¹).
            proximal: Optional 3D inlet points (cm), shape [V, 3].
            distal: Optional 3D outlet points (cm), shape [V, 3].
            centerlines: Optional per-vessel polylines (cm), each [n_i, 3].

        Raises:
            NetworkError: for any inconsistency, naming the vessel.
        """
        length_np = np.asarray(length, dtype=np.float64).reshape(-1)
        radius_np = np.asarray(radius, dtype=np.float64).reshape(-1)
        n = length_np.size
        labels_t = tuple(str(x) for x in (labels if labels is not None else range(n)))
        if len(labels_t) != n:
            raise NetworkError(f"{len(labels_t)} labels for {n} vessels")
        if len(set(labels_t)) != n:
            raise NetworkError("vessel labels are not unique")
        if radius_np.size != n:
            raise NetworkError(f"{radius_np.size} radii for {n} vessel lengths")
        for name, arr in (("length", length_np), ("radius", radius_np)):
            bad = np.flatnonzero(~np.isfinite(arr) | (arr <= 0.0))
            if bad.size:
                v = int(bad[0])
                raise NetworkError(
                    f"{_label(labels_t, v)} has non-positive or non-finite {name} {arr[v]!r} cm"
                )
        if isinstance(daughters, Mapping):
            for k in daughters:
                if not 0 <= int(k) < n:
                    raise NetworkError(f"junction parent index {k} is outside 0..{n - 1}")
            dl: list[Sequence[int]] = [tuple(daughters.get(v, ())) for v in range(n)]
        else:
            dl = list(daughters)
        if points_per_cm < 1:
            raise NetworkError(f"points_per_cm must be a positive integer, got {points_per_cm}")
        parent, dts, terms = validate_topology(n, dl, terminals, labels_t)
        topo = Topology(
            parent=parent,
            daughters=dts,
            terminals=terms,
            n_intervals=grid_intervals(length_np, points_per_cm),
            labels=labels_t,
            points_per_cm=int(points_per_cm),
        )

        def _points(x, what):
            if x is None:
                return None
            x = np.asarray(x, dtype=np.float64)
            if x.shape != (n, 3):
                raise NetworkError(f"{what} points must have shape ({n}, 3), got {x.shape}")
            if not np.all(np.isfinite(x)):
                v = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
                raise NetworkError(f"{_label(labels_t, v)} has a non-finite {what} point")
            return device_array(x)

        cl = None
        if centerlines is not None:
            if len(centerlines) != n:
                raise NetworkError(f"{len(centerlines)} centrelines for {n} vessels")
            cl_list = []
            for v, c in enumerate(centerlines):
                c = np.asarray(c, dtype=np.float64)
                if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 2:
                    raise NetworkError(
                        f"{_label(labels_t, v)}: centreline must be an [n ≥ 2, 3] array, "
                        f"got shape {c.shape}"
                    )
                if not np.all(np.isfinite(c)):
                    raise NetworkError(f"{_label(labels_t, v)}: centreline has non-finite points")
                cl_list.append(device_array(c))
            cl = tuple(cl_list)
        return cls(
            length=device_array(length_np),
            radius=device_array(radius_np),
            topology=topo,
            proximal=_points(proximal, "proximal"),
            distal=_points(distal, "distal"),
            centerlines=cl,
        )

    @property
    def n_vessels(self) -> int:
        """Number of vessels V."""
        return self.topology.n_vessels

    @property
    def terminals(self) -> tuple[int, ...]:
        """Indices of the terminal vessels."""
        return self.topology.terminals

    @property
    def area0(self) -> Float[Array, " V"]:
        """Reference cross-sectional area A0 = π r0² (cm²)."""
        return jnp.pi * self.radius**2

    @property
    def grid_spacing(self) -> Float[Array, " V"]:
        """Nominal grid spacing h = 1/points_per_cm (cm) for each vessel."""
        return jnp.full(self.n_vessels, 1.0 / self.topology.points_per_cm)

    def volume(self) -> Float[Array, ""]:
        """Total blood volume of the network Σ π r0² L (cm³ = ml)."""
        return jnp.sum(jnp.pi * self.radius**2 * self.length)

    def with_geometry(
        self, *, length: Float[Array, " V"] | None = None, radius: Float[Array, " V"] | None = None
    ) -> Network:
        """Return a copy with new (possibly traced) lengths or radii; the grid stays as is."""
        out = self
        if length is not None:
            out = eqx.tree_at(lambda n: n.length, out, jnp.asarray(length))
        if radius is not None:
            out = eqx.tree_at(lambda n: n.radius, out, jnp.asarray(radius))
        return out

    def summary(self) -> dict[str, float | int]:
        """Counts and totals for reports: vessels, terminals, junction kinds, volume (ml)."""
        t = self.topology
        return {
            "n_vessels": t.n_vessels,
            "n_terminals": len(t.terminals),
            "n_bifurcations": len(t.junctions_of_degree(2)),
            "n_trifurcations": len(t.junctions_of_degree(3)),
            "n_joints": len(t.junctions_of_degree(1)),
            "n_grid_points": t.n_nodes,
            "total_length_cm": float(np.sum(np.asarray(self.length))),
            "total_volume_ml": float(self.volume()),
            "min_radius_cm": float(np.min(np.asarray(self.radius))),
            "max_radius_cm": float(np.max(np.asarray(self.radius))),
        }
