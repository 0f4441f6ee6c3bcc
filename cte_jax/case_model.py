r"""Scenario models: a [`Case`][cte_jax.scenarios.Case] → a [`Model`][cte_jax.Model] with lesions.

[`build_case`][cte_jax.scenarios.build_case] turns a base network and a lesion list
into the inputs of one simulation (paper Tables 1–3, DESIGN.md §6); this module
makes the [`Model`][cte_jax.Model] from them (DESIGN.md §5):

- ring lesions become [`RingLesions`][cte_jax.lesions.RingLesions] at the
  bifurcation of the ring vessel's outlet; with `Convention.ring_shortening` the
  vessel is shortened by L_s (the reference: N = floor(8·(L − L_s)) intervals);
- web lesions become [`WebLesions`][cte_jax.lesions.WebLesions] at the 1-to-1 joint
  between the two segments of the webbed vessel;
- lesion vessels (ring vessel, web first segment) are tenfold stiffer (k3 ×10, done by
  the builder), downstream remodelling and the outlet trees per region as the case
  says;
- the loss terms follow `Convention.lesion_factors` (PHYSICAL, or the reference's
  103.5× / 10.35× unit factors and u²).

The named constructors [`normotensive`][cte_jax.case_model.normotensive],
[`cteph_a`][cte_jax.case_model.cteph_a] … [`cteph_d`][cte_jax.case_model.cteph_d]
return a [`CaseModel`][cte_jax.case_model.CaseModel]: the model plus the case, which
maps results back to the base network's vessel ids (a split vessel is reported once:
the inlet of its first segment, the outlet of its last) and reports FFR (eq. 14) per
lesion in input order.

[`lesion_sweep`][cte_jax.case_model.lesion_sweep] runs the paper's Fig. 2 (mean MPA
pressure and FFR of every lesion as the ring severity or the web permeability
changes) as one vmapped batch.

Units: cgs inside; pressures reported in mmHg including the convention's print offset.

Reference: M. J. Colebank et al., Am. J. Physiol. Heart Circ. Physiol. 321 (2021)
H318–H338 (Tables 1–3, eqs. 11–14, Fig. 2).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .conventions import Convention, get_convention
from .inflow import Inflow
from .lesions import RingLesions, WebLesions, ring_length
from .model import Model, tree_outlet
from .network import Network
from .outlets import Outlet
from .scenarios import CITATION, Case, Lesion, build_case
from .solver import Solution, SolverSettings, simulate

DEFAULT_RING_VESSELS: tuple[int, ...] = (19, 21, 24, 27, 29, 33, 35, 38, 40)
"""Ring-lesion sites of the built-in network ([`default_network`][cte_jax.default_network]):
nine subsegmental (generation 4) arteries whose outlets are bifurcations, four in the
left lung and five in the right."""

DEFAULT_WEB_VESSELS: tuple[int, ...] = (42, 43, 44, 50, 57, 61, 66, 69, 70, 71, 76)
"""Web-lesion sites of the built-in network: eleven subsegmental arteries (generation
5), five left and six right; three of them (42, 69, 70) lie below a ring lesion, as in
the paper's network. Together the 20 lesions obstruct 59 of the 100 outlets (the
downstream set of cases b–d), the reference network's 20 obstruct 74 of 114: placed
higher (generations 3–4, 98 of 100 outlets obstructed) they left case (b) almost no
unobstructed tree, ≈ 58 mmHg mean and no periodic state in 20 periods."""


def default_lesions(
    severity: float = 0.9, k_perm: float = 0.009
) -> tuple[Lesion, ...]:
    """The built-in network's default lesion set: 9 ring + 11 web lesions.

    Arguments:
        severity: Ring area reduction (paper case a: 0.9).
        k_perm: Web permeability (cm², paper case a: 0.009).

    Returns:
        Lesions (rings first, then webs) on [`DEFAULT_RING_VESSELS`][cte_jax.case_model.DEFAULT_RING_VESSELS]
        and [`DEFAULT_WEB_VESSELS`][cte_jax.case_model.DEFAULT_WEB_VESSELS], lengths by
        the default rules (ring 0.25·severity·L, web 0.5·L).
    """
    return tuple(Lesion("ring", v, severity) for v in DEFAULT_RING_VESSELS) + tuple(
        Lesion("web", v, k_perm) for v in DEFAULT_WEB_VESSELS
    )


# ----------------------------------------------------------------------------------
# Case → Model


@dataclasses.dataclass(frozen=True, eq=False)
class CaseModel:
    """A scenario's [`Model`][cte_jax.Model] together with the case it was built from.

    Attributes:
        model: The model to [`simulate`][cte_jax.simulate] (lesions included).
        case: The [`Case`][cte_jax.scenarios.Case] (base-network mapping, lesion list).
    """

    model: Model
    case: Case

    def base_probes(self, x: Float[ArrayLike, "... 3 V"]) -> Float[Array, "... 3 Vb"]:
        """Map probe values [..., 3, V_case] (inlet, mid, outlet) to the base network.

        A split (webbed) vessel is reported once: its inlet is the first segment's
        inlet, its midpoint the first segment's outlet (just proximal to the web) and
        its outlet the second segment's outlet.
        """
        return base_probes(self.case, x)

    def lesion_ffr(self, solution: Solution) -> Float[Array, " n"]:
        """FFR (eq. 14) of every lesion, in the input lesion order."""
        return lesion_ffr(self.model, solution)

    def base_model(self) -> Model:
        """A reporting model on the base network's vessels (no lesions).

        Geometry: base lengths, the case's (remodelled) radius of each base vessel;
        Eh/r0 and friction of its first segment; the same outlets (the terminals map
        one to one, in the same order). For analysis and output keyed by base ids
        together with [`base_solution`][cte_jax.case_model.CaseModel.base_solution];
        not for simulation.
        """
        case, m = self.case, self.model
        first = jnp.asarray(case.first_of)
        base = case.base_network.with_geometry(radius=m.network.radius[first])
        return eqx.tree_at(
            lambda x: (x.network, x.ehr, x.friction_viscous, x.friction_boundary, x.rings, x.webs),
            m,
            (base, m.ehr[first], m.friction_viscous[first], m.friction_boundary[first], None, None),
            is_leaf=lambda x: x is None,
        )

    def base_solution(self, solution: Solution) -> Solution:
        """The solution with its probe arrays keyed by the base network's vessels."""
        f = self.base_probes
        return eqx.tree_at(
            lambda s: (s.p, s.q, s.area, s.p_mean, s.q_mean, s.area_mean),
            solution,
            (f(solution.p), f(solution.q), f(solution.area), f(solution.p_mean),
             f(solution.q_mean), f(solution.area_mean)),
        )  # fmt: skip

    def lesion_table(self, solution: Solution) -> list[dict]:
        """Per lesion in input order: `{index, type, vessel, ffr}` (vessel = base id)."""
        f = np.asarray(self.lesion_ffr(solution))
        labels = self.case.base_network.topology.labels
        return [
            {"index": i, "type": les.kind, "vessel": labels[les.vessel], "ffr": float(f[i])}
            for i, les in enumerate(self.case.lesions)
        ]


