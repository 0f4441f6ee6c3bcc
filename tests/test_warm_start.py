"""Warm start of the solver: `simulate(model, initial=sol.final_state)`.

A run split in two (the second continuing from the first's final state) equals the
unsplit run for every outlet kind (the outlet's phase, warm-up and history carry on);
continuing a converged run converges after one period and reproduces it; a warm start
from a slightly different model (Windkessel resistance, lesion severity) converges in
fewer periods than a cold start to the same answer; the warm start works under jit,
vmap (one state per member) and grad (central differences); bad states are rejected.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_lesion_solver import PERIOD, pulse_inflow, small_network

import cte_jax  # noqa: F401
from cte_jax import lesions
from cte_jax.conventions import COLEBANK2021, CONSISTENT
from cte_jax.lesions import RingLesions, WebLesions
from cte_jax.model import Model, tree_outlet
from cte_jax.outlets import Windkessel
from cte_jax.solver import SolverSettings, SolverState, Status, simulate
from cte_jax.units import MMHG
from cte_jax.wall import StiffnessLaw

KLA = StiffnessLaw(2.5e6, -15.0, 6.4e4)
SET = SolverSettings(steps_per_period=2048, samples_per_period=64, block_samples=16)


def windkessel_model(r_scale: float = 1.0, *, severity=None, convention=CONSISTENT) -> Model:
    """The small network with RCR outlets; with `severity` rings at 0, 6 and a web at 2."""
    net = small_network()
    nt = len(net.terminals)
    r0 = net.radius[jnp.asarray(net.terminals)]
    rt = r_scale * 3.0e3 * (0.3 / r0) ** 3
    out = Windkessel(r1=0.1 * rt, r2=0.9 * rt, compliance=jnp.full(nt, 2e-5))
    rings = webs = None
    if severity is not None:
        length = np.asarray(net.length)
        sev = np.asarray(severity, dtype=float)
        rings = RingLesions.build((0, 6), sev, lesions.ring_length(sev, length[[0, 6]]),
                                  length[[0, 6]], index=(0, 1))  # fmt: skip
        webs = WebLesions.build([2], [0.009], [0.5 * length[2]], index=(2,))
    return Model.build(net, outlet=out, inflow=pulse_inflow(), stiffness=KLA,
                       convention=convention, rings=rings, webs=webs)  # fmt: skip


def tree_model(kind: str) -> Model:
    """The small network with structured trees (reference convention: warm-up on)."""
    net = small_network()
    inflow = pulse_inflow()
    out = tree_outlet(net, inflow=inflow, steps_per_period=SET.steps_per_period,
                      convention=COLEBANK2021, kind=kind)  # fmt: skip
    return Model.build(net, outlet=out, inflow=inflow, stiffness=KLA, convention=COLEBANK2021)


def _max_rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# One jitted entry point shared by the tests (jax caches a compile per model
# structure, initial-state presence and period count).
RUN = jax.jit(
    lambda m, s0, n: simulate(m, settings=SET.replace(fixed_periods=n), initial=s0),
    static_argnums=2,
)
TIGHT = SET.replace(tol_mmhg2=1e-14, max_periods=60)
RUN_LOOP = jax.jit(lambda m, s0: simulate(m, settings=TIGHT, initial=s0))


@pytest.mark.parametrize(
    "kind", ["windkessel", pytest.param("lesions", marks=pytest.mark.slow),
             pytest.param("fast", marks=pytest.mark.slow),  # > 20 s on 2 cores; CI runs both
             pytest.param("exact", marks=pytest.mark.slow)]
)
def test_split_run_equals_unsplit_run(kind):
    """2 periods at once = 1 period + 1 period continued from its final state, to
    1e-10 relative in every waveform and every carried state (time, inflow phase,
    outlet filter states / convolution history, warm-up, junction guesses)."""
    if kind == "windkessel":
        model = windkessel_model()
    elif kind == "lesions":
        model = windkessel_model(severity=(0.8, 0.7))
    else:
        model = tree_model(kind)
    whole = RUN(model, None, 2)
    first = RUN(model, None, 1)
    rest = RUN(model, first.final_state, 1)
    assert int(whole.status) == int(rest.status) == Status.OK
    for name in ("p", "q", "area", "t"):
        assert _max_rel(getattr(rest, name), getattr(whole, name)) < 1e-10, name
    for a, b in zip(jax.tree_util.tree_leaves(rest.final_state),
                    jax.tree_util.tree_leaves(whole.final_state), strict=True):  # fmt: skip
        assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12 * np.max(np.abs(b)))
    assert int(rest.stats.steps) == SET.steps_per_period
    assert int(rest.final_state.step) == 2 * SET.steps_per_period
    assert float(rest.stats.last_sse_mmhg2) == pytest.approx(float(whole.stats.last_sse_mmhg2),
                                                              rel=1e-6)  # fmt: skip


@pytest.mark.slow  # 14 s; CI runs it
def test_continue_converged_run_and_warm_start_from_a_nearby_model():
    """(a) Converged cold run (tight tolerance) → warm run of the same model: the first
    period already passes the test, the second is reported; equal to 1e-8 mmHg
    (measured 7e-12). (b) Warm start of a model with 10 % larger outlet resistances
    from (a)'s state: fewer periods than its cold start, the same periodic state."""
    model = windkessel_model()
    cold = RUN_LOOP(model, None)
    assert bool(cold.converged) and int(cold.periods) >= 4
    warm = RUN_LOOP(model, cold.final_state)
    assert bool(warm.converged) and int(warm.periods) <= 2
    diff = np.max(np.abs(np.asarray(warm.p_mmhg()) - np.asarray(cold.p_mmhg())))
    print("cold periods", int(cold.periods), "warm periods", int(warm.periods), "max |Δp|", diff)
    assert diff < 1e-8
    # The reported period continues the time axis.
    assert float(warm.t[0]) == pytest.approx(float(cold.t[0]) + int(warm.periods) * PERIOD)
    other = windkessel_model(1.1)
    cold_b = RUN_LOOP(other, None)
    warm_b = RUN_LOOP(other, cold.final_state)
    assert bool(cold_b.converged) and bool(warm_b.converged)
    print("nearby model: cold", int(cold_b.periods), "warm", int(warm_b.periods))
    assert int(warm_b.periods) < int(cold_b.periods)
    diff = np.max(np.abs(np.asarray(warm_b.p_mmhg()) - np.asarray(cold_b.p_mmhg())))
    assert diff < 1e-6, diff


