r"""Network solver: Richtmyer two-step Lax–Wendroff to periodic steady state.

[`simulate`][cte_jax.simulate] is the one pure entry point (DESIGN.md §3–4): it
takes a [`Model`][cte_jax.Model] and static [`SolverSettings`][cte_jax.SolverSettings]
and returns a [`Solution`][cte_jax.Solution] pytree with the last period's
waveforms, means, the number of periods, a convergence flag, a
[`Status`][cte_jax.Status] code and statistics. It is jittable, vmappable and
differentiable (reverse mode with `fixed_periods`).

Scheme (eqs. 3–8) on all vessels at once in one packed array (the layout of
`network.topology`): unknowns U = (A, q), flux R = (q, q²/A + B(A)) with
B = (4/(9ρ))(Eh/r0)(A^{3/2}/√A0 − A0), source S = (0, −(f_v + f_b√A) q/A).

- half step at i+½: U_h = (U_i + U_{i+1})/2 − (Δt/2h)(R_{i+1} − R_i) + (Δt/4)(S_i + S_{i+1});
- full step at interior points: U^{n+1}_i = U_i − (Δt/h)(R_{h,i+½} − R_{h,i−½})
  + (Δt/2)(S_{h,i+½} + S_{h,i−½}).

Boundaries: prescribed inflow at the root inlet (ghost half-point flux chosen so
that the two half-point flows average to the boundary flows); junctions by Newton
([`cte_jax.junctions`][cte_jax.junctions]); outlets by the outgoing characteristic
coupled to q^{n+1} = a p^{n+1} + b of the outlet (scalar Newton for A).

Time: nested `lax.scan`: periods → checkpointed blocks → samples → steps. Without
`fixed_periods` the periods run in a `lax.while_loop` with the reference's
convergence test: after each period the sum over the samples of the squared change
of the root-inlet pressure (mmHg²) is compared with `tol_mmhg2`; once below (or at
`max_periods`) one more period is run and reported.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .junctions import RingLoss, WebLoss, _root, solve_junctions
from .lesions import G_WEB, check_lesions, ring_coefficients
from .model import Model
from .network import Topology
from .units import MMHG


class Status(enum.IntEnum):
    """Run-time outcome of a simulation (first failure wins; the state is frozen)."""

    OK = 0
    CFL_VIOLATED = 1
    NON_FINITE = 2
    NEGATIVE_AREA = 3
    NEWTON_RESIDUAL = 4


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Static solver configuration (hashable; changing it recompiles).

    Attributes:
        steps_per_period: Time steps per period; dt = T/steps_per_period (reference
            16384).
        samples_per_period: Output samples per period (reference 1024); must divide
            `steps_per_period`.
        max_periods: Cap of the convergence loop (reference 20; one more period is run
            after it).
        fixed_periods: If set, run exactly this many periods with `lax.scan`
            (reverse-mode differentiable); the convergence flag then reports the test
            between the last two periods.
        tol_mmhg2: Convergence threshold on Σ_samples (Δp_inlet)² (mmHg²).
        junction_iters: Newton iterations per junction per step.
        lesion_iters: Newton iterations per lesion junction (ring bifurcation, web
            joint) per step.
        outlet_iters: Newton iterations per outlet per step.
        newton_rtol: A junction/outlet residual above this (relative to the flow
            scale max|q_in|) sets `Status.NEWTON_RESIDUAL`.
        cfl_max: Largest admissible Courant number (|u| + c)Δt/h.
        block_samples: Samples per checkpointed block (must divide
            samples_per_period).
        checkpoint: Rematerialisation for reverse mode. `True` (two-level): blocks
            and samples are checkpointed, the tape holds block boundaries plus one
            block's sample boundaries and one sample's steps (least memory; the
            backward sweep recomputes each period twice). `"samples"`: only samples
            are checkpointed, the tape holds every sample boundary of the run
            (memory ∝ periods × samples_per_period × step state — the outlet's
            block state and block sums are not part of it; one recomputation
            fewer). `False`: nothing (every step's residuals are stored).
        newton_gradient: How reverse and forward mode differentiate the per-step
            Newton solves (junctions, lesion junctions, outlets). `"implicit"`: by
            the implicit function theorem at the computed root (one residual
            evaluation in the reverse sweep instead of every iteration and
            line-search trial; see
            [`solve_junctions`][cte_jax.junctions.solve_junctions]); exact for the
            converged root, and within the Newton residual of the unrolled
            derivative. `"unrolled"`: differentiate the fixed iterations as
            written. Forward values are identical up to `lesion_stop_rtol`.
        lesion_stop_rtol: With `newton_gradient="implicit"`, a lesion junction
            group stops iterating (after at least one of its `lesion_iters`
            iterations) once every junction's flow residual is below this times
            its flow scale; 0 always runs `lesion_iters` iterations.
        progress: Optional host callback `f(period, sse_mmhg2)` called after each
            period (via `jax.debug.callback`; for progress bars, not under vmap).
        anderson: Depth m of Anderson mixing of the period map in the convergence
            loop (0: off; ignored with `fixed_periods`). The state at each period
            boundary is replaced by the combination of the last m + 1 period maps
            whose inlet-pressure change is smallest in the least-squares sense
            (`_anderson_mix`); the period after the convergence test first passes
            is a plain one, so the reported period is an ordinary run of the model.
            Memory: 2(m + 1) copies of the state. 2 reaches the periodic state in
            about half the periods (benchmarks/README.md).
    """

    steps_per_period: int = 16384
    samples_per_period: int = 1024
    max_periods: int = 20
    fixed_periods: int | None = None
    tol_mmhg2: float = 1e-3
    junction_iters: int = 3
    lesion_iters: int = 6
    outlet_iters: int = 3
    newton_rtol: float = 1e-8
    cfl_max: float = 1.0
    block_samples: int = 32
    checkpoint: bool | str = True
    newton_gradient: str = "implicit"
    lesion_stop_rtol: float = 1e-12
    progress: Callable[[int, float], None] | None = None
    anderson: int = 0

    def __post_init__(self):
        if self.steps_per_period < 2:
            raise ValueError(f"steps_per_period must be ≥ 2, got {self.steps_per_period}")
        if self.samples_per_period < 1 or self.steps_per_period % self.samples_per_period:
            raise ValueError(
                f"samples_per_period ({self.samples_per_period}) must divide "
                f"steps_per_period ({self.steps_per_period})"
            )
        if self.samples_per_period % self.block_samples:
            raise ValueError(
                f"block_samples ({self.block_samples}) must divide samples_per_period "
                f"({self.samples_per_period})"
            )
        if self.max_periods < 1:
            raise ValueError("max_periods must be ≥ 1")
        if self.checkpoint not in (True, False, "samples"):
            raise ValueError(
                f"checkpoint must be True, False or 'samples', got {self.checkpoint!r}"
            )
        if self.newton_gradient not in ("implicit", "unrolled"):
            raise ValueError(
                "newton_gradient must be 'implicit' or 'unrolled', got "
                f"{self.newton_gradient!r}"
            )
        if not self.lesion_stop_rtol >= 0.0:
            raise ValueError(f"lesion_stop_rtol must be ≥ 0, got {self.lesion_stop_rtol}")
        if not 0 <= self.anderson <= 8:
            raise ValueError(f"anderson (mixing depth) must be 0 … 8, got {self.anderson}")
        if self.fixed_periods is not None and self.fixed_periods < 1:
            raise ValueError("fixed_periods must be ≥ 1")
        if self.junction_iters < 1 or self.outlet_iters < 1 or self.lesion_iters < 1:
            raise ValueError("junction_iters, lesion_iters and outlet_iters must be ≥ 1")

    def replace(self, **changes) -> SolverSettings:
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def steps_per_sample(self) -> int:
        """Time steps between output samples."""
        return self.steps_per_period // self.samples_per_period


class Stats(eqx.Module):
    """Run statistics (all arrays, so a batch carries one value per member).

    Attributes:
        max_junction_residual: Largest junction flow residual (ml/s) over the run.
        max_outlet_residual: Largest outlet characteristic residual (relative to A0).
        max_cfl: Largest Courant number (|u| + c)Δt/h at the end of a sample.
        last_sse_mmhg2: Convergence measure between the last two periods (mmHg²).
        steps: Number of time steps taken.
        failed_step: Step at which the status became non-OK (−1 if never).
    """

    max_junction_residual: Float[Array, ""]
    max_outlet_residual: Float[Array, ""]
    max_cfl: Float[Array, ""]
    last_sse_mmhg2: Float[Array, ""]
    steps: Int[Array, ""]
    failed_step: Int[Array, ""]