def base_probes(case: Case, x: Float[ArrayLike, "... 3 V"]) -> Float[Array, "... 3 Vb"]:
    """Probe values of the case network mapped to the base network's vessels.

    Arguments:
        case: The case.
        x: Values [..., 3, V_case] at (inlet, midpoint, outlet) of every case vessel.

    Returns:
        [..., 3, V_base]: inlet of the first segment, midpoint (of the first segment's
        outlet for a split vessel, i.e. just proximal to the web), outlet of the last
        segment.
    """
    x = jnp.asarray(x)
    first = np.asarray(case.first_of)
    last = np.asarray(case.last_of)
    inlet = x[..., 0, first]
    middle = jnp.where(jnp.asarray(first == last), x[..., 1, first], x[..., 2, first])
    outlet = x[..., 2, last]
    return jnp.stack([inlet, middle, outlet], axis=-2)


def _ring_lengths(case: Case, conv: Convention) -> tuple[np.ndarray, np.ndarray]:
    """(L_s, unshortened L) of each ring of the case (lists without lengths use the rule)."""
    ring_les = [les for les in case.lesions if les.kind == "ring"]
    L0 = np.asarray(case.base_network.length, dtype=float)
    ls, lv = [], []
    for (_, sev, length), les in zip(case.rings, ring_les, strict=True):
        lv.append(L0[les.vessel])
        if les.length is None:
            ls.append(float(ring_length(sev, L0[les.vessel], conv.ring_length_rule)))
        else:
            ls.append(float(length))
    return np.asarray(ls), np.asarray(lv)


