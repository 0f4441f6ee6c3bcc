"""Disease scenarios of Colebank et al. (2021): normotensive and CTEPH cases a–d.

The scenarios are paper Tables 1–3 as cited, unit-labelled data
([`SCENARIOS`][cte_jax.scenarios.SCENARIOS]) plus the remodelling rules that turn a
base network and a lesion list into the inputs of one simulation
([`build_case`][cte_jax.scenarios.build_case], DESIGN.md §6):

- web lesions split their vessel into two segments of max(L/4, h) each (h = 1/8 cm),
  joined 1-to-1; later vessel ids shift by one per split;
- the *downstream set* is every vessel distal to any lesion, excluding the lesion
  vessels themselves (and the webs' second segments);
- case b: downstream radii ×0.6, downstream k3 ×2, downstream outlet trees k3^sa ×10
  and Z_trm = 1e8; lesion vessels (ring vessel, web first segment) k3 ×10 in a–d;
- case c: as b, plus every other vessel with CSA < 5 mm² radius ×0.6;
- case d: as c, plus every other vessel with CSA > 10 mm² radius ×1.1, stiffer
  k^la and Z_trm = 1e8 everywhere.

Units: stiffness parameters k1, k3 in g cm⁻¹ s⁻² (dyn/cm²), k2 in cm⁻¹, Z_trm in
g cm⁻⁴ s⁻¹, lengths and radii in cm, K_perm in cm².

Reference: M. J. Colebank, M. U. Qureshi, S. Rajagopal, R. A. Krasuski, M. S. Olufsen,
"A multiscale model of vascular function in chronic thromboembolic pulmonary
hypertension", Am. J. Physiol. Heart Circ. Physiol. 321 (2021) H318–H338, Tables 1–3.
"""

from __future__ import annotations

import csv
import dataclasses
import os
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .io._errors import ReaderError, parse_float, parse_int, read_text
from .network import Network, NetworkError
from .tree import StructuredTree
from .wall import stiffness

CITATION = (
    "Colebank MJ, Qureshi MU, Rajagopal S, Krasuski RA, Olufsen MS. A multiscale model of "
    "vascular function in chronic thromboembolic pulmonary hypertension. Am J Physiol Heart "
    "Circ Physiol 321: H318-H338, 2021."
)

CSA_NARROW_CM2 = 0.05
"""Case c/d: vessels with cross-sectional area below 5 mm² (0.05 cm²) are narrowed."""

CSA_WIDEN_CM2 = 0.10
"""Case d: vessels with cross-sectional area above 10 mm² (0.10 cm²) are dilated."""

GRID_H = 0.125
"""Minimum web segment length h = 1/8 cm (one grid interval)."""


@dataclasses.dataclass(frozen=True)
class Lesion:
    """A thromboembolic lesion on a vessel of the base network.

    Attributes:
        kind: `"ring"` (Young–Tsai, at the vessel's outlet) or `"web"`
            (Darcy–Forchheimer, over the middle half of the vessel).
        vessel: Vessel index in the base network.
        value: Ring: severity = area reduction 1 − A_s/A_p in [0, 1). Web: K_perm (cm²).
        length: Lesion length (cm); default ring 0.25·severity·L (the reference's
            L_s), web 0.5·L (paper Table 3, L_w).
    """

    kind: Literal["ring", "web"]
    vessel: int
    value: float
    length: float | None = None


