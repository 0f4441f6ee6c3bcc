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

The code follows these steps: `_branches` (items 1–2: branch values from the
junction pressures), `_plain_system` / `_lossy_system` (residual assembly, items
3–4, and the analytic Jacobian), `_plain_newton` / `_lossy_newton` with
`_damped_newton_step` and `_newton_direction` (the Newton updates), `_plain_tangent`
/ `_lossy_tangent` with `_root` (the implicit derivative), and `_solve_plain` /
`_solve_lossy`, which [`solve_junctions`][cte_jax.junctions.solve_junctions]
dispatches to.

**Derivatives.** By default the root is differentiated by the implicit function
theorem, not through the iterations: the solve is a `jax.custom_jvp` function of the
junction's inputs θ whose tangent is ẋ = −J(x*)⁻¹ (∂R/∂θ) θ̇ at the computed root x*,
with the same analytic Jacobian. Reverse mode then records one residual evaluation
per solve (not every iteration and line-search trial), the derivative is that of the
exact root, and the loop need not be differentiable — so lesion junctions may leave
it once converged (`stop_rtol`).

**Lesion junctions** (DESIGN.md §5). A lumped loss Δp between the parent and every
daughter replaces item 4 by p_daughter = p_parent − Δp at n+½ and n+1, Δp evaluated
with the *parent's* boundary flow and area at the same time level:

- ring (Young–Tsai, eqs. 11–12) at a bifurcation,
  Δp = a1 q/A² + a2 |q|q/A² + a3 (q − q^n)/(Δt A), q^n the parent's boundary flow
  at n;
- web (Darcy–Forchheimer, eq. 13) at the 1-to-1 joint of a split vessel,
  Δp = c_lin u + c_quad g(u), u = q/A, g = |u|u or u².

Which loss enters the n+½ equation is a convention (`Convention.lesion_half_step`):
`"full_step"` uses the n+1 loss Δp(q^{n+1}, A^{n+1}) in both equations (default of
both conventions); `"half_step"` evaluates it with the parent's n+½ boundary values
Δp(q^{n+½}, A^{n+½}), as the reference's source reads. Solved exactly, the half-step
form has a window of linear instability: since q^{n+½} = (q_h + q_g)/2 and
q_g = q_h − (A^{n+1} − A^n)/θ, the n+½ pressure drop feeds back on P^{n+1} with gain
≈ R·(dA/dp)/(2θ), and a boundary mode grows when the lesion resistance R is near
2·CFL·ρc/A (measured: eigenvalue 1.066 per step at R ≈ 1.3 ρc/A, CFL 0.48; the
reference's case (a) blows up at step ≈ 700 at web 13). The full-step form has no
such window and reproduces the reference's case-(a) outputs to 1e-5 mmHg.

With the parent's pressures (P^{n+1}, P^{n+½}) as the unknowns the system would stay
2×2 (the parent's branch values follow from them, hence Δp, hence the daughters'
pressures P − Δp), but that reduced Newton is badly conditioned when the ring's
inertial term dominates (a3/(Δt A) is up to ~10⁶ g cm⁻⁴ s⁻¹ in case (a), ~300 ρc/A):
the daughters' pressures then hinge on tiny changes of the parent's flow. The lesion
junctions therefore carry the parent's flows (Q, Q½) at n+1 and n+½ as two more
unknowns, with residuals Q − q_parent^{n+1}(P, P½) and Q½ − q_parent^{n+½}(P): the
4×4 analytic Jacobian has two linear rows, eliminated in closed form to a 2×2 solve;
a line search over a few fixed step fractions (evaluated at once) guards each step;
and the previous step's (P, P½, Q, Q½) start the iteration (the lesion flow changes
slowly). At a root this is exactly the reduced system; with zero loss coefficients
the daughters' pressures equal the parent's and the plain junction's solution
results.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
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
        inv_a2 = inv_a * inv_a
        visc = (self.a1 * q + self.a2 * qa) * inv_a2
        inert = self.a3 * (1.0 / tau) * inv_a
        dp = visc + inert * (q - q_n)
        dq = (self.a1 + 2.0 * self.a2 * jnp.abs(q)) * inv_a2 + inert
        da = -(2.0 * visc + inert * (q - q_n)) * inv_a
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
        inv_a = 1.0 / a
        u = q * inv_a
        g = jnp.abs(u) * u if self.signed_square else u * u
        dg = 2.0 * jnp.abs(u) if self.signed_square else 2.0 * u
        dp = self.linear * u + self.quadratic * g
        slope = (self.linear + self.quadratic * dg) * inv_a
        return dp, slope, -slope * u