def case_network(case: Case, convention: str | Convention) -> Network:
    """The case network as simulated: ring vessels shortened by L_s if the convention says so.

    Raises:
        ValueError: if a ring is as long as its vessel.
    """
    conv = get_convention(convention)
    net = case.network
    if not case.rings or not conv.ring_shortening:
        return net
    ls, lv = _ring_lengths(case, conv)
    length = np.asarray(net.length, dtype=float).copy()
    for (v, _, _), s, L in zip(case.rings, ls, lv, strict=True):
        if not s < L:
            raise ValueError(f"ring lesion on vessel {net.topology.labels[v]}: L_s = {s} cm ≥ L = {L} cm")
        length[v] = L - s
    topo = net.topology
    return Network.build(
        length, np.asarray(net.radius), [list(d) for d in topo.daughters],
        labels=topo.labels, points_per_cm=topo.points_per_cm,
    )  # fmt: skip


def case_model(
    case: Case,
    *,
    inflow: Inflow,
    steps_per_period: int = 16384,
    convention: str | Convention = "consistent",
    outlet: Outlet | None = None,
    outlet_kind: str = "fast",
) -> CaseModel:
    """Make the [`Model`][cte_jax.Model] of a case (DESIGN.md §5–6).

    Arguments:
        case: From [`build_case`][cte_jax.scenarios.build_case].
        inflow: MPA inflow (ml/s).
        steps_per_period: Solver steps per period (the outlet is built for it).
        convention: Convention (COLEBANK2021 reproduces the reference solver).
        outlet: A ready outlet for the case's terminals (skips building the trees).
        outlet_kind: `"fast"` (pole–residue) or `"exact"` structured-tree outlets
            ([`tree_outlet`][cte_jax.tree_outlet]).

    Returns:
        A [`CaseModel`][cte_jax.case_model.CaseModel]. Stiffness Eh/r0 per vessel from
        the case (eq. 8, lesion vessels ×10, downstream k3 per case), trees per outlet
        (k^sa, Z_trm per region), lesions as pytrees with severity / K_perm / lengths
        as differentiable leaves.

    Raises:
        ValueError: for a ring as long as its vessel, or outlet errors.
    """
    conv = get_convention(convention)
    net = case_network(case, conv)
    ehr = case.stiffness()
    if outlet is None:
        tr = case.trees
        outlet = tree_outlet(
            net, inflow=inflow, steps_per_period=steps_per_period,
            k_sa=(tr.k1, tr.k2, tr.k3), z_trm=tr.z_trm, alpha=tr.alpha, beta=tr.beta,
            r_min=tr.r_min, convention=conv, kind=outlet_kind,
        )  # fmt: skip
    ring_idx = [i for i, les in enumerate(case.lesions) if les.kind == "ring"]
    web_idx = [i for i, les in enumerate(case.lesions) if les.kind == "web"]
    rings = webs = None
    if case.rings:
        ls, lv = _ring_lengths(case, conv)
        rings = RingLesions.build(
            [v for v, _, _ in case.rings], [s for _, s, _ in case.rings], ls, lv, index=ring_idx
        )
    if case.webs:
        webs = WebLesions.build(
            [v for v, _, _ in case.webs], [k for _, k, _ in case.webs],
            [lw for _, _, lw in case.webs], index=web_idx,
        )  # fmt: skip
    model = Model.build(
        net, outlet=outlet, inflow=inflow, ehr=ehr, convention=conv, rings=rings, webs=webs
    )
    return CaseModel(model=model, case=case)


