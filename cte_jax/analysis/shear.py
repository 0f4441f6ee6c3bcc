r"""Wall shear stress of the large arteries (paper eqs. 5–6).

The velocity profile of eq. 5 is flat, ū = q/A, in the core and falls linearly to
zero across a boundary layer of thickness δ = √(νT/2π) (ν = μ/ρ), so the wall shear
stress is (eq. 6)

$$ \tau = -\mu \left.\frac{\partial u_x}{\partial r}\right|_{r=R} = \mu\,\frac{\bar u}{\delta},
\qquad \bar u = q/A. $$

With μ = 0.032 g cm⁻¹ s⁻¹, ρ = 1.055 g/cm³, T = 0.85 s: δ = 0.0641 cm. τ is in
dyn/cm² (1 dyn/cm² = 0.1 Pa); it carries the sign of q. All functions are pure,
elementwise JAX functions (jit/vmap/grad); waveforms are [time, 3 (inlet, mid,
outlet), vessels] by convention but any shape works.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..units import MU_BLOOD, PERIOD, RHO_BLOOD


def boundary_layer_thickness(
    *, mu: float = MU_BLOOD, rho: float = RHO_BLOOD, period: float = PERIOD
) -> float:
    """Boundary-layer thickness δ = √(νT/2π), ν = μ/ρ (cm), below eq. 5.

    Arguments:
        mu: Dynamic viscosity μ (g cm⁻¹ s⁻¹).
        rho: Density ρ (g/cm³).
        period: Cardiac period T (s).

    Returns:
        δ in cm (0.0641 cm for the defaults).
    """
    return math.sqrt((mu / rho) * period / (2.0 * math.pi))


def wall_shear_stress(
    q: Float[ArrayLike, "..."],
    area: Float[ArrayLike, "..."],
    *,
    mu: float = MU_BLOOD,
    rho: float = RHO_BLOOD,
    period: float = PERIOD,
    delta: float | Float[ArrayLike, "..."] | None = None,
) -> Array:
    """Wall shear stress τ = μ ū/δ, ū = q/A (eq. 6), dyn/cm².

    Arguments:
        q: Flow (cm³/s), any shape (e.g. [time, 3, vessels]).
        area: Cross-sectional area (cm²), broadcastable to `q`.
        mu: Dynamic viscosity μ_la (g cm⁻¹ s⁻¹).
        rho: Density (g/cm³), for ν = μ/ρ in δ.
        period: Cardiac period T (s), for δ.
        delta: Boundary-layer thickness δ (cm) overriding √(νT/2π).

    Returns:
        τ (dyn/cm²), broadcast shape of `q` and `area`.
    """
    d = boundary_layer_thickness(mu=mu, rho=rho, period=period) if delta is None else delta
    return mu * (jnp.asarray(q) / jnp.asarray(area)) / d


def mean_wall_shear_stress(
    q: Float[ArrayLike, "T L V"],
    area: Float[ArrayLike, "T L V"],
    *,
    mu: float = MU_BLOOD,
    rho: float = RHO_BLOOD,
    period: float = PERIOD,
    delta: float | None = None,
) -> tuple[Array, Array]:
    """Time-mean wall shear stress per location and per vessel (eq. 6), dyn/cm².

    Arguments:
        q: Flow over one period (cm³/s), [time, locations, vessels].
        area: Area (cm²), same shape.
        mu: Dynamic viscosity (g cm⁻¹ s⁻¹).
        rho: Density (g/cm³).
        period: Cardiac period (s).
        delta: Boundary-layer thickness override (cm).

    Returns:
        (per_location [locations, vessels], per_vessel [vessels]): the mean of τ over
        time, and over time and the recorded locations.
    """
    tau = wall_shear_stress(q, area, mu=mu, rho=rho, period=period, delta=delta)
    per_location = jnp.mean(tau, axis=0)
    return per_location, jnp.mean(per_location, axis=0)
