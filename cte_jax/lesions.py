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

**Lesions in a model**: [`RingLesions`][cte_jax.lesions.RingLesions] and
[`WebLesions`][cte_jax.lesions.WebLesions] are pytrees held by the
[`Model`][cte_jax.Model]: the lesion sites (vessel indices) and their positions in
the input lesion list are static; severity, K_perm and lengths are dynamic,
differentiable, vmappable leaves. The solver puts the ring loss into the
pressure-continuity equations of the bifurcation at the ring vessel's outlet and the
web loss into the 1-to-1 joint between the two segments of a webbed vessel
([`cte_jax.junctions`][cte_jax.junctions]).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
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


def ring_length(
    severity: Float[ArrayLike, "..."],
    vessel_length: Float[ArrayLike, "..."],
    rule: Literal["severity_scaled", "quarter"] = "severity_scaled",
) -> Float[Array, "..."]:
    """Ring-lesion length L_s (cm) from its severity and the vessel length L.

    Arguments:
        severity: Area reduction in [0, 1).
        vessel_length: Length L of the (unshortened) lesion vessel (cm).
        rule: `"severity_scaled"`: L_s = 0.25·severity·L (the reference driver; zero
            severity gives no lesion); `"quarter"`: L_s = L/4 (paper Table 3).

    Returns:
        L_s (cm), differentiable in both arguments.
    """
    L = jnp.asarray(vessel_length, dtype=float)
    if rule == "severity_scaled":
        return 0.25 * jnp.asarray(severity, dtype=float) * L
    if rule == "quarter":
        return 0.25 * L + 0.0 * jnp.asarray(severity, dtype=float)
    raise ValueError(f"unknown ring length rule {rule!r}; use 'severity_scaled' or 'quarter'")


class RingLesions(eqx.Module):
    """Ring-like (Young–Tsai) lesions of a model, one entry per lesion.

    Each sits at the outlet of its vessel, in front of the bifurcation there; its
    loss (eqs. 11–12) enters the pressure-continuity equations to both daughters.

    Attributes:
        vessel: Model vessel of each lesion (its outlet must be a bifurcation), static.
        index: Position of each lesion in the input lesion list (for reporting in
            input order), static.
        severity: Area reduction 1 − A_s/A_p in [0, 1), shape [R].
        length: Lesion length L_s (cm), shape [R].
        vessel_length: Length L of the vessel before any shortening (cm), shape [R]; the
            reference of the length rule (L_s = 0.25·severity·L).
    """

    severity: Float[Array, " R"]
    length: Float[Array, " R"]
    vessel_length: Float[Array, " R"]
    vessel: tuple[int, ...] = eqx.field(static=True, default=())
    index: tuple[int, ...] = eqx.field(static=True, default=())

    @classmethod
    def build(
        cls,
        vessel: tuple[int, ...] | list[int],
        severity: Float[ArrayLike, " R"],
        length: Float[ArrayLike, " R"],
        vessel_length: Float[ArrayLike, " R"],
        index: tuple[int, ...] | list[int] | None = None,
    ) -> RingLesions:
        """Build from sequences (index defaults to 0, 1, …).

        Raises:
            ValueError: if the array lengths differ from the number of vessels.
        """
        vessel = tuple(int(v) for v in vessel)
        arrs = [jnp.asarray(x, dtype=float).reshape(-1) for x in (severity, length, vessel_length)]
        for name, a in zip(("severity", "length", "vessel_length"), arrs, strict=True):
            if a.shape != (len(vessel),):
                raise ValueError(f"ring lesions: {name} has {a.shape[0]} entries for {len(vessel)} vessels")
        idx = tuple(range(len(vessel))) if index is None else tuple(int(i) for i in index)
        return cls(*arrs, vessel=vessel, index=idx)

    @property
    def n(self) -> int:
        """Number of ring lesions R."""
        return len(self.vessel)


