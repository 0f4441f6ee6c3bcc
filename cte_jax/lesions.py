r"""Lesion pressure-loss models: ring-like (Young–Tsai) and web-like (Darcy–Forchheimer).

Both are pure, elementwise, jittable and differentiable in every argument (also at
q = 0). Units: q in cm³/s, areas in cm², lengths in cm, ρ in g/cm³, μ in
g cm⁻¹ s⁻¹, K_perm in cm², Δp in dyn/cm².

**Ring-like lesion** (eqs. 11–12), with C = A_s/A_p = 1 − severity:

$$\Delta p_{ring} = \frac{a_1 q}{A_p^2} + \frac{a_2 |q| q}{A_p^2}
  + \frac{a_3}{A_p}\frac{\partial q}{\partial t},\qquad
  a_1 = \frac{8\pi\mu L_s}{C^2},\ a_2 = \frac{\rho K_t}{2}\Bigl(\frac1C - 1\Bigr)^2,\
  a_3 = \rho K_u L_s,$$

which is eq. 11 with K_v = 16 (L_s/r_p)(A_p/A_s)² (eq. 12) written in A_p = π r_p².
K_t = 1.52, K_u = 1.2 (Table 3). In the solver ∂q/∂t is (q − q^n)/Δt.

**Web-like lesion** (eq. 13), u = q/A, K_w = G/√K_perm with G = 0.1 cm:

$$\Delta p_{web} = L_w\left(\frac{\mu}{K_{perm}} u + \rho K_w |u| u\right).$$

The reference solver writes the inertial term as u² (not |u|u) and applies the cgs
coefficients to its scaled variables, which makes its linear terms (viscous, Darcy)
103.5× and its quadratic and inertial terms 10.35× the formulas above (DESIGN.md §5).
[`LossFactors`][cte_jax.lesions.LossFactors] carries those factors explicitly; the
default is 1 (the physical formulas).

**FFR** (eq. 14) = mean distal pressure / mean proximal pressure.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .units import MU_BLOOD, RHO_BLOOD

K_T = 1.52
"""Turbulent loss coefficient K_t of the ring lesion (Table 3)."""
K_U = 1.2
"""Inertial loss coefficient K_u of the ring lesion (Table 3)."""
G_WEB = 0.10
"""Inertial coefficient G (cm) of the web lesion, K_w = G/√K_perm (Table 3)."""

REFERENCE_LINEAR_FACTOR = 103.5
"""Reference solver's factor on linear loss terms (viscous ring term, Darcy term)."""
REFERENCE_QUADRATIC_FACTOR = 10.35
"""Reference solver's factor on quadratic and inertial loss terms."""


class LossFactors(eqx.Module):
    """Multipliers of the loss terms (static convention data, not differentiated).

    Attributes:
        linear: Factor on terms linear in q (ring viscous, web Darcy).
        quadratic: Factor on quadratic and inertial terms (ring turbulent and
            inertial, web Forchheimer).
        signed_square: Web inertial term as |u|u (True, physical) or u² (False, the
            reference).
    """

    linear: float = eqx.field(static=True, default=1.0)
    quadratic: float = eqx.field(static=True, default=1.0)
    signed_square: bool = eqx.field(static=True, default=True)


PHYSICAL = LossFactors()
"""The formulas as printed (with |u|u)."""
REFERENCE = LossFactors(REFERENCE_LINEAR_FACTOR, REFERENCE_QUADRATIC_FACTOR, False)
"""The reference solver's effective loss terms (DESIGN.md §5)."""


