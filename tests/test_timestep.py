"""The Courant-number time step (`--dt auto`, `cte_jax.timestep`)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from cte_jax.case_model import case_model, default_lesions
from cte_jax.default_case import default_network
from cte_jax.inflow import parametric_inflow
from cte_jax.scenarios import build_case
from cte_jax.solver import SolverSettings, check_model, simulate
from cte_jax.timestep import (
    DEFAULT_TARGET,
    RUN_MARGIN,
    STEP_MULTIPLE,
    courant_steps,
    placeholder_outlet,
    refined_steps,
    rest_courant,
)


def _cheap(name: str):
    les = () if name == "normotensive" else default_lesions()
    case = build_case(default_network(), name, les)
    return case_model(case, inflow=parametric_inflow(),
                      outlet=placeholder_outlet(len(case.network.topology.terminals))).model


@pytest.mark.parametrize("name", ["normotensive", "d"])
def test_auto_steps_are_the_smallest_multiple_meeting_the_target(name):
    model = _cheap(name)
    n = courant_steps(model)
    assert n % STEP_MULTIPLE == 0
    goal = DEFAULT_TARGET / RUN_MARGIN
    assert rest_courant(model, n) <= goal
    if n > STEP_MULTIPLE:  # one multiple fewer would miss it
        assert rest_courant(model, n - STEP_MULTIPLE) > goal


def test_rest_courant_is_the_one_the_solver_checks():
    """The solver's own pre-run check (`check_model`) refuses exactly the steps whose
    rest Courant number exceeds the limit."""
    model = _cheap("d")
    rate_steps = rest_courant(model, 1) * 1.0  # Courant number at one step per period
    n_ok = int(np.ceil(rate_steps / 0.999))
    n_bad = int(np.floor(rate_steps / 1.001))
    check_model(model, SolverSettings(steps_per_period=n_ok, samples_per_period=1, block_samples=1))
    with pytest.raises(ValueError, match="CFL condition violated"):
        check_model(model, SolverSettings(steps_per_period=n_bad, samples_per_period=1, block_samples=1))


def test_refined_steps_grow_and_reach_the_target():
    assert refined_steps(8192, 0.95) == 9216  # at least one multiple more
    n = refined_steps(4096, 1.8)
    assert n % STEP_MULTIPLE == 0 and 1.8 * 4096 / n <= DEFAULT_TARGET
    assert refined_steps(4096, float("nan")) == 8192


def test_bad_targets_are_refused():
    model = _cheap("normotensive")
    with pytest.raises(ValueError, match="target"):
        courant_steps(model, target=1.5)
    with pytest.raises(ValueError, match="margin"):
        courant_steps(model, margin=0.5)


@pytest.mark.slow  # a whole built-in run (minutes under load)
def test_a_run_at_the_auto_step_stays_below_the_target():
    """The guarantee itself, on the built-in case d (the stiffest scenario): over a
    period from rest, the largest Courant number the solver measures is ≤ 0.9."""
    from cte_jax.case_model import scenario

    n = courant_steps(_cheap("d"))
    model = scenario("d", steps_per_period=n).model
    settings = SolverSettings(steps_per_period=n, samples_per_period=32, block_samples=32,
                              fixed_periods=1)
    sol = jax.jit(lambda m: simulate(m, settings=settings))(model)
    assert int(sol.status) == 0
    assert float(sol.stats.max_cfl) <= DEFAULT_TARGET, float(sol.stats.max_cfl)


@pytest.mark.slow  # a whole built-in run (minutes under load)
def test_simulate_dt_auto_is_the_consistent_default(tmp_path, capsys):
    from cte_jax.cli import main

    rc = main(["simulate", "--max-periods", "1", "--quiet", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    n = courant_steps(_cheap_builtin_simulate())
    assert summary["steps_per_period"] == n and summary["dt_rule"] == "auto"
    assert summary["max_cfl"] <= DEFAULT_TARGET


def _cheap_builtin_simulate():
    from cte_jax.default_case import default_case
    from cte_jax.model import Model
    from cte_jax.wall import StiffnessLaw

    case = default_case()
    return Model.build(case.network, inflow=case.inflow, stiffness=StiffnessLaw(*case.k_large),
                       outlet=placeholder_outlet(len(case.network.topology.terminals)))


@pytest.mark.slow  # a whole built-in run (minutes under load)
def test_simulate_reruns_a_step_that_crosses_the_limit(monkeypatch, capsys):
    """The safety net: an automatic step whose run crosses CFL 1 is rerun finer, and
    the run says so."""
    import cte_jax.timestep as ts
    from cte_jax.cli import main

    model = _cheap_builtin_simulate()
    # one multiple above the rest limit: rest < 1, the run (flow, distension) above it
    too_coarse = int(np.ceil(rest_courant(model, 1) / STEP_MULTIPLE)) * STEP_MULTIPLE
    monkeypatch.setattr(ts, "courant_steps", lambda m, **kw: too_coarse)
    rc = main(["simulate", "--max-periods", "1", "--json"])
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert rc == 0 and summary["ok"]
    assert summary["cfl_reruns"] and summary["cfl_reruns"][0]["steps_per_period"] == too_coarse
    assert summary["cfl_reruns"][0]["max_cfl"] > 1.0
    assert summary["steps_per_period"] > too_coarse
    assert "rerunning at" in out.err
