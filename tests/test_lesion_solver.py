"""Lesions in the solver: ring and web junctions, FFR, gradients, batching, scenarios.

Synthetic 9-vessel network (rings at the bifurcations 0 → (1, 2) and 6 → (7, 8), a
web at the 1-to-1 joint 2 → 6), Windkessel outlets, coarse grid — fast checks of the
junction algebra, conservation, the loss in the pressure-continuity equations, zero
severity, robustness over the severity / permeability range, vmap, one compilation
and gradients against central differences. The reference case (a) is in
`test_case_a_reference.py`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401
from cte_jax import lesions
from cte_jax.case_model import (
    DEFAULT_RING_VESSELS,
    DEFAULT_WEB_VESSELS,
    case_model,
    case_network,
    default_lesions,
    lesion_ffr,
    lesion_sweep,
    lesion_vessels,
    mpa_mean_mmhg,
    with_lesion_values,
)
from cte_jax.conventions import COLEBANK2021, CONSISTENT
from cte_jax.inflow import Inflow
from cte_jax.junctions import RingLoss, WebLoss, lesion_junction_system, solve_junctions
from cte_jax.lesions import RingLesions, WebLesions
from cte_jax.model import Model
from cte_jax.network import Network
from cte_jax.outlets import Resistance, Windkessel
from cte_jax.scenarios import Lesion, build_case
from cte_jax.solver import SolverSettings, Status, _layout, _lesion_sites, _make_step, simulate
from cte_jax.units import MMHG
from cte_jax.wall import StiffnessLaw

KLA = StiffnessLaw(2.5e6, -15.0, 6.4e4)
PERIOD = 0.85
RINGS = (0, 6)
WEB = 2
SET = SolverSettings(
    steps_per_period=2048, samples_per_period=64, block_samples=16, fixed_periods=2
)


def small_network() -> Network:
    """0 → (1, 2); 1 → (3, 4, 5); 2 → 6 (joint: a split webbed vessel); 6 → (7, 8)."""
    length = [3.0, 2.5, 2.0, 1.5, 1.2, 1.0, 1.1, 1.3, 0.9]
    radius = [0.8, 0.55, 0.6, 0.3, 0.32, 0.28, 0.58, 0.4, 0.35]
    daughters = [[1, 2], [3, 4, 5], [6], [], [], [], [7, 8], [], []]
    return Network.build(length, radius, daughters, points_per_cm=4)


def pulse_inflow(k: int = 128) -> Inflow:
    t = np.arange(k) * PERIOD / k
    return Inflow.from_samples(60.0 + 40.0 * np.sin(2 * np.pi * t / PERIOD) ** 3, PERIOD)


def lesion_model(severity=(0.9, 0.9), k_perm=0.009, *, convention=CONSISTENT, rings=True,
                 webs=True) -> Model:
    """The small model with rings at vessels 0 and 6 and a web at the 2 → 6 joint."""
    net = small_network()
    L = np.asarray(net.length)
    nt = len(net.terminals)
    r0 = net.radius[jnp.asarray(net.terminals)]
    rt = 3.0e3 * (0.3 / r0) ** 3
    out = Windkessel(r1=0.1 * rt, r2=0.9 * rt, compliance=jnp.full(nt, 2e-5))
    sev = np.broadcast_to(np.asarray(severity, dtype=float), (2,))
    r = RingLesions.build(RINGS, sev, lesions.ring_length(sev, L[list(RINGS)]), L[list(RINGS)],
                          index=(0, 1)) if rings else None  # fmt: skip
    w = WebLesions.build([WEB], [k_perm], [0.5 * L[WEB]], index=(2,)) if webs else None
    return Model.build(net, outlet=out, inflow=pulse_inflow(), stiffness=KLA,
                       convention=convention, rings=r, webs=w)  # fmt: skip


def _batched(models):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)


# ------------------------------------------------------------------ junction algebra


def _junction_arrays(rng, J, B):
    a0 = jnp.asarray(rng.uniform(0.2, 1.0, (J, B)))
    return dict(
        q_old=jnp.asarray(rng.uniform(5, 20, (J, B))),
        a_old=a0 * 1.02,
        q_half=jnp.asarray(rng.uniform(5, 20, (J, B))),
        a_half=a0 * 1.03,
        r2_half=jnp.asarray(rng.uniform(1e3, 2e3, (J, B))),
        s_half=jnp.asarray(rng.uniform(-50, -10, (J, B))),
        theta=jnp.full((J, B), 4e-4),
        a0=a0,
        ehr=jnp.asarray(rng.uniform(2e5, 5e5, (J, B))),
        fv=jnp.zeros((J, B)),
        fb=jnp.full((J, B), 0.5),
    )


@pytest.mark.parametrize(
    "loss",
    [
        RingLoss(jnp.full(3, 3.0), jnp.full(3, 40.0), jnp.full(3, 0.02), half_step=True),
        RingLoss(jnp.full(3, 3.0), jnp.full(3, 40.0), jnp.full(3, 0.02), half_step=False),
        WebLoss(jnp.full(3, 30.0), jnp.full(3, 5.0), signed_square=False, half_step=True),
        WebLoss(jnp.full(3, 30.0), jnp.full(3, 5.0), signed_square=True, half_step=False),
    ],
    ids=["ring-half", "ring-full", "web-u2-half", "web-absu-full"],
)
def test_lesion_jacobian_is_the_derivative(loss):
    """The analytic 4×4 Jacobian of the augmented lesion system equals jax.jacfwd."""
    rng = np.random.default_rng(1)
    B = 3 if isinstance(loss, RingLoss) else 2
    loss = jax.tree_util.tree_map(lambda x: x[:3], loss)
    kw = _junction_arrays(rng, 3, B)
    kw["q_half_points"] = kw.pop("q_half")
    sign = jnp.asarray([1.0] + [-1.0] * (B - 1))
    x = jnp.stack([jnp.asarray(rng.uniform(1e3, 2e3, 3)), jnp.asarray(rng.uniform(1e3, 2e3, 3)),
                   jnp.asarray(rng.uniform(5, 20, 3)), jnp.asarray(rng.uniform(5, 20, 3))])  # fmt: skip
    r, jac, _ = lesion_junction_system(*x, sign=sign, rho=1.055, dt=2e-4, loss=loss, **kw)
    assert np.all(np.isfinite(np.asarray(r)))

    def residual(y):
        return lesion_junction_system(*y, sign=sign, rho=1.055, dt=2e-4, loss=loss, **kw)[0]

    jn = jax.jacfwd(residual)(x)  # [J, 4, 4 (var), J]
    jn = np.stack([np.asarray(jn[j, :, :, j]) for j in range(3)])
    np.testing.assert_allclose(np.asarray(jac), jn, rtol=1e-9, atol=1e-12)


def test_loss_objects_match_closed_forms_and_have_finite_gradients_at_zero_flow():
    """RingLoss / WebLoss Δp equal lesions.ring_pressure_drop / web_pressure_drop (both
    factor sets) and their partials equal jax.grad, also at q = 0."""
    for factors in (lesions.PHYSICAL, lesions.REFERENCE):
        a1, a2, a3 = lesions.ring_coefficients(0.8, 0.4, factors=factors)
        ring = RingLoss(a1, a2, a3)
        dt, area = 1e-4, 0.3
        for q in (-7.0, 0.0, 3.0):
            dp, dq, da = ring(jnp.asarray(q), jnp.asarray(area), 1.0, dt)
            want = lesions.ring_pressure_drop(q, 1.0, area, dt, 0.8, 0.4, factors=factors)
            assert float(dp) == pytest.approx(float(want), rel=1e-12)
            gq, ga = jax.grad(lambda q_, a_, f=ring, t=dt: f(q_, a_, 1.0, t)[0], argnums=(0, 1))(q, area)
            assert np.isfinite(float(gq)) and float(dq) == pytest.approx(float(gq), rel=1e-12)
            assert float(da) == pytest.approx(float(ga), rel=1e-12)
        k, lw, area = 0.009, 1.0, 0.2
        web = WebLoss(
            factors.linear * lesions.MU_BLOOD * lw / k,
            factors.quadratic * lesions.RHO_BLOOD * lw * lesions.G_WEB / np.sqrt(k),
            signed_square=factors.signed_square,
        )
        for q in (-3.0, 0.0, 2.0):
            dp, dq, da = web(jnp.asarray(q), jnp.asarray(area), 0.0, 1.0)
            want = lesions.web_pressure_drop(q, area, k, lw, factors=factors)
            assert float(dp) == pytest.approx(float(want), rel=1e-12, abs=1e-12)
            gq, ga = jax.grad(lambda q_, a_, f=web: f(q_, a_, 0.0, 1.0)[0], argnums=(0, 1))(q, area)
            assert np.isfinite(float(gq)) and float(dq) == pytest.approx(float(gq), rel=1e-12)
            assert float(da) == pytest.approx(float(ga), rel=1e-12, abs=1e-12)


def test_zero_loss_junction_equals_plain_junction():
    """With zero loss coefficients the lesion solver returns the plain junction's result."""
    rng = np.random.default_rng(3)
    kw = _junction_arrays(rng, 4, 3)
    sign = jnp.asarray([1.0, -1.0, -1.0])
    common = dict(kw, sign=sign, rho=1.055, dt=2e-4, p_guess=jnp.full(4, 1500.0),
                  ph_guess=jnp.full(4, 1500.0), n_iter=8)  # fmt: skip
    plain = solve_junctions(**common)
    z = jnp.zeros(4)
    for half in (False, True):
        lossy = solve_junctions(**common, loss=RingLoss(z, z, z, half_step=half))
        for a, b in zip(plain[:4], lossy[:4], strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11, atol=1e-9)
        assert float(jnp.max(lossy[4])) < 1e-9