class SolverState(eqx.Module):
    """Solver state at a period boundary: the warm start of [`simulate`][cte_jax.simulate].

    Returned as `Solution.final_state` (the state after the last simulated period) and
    accepted as `simulate(..., initial=...)`, which then continues from it instead of
    the rest state (A = A0, q = 0). All leaves are arrays with shapes fixed by the
    network, the outlet, the lesion sites and the settings, so a state can be passed
    through `jit`, batched with `vmap` (one state per member) and differentiated
    through (the integer `step` aside).

    Attributes:
        q: Flow at every grid point (ml/s), packed layout, shape [N].
        area: Area at every grid point (cm²), shape [N].
        outlet: The outlet's step state (e.g. the pole states of
            [`TreePoles`][cte_jax.outlets.TreePoles]).
        outlet_block: The outlet's block state (e.g. the pressure history of
            [`TreeConvolution`][cte_jax.outlets.TreeConvolution]).
        junction_p: Junction pressures P^{n+1} (elastic, dyn/cm²) per junction group
            (the next step's Newton guess).
        junction_ph: Junction pressures P^{n+½} per group.
        junction_q: Parent flows (Q, Q½) of lesion junctions per group, [2, J] each.
        step: Time level n (a multiple of steps_per_period: the state is at a period
            boundary, so the inflow phase, the outlet's phase and its warm-up flag carry
            on consistently).
        p_inlet_mmhg: Root-inlet pressure samples of the last period (mmHg, without
            the print offset), shape [samples_per_period]: the continued run's first
            period is compared with it in the convergence test.
        layout: Static signature of the packed layout (grid size, junction groups,
            lesion sites) the state belongs to.
    """

    q: Float[Array, " N"]
    area: Float[Array, " N"]
    outlet: Any
    outlet_block: Any
    junction_p: tuple[Array, ...]
    junction_ph: tuple[Array, ...]
    junction_q: tuple[Array, ...]
    step: Int[Array, ""]
    p_inlet_mmhg: Float[Array, " S"]
    layout: tuple[Any, ...] = eqx.field(static=True, default=())


class Solution(eqx.Module):
    """Result of [`simulate`][cte_jax.simulate] (cgs units).

    Attributes:
        t: Sample times of the reported (last) period (s), shape [S]; sample k is the
            state after (k+1)·steps_per_sample steps of that period.
        p: Pressure p0 + p_elastic (dyn/cm²), shape [S, 3, V]; axis 1 is (inlet,
            midpoint = grid point N//2, outlet); without the convention's print offset.
        q: Flow (ml/s), shape [S, 3, V].
        area: Area (cm²), shape [S, 3, V].
        p_mean, q_mean, area_mean: Means over the samples, shape [3, V].
        periods: Periods simulated (including the reported one).
        converged: The convergence test passed.
        status: A [`Status`][cte_jax.Status] code (int).
        stats: [`Stats`][cte_jax.Stats].
        final_state: [`SolverState`][cte_jax.solver.SolverState] after the last period (pass it
            as `simulate(..., initial=...)` to continue the run).
        pressure_offset_mmhg: Print offset of the convention (static).
    """

    t: Float[Array, " S"]
    p: Float[Array, "S 3 V"]
    q: Float[Array, "S 3 V"]
    area: Float[Array, "S 3 V"]
    p_mean: Float[Array, "3 V"]
    q_mean: Float[Array, "3 V"]
    area_mean: Float[Array, "3 V"]
    periods: Int[Array, ""]
    converged: Array
    status: Int[Array, ""]
    stats: Stats
    final_state: SolverState
    pressure_offset_mmhg: float = eqx.field(static=True, default=0.0)

    def p_mmhg(self) -> Float[Array, "S 3 V"]:
        """Reported pressure in mmHg, including the convention's print offset."""
        return self.p / MMHG + self.pressure_offset_mmhg

    def p_mean_mmhg(self) -> Float[Array, "3 V"]:
        """Mean reported pressure in mmHg, including the print offset."""
        return self.p_mean / MMHG + self.pressure_offset_mmhg

    @property
    def ok(self) -> Array:
        """True where the status is `Status.OK`."""
        return self.status == Status.OK


# ----------------------------------------------------------------------------------
# Static layout


@dataclasses.dataclass(frozen=True)
class _Group:
    nodes: np.ndarray  # [J, B] packed node of each branch end
    halves: np.ndarray  # [J, B] adjacent half point = pair (i, i+1) by its left node i
    vessels: np.ndarray  # [J, B]
    sign: np.ndarray  # [B]
    kind: str = "plain"  # "plain", "ring" (row k = ring lesion k) or "web" (row k = web k)


@dataclasses.dataclass(frozen=True)
class _Layout:
    n_nodes: int
    node_vessel: np.ndarray
    first: np.ndarray
    last: np.ndarray
    mid: np.ndarray
    root: int
    terminals: np.ndarray
    groups: tuple[_Group, ...]
    rings: tuple[int, ...] = ()
    webs: tuple[int, ...] = ()


@functools.lru_cache(maxsize=64)
def _layout(topo: Topology, rings: tuple[int, ...] = (), webs: tuple[int, ...] = ()) -> _Layout:
    """Static layout; `rings`/`webs` are the lesion vessels (own junction groups, lesion order)."""
    n_int = np.asarray(topo.n_intervals, dtype=np.int64)
    off = np.asarray(topo.offsets, dtype=np.int64)
    first = off
    last = off + n_int
    nv = np.asarray(topo.node_vessel, dtype=np.int64)
    n_nodes = topo.n_nodes
    groups = []
    lesion_sites = set(rings) | set(webs)
    kinds = [(deg, "plain", None) for deg in (1, 2, 3)]
    kinds += [(2, "ring", rings), (1, "web", webs)]
    for deg, kind, sites in kinds:
        if sites is None:
            js = tuple(j for j in topo.junctions_of_degree(deg) if j[0] not in lesion_sites)
        else:
            js = tuple((v, topo.daughters[v]) for v in sites)
            if any(len(ds) != deg for _, ds in js):
                raise ValueError(f"{kind} lesion vessels {sites} need junctions with {deg} daughters")
        if not js:
            continue
        nodes, halves, vessels = [], [], []
        for parent, ds in js:
            row_n = [last[parent]] + [first[d] for d in ds]
            # Half point of the pair (i, i+1) = index i (the solver's pair layout).
            row_h = [last[parent] - 1] + [first[d] for d in ds]
            nodes.append(row_n)
            halves.append(row_h)
            vessels.append([parent, *ds])
        sign = np.array([1.0] + [-1.0] * deg)
        groups.append(
            _Group(np.asarray(nodes), np.asarray(halves), np.asarray(vessels), sign, kind)
        )
    # The full step computes every node from its neighbouring pairs; each vessel end
    # must then be set by a boundary condition (inlet, junction or outlet).
    covered = {int(first[topo.root])} | set(last[np.asarray(topo.terminals, dtype=np.int64)].tolist())
    for g in groups:
        covered |= set(g.nodes.ravel().tolist())
    missing = (set(first.tolist()) | set(last.tolist())) - covered
    if missing:
        raise AssertionError(f"vessel end nodes without a boundary condition: {sorted(missing)[:5]}")
    return _Layout(
        n_nodes=n_nodes,
        node_vessel=nv,
        first=first,
        last=last,
        mid=first + n_int // 2,
        root=topo.root,
        terminals=np.asarray(topo.terminals, dtype=np.int64),
        groups=tuple(groups),
        rings=tuple(rings),
        webs=tuple(webs),
    )


