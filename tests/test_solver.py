"""Core solver tests: order of accuracy, conservation, analytic impedance, transformations,
validity checks and run-time status (fast, synthetic problems)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401
from cte_jax.inflow import Inflow
from cte_jax.model import Model, tree_outlet
from cte_jax.network import Network
from cte_jax.outlets import Resistance, TreeConvolution, Windkessel
from cte_jax.solver import SolverSettings, Status, _layout, _make_step, simulate
from cte_jax.units import MMHG
from cte_jax.wall import StiffnessLaw

KLA = StiffnessLaw(2.5e6, -15.0, 6.4e4)


def pulse_inflow(period=0.85, k=128, mean=60.0, amp=40.0):
    t = np.arange(k) * period / k
    return Inflow.from_samples(mean + amp * np.sin(2 * np.pi * t / period) ** 3, period)


def small_network(points_per_cm=4):
    """0 → (1, 2) bifurcation; 1 → (3, 4, 5) trifurcation; 2 → 6 joint; 6 → (7, 8)."""
    length = [3.0, 2.5, 2.0, 1.5, 1.2, 1.0, 1.1, 1.3, 0.9]
    radius = [0.8, 0.55, 0.6, 0.3, 0.32, 0.28, 0.58, 0.4, 0.35]
    daughters = [[1, 2], [3, 4, 5], [6], [], [], [], [7, 8], [], []]
    return Network.build(length, radius, daughters, points_per_cm=points_per_cm)


def small_model(net=None, *, r_scale=1.0, kla=KLA, period=0.85, convention="consistent"):
    net = net or small_network()
    nt = len(net.terminals)
    r0 = net.radius[jnp.asarray(net.terminals)]
    # Terminal resistance ∝ r^-3 so that the mean pressure is ≈ 15 mmHg.
    rt = r_scale * 3.0e3 * (0.3 / r0) ** 3
    out = Windkessel(r1=0.1 * rt, r2=0.9 * rt, compliance=jnp.full(nt, 2e-5))
    return Model.build(
        net, outlet=out, inflow=pulse_inflow(period), stiffness=kla, convention=convention
    )


FAST = SolverSettings(steps_per_period=2048, samples_per_period=128, block_samples=16, fixed_periods=3)


# ------------------------------------------------------------------ accuracy


def _single_vessel_mid_pressure(ppc: int, steps: int) -> np.ndarray:
    """Smooth pulse into a 20 cm vessel; midpoint pressure before reflections return."""
    period = 0.04
    net = Network.build([20.0], [0.5], [[]], points_per_cm=ppc)
    # A C³ pulse sampled at every step (the inflow is then exact at each time level).
    tt = np.arange(steps) * period / steps
    inflow = Inflow.from_samples(20.0 * np.sin(np.pi * tt / period) ** 4, period)
    model = Model.build(
        net,
        outlet=Resistance(jnp.array([943.0])),  # ≈ ρc/A0, nearly non-reflecting
        inflow=inflow,
        ehr=7.8e5,
    )
    s = SolverSettings(
        steps_per_period=steps, samples_per_period=16, block_samples=16, fixed_periods=1
    )
    sol = simulate(model, settings=s)
    assert int(sol.status) == 0
    return np.asarray(sol.p[:, 1, 0])


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_lax_wendroff_second_order():
    """Error of the midpoint pressure halves twice per refinement (slope ≥ 1.8)."""
    levels = [(4, 256), (8, 512), (16, 1024), (32, 2048)]  # (1/h, steps): CFL ≈ 0.44
    p = [_single_vessel_mid_pressure(*lv) for lv in levels]
    err = [np.max(np.abs(p[i] - p[i + 1])) for i in range(len(p) - 1)]
    slopes = np.log2(np.asarray(err[:-1]) / np.asarray(err[1:]))
    assert np.all(slopes >= 1.8), (err, slopes)


def test_linear_vessel_matches_analytic_impedance():
    """Small-amplitude harmonic flow into a frictionless uniform tube closed by R:
    the inlet impedance is Z_c (R + i Z_c tan kL)/(Z_c + i R tan kL)."""
    period, length, r0, ehr, rho = 0.1, 10.0, 0.5, 7.8e5, 1.055
    net = Network.build([length], [r0], [[]], points_per_cm=16)
    a0 = np.pi * r0**2
    c = np.sqrt(2.0 / 3.0 * ehr / rho)
    zc = rho * c / a0
    res = 3.0 * zc
    k = 256
    t = np.arange(k) * period / k
    eps = 0.05
    inflow = Inflow.from_samples(eps * np.sin(2 * np.pi * t / period), period)
    model = Model.build(net, outlet=Resistance(jnp.array([res])), inflow=inflow, ehr=ehr)
    model = eqx.tree_at(lambda m: m.friction_boundary, model, jnp.zeros(1))
    s = SolverSettings(steps_per_period=4096, samples_per_period=256, block_samples=32, fixed_periods=8)
    sol = simulate(model, settings=s)
    # Samples are at t_k = (k+1)T/S: shift the phase accordingly.
    tk = (np.arange(256) + 1) * period / 256
    ph = np.exp(-2j * np.pi * tk / period)
    p1 = 2 * np.mean(np.asarray(sol.p[:, 0, 0]) * ph)
    q1 = 2 * np.mean(np.asarray(sol.q[:, 0, 0]) * ph)
    kl = 2 * np.pi / period / c * length
    z_exact = zc * (res + 1j * zc * np.tan(kl)) / (zc + 1j * res * np.tan(kl))
    z_num = p1 / q1
    assert abs(z_num - z_exact) / abs(z_exact) < 5e-3, (z_num, z_exact)


@pytest.mark.slow  # 9 s; CI runs test_solver.py's slow tests
def test_junction_mass_conservation_every_step():
    """Parent outlet flow = Σ daughter inlet flows at every step, to 1e-10 relative."""
    model = small_model()
    s = SolverSettings(steps_per_period=2048, samples_per_period=128, block_samples=16)
    lay = _layout(model.network.topology)
    step, init, _, _, begin, _, _, _ = _make_step(model, s, lay)
    st0 = init()
    ctx = begin(st0)

    def body(st, _):
        st, _ = step(st, ctx)
        return st, (st.q, st.status)

    _, (qs, status) = jax.lax.scan(body, st0, None, length=3000)
    qs = np.asarray(qs)
    assert np.all(np.asarray(status) == 0)
    topo = model.network.topology
    worst = 0.0
    for parent, ds in topo.junctions:
        qp = qs[:, lay.last[parent]]
        qd = sum(qs[:, lay.first[d]] for d in ds)
        worst = max(worst, float(np.max(np.abs(qp - qd) / (np.abs(qp) + 1e-3 * 60.0))))
    assert worst < 1e-10
    assert {len(ds) for _, ds in topo.junctions} == {1, 2, 3}


def test_total_volume_balance():
    """Network volume change over one period equals inflow − outflow (trapezoidal)."""
    model = small_model()
    s = SolverSettings(steps_per_period=2048, samples_per_period=128, block_samples=16)
    lay = _layout(model.network.topology)
    step, init, _, dt, begin, _, _, _ = _make_step(model, s, lay)
    st0 = init()
    ctx = begin(st0)
    h = np.asarray(model.grid_spacing())[lay.node_vessel]

    def volume(a):
        # Trapezoidal weights per vessel.
        w = h.copy()
        w[lay.first] *= 0.5
        w[lay.last] *= 0.5
        return jnp.sum(a * w)

    def body(st, _):
        new, _ = step(st, ctx)
        qin = 0.5 * (st.q[lay.first[lay.root]] + new.q[lay.first[lay.root]])
        qout = 0.5 * jnp.sum(st.q[lay.last[lay.terminals]] + new.q[lay.last[lay.terminals]])
        return new, (volume(new.a) - volume(st.a), dt * (qin - qout))

    _, (dv, flux) = jax.lax.scan(body, st0, None, length=2048)
    dv, flux = np.asarray(dv), np.asarray(flux)
    # Lax–Wendroff is conservative in the interior; junction and boundary terms are
    # second-order consistent, so the balance holds to a small fraction of the flux.
    assert abs(np.sum(dv) - np.sum(flux)) < 1e-3 * np.sum(np.abs(flux))


# ------------------------------------------------------------------ convergence loop


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_periodic_convergence_rule_matches_fixed_periods():
    """The while-loop stops at the first period whose SSE < tol, plus one more."""
    model = small_model()
    seen = []
    s_fixed = FAST.replace(fixed_periods=8, progress=lambda k, sse: seen.append((k, sse)))
    sol_f = simulate(model, settings=s_fixed)
    jax.block_until_ready(sol_f)
    sse = dict(seen)
    tol = sorted(v for k, v in sse.items() if k >= 2)[3] * (1 + 1e-9)  # met mid-run
    first = min(k for k, v in sse.items() if k >= 2 and v < tol)
    assert 2 < first < 8
    s_loop = FAST.replace(fixed_periods=None, tol_mmhg2=tol, max_periods=20)
    sol = simulate(model, settings=s_loop)
    assert int(sol.periods) == first + 1
    assert bool(sol.converged)
    # The capped loop runs max_periods + 1 periods and reports not converged.
    sol_cap = simulate(model, settings=s_loop.replace(tol_mmhg2=0.0, max_periods=3))
    assert int(sol_cap.periods) == 4 and not bool(sol_cap.converged)


# ------------------------------------------------------------------ transformations


@pytest.mark.slow  # 11 s (op-by-op eager run); CI runs test_solver.py's slow tests
def test_jit_equals_eager():
    model = small_model()
    eager = simulate(model, settings=FAST)
    jitted = jax.jit(lambda m: simulate(m, settings=FAST))(model)
    np.testing.assert_allclose(np.asarray(jitted.p), np.asarray(eager.p), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.asarray(jitted.q), np.asarray(eager.q), rtol=1e-12, atol=1e-9)


def _batched(models):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *models)


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_vmap_equals_loop_and_compiles_once():
    models = [
        small_model(r_scale=s, kla=StiffnessLaw(2.5e6, -15.0, k3))
        for s, k3 in [(1.0, 6.4e4), (1.3, 8.0e4), (0.8, 5.0e4), (1.1, 1.2e5)]
    ]
    traces = []

    @jax.jit
    def run(m):
        traces.append(1)
        return jax.vmap(lambda x: simulate(x, settings=FAST))(m)

    batch = run(_batched(models))
    for i, m in enumerate(models):
        single = simulate(m, settings=FAST)
        np.testing.assert_allclose(np.asarray(batch.p[i]), np.asarray(single.p), rtol=1e-10)
        np.testing.assert_allclose(np.asarray(batch.q[i]), np.asarray(single.q), rtol=1e-10, atol=1e-9)
    # A second batch of different values reuses the compiled function.
    run(_batched(models[::-1]))
    assert len(traces) == 1


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_grad_matches_central_differences():
    """d(mean MPA mid pressure)/d(k3, one radius, outlet R2) vs central FD (1e-4)."""
    net = small_network()
    base = small_model(net)
    s = SolverSettings(steps_per_period=2048, samples_per_period=64, block_samples=16, fixed_periods=1)

    def mpa(theta):
        k3, r1, r2scale = theta[0], theta[1], theta[2]
        radius = net.radius.at[1].set(r1)
        m = Model.build(
            net.with_geometry(radius=radius),
            outlet=eqx.tree_at(lambda o: o.r2, base.outlet, base.outlet.r2 * r2scale),
            inflow=base.inflow,
            stiffness=StiffnessLaw(2.5e6, -15.0, k3),
        )
        sol = simulate(m, settings=s)
        return jnp.mean(sol.p[:, 1, 0]) / MMHG, sol.status

    theta = jnp.array([6.4e4, 0.55, 1.0])
    g, status = jax.jit(jax.grad(mpa, has_aux=True))(theta)
    assert int(status) == Status.OK
    f = jax.jit(lambda x: mpa(x)[0])
    for i, step in enumerate([50.0, 1e-4, 1e-4]):
        e = jnp.zeros(3).at[i].set(step)
        fd = (f(theta + e) - f(theta - e)) / (2 * step)
        assert abs(float(g[i]) - float(fd)) <= 1e-4 * abs(float(fd)), (i, g[i], fd)


# ~1.5 min (fast_tree) and ~40 s (windkessel) of reverse-mode compiles on 2 cores;
# CI's slow command runs both (.ci/run).
@pytest.mark.parametrize(
    "outlet", [pytest.param("windkessel", marks=pytest.mark.slow),
               pytest.param("fast_tree", marks=pytest.mark.slow)]
)
def test_checkpoint_modes_give_the_same_gradient(outlet):
    """Two-level, sample-only and no rematerialisation differ in memory and time only
    (the fast tree outlet: its harmonic DFT is summed outside the checkpointed samples
    and renewed at the period boundary, inside the 2-period run)."""
    base = small_model()
    steps = 2048
    if outlet == "fast_tree":
        out = tree_outlet(base.network, inflow=base.inflow, steps_per_period=steps,
                          z_trm=3e5, convention="consistent")
        assert out.n_corrected > 0
        base = eqx.tree_at(lambda m: m.outlet, base, out)
    s = SolverSettings(steps_per_period=steps, samples_per_period=64, block_samples=16,
                       fixed_periods=2)

    def mpa(ehr, settings):
        m = eqx.tree_at(lambda m: m.ehr, base, ehr)
        return jnp.mean(simulate(m, settings=settings).p[:, 1, 0]) / MMHG

    grads = [np.asarray(jax.jit(jax.grad(lambda e, c=c: mpa(e, s.replace(checkpoint=c))))(base.ehr))
             for c in (True, "samples", False)]
    assert np.all(np.isfinite(grads[0])) and np.max(np.abs(grads[0])) > 0
    for g in grads[1:]:
        np.testing.assert_allclose(g, grads[0], rtol=1e-10, atol=1e-12 * np.max(np.abs(grads[0])))
    with pytest.raises(ValueError, match="checkpoint"):
        s.replace(checkpoint="blocks")


# ------------------------------------------------------------------ validity checks


def test_cfl_violation_raises_naming_vessel():
    model = small_model()
    with pytest.raises(ValueError, match=r"CFL condition violated in vessel \d"):
        simulate(model, settings=FAST.replace(steps_per_period=128, samples_per_period=128))


def test_outlet_count_and_stiffness_errors():
    model = small_model()
    bad = eqx.tree_at(
        lambda m: m.outlet, model, Resistance(jnp.ones(len(model.network.terminals) - 1))
    )
    with pytest.raises(ValueError, match="terminals"):
        simulate(bad, settings=FAST)
    bad = eqx.tree_at(lambda m: m.ehr, model, model.ehr.at[2].set(-1.0))
    with pytest.raises(ValueError, match="vessel 2"):
        simulate(bad, settings=FAST)
    bad = eqx.tree_at(
        lambda m: m.outlet, model, Resistance(jnp.zeros(len(model.network.terminals)))
    )
    with pytest.raises(ValueError, match="resistance"):
        simulate(bad, settings=FAST)


def test_tree_period_and_kernel_length_checked():
    model = small_model()
    nt = len(model.network.terminals)
    wrong_period = TreeConvolution(kernel=jnp.ones((nt, 2048)), period=0.9)
    with pytest.raises(ValueError, match="period"):
        simulate(eqx.tree_at(lambda m: m.outlet, model, wrong_period), settings=FAST)
    wrong_len = TreeConvolution(kernel=jnp.ones((nt, 1000)), period=0.85)
    with pytest.raises(ValueError, match="samples per period"):
        simulate(eqx.tree_at(lambda m: m.outlet, model, wrong_len), settings=FAST)


def test_settings_errors():
    with pytest.raises(ValueError, match="divide"):
        SolverSettings(steps_per_period=1000, samples_per_period=300)
    with pytest.raises(ValueError, match="block_samples"):
        SolverSettings(samples_per_period=1024, block_samples=100)


def test_inflow_sanity():
    with pytest.raises(ValueError):
        Inflow.from_samples([1.0, np.nan, 2.0, 3.0], 0.85)
    with pytest.raises(ValueError):
        Inflow.from_time_series([0.0, 0.2, 0.1, 0.5, 0.85], [1, 2, 3, 4, 5])



def test_inflow_resample_spline_converges_and_keeps_samples():
    """Periodic spline resampling: the given samples are kept, the error against a
    smooth analytic waveform falls as h⁴ (cubic spline), linear interpolation's as h²."""
    period = 1.1

    def wave(t):
        w = 2 * np.pi * t / period
        return 5.0 + 3.0 * np.sin(w) + 1.5 * np.cos(3 * w + 0.4)

    fine_t = np.arange(1000) * period / 1000
    errs_spline, errs_linear = [], []
    for k in (50, 100):
        coarse = Inflow.from_samples(wave(np.arange(k) * period / k), period)
        fine = coarse.resample(1000)
        assert fine.n_samples == 1000 and fine.period == period
        np.testing.assert_allclose(np.asarray(fine.samples[:: 1000 // k]), np.asarray(coarse.samples), atol=1e-12)
        errs_spline.append(np.max(np.abs(np.asarray(fine.samples) - wave(fine_t))))
        errs_linear.append(np.max(np.abs(np.asarray(coarse(fine_t)) - wave(fine_t))))
    assert np.log2(errs_spline[0] / errs_spline[1]) > 3.7
    assert 1.8 < np.log2(errs_linear[0] / errs_linear[1]) < 2.2
    assert errs_spline[1] < 1e-2 * errs_linear[1]
    with pytest.raises(ValueError, match="at least 4"):
        coarse.resample(3)

# ------------------------------------------------------------------ run-time status


@pytest.mark.slow  # 12 s; CI runs test_solver.py's slow tests
def test_courant_number_growing_during_the_run_is_flagged():
    """The Courant number rises with pressure and flow during a run; with the limit
    set between its value at rest (the pre-trace check) and the run's maximum the run
    stops with CFL_VIOLATED on a finite state, and max_cfl is the same with and without
    the limit up to the failing sample."""
    from cte_jax.solver import check_model, initial_wave_speed

    m = small_model()
    free = simulate(m, settings=FAST)
    assert int(free.status) == Status.OK
    h = np.asarray(m.grid_spacing())
    dt = m.inflow.period / FAST.steps_per_period
    at_rest = float(np.max(np.asarray(initial_wave_speed(m)) * dt / h))
    peak = float(free.stats.max_cfl)
    assert peak > 1.02 * at_rest
    limit = 0.5 * (at_rest + peak)
    s = FAST.replace(cfl_max=limit)
    check_model(m, s)  # at rest it passes
    sol = simulate(m, settings=s)
    assert int(sol.status) == Status.CFL_VIOLATED
    step = int(sol.stats.failed_step)
    assert 0 < step < FAST.fixed_periods * FAST.steps_per_period
    assert step % FAST.steps_per_sample == 0  # checked at the end of each sample
    assert limit < float(sol.stats.max_cfl) <= peak
    for leaf in (sol.p, sol.q, sol.area):
        assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_diverging_member_is_flagged_others_unaffected():
    """A member with a huge inflow collapses (status ≠ OK) but stays finite; the
    others equal their single runs."""
    good = [small_model(r_scale=s) for s in (1.0, 1.2)]
    bad = eqx.tree_at(lambda m: m.inflow.samples, good[0], good[0].inflow.samples * 60.0 - 2000.0)
    batch = jax.vmap(lambda m: simulate(m, settings=FAST))(_batched([good[0], bad, good[1]]))
    status = np.asarray(batch.status)
    assert status[0] == Status.OK and status[2] == Status.OK
    assert status[1] != Status.OK
    assert int(batch.stats.failed_step[1]) > 0
    for leaf in (batch.p, batch.q, batch.area):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for i, m in ((0, good[0]), (2, good[1])):
        single = simulate(m, settings=FAST)
        np.testing.assert_allclose(np.asarray(batch.p[i]), np.asarray(single.p), rtol=1e-10)
