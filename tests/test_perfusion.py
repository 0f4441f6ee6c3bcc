"""Perfusion maps, KDE flow PDFs and the KL divergence (eq. 28); tissue sampling; pathways."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import Network, NetworkError
from cte_jax.analysis import perfusion as P

# ------------------------------------------------------------------ synthetic set-up

RNG = np.random.default_rng(7)
TISSUE = RNG.uniform(-5.0, 5.0, size=(3000, 3))
ENDS = RNG.uniform(-4.0, 4.0, size=(9, 3))
ASSIGN = P.assign_tissue(TISSUE, ENDS)
GRID = P.pdf_grid(0.5, 2001)


def random_fractions(rng, k=9, spread=0.5):
    q = rng.uniform(1.0 - spread, 1.0 + spread, size=k) * 140.0 / k
    return P.flow_fractions(jnp.asarray(q))


def test_assignment_is_a_nearest_partition():
    idx = np.asarray(ASSIGN.index)
    assert idx.shape == (TISSUE.shape[0],)
    assert idx.min() >= 0 and idx.max() < ENDS.shape[0]
    # every point belongs to exactly one region, and regions cover all points
    counts = np.asarray(ASSIGN.counts)
    assert counts.sum() == TISSUE.shape[0]
    np.testing.assert_array_equal(counts, np.bincount(idx, minlength=ENDS.shape[0]))
    # brute force: each point's terminal is (one of) its nearest
    d = np.linalg.norm(TISSUE[:, None, :] - ENDS[None], axis=-1)
    np.testing.assert_allclose(d[np.arange(len(idx)), idx], d.min(axis=1), rtol=1e-12)
    np.testing.assert_allclose(ASSIGN.distance, d.min(axis=1), rtol=1e-12)
    with pytest.raises(ValueError, match=r"\[n, 3\]"):
        P.assign_tissue(TISSUE[:, :2], ENDS)


def test_equal_flows_give_uniform_regions():
    k = ENDS.shape[0]
    f = P.flow_fractions(jnp.full(k, 3.0))
    np.testing.assert_allclose(f, 1.0 / k, rtol=1e-15)
    m = np.asarray(P.perfusion_map(f, ASSIGN))
    np.testing.assert_allclose(m, 1.0 / k, rtol=1e-15)
    idx = np.asarray(ASSIGN.index)
    per_point = np.asarray(P.perfusion_map(f, ASSIGN, mode="per_point"))
    counts = np.asarray(ASSIGN.counts)
    for r in range(k):
        vals = per_point[idx == r]
        np.testing.assert_allclose(vals, vals[0], rtol=0)  # uniform within a region
        assert vals[0] == pytest.approx(1.0 / k / counts[r], rel=1e-14)
    assert per_point.sum() == pytest.approx(1.0, rel=1e-12)
    # unequal flows: each point still carries exactly its terminal's fraction
    f2 = random_fractions(np.random.default_rng(1))
    np.testing.assert_allclose(P.perfusion_map(f2, ASSIGN), np.asarray(f2)[idx], rtol=0)
    np.testing.assert_allclose(
        P.flow_fractions(jnp.array([1.0, 3.0]), cardiac_output=8.0), [0.125, 0.375]
    )


def test_kde_integrates_to_one_and_matches_pointwise_kde():
    f = random_fractions(np.random.default_rng(2))
    pdf = P.perfusion_pdf(f, ASSIGN, GRID)
    assert float(P.trapezoid(pdf, GRID)) == pytest.approx(1.0, abs=1e-8)
    assert float(jnp.min(pdf)) >= 0.0
    # the region-weighted sum equals the KDE over all 3000 points (chunked path)
    full = P.gaussian_kde(P.perfusion_map(f, ASSIGN), GRID, chunk=512)
    np.testing.assert_allclose(pdf, full, rtol=1e-10, atol=1e-10)
    # reflection at 0 keeps the mass of a sample near zero on [0, ∞)
    near0 = P.gaussian_kde(jnp.array([0.002, 0.004]), GRID)
    assert float(P.trapezoid(near0, GRID)) == pytest.approx(1.0, abs=1e-6)
    plain = P.gaussian_kde(jnp.array([0.002, 0.004]), GRID, reflect=False)
    # without reflection only the mass above 0 remains: mean of Φ(v/h)
    phi = np.mean([0.5 * (1 + math.erf(v / 0.009 / math.sqrt(2))) for v in (0.002, 0.004)])
    assert float(P.trapezoid(plain, GRID)) == pytest.approx(phi, abs=5e-5)  # trapezoid error
    # closed form of one reflected kernel at x = 0: 2 φ(v/h)/h
    h, v = 0.009, 0.01
    one = P.gaussian_kde(jnp.array([v]), GRID, bandwidth=h)
    expect = 2 * np.exp(-0.5 * (v / h) ** 2) / (h * np.sqrt(2 * np.pi))
    assert float(one[0]) == pytest.approx(expect, rel=1e-12)


def test_kl_identity_positivity_and_nan_safety():
    rng = np.random.default_rng(3)
    fa = random_fractions(rng)
    pa = P.perfusion_pdf(fa, ASSIGN, GRID)
    assert float(P.perfusion_kl(fa, fa, ASSIGN, GRID)) == pytest.approx(0.0, abs=1e-14)
    for _ in range(5):
        fb = random_fractions(rng, spread=0.9)
        pb = P.perfusion_pdf(fb, ASSIGN, GRID)
        d = float(P.kl_divergence(pa, pb, GRID))
        assert d > 0
        assert float(P.kl_divergence(pa, pb, GRID, reverse=True)) == pytest.approx(
            float(P.kl_divergence(pb, pa, GRID)), rel=1e-14
        )
    # disjoint supports (densities underflow to exactly 0): finite value and gradient
    a = P.gaussian_kde(jnp.array([0.01]), GRID, bandwidth=0.001)
    b = P.gaussian_kde(jnp.array([0.4]), GRID, bandwidth=0.001)
    assert float(jnp.min(a)) == 0.0 and float(jnp.min(b)) == 0.0
    d = P.kl_divergence(a, b, GRID)
    assert np.isfinite(float(d)) and float(d) > 10

    def f(v):
        return P.kl_divergence(
            P.gaussian_kde(jnp.array([0.01]), GRID, bandwidth=0.001),
            P.gaussian_kde(v, GRID, bandwidth=0.001),
            GRID,
        )

    g = jax.grad(f)(jnp.array([0.4]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_kl_gradient_matches_finite_differences_and_transformations():
    rng = np.random.default_rng(4)
    qa = jnp.asarray(rng.uniform(5.0, 25.0, 9))
    qb0 = jnp.asarray(rng.uniform(5.0, 25.0, 9))

    def kl(qb):
        return P.perfusion_kl(P.flow_fractions(qa), P.flow_fractions(qb), ASSIGN, GRID)

    kl_j = jax.jit(kl)
    eager = kl(qb0)
    assert float(kl_j(qb0)) == pytest.approx(float(eager), rel=1e-13)
    g = jax.jit(jax.grad(kl))(qb0)
    assert np.all(np.isfinite(np.asarray(g)))
    h = 1e-4
    eye = np.eye(9)
    fd = np.array([(kl_j(qb0 + h * eye[i]) - kl_j(qb0 - h * eye[i])) / (2 * h) for i in range(9)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9)
    # vmap over a batch of flow vectors = a Python loop
    batch = jnp.asarray(rng.uniform(5.0, 25.0, (6, 9)))
    vm = jax.jit(jax.vmap(kl))(batch)
    loop = np.array([float(kl_j(b)) for b in batch])
    np.testing.assert_allclose(vm, loop, rtol=1e-12)
    # batched PDFs directly (leading batch axis)
    pdfs = P.perfusion_pdf(P.flow_fractions(batch), ASSIGN, GRID)
    assert pdfs.shape == (6, GRID.shape[0])
    np.testing.assert_allclose(pdfs[2], P.perfusion_pdf(P.flow_fractions(batch[2]), ASSIGN, GRID))


# ------------------------------------------------------------------ tissue from meshes


def test_tissue_points_from_closed_mesh(tmp_path):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    path = tmp_path / "lung.stl"
    sphere.export(path)
    h = 0.2
    pts = P.tissue_points_from_mesh(path, spacing=h)
    again = P.tissue_points_from_mesh(path, spacing=h)
    np.testing.assert_array_equal(pts, again)  # deterministic
    # count ≈ volume / h³, all inside (up to the facetting of the sphere)
    vol = sphere.volume
    assert pts.shape[0] == pytest.approx(vol / h**3, rel=0.03)
    assert np.linalg.norm(pts, axis=1).max() < 2.0
    sub = pts[:: max(1, pts.shape[0] // 150)]
    assert sphere.contains(sub).all()
    # n_points picks the spacing; scale converts units
    n = P.tissue_points_from_mesh(sphere, n_points=2000, scale=0.1)
    assert n.shape[0] == pytest.approx(2000, rel=0.05)
    assert np.abs(n).max() < 0.2
    # a box (faces along the grid, diagonal edges) is filled correctly too
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    bp = P.tissue_points_from_mesh(box, spacing=0.1)
    assert bp.shape[0] == 10 * 20 * 30
    # point clouds pass through; open surfaces are refused
    cloud = trimesh.PointCloud(TISSUE[:50])
    cpath = tmp_path / "cloud.ply"
    cloud.export(cpath)
    np.testing.assert_allclose(P.tissue_points_from_mesh(cpath), TISSUE[:50], rtol=1e-6)
    open_mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[:-10], process=False)
    with pytest.raises(ValueError, match="watertight"):
        P.tissue_points_from_mesh(open_mesh, spacing=h)


# ------------------------------------------------------------------ reference network


@functools.lru_cache(maxsize=1)
def reference_setup(colebank: Path, reference: Path):
    from cte_jax.io import (
        attach_centerlines,
        read_centerlines,
        read_lung_points,
        read_reference_network,
    )

    net = read_reference_network(colebank / "inputs" / "normotensive")
    net = attach_centerlines(net, read_centerlines(colebank / "centerlines.csv"))
    lung = read_lung_points(colebank / "lung_points.csv")
    assign = P.assign_tissue(lung, P.terminal_end_points(net))
    terminals = np.asarray(net.terminals)

    def flows(case):
        d = np.genfromtxt(reference / case / "terminal_outlets.csv", delimiter=",", names=True)
        q = np.full(net.n_vessels, np.nan)
        q[d["orig_vessel_1based"].astype(int) - 1] = d["q_mean_mls"]  # normotensive numbering
        return q[terminals]

    return net, lung, assign, flows("normotensive"), flows("case_a")


def test_reference_perfusion_kl(colebank_dir, reference_dir):
    net, lung, assign, qn, qa = reference_setup(colebank_dir, reference_dir)
    assert np.all(np.isfinite(qn)) and np.all(np.isfinite(qa))
    assert assign.n_points == lung.shape[0] == 39184
    assert assign.n_terminals == 114
    assert float(jnp.min(assign.counts)) > 0  # every terminal perfuses some tissue
    fn, fa = P.flow_fractions(jnp.asarray(qn)), P.flow_fractions(jnp.asarray(qa))
    kl = jax.jit(lambda a, b: P.perfusion_kl(a, b, assign))
    d = float(kl(fn, fa))
    # reported in docs/analysis.md: D(normotensive ‖ case a) on the default grid
    assert d == pytest.approx(0.8277, abs=1e-3)
    tiny = fn * (1.0 + 1e-3 * jnp.asarray(np.random.default_rng(0).standard_normal(fn.size)))
    d_tiny = float(kl(fn, tiny / jnp.sum(tiny)))
    assert 0 < d_tiny < 1e-3 * d
    assert float(kl(fn, fn)) == pytest.approx(0.0, abs=1e-14)
    # the default grid is converged: a 4× coarser one changes D by < 1e-6 (relative)
    coarse = float(P.perfusion_kl(fn, fa, assign, P.pdf_grid(0.5, 1001)))
    assert coarse == pytest.approx(d, rel=1e-6)


def test_pathway_profile(colebank_dir, reference_dir):
    net, *_ = reference_setup(colebank_dir, reference_dir)
    term = net.terminals[17]
    path = P.pathway(net, term)
    assert path[0] == net.topology.root == 0 and path[-1] == term
    for parent, child in zip(path[:-1], path[1:]):
        assert child in net.topology.daughters[parent]
    V = net.n_vessels
    rng = np.random.default_rng(5)
    p_mean = jnp.asarray(rng.uniform(10, 20, (3, V)))
    q_mean = jnp.asarray(rng.uniform(0, 5, (3, V)))
    prof = P.pathway_profile(path, p_mean, q_mean, net.length)
    n = 3 * len(path)
    assert prof.x.shape == prof.p.shape == prof.q.shape == (n,)
    assert float(prof.x[0]) == 0.0
    assert np.all(np.diff(np.asarray(prof.x)) >= 0)
    L = np.asarray(net.length)
    assert float(prof.x[-1]) == pytest.approx(L[list(path)].sum(), rel=1e-12)
    k = 3 * 2 + 1  # mid-point of the third vessel
    assert int(prof.vessel[k]) == path[2] and int(prof.location[k]) == 1
    assert float(prof.p[k]) == float(p_mean[1, path[2]])
    # jit and vmap over scenarios
    batched = jax.jit(jax.vmap(lambda p, q: P.pathway_profile(path, p, q, net.length).p))(
        jnp.stack([p_mean, 2 * p_mean]), jnp.stack([q_mean, q_mean])
    )
    np.testing.assert_allclose(batched[1], 2 * np.asarray(prof.p))
    with pytest.raises(NetworkError):
        P.pathway(net, V + 3)


def test_terminal_end_points_need_geometry():
    net = Network.build([1.0, 1.0, 1.0], [0.5, 0.3, 0.3], [(1, 2), (), ()])
    with pytest.raises(NetworkError, match="3D"):
        P.terminal_end_points(net)