def _lesion_sites(model: Model) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(ring vessels, web vessels) of a model, in lesion order (static)."""
    rings = model.rings.vessel if model.rings is not None else ()
    webs = model.webs.vessel if model.webs is not None else ()
    return tuple(rings), tuple(webs)


# ----------------------------------------------------------------------------------
# Validity checks before tracing


def _is_concrete(tree: Any) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def initial_wave_speed(model: Model) -> Float[Array, " V"]:
    """Wave speed at rest c = √((2/3)(Eh/r0)/ρ) (cm/s) per vessel (A = A0, q = 0)."""
    return jnp.sqrt((2.0 / 3.0) * model.ehr / model.rho)


def check_model(model: Model, settings: SolverSettings) -> None:
    """Pre-trace validity checks (run by `simulate` when the model is concrete).

    Raises:
        ValueError: naming the offending vessel or value, for: non-positive or
            non-finite stiffness, an outlet not covering the terminals, a CFL number
            above `settings.cfl_max` at rest with the given dt, an outlet period not
            matching the inflow period, outlet parameter errors, a non-finite inflow.
    """
    topo = model.network.topology
    labels = topo.labels
    ehr = np.asarray(model.ehr, dtype=float)
    if ehr.shape != (topo.n_vessels,):
        raise ValueError(f"ehr has shape {ehr.shape}, expected ({topo.n_vessels},)")
    bad = np.flatnonzero(~np.isfinite(ehr) | (ehr <= 0))
    if bad.size:
        v = int(bad[0])
        raise ValueError(f"vessel {labels[v]}: wall stiffness Eh/r0 = {ehr[v]!r} must be positive")
    for name in ("friction_viscous", "friction_boundary"):
        f = np.asarray(getattr(model, name), dtype=float)
        if f.shape != (topo.n_vessels,) or np.any(~np.isfinite(f) | (f < 0)):
            raise ValueError(f"{name} must be a non-negative finite array of shape ({topo.n_vessels},)")
    q = np.asarray(model.inflow.samples, dtype=float)
    if not np.all(np.isfinite(q)):
        raise ValueError("the inflow has non-finite samples")
    if model.outlet.n_outlets != len(topo.terminals):
        raise ValueError(
            f"the outlet covers {model.outlet.n_outlets} terminals but the network has "
            f"{len(topo.terminals)}"
        )
    period = model.inflow.period
    dt = period / settings.steps_per_period
    h = np.asarray(model.grid_spacing(), dtype=float)
    c = np.asarray(initial_wave_speed(model))
    cfl = c * dt / h
    worst = int(np.argmax(cfl))
    if not cfl[worst] <= settings.cfl_max:
        raise ValueError(
            f"CFL condition violated in vessel {labels[worst]}: c·dt/h = {cfl[worst]:.3f} > "
            f"{settings.cfl_max} (c = {c[worst]:.1f} cm/s, dt = {dt:.3e} s, h = {h[worst]:.4f} cm); "
            f"increase steps_per_period (now {settings.steps_per_period})"
        )
    check_lesions(topo, model.rings, model.webs)
    term_labels = tuple(labels[t] for t in topo.terminals)
    model.outlet.check(
        steps_per_period=settings.steps_per_period, period=period, labels=term_labels
    )


# ----------------------------------------------------------------------------------
# Lesion losses (DESIGN.md §5)


def _lesion_loss(model: Model, kind: str, dt: float) -> RingLoss | WebLoss | None:
    """Per-junction loss data of a junction group (rows in lesion order)."""
    conv = model.convention
    factors = conv.lesion_factors
    if kind == "ring":
        r = model.rings
        a1, a2, a3 = ring_coefficients(
            r.severity, r.length, rho=model.rho, mu=model.mu, factors=factors
        )
        return RingLoss(a1, a2, a3, half_step=conv.lesion_half_step == "half_step")
    if kind == "web":
        w = model.webs
        lin = factors.linear * model.mu * w.length / w.k_perm
        quad = factors.quadratic * model.rho * w.length * G_WEB / jnp.sqrt(w.k_perm)
        return WebLoss(
            lin, quad, signed_square=factors.signed_square,
            half_step=conv.lesion_half_step == "half_step",
        )  # fmt: skip
    return None


# ----------------------------------------------------------------------------------
# The step: named stages, each a short pure function (issue 22 item 5).
#
# One time step n → n+1 is, in order,
#   1. `_richtmyer_half_step`: flux R and source S at the nodes, U at the half points
#      i+½ (n+½), and R, S there;
#   2. `_richtmyer_full_step`: U^{n+1} at every interior node;
#   3. `_inlet_update`: prescribed inflow at the root inlet;
#   4. `_junction_update`: flow conservation + pressure continuity (eqs. 9–10, with
#      the lesion losses of eqs. 11–13) at every junction, batched by kind;
#   5. `_outlet_update`: outgoing characteristic + q = a p + b of the outlet (RCR,
#      structured-tree convolution eq. 23 or its pole–residue form), then the
#      outlet's own state;
#   6. `_step_status` / `_advance_or_freeze`: finite, A > 0, Newton residuals; a
#      failed state stays frozen (`_check_cfl` runs once per sample).
# `_make_step` composes them; the loop-invariant coefficients are computed once per
# run (`_grid_coefficients`, `_outlet_ends`, `_junction_groups`). All units cgs:
# q ml/s, A cm², p dyn/cm², t s, x cm.


class _State(eqx.Module):
    q: Array
    a: Array
    outlet: Any
    outlet_block: Any
    jp: tuple[Array, ...]
    jph: tuple[Array, ...]
    jq: tuple[Array, ...]  # parent flows (n+1, n+½) of lesion junctions, [2, J] per group
    step: Array
    status: Array
    failed_step: Array
    max_jres: Array
    max_ores: Array
    max_cfl: Array


# -- pointwise physics --------------------------------------------------------------


def _flux_coefficients(a0: Array, ehr: Array, rho: float) -> tuple[Array, Array]:
    """(kb, kb0) of B(A) = kb·A^{3/2} − kb0, the pressure part of the momentum flux.

    B(A) = ∫ (A/ρ) ∂p/∂A dA with p of eq. 7 is (4/(9ρ))(Eh/r0)(A^{3/2}/√A0 − A0), so
    kb = (4/9)(Eh/r0)/(ρ√A0) (cm/s²) and kb0 = (4/9)(Eh/r0)A0/ρ (cm⁴/s², the unit
    of B and of q²/A). Loop invariants: computed once per run, since the step is
    bound by the divisions and square roots over all grid points.
    """
    k = (4.0 / 9.0) * ehr / rho
    return k / jnp.sqrt(a0), k * a0


def _elastic_pressure(a: Array, a0: Array, ehr: Array) -> Array:
    """p − p0 = (4/3)(Eh/r0)(√(A/A0) − 1) (eq. 7; dyn/cm² from A, A0 in cm², Eh/r0 in dyn/cm²)."""
    return (4.0 / 3.0) * ehr * (jnp.sqrt(a / a0) - 1.0)


def _wave_speed(a: Array, a0: Array, ehr: Array, rho: float) -> Array:
    """c = √((A/ρ) ∂p/∂A) = √((2/3)(Eh/r0)/ρ · √(A/A0)) (cm/s), from eq. 7 (cf. eq. 25)."""
    return jnp.sqrt((2.0 / 3.0) * ehr / rho * jnp.sqrt(a / a0))


def _friction_source(q: Array, a: Array, fv: Array, fb: Array) -> Array:
    """S = −(f_v + f_b √A) q/A (cm³/s², the right-hand side of eq. 4).

    f_v (cm²/s) and f_b (cm/s) split the boundary-layer friction 2πνR/δ of eq. 4
    into its A-independent and √A parts (`Model.friction_*`).
    """
    return -(fv + fb * jnp.sqrt(a)) * q / a


def _flux_and_source(
    q: Array, a: Array, kb: Array, kb0: Array, fv: Array, fb: Array
) -> tuple[Array, Array]:
    """Momentum flux R₂ = q²/A + B(A) (cm⁴/s²) and source S (eq. 4) at (q, A).

    The same quantities as `_flux_coefficients` and `_friction_source`, written with
    one division and one square root per point (u = q/A, √A shared).
    """
    sa = jnp.sqrt(a)
    u = q / a
    return q * u + (kb * a * sa - kb0), -(fv + fb * sa) * u


# -- loop-invariant coefficients ----------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Grid:
    """Loop-invariant coefficients on every node (`*n`) and every pair (i, i+1) (`*h`).

    Half points sit on every pair of consecutive nodes, including the pairs that
    straddle two vessels (`pair_ok` False, held at rest): the half and full steps are
    then contiguous slices, whose reverse-mode transposes are pads instead of the
    scatter-adds of index gathers. A pair's parameters are its left node's vessel's.
    """

    a0n: Array  # A0 per node (cm²)
    thn: Array  # θ = Δt/h per node (s/cm)
    kbn: Array  # flux coefficients per node (see `_flux_coefficients`)
    kb0n: Array
    fvn: Array  # friction per node
    fbn: Array
    kcn: Array  # c² = kc √A, kc = (2/3)(Eh/r0)/(ρ√A0) per node (the CFL check)
    a0h: Array  # the same per pair
    thh: Array
    kbh: Array
    kb0h: Array
    fvh: Array
    fbh: Array
    pair_ok: Array  # the pair lies inside one vessel
    thi: Array  # θ at the interior nodes 1 … N−2


def _grid_coefficients(model: Model, lay: _Layout, dt: float) -> _Grid:
    """Per-node and per-pair coefficients of the interior scheme (untapered vessels)."""
    rho = model.rho
    nv = jnp.asarray(lay.node_vessel)
    a0_v = model.network.area0
    th_v = dt / model.grid_spacing()
    ehr_v = model.ehr
    fv_v, fb_v = model.friction_viscous, model.friction_boundary
    a0n, ehrn, thn, fvn, fbn = (x[nv] for x in (a0_v, ehr_v, th_v, fv_v, fb_v))
    pv = jnp.asarray(lay.node_vessel[:-1])
    pair_ok = jnp.asarray(lay.node_vessel[:-1] == lay.node_vessel[1:])
    a0h, ehrh, thh, fvh, fbh = (x[pv] for x in (a0_v, ehr_v, th_v, fv_v, fb_v))
    kbn, kb0n = _flux_coefficients(a0n, ehrn, rho)
    kbh, kb0h = _flux_coefficients(a0h, ehrh, rho)
    kcn = (2.0 / 3.0) * ehrn / (rho * jnp.sqrt(a0n))
    return _Grid(
        a0n=a0n, thn=thn, kbn=kbn, kb0n=kb0n, fvn=fvn, fbn=fbn, kcn=kcn,
        a0h=a0h, thh=thh, kbh=kbh, kb0h=kb0h, fvh=fvh, fbh=fbh,
        pair_ok=pair_ok, thi=thn[1:-1],
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _OutletEnds:
    """Terminal vessels' last (`last`) and second-to-last (`prev`) nodes and parameters."""

    last: Array
    prev: Array
    a0: Array
    ehr: Array
    theta: Array
    fv: Array
    fb: Array


