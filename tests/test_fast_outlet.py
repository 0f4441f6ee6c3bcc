"""The fast structured-tree outlet: pole–residue fits (`cte_jax.poles`) and `TreePoles`.

Fit accuracy against the computed tree admittance, stability of every pole, passivity,
exactness of the DC admittance and of the corrected harmonics, the outlet's own
recursion against its frequency response, grouping of identical trees, the steady
state against the exact convolution on a small network, gradients against central
differences and vmap over Z_trm. The full-size comparison with the reference solver
is in `test_solver_reference.py`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401
from cte_jax.conventions import COLEBANK2021, CONSISTENT
from cte_jax.inflow import Inflow
from cte_jax.model import Model, tree_outlet
from cte_jax.network import Network
from cte_jax.outlets import TreePoles
from cte_jax.poles import (
    fit_admittance,
    fit_report,
    frequency_response,
    place_poles,
)
from cte_jax.solver import SolverSettings, Status, simulate
from cte_jax.tree import StructuredTree, admittance_kernel, root_impedance
from cte_jax.units import MMHG
from cte_jax.wall import StiffnessLaw

KLA = StiffnessLaw(2.5e6, -15.0, 6.4e4)
K_REF = 16384  # the reference's steps per period
PERIOD = 0.85


def small_network() -> Network:
    """0 → (1, 2); 1 → (3, 4, 5); 2 → 6 (joint); 6 → (7, 8); terminals 3, 4, 5, 7, 8."""
    length = [3.0, 2.5, 2.0, 1.5, 1.2, 1.0, 1.1, 1.3, 0.9]
    radius = [0.8, 0.55, 0.6, 0.3, 0.32, 0.28, 0.58, 0.4, 0.35]
    daughters = [[1, 2], [3, 4, 5], [6], [], [], [], [7, 8], [], []]
    return Network.build(length, radius, daughters, points_per_cm=4)


def pulse_inflow(k: int = 128, mean: float = 60.0, amp: float = 40.0) -> Inflow:
    t = np.arange(k) * PERIOD / k
    return Inflow.from_samples(mean + amp * np.sin(2 * np.pi * t / PERIOD) ** 3, PERIOD)


def tree_admittance(radii, convention, n_steps: int) -> np.ndarray:
    tree = StructuredTree.normotensive(jnp.asarray(radii))
    return 1.0 / np.asarray(root_impedance(tree, n_steps // 2 + 1, PERIOD, convention=convention))


# ------------------------------------------------------------------ the fit


@pytest.mark.parametrize(
    ("convention", "pure_band_tol"),
    [(COLEBANK2021, 0.025), (CONSISTENT, 0.06)],
    ids=["colebank2021", "consistent"],
)
def test_fit_accuracy_stability_passivity_dc(convention, pure_band_tol):
    """Reference-size trees (dt = T/16384; root radii 0.05, 0.13, 0.31 cm, the range of
    the normotensive outlets), default fit (16 pairs + 2 real poles, 16 corrected
    harmonics). Measured: pure-IIR error on harmonics ≤ 16 ≤ 1.9 % (COLEBANK2021; the
    rest is the kernel's non-causal wrap-around tail, see `cte_jax.poles`) / ≤ 3.3 %
    (CONSISTENT) of Y_0 (≤ 7 % over the 18 normotensive radii); corrected harmonics and
    DC to round-off; passivity margin ≥ 0.12. The vector-fitting iterations that place
    the poles are sensitive to the BLAS's rounding: on an AVX-512 CPU (2026-12-25) the
    0.31-cm tree's pure-IIR error is 5.4 % (2.3 % and 2.9 % for the others), hence 6 %
    for CONSISTENT."""
    y = tree_admittance([0.05, 0.13, 0.31], convention, K_REF)
    fit = fit_admittance(y, K_REF)
    rep = fit_report(fit, y, K_REF)
    print(rep)
    assert np.all(rep.max_pole_radius < np.exp(-4.0 / K_REF) + 1e-12)  # stable, τ ≤ T/4
    assert np.all(rep.dc_error < 1e-9)  # Σ_m h_m = H(1) = 1/Z(0)
    assert np.all(rep.band_error_corrected < 1e-8)
    assert np.all(rep.band_error < pure_band_tol)
    assert np.all(rep.max_error < 0.2)
    assert np.all(rep.passivity_margin > 0.05)  # Re H ≥ 0.05 H(1) on the whole circle
    # Against the exact kernel in time: the periodised impulse response of the fit with
    # the correction reproduces the kernel's low-pass part (harmonics ≤ 16) exactly.
    h_exact = np.asarray(admittance_kernel(
        StructuredTree.normotensive(jnp.array([0.13])), K_REF, PERIOD, convention=convention
    ))[0] * (PERIOD / K_REF)  # fmt: skip
    theta = 2 * np.pi * np.arange(K_REF // 2 + 1) / K_REF
    hf = np.array(frequency_response(fit.direct[1], fit.residues[1], fit.poles[1], theta))
    hf[1:17] += np.asarray(fit.correction[1])
    lowpass = np.zeros(K_REF // 2 + 1)
    lowpass[:17] = 1.0
    err = np.fft.irfft((hf - np.fft.rfft(h_exact)) * lowpass, n=K_REF)
    assert np.max(np.abs(err)) < 1e-10 * np.max(np.abs(h_exact))


def test_place_poles_conjugate_split_and_errors():
    y = tree_admittance([0.2], COLEBANK2021, 2048)[0]
    poles = place_poles(y, 2048, n_complex=6, n_real=3)
    assert poles.shape == (9,)
    assert np.all(np.abs(poles[:3].imag) == 0) and np.all(poles[3:].imag > 0)
    assert np.all(np.abs(poles) < 1)
    with pytest.raises(ValueError, match="harmonics"):
        place_poles(y[:-1], 2048)

    @jax.jit
    def traced(yy):
        return fit_admittance(yy[None], 2048).direct

    with pytest.raises(ValueError, match="pass fixed `poles`"):
        traced(jnp.asarray(y))


def test_outlet_recursion_matches_frequency_response():
    """Drive `TreePoles.affine/update` with p = 1 + cos(θ_j n) (one corrected harmonic,
    one beyond J): after the transient, q = Y_0 + Re(Y_j e^{iθ_j n}) for j ≤ J and
    Re(H(e^{iθ_j}) e^{iθ_j n}) beyond — the recursion, the DC sum and the harmonic
    correction (phases included) as documented."""
    k, n_corr = 256, 8
    y = tree_admittance([0.15], CONSISTENT, k)
    fit = fit_admittance(y, k, n_corrected=n_corr)
    out = TreePoles.from_fit(fit, period=PERIOD, n_steps=k)
    dt = PERIOD / k
    n_periods = 8
    lev = jnp.arange(1, n_periods * k + 1)

    def drive(j, block):
        """The solver's protocol with blocks of `block` steps."""
        const = out.prepare(k, block, dt)
        p_all = 1.0 + jnp.cos(2 * jnp.pi * j * lev / k)

        def step(carry, x):
            ctx, bst, st, acc = carry
            n, p = x
            a, b = out.affine(const, ctx, st, n, dt)
            q = a * p + b
            st = out.update(const, ctx, st, p, q, n, dt)
            acc = jax.tree_util.tree_map(jnp.add, acc, out.accumulate(const, p, n))
            return (ctx, bst, st, acc), q

        def block_body(carry, x):
            bst, st = carry
            n, _ = x
            ctx = out.begin_block(const, bst, n[0], dt)
            (_, bst, st, acc), q = jax.lax.scan(step, (ctx, bst, st, out.accumulator()), x)
            return out.end_block(const, ctx, bst, st, acc), q

        xs = jax.tree_util.tree_map(lambda v: v.reshape((-1, block) + v.shape[1:]),
                                    (lev - 1, p_all[:, None]))
        _, q = jax.lax.scan(block_body, out.init_state(0.0, k, block), xs)
        return np.asarray(q.reshape(-1, 1)[-k:, 0]), np.asarray(lev[-k:])

    for j, block in ((3, 1), (3, 64), (20, 16)):
        q, n = drive(j, block)
        h = y[0, j] if j <= n_corr else complex(
            frequency_response(fit.direct[0], fit.residues[0], fit.poles[0],
                               jnp.array([2 * np.pi * j / k]))[0]
        )  # fmt: skip
        expect = np.real(y[0, 0]) + np.real(h * np.exp(2j * np.pi * j * n / k))
        np.testing.assert_allclose(q, expect, rtol=0, atol=1e-9 * np.real(y[0, 0]))
    # Warm-up: purely resistive (q = d p) during the first period.
    warm = TreePoles.from_fit(fit, period=PERIOD, n_steps=k, warmup=True)
    const = warm.prepare(k, 1, dt)
    bst, st = warm.init_state(0.0, k, 1)
    for n in range(3):
        ctx = warm.begin_block(const, bst, jnp.asarray(n), dt)
        a, b = warm.affine(const, ctx, st, jnp.asarray(n), dt)
        assert float(b[0]) == 0.0
        st = warm.update(const, ctx, st, jnp.ones(1), a, jnp.asarray(n), dt)
        bst, st = warm.end_block(const, ctx, bst, st,
                                 warm.accumulate(const, jnp.ones(1), jnp.asarray(n)))


def test_tree_outlet_groups_identical_trees():
    """Outlets sharing a root radius are computed once; the result equals the
    per-outlet kernels."""
    length = [3.0, 2.0, 2.0, 1.5, 1.5, 1.5, 1.5]
    radius = [1.0, 0.7, 0.7, 0.3, 0.3, 0.25, 0.3]
    net = Network.build(length, radius, [[1, 2], [3, 4], [5, 6], [], [], [], []],
                        points_per_cm=4)
    k = 1024
    out = tree_outlet(net, inflow=pulse_inflow(), steps_per_period=k, kind="exact",
                      convention=COLEBANK2021)
    r_t = net.radius[jnp.asarray(net.terminals)]
    ref = admittance_kernel(StructuredTree.normotensive(r_t), k, PERIOD, convention=COLEBANK2021)
    np.testing.assert_allclose(np.asarray(out.kernel), np.asarray(ref), rtol=1e-12, atol=0)
    fast = tree_outlet(net, inflow=pulse_inflow(), steps_per_period=k, convention=COLEBANK2021)
    assert isinstance(fast, TreePoles) and fast.poles.shape[0] == 4
    np.testing.assert_array_equal(np.asarray(fast.poles[0]), np.asarray(fast.poles[1]))
    np.testing.assert_array_equal(np.asarray(fast.residues[0]), np.asarray(fast.residues[3]))
    assert not np.array_equal(np.asarray(fast.residues[0]), np.asarray(fast.residues[2]))
    # Refit with the poles given: only the fit harmonics of Z are evaluated; same result.
    again = tree_outlet(net, inflow=pulse_inflow(), steps_per_period=k, convention=COLEBANK2021,
                        poles=fast.poles)
    for a, b in ((again.direct, fast.direct), (again.residues, fast.residues),
                 (again.correction, fast.correction)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=0)
    with pytest.raises(ValueError, match="kind"):
        tree_outlet(net, inflow=pulse_inflow(), steps_per_period=k, kind="poles")


def test_tree_poles_checks():
    net = small_network()
    inflow = pulse_inflow()
    out = tree_outlet(net, inflow=inflow, steps_per_period=1024, convention=COLEBANK2021)
    model = Model.build(net, outlet=out, inflow=inflow, stiffness=KLA)
    s = SolverSettings(steps_per_period=2048, samples_per_period=128, block_samples=16,
                       fixed_periods=1)
    with pytest.raises(ValueError, match="fitted for 1024 steps"):
        simulate(model, settings=s)
    bad = eqx.tree_at(lambda o: o.poles, out, out.poles.at[2, 0].set(1.0001))
    with pytest.raises(ValueError, match=r"terminal vessel 5 has an unstable pole"):
        simulate(eqx.tree_at(lambda m: m.outlet, model, bad),
                 settings=s.replace(steps_per_period=1024, samples_per_period=64))


# ------------------------------------------------------------------ in the solver

SMALL = SolverSettings(steps_per_period=2048, samples_per_period=128, block_samples=16)


def _run(net, inflow, convention, **outlet):
    out = tree_outlet(net, inflow=inflow, steps_per_period=SMALL.steps_per_period,
                      convention=convention, **outlet)
    model = Model.build(net, outlet=out, inflow=inflow, stiffness=KLA, convention=convention)
    sol = jax.jit(lambda m: simulate(m, settings=SMALL))(model)
    assert int(sol.status) == Status.OK
    return sol


@pytest.mark.parametrize(
    ("convention", "tol_corrected", "tol_pure"),
    [pytest.param(COLEBANK2021, 1e-4, 0.05, marks=pytest.mark.slow),  # > 20 s; CI runs it
     pytest.param(CONSISTENT, 0.01, None, marks=pytest.mark.slow)],  # 15 s; CI runs it
    ids=["colebank2021", "consistent"],
)
def test_fast_steady_state_matches_exact_small_network(convention, tol_corrected, tol_pure):
    """Periodic steady state of a 9-vessel network with 5 structured trees, dt = T/2048:
    fast vs exact outlet on every vessel's inlet, midpoint and outlet pressure. Measured
    max |Δp|: 2.7e-6 mmHg (COLEBANK2021), 3.5e-3 mmHg (CONSISTENT); pure IIR
    (no harmonic correction, COLEBANK2021) 5e-3 mmHg."""
    net = small_network()
    inflow = pulse_inflow()
    exact = _run(net, inflow, convention, kind="exact")
    fast = _run(net, inflow, convention)
    pe, pf = np.asarray(exact.p_mmhg()), np.asarray(fast.p_mmhg())
    diff = np.abs(pf - pe).max()
    print(convention.name, "max |Δp| fast vs exact (mmHg)", diff, "periods",
          int(exact.periods), int(fast.periods))
    assert diff < tol_corrected
    assert abs(pf[:, 1, 0].mean() - pe[:, 1, 0].mean()) < 1e-4
    assert abs(int(fast.periods) - int(exact.periods)) <= 2
    if tol_pure is not None:
        pure = np.asarray(_run(net, inflow, convention, n_corrected=0).p_mmhg())
        print("pure IIR max |Δp| (mmHg)", np.abs(pure - pe).max())
        assert np.abs(pure - pe).max() < tol_pure
        assert abs(pure[:, 1, 0].mean() - pe[:, 1, 0].mean()) < 1e-3


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_grad_through_fast_outlet_matches_central_differences():
    """d(mean MPA mid pressure)/d(k3^la, log Z_trm, k3^sa, radius of vessel 1) through
    the fast outlet (poles fixed from a fit at the nominal parameters, residues and
    correction refitted inside the traced function; COLEBANK2021 with Z_trm = 1e7 as in
    case c, 2 periods, dt = T/2048) against central differences, relative 1e-4
    (measured agreement ≤ 7e-7)."""
    net = small_network()
    inflow = pulse_inflow()
    k = 2048
    s = SolverSettings(steps_per_period=k, samples_per_period=64, block_samples=16,
                       fixed_periods=2)
    z0 = 1.0e7
    poles = tree_outlet(net, inflow=inflow, steps_per_period=k, convention=COLEBANK2021,
                        z_trm=z0).poles
    k1, k2 = 2.5e7, -15.0

    def mpa(theta):
        k3la, log_z, k3sa, r1 = theta
        out = tree_outlet(net, inflow=inflow, steps_per_period=k, convention=COLEBANK2021,
                          k_sa=(k1, k2, k3sa), z_trm=jnp.exp(log_z), poles=poles)
        m = Model.build(net.with_geometry(radius=net.radius.at[1].set(r1)), outlet=out,
                        inflow=inflow, stiffness=StiffnessLaw(2.5e6, -15.0, k3la),
                        convention=COLEBANK2021)
        sol = simulate(m, settings=s)
        return jnp.mean(sol.p[:, 1, 0]) / MMHG, sol.status

    theta = jnp.array([6.4e4, np.log(z0), 8.0e5, 0.55])
    g, status = jax.jit(jax.grad(mpa, has_aux=True))(theta)
    assert int(status) == Status.OK
    assert np.all(np.isfinite(np.asarray(g)))
    f = jax.jit(lambda x: mpa(x)[0])
    for i, step in enumerate([50.0, 1e-3, 500.0, 1e-4]):
        e = jnp.zeros(4).at[i].set(step)
        fd = (f(theta + e) - f(theta - e)) / (2 * step)
        print(i, float(g[i]), float(fd))
        assert abs(float(g[i]) - float(fd)) <= 1e-4 * abs(float(fd)), (i, g[i], fd)


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_vmap_over_terminal_impedance_matches_loop():
    """A batch over Z_trm (fast outlet refitted per member with shared poles) equals
    the members run one by one."""
    net = small_network()
    inflow = pulse_inflow()
    k = 2048
    s = SolverSettings(steps_per_period=k, samples_per_period=64, block_samples=16,
                       fixed_periods=1)
    poles = tree_outlet(net, inflow=inflow, steps_per_period=k).poles

    def run(z):
        out = tree_outlet(net, inflow=inflow, steps_per_period=k, z_trm=z, poles=poles)
        return simulate(Model.build(net, outlet=out, inflow=inflow, stiffness=KLA), settings=s).p

    zs = jnp.array([5e4, 2e5])
    batch = jax.jit(jax.vmap(run))(zs)
    for i in range(2):
        np.testing.assert_allclose(np.asarray(batch[i]), np.asarray(jax.jit(run)(zs[i])),
                                   rtol=1e-10)