def area_of_pressure(p, a0, ehr):
    """A(p) = A0 (1 + 3p/(4 Eh/r0))² and dA/dp (eq. 7 inverted), p elastic (dyn/cm²).

    Multiplies by 1/(Eh/r0), a loop invariant that XLA hoists out of the time loop.
    """
    r_ehr = 1.0 / ehr
    s = 1.0 + 0.75 * p * r_ehr
    return a0 * s * s, 1.5 * a0 * r_ehr * s


def _branches(p, ph, *, q_old, a_old, q_half, a_half, r2_half, s_half, theta, s, a0, ehr,
              fv, fb, rho, dt):
    """Branch values and their derivatives at per-branch pressures p (n+1), ph (n+½).

    Written with one division and one square root per branch and call (1/A_g and
    √A_g; the reciprocals of the parameters are loop invariants that XLA hoists out
    of the time loop): at ~300 junction branches solved 4–7 times per step, the
    divisions of the direct form cost more than the Lax–Wendroff interior.
    """
    r_st = 1.0 / (s * theta)
    r_sa0 = 1.0 / jnp.sqrt(a0)
    a1, da1 = area_of_pressure(p, a0, ehr)
    qg = q_half - (a1 - a_old) * r_st
    dqg = -da1 * r_st
    ahh, dahh = area_of_pressure(ph, a0, ehr)
    ag = 2.0 * ahh - a_half
    dag = 2.0 * dahh
    sq_ag = jnp.sqrt(ag)
    r_ag = 1.0 / ag
    u = qg * r_ag
    kb = (4.0 / 9.0) * ehr / rho
    bflux = kb * (ag * sq_ag * r_sa0 - a0)
    c2 = (2.0 / 3.0) * ehr / rho * sq_ag * r_sa0
    fric = fv + fb * sq_ag
    r2g = qg * u + bflux
    sg = -fric * u
    q1 = q_old - s * theta * (r2g - r2_half) + 0.5 * dt * (sg + s_half)
    dq1_dqg = -s * theta * (2.0 * u) - 0.5 * dt * fric * r_ag
    # ∂S/∂A_g = q (f_v + ½ f_b √A_g) / A_g².
    dq1_dag = -s * theta * (c2 - u * u) + 0.5 * dt * (u * r_ag) * (fv + 0.5 * fb * sq_ag)
    return dict(
        a1=a1, da1=da1, qb=0.5 * (q_half + qg), dqb=0.5 * dqg, ahh=ahh, dahh=dahh,
        q1=q1, e=dq1_dqg * dqg, f=dq1_dag * dag,
    )  # fmt: skip


def _plain_system(arrays, sign, rho, dt, offset=None):
    """(P, P½) → (q1, a1, G1, G2, J) of a junction group with pressure continuity.

    With `offset` [J, B] the branch pressures are P − offset (total-pressure
    continuity with a lagged dynamic pressure, see `solve_junctions`).
    """
    s = sign[None, :]
    kw = dict(arrays, s=s, rho=rho, dt=dt)
    off = 0.0 if offset is None else offset

    def system(p, ph):
        b = _branches(p[:, None] - off, ph[:, None] - off, **kw)
        g1 = jnp.sum(s * b["qb"], axis=1)
        g2 = jnp.sum(s * b["q1"], axis=1)
        j11 = jnp.sum(s * b["dqb"], axis=1)
        j21 = jnp.sum(s * b["e"], axis=1)
        j22 = jnp.sum(s * b["f"], axis=1)
        return b["q1"], b["a1"], g1, g2, (j11, jnp.zeros_like(j11), j21, j22)

    return system