# ------------------------------------------------------------------ in the network


@pytest.mark.parametrize("junction", ["static", pytest.param("total", marks=pytest.mark.slow)])
def test_zero_severity_is_the_plain_network(junction):
    """Rings at severity 0 (L_s = 0.25·0·L = 0) and a web of zero length reproduce the
    lesion-free network (the lesion junctions reduce to the plain ones). With static-
    pressure junctions every FFR is then 1; with total-pressure junctions the mean
    total pressure p + ½ρu² is continuous instead (the static FFR differs from 1 by
    the Bernoulli term)."""
    conv = CONSISTENT.replace(junction_pressure=junction)
    plain = lesion_model(rings=False, webs=False, convention=conv)
    model = lesion_model(severity=(0.0, 0.0), convention=conv)
    model = eqx.tree_at(lambda m: m.webs.length, model, jnp.zeros(1))
    s = SET.replace(fixed_periods=1)
    a, b = simulate(plain, settings=s), simulate(model, settings=s)
    assert int(a.status) == int(b.status) == Status.OK
    np.testing.assert_allclose(np.asarray(b.p), np.asarray(a.p), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(np.asarray(b.q), np.asarray(a.q), rtol=1e-9, atol=1e-9)
    ffr = np.asarray(lesion_ffr(model, b))
    if junction == "static":
        np.testing.assert_allclose(ffr, 1.0, atol=1e-9)
        return
    p, q, ar = (np.asarray(x) for x in (b.p, b.q, b.area))
    rho = float(model.rho)
    for _, v, d in lesion_vessels(model):
        tot_p = np.mean(p[:, 2, v] + 0.5 * rho * (q[:, 2, v] / ar[:, 2, v]) ** 2)
        tot_d = np.mean(p[:, 0, d] + 0.5 * rho * (q[:, 0, d] / ar[:, 0, d]) ** 2)
        dyn = np.mean(0.5 * rho * (q[:, 2, v] / ar[:, 2, v]) ** 2)
        # The dynamic pressure is lagged one step: a small fraction of it remains.
        assert abs(tot_d - tot_p) < 1e-2 * dyn
    assert np.max(np.abs(ffr - 1.0)) > 1e-4  # the Bernoulli term is visible


@pytest.mark.parametrize("convention", [CONSISTENT, COLEBANK2021], ids=lambda c: c.name)
def test_loss_in_pressure_continuity_and_mass_conservation_every_step(convention):
    """At every step: parent outlet flow = Σ daughter inlet flows, both daughters have
    the parent's pressure minus Δp(q_parent, A_parent) (ring) / the web's Δp — to the
    Newton tolerance (flow residual ≤ 1e-9 of the 100 ml/s flow scale). With
    total-pressure junctions (consistent) the pressures are p + ½ρu², u of the
    previous step."""
    model = lesion_model(convention=convention)
    lay = _layout(model.network.topology, *_lesion_sites(model))
    step, init, _, dt, begin, _, _, _ = _make_step(model, SET, lay)
    st0 = init()
    ctx = begin(st0)

    def body(st, _):
        new, _ = step(st, ctx)
        return new, (new.q, new.a, st.q, new.status)

    _, (qs, areas, q_prev, status) = jax.jit(
        lambda s: jax.lax.scan(body, s, None, length=1500)
    )(st0)
    qs, areas, q_prev = np.asarray(qs), np.asarray(areas), np.asarray(q_prev)
    assert np.all(np.asarray(status) == 0)
    a0 = np.asarray(model.network.area0)
    ehr = np.asarray(model.ehr)

    total = convention.junction_pressure == "total"
    u_prev = np.asarray(q_prev) / np.concatenate([np.asarray(st0.a)[None], areas[:-1]])
    rho = float(model.rho)

    def pressure(v, node):
        p = (4.0 / 3.0) * ehr[v] * (np.sqrt(areas[:, node] / a0[v]) - 1.0)
        return p + 0.5 * rho * u_prev[:, node] ** 2 if total else p

    f = convention.lesion_factors
    for k, v in enumerate(RINGS):
        pn, d = lay.last[v], model.network.topology.daughters[v]
        q, a = qs[:, pn], areas[:, pn]
        qd = sum(qs[:, lay.first[x]] for x in d)
        np.testing.assert_allclose(qd, q, rtol=0, atol=1e-7)
        dp = lesions.ring_pressure_drop(q, q_prev[:, pn], a, dt, model.rings.severity[k],
                                        model.rings.length[k], factors=f)  # fmt: skip
        want = pressure(v, pn) - np.asarray(dp)
        for x in d:
            got = pressure(x, lay.first[x])
            np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-6 * np.max(np.abs(want)))
    pn, d = lay.last[WEB], model.network.topology.daughters[WEB][0]
    q, a = qs[:, pn], areas[:, pn]
    np.testing.assert_allclose(qs[:, lay.first[d]], q, rtol=0, atol=1e-7)
    dp = lesions.web_pressure_drop(q, a, model.webs.k_perm[0], model.webs.length[0], factors=f)
    want = pressure(WEB, pn) - np.asarray(dp)
    got = pressure(d, lay.first[d])
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-6 * np.max(np.abs(want)))


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_robust_over_severity_and_permeability_one_batch():
    """Severities 0 … 0.95 and K_perm 1.5 … 0.003 (both conventions, one vmapped batch
    each, compiled once): every member OK and finite; mPAP non-decreasing in severity
    and in 1/K_perm; the FFRs fall as the lesions tighten."""
    sev = np.array([0.0, 0.3, 0.6, 0.9, 0.95])
    kp = np.array([1.5, 0.1, 0.009, 0.003, 0.003])
    traces = []

    @jax.jit
    def run(m):
        traces.append(1)
        sol = jax.vmap(lambda x: simulate(x, settings=SET))(m)
        return mpa_mean_mmhg(template, sol), lesion_ffr(template, sol), sol.status, sol.p

    for conv in (CONSISTENT, COLEBANK2021):
        template = lesion_model(convention=conv)
        batch = _batched([with_lesion_values(template, severity=s, k_perm=k) for s, k in zip(sev, kp)])
        mpa, ffr, status, p = run(batch)
        assert np.all(np.asarray(status) == Status.OK), (conv.name, status)
        assert np.all(np.isfinite(np.asarray(p)))
        mpa, ffr = np.asarray(mpa), np.asarray(ffr)
        assert np.all(np.diff(mpa) >= -1e-9), (conv.name, mpa)
        assert np.all(np.diff(ffr[:, 1]) <= 1e-9), (conv.name, ffr)  # ring at vessel 6
        # Static FFR: total-pressure junctions recover a little pressure where a
        # daughter is slower than its parent (≤ the dynamic pressure, ~1e-3 here).
        assert np.all(ffr > 0) and np.all(ffr <= 1.0 + (2e-3 if conv is CONSISTENT else 1e-9))
    assert len(traces) == 2  # one per convention (static), not per member or batch


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_vmap_over_severities_equals_loop_and_sweep_compiles_once():
    """lesion_sweep (one jit(vmap)) equals single runs; a second sweep with other values
    reuses the compiled batch; mPAP non-decreasing in ring severity."""
    model = lesion_model(webs=False)
    s = SET.replace(fixed_periods=2)
    traces = []
    vals = np.array([0.0, 0.5, 0.9])
    res = lesion_sweep(model, vals, kind="ring", settings=s, on_trace=traces.append)
    assert res.lesion_index == (0, 1)
    for b, v in enumerate(vals):
        m = with_lesion_values(model, severity=v)
        sol = simulate(m, settings=s)
        assert float(res.mpa_mean_mmhg[b]) == pytest.approx(float(mpa_mean_mmhg(m, sol)), rel=1e-10)
        np.testing.assert_allclose(np.asarray(res.ffr[b]), np.asarray(lesion_ffr(m, sol)), rtol=1e-10)
    assert np.all(np.diff(np.asarray(res.mpa_mean_mmhg)) >= 0)
    lesion_sweep(model, np.array([0.2, 0.4, 0.8]), kind="ring", settings=s, on_trace=traces.append)
    assert len(traces) == 1
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        lesion_sweep(model, [0.5, 1.0], kind="ring", settings=s)
    with pytest.raises(ValueError, match="web lesions"):
        lesion_sweep(model, [0.01], kind="web", settings=s)


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_grad_of_mpa_and_ffr_wrt_every_lesion_matches_central_differences():
    """d(mean MPA pressure) and d(FFR of the ring at vessel 6) w.r.t. both ring
    severities (lengths follow the 0.25·severity·L rule) and log K_perm of the web."""
    template = lesion_model()
    s = SET.replace(fixed_periods=1, samples_per_period=32)

    def outputs(theta):
        m = with_lesion_values(template, severity=theta[:2], k_perm=jnp.exp(theta[2:]))
        sol = simulate(m, settings=s)
        return jnp.stack([mpa_mean_mmhg(m, sol), lesion_ffr(m, sol)[1]]), sol.status

    theta = jnp.array([0.6, 0.8, np.log(0.02)])
    jac, status = jax.jit(jax.jacrev(outputs, has_aux=True))(theta)
    assert int(status) == Status.OK
    jac = np.asarray(jac)
    assert np.all(np.isfinite(jac))
    f = jax.jit(lambda x: outputs(x)[0])
    for i, h in enumerate([1e-4, 1e-4, 1e-4]):
        e = jnp.zeros(3).at[i].set(h)
        fd = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=2e-4, atol=1e-7)
    assert jac[0, 0] > 0 and jac[0, 1] > 0 and jac[0, 2] < 0  # tighter lesions raise mPAP
    assert jac[1, 1] < 0  # the ring's own FFR falls with its severity


