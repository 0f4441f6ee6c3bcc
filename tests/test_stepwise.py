"""`simulate_stepwise`: the convergence loop driven from the host equals `simulate`'s
`lax.while_loop` bit for bit (cold, warm, Anderson on and off, lesions, tree outlets),
reports every period, compiles no host callback, and refuses what it cannot do."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from test_warm_start import SET, tree_model, windkessel_model

import cte_jax  # noqa: F401
from cte_jax.solver import (
    SolverSettings,
    _stepwise_period,
    _stepwise_start,
    simulate,
    simulate_stepwise,
)


def _bits_equal(a, b) -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)


CASES = {
    "windkessel-plain": (lambda: windkessel_model(), SET.replace(anderson=0)),
    "windkessel-anderson": (lambda: windkessel_model(), SET.replace(anderson=2)),
    "lesions-anderson": (lambda: windkessel_model(severity=[0.6, 0.4]), SET.replace(anderson=2)),
    "tree-fast": (lambda: tree_model("fast"), SET.replace(anderson=0)),
}
# ~10 s each (four compilations); the default suite runs the Anderson case, CI's slow
# command the others
SLOW = {"windkessel-plain", "lesions-anderson", "tree-fast"}


@pytest.mark.parametrize(
    "case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW else c for c in CASES]
)
def test_stepwise_equals_the_while_loop_bit_for_bit(case):
    build, settings = CASES[case]
    model = build()
    ref = jax.jit(lambda m: simulate(m, settings=settings))(model)
    seen: list[tuple[int, float]] = []
    got = simulate_stepwise(model, settings=settings, on_period=lambda k, s: seen.append((k, s)))
    _bits_equal(got, ref)
    # every period reported once, in order, the last change as the solution's
    assert [k for k, _ in seen] == list(range(1, int(ref.periods) + 1))
    assert np.isinf(seen[0][1]) and seen[-1][1] == float(ref.stats.last_sse_mmhg2)
    assert bool(ref.converged) and int(ref.periods) >= 3


@pytest.mark.slow
def test_warm_start_equals_the_while_loop():
    model = windkessel_model()
    settings = SET.replace(anderson=2)
    start = jax.jit(lambda m: simulate(m, settings=settings.replace(fixed_periods=2)))(model)
    nearby = windkessel_model(1.1)
    ref = jax.jit(lambda m, s0: simulate(m, settings=settings, initial=s0))(nearby, start.final_state)
    got = simulate_stepwise(nearby, settings=settings, initial=start.final_state)
    _bits_equal(got, ref)


def test_no_host_callback_is_compiled():
    model = windkessel_model()
    carry, _ = _stepwise_start.lower(model, SET, None).out_info
    text = _stepwise_period.lower(model, SET, False, carry).as_text()
    assert "callback" not in text.lower()
    # while simulate with a progress function does compile one (the reason for all this)
    with_cb = SET.replace(progress=lambda k, s: None)
    assert "callback" in jax.jit(lambda m: simulate(m, settings=with_cb)).lower(model).as_text()


def test_refuses_what_it_cannot_do():
    model = windkessel_model()
    with pytest.raises(ValueError, match="on_period instead"):
        simulate_stepwise(model, settings=SET.replace(progress=lambda k, s: None))
    with pytest.raises(ValueError, match="on_period instead"):
        simulate_stepwise(model, settings=SET.replace(fixed_periods=2))
    with pytest.raises(ValueError, match="concrete model"):
        jax.jit(lambda m: simulate_stepwise(m, settings=SET).p_mean)(model)
    with pytest.raises(ValueError):  # check_model: a step that breaks CFL at rest
        simulate_stepwise(model, settings=SolverSettings(steps_per_period=16, samples_per_period=16,
                                                         block_samples=16))