def _lossy_system(arrays, sign, rho, dt, loss, offset=None):
    """x = (P, P½, Q, Q½) → (q1, a1, R [..., J, 4], J [..., J, 4, 4]) of a lesion group.

    Augmented form: Q and Q½ stand for the parent's boundary flow at n+1 and n+½ in
    the loss; R3 = Q − q1_parent(P, P½) and R4 = Q½ − q½_parent(P) close the system.
    At a root it is the reduced system (daughter pressures P − Δp), but Newton on it
    is much better conditioned when the loss is inertia-dominated (the reduced 2×2
    Jacobian nearly cancels there). Leading batch axes of the unknowns are allowed
    (used by the line search).
    """
    s = sign[None, :]
    kw = dict(arrays, s=s, rho=rho, dt=dt)
    par = {k: (v[:, :1] if getattr(v, "ndim", 0) == 2 else v) for k, v in kw.items()}
    dau = {k: (v[:, 1:] if getattr(v, "ndim", 0) == 2 else v) for k, v in kw.items()}
    q_n = arrays["q_old"][:, 0]
    s0, sd = sign[0], s[:, 1:]
    # Total-pressure continuity: the branch pressures are P − offset (constant in P).
    off0 = 0.0 if offset is None else offset[:, 0]
    offd = 0.0 if offset is None else offset[:, 1:] - offset[:, :1]

    def system(p, ph, q, qh):
        p, ph = p - off0, ph - off0
        b0 = {k: v[..., 0] for k, v in _branches(p[..., None], ph[..., None], **par).items()}
        d1, d1_q, d1_a = loss(q, b0["a1"], q_n, dt)
        pd = p - d1
        pd_p = 1.0 - d1_a * b0["da1"]
        pd_q = -d1_q
        zero = jnp.zeros_like(p)
        if loss.half_step:  # Δp(Q½, A½) at n+½ (the reference)
            dh, dh_q, dh_a = loss(qh, b0["ahh"], q_n, dt)
            phd = ph - dh
            phd_p, phd_ph, phd_q, phd_qh = zero, 1.0 - dh_a * b0["dahh"], zero, -dh_q
        else:  # the n+1 loss in both equations
            phd = ph - d1
            phd_p, phd_ph, phd_q, phd_qh = pd_p - 1.0, jnp.ones_like(p), pd_q, zero
        bd = _branches(pd[..., None] - offd, phd[..., None] - offd, **dau)
        sqb = jnp.sum(sd * bd["dqb"], axis=-1)
        se = jnp.sum(sd * bd["e"], axis=-1)
        sf = jnp.sum(sd * bd["f"], axis=-1)
        r = jnp.stack(
            [
                s0 * b0["qb"] + jnp.sum(sd * bd["qb"], axis=-1),
                s0 * b0["q1"] + jnp.sum(sd * bd["q1"], axis=-1),
                q - b0["q1"],
                qh - b0["qb"],
            ],
            axis=-1,
        )
        one = jnp.ones_like(p)
        jac = jnp.stack(
            [
                jnp.stack([s0 * b0["dqb"] + sqb * pd_p, zero, sqb * pd_q, zero], axis=-1),
                jnp.stack(
                    [
                        s0 * b0["e"] + se * pd_p + sf * phd_p,
                        s0 * b0["f"] + sf * phd_ph,
                        se * pd_q + sf * phd_q,
                        sf * phd_qh,
                    ],
                    axis=-1,
                ),
                jnp.stack([-b0["e"], -b0["f"], one, zero], axis=-1),
                jnp.stack([-b0["dqb"], zero, zero, one], axis=-1),
            ],
            axis=-2,
        )
        q1 = jnp.concatenate([b0["q1"][..., None], bd["q1"]], axis=-1)
        a1 = jnp.concatenate([b0["a1"][..., None], bd["a1"]], axis=-1)
        return q1, a1, r, jac, b0

    return system


LINE_SEARCH = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
"""Step fractions tried (all at once) by the lesion-junction Newton's line search."""