class WebLesions(eqx.Module):
    """Web-like (Darcy–Forchheimer) lesions of a model, one entry per lesion.

    A webbed vessel is two segments joined 1-to-1; the loss (eq. 13), with u = q/A at
    the first segment's outlet, enters the joint's pressure-continuity equations.

    Attributes:
        vessel: First segment of each webbed vessel (the parent of its 1-to-1 joint),
            static.
        index: Position of each lesion in the input lesion list, static.
        k_perm: Permeability K_perm (cm²), shape [W].
        length: Lesion length L_w (cm), shape [W].
    """

    k_perm: Float[Array, " W"]
    length: Float[Array, " W"]
    vessel: tuple[int, ...] = eqx.field(static=True, default=())
    index: tuple[int, ...] = eqx.field(static=True, default=())

    @classmethod
    def build(
        cls,
        vessel: tuple[int, ...] | list[int],
        k_perm: Float[ArrayLike, " W"],
        length: Float[ArrayLike, " W"],
        index: tuple[int, ...] | list[int] | None = None,
    ) -> WebLesions:
        """Build from sequences (index defaults to 0, 1, …).

        Raises:
            ValueError: if the array lengths differ from the number of vessels.
        """
        vessel = tuple(int(v) for v in vessel)
        arrs = [jnp.asarray(x, dtype=float).reshape(-1) for x in (k_perm, length)]
        for name, a in zip(("k_perm", "length"), arrs, strict=True):
            if a.shape != (len(vessel),):
                raise ValueError(f"web lesions: {name} has {a.shape[0]} entries for {len(vessel)} vessels")
        idx = tuple(range(len(vessel))) if index is None else tuple(int(i) for i in index)
        return cls(*arrs, vessel=vessel, index=idx)

    @property
    def n(self) -> int:
        """Number of web lesions W."""
        return len(self.vessel)


def check_lesions(
    topology, rings: RingLesions | None, webs: WebLesions | None
) -> None:
    """Pre-trace checks of a model's lesions against its topology.

    Arguments:
        topology: The model network's [`Topology`][cte_jax.Topology].
        rings, webs: The model's lesions (or None).

    Raises:
        ValueError: naming the lesion, for a vessel outside the network, a ring whose
            vessel's outlet is not a bifurcation (e.g. a terminal), a web whose vessel is
            not joined 1-to-1 to a second segment, two lesions on one junction, and —
            when the values are concrete — a severity outside [0, 1), a non-positive
            K_perm, or a negative length.
    """
    labels = topology.labels
    seen: dict[int, str] = {}
    for kind, les in (("ring", rings), ("web", webs)):
        if les is None:
            continue
        need = 2 if kind == "ring" else 1
        for k, v in enumerate(les.vessel):
            where = f"{kind} lesion {k} (input lesion {les.index[k]})"
            if not 0 <= v < topology.n_vessels:
                raise ValueError(f"{where}: vessel {v} is not in the {topology.n_vessels}-vessel network")
            nd = len(topology.daughters[v])
            if nd != need:
                what = "a terminal" if nd == 0 else f"a junction with {nd} daughters"
                site = "a bifurcation" if kind == "ring" else "a 1-to-1 joint (split vessel)"
                raise ValueError(f"{where}: the outlet of vessel {labels[v]} is {what}, not {site}")
            if v in seen:
                raise ValueError(f"{where}: vessel {labels[v]} already carries {seen[v]}")
            seen[v] = where
        values = [les.severity, les.length] if kind == "ring" else [les.k_perm, les.length]
        try:
            vals = [np.asarray(x, dtype=float) for x in values]
        except Exception:  # traced: checked at run time through the status
            continue
        if kind == "ring":
            bad = np.flatnonzero(~((vals[0] >= 0.0) & (vals[0] < 1.0)))
            if bad.size:
                k = int(bad[0])
                raise ValueError(f"ring lesion {k}: severity {vals[0][k]} is outside [0, 1)")
        else:
            bad = np.flatnonzero(~(vals[0] > 0.0))
            if bad.size:
                k = int(bad[0])
                raise ValueError(f"web lesion {k}: K_perm {vals[0][k]} cm² must be positive")
        bad = np.flatnonzero(~(vals[1] >= 0.0))
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"{kind} lesion {k}: length {vals[1][k]} cm must be non-negative")