def _outlet_ends(model: Model, lay: _Layout, dt: float) -> _OutletEnds:
    """The terminal nodes and their vessels' A0, Eh/r0, θ = Δt/h and friction."""
    term = jnp.asarray(lay.terminals)
    t_last = jnp.asarray(lay.last[lay.terminals])
    th_v = dt / model.grid_spacing()
    a0t, ehrt, tht, fvt, fbt = (
        x[term]
        for x in (
            model.network.area0, model.ehr, th_v, model.friction_viscous,
            model.friction_boundary,
        )  # fmt: skip
    )
    return _OutletEnds(t_last, t_last - 1, a0t, ehrt, tht, fvt, fbt)


@dataclasses.dataclass(frozen=True)
class _JunctionGroup:
    """One batch of junctions of a kind (see `_Group`) with its branches' parameters."""

    nodes: Array  # [J, B] boundary node of each branch
    halves: Array  # [J, B] adjacent interior half point (pair index)
    sign: Array  # [B] +1 parent, −1 daughters
    a0: Array  # [J, B] per branch vessel
    ehr: Array
    theta: Array
    fv: Array
    fb: Array
    loss: RingLoss | WebLoss | None  # lesion loss (eqs. 11–13), None for a plain junction
    iters: int  # Newton iterations


def _junction_groups(
    model: Model, settings: SolverSettings, lay: _Layout, dt: float
) -> tuple[_JunctionGroup, ...]:
    """The layout's junction groups with their vessels' parameters and lesion losses."""
    th_v = dt / model.grid_spacing()
    groups = []
    for g in lay.groups:
        vs = jnp.asarray(g.vessels)
        groups.append(
            _JunctionGroup(
                nodes=jnp.asarray(g.nodes),
                halves=jnp.asarray(g.halves),
                sign=jnp.asarray(g.sign),
                a0=model.network.area0[vs],
                ehr=model.ehr[vs],
                theta=th_v[vs],
                fv=model.friction_viscous[vs],
                fb=model.friction_boundary[vs],
                loss=_lesion_loss(model, g.kind, dt),
                iters=settings.junction_iters if g.kind == "plain" else settings.lesion_iters,
            )
        )
    return tuple(groups)


# -- 1. and 2.: interior scheme (eqs. 3–4) ------------------------------------------


def _richtmyer_half_step(
    q: Array, a: Array, grid: _Grid, dt: float
) -> tuple[Array, Array, Array, Array]:
    """Richtmyer predictor at every pair: (q, A, R₂, S) at i+½, time n+½.

    Discretises eqs. 3–4, U_t + R_x = S with U = (A, q), R = (q, R₂):

        U_{i+½} = (U_i + U_{i+1})/2 − (θ/2)(R_{i+1} − R_i) + (Δt/4)(S_i + S_{i+1}),

    θ = Δt/h (s/cm). Pairs straddling two vessels are held at rest (A0, q = 0) so
    that their unused fluxes stay finite, also for reverse mode.
    """
    r2, s2 = _flux_and_source(q, a, grid.kbn, grid.kb0n, grid.fvn, grid.fbn)
    ah = 0.5 * (a[:-1] + a[1:]) - 0.5 * grid.thh * (q[1:] - q[:-1])
    qh = (0.5 * (q[:-1] + q[1:]) - 0.5 * grid.thh * (r2[1:] - r2[:-1])
          + 0.25 * dt * (s2[:-1] + s2[1:]))  # fmt: skip
    ah = jnp.where(grid.pair_ok, ah, grid.a0h)
    qh = jnp.where(grid.pair_ok, qh, 0.0)
    r2h, s2h = _flux_and_source(qh, ah, grid.kbh, grid.kb0h, grid.fvh, grid.fbh)
    return qh, ah, r2h, s2h


def _richtmyer_full_step(
    q: Array, a: Array, qh: Array, r2h: Array, s2h: Array, grid: _Grid, dt: float
) -> tuple[Array, Array]:
    """Lax–Wendroff corrector: (q, A) at n+1 on every node from its two half points.

        U^{n+1}_i = U_i − θ (R_{i+½} − R_{i−½}) + (Δt/2)(S_{i+½} + S_{i−½})

    (eqs. 3–4). The end nodes of the packed array, and every vessel end, are
    overwritten afterwards by the inlet, junction and outlet conditions; the end
    nodes are returned unchanged here.
    """
    a_int = a[1:-1] - grid.thi * (qh[1:] - qh[:-1])
    q_int = q[1:-1] - grid.thi * (r2h[1:] - r2h[:-1]) + 0.5 * dt * (s2h[1:] + s2h[:-1])
    an = jnp.concatenate([a[:1], a_int, a[-1:]])
    qn = jnp.concatenate([q[:1], q_int, q[-1:]])
    return qn, an


# -- 3. inflow ----------------------------------------------------------------------


def _inflow_at(n: Array, samples: Array, steps_per_period: int) -> Array:
    """Prescribed MPA inflow q_in(t_n) (ml/s): periodic linear interpolation of the samples.

    Exact integer index arithmetic: t_n = n·T/n_per, sample position t_n·K/T =
    n·K/n_per, so no rounding of t accumulates over many periods.
    """
    k_in = samples.shape[0]
    num = n * k_in
    i0 = num // steps_per_period
    w = (num - i0 * steps_per_period).astype(float) / steps_per_period
    i0 = jnp.mod(i0, k_in)
    return (1.0 - w) * samples[i0] + w * samples[jnp.mod(i0 + 1, k_in)]


def _inlet_update(
    qn: Array, an: Array, a: Array, qh: Array, q_in_old: Array, q_in_new: Array,
    node: int, theta: Array,
) -> tuple[Array, Array]:  # fmt: skip
    """Root inlet: q^{n+1} = q_in(t_{n+1}); A^{n+1} from eq. 3 with a ghost half flux.

    The ghost flux q_g at i = −½ is chosen so that the two half-point flows average
    to the boundary flows, (q_g + q_{½})/2 = (q_in^n + q_in^{n+1})/2; then
    A^{n+1} = A^n − θ (q_{½} − q_g) (θ = Δt/h of the root vessel, s/cm). `node` is
    the root's first node, which is also the index of its first pair.
    """
    q_ghost = q_in_new + q_in_old - qh[node]
    an = an.at[node].set(a[node] - theta * (qh[node] - q_ghost))
    qn = qn.at[node].set(q_in_new)
    return qn, an


# -- 4. junctions (eqs. 9–13) -------------------------------------------------------


def _dynamic_pressure(q: Array, a: Array, rho: float) -> Array:
    """½ρu² (dyn/cm²) at (q, A), u = q/A: the offset of total-pressure continuity."""
    u = q / a
    return 0.5 * rho * u * u


