r"""Junction boundary conditions: joints, bifurcations, trifurcations (DESIGN.md §3).

The reference (ghost-point) formulation has, per branch b of a junction, six
unknowns: the boundary q, A at n+1 and at n+½ and the ghost half-point q_g, A_g at
n+½ just outside the vessel (x_{N+½} for the parent, x_{−½} for a daughter). Its
equations are

1. the Lax–Wendroff full step at the boundary point with the ghost flux,
   A_b^{n+1} = A_b^n − s_b θ_b (q_{g,b} − q_{h,b}) and
   q_b^{n+1} = q_b^n − s_b θ_b (R_2(q_g, A_g) − R_{2,h}) + (Δt/2)(S(q_g, A_g) + S_h),
2. "boundary value at n+½ = average of the neighbouring half point and the ghost",
   q_b^{n+½} = (q_{h,b} + q_{g,b})/2, A_b^{n+½} = (A_{h,b} + A_{g,b})/2,
3. flow conservation Σ_b s_b q_b = 0 at n+½ and n+1,
4. pressure continuity p_parent = p_daughter at n+½ and n+1,

with s_b = +1 for the parent (outlet end) and −1 for the daughters (inlet end),
θ_b = Δt/h_b and (q_h, A_h, R_{2,h}, S_h) the adjacent interior half-point values.

Equations 1–2 give every branch value explicitly once the two junction pressures
P^{n+1} and P^{n+½} are known (A = A(P) inverts eq. 7), so the 6(n+1)-dimensional
system reduces *exactly* to two scalar unknowns per junction, (P^{n+1}, P^{n+½}),
and the two conservation residuals

    G_1(P) = Σ_b s_b q_b^{n+½},   G_2(P, P^{n+½}) = Σ_b s_b q_b^{n+1}.

This is solved by a fixed number of Newton iterations with the analytic 2×2
Jacobian, batched over all junctions of one kind (joint, bifurcation,
trifurcation). The solution is the reference's (same equations); the cost is a
few elementwise operations per junction. Lumped lesion losses (Δp in item 4)
enter later as extra terms of the same 2×2 system.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def area_of_pressure(p, a0, ehr):
    """A(p) = A0 (1 + 3p/(4 Eh/r0))² and dA/dp (eq. 7 inverted), p elastic (dyn/cm²)."""
    s = 1.0 + 0.75 * p / ehr
    return a0 * s * s, a0 * 1.5 * s / ehr


def solve_junctions(
    *,
    q_old: Float[Array, "J B"],
    a_old: Float[Array, "J B"],
    q_half: Float[Array, "J B"],
    a_half: Float[Array, "J B"],
    r2_half: Float[Array, "J B"],
    s_half: Float[Array, "J B"],
    theta: Float[Array, "J B"],
    sign: Float[Array, " B"],
    a0: Float[Array, "J B"],
    ehr: Float[Array, "J B"],
    fv: Float[Array, "J B"],
    fb: Float[Array, "J B"],
    rho: float,
    dt: float,
    p_guess: Float[Array, " J"],
    ph_guess: Float[Array, " J"],
    n_iter: int,
) -> tuple[Array, Array, Array, Array, Array]:
    """Solve all junctions of one kind (B = 1 + number of daughters branches).

    Arguments:
        q_old, a_old: Boundary values at time n (ml/s, cm²), branch 0 the parent.
        q_half, a_half: Adjacent interior half-point values at n+½.
        r2_half, s_half: Momentum flux q²/A + B(A) and source S at those half points.
        theta: Δt/h of each branch's vessel.
        sign: +1 for the parent, −1 for daughters, shape [B].
        a0, ehr, fv, fb: Wall and friction parameters of each branch's vessel.
        rho: Density (g/cm³). dt: time step (s).
        p_guess, ph_guess: Initial guesses of P^{n+1}, P^{n+½} (elastic, dyn/cm²).
        n_iter: Number of Newton iterations (static).

    Returns:
        (q_new [J, B], a_new [J, B], P, P_half, residual [J]) where the residual is
        max(|G_1|, |G_2|) in ml/s at the returned solution.
    """
    s = sign[None, :]

    def branches(p, ph):
        a1, da1 = area_of_pressure(p[:, None], a0, ehr)
        qg = q_half - (a1 - a_old) / (s * theta)
        dqg = -da1 / (s * theta)
        ahh, dahh = area_of_pressure(ph[:, None], a0, ehr)
        ag = 2.0 * ahh - a_half
        dag = 2.0 * dahh
        sq_ag = jnp.sqrt(ag)
        bflux = (4.0 / 9.0) * ehr / rho * (ag * sq_ag / jnp.sqrt(a0) - a0)
        c2 = (2.0 / 3.0) * ehr / rho * jnp.sqrt(ag / a0)
        fric = fv + fb * sq_ag
        r2g = qg * qg / ag + bflux
        sg = -fric * qg / ag
        q1 = q_old - s * theta * (r2g - r2_half) + 0.5 * dt * (sg + s_half)
        dq1_dqg = -s * theta * (2.0 * qg / ag) - 0.5 * dt * fric / ag
        dq1_dag = -s * theta * (c2 - (qg / ag) ** 2) + 0.5 * dt * (
            fv * qg / (ag * ag) + 0.5 * fb * qg / (ag * sq_ag)
        )
        g1 = jnp.sum(s * 0.5 * (q_half + qg), axis=1)
        g2 = jnp.sum(s * q1, axis=1)
        j11 = jnp.sum(s * 0.5 * dqg, axis=1)
        j21 = jnp.sum(s * dq1_dqg * dqg, axis=1)
        j22 = jnp.sum(s * dq1_dag * dag, axis=1)
        return a1, q1, g1, g2, j11, j21, j22

    p, ph = p_guess, ph_guess
    for _ in range(n_iter):
        _, _, g1, g2, j11, j21, j22 = branches(p, ph)
        # Jacobian [[j11, 0], [j21, j22]] (G_1 does not depend on P^{n+½}).
        dp = -g1 / j11
        dph = -(g2 + j21 * dp) / j22
        p = p + dp
        ph = ph + dph
    a1, q1, g1, g2, *_ = branches(p, ph)
    resid = jnp.maximum(jnp.abs(g1), jnp.abs(g2))
    return q1, a1, p, ph, resid