# Four compiles of a lesion model's Jacobian (~2.5 min each on 2 cores): CI runs it.
@pytest.mark.slow
@pytest.mark.parametrize(
    "convention",
    [CONSISTENT, COLEBANK2021],
    ids=["consistent", "colebank2021"],
)
def test_implicit_newton_derivative_equals_unrolled_and_jvp_equals_vjp(convention):
    """The implicit-function derivative of the per-step Newton solves (junctions,
    lesion junctions with their line search, outlets) equals differentiating the
    unrolled iterations (they differ by the residual left after the fixed
    iterations), forward and reverse mode agree, and the forward values agree to
    round-off (also with the early exit of converged lesion junctions). Parameters: both ring severities, log K_perm of the web and the
    radius of vessel 3 (a trifurcation daughter)."""
    template = lesion_model(convention=convention)
    s = SET.replace(fixed_periods=1, samples_per_period=32)

    def outputs(theta, settings):
        m = with_lesion_values(template, severity=theta[:2], k_perm=jnp.exp(theta[2:3]))
        m = eqx.tree_at(lambda m: m.network.radius, m, m.network.radius.at[3].set(theta[3]))
        sol = simulate(m, settings=settings)
        return jnp.stack([mpa_mean_mmhg(m, sol), lesion_ffr(m, sol)[1]]), sol

    theta = jnp.array([0.6, 0.8, np.log(0.02), 0.3])
    unrolled = s.replace(newton_gradient="unrolled")

    def jac(mode, settings):
        f = lambda t: (lambda y, sol: (y, (y, sol.p, sol.status)))(*outputs(t, settings))  # noqa: E731
        j, aux = jax.jit(mode(f, has_aux=True))(theta)
        return np.asarray(j), aux

    rev_i, (y_i, p_i, status) = jac(jax.jacrev, s)
    rev_u, (y_u, p_u, _) = jac(jax.jacrev, unrolled)
    fwd_i, _ = jac(jax.jacfwd, s)
    assert int(status) == Status.OK
    # Forward values: the modes run the same equations (the implicit mode's early exit
    # of converged lesion junctions, lesion_stop_rtol, changes only round-off).
    fixed = s.replace(lesion_stop_rtol=0.0)
    y_f, sol_f = jax.jit(lambda t: outputs(t, fixed))(theta)
    for p, y in ((p_i, y_i), (sol_f.p, y_f)):
        np.testing.assert_allclose(np.asarray(p), np.asarray(p_u), rtol=1e-10, atol=0)
        np.testing.assert_allclose(np.asarray(y), np.asarray(y_u), rtol=1e-11, atol=0)
    assert np.all(np.isfinite(rev_i)) and np.all(np.abs(rev_i[0]) > 0)
    np.testing.assert_allclose(rev_i, rev_u, rtol=1e-7, atol=1e-12 * np.abs(rev_u).max())
    np.testing.assert_allclose(fwd_i, rev_i, rtol=1e-10, atol=1e-14 * np.abs(rev_i).max())