def _solve_junction_group(
    g: _JunctionGroup,
    q: Array,
    a: Array,
    half: tuple[Array, Array, Array, Array],
    guess: tuple[Array, Array, Array],
    *,
    rho: float,
    dt: float,
    total_pressure: bool,
    implicit: bool,
    stop_rtol: float,
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """One group's junctions by Newton ([`solve_junctions`][cte_jax.junctions.solve_junctions]).

    Flow conservation (eq. 10) and pressure continuity (eq. 9) — static pressure, or
    total pressure p + ½ρu² with ½ρu² lagged at time n (`Convention.junction_pressure`)
    — with the ring / web loss of eqs. 11–13 between parent and daughters at a lesion
    junction. `half` = (q, A, R₂, S) at the half points (n+½), `guess` = the previous
    step's (P, P½, (Q, Q½)). Returns solve_junctions' (q, A, P, P½, residual, Q).
    """
    qh, ah, r2h, s2h = half
    p_guess, ph_guess, q_guess = guess
    q_old, a_old = q[g.nodes], a[g.nodes]
    offset = _dynamic_pressure(q_old, a_old, rho) if total_pressure else None
    return solve_junctions(
        q_old=q_old,
        a_old=a_old,
        q_half=qh[g.halves],
        a_half=ah[g.halves],
        r2_half=r2h[g.halves],
        s_half=s2h[g.halves],
        theta=g.theta,
        sign=g.sign,
        a0=g.a0,
        ehr=g.ehr,
        fv=g.fv,
        fb=g.fb,
        rho=rho,
        dt=dt,
        p_guess=p_guess,
        ph_guess=ph_guess,
        n_iter=g.iters,
        loss=g.loss,
        q_guess=None if g.loss is None else q_guess,
        offset=offset,
        implicit=implicit,
        stop_rtol=stop_rtol,
    )


def _junction_update(
    qn: Array,
    an: Array,
    st: _State,
    half: tuple[Array, Array, Array, Array],
    groups: tuple[_JunctionGroup, ...],
    **solve: Any,
) -> tuple[Array, Array, tuple[Array, ...], tuple[Array, ...], tuple[Array, ...], Array]:
    """Every junction group solved and written into (qn, an).

    Returns (qn, an, P per group, P½ per group, (Q, Q½) per group, largest flow
    residual in ml/s); `solve` are the keyword options of `_solve_junction_group`.
    """
    jp, jph, jq, jres = [], [], [], jnp.zeros(())
    for g, guess in zip(groups, zip(st.jp, st.jph, st.jq, strict=True), strict=True):
        q1, a1, p_sol, ph_sol, res, q_sol = _solve_junction_group(
            g, st.q, st.a, half, guess, **solve
        )
        qn = qn.at[g.nodes].set(q1)
        an = an.at[g.nodes].set(a1)
        jp.append(p_sol)
        jph.append(ph_sol)
        jq.append(q_sol)
        jres = jnp.maximum(jres, jnp.max(res))
    return qn, an, tuple(jp), tuple(jph), tuple(jq), jres


# -- 5. outlets ---------------------------------------------------------------------


def _outlet_characteristic(
    q: Array, a: Array, ends: _OutletEnds, rho: float
) -> tuple[Array, Array, Array, Array, Array]:
    """Outgoing characteristic at the outlets: values at its foot x_R = L − (u + c)Δt.

    Along dx/dt = u + c the Riemann variable carries (q, A, c) and the friction term
    h_p = S/(c − u) (eq. 4 projected on the characteristic); they are linearly
    interpolated between the last two nodes at the foot, (u + c)θ of an interval
    back (θ = Δt/h). Returns (q_R, A_R, h_{p,R}, c_R, u_R) (ml/s, cm², cm²/s, cm/s,
    cm/s).
    """
    ql, qm, al, am = q[ends.last], q[ends.prev], a[ends.last], a[ends.prev]
    cl, cm = _wave_speed(al, ends.a0, ends.ehr, rho), _wave_speed(am, ends.a0, ends.ehr, rho)
    ul, um = ql / al, qm / am
    hpl = _friction_source(ql, al, ends.fv, ends.fb) / (cl - ul)
    hpm = _friction_source(qm, am, ends.fv, ends.fb) / (cm - um)
    ch = (ul + cl) * ends.theta
    q_r = ql - (ql - qm) * ch
    a_r = al - (al - am) * ch
    c_r = cl - (cl - cm) * ch
    hp_r = hpl - (hpl - hpm) * ch
    return q_r, a_r, hp_r, c_r, q_r / a_r


def _outlet_residual(x, ca, cb, w, q_r, a_r, hp_r, a0, ehr, p0, *, dt: float):
    """Residual F(A) of the outlet condition and dF/dA at outlet area x = A^{n+1}.

    The characteristic relation A^{n+1} − A_R + (q^{n+1} − q_R)/(c_R − u_R) =
    h_{p,R} Δt with the outlet's q^{n+1} = a p^{n+1} + b (`ca`, `cb`; p = p0 + eq. 7,
    dyn/cm²) and w = c_R − u_R (cm/s). F in cm², dF/dA dimensionless.
    """
    p_tot = p0 + (4.0 / 3.0) * ehr * (jnp.sqrt(x / a0) - 1.0)
    f = x + (ca * p_tot + cb - q_r) / w - a_r - hp_r * dt
    return f, 1.0 + ca * (2.0 / 3.0) * ehr / jnp.sqrt(x * a0) / w


def _outlet_newton(args: tuple, x: Array, *, dt: float, n_iter: int) -> Array:
    """`n_iter` Newton iterations on `_outlet_residual` from x (cm²)."""
    for _ in range(n_iter):
        f, df = _outlet_residual(x, *args, dt=dt)
        x = x - f / df
    return x


def _outlet_tangent(x: Array, args: tuple, args_dot: tuple, *, dt: float) -> Array:
    """Implicit-function tangent ẋ = −(∂F/∂args · args_dot)/(dF/dA) at the root x.

    A failed solve (non-finite or zero slope, flagged by the residual check) passes
    no derivative on.
    """
    (f, df), (f_dot, _) = jax.jvp(
        lambda a: _outlet_residual(x, *a, dt=dt), (args,), (args_dot,)
    )
    ok = jnp.isfinite(f) & jnp.isfinite(df) & (df != 0.0)
    return jnp.where(ok, -f_dot, 0.0) / jnp.where(ok, df, 1.0)


def _outlet_update(
    qn: Array,
    an: Array,
    st: _State,
    ctx: Any,
    ends: _OutletEnds,
    outlet: Any,
    oconst: Any,
    p0: Any,
    *,
    rho: float,
    dt: float,
    n_iter: int,
    implicit: bool,
) -> tuple[Array, Array, Any, Any, Array]:
    """Outlets: characteristic + q = a p + b solved for A^{n+1}, then the outlet's state.

    The outlet (RCR Windkessel, or the structured-tree admittance as the
    convolution of eq. 23 or its pole–residue filter) gives q^{n+1} = a p^{n+1} + b
    (`Outlet.affine`); a scalar Newton per outlet solves it with the outgoing
    characteristic (`_outlet_residual`). Returns (qn, an, the outlet's new step
    state, its accumulated block term, the largest residual relative to A0).
    """
    q_r, a_r, hp_r, c_r, u_r = _outlet_characteristic(st.q, st.a, ends, rho)
    n = st.step
    ca, cb = outlet.affine(oconst, ctx, st.outlet, n, dt)
    args = (ca, cb, c_r - u_r, q_r, a_r, hp_r, ends.a0, ends.ehr, p0)
    solve = functools.partial(_outlet_newton, dt=dt, n_iter=n_iter)
    tangent = functools.partial(_outlet_tangent, dt=dt)
    x = _root(solve, tangent, args, st.a[ends.last], implicit)
    p_out = p0 + _elastic_pressure(x, ends.a0, ends.ehr)
    q_out = ca * p_out + cb
    ores = jnp.max(jnp.abs(_outlet_residual(x, *args, dt=dt)[0]) / ends.a0)
    an = an.at[ends.last].set(x)
    qn = qn.at[ends.last].set(q_out)
    out_new = outlet.update(oconst, ctx, st.outlet, p_out, q_out, n, dt)
    dacc = outlet.accumulate(oconst, p_out, n)
    return qn, an, out_new, dacc, ores


# -- 6. run-time checks -------------------------------------------------------------


def _step_status(
    qn: Array, an: Array, jres: Array, ores: Array, q_scale: Array, newton_rtol: float
) -> Array:
    """Status code of a new state: NON_FINITE, NEGATIVE_AREA, NEWTON_RESIDUAL or OK.

    Finite with A > 0 in one reduction (a marker 1e300 where A ≤ 0, inf where a
    value is non-finite); the junction flow residual (ml/s) is compared with
    `newton_rtol` × the inflow scale, the outlet's (relative to A0) with `newton_rtol`.
    """
    fin_i = jnp.isfinite(qn) & jnp.isfinite(an)
    worst = jnp.max(jnp.where(fin_i, jnp.where(an > 0, 0.0, 1e300), jnp.inf))
    finite = worst < jnp.inf
    positive = worst < 1e300
    newton_bad = (jres > newton_rtol * q_scale) | (ores > newton_rtol)
    newton_bad = newton_bad | ~jnp.isfinite(jres) | ~jnp.isfinite(ores)
    return jnp.where(
        ~finite,
        Status.NON_FINITE,
        jnp.where(
            ~positive,
            Status.NEGATIVE_AREA,
            jnp.where(newton_bad, Status.NEWTON_RESIDUAL, Status.OK),
        ),
    ).astype(jnp.int32)


def _advance_or_freeze(st: _State, new: _State, code: Array, dacc: Any) -> tuple[_State, Any]:
    """The new state if the old and the new are OK, else the old values (first failure wins).

    Status, failed step and the residual maxima record the failing step too (they
    say why it failed); the fields of the state proper and the outlet's block term
    `dacc` stay at the last good step, so a failed batch member stays finite.
    """
    was_ok = st.status == Status.OK
    now_ok = was_ok & (code == Status.OK)
    new = dataclasses.replace(
        new,
        status=jnp.where(was_ok, code, st.status),
        failed_step=jnp.where(was_ok & (code != Status.OK), new.step, st.failed_step),
        max_jres=jnp.where(was_ok, jnp.maximum(st.max_jres, new.max_jres), st.max_jres),
        max_ores=jnp.where(was_ok, jnp.maximum(st.max_ores, new.max_ores), st.max_ores),
    )
    frozen = jax.tree_util.tree_map(
        lambda a, b: jnp.where(now_ok, a, b),
        (new.q, new.a, new.outlet, new.jp, new.jph, new.jq),
        (st.q, st.a, st.outlet, st.jp, st.jph, st.jq),
    )
    dacc = jax.tree_util.tree_map(lambda d: jnp.where(now_ok, d, 0.0), dacc)
    return eqx.tree_at(lambda s: (s.q, s.a, s.outlet, s.jp, s.jph, s.jq), new, frozen), dacc


def _check_cfl(st: _State, grid: _Grid, cfl_max: float) -> _State:
    """Courant number (|u| + c)Δt/h of the state, checked once per sample.

    Evaluated every step it was ~5 % of the step (three square roots and a
    division per node); the CFL instability of Lax–Wendroff grows over many
    steps, so a violation is still caught, at the end of the sample in which
    it starts, on a state that is finite with A > 0 (that is checked every step).
    c = √(kc √A) as in `_wave_speed`.
    """
    a = jnp.where(st.a > 0, st.a, grid.a0n)
    cfl = jnp.max((jnp.abs(st.q / a) + jnp.sqrt(grid.kcn * jnp.sqrt(a))) * grid.thn)
    cfl = jnp.where(jnp.isfinite(cfl), cfl, 0.0)
    was_ok = st.status == Status.OK
    bad = was_ok & (cfl > cfl_max)
    return dataclasses.replace(
        st,
        status=jnp.where(bad, jnp.int32(Status.CFL_VIOLATED), st.status),
        failed_step=jnp.where(bad, st.step, st.failed_step),
        max_cfl=jnp.where(was_ok, jnp.maximum(st.max_cfl, cfl), st.max_cfl),
    )


# -- composition --------------------------------------------------------------------


def _rest_state(
    grid: _Grid, groups: tuple[_JunctionGroup, ...], outlet: Any, p0: Any, n_per: int,
    block: int,
) -> _State:  # fmt: skip
    """The cold start: A = A0, q = 1e-12 ml/s everywhere, junction guesses 0, the outlet at p0."""
    a = grid.a0n
    q = jnp.full_like(a, 1e-12)
    jp = tuple(jnp.zeros(g.nodes.shape[0]) for g in groups)
    bstate, sstate = outlet.init_state(p0, n_per, block)
    return _State(
        q=q,
        a=a,
        outlet=sstate,
        outlet_block=bstate,
        jp=jp,
        jph=jp,
        jq=tuple(jnp.zeros((2, g.nodes.shape[0])) for g in groups),
        step=jnp.zeros((), jnp.int64),
        status=jnp.zeros((), jnp.int32),
        failed_step=jnp.full((), -1, jnp.int64),
        max_jres=jnp.zeros(()),
        max_ores=jnp.zeros(()),
        max_cfl=jnp.zeros(()),
    )


def _make_step(model: Model, settings: SolverSettings, lay: _Layout):
    """The step and its companions: (step, init, record, dt, begin, end, acc_zero, check_cfl).

    `step(state, ctx) -> (state, outlet block term)` is one time step (stages 1–6
    above); `init()` the rest state; `record(state)` the probe values (p, q, A) at
    (inlet, midpoint, outlet) of every vessel; `begin`/`end` the outlet's block
    hooks; `check_cfl` the once-per-sample Courant check.
    """
    if (lay.rings, lay.webs) != _lesion_sites(model):
        raise ValueError("the layout's lesion sites differ from the model's (use _layout(topo, *_lesion_sites(model)))")
    rho = model.rho
    n_per = settings.steps_per_period
    dt = model.inflow.period / n_per
    grid = _grid_coefficients(model, lay, dt)
    ends = _outlet_ends(model, lay, dt)
    groups = _junction_groups(model, settings, lay, dt)
    samples = model.inflow.samples
    q_scale = jnp.maximum(jnp.max(jnp.abs(samples)), 1e-30)
    p0 = model.p0
    outlet = model.outlet
    block = settings.block_samples * settings.steps_per_sample
    oconst = outlet.prepare(n_per, block, dt)
    implicit = settings.newton_gradient == "implicit"
    f_in = int(lay.first[lay.root])
    junction_opts = dict(
        rho=rho, dt=dt, total_pressure=model.convention.junction_pressure == "total",
        implicit=implicit, stop_rtol=settings.lesion_stop_rtol,
    )  # fmt: skip

    def step(st: _State, ctx: Any) -> tuple[_State, Any]:
        """One time step n → n+1; also the outlet's accumulated term of the step."""
        n = st.step
        qh, ah, r2h, s2h = _richtmyer_half_step(st.q, st.a, grid, dt)
        qn, an = _richtmyer_full_step(st.q, st.a, qh, r2h, s2h, grid, dt)
        q_in_new = _inflow_at(n + 1, samples, n_per)
        q_in_old = _inflow_at(n, samples, n_per)
        qn, an = _inlet_update(qn, an, st.a, qh, q_in_old, q_in_new, f_in, grid.thn[f_in])
        qn, an, jp, jph, jq, jres = _junction_update(
            qn, an, st, (qh, ah, r2h, s2h), groups, **junction_opts
        )
        qn, an, out_new, dacc, ores = _outlet_update(
            qn, an, st, ctx, ends, outlet, oconst, p0, rho=rho, dt=dt,
            n_iter=settings.outlet_iters, implicit=implicit,
        )  # fmt: skip
        code = _step_status(qn, an, jres, ores, q_scale, settings.newton_rtol)
        new = dataclasses.replace(
            st, q=qn, a=an, outlet=out_new, jp=jp, jph=jph, jq=jq, step=n + 1,
            max_jres=jres, max_ores=ores,
        )  # fmt: skip
        return _advance_or_freeze(st, new, code, dacc)

    probe = jnp.stack([jnp.asarray(lay.first), jnp.asarray(lay.mid), jnp.asarray(lay.last)])
    nv_probe = jnp.asarray(lay.node_vessel)[probe]

    def record(st: _State):
        a = st.a[probe]
        p = p0 + _elastic_pressure(a, model.network.area0[nv_probe], model.ehr[nv_probe])
        return p, st.q[probe], a

    def begin(st: _State):
        return outlet.begin_block(oconst, st.outlet_block, st.step, dt)

    def end(st: _State, ctx, acc) -> _State:
        bstate, sstate = outlet.end_block(oconst, ctx, st.outlet_block, st.outlet, acc)
        return eqx.tree_at(lambda s: (s.outlet_block, s.outlet), st, (bstate, sstate))

    init = functools.partial(_rest_state, grid, groups, outlet, p0, n_per, block)
    check_cfl = functools.partial(_check_cfl, grid=grid, cfl_max=settings.cfl_max)
    return step, init, record, dt, begin, end, outlet.accumulator, check_cfl


def _tree_add(x: Any, y: Any) -> Any:
    return jax.tree_util.tree_map(jnp.add, x, y)


def _period_runner(model: Model, settings: SolverSettings, lay: _Layout):
    step, init, record, dt, begin, end, acc_zero, check_cfl = _make_step(model, settings, lay)
    n_sub = settings.steps_per_sample
    n_blocks = settings.samples_per_period // settings.block_samples

    def sample_fn(st, ctx):
        # The outlet's block sum starts from zero in every sample and is added up
        # outside the checkpoint: only `st` (without the block state) is stored per
        # sample for reverse mode.
        def body(carry, _):
            s, acc = carry
            s, d = step(s, ctx)
            return (s, _tree_add(acc, d)), None

        st, acc = jax.lax.scan(body, (st, acc_zero()), None, length=n_sub)[0]
        st = check_cfl(st)
        return st, record(st), acc

    if settings.checkpoint is not False:
        sample_fn = jax.checkpoint(sample_fn)

    def block_fn(st, _):
        ctx = begin(st)
        bstate = st.outlet_block

        def body(carry, _):
            s, acc = carry
            s, rec, part = sample_fn(s, ctx)
            return (s, _tree_add(acc, part)), rec

        st_s = dataclasses.replace(st, outlet_block=None)
        (st_s, acc), rec = jax.lax.scan(
            body, (st_s, acc_zero()), None, length=settings.block_samples
        )
        return end(dataclasses.replace(st_s, outlet_block=bstate), ctx, acc), rec

    if settings.checkpoint is True:
        block_fn = jax.checkpoint(block_fn)

    def period_fn(st):
        st, rec = jax.lax.scan(block_fn, st, None, length=n_blocks)
        rec = jax.tree_util.tree_map(
            lambda x: x.reshape((settings.samples_per_period,) + x.shape[2:]), rec
        )
        return st, rec

    def inlet_p_mmhg(rec):
        return rec[0][:, 0, lay.root] / MMHG

    return period_fn, init, inlet_p_mmhg, dt


def _mixed_fields(st: _State) -> tuple[Any, ...]:
    """The fields of the period-boundary state that Anderson mixing combines."""
    return (st.q, st.a, st.outlet, st.outlet_block, st.jp, st.jph, st.jq)


def _anderson_mix(
    g_hist: Array, f_hist: Array, n_hist: Array, n_tail: int
) -> Array:
    """Anderson (type II) update from the last `n_hist` map values (rows, newest last).

    With g_i = G(x_i) and f_i = g_i − x_i, returns g_k − ΔG γ where γ minimises
    ‖f_k − ΔF γ‖ over the differences of consecutive rows. Only the last `n_tail`
    entries of f (the inlet pressure over the period, mmHg — what the convergence
    test measures) enter the least squares, so the units of the other fields do not
    weight it. Rows older than `n_hist` are masked out (γ = 0 for them).
    """
    m = g_hist.shape[0] - 1
    d_f = (f_hist[1:] - f_hist[:-1])[:, -n_tail:]  # [m, s]
    d_g = g_hist[1:] - g_hist[:-1]  # [m, n]
    live = jnp.arange(m) >= m - (n_hist - 1)  # the differences that exist yet
    d_f = jnp.where(live[:, None], d_f, 0.0)
    gram = d_f @ d_f.T
    ridge = 1e-12 * jnp.trace(gram) + 1e-300
    gram = gram + jnp.diag(jnp.where(live, ridge, 1.0))
    gamma = jnp.linalg.solve(gram, d_f @ f_hist[-1, -n_tail:])
    gamma = jnp.where(live & jnp.isfinite(gamma), gamma, 0.0)
    return g_hist[-1] - gamma @ d_g


def _layout_key(lay: _Layout) -> tuple[Any, ...]:
    """Static signature of a layout (a warm-start state must have the same)."""
    groups = tuple((g.kind, g.nodes.shape) for g in lay.groups)
    return (lay.n_nodes, groups, lay.rings, lay.webs)


def _warm_state(st0: _State, initial: SolverState, key: tuple[Any, ...]) -> _State:
    """The rest state `st0` with the fields of a previous run's final state."""
    if initial.layout != key:
        raise ValueError(
            f"the initial state belongs to another layout (grid points, junction groups, "
            f"lesion sites) {initial.layout} than this model's {key}"
        )
    want = (st0.q, st0.a, st0.outlet, st0.outlet_block, st0.jp, st0.jph, st0.jq)
    got = (
        initial.q, initial.area, initial.outlet, initial.outlet_block,
        initial.junction_p, initial.junction_ph, initial.junction_q,
    )  # fmt: skip
    names = ("q", "area", "outlet", "outlet_block", "junction_p", "junction_ph", "junction_q")
    for name, w, g in zip(names, want, got, strict=True):
        sw, sg = jax.tree_util.tree_structure(w), jax.tree_util.tree_structure(g)
        shapes_w = [jnp.shape(x) for x in jax.tree_util.tree_leaves(w)]
        shapes_g = [jnp.shape(x) for x in jax.tree_util.tree_leaves(g)]
        if sw != sg or shapes_w != shapes_g:
            raise ValueError(
                f"initial state field {name!r} has structure/shapes {sg} {shapes_g} but this "
                f"model and settings need {sw} {shapes_w} (the initial state must come from "
                "a run of a model with the same network, outlet kind, lesion sites and "
                "steps/samples per period)"
            )
    q, a, out, blk, jp, jph, jq = jax.tree_util.tree_map(
        lambda w, g: jnp.asarray(g, dtype=jnp.result_type(w)), want, got
    )
    return _State(
        q=q,
        a=a,
        outlet=out,
        outlet_block=blk,
        jp=jp,
        jph=jph,
        jq=jq,
        step=jnp.asarray(initial.step, dtype=st0.step.dtype),
        status=st0.status,
        failed_step=st0.failed_step,
        max_jres=st0.max_jres,
        max_ores=st0.max_ores,
        max_cfl=st0.max_cfl,
    )


def simulate(
    model: Model,
    *,
    settings: SolverSettings | None = None,
    initial: SolverState | None = None,
) -> Solution:
    """Simulate the network to periodic steady state (pure; jit/vmap/grad-able).

    Arguments:
        model: The [`Model`][cte_jax.Model].
        settings: Static [`SolverSettings`][cte_jax.SolverSettings] (default: the
            reference's dt = T/16384, 1024 samples, convergence loop).
        initial: Warm start: a [`SolverState`][cte_jax.solver.SolverState] (the
            `final_state` of a previous run, e.g. of a slightly different model with
            the same network, outlet kind, lesion sites and settings) to continue from
            instead of the rest state. The time level, hence the inflow and outlet
            phase, continues from `initial.step` (a period boundary), and the first
            period already enters the convergence test against
            `initial.p_inlet_mmhg`: continuing a converged run converges after one
            period and reports the second. A pytree argument: traced under `jit`,
            batched under `vmap`; its shapes are checked (ValueError) at trace time.

    Returns:
        A [`Solution`][cte_jax.Solution]. Failures at run time (CFL, non-finite,
        negative area, Newton residual) are reported in `status`, never raised; the
        state is frozen at the last good step so all values stay finite. `t` is
        absolute (counted from the cold start) and `stats.steps`,
        `stats.failed_step` count the steps of this run.

    Raises:
        ValueError: from [`check_model`][cte_jax.check_model] when the model is
            concrete (not traced): CFL at rest, outlet/inflow mismatch, bad values;
            an `initial` state whose structure or shapes do not fit the model.
    """
    settings = settings or SolverSettings()
    lay, period_fn, inlet_p, st0, prev0, k_first = _prologue(model, settings, initial)
    step0 = st0.step
    progress = settings.progress

    def report(k, sse):
        if progress is not None:
            jax.debug.callback(lambda a, b: progress(int(a), float(b)), k, sse)

    if settings.fixed_periods is not None:
        s_per = settings.samples_per_period
        rec0 = (jnp.zeros((s_per, 3, model.n_vessels)),) * 3

        def body(carry, _):
            st, prev, _, k, _sse = carry
            st, rec = period_fn(st)
            pin = inlet_p(rec)
            sse = jnp.where(k + 1 >= k_first, jnp.sum((pin - prev) ** 2), jnp.inf)
            report(k + 1, sse)
            return (st, pin, rec, k + 1, sse), None

        carry0 = (st0, prev0, rec0, jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf))
        (st, pin, rec, periods, sse), _ = jax.lax.scan(
            body, carry0, None, length=settings.fixed_periods
        )
        converged = sse < settings.tol_mmhg2
        return _solution(model, settings, lay, step0, st, pin, rec, periods, sse, converged)
    carry0, cond, body = _convergence_loop(model, settings, period_fn, inlet_p, st0, prev0,
                                           k_first, report)  # fmt: skip
    carry = jax.lax.while_loop(cond, body, carry0)
    return _loop_solution(model, settings, lay, inlet_p, step0, carry)


