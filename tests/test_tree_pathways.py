"""Mean hemodynamics along the α/β pathways of the structured tree (Fig. 7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax.analysis.tree_flow import dc_impedance_table, tree_pathways
from cte_jax.conventions import COLEBANK2021, CONSISTENT
from cte_jax.tree import StructuredTree, blood_viscosity, root_impedance, segment_length

R_ROOT = 0.006  # cm: a small tree (a few hundred segments) for the explicit check
Q_ROOT = 0.8  # ml/s


def _explicit_tree(tree: StructuredTree, convention) -> dict:
    """Every segment of the tree as a Python recursion (no self-similar table):
    DC impedance by Poiseuille + parallel daughters, then pressures by walking down
    with the pressure-driven split q_d = p_out / Z_d."""
    r0, rmin = float(tree.r_root), tree.r_min
    ztrm = float(tree.z_trm)

    def resistance(r):
        ell = float(segment_length(jnp.asarray(r), convention))
        mu = float(blood_viscosity(jnp.asarray(r), tree.mu, tree.hematocrit, convention))
        return 8.0 * mu * ell / (np.pi * r**4)

    zcache: dict = {}

    def z(a, b):
        if (a, b) not in zcache:
            r = r0 * tree.alpha**a * tree.beta**b
            if r <= rmin:
                zcache[a, b] = resistance(r) + ztrm
            else:
                za, zb = z(a + 1, b), z(a, b + 1)
                zcache[a, b] = resistance(r) + za * zb / (za + zb)
        return zcache[a, b]

    def walk(step):
        a = b = 0
        q = Q_ROOT
        p = q * z(0, 0)
        out = []
        while True:
            r = r0 * tree.alpha**a * tree.beta**b
            out.append((r, p, q))
            if r <= rmin:
                return out
            p_out = p - q * resistance(r)
            a, b = (a + 1, b) if step == "alpha" else (a, b + 1)
            q = p_out / z(a, b)
            p = p_out

    return {"z_root": z(0, 0), "alpha": walk("alpha"), "beta": walk("beta")}


@pytest.mark.parametrize("convention", [CONSISTENT, COLEBANK2021], ids=["consistent", "colebank"])
def test_pathways_match_explicit_tree(convention):
    tree = StructuredTree(R_ROOT, 2.5e7, -15.0, 8e5, 3e5)
    ref = _explicit_tree(tree, convention)
    path = tree_pathways(tree, Q_ROOT, convention=convention)
    for name in ("alpha", "beta"):
        r_e, p_e, q_e = (np.array(x) for x in zip(*ref[name], strict=True))
        exists = np.asarray(getattr(path, f"exists_{name}"))
        n = int(exists.sum())
        assert n == len(r_e) and exists[:n].all() and not exists[n:].any()
        np.testing.assert_allclose(np.asarray(getattr(path, f"radius_{name}"))[:n], r_e, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(getattr(path, f"pressure_{name}"))[:n], p_e,
                                   rtol=1e-10)
        np.testing.assert_allclose(np.asarray(getattr(path, f"flow_{name}"))[:n], q_e, rtol=1e-10)
        assert np.all(np.isnan(np.asarray(getattr(path, f"pressure_{name}"))[n:]))
    assert len(ref["alpha"]) > len(ref["beta"]) > 2  # α is the longest path
    # The table's root is the tree's DC impedance used by the outlets.
    z_tab, _ = dc_impedance_table(tree, convention=convention)
    z0 = float(jnp.real(root_impedance(tree, 1, convention=convention)[0]))
    np.testing.assert_allclose(float(z_tab[0, 0]), ref["z_root"], rtol=1e-12)
    np.testing.assert_allclose(float(z_tab[0, 0]), z0, rtol=1e-12)


def test_pathways_physics_and_batch():
    """Mass conservation at each junction on the path, pressure falls monotonically,
    vmap over trees = one at a time, jit = eager."""
    trees = StructuredTree(jnp.array([0.006, 0.02, 0.05]), 2.5e7, -15.0, 8e5,
                           jnp.array([1e5, 3e5, 1e6]))
    q = jnp.array([0.3, 1.0, 2.5])
    batch = jax.jit(lambda t, qq: tree_pathways(t, qq, convention=CONSISTENT,
                                                max_depth=(60, 25)))(trees, q)
    for i in range(3):
        one = tree_pathways(
            StructuredTree(trees.r_root[i], 2.5e7, -15.0, 8e5, trees.z_trm[i]), q[i],
            max_depth=(60, 25),
        )
        np.testing.assert_allclose(np.asarray(batch.pressure_alpha[i]),
                                   np.asarray(one.pressure_alpha), rtol=1e-13)
        np.testing.assert_allclose(np.asarray(batch.flow_beta[i]), np.asarray(one.flow_beta),
                                   rtol=1e-13)
    z, _ = dc_impedance_table(trees, max_depth=(60, 25))
    for i in range(3):
        ea = np.asarray(batch.exists_alpha[i])
        pa = np.asarray(batch.pressure_alpha[i])[ea]
        assert np.all(np.diff(pa) < 0)
        # Daughter flows of node (n, 0) sum to its flow: q(n+1, 0) + p_out / Z(n, 1).
        qa = np.asarray(batch.flow_alpha[i])[ea]
        zi = np.asarray(z[i])
        n = min(len(qa) - 1, 5)
        for k in range(n):
            p_out = pa[k + 1]  # the daughters' inlet pressure
            np.testing.assert_allclose(qa[k + 1] + p_out / zi[k + 1, 1], qa[k], rtol=1e-12)


@pytest.mark.slow  # 11 s; CI runs it
def test_pathways_gradient_vs_finite_differences():
    """d(mean pressure halfway along α)/d(Z_trm, q) by reverse mode vs central FD."""

    def f(theta):
        tree = StructuredTree(0.01, 2.5e7, -15.0, 8e5, theta[0])
        path = tree_pathways(tree, theta[1], max_depth=(40, 20))
        return path.pressure_alpha[6] + 10.0 * path.flow_beta[3]

    th = jnp.array([4e5, 0.7])
    g = jax.grad(f)(th)
    for i in range(2):
        h = 1e-4 * float(th[i])
        e = jnp.zeros(2).at[i].set(h)
        fd = (f(th + e) - f(th - e)) / (2 * h)
        np.testing.assert_allclose(float(g[i]), float(fd), rtol=1e-6)
