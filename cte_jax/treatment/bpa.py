r"""Virtual balloon pulmonary angioplasty (BPA): the treated model as a pure function of w.

The physics side of the treatment search (paper, "BPA therapy"; DESIGN.md §6, §8). A
treatment is a weight vector $w \in [0, 1]^n$ over the n lesions of a case-(d)
[`CaseModel`][cte_jax.case_model.CaseModel] (lesion i = position i of the case's
lesion list); [`treated_model`][cte_jax.treatment.bpa.treated_model] builds the
[`Model`][cte_jax.Model] of the treated patient from w with JAX operations only, so a
`[B, n]` batch is one `vmap` and the model is differentiable in w.

**Definition** ([`BPADefinition`][cte_jax.treatment.bpa.BPADefinition], paper values):
at $w_i = 1$ lesion i is treated,

- ring: severity $s_0 \to s_1 = \min(s_0, 0.5)$ and its length with it,
  $L_s = L_{s,0}\, s/s_0$ (= 0.25·s·L with the default length rule: 0.25·0.5·L);
- web: $K_{perm}$ $K_0 \to K_1 = \max(K_0, 0.05)$ cm², length unchanged;
- every vessel v of the case's downstream set below a treated lesion gets the radius
  $r_1 = 0.9\, r_{base}$ (its original, un-narrowed radius), terminals included, so
  their structured trees widen; lesion vessels, vessels outside the downstream set and
  every stiffness *parameter* (k^la per vessel, tree k^sa and Z_trm) stay as in case
  d. The wall stiffness Eh/r0 of a restored vessel follows its radius through eq. 8
  with the case-(d) parameters, as in the reference solver, which evaluates eq. 8 at
  the radius it reads.

**Fractional weights** interpolate smoothly (and exactly reproduce 0 and 1):

- ring severity linearly, $s = s_0 + w_i (s_1 - s_0)$, and $L_s \propto s$;
- web permeability log-linearly, $\log K = \log K_0 + w_i (\log K_1 - \log K_0)$
  (the Darcy term is ∝ 1/K, so equal steps in w are equal factors in resistance);
- the restoration of vessel v by a smooth maximum over the lesions above it,
  $\sigma_v = 1 - \prod_{i\,:\,v \text{ below } i} (1 - w_i)$ (1 as soon as one
  lesion above v is fully treated, 0 when none is), and the radius linearly,
  $r_v = r_{d,v} + \sigma_v (r_{1,v} - r_{d,v})$; Eh/r0 is
  $E_{d,v} + [E(r_v) - E(r_{d,v})]$ (eq. 8), exactly case d at σ = 0.

**Static structure.** Topology, the grid N of every vessel, lesion sites and the
outlet's pole counts do not change with w. A treated ring vessel keeps its case-(d)
grid: with `grid_length="exact"` its simulated length $L - L_s$ is a leaf and grows
by $(L_{s,0} - L_s)$ at the same N (h = (L − L_s)/N); with the reference's
`"truncated"` grid (fixed h = 1/8 cm) the simulated ring vessel keeps its case-(d)
length N·h. The reference solver would re-grid it, N = floor(8(L − L_s)): the
treated vessel there is 0.4·0.25·L longer (a few grid points), a departure of one
vessel segment of ≤ 10 % of the lesion vessel's length.

**Outlet trees.** A terminal below a treated lesion gets a wider root radius, hence a
new structured tree. Two ways, both with the case-(d) fast-outlet poles held fixed
(the residues, direct term and corrected harmonics are linear in the admittance Y,
[`fit_admittance`][cte_jax.poles.fit_admittance] with fixed poles):

- `outlet_mode="recompute"`: the tree impedance at the fit harmonics is recomputed
  inside the batch for the terminals of the downstream set at their interpolated
  radius ([`input_impedance`][cte_jax.tree.input_impedance] with a static depth) and
  refitted (exact tree at every w);
- `outlet_mode="interpolate"` (default): the fits at σ = 0 and σ = 1 are precomputed on
  the host and interpolated, i.e. the admittance is $Y = Y_0 + \sigma (Y_1 - Y_0)$
  (identical to "recompute" at σ ∈ {0, 1}, linear in admittance in between). It does no
  tree work in the batch; `benchmarks/bpa.py` measures the difference.

Both are "case d + a difference", so w = 0 gives the case-(d) outlet exactly.

**Metrics** ([`make_batch_metrics`][cte_jax.treatment.bpa.make_batch_metrics],
member-wise, for [`run_search`][cte_jax.treatment.search.run_search]): mean, systolic
and diastolic pressure at the MPA mid-point (mmHg, with the convention's print offset),
the wave reflection coefficients R at the MPA/LPA/RPA mid-points in the model's
convention ([`reflection_index`][cte_jax.analysis.wia.reflection_index], eq. 27), the
KL divergence D(normotensive ‖ treated) of the perfusion PDFs (eq. 28,
[`cte_jax.analysis.perfusion`][cte_jax.analysis.perfusion]; the tissue assignment
and the normotensive PDF computed once on the host), the FFR of every lesion (eq. 14),
the LPA flow fraction, status, convergence flag and periods. Each member may be warm
started from the pre-treatment periodic state
([`pre_treatment_state`][cte_jax.treatment.bpa.pre_treatment_state]).

Units: cgs inside (cm, g, s; K_perm cm²), pressures in mmHg at the edges.

Reference: M. J. Colebank et al., Am. J. Physiol. Heart Circ. Physiol. 321 (2021)
H318–H338 ("BPA therapy", Fig. 9).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..case_model import CaseModel, lesion_ffr, with_lesion_values
from ..model import Model
from ..outlets import TreePoles
from ..solver import Solution, SolverSettings, SolverState, simulate
from ..wall import stiffness as wall_stiffness

OutletMode = Literal["interpolate", "recompute"]


@dataclasses.dataclass(frozen=True)
class BPADefinition:
    """What a full treatment (w_i = 1) does (paper "BPA therapy", DESIGN.md §6).

    Attributes:
        ring_severity: Treated ring severity (area reduction; paper 0.5). A ring
            already milder keeps its value.
        web_k_perm: Treated web permeability K_perm (cm²; paper 0.05). A web already
            more permeable keeps its value.
        radius_factor: Radius of a restored downstream vessel as a fraction of its
            original (base-network) radius (paper 0.9).
    """

    ring_severity: float = 0.5
    web_k_perm: float = 0.05
    radius_factor: float = 0.9

    def __post_init__(self):
        if not 0.0 <= self.ring_severity < 1.0:
            raise ValueError(f"ring_severity must lie in [0, 1), got {self.ring_severity}")
        if not self.web_k_perm > 0:
            raise ValueError(f"web_k_perm must be positive, got {self.web_k_perm}")
        if not self.radius_factor > 0:
            raise ValueError(f"radius_factor must be positive, got {self.radius_factor}")


class TreatmentPlan(eqx.Module):
    """Case-(d) model plus everything a treatment interpolates (build with [`make_plan`][cte_jax.treatment.bpa.make_plan]).

    Attributes:
        model: The untreated (case-d) model.
        severity0, severity1: Ring severities untreated / treated, [R] (ring order of
            `model.rings`).
        log_k0, log_k1: log K_perm (cm²) untreated / treated, [W].
        below: below[i, v] = 1 if case vessel v is in the downstream set below lesion
            i (lesion-list order), [n, V].
        radius1: Restored radius of every vessel (cm), [V] (= the case-d radius outside
            the downstream set).
        k1, k2, k3: Large-artery stiffness parameters per vessel (eq. 8), [V].
        direct1, residues1, correction1: Fast-outlet fit at σ = 1 (every terminal of
            the downstream set restored), case-d poles; `outlet_mode="interpolate"`.
        tree_k: Tree parameters (k1, k2, k3, Z_trm) of the recomputed terminals, each
            [Td]; `outlet_mode="recompute"`.
        ring_lesion: Lesion-list index of each ring, static.
        web_lesion: Lesion-list index of each web, static.
        terminals: Terminal vessels (model order), static.
        tree_slots: Terminal slots whose tree changes with w (downstream set), static.
        outlet_mode: `"interpolate"` or `"recompute"`, static.
        tree_static: Static tree settings (alpha, beta, r_min, depth, n_real,
            steps, n_corrected, period), static.
    """

    model: Model
    severity0: Float[Array, " R"]
    severity1: Float[Array, " R"]
    log_k0: Float[Array, " W"]
    log_k1: Float[Array, " W"]
    below: Float[Array, "n V"]
    radius1: Float[Array, " V"]
    k1: Float[Array, " V"]
    k2: Float[Array, " V"]
    k3: Float[Array, " V"]
    direct1: Float[Array, " T"]
    residues1: Array
    correction1: Array
    tree_k: tuple[Array, Array, Array, Array]
    ring_lesion: tuple[int, ...] = eqx.field(static=True)
    web_lesion: tuple[int, ...] = eqx.field(static=True)
    terminals: tuple[int, ...] = eqx.field(static=True)
    tree_slots: tuple[int, ...] = eqx.field(static=True)
    outlet_mode: str = eqx.field(static=True, default="interpolate")
    tree_static: tuple = eqx.field(static=True, default=())

    @property
    def n_lesions(self) -> int:
        """Number of lesions n (the length of a weight vector)."""
        return int(self.below.shape[0])


def _below_matrix(cm: CaseModel) -> np.ndarray:
    """below[i, v]: case vessel v of the downstream set is distal to lesion i (host)."""
    case = cm.case
    topo = case.network.topology
    down = set(case.downstream)
    n, v = len(case.lesions), topo.n_vessels
    out = np.zeros((n, v))
    for i, les in enumerate(case.lesions):
        c = case.first_of[les.vessel]
        for d in topo.downstream(c):
            if d in down:
                out[i, d] = 1.0
    return out


def _tree_static(cm: CaseModel, r_max: float):
    from ..tree import depth_bounds

    tr = cm.case.trees
    out = cm.model.outlet
    pl = np.asarray(out.poles)
    n_real = int(np.sum(np.abs(pl[0].imag) <= 1e-14)) if pl.size else 0
    depth = depth_bounds(r_max, tr.alpha, tr.beta, tr.r_min)
    return (float(tr.alpha), float(tr.beta), float(tr.r_min), tuple(depth), n_real,
            int(out.n_steps), int(out.n_corrected), float(out.period))  # fmt: skip


@functools.partial(jax.jit, static_argnums=(3, 4))
def _refit(
    r_root: Array, k: tuple[Array, Array, Array, Array], poles: Array, static: tuple,
    convention: Any,
) -> tuple[Array, Array, Array]:
    """Fast-outlet fit (d, c, ΔY) of trees with root radii `r_root` at fixed poles (traceable)."""
    from ..poles import fit_harmonics, fit_residues, harmonic_correction
    from ..tree import StructuredTree, TreeDepth, harmonic_frequencies, input_impedance

    alpha, beta, r_min, depth, n_real, n_steps, n_corr, period = static
    tree = StructuredTree(r_root, *k, alpha=alpha, beta=beta, r_min=r_min)
    n_harm = n_steps // 2 + 1
    js = fit_harmonics(n_steps, n_corr)
    omega = harmonic_frequencies(n_harm, period, convention)[jnp.asarray(js)]
    z = input_impedance(tree, omega, convention=convention, max_depth=TreeDepth(*depth))
    y = jnp.ones((z.shape[0], n_harm), dtype=z.dtype).at[:, jnp.asarray(js)].set(1.0 / z)

    def one(yi, ai):
        d, c = fit_residues(yi, ai, n_steps, n_real=n_real)
        return d, c, harmonic_correction(yi, d, c, ai, n_steps, n_corr)

    return jax.vmap(one)(y, poles)


def make_plan(
    cm: CaseModel,
    *,
    definition: BPADefinition | None = None,
    outlet_mode: OutletMode = "interpolate",
) -> TreatmentPlan:
    """Precompute a [`TreatmentPlan`][cte_jax.treatment.bpa.TreatmentPlan] for a case (host).

    Arguments:
        cm: The untreated scenario, normally case d
            (`cte_jax.cteph_d()` or
            [`scenario`][cte_jax.case_model.scenario]`("d", …)`), with the fast
            (pole–residue) tree outlet.
        definition: What a full treatment does (default: the paper's).
        outlet_mode: `"interpolate"` (precomputed treated/untreated fits) or
            `"recompute"` (trees refitted inside the batch); see the module docstring.

    Returns:
        The plan.

    Raises:
        ValueError: for a case without lesions, an outlet other than
            [`TreePoles`][cte_jax.outlets.TreePoles], or an unknown outlet mode.
    """
    definition = definition or BPADefinition()
    if outlet_mode not in ("interpolate", "recompute"):
        raise ValueError(f"unknown outlet_mode {outlet_mode!r}; use 'interpolate' or 'recompute'")
    case, m = cm.case, cm.model
    if not case.lesions:
        raise ValueError("the case has no lesions to treat")
    if not isinstance(m.outlet, TreePoles):
        raise ValueError(
            f"virtual BPA needs the fast structured-tree outlet (TreePoles), got "
            f"{type(m.outlet).__name__}; build the case with outlet_kind='fast'"
        )
    ring_lesion = tuple(int(i) for i in m.rings.index) if m.rings is not None else ()
    web_lesion = tuple(int(i) for i in m.webs.index) if m.webs is not None else ()
    sev0 = np.asarray(m.rings.severity) if m.rings is not None else np.zeros(0)
    sev1 = np.minimum(sev0, definition.ring_severity)
    k0 = np.asarray(m.webs.k_perm) if m.webs is not None else np.zeros(0)
    k1w = np.maximum(k0, definition.web_k_perm)
    below = _below_matrix(cm)
    r_d = np.asarray(m.network.radius, dtype=float)
    r_base = np.asarray(case.base_network.radius, dtype=float)[np.asarray(case.base_of)]
    restored = below.max(axis=0) > 0
    r1 = np.where(restored, definition.radius_factor * r_base, r_d)
    terms = tuple(int(t) for t in m.network.terminals)
    slots = tuple(j for j, t in enumerate(terms) if restored[t])
    tr = case.trees
    static = _tree_static(cm, float(max(r_d[list(terms)].max(), r1[list(terms)].max())))
    out = m.outlet
    tree_k = tuple(jnp.asarray(np.asarray(x, dtype=float)[list(slots)])
                   for x in (tr.k1, tr.k2, tr.k3, tr.z_trm))  # fmt: skip
    direct1, res1, corr1 = out.direct, out.residues, out.correction
    if slots:
        sl = jnp.asarray(slots)
        poles = out.poles[sl]
        conv = m.convention
        d0, c0, g0 = _refit(jnp.asarray(r_d[list(terms)])[sl], tree_k, poles, static, conv)
        d1, c1, g1 = _refit(jnp.asarray(r1[list(terms)])[sl], tree_k, poles, static, conv)
        # σ = 1 fit as "case d + (refit at r1 − refit at r_d)": at w = 0 it is case d exactly.
        direct1 = out.direct.at[sl].add(d1 - d0)
        res1 = out.residues.at[sl].add(c1 - c0)
        corr1 = out.correction.at[sl].add(g1 - g0)
    return TreatmentPlan(
        model=m,
        severity0=jnp.asarray(sev0), severity1=jnp.asarray(sev1),
        log_k0=jnp.log(jnp.asarray(k0)), log_k1=jnp.log(jnp.asarray(k1w)),
        below=jnp.asarray(below), radius1=jnp.asarray(r1),
        k1=jnp.asarray(case.k1, dtype=float), k2=jnp.asarray(case.k2, dtype=float),
        k3=jnp.asarray(case.k3, dtype=float),
        direct1=direct1, residues1=res1, correction1=corr1, tree_k=tree_k,
        ring_lesion=ring_lesion, web_lesion=web_lesion, terminals=terms, tree_slots=slots,
        outlet_mode=outlet_mode, tree_static=static,
    )  # fmt: skip


def restoration(plan: TreatmentPlan, w: Float[ArrayLike, " n"]) -> Float[Array, " V"]:
    """Restoration σ_v = 1 − Π_{i: v below i} (1 − w_i) of every case vessel, in [0, 1]."""
    w = jnp.asarray(w, dtype=float)
    return 1.0 - jnp.prod(1.0 - w[:, None] * plan.below, axis=0)


def treated_model(plan: TreatmentPlan, w: Float[ArrayLike, " n"]) -> Model:
    """The model after treatment `w` (pure JAX: jit, vmap and grad in w).

    Arguments:
        plan: From [`make_plan`][cte_jax.treatment.bpa.make_plan].
        w: Treatment weights in [0, 1], one per lesion (lesion-list order), [n].

    Returns:
        The treated [`Model`][cte_jax.Model] (same static structure as `plan.model`).
    """
    m = plan.model
    w = jnp.asarray(w, dtype=float)
    sigma = restoration(plan, w)
    r_d = m.network.radius
    r = r_d + sigma * (plan.radius1 - r_d)
    e_new = wall_stiffness(r, plan.k1, plan.k2, plan.k3)
    e_old = wall_stiffness(r_d, plan.k1, plan.k2, plan.k3)
    m = eqx.tree_at(lambda x: (x.network.radius, x.ehr), m, (r, m.ehr + (e_new - e_old)))
    if plan.ring_lesion:
        wr = w[jnp.asarray(plan.ring_lesion)]
        sev = plan.severity0 + wr * (plan.severity1 - plan.severity0)
        ls0 = plan.model.rings.length
        # L_s ∝ severity ("A_s and L_s from 90 % to 50 %"); a zero severity keeps its length.
        ratio = jnp.where(plan.severity0 > 0, sev / jnp.where(plan.severity0 > 0, plan.severity0, 1.0), 1.0)
        m = with_lesion_values(m, severity=sev, ring_length=ls0 * ratio)
    if plan.web_lesion:
        ww = w[jnp.asarray(plan.web_lesion)]
        m = with_lesion_values(m, k_perm=jnp.exp(plan.log_k0 + ww * (plan.log_k1 - plan.log_k0)))
    if plan.tree_slots:
        out = m.outlet
        sl = jnp.asarray(plan.tree_slots)
        s_t = sigma[jnp.asarray(plan.terminals)][sl]
        if plan.outlet_mode == "interpolate":
            d = out.direct.at[sl].add(s_t * (plan.direct1[sl] - out.direct[sl]))
            c = out.residues.at[sl].add(s_t[:, None] * (plan.residues1[sl] - out.residues[sl]))
            g = out.correction.at[sl].add(
                s_t[:, None] * (plan.correction1[sl] - out.correction[sl])
            )
        else:
            poles = out.poles[sl]
            term = jnp.asarray(plan.terminals)
            r0_t, r_t = r_d[term][sl], r[term][sl]
            d1, c1, g1 = _refit(r_t, plan.tree_k, poles, plan.tree_static, m.convention)
            d0, c0, g0 = _refit(r0_t, plan.tree_k, poles, plan.tree_static, m.convention)
            d = out.direct.at[sl].add(d1 - d0)
            c = out.residues.at[sl].add(c1 - c0)
            g = out.correction.at[sl].add(g1 - g0)
        m = eqx.tree_at(lambda x: (x.outlet.direct, x.outlet.residues, x.outlet.correction),
                        m, (d, c, g))  # fmt: skip
    return m


# ----------------------------------------------------------------------------------
# Perfusion baseline


class PerfusionBaseline(eqx.Module):
    """The normotensive perfusion the KL divergence compares with (computed once, host).

    Attributes:
        counts: Tissue points per terminal region n_k, [K] (case terminal order).
        grid: PDF grid (fraction of cardiac output), [G].
        pdf: Normotensive perfusion PDF on `grid`, [G].
    """

    counts: Float[Array, " K"]
    grid: Float[Array, " G"]
    pdf: Float[Array, " G"]


def perfusion_baseline(
    assignment: Any, fractions: Float[ArrayLike, " K"], grid: Float[ArrayLike, " G"] | None = None
) -> PerfusionBaseline:
    """A [`PerfusionBaseline`][cte_jax.treatment.bpa.PerfusionBaseline] from a tissue assignment and baseline flows.

    Arguments:
        assignment: A [`TissueAssignment`][cte_jax.analysis.perfusion.TissueAssignment]
            of the terminals (network terminal order).
        fractions: Normotensive terminal flow fractions of cardiac output, [K].
        grid: PDF grid (default [`pdf_grid`][cte_jax.analysis.perfusion.pdf_grid]()).

    Returns:
        The baseline.

    Raises:
        ValueError: if the sizes differ.
    """
    from ..analysis.perfusion import TissueAssignment, pdf_grid, perfusion_pdf

    f = jnp.asarray(fractions, dtype=float)
    counts = jnp.asarray(assignment.counts, dtype=float)
    if f.shape != counts.shape:
        raise ValueError(f"{f.shape[0]} baseline fractions for {counts.shape[0]} tissue regions")
    g = pdf_grid() if grid is None else jnp.asarray(grid, dtype=float)
    a = TissueAssignment(index=jnp.zeros(0, jnp.int32), counts=counts, distance=jnp.zeros(0))
    return PerfusionBaseline(counts=counts, grid=g, pdf=perfusion_pdf(f, a, g))


def normotensive_baseline(
    cm: CaseModel,
    lungs: Float[ArrayLike, "N 3"],
    *,
    base_network: Any = None,
    settings: SolverSettings | None = None,
    outlet_kind: str = "fast",
) -> tuple[PerfusionBaseline, Solution]:
    """Simulate the normotensive scenario of `cm`'s base network and make the KL baseline.

    Arguments:
        cm: The case (its base network, inflow, convention and outlet steps are used).
        lungs: Tissue points (cm), [N, 3].
        base_network: The base network with 3D end points (default
            `cm.case.base_network`, which must carry them).
        settings: Solver settings of the normotensive run (default: the convergence
            loop at the case's steps per period).
        outlet_kind: Tree outlet of the normotensive run.

    Returns:
        (baseline, normotensive solution).

    Raises:
        ValueError: if the network has no 3D end points.
    """
    from ..analysis.perfusion import assign_tissue, terminal_end_points
    from ..case_model import case_model
    from ..scenarios import build_case

    base = cm.case.base_network if base_network is None else base_network
    steps = int(cm.model.outlet.n_steps)
    settings = settings or SolverSettings(steps_per_period=steps)
    normo = case_model(build_case(base, "normotensive"), inflow=cm.model.inflow,
                       steps_per_period=steps, convention=cm.model.convention,
                       outlet_kind=outlet_kind)  # fmt: skip
    sol = jax.jit(lambda mm: simulate(mm, settings=settings))(normo.model)
    q = np.asarray(sol.q_mean)[2, list(normo.model.network.terminals)]
    assignment = assign_tissue(np.asarray(lungs, dtype=float), terminal_end_points(base))
    # The case network's terminals are the base terminals in the same order.
    return perfusion_baseline(assignment, q / q.sum()), sol


# ----------------------------------------------------------------------------------
# Metrics


def pre_treatment_state(plan: TreatmentPlan, settings: SolverSettings) -> Solution:
    """Simulate the untreated case (w = 0) to its periodic state, for warm starts.

    Arguments:
        plan: The plan.
        settings: Settings of the pre-treatment run (normally the convergence loop).

    Returns:
        The case-(d) [`Solution`][cte_jax.Solution]; its `final_state` is the warm start.
    """
    return jax.jit(lambda m: simulate(m, settings=settings))(plan.model)


def solution_metrics(
    plan: TreatmentPlan,
    model: Model,
    sol: Solution,
    *,
    perfusion: PerfusionBaseline | None = None,
) -> dict[str, Array]:
    """The treatment metrics of a simulated (treated) model; see [`treatment_metrics`][cte_jax.treatment.bpa.treatment_metrics]."""
    from ..analysis.perfusion import TissueAssignment, kl_divergence, perfusion_pdf
    from ..analysis.wia import reflection_index
    from ..units import MMHG

    m = model
    topo = m.network.topology
    root = topo.root
    d = topo.daughters[root]
    p = sol.p_mmhg()[:, 1, root]
    out: dict[str, Array] = {"mpap": jnp.mean(p), "p_sys": jnp.max(p), "p_dia": jnp.min(p)}
    offset = m.convention.pressure_offset_mmhg * MMHG
    for name, v in (("r_mpa", root), ("r_lpa", d[0] if d else None),
                    ("r_rpa", d[1] if len(d) > 1 else None)):  # fmt: skip
        if v is None:
            continue
        out[name] = reflection_index(
            sol.p[:, 1, v], sol.q[:, 1, v], sol.area[:, 1, v], m.network.area0[v], m.ehr[v],
            convention=m.convention, rho=m.rho, p_offset=offset,
        )
    if perfusion is not None:
        qt = sol.q_mean[2, jnp.asarray(plan.terminals)]
        a = TissueAssignment(index=jnp.zeros(0, jnp.int32), counts=perfusion.counts,
                             distance=jnp.zeros(0))  # fmt: skip
        pdf = perfusion_pdf(qt / jnp.sum(qt), a, perfusion.grid)
        out["kl"] = kl_divergence(perfusion.pdf, pdf, perfusion.grid)
    out["ffr"] = lesion_ffr(m, sol)  # sorted by lesion index = lesion-list order
    if d:
        out["split_lpa"] = sol.q_mean[1, d[0]] / sol.q_mean[1, root]
    out["status"] = sol.status.astype(jnp.int32)
    out["converged"] = jnp.asarray(sol.converged, dtype=bool)
    out["periods"] = sol.periods.astype(jnp.int32)
    return out


def treatment_metrics(
    plan: TreatmentPlan,
    w: Float[ArrayLike, " n"],
    settings: SolverSettings,
    *,
    initial: SolverState | None = None,
    perfusion: PerfusionBaseline | None = None,
) -> dict[str, Array]:
    """Metrics of one treatment (pure; jit/vmap/grad). See the module docstring.

    [`solution_metrics`][cte_jax.treatment.bpa.solution_metrics] of
    [`treatment_solution`][cte_jax.treatment.bpa.treatment_solution]: the model and
    solution behind the metrics are those a caller gets from `treatment_solution` with
    the same arguments.

    Arguments:
        plan: From [`make_plan`][cte_jax.treatment.bpa.make_plan].
        w: Weights [n].
        settings: Solver settings.
        initial: Warm start (e.g. `pre_treatment_state(...).final_state`), or None for
            a run from rest.
        perfusion: KL baseline, or None (no `kl` output).

    Returns:
        `mpap`, `p_sys`, `p_dia` (mmHg, MPA mid-point), `r_mpa`, `r_lpa`, `r_rpa` (–,
        eq. 27 in the model's convention), `kl` (nats, D(normotensive ‖ treated), with
        `perfusion`), `ffr` [n] (eq. 14, lesion-list order), `split_lpa` (LPA / MPA
        mean flow), `status` (int, 0 = OK), `converged` (bool), `periods` (int).
    """
    m, sol = treatment_solution(plan, w, settings, initial=initial)
    return solution_metrics(plan, m, sol, perfusion=perfusion)


def treatment_solution(
    plan: TreatmentPlan,
    w: Float[ArrayLike, " n"],
    settings: SolverSettings,
    *,
    initial: SolverState | None = None,
) -> tuple[Model, Solution]:
    """The treated model of `w` and its simulation: the one computation of a treatment.

    [`treatment_metrics`][cte_jax.treatment.bpa.treatment_metrics] (hence every member
    of [`make_batch_metrics`][cte_jax.treatment.bpa.make_batch_metrics] and the search)
    and the figure run of `cte-jax bpa` both call this, so a treatment drawn is the
    treatment ranked. It is [`treated_model`][cte_jax.treatment.bpa.treated_model],
    then, for a warm start, [`rescale_state`][cte_jax.treatment.bpa.rescale_state] of
    `initial` to the treated model, then [`simulate`][cte_jax.simulate]. Warm-starting
    the treated model from the untreated state *without* the rescaling starts every
    restored vessel at A/A0 ≈ 0.44 and breaks the first steps (NON_FINITE or
    NEWTON_RESIDUAL on the built-in network; issue 20).

    Pure JAX: jit, vmap and grad in w.

    Arguments:
        plan: From [`make_plan`][cte_jax.treatment.bpa.make_plan].
        w: Treatment weights in [0, 1], one per lesion (lesion-list order), [n].
        settings: Solver settings.
        initial: Warm start, the *untreated* model's state (e.g.
            `pre_treatment_state(...).final_state`; rescaled here), or None for a run
            from rest.

    Returns:
        (treated model, its [`Solution`][cte_jax.Solution]); check
        `solution.status` (0 = OK) before using the solution as a result.
    """
    m = treated_model(plan, w)
    if initial is not None:
        # The state is the untreated model's: widen A with the restored A0 (see rescale_state).
        initial = rescale_state(plan, m, initial)
    return m, simulate(m, settings=settings, initial=initial)


def rescale_state(plan: TreatmentPlan, model: Model, state: SolverState) -> SolverState:
    """A pre-treatment state adapted to a treated model: A scaled by A0_new / A0_old.

    Keeps A/A0 (hence the elastic pressure, eq. 4, up to the change in Eh/r0) of every
    grid point of a restored vessel; starting the wider vessel at its old area would
    be a large pressure jump (A/A0 ≈ 0.44 at 0.6 → 0.9), enough to break the first
    steps. The flow and the outlet and junction states are kept.
    """
    nv = jnp.asarray(plan.model.network.topology.node_vessel)
    ratio = (model.network.radius / plan.model.network.radius) ** 2
    return eqx.tree_at(lambda s: s.area, state, state.area * ratio[nv])


def make_batch_metrics(
    plan: TreatmentPlan,
    settings: SolverSettings,
    *,
    initial: SolverState | None = None,
    perfusion: PerfusionBaseline | None = None,
) -> Callable[[Float[Array, "B n"]], dict[str, Array]]:
    """The member-wise batched metric function `w[B, n] -> {name: [B, ...]}`.

    `jax.vmap` of [`treatment_metrics`][cte_jax.treatment.bpa.treatment_metrics] with
    the plan, settings, warm start and baseline closed over (shared by every member).
    Not jitted itself: [`run_search`][cte_jax.treatment.search.run_search] compiles it
    once per chunk shape; call `jax.jit(fn)` to use it directly. A member that fails
    (CFL, non-finite, Newton residual) reports its status and frozen, finite values;
    the others are unaffected.

    Arguments:
        plan: The plan.
        settings: Solver settings (e.g. the convergence loop with a small `max_periods`
            when warm-started, or `fixed_periods`).
        initial: Warm start shared by all members, or None.
        perfusion: KL baseline, or None.

    Returns:
        The function.
    """

    def fn(w: Float[Array, "B n"]) -> dict[str, Array]:
        return jax.vmap(
            lambda wi: treatment_metrics(plan, wi, settings, initial=initial, perfusion=perfusion)
        )(w)

    return fn


__all__ = [
    "BPADefinition",
    "PerfusionBaseline",
    "TreatmentPlan",
    "make_batch_metrics",
    "make_plan",
    "normotensive_baseline",
    "perfusion_baseline",
    "pre_treatment_state",
    "rescale_state",
    "restoration",
    "solution_metrics",
    "treated_model",
    "treatment_metrics",
    "treatment_solution",
]