def simulate_stepwise(
    model: Model,
    *,
    settings: SolverSettings | None = None,
    initial: SolverState | None = None,
    on_period: Callable[[int, float], None] | None = None,
) -> Solution:
    """`simulate`'s convergence loop driven from the host, one compiled period at a time.

    The same periods, Anderson steps, convergence test and result as
    [`simulate`][cte_jax.simulate] (the period program is the body of its
    `lax.while_loop`), but the loop runs in Python: after each period the host reads
    the change and calls `on_period(period, sse_mmhg2)`. No host callback is compiled
    into any program, so JAX's persistent compilation cache can store them all (a
    program with a callback is never stored) — the command line's `simulate` uses this
    for its per-period progress lines. Not for use under `jit`/`vmap`/`grad` (use
    `simulate`); `settings.progress` and `settings.fixed_periods` must be None.

    Arguments:
        model: A concrete [`Model`][cte_jax.Model].
        settings: Static settings (default as `simulate`).
        initial: Warm start, as `simulate`.
        on_period: Called after each period with its 1-based number and the change of
            the root-inlet pressure against the previous period (mmHg², inf for the
            first period of a cold run).

    Returns:
        A [`Solution`][cte_jax.Solution].

    Raises:
        ValueError: for a traced model, `settings.progress` or `fixed_periods` set, and
            as `simulate`.
    """
    return compile_stepwise(model, settings=settings, initial=initial)(on_period)