def test_solver_settings_reject_an_unknown_newton_gradient():
    with pytest.raises(ValueError, match="newton_gradient"):
        SolverSettings(newton_gradient="adjoint")
    with pytest.raises(ValueError, match="lesion_stop_rtol"):
        SolverSettings(lesion_stop_rtol=-1.0)


# ------------------------------------------------------------------ checks and scenarios


def test_lesion_sites_and_values_are_checked_before_tracing():
    model = lesion_model()
    bad = eqx.tree_at(lambda m: m.rings, model, RingLesions.build([3], [0.5], [0.1], [1.5]))
    with pytest.raises(ValueError, match="terminal"):
        simulate(bad, settings=SET)
    bad = eqx.tree_at(lambda m: m.webs, model, WebLesions.build([0], [0.01], [1.0]))
    with pytest.raises(ValueError, match="1-to-1"):
        simulate(bad, settings=SET)
    with pytest.raises(ValueError, match=r"severity 1.0 is outside \[0, 1\)"):
        simulate(with_lesion_values(model, severity=1.0), settings=SET)
    with pytest.raises(ValueError, match="K_perm"):
        simulate(with_lesion_values(model, k_perm=0.0), settings=SET)


def test_default_lesion_set_of_the_builtin_network():
    """9 ring + 11 web lesions at segmental/subsegmental vessels (generations 3–5), rings
    at bifurcations, both lungs; cases a–d build; FFR rows map to the right vessels."""
    from cte_jax.default_case import default_network

    net = default_network()
    topo = net.topology
    les = default_lesions()
    assert [x.kind for x in les].count("ring") == 9 and [x.kind for x in les].count("web") == 11
    gen = topo.generation
    assert all(3 <= gen[v] <= 5 for v in DEFAULT_RING_VESSELS + DEFAULT_WEB_VESSELS)
    assert all(len(topo.daughters[v]) == 2 for v in DEFAULT_RING_VESSELS)
    sides = {1 in topo.path_to_root(v) for v in DEFAULT_RING_VESSELS + DEFAULT_WEB_VESSELS}
    assert sides == {True, False}
    for name in ("a", "b", "c", "d"):
        case = build_case(net, name, les)
        cm = case_model(case, inflow=pulse_inflow(), outlet=Resistance(jnp.ones(len(case.network.terminals))))
        rows = lesion_vessels(cm.model)
        assert [i for i, _, _ in rows] == list(range(20))
        for i, prox, dist in rows:
            assert case.base_of[prox] == les[i].vessel
            assert dist in case.network.topology.daughters[prox]