def scenario(
    name: str,
    base: Network | None = None,
    lesions: Sequence[Lesion] | None = None,
    *,
    inflow: Inflow | None = None,
    steps_per_period: int = 16384,
    convention: str | Convention | None = None,
    outlet_kind: str = "fast",
) -> CaseModel:
    """A named scenario (paper Table 1) on a base network.

    Arguments:
        name: `normotensive`, `a`, `b`, `c` or `d`.
        base: Base (normotensive) network; default the built-in
            [`default_network`][cte_jax.default_network].
        lesions: Lesion list in the base numbering; default
            [`default_lesions`][cte_jax.case_model.default_lesions] for the built-in
            network (required for another base network, except `normotensive`).
        inflow: Inflow; default the built-in parametric inflow.
        steps_per_period: Solver steps per period.
        convention: Default `consistent`.
        outlet_kind: `"fast"` or `"exact"` structured-tree outlets.

    Returns:
        A [`CaseModel`][cte_jax.case_model.CaseModel].

    Raises:
        ValueError: for an unknown scenario, a missing lesion list, or an invalid lesion
            (missing vessel, ring on a terminal, severity outside [0, 1), …).
    """
    from .default_case import default_network
    from .inflow import parametric_inflow

    if base is None:
        base = default_network()
        if lesions is None:
            lesions = default_lesions()
    if lesions is None:
        if name != "normotensive":
            raise ValueError(f"scenario {name!r} on a given network needs a lesion list")
        lesions = ()
    inflow = parametric_inflow() if inflow is None else inflow
    case = build_case(base, name, tuple(lesions))
    return case_model(
        case, inflow=inflow, steps_per_period=steps_per_period,
        convention=convention or "consistent", outlet_kind=outlet_kind,
    )  # fmt: skip


def _named(name: str, doc: str):
    def constructor(
        base: Network | None = None,
        lesions: Sequence[Lesion] | None = None,
        *,
        inflow: Inflow | None = None,
        steps_per_period: int = 16384,
        convention: str | Convention | None = None,
        outlet_kind: str = "fast",
    ) -> CaseModel:
        return scenario(
            name, base, lesions, inflow=inflow, steps_per_period=steps_per_period,
            convention=convention, outlet_kind=outlet_kind,
        )  # fmt: skip

    constructor.__name__ = constructor.__qualname__ = "normotensive" if name == "normotensive" else f"cteph_{name}"
    constructor.__doc__ = doc + f"""

    Arguments:
        base: Base network (default: the built-in network).
        lesions: Lesion list, base numbering (default: the built-in network's
            [`default_lesions`][cte_jax.case_model.default_lesions]).
        inflow: Inflow (default: the built-in parametric inflow).
        steps_per_period: Solver steps per period.
        convention: Default `consistent`; `colebank2021` reproduces the reference.
        outlet_kind: `"fast"` or `"exact"` structured-tree outlets.

    Returns:
        A [`CaseModel`][cte_jax.case_model.CaseModel].

    Reference: {CITATION}
    """
    return constructor


