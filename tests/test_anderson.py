"""Anderson mixing of the period map (`SolverSettings.anderson`): the same periodic
state in fewer periods, member by member under vmap, and the mixing step itself."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401  (float64)
from cte_jax.case_model import case_model, mpa_mean_mmhg, with_lesion_values
from cte_jax.inflow import parametric_inflow
from cte_jax.network import Network
from cte_jax.outlets import Windkessel
from cte_jax.scenarios import Lesion, build_case
from cte_jax.solver import SolverSettings, _anderson_mix, simulate

STEPS = 2048


def _case_d_model():
    """MPA → (LPA, RPA) → 4 terminals; ring on the LPA, web on the RPA; case d."""
    net = Network.build([4.0, 3.0, 3.0] + [2.5] * 4, [1.4, 1.0, 1.0] + [0.6] * 4,
                        [[1, 2], [3, 4], [5, 6]] + [[]] * 4, points_per_cm=2)
    case = build_case(net, "d", (Lesion("ring", 1, 0.9), Lesion("web", 2, 0.009)))
    nt = len(case.network.topology.terminals)
    rt = jnp.full(nt, 2.0e3)
    out = Windkessel(r1=0.1 * rt, r2=0.9 * rt, compliance=jnp.full(nt, 5e-4))
    return case_model(case, inflow=parametric_inflow(), steps_per_period=STEPS,
                      outlet=out).model


def _settings(depth: int) -> SolverSettings:
    return SolverSettings(steps_per_period=STEPS, samples_per_period=64, block_samples=16,
                          max_periods=30, anderson=depth)


@pytest.fixture(scope="module")
def model():
    return _case_d_model()


@pytest.fixture(scope="module")
def mixed(model):
    return jax.jit(lambda m: simulate(m, settings=_settings(2)))(model)


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_same_periodic_state_in_fewer_periods(model, mixed):
    """Against the plain loop run to Σ (Δp)² < 1e-14 mmHg² (the periodic state to
    round-off): the mixed run stops earlier than the plain loop at the default
    tolerance would, and lands closer to the periodic state than the per-period change
    the test allows (measured: 6 periods against 13, mPAP off by 1.5e-4 mmHg against
    8.9e-4 for the plain loop's stop)."""
    changes = []
    tight = _settings(0).replace(tol_mmhg2=1e-14, max_periods=80,
                                 progress=lambda k, c: changes.append((k, c)))
    truth = jax.jit(lambda m: simulate(m, settings=tight))(model)
    jax.block_until_ready(truth)
    assert int(truth.status) == int(mixed.status) == 0
    assert bool(truth.converged) and bool(mixed.converged)
    # where the plain loop with the default tolerance stops: one period after the
    # first change below it (the same trajectory as the tight run)
    hit = next(k for k, c in changes if c < _settings(0).tol_mmhg2)
    assert int(mixed.periods) <= hit + 1 - 4
    dp = np.abs(np.asarray(mixed.p) - np.asarray(truth.p)) / 1333.22
    assert dp.max() < 1e-3
    assert abs(float(mpa_mean_mmhg(model, mixed) - mpa_mean_mmhg(model, truth))) < 5e-4
    # the reported period is a plain run of the model: one more period changes the
    # inlet pressure by less than the tolerance
    more = simulate(model, settings=_settings(0).replace(fixed_periods=1),
                    initial=mixed.final_state)
    assert float(more.stats.last_sse_mmhg2) < 1e-3


@pytest.mark.slow  # > 20 s on 2 cores; CI's slow command runs it (README, Tests)
def test_vmapped_members_mix_independently(model, mixed):
    """Member 0 (the model's own severity) of a batch with a milder second member is
    the single run: each member keeps its own history and stops at its own period
    (the batch runs on until both have)."""

    def run(s):
        m = with_lesion_values(model, severity=s[None])
        return simulate(m, settings=_settings(2))

    batch = jax.jit(jax.vmap(run))(jnp.array([0.9, 0.0]))
    assert np.all(np.asarray(batch.status) == 0) and np.all(np.asarray(batch.converged))
    assert int(batch.periods[0]) == int(mixed.periods)
    np.testing.assert_allclose(np.asarray(batch.p[0]), np.asarray(mixed.p), rtol=1e-10)


def test_mixing_solves_a_linear_fixed_point_in_dimension_plus_one_maps():
    """For an affine contraction G(x) = A x + b in R^n, Anderson with depth ≥ n is
    GMRES-equivalent: the iterate after n + 1 maps is the fixed point."""
    rng = np.random.default_rng(3)
    n = 3
    a = 0.5 * rng.normal(size=(n, n)) / np.sqrt(n)
    b = rng.normal(size=n)
    fixed = np.linalg.solve(np.eye(n) - a, b)
    depth = n
    g_hist = jnp.zeros((depth + 1, n))
    f_hist = jnp.zeros((depth + 1, n))
    x = jnp.zeros(n)
    for k in range(n + 1):
        g = jnp.asarray(a) @ x + jnp.asarray(b)
        g_hist = jnp.concatenate([g_hist[1:], g[None]])
        f_hist = jnp.concatenate([f_hist[1:], (g - x)[None]])
        x = _anderson_mix(g_hist, f_hist, jnp.asarray(min(k + 1, depth + 1)), n)
    np.testing.assert_allclose(np.asarray(x), fixed, rtol=1e-9, atol=1e-12)
    # one map from the same start is nowhere near
    assert np.linalg.norm(b - fixed) > 1e-2


def test_depth_is_checked():
    with pytest.raises(ValueError, match="anderson"):
        SolverSettings(anderson=-1)
    with pytest.raises(ValueError, match="anderson"):
        SolverSettings(anderson=9)


def test_cli_default_depth_by_convention():
    import argparse

    from cte_jax.commands._common import ANDERSON_DEFAULT, anderson_depth

    none = argparse.Namespace(anderson=None)
    assert anderson_depth(none, "colebank2021") == 0
    assert anderson_depth(none, "consistent") == ANDERSON_DEFAULT == 2
    assert anderson_depth(argparse.Namespace(anderson=0), "consistent") == 0
    assert anderson_depth(argparse.Namespace(anderson=3), "colebank2021") == 3