def ring_coefficients(
    severity: Float[ArrayLike, "..."],
    length: Float[ArrayLike, "..."],
    *,
    rho: float = RHO_BLOOD,
    mu: float = MU_BLOOD,
    factors: LossFactors = PHYSICAL,
) -> tuple[Float[Array, "..."], Float[Array, "..."], Float[Array, "..."]]:
    """Young–Tsai coefficients (a1, a2, a3) of eq. 11, including convention factors.

    Arguments:
        severity: Area reduction 1 − A_s/A_p in [0, 1).
        length: Lesion length L_s (cm).

    Returns:
        a1 (g cm⁻¹ s⁻¹ · cm = poise·cm), a2 (g/cm³), a3 (g/cm²).
    """
    c = 1.0 - jnp.asarray(severity)
    a1 = factors.linear * 8.0 * jnp.pi * mu * length / c**2
    a2 = factors.quadratic * 0.5 * rho * K_T * (1.0 / c - 1.0) ** 2
    a3 = factors.quadratic * rho * K_U * jnp.asarray(length)
    return a1, a2, a3


def ring_pressure_drop(
    q: Float[ArrayLike, "..."],
    q_old: Float[ArrayLike, "..."],
    area: Float[ArrayLike, "..."],
    dt: float,
    severity: Float[ArrayLike, "..."],
    length: Float[ArrayLike, "..."],
    *,
    rho: float = RHO_BLOOD,
    mu: float = MU_BLOOD,
    factors: LossFactors = PHYSICAL,
) -> Float[Array, "..."]:
    """Δp across a ring lesion (eqs. 11–12), dyn/cm².

    Arguments:
        q: Flow through the lesion now (cm³/s).
        q_old: Flow one time step earlier (for ∂q/∂t ≈ (q − q_old)/dt).
        area: Unobstructed area A_p proximal to the lesion (cm²).
        dt: Time step (s).
        severity: Area reduction in [0, 1); 0 gives no turbulent loss.
        length: Lesion length L_s (cm); 0 gives no viscous or inertial loss.
    """
    a1, a2, a3 = ring_coefficients(severity, length, rho=rho, mu=mu, factors=factors)
    q = jnp.asarray(q)
    a = jnp.asarray(area)
    return a1 * q / a**2 + a2 * jnp.abs(q) * q / a**2 + a3 * (q - q_old) / (dt * a)


def web_pressure_drop(
    q: Float[ArrayLike, "..."],
    area: Float[ArrayLike, "..."],
    k_perm: Float[ArrayLike, "..."],
    length: Float[ArrayLike, "..."],
    *,
    rho: float = RHO_BLOOD,
    mu: float = MU_BLOOD,
    g: float = G_WEB,
    factors: LossFactors = PHYSICAL,
) -> Float[Array, "..."]:
    """Δp across a web lesion (Darcy–Forchheimer, eq. 13), dyn/cm².

    Arguments:
        q: Flow (cm³/s).
        area: Lumen area where u = q/A is taken (cm²).
        k_perm: Permeability K_perm (cm²).
        length: Lesion length L_w (cm).
        g: Forchheimer material constant G (cm), K_w = G/√K_perm.
    """
    u = jnp.asarray(q) / jnp.asarray(area)
    k_w = g / jnp.sqrt(k_perm)
    inertial = jnp.abs(u) * u if factors.signed_square else u * u
    return length * (factors.linear * mu * u / k_perm + factors.quadratic * rho * k_w * inertial)


def ffr(
    p_proximal: Float[ArrayLike, "... time"],
    p_distal: Float[ArrayLike, "... time"],
    *,
    offset: float = 0.0,
) -> Float[Array, "..."]:
    """Fractional flow reserve (eq. 14): mean(p_distal + offset) / mean(p_proximal + offset).

    Arguments:
        p_proximal: Pressure just proximal to the lesion over one period (last axis).
        p_distal: Pressure just distal to it, same units.
        offset: Constant added to both before averaging (the reference's printed
            pressures include p0 = 2.22605 mmHg; pass it in the same unit).
    """
    return (jnp.mean(jnp.asarray(p_distal), axis=-1) + offset) / (
        jnp.mean(jnp.asarray(p_proximal), axis=-1) + offset
    )