def compile_stepwise(
    model: Model,
    *,
    settings: SolverSettings | None = None,
    initial: SolverState | None = None,
) -> Callable[[Callable[[int, float], None] | None], Solution]:
    """Compile [`simulate_stepwise`][cte_jax.solver.simulate_stepwise]'s programs now
    (or read them from the persistent cache); return `run(on_period) -> Solution`.

    For a caller that reports compilation and run apart (the command line). Arguments
    and errors as `simulate_stepwise`.
    """
    settings = settings or SolverSettings()
    if settings.progress is not None or settings.fixed_periods is not None:
        raise ValueError("simulate_stepwise runs the convergence loop: settings.progress and "
                         "settings.fixed_periods must be None (pass on_period instead)")
    if not _is_concrete(model):
        raise ValueError("simulate_stepwise drives its loop from Python: call it with a "
                         "concrete model (inside jit/vmap/grad use simulate)")
    check_model(model, settings)
    warm = initial is not None
    start = _stepwise_start.lower(model, settings, initial).compile()
    carry_info, step_info = start.out_info
    period = _stepwise_period.lower(model, settings, warm, carry_info).compile()
    finish = _stepwise_finish.lower(model, settings, step_info, carry_info).compile()

    def run(on_period: Callable[[int, float], None] | None = None) -> Solution:
        carry, step0 = start(model, initial)
        while not bool(carry[5]):
            carry = period(model, carry)
            if on_period is not None:
                on_period(int(carry[3]), float(carry[4]))
        return finish(model, step0, carry)

    return run


