"""Wave intensity analysis (eqs. 24–27): synthetic waves, reference R values (Table 4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import COLEBANK2021, CONSISTENT, wall
from cte_jax.analysis import wia as W
from cte_jax.units import MMHG, PERIOD, RHO_BLOOD

K_LA = (2.5e6, -15.0, 6.4e4)
R0_MAIN = np.array([1.28, 1.27, 1.2])  # MPA, LPA, RPA from inputs/normotensive/Dimensions.txt
N = 1024
T = np.arange(1, N + 1) * PERIOD / N


def bump(t, t0, width):
    """A smooth sin² pulse on [t0, t0 + width], zero elsewhere."""
    s = (t - t0) / width
    return np.where((s > 0) & (s < 1), np.sin(np.pi * s) ** 2, 0.0)


def mpa_wall():
    r0 = 1.28
    return np.pi * r0**2, float(wall.stiffness(r0, *K_LA))


# ------------------------------------------------------------------ synthetic waves


def test_linear_forward_wave_has_no_backward_part():
    a0, ehr = mpa_wall()
    area = np.full(N, a0)
    c0 = float(wall.wave_speed(a0, a0, ehr))
    p = 10 * MMHG * bump(T, 0.05, 0.3)
    u = p / (RHO_BLOOD * c0)  # water hammer: dp = ρ c du
    w = W.wave_intensity_analysis(p, u * area, area, a0, ehr)
    assert float(jnp.max(w.intensity_forward)) > 0
    scale = float(jnp.max(jnp.abs(w.dp_forward)))
    assert float(jnp.max(jnp.abs(w.dp_backward))) < 1e-12 * scale
    assert float(jnp.max(jnp.abs(w.intensity_backward))) < 1e-12 * float(
        jnp.max(w.intensity_forward)
    )
    # the forward part carries the whole increment
    np.testing.assert_allclose(w.dp_forward, np.roll(p, -1) - p, atol=1e-9 * scale)


def test_nonlinear_simple_wave_with_wall_law_speed():
    """A forward simple wave of the nonlinear 1D system: u = 4 (c(A) − c0) (Riemann invariant).

    With the wall law's wave speed (eq. 7) the backward part vanishes to discretisation
    order; with the paper's printed eq. 25 speed (no 4/3) it does not.
    """
    a0, ehr = mpa_wall()
    p = 12 * MMHG * bump(T, 0.05, 0.3)  # strong: A/A0 up to ≈ 1.4
    area = np.asarray(wall.area(p, a0, ehr))
    c = np.asarray(wall.wave_speed(area, a0, ehr))
    c0 = float(wall.wave_speed(a0, a0, ehr))
    u = 4 * (c - c0)
    w = W.wave_intensity_analysis(p, u * area, area, a0, ehr)
    ratio = float(W.reflection_coefficient(w))
    assert ratio < 1e-4
    # the same wave split with the printed eq. 25 speed leaves a spurious backward wave
    c25 = c * np.sqrt(0.75)
    dpf, dpb, _, _ = W.split_waves(np.roll(p, -1) - p, np.roll(u, -1) - u, c25)
    assert float(W.reflection_coefficient_eq27(dpf, dpb)) > 1e-2


@pytest.mark.parametrize("nonlinear", [False, True])
@pytest.mark.parametrize("gamma", [0.3, 0.75])
def test_reflection_coefficient_recovers_gamma(gamma, nonlinear):
    """Backward wave = Γ × delayed forward wave, not overlapping in time: R = Γ."""
    a0, ehr = mpa_wall()
    c0 = float(wall.wave_speed(a0, a0, ehr))
    pf = 8 * MMHG * bump(T, 0.04, 0.25)
    pb = gamma * np.roll(pf, 434)  # Γ pf(t − τ), τ = 434 δt ≈ 0.36 s: no overlap
    p = pf + pb
    if nonlinear:
        area = np.asarray(wall.area(p, a0, ehr))
        c = np.asarray(wall.wave_speed(area, a0, ehr))
        sign = np.where(pf > 0, 1.0, -1.0)  # forward simple wave, then backward simple wave
        u = sign * 4 * (c - c0)
    else:
        area = np.full(N, a0)
        u = (pf - pb) / (RHO_BLOOD * c0)
    w = W.wave_intensity_analysis(p, u * area, area, a0, ehr)
    r = float(W.reflection_coefficient(w))
    assert r == pytest.approx(gamma, rel=0.02)
    if not nonlinear:
        assert r == pytest.approx(gamma, rel=1e-10)
    cls = W.classify_waves(w)
    # forward intensities are ≥ 0, backward ≤ 0; the classes partition them
    assert float(jnp.min(cls.fcw)) >= 0 and float(jnp.min(cls.few)) >= 0
    assert float(jnp.max(cls.bcw)) <= 0 and float(jnp.max(cls.bew)) <= 0
    np.testing.assert_allclose(cls.fcw + cls.few, w.intensity_forward, atol=1e-6)
    np.testing.assert_allclose(cls.bcw + cls.bew, w.intensity_backward, atol=1e-6)
    # the backward compression arrives after the forward one
    t_fcw = T[int(jnp.argmax(cls.fcw))]
    t_bcw = T[int(jnp.argmin(cls.bcw))]
    assert 0.04 < t_fcw < 0.29 and 0.40 < t_bcw < 0.65


def test_time_normalised_intensity_units():
    """Eq. 26: WI = (δp/δt)(δu/δt), δt = T/n."""
    p = np.sin(2 * np.pi * T / PERIOD) * 1000.0
    u = np.cos(2 * np.pi * T / PERIOD)
    w = W.wave_intensity(p, u, 500.0, period=PERIOD)
    dt = PERIOD / N
    assert float(w.dt) == pytest.approx(dt)
    np.testing.assert_allclose(w.intensity_forward, w.dp_forward * w.du_forward / dt**2, rtol=1e-14)


def test_open_differencing_drops_the_wrap_increment():
    x = jnp.array([1.0, 4.0, 2.0, 7.0])
    np.testing.assert_array_equal(W.increments(x), [3.0, -2.0, 5.0, -6.0])
    np.testing.assert_array_equal(W.increments(x, differencing="open"), [3.0, -2.0, 5.0, 0.0])
    with pytest.raises(ValueError, match="differencing"):
        W.increments(x, differencing="wrap")


# ------------------------------------------------------------------ reference data


def load_waveforms(reference_dir, case, location="mid"):
    d = np.genfromtxt(reference_dir / case / "waveforms_MPA_LPA_RPA.csv", delimiter=",", names=True)
    cols = {
        k: np.stack([d[f"{v}_{location}_{k}"] for v in ("MPA", "LPA", "RPA")], axis=1)
        for k in ("p_mmHg", "q_mls", "A_cm2")
    }
    return cols["p_mmHg"], cols["q_mls"], cols["A_cm2"]


def numpy_reference_R(p_mmhg, q, A, r0, *, periodic):
    """The authors' definition (DESIGN.md §7) written out independently in plain numpy."""
    out = []
    for v in range(p_mmhg.shape[1]):
        p = p_mmhg[:, v] * 1333.22
        u = q[:, v] / A[:, v]
        f = 2.5e6 * np.exp(-15.0 * r0[v]) + 6.4e4
        c = np.sqrt(0.5 * f * np.sqrt(A[:, v] / (np.pi * r0[v] ** 2)))
        if periodic:
            dp, du, cc = np.roll(p, -1) - p, np.roll(u, -1) - u, c
        else:
            dp, du, cc = np.diff(p), np.diff(u), c[:-1]
        dpf = (dp + 1.055 * cc * du) / 2
        dpb = (dp - 1.055 * cc * du) / 2
        Pf = p[0] + np.cumsum(dpf)
        Pb = p[0] + np.cumsum(dpb)
        m = dpf > 0
        out.append(Pb[m].sum() / Pf[m].sum())
    return np.array(out)