def test_case_a_network_matches_the_reference_grid(colebank_dir, reference_dir):
    """Case (a) as simulated: ring vessels shortened by L_s, N = floor(8·(L − L_s)) and
    the simulated lengths of all 237 vessels as the reference's vessels.csv; lesion
    rows as its lesions_FFR.csv; shortening only with the convention's switch."""
    import csv

    from cte_jax.io import read_reference_network
    from cte_jax.scenarios import read_lesions

    base = read_reference_network(colebank_dir / "inputs" / "normotensive")
    case = build_case(base, "a", read_lesions(colebank_dir / "lesions.csv"))
    net = case_network(case, COLEBANK2021)
    rows = list(csv.DictReader(open(reference_dir / "case_a" / "vessels.csv")))
    assert list(net.topology.n_intervals) == [int(r["N_intervals"]) for r in rows]
    n = np.asarray(net.topology.n_intervals)
    np.testing.assert_allclose(n / 8.0, [float(r["x_dist_cm"]) for r in rows], atol=1e-12)
    assert case_network(case, COLEBANK2021.replace(ring_shortening=False)) is case.network
    cm = case_model(case, inflow=pulse_inflow(), convention=COLEBANK2021,
                    outlet=Resistance(jnp.ones(114)))  # fmt: skip
    ref = list(csv.DictReader(open(reference_dir / "case_a" / "lesions_FFR.csv")))
    for (_i, prox, dist), r in zip(lesion_vessels(cm.model), ref, strict=True):
        assert prox == int(r["vessel_0based"])
        assert dist + 1 in [int(x) for x in r["distal_vessels_1based"].split()]
    # lesion vessels tenfold stiffer than the same radius elsewhere
    law = np.asarray(KLA(cm.model.network.radius))
    ratio = np.asarray(cm.model.ehr) / law
    lv = list(case.lesion_vessels)
    np.testing.assert_allclose(ratio[lv], 1 + 9 * 6.4e4 / law[lv], rtol=1e-12)


