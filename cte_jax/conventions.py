"""Model conventions: the physically consistent default and the reference's choices.

The authors' reference solver (Colebank et al. 2021, DESIGN.md §4–5) departs from
the paper's printed equations in several places. Rather than scattering special
cases through the code, every such choice is a field of one frozen
[`Convention`][cte_jax.Convention] object that is passed explicitly to the
functions that depend on it. Conventions are static (hashable) configuration:
they select code paths at trace time and are never differentiated.

Two instances are provided:

- [`CONSISTENT`][cte_jax.CONSISTENT] (the default): harmonics of the physical
  period, the terminal impedance at every frequency, no print offset.
- [`COLEBANK2021`][cte_jax.COLEBANK2021]: reproduces the reference solver's outputs
  (files in `../shared/reference/`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from .lesions import PHYSICAL, REFERENCE, LossFactors


@dataclasses.dataclass(frozen=True)
class Convention:
    """A complete, explicit set of modelling conventions.

    Attributes:
        name: Short identifier (used by the CLI's `--convention`).
        harmonic_time_scale: Harmonic j of the period T is evaluated at
            ω_j = 2πj / (harmonic_time_scale · T). The reference evaluates its tree at
            the period of its scaled time (8.5 s for T = 0.85 s), i.e. a factor 10
            (DESIGN.md §4 item 4); physically it is 1.
        leaf_impedance: What terminates a structured tree. `"zterm"`: Z_trm at every
            frequency (paper appendix, "Z(L, 0) = Z_trm" extended to all ω, i.e. a
            purely resistive capillary bed). `"zterm_dc_only"`: Z_trm at ω = 0 and
            `leaf_impedance_ac` at ω ≠ 0 (the reference, DESIGN.md §4 item 3).
        leaf_impedance_ac: Leaf impedance at ω ≠ 0 for `"zterm_dc_only"`
            (g cm⁻⁴ s⁻¹).
        length_law: Segment length of the structured tree. `"qureshi2014"`:
            l = 1.79 r^0.47 for r ≥ 0.005 cm, l = 15.75 r^1.10 otherwise, used as the
            length in cm (what the reference does, DESIGN.md §4 item 1, and the only
            dimensionally sensible reading of eq. 2). `"paper_eq2"`: eq. 2 and eq. 1 as
            printed (l_rr = 15.75 r^1.10 for r ≥ 0.005, 1.79 r^0.47 otherwise, L = l_rr·r).
        viscosity_law: Apparent blood viscosity of a structured-tree segment.
            `"pries1992"`: the in-vitro law of Pries et al. (1992) with diameter D in µm,
            η₀.₄₅ = 3.2 + 6e^{−0.085D} − 2.44e^{−0.06 D^0.645}, the full hematocrit term and
            μ* = μ_la·μ_rel/3.2, so that μ* → μ_la in large vessels (what the reference
            does, DESIGN.md §4 item 2, and physically sensible). `"paper_eq21"`: eqs. 21–22
            as printed (r in µm, μ* = μ_la[1 + (μ₀.₄₅ − 1)𝒟]𝒟 without the 1/3.2, which
            tends to 3.2·μ_la in large vessels).
        pressure_offset_mmhg: Constant added to reported pressures (the reference
            prints p + p0 with p0 = 2.22605 mmHg, DESIGN.md §4 item 6).
        grid_length: Simulated length of a vessel with N = max(1, floor(L/h)) grid
            intervals. `"exact"`: the spacing is h_v = L/N so the simulated vessel has
            its full length L (and L is differentiable). `"truncated"`: the spacing is
            the nominal h = 1/points_per_cm and the simulated length is N·h, a little
            short of L (the reference solver, DESIGN.md §3).
        convolution_warmup: For convolution (structured-tree) outlets: if True, the
            history part Σ_{m≥1} y_m p^{n+1−m} of the outlet convolution is switched on
            only after the first period, the outlet being purely resistive (y0) before
            (the reference, DESIGN.md §4 item 5). If False the full convolution runs
            from t = 0 with zero pressure history.
        wia_definition: Wave intensity analysis (eqs. 24–27, DESIGN.md §7). `"eq27"`: the
            wave speed of the vessel's wall law (eq. 7) at interval mid-points and
            R = Σ backward / Σ forward compression wavefronts (eq. 27 as its text
            reads). `"reference_script"`: the authors' WIA script, c = √(0.5 (Eh/r0)
            √(A/A0)) and R = Σ P⁻ / Σ P⁺ of the cumulative waves over the samples
            with δp⁺ > 0 (DESIGN.md §7: 11 of the 15 Table 4 values). See
            [`cte_jax.analysis.wia`][cte_jax.analysis.wia].
        wia_differencing: Increments δx over the last period. `"periodic"`: consecutive
            samples with wrap-around from the last sample to the first (n increments).
            `"open"`: the n − 1 increments of the samples as given (the script's MATLAB
            `diff`).
        lesion_factors: Multipliers of the lesion loss terms (eqs. 11–13), a
            [`LossFactors`][cte_jax.lesions.LossFactors]: [`PHYSICAL`][cte_jax.lesions.PHYSICAL]
            (the printed formulas in cgs, web inertial term |u|u) or
            [`REFERENCE`][cte_jax.lesions.REFERENCE] (the reference solver applies its cgs
            coefficients to scaled variables: linear terms ×103.5, quadratic and inertial
            terms ×10.35, and writes the web term as u², DESIGN.md §5).
        ring_shortening: If True the ring-lesion vessel is shortened by the lesion length
            L_s (the lesion, lumped at the vessel's outlet, replaces its last L_s; the
            Young–Tsai viscous and inertial terms already contain that segment's
            resistance and inertance). The reference does this (DESIGN.md §5).
        ring_length_rule: Ring-lesion length L_s when a lesion list gives none.
            `"severity_scaled"`: L_s = 0.25·severity·L (the reference driver, and the
            paper's BPA text, which reduces "A_s and L_s from 90 % to 50 %"), so a zero
            severity is no lesion at all. `"quarter"`: L_s = L/4 (paper Table 3 as
            printed).
        lesion_half_step: Which lesion loss enters the junction's pressure equation at
            n+½ (the ghost-point half step). `"full_step"`: the n+1 loss
            Δp(q^{n+1}, A^{n+1}) in both equations. `"half_step"`: Δp of the parent's
            n+½ boundary values, with the ring's inertial term (q^{n+½} − q^n)/Δt, as
            the reference's source reads. Solved exactly, the half-step form is
            unstable when a lesion's resistance is near 2·CFL·ρc/A of the lesion vessel
            (a boundary mode grows; case (a) blows up at step ≈ 700 at web 13, see
            [`cte_jax.junctions`][cte_jax.junctions]); the full-step form is stable and
            reproduces the reference's case-(a) outputs to 1e-5 mmHg, so both
            conventions use it.
        junction_pressure: What is continuous across a junction (DESIGN.md §3).
            `"static"`: the pressure p (the reference and the paper). `"total"`: the
            total pressure p + ½ρu², with the dynamic pressure of each branch taken
            from its boundary velocity at the previous step (a lag of one Δt, so the
            Newton system keeps its two unknowns). Static-pressure continuity is not
            energy-consistent: where a junction accelerates the flow it creates
            mechanical energy ½ρ(u_d² − u_p²) per unit volume. On the reference
            network's case (b), terminal vessel 203 (r = 0.29 cm, L = 2.47 cm,
            u = 96 cm/s, Mach 0.41, fed by a parent at 33 cm/s) then carries a growing
            quarter-wave mode at ≈ 25 Hz (c/4L = 24 Hz) under the physical tree
            impedance; the run fails within two periods, faster at smaller Δt (a
            property of the model, not the scheme). Total-pressure continuity removes it.
    """

    name: str = "consistent"
    harmonic_time_scale: float = 1.0
    leaf_impedance: Literal["zterm", "zterm_dc_only"] = "zterm"
    leaf_impedance_ac: float = 0.01
    length_law: Literal["qureshi2014", "paper_eq2"] = "qureshi2014"
    viscosity_law: Literal["pries1992", "paper_eq21"] = "pries1992"
    pressure_offset_mmhg: float = 0.0
    grid_length: Literal["exact", "truncated"] = "exact"
    convolution_warmup: bool = False
    wia_definition: Literal["eq27", "reference_script"] = "eq27"
    wia_differencing: Literal["periodic", "open"] = "periodic"
    lesion_factors: LossFactors = PHYSICAL
    ring_shortening: bool = True
    ring_length_rule: Literal["severity_scaled", "quarter"] = "severity_scaled"
    lesion_half_step: Literal["full_step", "half_step"] = "full_step"
    junction_pressure: Literal["total", "static"] = "total"

    def replace(self, **changes) -> Convention:
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)


CONSISTENT = Convention()
"""Physically consistent default convention."""

COLEBANK2021 = Convention(
    name="colebank2021",
    harmonic_time_scale=10.0,
    leaf_impedance="zterm_dc_only",
    leaf_impedance_ac=0.01,
    length_law="qureshi2014",
    viscosity_law="pries1992",
    pressure_offset_mmhg=2.22605,
    grid_length="truncated",
    convolution_warmup=True,
    wia_definition="reference_script",
    wia_differencing="open",
    lesion_factors=REFERENCE,
    ring_shortening=True,
    ring_length_rule="severity_scaled",
    lesion_half_step="full_step",
    junction_pressure="static",
)
"""Convention of the authors' reference solver (reproduces `../shared/reference/`)."""

CONVENTIONS: dict[str, Convention] = {c.name: c for c in (CONSISTENT, COLEBANK2021)}
"""Registered conventions by name."""


def get_convention(name_or_convention: str | Convention) -> Convention:
    """Look up a convention by name (or pass one through).

    Raises:
        ValueError: if the name is unknown.
    """
    if isinstance(name_or_convention, Convention):
        return name_or_convention
    try:
        return CONVENTIONS[name_or_convention]
    except KeyError:
        known = ", ".join(sorted(CONVENTIONS))
        raise ValueError(
            f"unknown convention {name_or_convention!r}; choose one of: {known}"
        ) from None