@pytest.mark.slow
def test_warm_start_from_a_nearby_lesion_severity_converges_faster():
    """Ring severity 0.8 → 0.85: the warm start converges in fewer periods than the
    cold start, to the same periodic state."""
    s = SET.replace(tol_mmhg2=1e-8, max_periods=60)
    run = jax.jit(lambda m, s0: simulate(m, settings=s, initial=s0))
    cold_run = jax.jit(lambda m: simulate(m, settings=s))
    prev = cold_run(windkessel_model(severity=(0.8, 0.7)))
    model = windkessel_model(severity=(0.85, 0.7))
    cold = cold_run(model)
    warm = run(model, prev.final_state)
    assert int(cold.status) == int(warm.status) == Status.OK
    assert bool(cold.converged) and bool(warm.converged)
    print("cold", int(cold.periods), "warm", int(warm.periods))
    assert int(warm.periods) < int(cold.periods)
    diff = np.max(np.abs(np.asarray(warm.p_mmhg()) - np.asarray(cold.p_mmhg())))
    assert diff < 1e-3, diff  # the per-period change allowed by tol is ~1e-5 mmHg rms


def test_warm_start_under_vmap_equals_loop():
    """A batch of models, each continued from its own state = the single runs."""
    models = [windkessel_model(r) for r in (0.9, 1.0, 1.2)]
    first = [RUN(m, None, 1) for m in models]
    singles = [RUN(m, f.final_state, 1) for m, f in zip(models, first, strict=True)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    batch = jax.jit(jax.vmap(lambda m, s0: RUN(m, s0, 1)))(
        stack(models), stack([f.final_state for f in first])
    )
    for i, one in enumerate(singles):
        assert _max_rel(batch.p[i], one.p) < 1e-12
        assert _max_rel(batch.final_state.q[i], one.final_state.q) < 1e-12


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_grad_through_a_warm_started_run_matches_central_differences():
    """d(mean MPA pressure)/d(R scale) of one period continued from a fixed state,
    and d/d(initial state) along a direction (scaling the initial flows), vs central
    differences (relative 1e-4)."""
    state0 = RUN(windkessel_model(), None, 1).final_state
    s = SET.replace(fixed_periods=1)

    def mpa(r_scale, eps):
        st = eqx.tree_at(lambda x: x.q, state0, state0.q * (1.0 + eps))
        sol = simulate(windkessel_model(r_scale), settings=s, initial=st)
        return jnp.mean(sol.p[:, 1, 0]) / MMHG

    g_r, g_e = jax.jit(jax.grad(mpa, argnums=(0, 1)))(1.0, 0.0)
    f = jax.jit(mpa)
    h = 1e-4
    fd_r = (f(1.0 + h, 0.0) - f(1.0 - h, 0.0)) / (2 * h)
    fd_e = (f(1.0, h) - f(1.0, -h)) / (2 * h)
    print("grad", float(g_r), float(fd_r), float(g_e), float(fd_e))
    assert abs(float(g_r) - float(fd_r)) < 1e-4 * abs(float(fd_r))
    assert abs(float(g_e) - float(fd_e)) < 1e-4 * max(abs(float(fd_e)), 1e-3 * abs(float(fd_r)))


def test_bad_initial_state_is_rejected():
    st = RUN(windkessel_model(), None, 1).final_state
    assert isinstance(st, SolverState)
    with pytest.raises(ValueError, match="'q'"):
        RUN(windkessel_model(), eqx.tree_at(lambda x: x.q, st, st.q[:-1]), 1)
    with pytest.raises(ValueError, match="p_inlet_mmhg"):
        s = SET.replace(fixed_periods=1, samples_per_period=128)
        simulate(windkessel_model(), settings=s, initial=st)
    with pytest.raises(ValueError, match="another layout"):  # lesion sites differ
        RUN(windkessel_model(severity=(0.8, 0.7)), st, 1)