def main_vessel_wall():
    a0 = np.pi * R0_MAIN**2
    return a0, np.asarray(wall.stiffness(R0_MAIN, *K_LA))


@pytest.mark.parametrize("differencing", ["open", "periodic"])
@pytest.mark.parametrize("case", ["normotensive", "case_a"])
def test_reference_R_matches_independent_numpy(reference_dir, case, differencing):
    p, q, A = load_waveforms(reference_dir, case)
    a0, ehr = main_vessel_wall()
    conv = COLEBANK2021.replace(wia_differencing=differencing)
    r = np.asarray(W.reflection_index(p * MMHG, q, A, a0, ehr, convention=conv))
    expected = numpy_reference_R(p, q, A, R0_MAIN, periodic=differencing == "periodic")
    np.testing.assert_allclose(r, expected, rtol=0, atol=1e-6)


def test_reference_R_reproduces_table4_normotensive(reference_dir):
    p, q, A = load_waveforms(reference_dir, "normotensive")
    a0, ehr = main_vessel_wall()
    r = np.asarray(W.reflection_index(p * MMHG, q, A, a0, ehr, convention=COLEBANK2021))
    assert r[0] == pytest.approx(0.47, abs=0.01)  # MPA, Table 4
    assert r[1] == pytest.approx(0.76, abs=0.01)  # LPA, Table 4
    # RPA: Table 4 prints 0.89; no definition reproduces it (DESIGN.md §7), ours is 0.696
    np.testing.assert_allclose(r, [0.466, 0.758, 0.696], atol=6e-4)
    assert abs(r[2] - 0.89) > 0.1


