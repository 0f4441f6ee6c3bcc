"""Sensitivities through a fixed-period run: reverse mode vs central differences, jvp vs vjp.

The small synthetic 9-vessel network of `test_lesion_solver.py` (two rings, one web,
Windkessel outlets, coarse grid) for the lesion, wall and radius parameters; the same
network with fast structured-tree outlets for k^sa and Z_trm. Reverse mode compiles
for minutes on the shared 2-core machine, so the broad checks are `slow`; the default
test differentiates one compiled reverse-mode Jacobian against central differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_lesion_solver import KLA, SET, lesion_model, pulse_inflow, small_network

from cte_jax import sensitivity as S
from cte_jax.model import Model, tree_outlet
from cte_jax.solver import simulate

FAST = SET.replace(fixed_periods=1, samples_per_period=32)


def _wall(model):
    v = model.n_vessels
    return S.WallLaw(np.full(v, KLA.k1), np.full(v, KLA.k2), np.full(v, KLA.k3))


def _kl_baseline():
    """A lesion-free run of the same network as the KL baseline (KL ≠ 0 at θ⁰)."""
    base = lesion_model(severity=(0.0, 0.0), k_perm=5.0)
    return S.kl_baseline(base, simulate(base, settings=FAST))


def _assert_matches_fd(jac, fd, names, *, rtol, kl_rtol=1e-3):
    for i, name in enumerate(names):
        tol = kl_rtol if name == "kl" else rtol
        scale = np.max(np.abs(jac[i]))
        err = np.abs(fd[i] - jac[i])
        # relative per entry, with a floor at 1e-6 of the row's largest entry for
        # entries that are ~0 (differences there are round-off)
        assert np.all(err <= tol * np.abs(jac[i]) + 1e-6 * scale), (name, err / scale)


@pytest.mark.slow  # ~2 min of reverse-mode compile on 2 cores
def test_reverse_mode_jacobian_matches_central_differences():
    """d(mPAP, R_MPA, KL, FFR)/d(severities, K_perm, k^la) by jax.jacrev through a
    checkpointed one-period run equals central differences: rel 1e-4 (KL 1e-3)."""
    model = lesion_model()
    ps = S.parameter_set(model, ("severity", "k_perm", "k_la"), wall=_wall(model))
    assert ps.size == 2 + 1 + 3
    prob = S.SensitivityProblem(ps, FAST, _kl_baseline())
    assert prob.output_names == ("mpap", "r_mpa", "kl", "ffr[0]", "ffr[1]", "ffr[2]")
    res = prob.jacobian()
    assert res.status == "ok"
    assert np.all(np.isfinite(res.jacobian))
    fd = S.finite_difference_jacobian(prob.outputs, ps.theta0, rel_step=1e-5)
    _assert_matches_fd(res.jacobian, fd, res.output_names, rtol=1e-4)
    # physics signs: tighter rings raise mPAP and lower their own FFR; a more
    # permeable web lowers mPAP
    j = dict(zip(ps.names, res.jacobian[0]))
    assert j["severity[0]"] > 0 and j["severity[1]"] > 0 and j["k_perm[2]"] < 0
    assert res.jacobian[3, 0] < 0 and res.jacobian[4, 1] < 0
    np.testing.assert_allclose(
        res.normalised, res.jacobian * ps.theta0[None, :] / res.values[:, None], rtol=1e-12
    )


@pytest.mark.slow
def test_radius_jacobian_matches_central_differences():
    """d(outputs)/d(r0 of every vessel), A0 and Eh/r0 (eq. 8) moving together."""
    model = lesion_model()
    ps = S.parameter_set(model, ("radius",), wall=_wall(model))
    assert ps.size == 9
    prob = S.SensitivityProblem(ps, FAST, _kl_baseline())
    res = prob.jacobian()
    assert res.status == "ok"
    fd = S.finite_difference_jacobian(prob.outputs, ps.theta0, rel_step=1e-5)
    _assert_matches_fd(res.jacobian, fd, res.output_names, rtol=1e-4)
    assert res.jacobian[0, 0] < 0  # a wider MPA lowers mPAP


@pytest.mark.slow
def test_jvp_equals_vjp_and_forward_mode_jacobian():
    """u·(J v) by jax.jvp equals (uᵀJ)·v by jax.vjp; jacfwd equals jacrev (1e-10)."""
    model = lesion_model()
    ps = S.parameter_set(model, ("severity", "k_perm", "k_la"), wall=_wall(model))
    prob = S.SensitivityProblem(ps, FAST, _kl_baseline())
    th = jnp.asarray(ps.theta0)
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.normal(size=ps.size) * ps.theta0)
    u = jnp.asarray(rng.normal(size=len(prob.output_names)))
    jv = jax.jit(lambda t, d: jax.jvp(prob.outputs, (t,), (d,))[1])(th, v)
    uj = jax.jit(lambda t, c: jax.vjp(prob.outputs, t)[1](c)[0])(th, u)
    a, b = float(u @ jv), float(uj @ v)
    assert abs(a - b) <= 1e-10 * max(abs(a), abs(b))
    rev = prob.jacobian(mode="rev").jacobian
    fwd = prob.jacobian(mode="fwd").jacobian
    np.testing.assert_allclose(fwd, rev, rtol=1e-10, atol=1e-12 * np.max(np.abs(rev)))


def _tree_model():
    net = small_network()
    inflow = pulse_inflow()
    nt = len(net.terminals)
    region = (np.arange(nt) >= 2).astype(int)
    z = np.where(region == 0, 1e6, 1e7)
    ksa = (2.5e7, -15.0, 8e5)
    out = tree_outlet(net, inflow=inflow, steps_per_period=FAST.steps_per_period, k_sa=ksa,
                      z_trm=z, kind="fast")
    model = Model.build(net, outlet=out, inflow=inflow, stiffness=KLA)
    spec = S.TreeSpec(np.full(nt, ksa[0]), np.full(nt, ksa[1]), np.full(nt, ksa[2]), z, region,
                      ("proximal", "distal"), 0.88, 0.68, 0.00075, FAST.steps_per_period)
    return model, spec


@pytest.mark.slow
def test_tree_parameters_match_central_differences():
    """d(mPAP, R_MPA)/d(k^sa, Z_trm per region) through the traced fixed-pole tree fit."""
    model, spec = _tree_model()
    ps = S.parameter_set(model, ("k_sa", "z_trm"), trees=spec)
    assert ps.names == ("k1_sa", "k2_sa", "k3_sa", "z_trm[proximal]", "z_trm[distal]")
    prob = S.SensitivityProblem(ps, FAST)
    # the fixed-pole re-fit at θ⁰ reproduces the nominal outlet's run
    y0 = np.asarray(jax.jit(prob.outputs)(jnp.asarray(ps.theta0)))
    sol = simulate(model, settings=FAST)
    np.testing.assert_allclose(y0, np.asarray(S.model_outputs(model, sol)), rtol=1e-8)
    res = prob.jacobian()
    fd = S.finite_difference_jacobian(prob.outputs, ps.theta0, rel_step=1e-5)
    _assert_matches_fd(res.jacobian, fd, res.output_names, rtol=1e-4)
    j = dict(zip(ps.names, res.jacobian[0]))
    assert j["z_trm[proximal]"] > 0 and j["z_trm[distal]"] > 0  # more resistance, more mPAP


def test_parameter_set_errors_and_normalisation():
    model = lesion_model(webs=False)
    with pytest.raises(ValueError, match="no web lesions"):
        S.parameter_set(model, ("k_perm",))
    with pytest.raises(ValueError, match="unknown parameter group"):
        S.parameter_set(model, ("stiffness",))
    with pytest.raises(ValueError, match="wall law"):
        S.parameter_set(model, ("k_la",))
    with pytest.raises(ValueError, match="tree specification"):
        S.parameter_set(model, ("z_trm",))
    bad = S.WallLaw(*(np.full(model.n_vessels, x) for x in (KLA.k1, KLA.k2, 2 * KLA.k3)))
    with pytest.raises(ValueError, match="does not reproduce"):
        S.parameter_set(model, ("k_la",), wall=bad)
    ps = S.parameter_set(model, ("severity",))
    with pytest.raises(ValueError, match="fixed_periods"):
        S.SensitivityProblem(ps, SET.replace(fixed_periods=None))
    prob = S.SensitivityProblem(ps, SET)
    # auto: forward mode while the parameters do not outnumber the outputs
    assert ps.size == 2 and len(prob.output_names) == 4 and prob.auto_mode() == "fwd"
    radii = S.SensitivityProblem(S.parameter_set(model, ("radius",)), SET)
    assert radii.parameters.size == 9 and radii.auto_mode() == "rev"
    with pytest.raises(ValueError, match="mode must be"):
        prob.jacobian(mode="adjoint")
    with pytest.raises(ValueError, match="extra_periods"):
        prob.truncation(extra_periods=0)
    with pytest.raises(ValueError, match="direction must have shape"):
        prob.truncation(direction=[1.0, 2.0, 3.0])
    # θ → model: the severities land in the rings, the ring lengths follow the rule
    m = ps.to_model(jnp.array([0.5, 0.7]))
    np.testing.assert_allclose(np.asarray(m.rings.severity), [0.5, 0.7])
    np.testing.assert_allclose(np.asarray(m.rings.length),
                               0.25 * np.array([0.5, 0.7]) * np.asarray(m.rings.vessel_length))
    s = S.normalised_sensitivity([[2.0, 1.0], [3.0, 0.0]], [0.5, 4.0], [4.0, 0.0])
    np.testing.assert_allclose(s, [[0.25, 1.0], [0.0, 0.0]])


@pytest.mark.slow  # ~2.5 min: a periodic start and four forward-mode programs
def test_truncation_estimate_tracks_the_error_against_many_periods():
    """`truncation` (J_N v vs J_(N+1) v) estimates the error of J_N v against the
    periodic state's derivative, here J_8 v from the same periodic start (measured on
    this network: N = 1 off by 12.9 % with the estimate 12.6 %; N = 2 by 0.28 %, 0.27 %)."""
    model = lesion_model()
    ps = S.parameter_set(model, ("severity", "k_perm"), wall=_wall(model))
    st = SET.replace(samples_per_period=32)
    start = simulate(model, settings=st.replace(fixed_periods=None, anderson=2))
    th = jnp.asarray(ps.theta0)

    def along(n):
        prob = S.SensitivityProblem(ps, st.replace(fixed_periods=n), initial=start.final_state)
        return prob, np.asarray(jax.jvp(prob.outputs, (th,), (th,))[1])

    prob2, d2 = along(2)
    _, d3 = along(3)
    _, d8 = along(8)
    tr = prob2.truncation()
    assert tr["periods"] == 2 and tr["extra_periods"] == 1
    est = np.array([tr["relative"][k] for k in prob2.output_names])
    np.testing.assert_allclose(est, np.abs(d2 - d3) / np.abs(d3), rtol=1e-8)
    true = np.abs(d2 - d8) / np.abs(d8)
    # the mPAP derivative of two periods is truncated (≈ 3e-3): the estimate sees it
    assert 1e-4 < true[0] < 1e-2
    assert 0.5 * true[0] <= est[0] <= 2.0 * true[0]
    assert tr["max_relative"] == pytest.approx(float(np.nanmax(est)))
