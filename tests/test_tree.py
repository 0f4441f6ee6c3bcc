"""Structured-tree impedance: closed forms, the reference's Z(ω_j), transformations, kernel."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.special

from cte_jax import COLEBANK2021, CONSISTENT
from cte_jax import tree as st

K1, K2, K3 = st.NORMOTENSIVE_KSA
ZTRM = st.NORMOTENSIVE_ZTRM


def make_tree(r_root, **kw):
    """A tree with the normotensive k^sa, Z_trm and (overridable) static fields."""
    leaves = {"k1": K1, "k2": K2, "k3": K3, "z_trm": ZTRM}
    static = {k: kw.pop(k) for k in list(kw) if k not in leaves}
    leaves.update(kw)
    return st.StructuredTree(r_root=r_root, **leaves, **static)


# ---------------------------------------------------------------- independent formulas


def np_length(r):
    """Length law of DESIGN.md §4 item 1 (cm)."""
    return 1.79 * r**0.47 if r >= 0.005 else 15.75 * r**1.10


def np_viscosity(r, mu=0.032):
    """Pries in-vitro law at hematocrit 0.45 (hematocrit term = 1), D in µm."""
    d = 2e4 * r
    eta = 3.2 + 6 * math.exp(-0.085 * d) - 2.44 * math.exp(-0.06 * d**0.645)
    s = (d / (d - 1.1)) ** 2
    return mu * (1 + (eta - 1) * s) * s / 3.2


def recursive_dc(r, r_min, alpha, beta, z_trm):
    """Plain recursion over every vessel (no table): Poiseuille + parallel daughters."""
    res = 8 * np_viscosity(r) * np_length(r) / (math.pi * r**4)
    if r <= r_min:
        return res + z_trm
    za = recursive_dc(alpha * r, r_min, alpha, beta, z_trm)
    zb = recursive_dc(beta * r, r_min, alpha, beta, z_trm)
    return res + za * zb / (za + zb)


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("convention", [CONSISTENT, COLEBANK2021])
@pytest.mark.parametrize(("r_root", "r_min"), [(0.05, 0.01), (0.031, 0.004), (0.2, 0.05)])
def test_dc_equals_recursive_poiseuille_sum(convention, r_root, r_min):
    tree = make_tree(r_root, r_min=r_min)
    z0 = complex(st.root_impedance(tree, 1, convention=convention)[0])
    expected = recursive_dc(r_root, r_min, st.ALPHA, st.BETA, ZTRM)
    assert z0.imag == 0.0
    assert z0.real == pytest.approx(expected, rel=1e-12)


def transfer_matrix_impedance(omega, r, length, mu, ehr, z_load, rho=1.055):
    """Input impedance by integrating eqs. 29A-30A across the tube (matrix exponential)."""
    area = math.pi * r**2
    compliance = 1.5 * area / ehr
    w = r * math.sqrt(omega * rho / mu)
    f2 = complex(st.womersley_factor(w)) ** 2  # 1 - F_J
    # d/dx [P, Q] = M [P, Q]:  dP/dx = -i w rho Q / (A (1 - F_J)),  dQ/dx = -i w C P
    m = np.array([[0.0, -1j * omega * rho / (area * f2)], [-1j * omega * compliance, 0.0]])
    p0, q0 = scipy.linalg.expm(-m * length) @ np.array([z_load, 1.0])
    return p0 / q0


@pytest.mark.parametrize("convention", [CONSISTENT, COLEBANK2021])
def test_single_segment_matches_transmission_line(convention):
    # r_root <= r_min: the tree is one segment closed by the leaf impedance.
    r, period, n = 0.04, 0.85, 40
    tree = make_tree(r, r_min=0.05)
    z = np.asarray(st.root_impedance(tree, n, period, convention=convention))
    omega = np.asarray(st.harmonic_frequencies(n, period, convention))
    length, mu = np_length(r), np_viscosity(r)
    ehr = K1 * math.exp(K2 * r) + K3
    assert z[0] == pytest.approx(8 * mu * length / (math.pi * r**4) + ZTRM, rel=1e-13)
    leaf = ZTRM if convention is CONSISTENT else convention.leaf_impedance_ac
    expected = [transfer_matrix_impedance(w, r, length, mu, ehr, leaf) for w in omega[1:]]
    np.testing.assert_allclose(z[1:], expected, rtol=1e-10)
    # the per-segment function gives the same numbers
    zs = st.segment_impedance(omega, r, length, mu, ehr, np.where(omega > 0, leaf, ZTRM))
    np.testing.assert_allclose(zs, z, rtol=1e-13)


def test_segment_ac_formula_tends_to_poiseuille():
    r, length, mu, ehr, zl = 0.01, 0.3, 0.03, 3e6, 2e4
    z_dc = complex(st.segment_impedance(0.0, r, length, mu, ehr, zl))
    z_lo = complex(st.segment_impedance(1e-7, r, length, mu, ehr, zl))
    assert z_lo == pytest.approx(z_dc, rel=1e-8)
    # a capacitive tube (large load) at low ω has Im Z < 0 for e^{+iωt}
    assert complex(st.segment_impedance(1.0, r, length, mu, ehr, 1e9)).imag < 0


@pytest.mark.parametrize(("w", "tol"), [(0.1, 1e-5), (0.5, 2e-3), (30.0, 2e-3), (80.0, 3e-4)])
def test_womersley_factor_approximates_bessel(w, tol):
    w0 = (1j) ** 1.5 * w
    f_j = 2 * scipy.special.jv(1, w0) / (w0 * scipy.special.jv(0, w0))
    assert complex(st.womersley_factor(w)) == pytest.approx(np.sqrt(1 - f_j), rel=tol)


def test_womersley_blend_is_continuous():
    for edge in (2.0, 3.0):
        lo, hi = st.womersley_factor(jnp.array([edge - 1e-9, edge + 1e-9]))
        assert complex(lo) == pytest.approx(complex(hi), abs=1e-7)


def test_viscosity_laws():
    r = jnp.array([0.0006, 0.002, 0.02, 0.5])
    mu = st.blood_viscosity(r)
    np.testing.assert_allclose(mu, [np_viscosity(float(x)) for x in r], rtol=1e-13)
    assert float(mu[-1]) == pytest.approx(0.032, rel=1e-3)  # large-vessel limit μ_la
    # the full hematocrit term: continuous in H, equal to the H = 0.45 law there
    near = st.blood_viscosity(r, hematocrit=0.45 + 1e-9)
    np.testing.assert_allclose(near, mu, rtol=1e-7)
    assert np.all(np.asarray(st.blood_viscosity(r, hematocrit=0.3)) < np.asarray(mu))
    printed = st.blood_viscosity(r, convention=CONSISTENT.replace(viscosity_law="paper_eq21"))
    assert float(printed[-1]) == pytest.approx(0.032 * 3.2, rel=1e-3)


def test_length_laws():
    r = jnp.array([0.001, 0.0049, 0.005, 0.1])
    np.testing.assert_allclose(st.segment_length(r), [np_length(float(x)) for x in r])
    paper = st.segment_length(r, CONSISTENT.replace(length_law="paper_eq2"))
    np.testing.assert_allclose(paper[-1], 15.75 * 0.1**1.10 * 0.1)


# ---------------------------------------------------------------- table bookkeeping


def test_depth_bounds_hold_and_table_stats():
    for r in (0.0005, 0.01, 0.05, 0.31, 1.0):
        depth = st.depth_bounds(r)
        n, a_max, b_max = st.tree_table_stats(r)
        assert a_max <= depth.generations and b_max <= depth.beta
        assert n >= a_max + 1
    assert st.tree_table_stats(0.0005) == (1, 0, 0)  # the root is already a leaf
    # two generations: root, two daughters; the daughters are leaves
    assert st.tree_table_stats(1.0, r_min=0.9) == (3, 1, 1)


def test_too_shallow_table_gives_nan_and_traced_root_needs_depth():
    tree = make_tree(0.05)
    assert np.all(np.isnan(np.asarray(st.root_impedance(tree, 3, max_depth=(10, 5)))))
    assert np.all(np.isfinite(np.asarray(st.root_impedance(tree, 3))))
    with pytest.raises(ValueError, match="max_depth"):
        jax.jit(lambda t: st.root_impedance(t, 3))(tree)


# ---------------------------------------------------------------- reference solver


def test_reference_root_impedance_all_outlets(reference_dir):
    path = reference_dir / "tree" / "normotensive_root_impedance.npz"
    if not path.exists():
        pytest.skip(f"reference tree impedances not available: {path}")
    ref = np.load(path)
    r = ref["r_root_cm"]
    # segment counts and deepest a, b of every outlet's table
    stats = np.array([st.tree_table_stats(float(x)) for x in r])
    np.testing.assert_array_equal(stats[:, 0], ref["n_tree_vessels"])
    np.testing.assert_array_equal(stats[:, 1], ref["alpha_max"])
    np.testing.assert_array_equal(stats[:, 2], ref["beta_max"])
    # outlets with equal r_root have equal trees: evaluate each distinct radius once
    radii, inverse = np.unique(r, return_inverse=True)
    depth = st.depth_bounds(radii.max())
    tree = st.StructuredTree.normotensive(radii)
    z = np.asarray(
        st.root_impedance(tree, ref["Z_low"].shape[1], convention=COLEBANK2021, max_depth=depth)
    )[inverse]
    rel = np.abs(z - ref["Z_low"]) / np.abs(ref["Z_low"])
    assert rel.max() < 1e-6, rel.max()
    assert np.all(ref["Z_low"][:, 1:8].imag > 0)  # the reference's sign convention
    # the three full spectra (harmonics 0..8191)
    outlets = [0, 57, 113]
    full = np.stack([ref[f"Z_full_t{t}"] for t in outlets])
    zf = np.asarray(
        st.root_impedance(
            st.StructuredTree.normotensive(r[outlets]),
            full.shape[1],
            convention=COLEBANK2021,
            max_depth=depth,
        )
    )
    rel_full = np.abs(zf - full) / np.abs(full)
    assert rel_full.max() < 1e-6, rel_full.max()


# ---------------------------------------------------------------- transformations


def test_jit_equals_eager_and_vmap_equals_loop():
    radii = np.array([0.012, 0.02, 0.035])
    depth = st.depth_bounds(radii.max())
    trees = make_tree(radii, k3=np.array([6e5, 8e5, 1e6]), z_trm=np.array([1e5, 3e5, 1e6]))
    trees = trees.broadcast()  # vmap needs every leaf batched

    def f(t):
        return st.root_impedance(t, 16, convention=CONSISTENT, max_depth=depth)

    batched_vmap = jax.jit(jax.vmap(f))(trees)
    batched_auto = f(trees)  # array leaves: mapped internally
    loop = [
        f(make_tree(float(r), k3=float(k), z_trm=float(zt)))
        for r, k, zt in zip(radii, np.asarray(trees.k3), np.asarray(trees.z_trm), strict=True)
    ]
    np.testing.assert_allclose(batched_vmap, np.stack(loop), rtol=1e-13)
    np.testing.assert_allclose(batched_auto, np.stack(loop), rtol=1e-13)
    single = make_tree(0.02)
    np.testing.assert_allclose(jax.jit(f)(single), f(single), rtol=1e-13)


@pytest.mark.parametrize(("convention", "j"), [(CONSISTENT, 3), (COLEBANK2021, 5)])
def test_grad_matches_central_differences(convention, j):
    depth = st.TreeDepth(30, 12)
    names = ("r_root", "k1", "k2", "k3", "z_trm")
    base = {"r_root": 0.0203, "k1": K1, "k2": K2, "k3": K3, "z_trm": ZTRM}

    def absz(params):
        tree = make_tree(**params)
        z = st.root_impedance(tree, j + 1, convention=convention, max_depth=depth)
        return jnp.abs(z[j]) + jnp.abs(z[0])  # an AC harmonic and the DC value

    params = {k: jnp.asarray(v) for k, v in base.items()}
    grads = jax.jit(jax.grad(absz))(params)
    f = jax.jit(absz)
    for name in names:
        h = 1e-6 * abs(base[name])
        up = dict(params, **{name: params[name] + h})
        dn = dict(params, **{name: params[name] - h})
        fd = (float(f(up)) - float(f(dn))) / (2 * h)
        g = float(grads[name])
        assert np.isfinite(g)
        assert g == pytest.approx(fd, rel=2e-5, abs=1e-9 * abs(float(f(params))) / h), name


# ---------------------------------------------------------------- admittance kernel


@pytest.mark.parametrize("convention", [CONSISTENT, COLEBANK2021])
def test_admittance_kernel_normalisation(convention):
    period, k = 0.85, 64
    dt = period / k
    tree = make_tree(0.02)
    y = np.asarray(st.admittance_kernel(tree, k, period, convention=convention))
    z = np.asarray(st.root_impedance(tree, k // 2 + 1, period, convention=convention))
    assert y.shape == (k,) and np.isrealobj(y)
    # DC: dt * sum(y) = 1/Z(0)
    assert dt * y.sum() == pytest.approx(1.0 / z[0].real, rel=1e-12)
    # a pressure harmonic p^n = Re(P e^{i w_j n dt}) gives q^n = Re(Y_j P e^{i w_j n dt})
    n = np.arange(k)
    for j in (1, 5, k // 2 - 1):
        amp = 1.0 + 0.5j
        phase = np.exp(2j * np.pi * j * n / k)
        p = (amp * phase).real
        q = np.array([dt * sum(y[m] * p[(i - m) % k] for m in range(k)) for i in n])
        np.testing.assert_allclose(q, (amp * phase / z[j]).real, rtol=0, atol=1e-12 / abs(z[j]))


def test_admittance_kernel_batched_and_jitted():
    trees = st.StructuredTree.normotensive(np.array([0.015, 0.02]))
    depth = st.depth_bounds(0.02)
    y = st.admittance_kernel(trees, 32, convention=COLEBANK2021, max_depth=depth)
    yj = jax.jit(
        jax.vmap(lambda t: st.admittance_kernel(t, 32, convention=COLEBANK2021, max_depth=depth))
    )(trees)
    assert y.shape == (2, 32)
    np.testing.assert_allclose(y, yj, rtol=1e-12, atol=1e-12 * float(jnp.abs(y).max()))