normotensive = _named(
    "normotensive",
    "Normotensive scenario (paper Table 1–2): k^la = (2.5e6 g cm⁻¹ s⁻², −15 cm⁻¹, "
    "6.4e4 g cm⁻¹ s⁻²), k^sa = (2.5e7, −15, 8e5), Z_trm = 1e5 g cm⁻⁴ s⁻¹, no lesions.",
)
"""`normotensive(base=None, lesions=None, *, inflow=None, steps_per_period=16384, convention=None, outlet_kind="fast") -> CaseModel`: the normotensive scenario, [`scenario`][cte_jax.case_model.scenario] with its name (parameters in the function's own docstring, paper Tables 1–3)."""
cteph_a = _named(
    "a",
    "CTEPH case (a), lesions only (paper Tables 1–3): normotensive parameters plus the "
    "ring (area reduction 0.9) and web (K_perm = 0.009 cm²) lesions, lesion vessels "
    "tenfold stiffer (k3 ×10).",
)
"""`cteph_a(base=None, lesions=None, *, inflow=None, steps_per_period=16384, convention=None, outlet_kind="fast") -> CaseModel`: the case (a) scenario, [`scenario`][cte_jax.case_model.scenario] with its name (parameters in the function's own docstring, paper Tables 1–3)."""
cteph_b = _named(
    "b",
    "CTEPH case (b), lesions with local remodelling: k^la = (2.5e6, −20, 8e4), "
    "k^sa = (5e7, −20, 1.6e6); downstream of the lesions radii ×0.6, k3 ×2, tree k3^sa "
    "×10 and Z_trm = 1e8 g cm⁻⁴ s⁻¹; elsewhere Z_trm = 1e6.",
)
"""`cteph_b(base=None, lesions=None, *, inflow=None, steps_per_period=16384, convention=None, outlet_kind="fast") -> CaseModel`: the case (b) scenario, [`scenario`][cte_jax.case_model.scenario] with its name (parameters in the function's own docstring, paper Tables 1–3)."""
cteph_c = _named(
    "c",
    "CTEPH case (c), lesions with global small-vessel arteriopathy: as (b), plus every "
    "other vessel with CSA < 5 mm² radius ×0.6; Z_trm = 1e7 g cm⁻⁴ s⁻¹ elsewhere.",
)
"""`cteph_c(base=None, lesions=None, *, inflow=None, steps_per_period=16384, convention=None, outlet_kind="fast") -> CaseModel`: the case (c) scenario, [`scenario`][cte_jax.case_model.scenario] with its name (parameters in the function's own docstring, paper Tables 1–3)."""
cteph_d = _named(
    "d",
    "CTEPH case (d), lesions with proximal remodelling and small-vessel arteriopathy: as "
    "(c), plus other vessels with CSA > 10 mm² radius ×1.1; k^la = (1e7, −10, 2e5); "
    "Z_trm = 1e8 g cm⁻⁴ s⁻¹ everywhere.",
)
"""`cteph_d(base=None, lesions=None, *, inflow=None, steps_per_period=16384, convention=None, outlet_kind="fast") -> CaseModel`: the case (d) scenario, [`scenario`][cte_jax.case_model.scenario] with its name (parameters in the function's own docstring, paper Tables 1–3)."""

CONSTRUCTORS = {
    "normotensive": normotensive,
    "a": cteph_a,
    "b": cteph_b,
    "c": cteph_c,
    "d": cteph_d,
}
"""The named constructors by scenario name."""


# ----------------------------------------------------------------------------------
# FFR and lesion values


def lesion_vessels(model: Model) -> tuple[tuple[int, int, int], ...]:
    """(input index, proximal vessel, distal vessel) of every lesion, sorted by index.

    Proximal: the lesion vessel (ring) or the web's first segment, whose outlet is just
    upstream of the loss; distal: the first daughter (ring; both daughters see the same
    pressure) or the second segment (web), whose inlet is just downstream of it.
    """
    topo = model.network.topology
    rows = []
    for les in (model.rings, model.webs):
        if les is None:
            continue
        for i, v in zip(les.index, les.vessel, strict=True):
            rows.append((i, v, topo.daughters[v][0]))
    return tuple(sorted(rows))