def _newton_direction(r, jac):
    """Newton step (dp, dph, dq, dqh) of the augmented 4×4 system (rows 3–4 eliminated)."""
    # Rows 3–4 are linear in (Q, Q½): dQ = −R3 + c3p dp + c3h dph, dQ½ = −R4 + c4p dp.
    c3p, c3h, c4p = -jac[:, 2, 0], -jac[:, 2, 1], -jac[:, 3, 0]
    a11 = jac[:, 0, 0] + jac[:, 0, 2] * c3p
    a12 = jac[:, 0, 2] * c3h
    a21 = jac[:, 1, 0] + jac[:, 1, 2] * c3p + jac[:, 1, 3] * c4p
    a22 = jac[:, 1, 1] + jac[:, 1, 2] * c3h
    b1 = -r[:, 0] + jac[:, 0, 2] * r[:, 2]
    b2 = -r[:, 1] + jac[:, 1, 2] * r[:, 2] + jac[:, 1, 3] * r[:, 3]
    inv_det = 1.0 / (a11 * a22 - a12 * a21)
    dp = (b1 * a22 - a12 * b2) * inv_det
    dph = (a11 * b2 - a21 * b1) * inv_det
    return dp, dph, -r[:, 2] + c3p * dp + c3h * dph, -r[:, 3] + c4p * dp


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
    q_guess: Float[Array, "2 J"] | None = None,
    offset: Float[Array, "J B"] | None = None,
    implicit: bool = True,
    stop_rtol: float = 0.0,
) -> tuple[Array, Array, Array, Array, Array, Array]:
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
            for pressure continuity. With a loss the parent's flows at n+1 and n+½
            are carried as two more unknowns (4×4 Newton, reduced to 2×2 by
            eliminating their two linear rows) with a line search over
            [`LINE_SEARCH`][cte_jax.junctions.LINE_SEARCH].
        q_guess: With a loss: initial guess of the parent's flows (Q, Q½) at n+1 and
            n+½, shape [2, J] — the previous step's (an inertia-dominated lesion
            changes its flow slowly, so this is a far better start than the branch
            values at the pressure guess); default those branch values.
        offset: Per-branch pressure offsets (dyn/cm²): branch b's pressure is
            P − offset_b. With offset_b = ½ρ(u_b^n)², u the branch's boundary velocity at
            time n, the junction conserves total pressure p + ½ρu² (lagged one step)
            instead of static pressure — the energy-consistent condition
            (`Convention.junction_pressure = "total"`); P, P½ are then the (parent's)
            total pressures. None: static-pressure continuity (the reference).
        implicit: Differentiate the solution by the implicit function theorem
            (static): the root is a `jax.custom_jvp` function of the inputs whose
            tangent is −J(x*)⁻¹ ∂R/∂θ at the computed root x* (the guesses get
            none), so the forward pass runs the iterations alone and the reverse
            sweep costs one residual evaluation instead of every iteration (and, at
            a lesion junction, every line-search trial). It is the derivative of the
            exact root and differs from differentiating the unrolled iterations by
            terms of the order of the residual left after them. False:
            differentiate the unrolled iterations.
        stop_rtol: With a loss and `implicit`: stop the lesion iterations (at most
            `n_iter`, at least one) once every junction's flow residual is at most
            `stop_rtol` × its flow scale (max|q_old| + max|q_half|, ml/s); 0: always
            `n_iter` iterations (static). Ignored without `implicit`.

    Returns:
        (q_new [J, B], a_new [J, B], P, P_half, residual [J], Q [2, J]) where P,
        P_half are the parent's pressures, the residual is the largest flow residual
        (ml/s) at the returned solution (conservation at n+½ and n+1; with a loss also
        the consistency of the two flow unknowns) and Q the parent's flows (Q, Q½) at
        n+1 and n+½ (the next step's `q_guess`).
    """
    arrays = dict(q_old=q_old, a_old=a_old, q_half=q_half, a_half=a_half, r2_half=r2_half,
                  s_half=s_half, theta=theta, a0=a0, ehr=ehr, fv=fv, fb=fb)  # fmt: skip
    # Everything the residual depends on (traced under vmap/grad): the root's inputs.
    # (`jax.custom_jvp` must not close over traced values, so the signs travel too.)
    params = dict(arrays=arrays, offset=offset, loss=loss, rho=rho, dt=dt, sign=sign)
    if loss is None:
        return _solve_plain(params, p_guess, ph_guess, n_iter=n_iter, implicit=implicit)
    if q_guess is None:
        q_guess = _parent_flow_guess(params, p_guess, ph_guess)
    # Without the implicit derivative the loop must stay reverse-differentiable.
    stop_rtol = stop_rtol if implicit else 0.0
    return _solve_lossy(
        params, p_guess, ph_guess, q_guess, n_iter=n_iter, implicit=implicit,
        stop_rtol=stop_rtol,
    )  # fmt: skip


# ----------------------------------------------------------------------------------
# Plain junctions: 2×2 Newton on (P^{n+1}, P^{n+½}) (eqs. 9–10)


def _plain_of(prm: dict) -> Callable:
    """The plain-junction system (P, P½) → (q1, a1, G1, G2, J) of the root's inputs."""
    return _plain_system(prm["arrays"], prm["sign"], prm["rho"], prm["dt"], prm["offset"])


def _plain_newton(prm: dict, x: Array, *, n_iter: int) -> Array:
    """`n_iter` Newton iterations on (G1, G2) = 0 from x = (P, P½) [2, J] (dyn/cm²).

    The Jacobian is lower triangular, [[∂G1/∂P, 0], [∂G2/∂P, ∂G2/∂P½]]: the n+½
    conservation G1 = Σ s_b q_b^{n+½} does not depend on P^{n+½} (the ghost flow
    follows from A^{n+1}(P) alone), so each iteration is two scalar divisions.
    """
    system = _plain_of(prm)
    p, ph = x
    for _ in range(n_iter):
        _, _, g1, g2, (j11, _, j21, j22) = system(p, ph)
        dp = -g1 / j11
        dph = -(g2 + j21 * dp) / j22
        p = p + dp
        ph = ph + dph
    return jnp.stack([p, ph])


def _plain_tangent(x: Array, prm: dict, prm_dot: dict) -> Array:
    """ẋ = −J(x)⁻¹ ∂(G1, G2)/∂prm · prm_dot at the root x (triangular solve).

    A failed junction (non-finite residual or singular Jacobian, flagged by the
    residual check) passes no derivative on.
    """

    def residual(prm):
        _, _, g1, g2, jac = _plain_of(prm)(x[0], x[1])
        return jnp.stack([g1, g2]), jac

    r, r_dot, (j11, _, j21, j22) = jax.jvp(residual, (prm,), (prm_dot,), has_aux=True)
    ok = jnp.isfinite(r).all(axis=0) & (jnp.abs(j11 * j22) > 0)
    ok = ok & jnp.isfinite(j11 * j21 * j22)
    j11, j22 = jnp.where(ok, j11, 1.0), jnp.where(ok, j22, 1.0)
    j21 = jnp.where(ok, j21, 0.0)
    dp = jnp.where(ok, -r_dot[0], 0.0) / j11
    return jnp.stack([dp, jnp.where(ok, -(r_dot[1] + j21 * dp), 0.0) / j22])


def _solve_plain(
    params: dict, p_guess: Array, ph_guess: Array, *, n_iter: int, implicit: bool
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Plain junctions: Newton root, then the branch values and residual there.

    Returns solve_junctions' tuple; the "parent flows" are (q1_parent, q1_parent),
    unused by a plain junction but of the lesion groups' shape.
    """
    solve = functools.partial(_plain_newton, n_iter=n_iter)
    x = _root(solve, _plain_tangent, params, jnp.stack([p_guess, ph_guess]), implicit)
    q1, a1, g1, g2, _ = _plain_of(params)(x[0], x[1])
    qs = jnp.stack([q1[:, 0], q1[:, 0]])
    return q1, a1, x[0], x[1], jnp.maximum(jnp.abs(g1), jnp.abs(g2)), qs


# ----------------------------------------------------------------------------------
# Lesion junctions: damped Newton on (P, P½, Q, Q½) (eqs. 9–13)


def _lossy_of(prm: dict) -> Callable:
    """The lesion-junction system (P, P½, Q, Q½) → (q1, a1, R, J, parent) of the inputs."""
    return _lossy_system(
        prm["arrays"], prm["sign"], prm["rho"], prm["dt"], prm["loss"], prm["offset"]
    )


def _parent_flow_guess(params: dict, p: Array, ph: Array) -> Array:
    """(Q, Q½) [2, J]: the parent's branch flows at n+1 and n+½ at pressures (P, P½)."""
    arrays, offset, sign = params["arrays"], params["offset"], params["sign"]
    par = {k: (v[:, :1] if v.ndim == 2 else v) for k, v in arrays.items()}
    o0 = 0.0 if offset is None else offset[:, :1]
    b0 = _branches(p[:, None] - o0, ph[:, None] - o0, s=sign[None, :1], rho=params["rho"],
                   dt=params["dt"], **par)  # fmt: skip
    return jnp.stack([b0["q1"][:, 0], b0["qb"][:, 0]])


def _damped_newton_step(system: Callable, x: Array) -> tuple[Array, Array]:
    """One Newton step on the augmented system with a line search on the flow residual.

    Direction by `_newton_direction`; the step fractions of `LINE_SEARCH` are all
    evaluated at once, and the largest one that reduces Σ R² (ml²/s²) by the
    Armijo factor 1 − 10⁻⁴λ is taken, else the best one tried (non-finite trials
    never win; none finite: no step). Returns (x_new [4, J], Σ R² at x_new [J]).
    """
    lam = jnp.asarray(LINE_SEARCH)[:, None, None]
    _, _, r, jac, _ = system(*x)
    step = jnp.stack(_newton_direction(r, jac))
    trial = x[None] + lam * step[None]
    _, _, rt, _, _ = system(*jnp.moveaxis(trial, 1, 0))
    n0 = jnp.sum(r * r, axis=-1)
    nt = jnp.sum(rt * rt, axis=-1)
    nt = jnp.where(jnp.isfinite(nt), nt, jnp.inf)
    ok = nt <= (1.0 - 1e-4 * lam[:, :, 0]) * n0[None]
    first = jnp.argmax(ok, axis=0)
    best = jnp.argmin(nt, axis=0)
    fracs = jnp.asarray(LINE_SEARCH)
    any_ok = jnp.any(ok, axis=0)
    finite = jnp.isfinite(jnp.min(nt, axis=0))
    frac = jnp.where(any_ok, fracs[first], jnp.where(finite, fracs[best], 0.0))
    # The squared residual at the new iterate: the chosen trial's.
    pick = lambda i: jnp.take_along_axis(nt, i[None], axis=0)[0]  # noqa: E731
    n_new = jnp.where(any_ok, pick(first), jnp.where(finite, pick(best), n0))
    return x + frac[None] * jnp.where(jnp.isfinite(step), step, 0.0), n_new


def _lossy_newton(prm: dict, x: Array, *, n_iter: int, stop_rtol: float) -> Array:
    """Damped Newton iterations from x = (P, P½, Q, Q½) [4, J].

    A rolled loop: unrolled, the iterations (each with its line search) made up
    most of a lesion case's program, and its reverse-mode compilation then needed
    ~3 GB; the loop costs the forward step nothing measurable. With `stop_rtol` > 0
    the loop leaves (after at least one iteration) once every junction's flow
    residual is at most `stop_rtol` × its flow scale max|q_old| + max|q_half|
    (ml/s) — allowed only when the derivative comes from the root, since a
    `while_loop` is not reverse-differentiable.
    """
    system = _lossy_of(prm)
    if stop_rtol <= 0.0:
        return jax.lax.fori_loop(0, n_iter, lambda _, x: _damped_newton_step(system, x)[0], x)
    q_scale = jnp.max(jnp.abs(prm["arrays"]["q_old"]), axis=1) + jnp.max(
        jnp.abs(prm["arrays"]["q_half"]), axis=1
    )
    tol2 = (stop_rtol * q_scale + 1e-300) ** 2

    def body(c):
        i, x, _ = c
        return (i + 1, *_damped_newton_step(system, x))

    def cond(c):
        i, _, n = c
        return (i < n_iter) & jnp.any(~(n <= tol2))

    n_start = jnp.full(x.shape[1:], jnp.inf)
    return jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), x, n_start))[1]