def test_scenario_lesion_list_errors():
    from cte_jax.case_model import scenario
    from cte_jax.default_case import default_network

    net = default_network()
    with pytest.raises(ValueError, match="not in the"):
        scenario("a", net, [Lesion("ring", 10_000, 0.9)], inflow=pulse_inflow())
    term = net.terminals[0]
    with pytest.raises(ValueError, match="terminal"):
        scenario("a", net, [Lesion("ring", term, 0.9)], inflow=pulse_inflow())
    with pytest.raises(ValueError, match=r"outside \[0, 1\)"):
        scenario("a", net, [Lesion("ring", DEFAULT_RING_VESSELS[0], 1.2)], inflow=pulse_inflow())


def test_mmhg_units_of_ffr_include_the_print_offset():
    """FFR uses the reported pressures: with the reference's +2.22605 mmHg print offset
    a lossless lesion still has FFR 1 and a lossy one a slightly larger FFR."""
    model = lesion_model(severity=(0.9, 0.9), convention=COLEBANK2021)
    sol = simulate(model, settings=SET.replace(fixed_periods=1))
    rows = lesion_vessels(model)
    p = np.asarray(sol.p_mean) / MMHG + 2.22605
    want = [p[0, d] / p[2, v] for _, v, d in rows]
    np.testing.assert_allclose(np.asarray(lesion_ffr(model, sol)), want, rtol=1e-12)