def lesion_ffr(model: Model, solution: Solution) -> Float[Array, " n"]:
    """FFR of every lesion (eq. 14), sorted by input lesion index.

    FFR = (mean p_distal + p_offset) / (mean p_proximal + p_offset) over the reported
    period, p_proximal at the outlet of the lesion vessel (ring) or first segment (web),
    p_distal at the inlet of the ring's daughter or the web's second segment, both in
    mmHg with the convention's print offset (as the reference's `lesions_FFR.csv`).

    Arguments:
        model: The model (static lesion sites).
        solution: Its [`Solution`][cte_jax.Solution] (may be batched: leading axes).

    Returns:
        [..., n] FFRs (dimensionless), differentiable.
    """
    rows = lesion_vessels(model)
    if not rows:
        return jnp.zeros(solution.p_mean.shape[:-2] + (0,))
    p = solution.p_mean_mmhg()
    prox = jnp.stack([p[..., 2, v] for _, v, _ in rows], axis=-1)
    dist = jnp.stack([p[..., 0, d] for _, _, d in rows], axis=-1)
    return dist / prox


def with_lesion_values(
    model: Model,
    *,
    severity: Float[ArrayLike, " R"] | None = None,
    k_perm: Float[ArrayLike, " W"] | None = None,
    ring_length: Float[ArrayLike, " R"] | None = None,
) -> Model:
    """A copy of `model` with new lesion values (traceable: use under jit/vmap/grad).

    Arguments:
        model: A model with lesions.
        severity: Ring severities (one per ring, or a scalar for all). The ring lengths
            follow the convention's rule (L_s = 0.25·severity·L by default) unless
            `ring_length` is given; under an exact grid with ring shortening the ring
            vessels' simulated lengths become L − L_s (the grid N stays; with the
            reference's truncated grid the geometry is static and unchanged).
        k_perm: Web permeabilities K_perm (cm²), one per web or a scalar.
        ring_length: Explicit ring lengths L_s (cm).

    Returns:
        The updated model.

    Raises:
        ValueError: if the model has no rings (webs) but severities (K_perm) are given.
    """
    conv = model.convention
    if severity is not None or ring_length is not None:
        r = model.rings
        if r is None:
            raise ValueError("the model has no ring lesions")
        sev = r.severity if severity is None else jnp.broadcast_to(
            jnp.asarray(severity, dtype=float), r.severity.shape
        )
        from .lesions import ring_length as _rule

        ls = (
            _rule(sev, r.vessel_length, conv.ring_length_rule)
            if ring_length is None
            else jnp.broadcast_to(jnp.asarray(ring_length, dtype=float), r.length.shape)
        )
        model = eqx.tree_at(lambda m: (m.rings.severity, m.rings.length), model, (sev, ls))
        if conv.ring_shortening and conv.grid_length == "exact":
            length = model.network.length.at[jnp.asarray(r.vessel)].set(r.vessel_length - ls)
            model = eqx.tree_at(lambda m: m.network.length, model, length)
    if k_perm is not None:
        w = model.webs
        if w is None:
            raise ValueError("the model has no web lesions")
        k = jnp.broadcast_to(jnp.asarray(k_perm, dtype=float), w.k_perm.shape)
        model = eqx.tree_at(lambda m: m.webs.k_perm, model, k)
    return model


def mpa_mean_mmhg(model: Model, solution: Solution) -> Float[Array, "..."]:
    """Mean pressure at the midpoint of the root vessel (MPA), mmHg with print offset."""
    return solution.p_mean_mmhg()[..., 1, model.network.topology.root]


# ----------------------------------------------------------------------------------
# Sweeps (paper Fig. 2)


