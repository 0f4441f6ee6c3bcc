"""Bounded least squares with Laplace uncertainty (cte_jax.treatment.inference).

The synthetic model is a three-element Windkessel driven by a half-sine inflow,
p(t) = F⁻¹[Z(ω) Q(ω)], Z = R1 + R2/(1 + iωR2C), with θ = (R1, R2, C) bounded
(two-sided, lower-only, two-sided: every transform kind but one is exercised by
the fit, the last by the transform tests). Data are generated here with known θ
and Gaussian noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax  # noqa: F401  (float64)
from cte_jax.treatment.inference import BoundTransform, Targets, fit, make_residual_fn

T_PERIOD = 0.85
N_T = 128
_t = np.arange(N_T) * T_PERIOD / N_T
INFLOW = np.where(_t < 0.3, 356.0 * np.sin(np.pi * _t / 0.3), 0.0)  # ml/s, mean ≈ 80
_Q = jnp.fft.rfft(jnp.asarray(INFLOW))
_OMEGA = jnp.asarray(2 * np.pi * np.fft.rfftfreq(N_T, T_PERIOD / N_T))

TRUE = np.array([0.03, 0.17, 2.0])  # R1, R2 (mmHg s/ml), C (ml/mmHg)
SIGMA = 0.5  # mmHg
LOWER = np.array([0.0, 0.0, 0.1])
UPPER = np.array([1.0, np.inf, 20.0])
THETA0 = np.array([0.1, 0.1, 1.0])


def windkessel(theta):
    r1, r2, c = theta[0], theta[1], theta[2]
    z = r1 + r2 / (1 + 1j * _OMEGA * r2 * c)
    return jnp.fft.irfft(z * _Q, n=N_T)


def residual(theta, data):
    return (windkessel(theta) - data) / SIGMA


def noisy(seed):
    rng = np.random.default_rng(seed)
    return jnp.asarray(np.asarray(windkessel(TRUE)) + SIGMA * rng.normal(size=N_T))


@pytest.fixture(scope="module")
def one_fit():
    return fit(residual, THETA0, bounds=(LOWER, UPPER), args=noisy(0))


# ----------------------------------------------------------------------------- transforms


def test_transform_roundtrip_derivative_and_bounds():
    lo = np.array([0.0, 1.0, -np.inf, -np.inf])
    hi = np.array([1.0, np.inf, 5.0, np.inf])
    th = np.array([0.3, 1e8, -2.0, 7.0])  # a Z_trm-sized one-sided parameter
    tr = BoundTransform.from_bounds(lo, hi, th)
    assert tr.kinds == (0, 1, 2, 3)
    u = tr.to_unconstrained(th)
    assert np.all(np.abs(np.asarray(u)) < 2.0)  # default scales make u = O(1)
    np.testing.assert_allclose(np.asarray(tr.to_theta(u)), th, rtol=1e-12)
    d_auto = jax.vmap(jax.grad(lambda ui, i: tr.to_theta(u.at[i].set(ui))[i]))(u, jnp.arange(4))
    np.testing.assert_allclose(np.asarray(tr.derivative(u)), np.asarray(d_auto), rtol=1e-10)
    for big in (-60.0, 60.0):  # any u maps into the (closed) box
        t = np.asarray(tr.to_theta(jnp.full(4, big)))
        assert np.all(t >= lo) and np.all(t <= hi)
        assert np.all(np.isfinite(np.asarray(jax.jacfwd(tr.to_theta)(jnp.full(4, big)))))


def test_theta0_outside_bounds_raises():
    with pytest.raises(ValueError, match="parameter 2"):
        fit(residual, np.array([0.1, 0.1, 30.0]), bounds=(LOWER, UPPER), args=noisy(0))
    with pytest.raises(ValueError, match="lower bound"):
        BoundTransform.from_bounds([1.0], [1.0], [1.0])


# ----------------------------------------------------------------------------- fit


def test_recovers_windkessel_parameters(one_fit):
    r = one_fit
    assert r.converged, r.message
    assert r.rank == 3 and r.dof == N_T - 3
    assert np.all(r.theta > LOWER) and np.all(r.theta < UPPER)
    assert not np.any(r.at_bound)
    z = (r.theta - TRUE) / r.standard_errors
    assert np.all(np.abs(z) < 3.0), z
    # Residual variance of whitened residuals with the right σ is ≈ 1.
    assert 0.7 < r.residual_variance < 1.4
    assert r.gradient_norm < 1e-6 * max(1.0, r.cost)
    np.testing.assert_allclose(r.covariance, r.covariance.T)
    np.testing.assert_allclose(np.diag(r.correlation), 1.0)
    assert np.all(np.abs(r.correlation) <= 1.0 + 1e-12)
    ci = r.intervals(0.95, space="unconstrained")
    assert np.all(ci[:, 0] >= LOWER) and np.all(ci[:, 1] <= UPPER)
    assert np.all((ci[:, 0] < r.theta) & (r.theta < ci[:, 1]))
    print(r.summary(["R1", "R2", "C"]))


def test_covariance_matches_finite_difference_hessian(one_fit):
    """Σ_θ ≈ inverse central-FD Hessian of the NLL ½‖r‖²/s² (different route)."""
    r = one_fit
    data = noisy(0)
    s2 = r.residual_variance

    def nll(theta):
        res = np.asarray(residual(jnp.asarray(theta), data))
        return 0.5 * float(res @ res) / s2

    p = r.theta.size
    h = 1e-2 * r.standard_errors
    H = np.zeros((p, p))
    for i in range(p):
        for j in range(p):
            ei = np.eye(p)[i] * h[i]
            ej = np.eye(p)[j] * h[j]
            H[i, j] = (
                nll(r.theta + ei + ej)
                - nll(r.theta + ei - ej)
                - nll(r.theta - ei + ej)
                + nll(r.theta - ei - ej)
            ) / (4 * h[i] * h[j])
    cov_fd = np.linalg.inv(0.5 * (H + H.T))
    se_fd = np.sqrt(np.diag(cov_fd))
    np.testing.assert_allclose(r.standard_errors, se_fd, rtol=0.05)
    corr_fd = cov_fd / np.outer(se_fd, se_fd)
    np.testing.assert_allclose(r.correlation, corr_fd, atol=0.05)


def test_delta_method_through_transform(one_fit):
    """D Σ_u D = Σ_θ, Σ_u from the Jacobian of the composed residual r(T(u))."""
    r = one_fit
    data = noisy(0)
    tr = r.transform
    u = jnp.asarray(r.theta_unconstrained)
    Ju = np.asarray(jax.jacfwd(lambda v: residual(tr.to_theta(v), data))(u))
    cov_u = r.residual_variance * np.linalg.inv(Ju.T @ Ju)
    np.testing.assert_allclose(r.covariance_unconstrained, cov_u, rtol=1e-6)
    D = np.asarray(tr.derivative(u))
    np.testing.assert_allclose(D[:, None] * cov_u * D[None, :], r.covariance, rtol=1e-6)
    # The reverse-mode Jacobian gives the same covariance.
    r_rev = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, jacobian="rev")
    np.testing.assert_allclose(r_rev.covariance, r.covariance, rtol=1e-8)


def test_empirical_coverage_over_seeds():
    """z = (θ̂ − θ)/SE over 30 noise seeds: ~N(0, 1) if the Laplace SEs are right."""
    z = []
    for seed in range(1, 31):
        r = fit(residual, THETA0, bounds=(LOWER, UPPER), args=noisy(seed))
        assert r.converged, (seed, r.message)
        z.append((r.theta - TRUE) / r.standard_errors)
    z = np.array(z)
    cover2 = float(np.mean(np.abs(z) < 2.0))
    spread = z.std(axis=0)
    print(f"coverage of ±2 SE: {cover2:.3f} (nominal 0.954); std of z per parameter {spread}")
    assert 0.85 <= cover2 <= 1.0
    assert np.all((spread > 0.65) & (spread < 1.4)), spread
    assert np.all(np.abs(z.mean(axis=0)) < 0.6)


def test_repeated_fits_reuse_compilation():
    traces = {"n": 0}

    def counted(theta, data):
        traces["n"] += 1
        return residual(theta, data)

    fit(counted, THETA0, bounds=(LOWER, UPPER), args=noisy(40))
    first = traces["n"]
    fit(counted, THETA0, bounds=(LOWER, UPPER), args=noisy(41))
    # Only the eager finiteness check at θ₀ runs the Python function again.
    assert traces["n"] - first == 1


def test_dense_and_linearized_step_jacobians_take_the_same_steps():
    data = noisy(5)
    dense = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data)
    lin = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, step_jacobian="linearize")
    assert dense.converged and lin.converged
    assert dense.num_steps == lin.num_steps
    np.testing.assert_allclose(dense.theta, lin.theta, rtol=1e-9)
    np.testing.assert_allclose(dense.standard_errors, lin.standard_errors, rtol=1e-7)
    # Stopped after the same few steps, the iterates agree as well (not only the optimum).
    d3 = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, max_steps=3)
    l3 = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, max_steps=3,
             step_jacobian="linearize")
    np.testing.assert_allclose(d3.theta, l3.theta, rtol=1e-9)
    assert not np.allclose(d3.theta, dense.theta, rtol=1e-6)
    with pytest.raises(ValueError, match="step_jacobian"):
        fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, step_jacobian="bwd")


def test_verbose_logs_every_step_from_inside_the_loop(capfd):
    r = fit(residual, THETA0, bounds=(LOWER, UPPER), args=noisy(0), max_steps=3, verbose=True)
    out = capfd.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("Step: ")]
    assert len(lines) == r.num_steps == 3
    assert all("Loss on this step" in ln for ln in lines)


def test_progress_reports_each_evaluation_with_its_cost():
    """One call per residual evaluation of the solve, numbered from 1, with ½‖r‖²;
    the last cost is that of the returned fit, and the result is unchanged."""
    data = noisy(0)
    seen = []
    r = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, max_steps=5,
            progress=lambda k, c: seen.append((k, c)))
    plain = fit(residual, THETA0, bounds=(LOWER, UPPER), args=data, max_steps=5)
    np.testing.assert_array_equal(r.theta, plain.theta)
    assert [k for k, _ in seen] == list(range(1, len(seen) + 1))
    assert len(seen) >= r.num_steps
    assert seen[0][1] == pytest.approx(0.5 * float(np.sum(np.asarray(residual(
        jnp.asarray(THETA0), data)) ** 2)), rel=1e-12)
    assert min(c for _, c in seen) == pytest.approx(r.cost, rel=1e-9)


def test_active_bound_is_respected_and_flagged():
    upper = UPPER.copy()
    upper[2] = 1.5  # true C = 2 lies outside
    r = fit(residual, THETA0, bounds=(LOWER, upper), args=noisy(0))
    assert r.theta[2] <= 1.5 and r.theta[2] > 1.49
    assert r.at_bound[2] and not r.at_bound[0]


def test_non_convergence_is_reported_not_raised():
    r = fit(residual, THETA0, bounds=(LOWER, UPPER), args=noisy(0), max_steps=2)
    assert not r.converged and "maximum number of steps" in r.message
    assert r.num_steps == 2


# ----------------------------------------------------------------------------- targets


def test_targets_helper_fits_summary_and_waveform():
    data = np.asarray(noisy(3))
    q_split = 0.45

    def model(theta, args):
        p = windkessel(theta)
        return {
            "p_mean": jnp.mean(p),
            "p_sys": jnp.max(p),
            "p_dia": jnp.min(p),
            "p_mpa": p,
            "lpa_fraction": q_split + 0.0 * theta[0],
            "unused": jnp.zeros(3),
        }

    p_true = np.asarray(windkessel(TRUE))
    measurements = {
        "p_mean": (float(p_true.mean()) + 0.1, 0.5),
        "p_sys": (float(p_true.max()) - 0.3, 1.0),
        "p_dia": (float(p_true.min()) + 0.2, 1.0),
        "p_mpa": (data, SIGMA),
        "lpa_fraction": (0.46, 0.02),
    }
    res_fn, targets = make_residual_fn(measurements, model)
    assert targets.size == 4 + N_T and list(targets.slices) == list(measurements)
    r = fit(res_fn, THETA0, bounds=(LOWER, UPPER))
    assert r.converged, r.message
    assert np.all(np.abs(r.theta - TRUE) < 4 * r.standard_errors)
    parts = targets.split(r.residuals)
    assert parts["p_mpa"].shape == (N_T,) and parts["p_mean"].shape == ()
    np.testing.assert_allclose(parts["lpa_fraction"], (0.45 - 0.46) / 0.02)


def test_targets_validation():
    with pytest.raises(ValueError, match="sigma of 'a'"):
        Targets.from_dict({"a": (1.0, 0.0)})
    with pytest.raises(ValueError, match="pair"):
        Targets.from_dict({"a": 1.0})
    with pytest.raises(ValueError, match="broadcast"):
        Targets.from_dict({"w": (np.zeros(4), np.ones(3))})
    t = Targets.from_dict({"a": (1.0, 1.0), "w": (np.zeros(4), 2.0)})
    with pytest.raises(KeyError, match="'w'"):
        t.residuals({"a": 1.0})
    with pytest.raises(ValueError, match="shape"):
        t.residuals({"a": 1.0, "w": jnp.zeros(5)})
    np.testing.assert_allclose(
        np.asarray(t.residuals({"a": 3.0, "w": jnp.ones(4)})), [2, 0.5, 0.5, 0.5, 0.5]
    )


def test_covariance_is_scale_free_for_parameters_decades_apart():
    """A linear model whose parameters differ by 1e11 in scale (a severity ~1 next to a
    Z_trm ~1e8): all three directions are identifiable, so the rank is 3 and the
    standard errors are the exact √diag((AᵀA)⁻¹) (unit residual variance)."""
    rng = np.random.default_rng(11)
    a = rng.normal(size=(40, 3)) * np.array([1.0, 1e-11, 1e-5])
    truth = np.array([0.7, 3e10, 2e4])
    y = a @ truth + rng.normal(size=40)

    def lin(theta, data):
        return jnp.asarray(a) @ theta - data

    r = fit(lin, truth * 1.1, args=jnp.asarray(y), scale_covariance=False)
    exact = np.sqrt(np.diag(np.linalg.inv(a.T @ a)))
    assert r.rank == 3
    np.testing.assert_allclose(np.asarray(r.standard_errors), exact, rtol=1e-6)