@dataclasses.dataclass(frozen=True)
class ScenarioParameters:
    """Parameters of one scenario (paper Table 2).

    Attributes:
        name: Scenario name.
        description: One line from paper Table 1.
        k_la: Large-artery stiffness (k1 g cm⁻¹ s⁻², k2 cm⁻¹, k3 g cm⁻¹ s⁻²), eq. 8.
        k_sa: Small-artery (structured tree) stiffness, same units.
        z_trm: Terminal impedance of unobstructed trees (g cm⁻⁴ s⁻¹).
        lesions: Whether the scenario has lesions.
        lesion_k3_factor: k3 multiplier of lesion vessels (tenfold stiffer).
        downstream_k3_factor: k3 multiplier of downstream large vessels.
        downstream_tree_k3_factor: k3^sa multiplier of downstream outlet trees.
        downstream_z_trm: Z_trm of downstream outlet trees (None: same as z_trm).
        downstream_radius_factor: Radius multiplier of downstream vessels.
        narrow_small: Narrow other vessels with CSA < 5 mm² by `narrow_factor`.
        narrow_factor: Radius factor of narrowed vessels.
        widen_large: Dilate other vessels with CSA > 10 mm² by `widen_factor`.
        widen_factor: Radius factor of dilated vessels.
        alpha, beta: Structured-tree radius scaling factors.
        r_min: Structured-tree minimum radius (cm).
    """

    name: str
    description: str
    k_la: tuple[float, float, float]
    k_sa: tuple[float, float, float]
    z_trm: float
    lesions: bool = True
    lesion_k3_factor: float = 10.0
    downstream_k3_factor: float = 1.0
    downstream_tree_k3_factor: float = 1.0
    downstream_z_trm: float | None = None
    downstream_radius_factor: float = 1.0
    narrow_small: bool = False
    narrow_factor: float = 0.6
    widen_large: bool = False
    widen_factor: float = 1.1
    alpha: float = 0.88
    beta: float = 0.68
    r_min: float = 0.00075


_NORMO_LA = (2.5e6, -15.0, 6.4e4)
_NORMO_SA = (2.5e7, -15.0, 8.0e5)
_REMODEL_LA = (2.5e6, -20.0, 8.0e4)
_REMODEL_SA = (5.0e7, -20.0, 1.6e6)

SCENARIOS: dict[str, ScenarioParameters] = {
    "normotensive": ScenarioParameters(
        "normotensive", "typical pulmonary vasculature", _NORMO_LA, _NORMO_SA, 1e5, lesions=False
    ),
    "a": ScenarioParameters("a", "lesions only", _NORMO_LA, _NORMO_SA, 1e5),
    "b": ScenarioParameters(
        "b",
        "lesions with local remodeling",
        _REMODEL_LA,
        _REMODEL_SA,
        1e6,
        downstream_k3_factor=2.0,
        downstream_tree_k3_factor=10.0,
        downstream_z_trm=1e8,
        downstream_radius_factor=0.6,
    ),
    "c": ScenarioParameters(
        "c",
        "lesions with global small vessel arteriopathy",
        _REMODEL_LA,
        _REMODEL_SA,
        1e7,
        downstream_k3_factor=2.0,
        downstream_tree_k3_factor=10.0,
        downstream_z_trm=1e8,
        downstream_radius_factor=0.6,
        narrow_small=True,
    ),
    "d": ScenarioParameters(
        "d",
        "lesions with proximal remodeling and small vessel arteriopathy",
        (1.0e7, -10.0, 2.0e5),
        _REMODEL_SA,
        1e8,
        downstream_k3_factor=2.0,
        downstream_tree_k3_factor=10.0,
        downstream_z_trm=1e8,
        downstream_radius_factor=0.6,
        narrow_small=True,
        widen_large=True,
    ),
}
"""Paper Table 2, by scenario name (`normotensive`, `a`, `b`, `c`, `d`)."""