def _lossy_tangent(x: Array, prm: dict, prm_dot: dict) -> Array:
    """ẋ = −J(x)⁻¹ ∂R/∂prm · prm_dot at the root x (the eliminated 4×4 solve).

    A failed solve (flagged by the residual check) passes no derivative on.
    """

    def residual(prm):
        _, _, r, jac, _ = _lossy_of(prm)(*x)
        return r, jac

    r, r_dot, jac = jax.jvp(residual, (prm,), (prm_dot,), has_aux=True)
    ok = jnp.isfinite(r).all(axis=1) & jnp.isfinite(jac).all(axis=(1, 2))
    ok = ok & jnp.isfinite(jnp.stack(_newton_direction(r, jac))).all(axis=0)
    eye = jnp.broadcast_to(jnp.eye(4), jac.shape)
    jac = jnp.where(ok[:, None, None], jac, eye)
    return jnp.stack(_newton_direction(jnp.where(ok[:, None], r_dot, 0.0), jac))


def _solve_lossy(
    params: dict, p_guess: Array, ph_guess: Array, q_guess: Array, *, n_iter: int,
    implicit: bool, stop_rtol: float,
) -> tuple[Array, Array, Array, Array, Array, Array]:  # fmt: skip
    """Lesion junctions: damped Newton root, then the branch values and residual there."""
    x0 = jnp.concatenate([jnp.stack([p_guess, ph_guess]), q_guess])  # [4, J]
    solve = functools.partial(_lossy_newton, n_iter=n_iter, stop_rtol=stop_rtol)
    x = _root(solve, _lossy_tangent, params, x0, implicit)
    q1, a1, r, _, _ = _lossy_of(params)(*x)
    return q1, a1, x[0], x[1], jnp.max(jnp.abs(r), axis=1), x[2:]