@pytest.mark.parametrize("lossy", [False, True])
def test_total_pressure_offsets_make_total_pressure_continuous(lossy):
    """With offsets ½ρu_b² the junction's branch pressures satisfy
    p_b + ½ρu_b² = P (plain) or = P − Δp for the daughters (lesion), at n+1 and n+½."""
    rng = np.random.default_rng(5)
    kw = _junction_arrays(rng, 4, 3)
    sign = jnp.asarray([1.0, -1.0, -1.0])
    rho = 1.055
    u = kw["q_old"] / kw["a_old"]
    off = 0.5 * rho * u * u
    z = jnp.zeros(4)
    loss = RingLoss(z + 50.0, z + 0.5, z, half_step=False) if lossy else None
    q1, a1, p, ph, res, _ = solve_junctions(
        **kw, sign=sign, rho=rho, dt=2e-4, p_guess=jnp.full(4, 1500.0),
        ph_guess=jnp.full(4, 1500.0), n_iter=12, loss=loss, offset=off,
    )  # fmt: skip
    assert float(jnp.max(res)) < 1e-9
    # Static pressure of each branch from its new area (eq. 7): p_b = P − off_b − Δp.
    s = jnp.sqrt(a1 / kw["a0"])
    p_b = (4.0 / 3.0) * kw["ehr"] * (s - 1.0)
    dp = jnp.zeros((4, 3))
    if lossy:
        par_a = a1[:, 0]
        d1 = loss(q1[:, 0], par_a, kw["q_old"][:, 0], 2e-4)[0]
        dp = dp.at[:, 1:].set(d1[:, None])
    np.testing.assert_allclose(np.asarray(p_b + off + dp), np.asarray(p)[:, None] * np.ones(3),
                               rtol=1e-10, atol=1e-7)  # fmt: skip