def test_reference_R_case_a_and_consistent_values(reference_dir):
    """Regression values reported in docs/analysis.md (Table 4 case a: 0.74 / 0.88 / 0.86;
    the paper's case-a outputs are not what the authors' driver produces, reference/README)."""
    a0, ehr = main_vessel_wall()
    p, q, A = load_waveforms(reference_dir, "case_a")
    ref = np.asarray(W.reflection_index(p * MMHG, q, A, a0, ehr, convention=COLEBANK2021))
    np.testing.assert_allclose(ref, [0.686, 0.874, 0.843], atol=6e-4)
    cons = np.asarray(W.reflection_index(p * MMHG, q, A, a0, ehr, convention=CONSISTENT))
    np.testing.assert_allclose(cons, [0.985, 0.953, 0.844], atol=6e-4)
    pn, qn, An = load_waveforms(reference_dir, "normotensive")
    cons_n = np.asarray(W.reflection_index(pn * MMHG, qn, An, a0, ehr, convention=CONSISTENT))
    np.testing.assert_allclose(cons_n, [0.830, 0.816, 0.743], atol=6e-4)
    # disease raises the reflection coefficient in every vessel, in both definitions
    refn = np.asarray(W.reflection_index(pn * MMHG, qn, An, a0, ehr, convention=COLEBANK2021))
    assert np.all(ref > refn) and np.all(cons > cons_n)


def test_reference_R_depends_on_the_print_offset(reference_dir):
    """P± start at the printed p(t0): removing the 2.226 mmHg offset changes R; p_offset restores it."""
    p, q, A = load_waveforms(reference_dir, "normotensive")
    a0, ehr = main_vessel_wall()
    off = COLEBANK2021.pressure_offset_mmhg * MMHG
    with_off = W.reflection_index(p * MMHG, q, A, a0, ehr, convention=COLEBANK2021)
    without = W.reflection_index(p * MMHG - off, q, A, a0, ehr, convention=COLEBANK2021)
    restored = W.reflection_index(
        p * MMHG - off, q, A, a0, ehr, convention=COLEBANK2021, p_offset=off
    )
    assert abs(float(with_off[0] - without[0])) > 1e-3
    np.testing.assert_allclose(restored, with_off, rtol=1e-12)


def test_all_locations_at_once_and_adapter(reference_dir):
    """[T, 3, V] waveforms of all vessels: the adapter and broadcasting agree with 1-D calls."""
    npz = np.load(reference_dir / "normotensive" / "all_vessels_final_period.npz")

    class Sol:
        p = npz["p_mmHg"][:, :, :3].astype(np.float64) * MMHG
        q = npz["q_mls"][:, :, :3].astype(np.float64)
        A = npz["A_cm2"][:, :, :3].astype(np.float64)

    a0, ehr = main_vessel_wall()
    r_all = W.reflection_index(Sol.p, Sol.q, Sol.A, a0, ehr, convention=COLEBANK2021)
    assert r_all.shape == (3, 3)
    p1, q1, a1 = W.location_waveforms(Sol, vessel=1, location="mid")
    r1 = W.reflection_index(p1, q1, a1, a0[1], ehr[1], convention=COLEBANK2021)
    assert float(r1) == pytest.approx(float(r_all[1, 1]), rel=1e-12)
    assert float(r_all[1, 0]) == pytest.approx(0.466, abs=2e-3)  # float32 file ≈ CSV
    with pytest.raises(ValueError, match="location"):
        W.location_waveforms(Sol, location="distal")

    class SolverLike:  # the solver's layout: `area`, times, p without the print offset
        t = npz["t_s"].astype(np.float64)
        p = Sol.p - COLEBANK2021.pressure_offset_mmhg * MMHG
        q = Sol.q
        area = Sol.A
        pressure_offset_mmhg = COLEBANK2021.pressure_offset_mmhg

    w = W.solution_wia(SolverLike, a0, ehr, vessel=1, convention=COLEBANK2021)
    assert float(w.dt) == pytest.approx(PERIOD / N, rel=1e-5)
    r_sol = W.reflection_coefficient(w, convention=COLEBANK2021)
    assert float(r_sol) == pytest.approx(float(r_all[1, 1]), rel=1e-9)


# ------------------------------------------------------------------ transformations


def test_jit_vmap_grad(reference_dir):
    p, q, A = load_waveforms(reference_dir, "normotensive")
    p = jnp.asarray(p * MMHG)
    a0 = jnp.asarray(np.pi * R0_MAIN**2)

    def r_of(k3, conv):
        ehr = wall.stiffness(jnp.asarray(R0_MAIN), K_LA[0], K_LA[1], k3)
        return W.reflection_index(p, q, A, a0, ehr, convention=conv)

    for conv in (CONSISTENT, COLEBANK2021):
        eager = r_of(6.4e4, conv)
        jitted = jax.jit(lambda k, conv=conv: r_of(k, conv))
        np.testing.assert_allclose(jitted(6.4e4), eager, rtol=1e-12)
        ks = jnp.array([5e4, 6.4e4, 8e4])
        batched = jax.jit(jax.vmap(lambda k, conv=conv: r_of(k, conv)))(ks)
        loop = np.stack([np.asarray(jitted(k)) for k in ks])
        np.testing.assert_allclose(batched, loop, rtol=1e-12)
        # R is piecewise smooth in the stiffness (the masks are locally constant)
        g = jax.jit(jax.grad(lambda k, conv=conv: r_of(k, conv)[0]))(6.4e4)
        h = 1.0
        fd = (jitted(6.4e4 + h)[0] - jitted(6.4e4 - h)[0]) / (2 * h)
        assert np.isfinite(float(g))
        assert float(g) == pytest.approx(float(fd), rel=1e-3, abs=1e-12)