def _root(solve, tangent, params, x0, implicit: bool):
    """x* = solve(params, x0), differentiated by the implicit function theorem.

    With `implicit`, x* is a `jax.custom_jvp` function of `params` whose tangent
    is `tangent(x*, params, params_dot)` = −J(x*)⁻¹ (∂R/∂params · params_dot), the
    derivative of the exact root (the guess x0 gets none). The forward pass runs
    `solve` alone; linearised for reverse mode, the iterations leave nothing on
    the tape and the reverse sweep costs one residual evaluation. `tangent` must be
    linear in params_dot (masks only from primal values) so that reverse mode can
    transpose it. Without `implicit` the fixed iterations are differentiated as
    written.
    """
    if not implicit:
        return solve(params, x0)

    @jax.custom_jvp
    def root(params, x0):
        return solve(params, x0)

    @root.defjvp
    def _(primals, tangents):
        params, x0 = primals
        x = solve(params, x0)
        return x, tangent(x, params, tangents[0])

    return root(params, x0)


def junction_system(
    p: Float[Array, " J"],
    ph: Float[Array, " J"],
    *,
    sign: Float[Array, " B"],
    rho: float,
    dt: float,
    **arrays: Array,
) -> tuple[Array, Array, Array, tuple[Array, Array, Array, Array]]:
    """Residuals (G_1, G_2) and the analytic Jacobian of a plain junction group.

    For tests and diagnostics; [`solve_junctions`][cte_jax.junctions.solve_junctions]
    iterates on exactly this system when there is no loss.

    Arguments:
        p, ph: Pressures P^{n+1}, P^{n+½} (elastic, dyn/cm²), shape [J].
        sign, rho, dt: As for `solve_junctions`.
        **arrays: `q_old, a_old, q_half, a_half, r2_half, s_half, theta, a0, ehr, fv, fb`
            as for `solve_junctions`.

    Returns:
        (G_1, G_2, a_new [J, B], (J11, J12, J21, J22)), J_ik = ∂G_i/∂(P, P^{n+½})_k.
    """
    _, a1, g1, g2, jac = _plain_system(arrays, sign, rho, dt)(p, ph)
    return g1, g2, a1, jac