class SweepResult(eqx.Module):
    """One lesion sweep (a vmapped batch).

    Attributes:
        values: The swept value of each member (ring severity or K_perm), shape [B].
        mpa_mean_mmhg: Mean MPA (midpoint) pressure per member (mmHg), shape [B].
        ffr: FFR of every lesion of the model per member, sorted by input index, [B, n].
        lesion_index: Input lesion index of each FFR column, static.
        status: [`Status`][cte_jax.Status] code per member, shape [B].
        periods: Periods simulated per member, shape [B].
    """

    values: Float[Array, " B"]
    mpa_mean_mmhg: Float[Array, " B"]
    ffr: Float[Array, "B n"]
    status: Int[Array, " B"]
    periods: Int[Array, " B"]
    lesion_index: tuple[int, ...] = eqx.field(static=True, default=())


def lesion_sweep(
    model: Model,
    values: Float[ArrayLike, " B"],
    *,
    kind: str,
    settings: SolverSettings | None = None,
    on_trace=None,
) -> SweepResult:
    """Sweep every ring's severity (kind="ring") or every web's K_perm (kind="web").

    All members share the model's static structure, so the sweep is **one** jit-compiled
    vmapped batch (compiled once, whatever the values). Ring lengths follow the
    convention's rule (0.25·severity·L); with the reference's truncated grid the ring
    vessels keep the model's (shortened) geometry across the sweep.

    Arguments:
        model: A model with rings (kind="ring") or webs (kind="web") — for the paper's
            Fig. 2 the other lesion type absent.
        values: Severities in [0, 1) or K_perm (cm²), shape [B].
        kind: `"ring"` or `"web"`.
        settings: Solver settings (default the reference's).
        on_trace: Optional callable, called with one argument (1) each time the batch
            is traced (to check that it compiles once).

    Returns:
        A [`SweepResult`][cte_jax.case_model.SweepResult].

    Raises:
        ValueError: for an unknown kind, a model without that lesion type, or values
            out of range.
    """
    settings = settings or SolverSettings()
    vals = np.asarray(values, dtype=float).reshape(-1)
    if kind == "ring":
        if model.rings is None:
            raise ValueError("a ring sweep needs a model with ring lesions")
        if np.any(~((vals >= 0) & (vals < 1))):
            raise ValueError(f"ring severities must lie in [0, 1), got {vals}")
    elif kind == "web":
        if model.webs is None:
            raise ValueError("a web sweep needs a model with web lesions")
        if np.any(~(vals > 0)):
            raise ValueError(f"K_perm must be positive, got {vals}")
    else:
        raise ValueError(f"unknown sweep kind {kind!r}; use 'ring' or 'web'")
    _run = _sweep_fn(settings, kind, on_trace)
    mpa, ffr, status, periods = _run(model, jnp.asarray(vals))
    rows = lesion_vessels(model)
    return SweepResult(
        values=jnp.asarray(vals), mpa_mean_mmhg=mpa, ffr=ffr, status=status, periods=periods,
        lesion_index=tuple(i for i, _, _ in rows),
    )  # fmt: skip


@functools.lru_cache(maxsize=16)
def _sweep_fn(settings: SolverSettings, kind: str, on_trace):
    def member(m: Model, v):
        m = with_lesion_values(m, severity=v) if kind == "ring" else with_lesion_values(m, k_perm=v)
        sol = simulate(m, settings=settings)
        return mpa_mean_mmhg(m, sol), lesion_ffr(m, sol), sol.status, sol.periods

    @jax.jit
    def run(model, vals):
        if on_trace is not None:
            on_trace(1)
        return jax.vmap(member, in_axes=(None, 0))(model, vals)

    return run


__all__ = [
    "CONSTRUCTORS",
    "CaseModel",
    "DEFAULT_RING_VESSELS",
    "DEFAULT_WEB_VESSELS",
    "SweepResult",
    "base_probes",
    "case_model",
    "case_network",
    "cteph_a",
    "cteph_b",
    "cteph_c",
    "cteph_d",
    "default_lesions",
    "lesion_ffr",
    "lesion_sweep",
    "lesion_vessels",
    "mpa_mean_mmhg",
    "normotensive",
    "scenario",
    "with_lesion_values",
]
