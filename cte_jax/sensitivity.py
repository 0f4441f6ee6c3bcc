r"""Exact discrete gradients of model outputs with respect to model parameters.

The outputs y of one simulation — mean MPA pressure, the MPA reflection coefficient
R (eq. 27, [`cte_jax.analysis.wia`][cte_jax.analysis.wia]), the perfusion KL
divergence against a baseline (eq. 28, [`cte_jax.analysis.perfusion`][cte_jax.analysis.perfusion])
and the FFR of every lesion (eq. 14) — are differentiated with respect to a flat
parameter vector θ assembled from

| group | parameters | units |
|---|---|---|
| `severity` | ring area reduction 1 − A_s/A_p of each ring lesion (eqs. 11–12) | – |
| `k_perm` | web permeability K_perm of each web lesion (eq. 13) | cm² |
| `k_la` | large-artery stiffness k1, k2, k3 (eq. 8), global | g cm⁻¹ s⁻², cm⁻¹, g cm⁻¹ s⁻² |
| `k_sa` | structured-tree stiffness k1, k2, k3 (eq. 8 in the trees), global | same |
| `k3_sa` | tree k3 per outlet region (instead of the global k3 of `k_sa`) | g cm⁻¹ s⁻² |
| `z_trm` | terminal impedance Z_trm per outlet region | g cm⁻⁴ s⁻¹ |
| `radius` | radius r0 of each (base) vessel | cm |

A global parameter scales the per-vessel (per-outlet) values of the model
multiplicatively, so the model's remodelling factors (lesion vessels k3 ×10,
downstream k3 ×2, downstream tree k3 ×10, …) are kept: Eh/r0_v =
(k1/k1⁰) k1_v e^{(k2/k2⁰) k2_v r_v} + (k3/k3⁰) k3_v. The outlet regions of a case are
its `downstream` outlets (distal to a lesion) and the `other` ones; Z_trm and k3^sa
of a region scale that region's trees. A radius moves A0 = π r0² and, through eq. 8,
Eh/r0 of the vessel; the structured trees stay rooted at the nominal terminal radii
(the tree depth and pole placement need concrete radii). With the fast outlet, k^sa
and Z_trm enter through a traced re-fit of the pole–residue admittance with the
nominal poles fixed ([`tree_outlet`][cte_jax.tree_outlet] with `poles`), so the
model at θ⁰ is the fixed-pole re-fit of the nominal outlet (it differs from the
nominal fit by the residue least squares only; every output here is evaluated
through the same map).

**Method.** The simulation runs a fixed number of periods
(`SolverSettings.fixed_periods`, a `lax.scan`) and is differentiated in reverse mode
(`jax.jacrev`, one vector–Jacobian product per output, batched over the outputs) with
the solver's two-level checkpointing (blocks and samples are recomputed in the
backward sweep, so the tape holds one state per block per period). The result is the
**exact derivative of the discrete N-period map** — of the same floating-point
computation as the outputs, up to round-off — not an approximation of it: the tests
compare it with central finite differences to a relative 1e-4 (smooth outputs;
typically ~1e-7) and the forward-mode (`jax.jvp`) and reverse-mode (`jax.vjp`)
products to 1e-10. How close it is to the derivative of the *periodic* state depends
on N like the outputs themselves: with the periodic state reached to the solver's
tolerance the two agree to the same relative order (compare N and N + 2 periods with
[`periodic_gap`][cte_jax.sensitivity.SensitivityProblem.periodic_gap]).
Forward mode (`mode="fwd"`, one JVP per parameter) is the better choice for few
parameters and many outputs.

**Normalised sensitivities** S_ij = (θ_j / y_i) ∂y_i/∂θ_j: the relative change of
output i per relative change of parameter j (dimensionless; 0 where θ_j = 0).

Units: cgs inside; pressures in mmHg (with the convention's print offset), R and FFR
dimensionless, KL in nats.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import setup_cache
from ._host import release_host_memory
from .analysis.perfusion import (
    TissueAssignment,
    assign_tissue,
    flow_fractions,
    pdf_grid,
    perfusion_kl,
    terminal_end_points,
)
from .analysis.wia import reflection_index
from .case_model import CaseModel, lesion_vessels, mpa_mean_mmhg, with_lesion_values
from .model import Model, tree_outlet
from .solver import Solution, SolverSettings, SolverState, Status, simulate
from .units import MMHG

GROUPS: tuple[str, ...] = ("severity", "k_perm", "k_la", "k_sa", "k3_sa", "z_trm", "radius")
"""Parameter groups, in the order they appear in θ."""

UNITS: dict[str, str] = {
    "severity": "1",
    "k_perm": "cm^2",
    "k1_la": "g cm^-1 s^-2",
    "k2_la": "cm^-1",
    "k3_la": "g cm^-1 s^-2",
    "k1_sa": "g cm^-1 s^-2",
    "k2_sa": "cm^-1",
    "k3_sa": "g cm^-1 s^-2",
    "z_trm": "g cm^-4 s^-1",
    "radius": "cm",
}
"""Units of each parameter kind (the part of the name before `[`)."""

OUTPUT_UNITS: dict[str, str] = {"mpap": "mmHg", "r_mpa": "1", "kl": "nats", "ffr": "1"}
"""Units of each output kind."""


# ----------------------------------------------------------------------------- data


@dataclasses.dataclass(frozen=True)
class WallLaw:
    """Per-vessel nominal large-artery stiffness parameters (eq. 8), [V] each.

    Attributes:
        k1: g cm⁻¹ s⁻² per model vessel.
        k2: cm⁻¹ per model vessel.
        k3: g cm⁻¹ s⁻² per model vessel.
    """

    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray


@dataclasses.dataclass(frozen=True)
class TreeSpec:
    """What is needed to rebuild the fast structured-tree outlet from parameters.

    Attributes:
        k1, k2, k3: Nominal tree stiffness per outlet ([T], `network.terminals` order).
        z_trm: Nominal terminal impedance per outlet (g cm⁻⁴ s⁻¹), [T].
        region: Region index of each outlet, [T] (into `region_names`).
        region_names: Names of the outlet regions.
        alpha, beta, r_min: Tree geometry (r_min in cm).
        steps_per_period: Solver steps per period the outlet is fitted for.
    """

    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray
    z_trm: np.ndarray
    region: np.ndarray
    region_names: tuple[str, ...]
    alpha: float
    beta: float
    r_min: float
    steps_per_period: int


@dataclasses.dataclass(frozen=True, eq=False)
class ParameterSet:
    """A flat parameter vector θ and the map θ → [`Model`][cte_jax.Model].

    Attributes:
        names: Parameter names, e.g. `severity[0]`, `k_perm[12]`, `k3_la`,
            `z_trm[downstream]`, `radius[5]` (lesion parameters carry the input lesion
            index, radii the base vessel label).
        groups: Group of each parameter (one of [`GROUPS`][cte_jax.sensitivity.GROUPS]).
        theta0: Nominal values, [p].
        model: The nominal model θ is applied to.
        wall: Nominal per-vessel wall law (needed by `k_la` and `radius`).
        trees: Tree specification (needed by `k_sa`, `k3_sa`, `z_trm`).
        radius_map: Model vessel → radius parameter slot (base vessel), [V].
    """

    names: tuple[str, ...]
    groups: tuple[str, ...]
    theta0: np.ndarray
    model: Model
    wall: WallLaw | None
    trees: TreeSpec | None
    radius_map: np.ndarray | None

    @property
    def size(self) -> int:
        """Number of parameters p."""
        return len(self.names)

    @property
    def units(self) -> tuple[str, ...]:
        """Unit of each parameter."""
        return tuple(UNITS[n.split("[")[0]] for n in self.names)

    def index(self, group: str) -> np.ndarray:
        """Positions in θ of the parameters of `group`."""
        return np.asarray([i for i, g in enumerate(self.groups) if g == group], dtype=int)

    def to_model(self, theta: Float[ArrayLike, " p"]) -> Model:
        """The model at θ (pure jnp: traceable under jit/grad/vmap).

        Arguments:
            theta: Parameters, [p] (order of `names`).

        Returns:
            The model.
        """
        th = jnp.asarray(theta, dtype=jnp.float64)
        m = self.model

        def part(group: str) -> Array | None:
            idx = self.index(group)
            return th[jnp.asarray(idx)] if idx.size else None

        def nominal(group: str) -> np.ndarray:
            return self.theta0[self.index(group)]

        sev, kp = part("severity"), part("k_perm")
        if sev is not None or kp is not None:
            m = with_lesion_values(m, severity=sev, k_perm=kp)
        r = part("radius")
        radius = m.network.radius
        if r is not None:
            radius = r[jnp.asarray(self.radius_map)]
            m = eqx.tree_at(lambda x: x.network, m, m.network.with_geometry(radius=radius))
        kla = part("k_la")
        if self.wall is not None and (kla is not None or r is not None):
            w = self.wall
            if kla is None:
                f1 = f2 = f3 = 1.0
            else:
                f = kla / jnp.asarray(nominal("k_la"))
                f1, f2, f3 = f[0], f[1], f[2]
            ehr = f1 * w.k1 * jnp.exp(f2 * w.k2 * radius) + f3 * w.k3
            m = eqx.tree_at(lambda x: x.ehr, m, ehr)
        ksa, k3r, z = part("k_sa"), part("k3_sa"), part("z_trm")
        if ksa is not None or k3r is not None or z is not None:
            t = self.trees
            reg = jnp.asarray(t.region)
            k1, k2, k3, zt = (jnp.asarray(x) for x in (t.k1, t.k2, t.k3, t.z_trm))
            if ksa is not None:
                f = ksa / jnp.asarray(nominal("k_sa"))
                k1, k2, k3 = f[0] * k1, f[1] * k2, f[2] * k3
            if k3r is not None:
                k3 = k3 * (k3r / jnp.asarray(nominal("k3_sa")))[reg]
            if z is not None:
                zt = zt * (z / jnp.asarray(nominal("z_trm")))[reg]
            outlet = tree_outlet(
                self.model.network, inflow=m.inflow, steps_per_period=t.steps_per_period,
                k_sa=(k1, k2, k3), z_trm=zt, alpha=t.alpha, beta=t.beta, r_min=t.r_min,
                convention=m.convention, kind="fast", poles=np.asarray(self.model.outlet.poles),
            )  # fmt: skip
            m = eqx.tree_at(lambda x: x.outlet, m, outlet)
        return m


def _check_groups(include: Sequence[str]) -> tuple[str, ...]:
    inc = tuple(include)
    bad = [g for g in inc if g not in GROUPS]
    if bad:
        raise ValueError(f"unknown parameter group(s) {bad}; choose from {list(GROUPS)}")
    if "k_sa" in inc and "k3_sa" in inc:
        raise ValueError("give either 'k_sa' (global k1, k2, k3 of the trees) or 'k3_sa' "
                         "(k3 per region), not both")
    return tuple(g for g in GROUPS if g in inc)


def _region_values(values: np.ndarray, region: np.ndarray, n: int) -> np.ndarray:
    out = np.empty(n)
    for k in range(n):
        out[k] = values[region == k][0]
    return out


def parameter_set(
    model: Model,
    include: Sequence[str] = ("severity", "k_perm"),
    *,
    wall: WallLaw | None = None,
    trees: TreeSpec | None = None,
    radius_map: Sequence[int] | None = None,
    radius_labels: Sequence[str] | None = None,
) -> ParameterSet:
    """Assemble θ for a model (generic form; see [`case_parameters`][cte_jax.sensitivity.case_parameters]).

    Arguments:
        model: The nominal model.
        include: Parameter groups (any order; θ follows [`GROUPS`][cte_jax.sensitivity.GROUPS]).
        wall: Per-vessel wall law, required for `k_la` and used by `radius` (without
            it a radius changes A0 only, Eh/r0 held).
        trees: Tree specification, required for `k_sa`, `k3_sa`, `z_trm` (the model's
            outlet must then be a fast [`TreePoles`][cte_jax.outlets.TreePoles] outlet).
        radius_map: Model vessel → radius slot (default one slot per vessel).
        radius_labels: Label of each radius slot (default the vessel labels).

    Returns:
        The [`ParameterSet`][cte_jax.sensitivity.ParameterSet].

    Raises:
        ValueError: for an unknown group, a group the model lacks (no rings, no webs,
            no wall law, no tree outlet), or a wall law that does not reproduce the
            model's Eh/r0.
    """
    from .outlets import TreePoles

    inc = _check_groups(include)
    names: list[str] = []
    groups: list[str] = []
    theta: list[float] = []

    def add(group: str, nm: Sequence[str], values: ArrayLike) -> None:
        v = np.asarray(values, dtype=float).reshape(-1)
        names.extend(nm)
        groups.extend([group] * len(nm))
        theta.extend(v.tolist())

    if wall is not None:
        ehr = np.asarray(wall.k1) * np.exp(np.asarray(wall.k2) * np.asarray(model.network.radius))
        ehr = ehr + np.asarray(wall.k3)
        if not np.allclose(ehr, np.asarray(model.ehr), rtol=1e-10, atol=0):
            raise ValueError("the wall law does not reproduce the model's Eh/r0 (eq. 8)")
    if "severity" in inc:
        if model.rings is None:
            raise ValueError("parameter group 'severity': the model has no ring lesions")
        add("severity", [f"severity[{i}]" for i in model.rings.index], model.rings.severity)
    if "k_perm" in inc:
        if model.webs is None:
            raise ValueError("parameter group 'k_perm': the model has no web lesions")
        add("k_perm", [f"k_perm[{i}]" for i in model.webs.index], model.webs.k_perm)
    if "k_la" in inc:
        if wall is None:
            raise ValueError("parameter group 'k_la' needs the model's wall law")
        nominal = [float(np.median(np.asarray(x))) for x in (wall.k1, wall.k2, wall.k3)]
        if any(x == 0 for x in nominal):
            raise ValueError(f"k_la has a zero nominal value {nominal}: cannot scale it")
        add("k_la", ["k1_la", "k2_la", "k3_la"], nominal)
    if any(g in inc for g in ("k_sa", "k3_sa", "z_trm")):
        if trees is None:
            raise ValueError("parameter groups k_sa / k3_sa / z_trm need a tree specification")
        if not isinstance(model.outlet, TreePoles):
            raise ValueError("parameter groups k_sa / k3_sa / z_trm need the fast tree outlet")
        nreg = len(trees.region_names)
        if "k_sa" in inc:
            add("k_sa", ["k1_sa", "k2_sa", "k3_sa"],
                [float(np.median(np.asarray(x))) for x in (trees.k1, trees.k2, trees.k3)])
        if "k3_sa" in inc:
            add("k3_sa", [f"k3_sa[{r}]" for r in trees.region_names],
                _region_values(np.asarray(trees.k3), trees.region, nreg))
        if "z_trm" in inc:
            add("z_trm", [f"z_trm[{r}]" for r in trees.region_names],
                _region_values(np.asarray(trees.z_trm), trees.region, nreg))
    rmap = None
    if "radius" in inc:
        v = model.n_vessels
        rmap = np.arange(v) if radius_map is None else np.asarray(radius_map, dtype=int)
        if rmap.shape != (v,):
            raise ValueError(f"radius_map has shape {rmap.shape}, the model {v} vessels")
        n_slots = int(rmap.max()) + 1
        labels = list(radius_labels) if radius_labels is not None else (
            list(model.network.topology.labels) if radius_map is None
            else [str(i) for i in range(n_slots)])
        r = np.asarray(model.network.radius)
        slot_r = np.array([r[rmap == s][0] for s in range(n_slots)])
        add("radius", [f"radius[{lab}]" for lab in labels], slot_r)
    return ParameterSet(tuple(names), tuple(groups), np.asarray(theta, dtype=float), model,
                        wall, trees, rmap)


def case_regions(cm: CaseModel) -> tuple[np.ndarray, tuple[str, ...]]:
    """Outlet regions of a case: `downstream` (distal to a lesion) and `other`.

    Returns:
        (region index per outlet in `network.terminals` order, region names); empty
        regions are left out.
    """
    down = set(cm.case.downstream)
    is_down = np.array([t in down for t in cm.case.network.terminals])
    names = [n for n, present in (("downstream", is_down.any()), ("other", (~is_down).any()))
             if present]
    region = np.where(is_down, names.index("downstream") if "downstream" in names else 0,
                      names.index("other") if "other" in names else 0)
    return region.astype(int), tuple(names)


def case_parameters(
    cm: CaseModel,
    include: Sequence[str] = ("severity", "k_perm"),
    *,
    steps_per_period: int | None = None,
) -> ParameterSet:
    """θ for a scenario model: lesions, k^la, k^sa, Z_trm / k3^sa per region, base radii.

    Arguments:
        cm: From [`scenario`][cte_jax.case_model.scenario] (or `case_model`).
        include: Parameter groups.
        steps_per_period: Steps per period the outlet was built for (needed by the tree
            groups; default: read from the outlet).

    Returns:
        The [`ParameterSet`][cte_jax.sensitivity.ParameterSet]; radius slots are the base
        network's vessels (a webbed vessel's two segments share one).
    """
    case = cm.case
    wall = WallLaw(np.asarray(case.k1, float), np.asarray(case.k2, float),
                   np.asarray(case.k3, float))
    trees = None
    if any(g in include for g in ("k_sa", "k3_sa", "z_trm")):
        tr = case.trees
        region, names = case_regions(cm)
        n_steps = steps_per_period or getattr(cm.model.outlet, "n_steps", None)
        if n_steps is None:
            raise ValueError("steps_per_period is needed for the tree parameter groups")
        n_t = len(case.network.terminals)
        trees = TreeSpec(*(np.broadcast_to(np.asarray(x, float), (n_t,)).copy()
                           for x in (tr.k1, tr.k2, tr.k3, tr.z_trm)),
                         region, names, tr.alpha, tr.beta, tr.r_min, int(n_steps))
    labels = case.base_network.topology.labels
    return parameter_set(cm.model, include, wall=wall, trees=trees,
                         radius_map=np.asarray(case.base_of), radius_labels=labels)


# ----------------------------------------------------------------------------- outputs


class KLBaseline(eqx.Module):
    """Baseline of the perfusion KL: its terminal flow fractions and the tissue partition.

    Attributes:
        fractions: Baseline flow fraction of each terminal, [K] (`network.terminals`).
        assignment: Tissue partition of the K terminals.
        grid: PDF grid.
    """

    fractions: Float[Array, " K"]
    assignment: TissueAssignment
    grid: Float[Array, " G"]


def terminal_fractions(model: Model, solution: Solution) -> Float[Array, "... K"]:
    """Mean outlet flow of each terminal over the sum (fraction of cardiac output)."""
    term = jnp.asarray(model.network.terminals)
    return flow_fractions(solution.q_mean[..., 2, term])


def kl_baseline(
    model: Model,
    solution: Solution,
    *,
    tissue_points: Float[ArrayLike, "N 3"] | None = None,
    terminal_points: Float[ArrayLike, "K 3"] | None = None,
    grid: Float[ArrayLike, " G"] | None = None,
) -> KLBaseline:
    """The KL baseline from a baseline (e.g. normotensive) run.

    Arguments:
        model: The baseline model.
        solution: Its solution.
        tissue_points: Lung points (cm), [N, 3]; None: every terminal is one region of
            equal weight (the KL then compares the distributions of terminal flow
            fractions).
        terminal_points: Terminal end points (cm), [K, 3] (default: from the network's
            3D geometry).
        grid: PDF grid (default [`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]()).

    Returns:
        The [`KLBaseline`][cte_jax.sensitivity.KLBaseline].
    """
    frac = terminal_fractions(model, solution)
    k = frac.shape[-1]
    if tissue_points is None:
        assignment = TissueAssignment(index=jnp.arange(k, dtype=jnp.int32),
                                      counts=jnp.ones(k), distance=jnp.zeros(k))
    else:
        ends = terminal_end_points(model.network) if terminal_points is None else terminal_points
        assignment = assign_tissue(tissue_points, ends)
    g = pdf_grid() if grid is None else jnp.asarray(grid)
    return KLBaseline(jnp.asarray(frac), assignment, g)


def output_names(model: Model, *, kl: bool = False) -> tuple[str, ...]:
    """Names of the outputs of [`model_outputs`][cte_jax.sensitivity.model_outputs]."""
    names = ["mpap", "r_mpa"] + (["kl"] if kl else [])
    return tuple(names + [f"ffr[{i}]" for i, _, _ in lesion_vessels(model)])


def model_outputs(
    model: Model, solution: Solution, baseline: KLBaseline | None = None
) -> Float[Array, " n"]:
    """[mean MPA pressure (mmHg), R_MPA, (KL), FFR of each lesion] of one run.

    R_MPA is the reflection coefficient at the root's mid-point by the model's
    convention (eq. 27, as `cte-jax simulate` reports it); KL = D(baseline ‖ run)
    (eq. 28); FFR per lesion in input order (eq. 14).

    Arguments:
        model: The model simulated.
        solution: Its solution.
        baseline: KL baseline (None: no KL entry).

    Returns:
        Outputs in the order of [`output_names`][cte_jax.sensitivity.output_names].
    """
    root = model.network.topology.root
    offset = model.convention.pressure_offset_mmhg * MMHG
    r = reflection_index(
        solution.p[:, 1, root], solution.q[:, 1, root], solution.area[:, 1, root],
        model.network.area0[root], model.ehr[root], convention=model.convention,
        rho=model.rho, p_offset=offset,
    )  # fmt: skip
    from .case_model import lesion_ffr

    parts = [mpa_mean_mmhg(model, solution)[None], jnp.reshape(r, (1,))]
    if baseline is not None:
        frac = terminal_fractions(model, solution)
        kl = perfusion_kl(baseline.fractions, frac, baseline.assignment, baseline.grid)
        parts.append(jnp.reshape(kl, (1,)))
    parts.append(lesion_ffr(model, solution))
    return jnp.concatenate(parts)


# ----------------------------------------------------------------------------- problem


@dataclasses.dataclass(frozen=True)
class SensitivityResult:
    """Outputs, their Jacobian and normalised sensitivities at one θ (host arrays).

    Attributes:
        theta: Parameters, [p].
        parameter_names: Names of θ.
        parameter_groups: Group of each parameter.
        output_names: Names of y.
        values: Outputs y(θ), [n].
        jacobian: ∂y_i/∂θ_j, [n, p].
        normalised: (θ_j / y_i) ∂y_i/∂θ_j, [n, p].
        mode: `"rev"` (reverse mode, `jax.jacrev`) or `"fwd"` (`jax.jacfwd`).
        status: Solver [`Status`][cte_jax.Status] name of the run.
        periods: Periods simulated.
        last_sse_mmhg2: Convergence measure between the last two periods (mmHg²).
        wall_time_s: Seconds for the Jacobian (compilation included).
    """

    theta: np.ndarray
    parameter_names: tuple[str, ...]
    parameter_groups: tuple[str, ...]
    output_names: tuple[str, ...]
    values: np.ndarray
    jacobian: np.ndarray
    normalised: np.ndarray
    mode: str
    status: str
    periods: int
    last_sse_mmhg2: float
    wall_time_s: float

    def rows(self) -> list[dict[str, Any]]:
        """One row per (output, parameter): the long table the CLI writes."""
        out = []
        for i, o in enumerate(self.output_names):
            for j, p in enumerate(self.parameter_names):
                out.append({
                    "output": o, "parameter": p, "group": self.parameter_groups[j],
                    "theta": self.theta[j], "value": self.values[i],
                    "derivative": self.jacobian[i, j], "normalised": self.normalised[i, j],
                })  # fmt: skip
        return out


def normalised_sensitivity(
    jacobian: Float[ArrayLike, "n p"], theta: Float[ArrayLike, " p"], values: Float[ArrayLike, " n"]
) -> np.ndarray:
    """S_ij = (θ_j / y_i) ∂y_i/∂θ_j (0 where y_i = 0)."""
    J = np.asarray(jacobian, dtype=float)
    y = np.asarray(values, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = J * np.asarray(theta, dtype=float)[None, :] / y[:, None]
    return np.where(y[:, None] != 0, s, 0.0)


@dataclasses.dataclass(frozen=True, eq=False)
class SensitivityProblem:
    """θ → outputs through one fixed-period simulation, and its derivatives.

    Attributes:
        parameters: The [`ParameterSet`][cte_jax.sensitivity.ParameterSet].
        settings: Solver settings; `fixed_periods` must be set (reverse mode).
        baseline: KL baseline, or None (no KL output).
        initial: Warm start of every run: the periodic state of the model at θ⁰
            (`simulate(...).final_state` of a convergence-loop run), so that the
            `fixed_periods` periods continue from it instead of from rest. The
            outputs are then periodic at θ⁰ after one period, and ∂y/∂θ is the
            derivative of the N-period map from that state (θ-independent: not
            differentiated), whose truncation of the periodic-state derivative
            decays with N like the loop's transient (`periodic_gap` measures it).
    """

    parameters: ParameterSet
    settings: SolverSettings
    baseline: KLBaseline | None = None
    initial: SolverState | None = None

    def __post_init__(self):
        if self.settings.fixed_periods is None:
            raise ValueError("sensitivities need SolverSettings(fixed_periods=N) (reverse mode)")

    @property
    def output_names(self) -> tuple[str, ...]:
        """Names of the outputs."""
        return output_names(self.parameters.model, kl=self.baseline is not None)

    def run(self, theta: Float[ArrayLike, " p"]) -> tuple[Array, Solution]:
        """(outputs, solution) at θ (traceable)."""
        m = self.parameters.to_model(theta)
        sol = simulate(m, settings=self.settings, initial=self.initial)
        return model_outputs(m, sol, self.baseline), sol

    def outputs(self, theta: Float[ArrayLike, " p"]) -> Float[Array, " n"]:
        """Outputs at θ (traceable; differentiable)."""
        return self.run(theta)[0]

    def auto_mode(self) -> Literal["rev", "fwd"]:
        """`fwd` when there are no more parameters than outputs (one tangent per
        parameter), else `rev` (one cotangent per output, and a checkpointed tape).
        Measured on the reference network, case d, 20 lesion parameters × 23 outputs,
        2 periods: forward mode 127 s for the whole command against 185 s reverse
        (benchmarks/README.md)."""
        return "fwd" if self.parameters.size <= len(self.output_names) else "rev"

    def jacobian(
        self,
        theta: Float[ArrayLike, " p"] | None = None,
        *,
        mode: Literal["rev", "fwd", "auto"] = "rev",
    ) -> SensitivityResult:
        """Outputs and ∂y/∂θ at θ (default θ⁰), by reverse or forward mode.

        Arguments:
            theta: Point (default θ⁰).
            mode: `rev` (`jax.jacrev`, checkpointed), `fwd` (`jax.jacfwd`) or `auto`
                ([`auto_mode`][cte_jax.sensitivity.SensitivityProblem.auto_mode]).

        Raises:
            ValueError: for an unknown mode.
        """
        if mode not in ("rev", "fwd", "auto"):
            raise ValueError(f"mode must be 'rev', 'fwd' or 'auto', got {mode!r}")
        if mode == "auto":
            mode = self.auto_mode()
        th = jnp.asarray(self.parameters.theta0 if theta is None else theta, dtype=jnp.float64)
        t0 = time.perf_counter()

        def f(t):
            y, sol = self.run(t)
            return y, (y, sol.status, sol.periods, sol.stats.last_sse_mmhg2)

        program = (jax.jacrev if mode == "rev" else jax.jacfwd)(f, has_aux=True)
        # Tracing this program (the vmapped JVP/VJP of the nested scans) takes ~8 s on
        # the reference network; with the command line's cache on, a repeat run reads
        # the traced program back (the compilation itself is JAX's persistent cache).
        exported = setup_cache.exported_program(
            f"jacobian-{mode}", program, (th,),
            (self.parameters, self.settings, self.baseline, self.initial),
        )
        if exported is not None:
            compiled = jax.jit(exported.call).lower(th).compile()
        else:
            compiled = eqx.filter_jit(program).lower(th).compile()
        # The compiler's freed heap would otherwise stay resident under the run's tape.
        release_host_memory()
        J, (y, status, periods, sse) = jax.block_until_ready(compiled(th))
        t = time.perf_counter() - t0
        y = np.asarray(y)
        Jn = np.asarray(J)
        thn = np.asarray(th)
        return SensitivityResult(
            theta=thn, parameter_names=self.parameters.names,
            parameter_groups=self.parameters.groups, output_names=self.output_names,
            values=y, jacobian=Jn, normalised=normalised_sensitivity(Jn, thn, y), mode=mode,
            status=Status(int(status)).name.lower(), periods=int(periods),
            last_sse_mmhg2=float(sse), wall_time_s=t,
        )  # fmt: skip

    def truncation(
        self,
        theta: ArrayLike | None = None,
        *,
        direction: ArrayLike | None = None,
        extra_periods: int = 1,
    ) -> dict[str, Any]:
        """The periodic-state truncation of ∂y/∂θ, measured along one direction.

        The Jacobian here is that of the N-period map from a fixed start; the derivative
        of the periodic state is its limit N → ∞, approached like the period loop's
        transient (geometrically). This compares d_N = J_N v with d_{N+k} = J_{N+k} v,
        two forward-mode products with one tangent each (about 2(2N + k) periods of
        work, against ~3N per output of the reverse-mode Jacobian), per output:
        |d_N − d_{N+k}| / |d_{N+k}| — the relative error of J_N along v to first order
        (for a contraction ρ per period the remaining error is ~1/(1 − ρ) times it).

        Arguments:
            theta: Point (default θ⁰).
            direction: v (default θ itself: every parameter moved by the same
                fraction, so v is dimensionally meaningful; ones where θ = 0).
            extra_periods: k ≥ 1.

        Returns:
            `{"periods": N, "extra_periods": k, "direction": …, "relative": {output:
            value}, "max_relative": …}` (NaN for an output that does not move along v).

        Raises:
            ValueError: for k < 1 or a direction of the wrong shape.
        """
        if int(extra_periods) < 1:
            raise ValueError(f"extra_periods must be ≥ 1, got {extra_periods}")
        th = jnp.asarray(self.parameters.theta0 if theta is None else theta, dtype=jnp.float64)
        if direction is None:
            v = jnp.where(th != 0, th, 1.0)
            label = "theta (every parameter by the same fraction)"
        else:
            v = jnp.asarray(direction, dtype=jnp.float64)
            label = "given"
            if v.shape != th.shape:
                raise ValueError(f"direction must have shape {th.shape}, got {v.shape}")
        n = int(self.settings.fixed_periods)
        longer = dataclasses.replace(
            self, settings=self.settings.replace(fixed_periods=n + int(extra_periods)))

        def along(problem):
            return jax.jit(lambda t, d: jax.jvp(problem.outputs, (t,), (d,))[1])(th, v)

        d_n = np.asarray(along(self))
        d_k = np.asarray(along(longer))
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(d_k != 0, np.abs(d_n - d_k) / np.abs(d_k), np.nan)
        return {
            "periods": n, "extra_periods": int(extra_periods), "direction": label,
            "relative": dict(zip(self.output_names, rel.tolist())),
            "max_relative": float(np.nanmax(rel)) if np.isfinite(rel).any() else float("nan"),
        }  # fmt: skip

    def periodic_gap(self, extra_periods: int = 2, theta: ArrayLike | None = None) -> float:
        """max |J_N − J_{N+extra}| / max |J_{N+extra}|: the periodic-state truncation."""
        other = dataclasses.replace(
            self, settings=self.settings.replace(
                fixed_periods=self.settings.fixed_periods + extra_periods))
        a = self.jacobian(theta).jacobian
        b = other.jacobian(theta).jacobian
        return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def finite_difference_jacobian(
    fn: Callable[[Array], Array],
    theta: Float[ArrayLike, " p"],
    *,
    rel_step: float = 1e-5,
    columns: Sequence[int] | None = None,
) -> np.ndarray:
    """Central differences (f(θ + h e_j) − f(θ − h e_j)) / 2h, h = rel_step·max(|θ_j|, tiny).

    Arguments:
        fn: θ → outputs (jitted here, compiled once).
        theta: Point, [p].
        rel_step: Relative step.
        columns: Parameters to difference (default all).

    Returns:
        [n, len(columns)].
    """
    th = np.asarray(theta, dtype=float)
    cols = range(th.size) if columns is None else columns
    f = jax.jit(fn)
    out = []
    for j in cols:
        h = rel_step * max(abs(th[j]), 1e-12)
        e = np.zeros_like(th)
        e[j] = h
        out.append((np.asarray(f(jnp.asarray(th + e))) - np.asarray(f(jnp.asarray(th - e))))
                   / (2 * h))
    return np.stack(out, axis=1)




# ----------------------------------------------------------------------------- targets

TARGET_NAMES: dict[str, str] = {
    "mpap": "mean MPA (mid-point) pressure, mmHg",
    "p_sys": "systolic (maximum) MPA pressure over the period, mmHg",
    "p_dia": "diastolic (minimum) MPA pressure over the period, mmHg",
    "p_mpa": "MPA pressure waveform at the solver's output samples, mmHg, [S]",
    "lpa_fraction": "mean LPA flow / (mean LPA + mean RPA flow) at the mid-points",
    "r_mpa": "MPA reflection coefficient (eq. 27)",
    "ffr[i]": "FFR of lesion i (input order, eq. 14)",
}
"""Quantities a measurement may target ([`model_predictions`][cte_jax.sensitivity.model_predictions])."""


def model_predictions(model: Model, solution: Solution) -> dict[str, Array]:
    """The model's values of every [`TARGET_NAMES`][cte_jax.sensitivity.TARGET_NAMES] entry.

    Arguments:
        model: The model simulated.
        solution: Its solution.

    Returns:
        {name: prediction} (scalars; `p_mpa` is [S]; one `ffr[i]` per lesion;
        `lpa_fraction` only when the root has two daughters).
    """
    topo = model.network.topology
    root = topo.root
    p = solution.p_mmhg()[:, 1, root]
    y = model_outputs(model, solution)
    out = {"mpap": y[0], "r_mpa": y[1], "p_sys": jnp.max(p), "p_dia": jnp.min(p), "p_mpa": p}
    d = topo.daughters[root]
    if len(d) == 2:
        ql, qr = solution.q_mean[1, d[0]], solution.q_mean[1, d[1]]
        out["lpa_fraction"] = ql / (ql + qr)
    for k, (i, _, _) in enumerate(lesion_vessels(model)):
        out[f"ffr[{i}]"] = y[2 + k]
    return out


def default_bounds(name: str, value: float) -> tuple[float, float]:
    """Default (lower, upper) bounds of a parameter for fitting (±∞ where open).

    Severities (0, 0.99); K_perm, Z_trm, k1, k3 and radii positive; k2 (a decay rate,
    cm⁻¹) keeps its sign.
    """
    kind = name.split("[")[0]
    if kind == "severity":
        return 0.0, 0.99
    if kind in ("k2_la", "k2_sa"):
        return (-np.inf, 0.0) if value < 0 else (0.0, np.inf)
    return 0.0, np.inf


__all__ = [
    "GROUPS",
    "KLBaseline",
    "OUTPUT_UNITS",
    "ParameterSet",
    "SensitivityProblem",
    "SensitivityResult",
    "TARGET_NAMES",
    "TreeSpec",
    "UNITS",
    "WallLaw",
    "case_parameters",
    "case_regions",
    "default_bounds",
    "finite_difference_jacobian",
    "kl_baseline",
    "model_outputs",
    "model_predictions",
    "normalised_sensitivity",
    "output_names",
    "parameter_set",
    "terminal_fractions",
]