@dataclasses.dataclass(frozen=True)
class TreeParameters:
    """Structured-tree parameters of every outlet, in `network.terminals` order.

    Attributes:
        k1, k2, k3: Small-artery stiffness per outlet (g cm⁻¹ s⁻², cm⁻¹, g cm⁻¹ s⁻²).
        z_trm: Terminal impedance per outlet (g cm⁻⁴ s⁻¹).
        r_root: Root radius = the terminal vessel's radius (cm).
        alpha, beta, r_min: Scaling factors and minimum radius (cm).
    """

    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray
    z_trm: np.ndarray
    r_root: np.ndarray
    alpha: float
    beta: float
    r_min: float

    def structured_tree(self) -> StructuredTree:
        """The outlets' trees as one batched
        [`StructuredTree`][cte_jax.tree.StructuredTree] (one tree per outlet)."""
        return StructuredTree(
            jnp.asarray(self.r_root), jnp.asarray(self.k1), jnp.asarray(self.k2),
            jnp.asarray(self.k3), jnp.asarray(self.z_trm),
            alpha=self.alpha, beta=self.beta, r_min=self.r_min,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Case:
    """A scenario applied to a base network: the inputs of one simulation.

    Attributes:
        name: Scenario name.
        parameters: The [`ScenarioParameters`][cte_jax.scenarios.ScenarioParameters].
        network: The case network (webbed vessels split in two).
        base_network: The network the case was built from.
        base_of: Case vessel → base vessel index.
        first_of, last_of: Base vessel → its first / last case vessel (differ for webs).
        k1, k2, k3: Large-artery stiffness parameters per case vessel (eq. 8).
        trees: Outlet tree parameters.
        rings: Ring lesions as (case vessel, severity, length cm).
        webs: Web lesions as (first case vessel, K_perm cm², L_w cm).
        lesions: The lesion list the case was built from (base numbering).
        downstream: Case vessels of the downstream set.
        narrowed, widened: Case vessels narrowed (case c/d) or dilated (case d).
    """

    name: str
    parameters: ScenarioParameters
    network: Network
    base_network: Network
    base_of: tuple[int, ...]
    first_of: tuple[int, ...]
    last_of: tuple[int, ...]
    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray
    trees: TreeParameters
    rings: tuple[tuple[int, float, float], ...]
    webs: tuple[tuple[int, float, float], ...]
    lesions: tuple[Lesion, ...]
    downstream: tuple[int, ...]
    narrowed: tuple[int, ...]
    widened: tuple[int, ...]

    @property
    def lesion_vessels(self) -> tuple[int, ...]:
        """Case vessels carrying a lesion (ring vessels, web first segments), in lesion order."""
        return tuple(v for v, _, _ in self.rings) + tuple(v for v, _, _ in self.webs)

    def stiffness(self, radius: Float[Array, " V"] | None = None) -> Float[Array, " V"]:
        """Eh/r0 (dyn/cm²) of every case vessel (eq. 8), optionally at other radii."""
        r = self.network.radius if radius is None else radius
        return stiffness(r, jnp.asarray(self.k1), jnp.asarray(self.k2), jnp.asarray(self.k3))


def downstream_set(topology, lesion_vessels: tuple[int, ...]) -> tuple[int, ...]:
    """Vessels distal to any lesion vessel, excluding the lesion vessels (sorted)."""
    out: set[int] = set()
    for v in lesion_vessels:
        out.update(topology.downstream(v))
    return tuple(sorted(out - set(lesion_vessels)))


def validate_lesions(network: Network, lesions: tuple[Lesion, ...] | list[Lesion]) -> None:
    """Check a lesion list against a base network.

    Raises:
        ValueError: naming the lesion, for an unknown kind, a vessel not in the network,
            a ring lesion on a vessel whose outlet is not a bifurcation (e.g. a terminal),
            a severity outside [0, 1), a non-positive K_perm or length, or two lesions
            on one vessel.
    """
    topo = network.topology
    seen: dict[int, int] = {}
    for i, les in enumerate(lesions):
        where = f"lesion {i} ({les.kind} on vessel {les.vessel})"
        if les.kind not in ("ring", "web"):
            raise ValueError(f"{where}: kind must be 'ring' or 'web'")
        if not 0 <= les.vessel < topo.n_vessels:
            raise ValueError(
                f"{where}: vessel {les.vessel} is not in the {topo.n_vessels}-vessel network"
            )
        if les.vessel in seen:
            raise ValueError(f"{where}: vessel {les.vessel} already has lesion {seen[les.vessel]}")
        seen[les.vessel] = i
        if les.kind == "ring":
            if not 0.0 <= les.value < 1.0:
                raise ValueError(f"{where}: ring severity {les.value} is outside [0, 1)")
            if len(topo.daughters[les.vessel]) != 2:
                what = "a terminal" if not topo.daughters[les.vessel] else "not a bifurcation"
                raise ValueError(
                    f"{where}: a ring lesion sits at the bifurcation at its vessel's outlet, but "
                    f"vessel {les.vessel} is {what}"
                )
        elif not les.value > 0:
            raise ValueError(f"{where}: web permeability K_perm {les.value} must be positive")
        if les.length is not None and not les.length > 0:
            raise ValueError(f"{where}: lesion length {les.length} must be positive")
        if les.kind == "ring" and les.length is not None:
            L = float(network.length[les.vessel])
            if les.length >= L:
                raise ValueError(f"{where}: ring length {les.length} cm ≥ vessel length {L} cm")


def build_case(
    base: Network,
    scenario: str | ScenarioParameters,
    lesions: tuple[Lesion, ...] | list[Lesion] = (),
) -> Case:
    """Apply a scenario and its lesions to a base network (DESIGN.md §6).

    Arguments:
        base: The base (normotensive) network.
        scenario: A name in [`SCENARIOS`][cte_jax.scenarios.SCENARIOS] or parameters.
        lesions: The lesions (base numbering); ignored for the normotensive scenario.

    Returns:
        The [`Case`][cte_jax.scenarios.Case].

    Raises:
        ValueError: for an unknown scenario or an invalid lesion list.
    """
    if isinstance(scenario, str):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}")
        params = SCENARIOS[scenario]
    else:
        params = scenario
    lesions = tuple(lesions) if params.lesions else ()
    validate_lesions(base, lesions)
    topo = base.topology
    L0 = np.asarray(base.length, dtype=np.float64)
    r0 = np.asarray(base.radius, dtype=np.float64)
    n = topo.n_vessels
    lesion_vessels = tuple(les.vessel for les in lesions)
    downstream = set(downstream_set(topo, lesion_vessels))

    # radius remodelling on the base numbering
    radius = r0.copy()
    down_mask = np.zeros(n, dtype=bool)
    down_mask[list(downstream)] = True
    radius[down_mask] *= params.downstream_radius_factor
    narrowed = np.zeros(n, dtype=bool)
    widened = np.zeros(n, dtype=bool)
    csa = np.pi * radius**2
    if params.narrow_small:
        narrowed = ~down_mask & (csa < CSA_NARROW_CM2)
        radius[narrowed] *= params.narrow_factor
    if params.widen_large:
        widened = ~down_mask & ~narrowed & (csa > CSA_WIDEN_CM2)
        radius[widened] *= params.widen_factor

    webs = {les.vessel: les for les in lesions if les.kind == "web"}
    base_of: list[int] = []
    first_of = [0] * n
    last_of = [0] * n
    length: list[float] = []
    rad: list[float] = []
    for v in range(n):
        first_of[v] = len(base_of)
        if v in webs:
            seg = max(L0[v] / 4.0, GRID_H)
            length += [seg, seg]
            rad += [radius[v], radius[v]]
            base_of += [v, v]
        else:
            length.append(L0[v])
            rad.append(radius[v])
            base_of.append(v)
        last_of[v] = len(base_of) - 1
    daughters: list[list[int]] = [[] for _ in base_of]
    for v in range(n):
        if v in webs:
            daughters[first_of[v]] = [last_of[v]]
        daughters[last_of[v]] = [first_of[d] for d in topo.daughters[v]]
    m = len(base_of)
    labels = [
        topo.labels[b] if first_of[b] == last_of[b] else f"{topo.labels[b]}{'ab'[c - first_of[b]]}"
        for c, b in enumerate(base_of)
    ]
    try:
        network = Network.build(
            length, rad, daughters, labels=labels, points_per_cm=topo.points_per_cm
        )
    except NetworkError as exc:  # pragma: no cover - a valid base always gives a valid case
        raise NetworkError(f"building case {params.name}: {exc}") from None

    lesion_case = {first_of[les.vessel] for les in lesions}
    down_case = [c for c in range(m) if base_of[c] in downstream]
    k1 = np.full(m, params.k_la[0])
    k2 = np.full(m, params.k_la[1])
    k3 = np.full(m, params.k_la[2])
    k3[down_case] *= params.downstream_k3_factor
    k3[sorted(lesion_case)] *= params.lesion_k3_factor

    terms = network.terminals
    t_down = np.array([c in set(down_case) for c in terms])
    trees = TreeParameters(
        k1=np.full(len(terms), params.k_sa[0]),
        k2=np.full(len(terms), params.k_sa[1]),
        k3=np.where(t_down, params.k_sa[2] * params.downstream_tree_k3_factor, params.k_sa[2]),
        z_trm=np.where(
            t_down,
            params.downstream_z_trm if params.downstream_z_trm is not None else params.z_trm,
            params.z_trm,
        ),
        r_root=np.asarray(network.radius)[list(terms)],
        alpha=params.alpha,
        beta=params.beta,
        r_min=params.r_min,
    )
    rings = tuple(
        (
            first_of[les.vessel],
            les.value,
            les.length if les.length is not None else 0.25 * les.value * L0[les.vessel],
        )
        for les in lesions
        if les.kind == "ring"
    )
    web_t = tuple(
        (
            first_of[les.vessel],
            les.value,
            les.length if les.length is not None else 0.5 * L0[les.vessel],
        )
        for les in lesions
        if les.kind == "web"
    )

    def case_ids(mask: np.ndarray) -> tuple[int, ...]:
        return tuple(c for c in range(m) if mask[base_of[c]])

    return Case(
        name=params.name,
        parameters=params,
        network=network,
        base_network=base,
        base_of=tuple(base_of),
        first_of=tuple(first_of),
        last_of=tuple(last_of),
        k1=k1,
        k2=k2,
        k3=k3,
        trees=trees,
        rings=rings,
        webs=web_t,
        lesions=lesions,
        downstream=tuple(down_case),
        narrowed=case_ids(narrowed),
        widened=case_ids(widened),
    )


