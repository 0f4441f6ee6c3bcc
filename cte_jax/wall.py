r"""Vessel wall mechanics: stiffness law, pressure–area relation, wave speed.

All functions are pure, elementwise and jittable; they broadcast over vessels and
work under `jit`, `vmap` and `grad`. Units are cgs: radii in cm, areas in cm²,
pressures and stiffness in dyn/cm² (= g cm⁻¹ s⁻²), ρ in g/cm³.

Equations (Colebank et al. 2021):

- eq. 8, stiffness: $Eh/r_0 = k_1 e^{k_2 r_0} + k_3$
- eq. 7, pressure–area: $p = p_0 + \tfrac43 \tfrac{Eh}{r_0}\left(\sqrt{A/A_0} - 1\right)$
- wave speed: $c^2 = \tfrac{A}{\rho}\tfrac{\partial p}{\partial A}
  = \tfrac{2}{3\rho}\tfrac{Eh}{r_0}\sqrt{A/A_0}$

The paper's eq. 25 prints $c = \sqrt{Eh/(2\rho r_0)}\,(A/A_0)^{1/4}$, which drops the
4/3 of eq. 7; [`wave_speed`][cte_jax.wall.wave_speed] is the value consistent with
eq. 7 (what the 1D characteristics actually travel at).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .units import RHO_BLOOD


class StiffnessLaw(eqx.Module):
    """Parameters (k1, k2, k3) of the exponential stiffness law, eq. 8.

    Attributes:
        k1: g cm⁻¹ s⁻² (dyn/cm²).
        k2: cm⁻¹.
        k3: g cm⁻¹ s⁻² (dyn/cm²).

    The leaves may be scalars or arrays (one value per vessel); they are
    differentiable.
    """

    k1: Float[ArrayLike, "..."]
    k2: Float[ArrayLike, "..."]
    k3: Float[ArrayLike, "..."]

    def __call__(self, r0: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Eh/r0 (dyn/cm²) at reference radius `r0` (cm)."""
        return stiffness(r0, self.k1, self.k2, self.k3)


def stiffness(
    r0: Float[ArrayLike, "..."],
    k1: Float[ArrayLike, "..."],
    k2: Float[ArrayLike, "..."],
    k3: Float[ArrayLike, "..."],
) -> Float[Array, "..."]:
    """Wall stiffness Eh/r0 = k1 exp(k2 r0) + k3 (eq. 8), dyn/cm²."""
    return k1 * jnp.exp(k2 * jnp.asarray(r0)) + k3


def pressure(
    area: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
) -> Float[Array, "..."]:
    """Transmural pressure p − p0 = (4/3)(Eh/r0)(√(A/A0) − 1) (eq. 7), dyn/cm²."""
    return (4.0 / 3.0) * ehr * (jnp.sqrt(area / area0) - 1.0)


def area(
    p: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
) -> Float[Array, "..."]:
    """Cross-sectional area (cm²) at pressure p − p0 (dyn/cm²): eq. 7 inverted."""
    return area0 * (1.0 + 0.75 * p / ehr) ** 2


def dpressure_darea(
    area: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
) -> Float[Array, "..."]:
    """∂p/∂A = (2/3)(Eh/r0)/√(A A0), dyn cm⁻⁴."""
    return (2.0 / 3.0) * ehr / jnp.sqrt(area * area0)


def wave_speed(
    area: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    rho: float = RHO_BLOOD,
) -> Float[Array, "..."]:
    """Pulse wave speed c = √((A/ρ) ∂p/∂A) = √((2/3)(Eh/r0)/ρ)·(A/A0)^¼, cm/s."""
    return jnp.sqrt((2.0 / 3.0) * ehr / rho) * (area / area0) ** 0.25


def pressure_flux(
    area: Float[ArrayLike, "..."],
    area0: Float[ArrayLike, "..."],
    ehr: Float[ArrayLike, "..."],
    rho: float = RHO_BLOOD,
) -> Float[Array, "..."]:
    """B(A) = (1/ρ)∫_{A0}^{A} A′ ∂p/∂A′ dA′ = (4/(9ρ))(Eh/r0)(A^{3/2}/√A0 − A0), cm⁴/s².

    The pressure part of the momentum flux q²/A + B(A) in conservative form of
    eqs. 3–4 (constant A0 and stiffness along a vessel).
    """
    return (4.0 / 9.0) * ehr / rho * (area**1.5 / jnp.sqrt(area0) - area0)


def compliance_per_length(
    r0: Float[ArrayLike, "..."], ehr: Float[ArrayLike, "..."]
) -> Float[Array, "..."]:
    """Linearised area compliance C = ∂A/∂p ≈ 3A0/(2 Eh/r0) (eq. 32A), cm⁴ s² g⁻¹."""
    a0 = jnp.pi * jnp.asarray(r0) ** 2
    return 1.5 * a0 / ehr
