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
few elementwise operations per junction.

**Lesion junctions** (DESIGN.md §5). A lumped loss Δp between the parent and every
daughter replaces item 4 by p_daughter = p_parent − Δp at n+½ and n+1, Δp evaluated
with the *parent's* boundary flow and area at the same time level:

- ring (Young–Tsai, eqs. 11–12) at a bifurcation,
  Δp = a1 q/A² + a2 |q|q/A² + a3 (q − q^n)/(Δt A), q^n the parent's boundary flow
  at n;
- web (Darcy–Forchheimer, eq. 13) at the 1-to-1 joint of a split vessel,
  Δp = c_lin u + c_quad g(u), u = q/A, g = |u|u or u².

Which loss enters the n+½ equation is a convention (`Convention.lesion_half_step`):
`"half_step"` (the reference) evaluates Δp with the parent's n+½ boundary values,
`Δp(q^{n+½}, A^{n+½})`; `"full_step"` uses the n+1 loss `Δp(q^{n+1}, A^{n+1})` in
both equations. The reference form has a window of instability: a lumped resistance
of a few characteristic impedances (R ≈ 3 ρc/A) makes a boundary mode grow
exponentially, worse at small Courant numbers (measured on a 9-vessel network, see
`tests/test_lesion_solver.py`); the full-step form is stable there.

With the parent's pressures (P^{n+1}, P^{n+½}) as the unknowns the system stays
2×2: the parent's branch values follow from them as before, hence Δp, hence the
daughters' pressures P − Δp and their branch values. The Jacobian gains the
chain-rule terms of Δp (∂Δp/∂q · ∂q_parent/∂P, ∂Δp/∂A · ∂A_parent/∂P) and is no
longer triangular; it is inverted in closed form. With zero loss coefficients it
reduces to the plain junction.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class RingLoss(eqx.Module):
    """Young–Tsai loss data of the ring junctions of one group (eqs. 11–12).

    Attributes:
        a1: Viscous coefficient (poise·cm), shape [J] (see
            [`ring_coefficients`][cte_jax.lesions.ring_coefficients]).
        a2: Turbulent coefficient (g/cm³), shape [J].
        a3: Inertial coefficient (g/cm²), shape [J].
        half_step: Evaluate the n+½ loss at the n+½ boundary values (the reference)
            instead of reusing the n+1 loss, static.
    """

    a1: Float[Array, " J"]
    a2: Float[Array, " J"]
    a3: Float[Array, " J"]
    half_step: bool = eqx.field(static=True, default=False)

    def __call__(self, q, a, q_n, tau):
        """(Δp, ∂Δp/∂q, ∂Δp/∂A) at flow q, area a (dyn/cm²); q_n: flow at n, tau: Δt."""
        qa = jnp.abs(q) * q
        inv_a = 1.0 / a
        dp = (self.a1 * q + self.a2 * qa) * inv_a * inv_a + self.a3 * (q - q_n) * inv_a / tau
        dq = (self.a1 + 2.0 * self.a2 * jnp.abs(q)) * inv_a * inv_a + self.a3 * inv_a / tau
        da = -2.0 * (self.a1 * q + self.a2 * qa) * inv_a**3 - self.a3 * (q - q_n) * inv_a**2 / tau
        return dp, dq, da


class WebLoss(eqx.Module):
    """Darcy–Forchheimer loss data of the web joints of one group (eq. 13).

    Attributes:
        linear: c_lin = f_lin μ L_w / K_perm (g cm⁻² s⁻¹ · cm … dyn s/cm³), shape [J].
        quadratic: c_quad = f_quad ρ L_w G / √K_perm (g/cm³), shape [J].
        signed_square: Inertial term |u|u (True) or u² (False, the reference), static.
        half_step: As for [`RingLoss`][cte_jax.junctions.RingLoss], static.
    """

    linear: Float[Array, " J"]
    quadratic: Float[Array, " J"]
    signed_square: bool = eqx.field(static=True, default=True)
    half_step: bool = eqx.field(static=True, default=False)

    def __call__(self, q, a, q_n, tau):
        """(Δp, ∂Δp/∂q, ∂Δp/∂A) at flow q, area a (q_n, tau unused)."""
        del q_n, tau
        u = q / a
        g = jnp.abs(u) * u if self.signed_square else u * u
        dg = 2.0 * jnp.abs(u) if self.signed_square else 2.0 * u
        dp = self.linear * u + self.quadratic * g
        slope = self.linear + self.quadratic * dg
        return dp, slope / a, -slope * u / a


