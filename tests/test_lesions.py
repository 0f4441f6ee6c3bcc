"""Lesion loss models against the paper's printed closed forms (eqs. 11–14)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import lesions
from cte_jax.units import MU_BLOOD as MU
from cte_jax.units import RHO_BLOOD as RHO


def ring_eq11(q, dqdt, r_p, severity, L_s):
    """Eq. 11 exactly as printed, with K_v from eq. 12 (independent of the module's algebra)."""
    A_p = np.pi * r_p**2
    A_s = (1 - severity) * A_p
    K_v = 16 * L_s / r_p * (A_p / A_s) ** 2
    return (
        MU * K_v / (2 * np.pi * r_p**3) * q
        + RHO * 1.52 / (2 * A_p**2) * (A_p / A_s - 1) ** 2 * abs(q) * q
        + RHO * 1.2 * L_s / A_p * dqdt
    )


@pytest.mark.parametrize("q", [-20.0, -1.0, 0.0, 0.5, 3.0, 40.0])
def test_ring_matches_eq11(q):
    r_p, sev, L_s, dt, q_old = 0.3, 0.9, 0.43, 1e-4, q - 0.02
    got = lesions.ring_pressure_drop(q, q_old, np.pi * r_p**2, dt, sev, L_s)
    want = ring_eq11(q, (q - q_old) / dt, r_p, sev, L_s)
    assert float(got) == pytest.approx(want, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("q", [-5.0, 0.0, 0.7, 12.0])
def test_web_matches_eq13(q):
    A, K, L_w = 0.2, 0.009, 1.0
    u = q / A
    want = L_w * (MU / K * u + RHO * (0.1 / np.sqrt(K)) * abs(u) * u)
    assert float(lesions.web_pressure_drop(q, A, K, L_w)) == pytest.approx(want, rel=1e-12)


def test_reference_factors_and_square():
    q, A, K, L_w = -3.0, 0.2, 0.009, 1.0
    u = q / A
    ref = lesions.web_pressure_drop(q, A, K, L_w, factors=lesions.REFERENCE)
    want = L_w * (103.5 * MU / K * u + 10.35 * RHO * (0.1 / np.sqrt(K)) * u * u)
    assert float(ref) == pytest.approx(want, rel=1e-12)
    a1, a2, a3 = lesions.ring_coefficients(0.9, 0.4, factors=lesions.REFERENCE)
    b1, b2, b3 = lesions.ring_coefficients(0.9, 0.4)
    assert (float(a1 / b1), float(a2 / b2), float(a3 / b3)) == pytest.approx((103.5, 10.35, 10.35))


def test_zero_severity_with_scaled_length_is_no_loss():
    # the reference's L_s = 0.25·severity·L vanishes with the severity
    sev = 0.0
    dp = lesions.ring_pressure_drop(5.0, 4.0, 0.3, 1e-4, sev, 0.25 * sev * 2.0)
    assert float(dp) == 0.0


def test_gradients_finite_at_zero_flow_and_match_fd():
    def f(q, sev, L):
        return lesions.ring_pressure_drop(q, 0.0, 0.28, 1e-3, sev, L) + lesions.web_pressure_drop(
            q, 0.28, 0.01 + sev * 0.0, L
        )

    g = jax.grad(f, argnums=(0, 1, 2))(0.0, 0.5, 0.3)
    assert all(np.isfinite(float(x)) for x in g)
    for argnum in (0, 1, 2):
        args = [2.0, 0.5, 0.3]
        gx = jax.grad(f, argnums=argnum)(*args)
        h = 1e-6
        lo, hi = list(args), list(args)
        lo[argnum] -= h
        hi[argnum] += h
        fd = (f(*hi) - f(*lo)) / (2 * h)
        assert float(gx) == pytest.approx(float(fd), rel=1e-6), argnum
    gk = jax.grad(lambda k: lesions.web_pressure_drop(3.0, 0.2, k, 1.0))(0.009)
    fdk = (lesions.web_pressure_drop(3.0, 0.2, 0.009 + 1e-9, 1.0)
           - lesions.web_pressure_drop(3.0, 0.2, 0.009 - 1e-9, 1.0)) / 2e-9  # fmt: skip
    assert float(gk) == pytest.approx(float(fdk), rel=1e-5)


def test_vmap_and_jit():
    sev = jnp.linspace(0.0, 0.9, 5)
    f = jax.jit(jax.vmap(lambda s: lesions.ring_pressure_drop(10.0, 10.0, 0.3, 1e-4, s, 0.4)))
    loop = [float(lesions.ring_pressure_drop(10.0, 10.0, 0.3, 1e-4, s, 0.4)) for s in sev]
    np.testing.assert_allclose(f(sev), loop, rtol=1e-14)
    assert np.all(np.diff(np.asarray(f(sev))) > 0)  # more severe, larger loss


def test_ffr():
    t = np.linspace(0, 1, 100, endpoint=False)
    prox = 20 + 5 * np.sin(2 * np.pi * t)
    dist = 0.5 * prox
    assert float(lesions.ffr(prox, dist)) == pytest.approx(0.5)
    assert float(lesions.ffr(prox, dist, offset=2.0)) == pytest.approx(12 / 22)
