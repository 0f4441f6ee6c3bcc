"""Physical constants and unit conversions.

Everything inside cte_jax is in cgs units (cm, g, s; pressure in dyn/cm² =
g cm⁻¹ s⁻²; flow in cm³/s = ml/s). Conversions to clinical units (mmHg) happen
only at the edges: readers, the CLI and reports.
"""

from __future__ import annotations

MMHG: float = 1333.22
"""One mmHg in dyn/cm² (the paper's conversion, below eq. 7)."""

RHO_BLOOD: float = 1.055
"""Blood density ρ (g/cm³), paper eq. 4."""

MU_BLOOD: float = 0.032
"""Large-artery blood viscosity μ_la (g cm⁻¹ s⁻¹ = poise), paper eq. 6."""

PERIOD: float = 0.85
"""Cardiac period T (s) of the reference inflow."""

GRID_POINTS_PER_CM: int = 8
"""Reference spatial resolution: h = 1/8 cm (DESIGN.md §3)."""


def mmhg_to_cgs(p_mmhg):
    """Convert pressure from mmHg to dyn/cm²."""
    return p_mmhg * MMHG


def cgs_to_mmhg(p_cgs):
    """Convert pressure from dyn/cm² to mmHg."""
    return p_cgs / MMHG