def area_of_pressure(p, a0, ehr):
    """A(p) = A0 (1 + 3p/(4 Eh/r0))² and dA/dp (eq. 7 inverted), p elastic (dyn/cm²)."""
    s = 1.0 + 0.75 * p / ehr
    return a0 * s * s, a0 * 1.5 * s / ehr


def _branches(p, ph, *, q_old, a_old, q_half, a_half, r2_half, s_half, theta, s, a0, ehr,
              fv, fb, rho, dt):
    """Branch values and their derivatives at per-branch pressures p (n+1), ph (n+½)."""
    a1, da1 = area_of_pressure(p, a0, ehr)
    qg = q_half - (a1 - a_old) / (s * theta)
    dqg = -da1 / (s * theta)
    ahh, dahh = area_of_pressure(ph, a0, ehr)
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
    return dict(
        a1=a1, da1=da1, qb=0.5 * (q_half + qg), dqb=0.5 * dqg, ahh=ahh, dahh=dahh,
        q1=q1, e=dq1_dqg * dqg, f=dq1_dag * dag,
    )  # fmt: skip


def _make_system(arrays, sign, rho, dt, loss):
    """The residual/Jacobian function (P, P½) → (q1, a1, G1, G2, J) of one junction group."""
    s = sign[None, :]
    kw = dict(arrays, s=s, rho=rho, dt=dt)
    q_old = arrays["q_old"]

    if loss is None:

        def system(p, ph):
            b = _branches(p[:, None], ph[:, None], **kw)
            g1 = jnp.sum(s * b["qb"], axis=1)
            g2 = jnp.sum(s * b["q1"], axis=1)
            j11 = jnp.sum(s * b["dqb"], axis=1)
            j21 = jnp.sum(s * b["e"], axis=1)
            j22 = jnp.sum(s * b["f"], axis=1)
            return b["q1"], b["a1"], g1, g2, (j11, jnp.zeros_like(j11), j21, j22)

    else:
        par_kw = {k: (v[:, :1] if getattr(v, "ndim", 0) == 2 else v) for k, v in kw.items()}
        dau_kw = {k: (v[:, 1:] if getattr(v, "ndim", 0) == 2 else v) for k, v in kw.items()}
        q_n = q_old[:, 0]

        def system(p, ph):
            b0 = {k: v[:, 0] for k, v in _branches(p[:, None], ph[:, None], **par_kw).items()}
            d1, d1_q, d1_a = loss(b0["q1"], b0["a1"], q_n, dt)
            pd = p - d1
            pd_p = 1.0 - (d1_q * b0["e"] + d1_a * b0["da1"])
            pd_ph = -d1_q * b0["f"]
            if loss.half_step:  # Δp(q^{n+½}, A^{n+½}) at n+½ (the reference)
                dh, dh_q, dh_a = loss(b0["qb"], b0["ahh"], q_n, dt)
                phd = ph - dh
                phd_p = -dh_q * b0["dqb"]
                phd_ph = 1.0 - dh_a * b0["dahh"]
            else:  # the n+1 loss in both equations
                phd = ph - d1
                phd_p = pd_p - 1.0
                phd_ph = 1.0 + pd_ph
            bd = _branches(pd[:, None], phd[:, None], **dau_kw)
            sd, s0 = s[:, 1:], s[0, 0]
            g1 = s0 * b0["qb"] + jnp.sum(sd * bd["qb"], axis=1)
            g2 = s0 * b0["q1"] + jnp.sum(sd * bd["q1"], axis=1)
            sdqb = jnp.sum(sd * bd["dqb"], axis=1)
            se = jnp.sum(sd * bd["e"], axis=1)
            sf = jnp.sum(sd * bd["f"], axis=1)
            j11 = s0 * b0["dqb"] + sdqb * pd_p
            j12 = sdqb * pd_ph
            j21 = s0 * b0["e"] + se * pd_p + sf * phd_p
            j22 = s0 * b0["f"] + se * pd_ph + sf * phd_ph
            q1 = jnp.concatenate([b0["q1"][:, None], bd["q1"]], axis=1)
            a1 = jnp.concatenate([b0["a1"][:, None], bd["a1"]], axis=1)
            return q1, a1, g1, g2, (j11, j12, j21, j22)

    return system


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
    loss: RingLoss | WebLoss | None = None,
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
        p_guess, ph_guess: Initial guesses of P^{n+1}, P^{n+½} (elastic, dyn/cm²) — the
            parent's pressures at a lesion junction.
        n_iter: Number of Newton iterations (static).
        loss: Lumped loss between the parent and every daughter
            ([`RingLoss`][cte_jax.junctions.RingLoss] or
            [`WebLoss`][cte_jax.junctions.WebLoss], one entry per junction), or None
            for pressure continuity.

    Returns:
        (q_new [J, B], a_new [J, B], P, P_half, residual [J]) where P, P_half are the
        parent's pressures and the residual is max(|G_1|, |G_2|) in ml/s at the
        returned solution.
    """
    system = _make_system(
        dict(q_old=q_old, a_old=a_old, q_half=q_half, a_half=a_half, r2_half=r2_half,
             s_half=s_half, theta=theta, a0=a0, ehr=ehr, fv=fv, fb=fb),
        sign, rho, dt, loss,
    )  # fmt: skip
    p, ph = p_guess, ph_guess
    for _ in range(n_iter):
        _, _, g1, g2, (j11, j12, j21, j22) = system(p, ph)
        if loss is None:
            # Jacobian [[j11, 0], [j21, j22]] (G_1 does not depend on P^{n+½}).
            dp = -g1 / j11
            dph = -(g2 + j21 * dp) / j22
        else:
            det = j11 * j22 - j12 * j21
            dp = (j12 * g2 - j22 * g1) / det
            dph = (j21 * g1 - j11 * g2) / det
        p = p + dp
        ph = ph + dph
    q1, a1, g1, g2, _ = system(p, ph)
    resid = jnp.maximum(jnp.abs(g1), jnp.abs(g2))
    return q1, a1, p, ph, resid


def junction_system(
    p: Float[Array, " J"],
    ph: Float[Array, " J"],
    *,
    sign: Float[Array, " B"],
    rho: float,
    dt: float,
    loss: RingLoss | WebLoss | None = None,
    **arrays: Array,
) -> tuple[Array, Array, Array, tuple[Array, Array, Array, Array]]:
    """Residuals (G_1, G_2) and the analytic Jacobian at given parent pressures.

    For tests and diagnostics; [`solve_junctions`][cte_jax.junctions.solve_junctions]
    iterates on exactly this system.

    Arguments:
        p, ph: Parent pressures P^{n+1}, P^{n+½} (elastic, dyn/cm²), shape [J].
        sign, rho, dt, loss: As for `solve_junctions`.
        **arrays: `q_old, a_old, q_half, a_half, r2_half, s_half, theta, a0, ehr, fv, fb`
            as for `solve_junctions`.

    Returns:
        (G_1, G_2, a_new [J, B], (J11, J12, J21, J22)), J_ik = ∂G_i/∂(P, P^{n+½})_k.
    """
    system = _make_system(arrays, sign, rho, dt, loss)
    _, a1, g1, g2, jac = system(p, ph)
    return g1, g2, a1, jac