def read_lesions(path: str | os.PathLike) -> tuple[Lesion, ...]:
    """Read a lesion CSV.

    Two layouts are accepted (detected from the header):

    - `type,vessel,value[,length]` — kind `ring|web`, vessel id in the base network,
      severity or K_perm (cm²), optional length (cm);
    - the Colebank 2021 `lesions.csv` (columns `type`, `vessel_0based_normotensive`,
      `severity_or_K_perm`, `length_cm`).

    Raises:
        ReaderError: for a missing file, a wrong header, a bad kind or number.
    """
    p = Path(path)
    lines = [ln for ln in read_text(p).splitlines() if ln.strip()]
    if not lines:
        raise ReaderError(f"{p}: empty lesion file")
    rows = list(csv.reader(lines))
    header = [h.strip() for h in rows[0]]
    if "vessel_0based_normotensive" in header:
        cols = ("type", "vessel_0based_normotensive", "severity_or_K_perm", "length_cm")
    elif header[:3] == ["type", "vessel", "value"]:
        cols = (
            ("type", "vessel", "value", "length")
            if "length" in header
            else ("type", "vessel", "value")
        )
    else:
        raise ReaderError(
            f"{p}:1: expected a header 'type,vessel,value[,length]', found {lines[0]!r}"
        )
    try:
        idx = [header.index(c) for c in cols]
    except ValueError as exc:
        raise ReaderError(f"{p}:1: missing column ({exc})") from None
    out = []
    for lineno, row in enumerate(rows[1:], start=2):
        where = f"{p}:{lineno}"
        if len(row) != len(header):
            raise ReaderError(f"{where}: expected {len(header)} columns, found {len(row)}")
        kind = row[idx[0]].strip().lower()
        if kind not in ("ring", "web"):
            raise ReaderError(f"{where}: lesion type {kind!r} must be 'ring' or 'web'")
        vessel = parse_int(row[idx[1]].strip(), where)
        value = parse_float(row[idx[2]].strip(), where)
        length = None
        if len(idx) > 3 and row[idx[3]].strip():
            length = parse_float(row[idx[3]].strip(), where)
        out.append(Lesion(kind, vessel, value, length))  # type: ignore[arg-type]
    return tuple(out)