def _stepwise_parts(model, settings, initial, warm):
    lay, period_fn, inlet_p, st0, prev0, k_first = _prologue(model, settings, initial)
    k_first = 1 if warm else 2
    carry0, _cond, body = _convergence_loop(model, settings, period_fn, inlet_p, st0, prev0,
                                            k_first, lambda k, sse: None)  # fmt: skip
    return lay, inlet_p, st0, carry0, body


@functools.partial(jax.jit, static_argnums=(1,))
def _stepwise_start(model, settings, initial):
    _lay, _inlet_p, st0, carry0, _body = _stepwise_parts(model, settings, initial,
                                                         initial is not None)
    return carry0, st0.step


@functools.partial(jax.jit, static_argnums=(1, 2), donate_argnums=(3,))
def _stepwise_period(model, settings, warm, carry):
    return _stepwise_parts(model, settings, None, warm)[4](carry)


@functools.partial(jax.jit, static_argnums=(1,))
def _stepwise_finish(model, settings, step0, carry):
    lay, inlet_p, _st0, _carry0, _body = _stepwise_parts(model, settings, None, False)
    return _loop_solution(model, settings, lay, inlet_p, step0, carry)


def _prologue(model: Model, settings: SolverSettings, initial: SolverState | None):
    """Trace-time set-up shared by `simulate` and `simulate_stepwise`:
    (layout, period map, inlet pressure of a record, start state, reference inlet
    pressure, first period that enters the convergence test)."""
    if _is_concrete(model):
        check_model(model, settings)
    lay = _layout(model.network.topology, *_lesion_sites(model))
    period_fn, init, inlet_p, _dt = _period_runner(model, settings, lay)
    s_per = settings.samples_per_period
    st0 = init()
    prev0 = jnp.zeros(s_per)
    # The first period that enters the convergence test (1-based): the second of a
    # cold run, the first of a warm one (compared with the initial state's period).
    k_first = 2
    if initial is not None:
        st0 = _warm_state(st0, initial, _layout_key(lay))
        if jnp.shape(initial.p_inlet_mmhg) != (s_per,):
            raise ValueError(
                f"initial.p_inlet_mmhg has shape {jnp.shape(initial.p_inlet_mmhg)}, expected "
                f"({s_per},) (samples_per_period of these settings)"
            )
        prev0 = jnp.asarray(initial.p_inlet_mmhg, dtype=float)
        k_first = 1
    return lay, period_fn, inlet_p, st0, prev0, k_first


def _convergence_loop(model, settings, period_fn, inlet_p, st0, prev0, k_first, report):
    """(carry0, cond, body) of the convergence loop: one period (and its Anderson
    step) per `body`; `carry[5]` is the finished flag."""
    s_per = settings.samples_per_period
    depth = settings.anderson
    vec0, unravel = jax.flatten_util.ravel_pytree((_mixed_fields(st0), prev0))

    def mix(x, st, pin, k, hist, plain):
        """Anderson step: (next state, its reference inlet pressure, history); `x`
        is the flattened state the period started from."""
        g_hist, f_hist, n_hist = hist
        g = jax.flatten_util.ravel_pytree((_mixed_fields(st), pin))[0]
        use = k >= k_first  # the reference `prev` is a real period from here on
        g_hist = jnp.where(use, jnp.concatenate([g_hist[1:], g[None]]), g_hist)
        f_hist = jnp.where(use, jnp.concatenate([f_hist[1:], (g - x)[None]]), f_hist)
        n_hist = jnp.where(use, jnp.minimum(n_hist + 1, depth + 1), n_hist)
        fields, p_ref = unravel(_anderson_mix(g_hist, f_hist, n_hist, s_per))
        cand = eqx.tree_at(_mixed_fields, st, fields)
        ok = (n_hist >= 2) & ~plain & (st.status == Status.OK)
        ok = ok & jnp.all(jnp.isfinite(cand.a) & (cand.a > 0)) & jnp.all(jnp.isfinite(cand.q))
        nxt = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), cand, st)
        return nxt, jnp.where(ok, p_ref, pin), (g_hist, f_hist, n_hist)

    def cond(carry):
        return ~carry[5]

    def body(carry):
        st_in, prev, _, k, _sse, _fin, triggered, conv, hist = carry
        # flattened before the period, so that the period's buffers can be
        # updated in place (nothing of `st_in` is live after it)
        x = jax.flatten_util.ravel_pytree((_mixed_fields(st_in), prev))[0] if depth else None
        st, rec = period_fn(st_in)
        pin = inlet_p(rec)
        k = k + 1
        sse = jnp.where(k >= k_first, jnp.sum((pin - prev) ** 2), jnp.inf)
        report(k, sse)
        hit = (k >= k_first) & (sse < settings.tol_mmhg2)
        failed = st.status != Status.OK
        finished = triggered | failed
        new_trig = triggered | hit | (k >= settings.max_periods)
        conv = jnp.where(triggered, conv, hit)
        ref = pin
        if depth:  # the period after the test passes runs from the plain map
            st, ref, hist = mix(x, st, pin, k, hist, new_trig)
        return (st, ref, rec, k, sse, finished, new_trig, conv, hist)

    n_hist_rows = depth + 1 if depth else 1
    hist0 = (jnp.zeros((n_hist_rows, vec0.size)), jnp.zeros((n_hist_rows, vec0.size)),
             jnp.zeros((), jnp.int32))  # fmt: skip
    if not depth:
        hist0 = ()
    carry0 = (
        st0,
        prev0,
        (jnp.zeros((s_per, 3, model.n_vessels)),) * 3,
        jnp.zeros((), jnp.int32),
        jnp.asarray(jnp.inf),
        jnp.asarray(False),
        jnp.asarray(False),
        jnp.asarray(False),
        hist0,
    )
    return carry0, cond, body


def _loop_solution(model, settings, lay, inlet_p, step0, carry) -> Solution:
    st, _ref, rec, periods, sse, _, _, converged, _ = carry
    return _solution(model, settings, lay, step0, st, inlet_p(rec), rec, periods, sse, converged)


def _solution(model, settings, lay, step0, st, pin, rec, periods, sse, converged) -> Solution:
    """The `Solution` of a run that ended in state `st` with the last period's record."""
    s_per = settings.samples_per_period
    p, q, a = rec
    per = model.inflow.period
    periods0 = step0 // settings.steps_per_period
    t = (periods - 1 + periods0) * per + (jnp.arange(s_per) + 1) * (per / s_per)
    stats = Stats(
        max_junction_residual=st.max_jres,
        max_outlet_residual=st.max_ores,
        max_cfl=st.max_cfl,
        last_sse_mmhg2=sse,
        steps=st.step - step0,
        failed_step=jnp.where(st.failed_step >= 0, st.failed_step - step0, st.failed_step),
    )
    final = SolverState(
        q=st.q,
        area=st.a,
        outlet=st.outlet,
        outlet_block=st.outlet_block,
        junction_p=st.jp,
        junction_ph=st.jph,
        junction_q=st.jq,
        step=st.step,
        p_inlet_mmhg=pin,
        layout=_layout_key(lay),
    )
    return Solution(
        t=t,
        p=p,
        q=q,
        area=a,
        p_mean=jnp.mean(p, axis=0),
        q_mean=jnp.mean(q, axis=0),
        area_mean=jnp.mean(a, axis=0),
        periods=periods,
        converged=converged,
        status=st.status,
        stats=stats,
        final_state=final,
        pressure_offset_mmhg=model.convention.pressure_offset_mmhg,
    )


__all__ = [
    "Solution",
    "SolverSettings",
    "SolverState",
    "Stats",
    "Status",
    "check_model",
    "initial_wave_speed",
    "simulate",
    "compile_stepwise",
    "simulate_stepwise",
]