def lesion_junction_system(
    p: Float[Array, " J"],
    ph: Float[Array, " J"],
    q: Float[Array, " J"] | None = None,
    q_half: Float[Array, " J"] | None = None,
    *,
    sign: Float[Array, " B"],
    rho: float,
    dt: float,
    loss: RingLoss | WebLoss,
    **arrays: Array,
) -> tuple[Array, Array, Array]:
    """Residuals and analytic Jacobian of a lesion junction group (augmented form).

    Arguments:
        p, ph: Parent pressures P^{n+1}, P^{n+½} (elastic, dyn/cm²), shape [J].
        q, q_half: The parent-flow unknowns at n+1 and n+½ (ml/s); default the
            parent's branch values at (p, ph), where the residual is the reduced
            system's.
        sign, rho, dt, loss: As for `solve_junctions`.
        **arrays: The per-branch arrays of `solve_junctions` (`q_half` of the interior
            half points is passed as `q_half_points`).

    Returns:
        (R [J, 4], J [J, 4, 4], a_new [J, B]): R = (G_1, G_2, Q − q1_parent,
        Q½ − q½_parent), J = ∂R/∂(P, P½, Q, Q½); the daughters' pressures are
        P − Δp(Q, A_parent^{n+1}) and P½ − Δp(Q½, A_parent^{n+½}) (half-step form) or
        P½ − Δp(Q, A_parent^{n+1}) (full-step form).
    """
    arrays = dict(arrays)
    arrays["q_half"] = arrays.pop("q_half_points")
    par = {k: (v[:, :1] if v.ndim == 2 else v) for k, v in arrays.items()}
    b0 = _branches(p[:, None], ph[:, None], s=sign[None, :1], rho=rho, dt=dt, **par)
    q = b0["q1"][:, 0] if q is None else q
    q_half = b0["qb"][:, 0] if q_half is None else q_half
    _, a1, r, jac, _ = _lossy_system(arrays, sign, rho, dt, loss)(p, ph, q, q_half)
    return r, jac, a1
