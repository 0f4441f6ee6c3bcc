"""Wall law (eqs. 7–8) and wave speed: identities, derivatives, transformations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import StiffnessLaw, wall
from cte_jax.units import RHO_BLOOD

K_LA = (2.5e6, -15.0, 6.4e4)


def test_stiffness_law_values():
    r = jnp.array([0.05, 0.5, 1.28])
    expected = 2.5e6 * np.exp(-15 * np.asarray(r)) + 6.4e4
    np.testing.assert_allclose(wall.stiffness(r, *K_LA), expected, rtol=1e-15)
    np.testing.assert_allclose(StiffnessLaw(*K_LA)(r), expected, rtol=1e-15)


def test_pressure_area_inverse_and_reference_point():
    a0 = jnp.pi * 0.3**2
    ehr = wall.stiffness(0.3, *K_LA)
    p = jnp.linspace(-0.5, 3.0, 9) * ehr
    np.testing.assert_allclose(wall.pressure(wall.area(p, a0, ehr), a0, ehr), p, rtol=1e-12)
    assert float(wall.pressure(a0, a0, ehr)) == 0.0


def test_dpda_and_wave_speed_match_autodiff():
    a0, ehr = 0.2, 3e5
    areas = jnp.linspace(0.1, 0.4, 7)
    dpda = jax.vmap(jax.grad(lambda a: wall.pressure(a, a0, ehr)))(areas)
    np.testing.assert_allclose(wall.dpressure_darea(areas, a0, ehr), dpda, rtol=1e-13)
    c = np.sqrt(np.asarray(areas) / RHO_BLOOD * np.asarray(dpda))
    np.testing.assert_allclose(wall.wave_speed(areas, a0, ehr), c, rtol=1e-13)
    # d B / dA = (A/ρ) dp/dA: B is the pressure part of the momentum flux
    dB = jax.vmap(jax.grad(lambda a: wall.pressure_flux(a, a0, ehr)))(areas)
    np.testing.assert_allclose(dB, np.asarray(areas) / RHO_BLOOD * np.asarray(dpda), rtol=1e-12)
    assert float(wall.pressure_flux(a0, a0, ehr)) == pytest.approx(0.0, abs=1e-9)


def test_linear_compliance():
    r0, ehr = 0.3, 2e5
    a0 = np.pi * r0**2
    # C = dA/dp at A0 = 1 / (dp/dA) = 3 A0 / (2 Eh/r0)  (eq. 32A)
    np.testing.assert_allclose(
        wall.compliance_per_length(r0, ehr), 1 / wall.dpressure_darea(a0, a0, ehr), rtol=1e-14
    )


def test_jit_vmap_grad():
    r = jnp.linspace(0.05, 1.3, 5)

    def f(k3):
        return jnp.sum(
            wall.wave_speed(1.1 * jnp.pi * r**2, jnp.pi * r**2, wall.stiffness(r, 2.5e6, -15.0, k3))
        )  # noqa: E731

    assert float(jax.jit(f)(6.4e4)) == pytest.approx(float(f(6.4e4)), rel=1e-14)
    g = jax.grad(f)(6.4e4)
    h = 1.0
    fd = (f(6.4e4 + h) - f(6.4e4 - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-7)
    v = jax.vmap(f)(jnp.array([6.4e4, 8e4]))
    assert v.shape == (2,) and float(v[0]) == pytest.approx(float(f(6.4e4)))
