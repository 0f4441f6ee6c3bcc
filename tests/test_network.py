"""Network construction and validation (topology errors name the vessel)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax import Network, NetworkError


def small():
    # 0 -> (1, 2); 1 -> (3, 4, 5) trifurcation
    return Network.build(
        [4.0, 2.0, 2.0, 1.0, 1.0, 0.5],
        [1.0, 0.6, 0.6, 0.3, 0.3, 0.2],
        [[1, 2], [3, 4, 5], [], [], [], []],
        terminals=[2, 3, 4, 5],
    )


def test_topology_and_layout():
    net = small()
    t = net.topology
    assert t.root == 0
    assert t.parent == (-1, 0, 0, 1, 1, 1)
    assert t.terminals == (2, 3, 4, 5)
    assert t.n_intervals == (32, 16, 16, 8, 8, 4)
    assert len(t.junctions_of_degree(2)) == 1 and len(t.junctions_of_degree(3)) == 1
    # packed layout: each vessel's block of N+1 points follows the previous one
    assert list(t.offsets) == [0, 33, 50, 67, 76, 85]
    assert t.n_nodes == 90 and t.node_vessel.shape == (90,)
    assert t.order[0] == 0 and set(t.order) == set(range(6))
    assert t.downstream(1) == (3, 4, 5)
    assert t.path_to_root(4) == (0, 1, 4)
    assert t.generation == (0, 1, 1, 2, 2, 2)


def test_grid_intervals_floor_and_minimum():
    net = Network.build([0.1, 0.99, 1.0], [0.5, 0.4, 0.4], [[1, 2], [], []])
    assert net.topology.n_intervals == (1, 7, 8)


def test_volume_matches_formula_and_is_differentiable():
    net = small()
    expected = np.sum(np.pi * np.asarray(net.radius) ** 2 * np.asarray(net.length))
    assert float(net.volume()) == pytest.approx(expected, rel=1e-14)
    g = jax.grad(lambda r: net.with_geometry(radius=r).volume())(net.radius)
    np.testing.assert_allclose(g, 2 * np.pi * np.asarray(net.radius) * np.asarray(net.length))
    assert float(jax.jit(lambda n: n.volume())(net)) == pytest.approx(expected)
    vols = jax.vmap(lambda s: net.with_geometry(radius=net.radius * s).volume())(
        jnp.array([1.0, 2.0])
    )
    np.testing.assert_allclose(vols, [expected, 4 * expected])


@pytest.mark.parametrize(
    ("daughters", "terminals", "match"),
    [
        ([[1, 2], [2], []], None, "two parents"),
        ([[1], [2], [1]], None, "two parents"),
        ([[], [2], [1]], None, "cycle"),
        ([[1], [1], []], None, "own daughter"),
        ([[1, 2], [], [], []], None, "not reachable"),
        ([[1, 2, 3, 4], [], [], [], []], None, "at most 3"),
        ([[1, 5], [], []], None, "outside"),
        ([[1, 1], [], []], None, "same daughter twice"),
        ([[1, 2], [], []], [1], "missing from the terminal list"),
        ([[1, 2], [], []], [0, 1, 2], "listed as terminal but has daughters"),
        ([[1, 2], [], []], [1, 2, 2], "twice"),
    ],
)
def test_topology_errors_name_the_problem(daughters, terminals, match):
    n = len(daughters)
    with pytest.raises(NetworkError, match=match):
        Network.build(np.ones(n), np.ones(n) * 0.1, daughters, terminals=terminals)


@pytest.mark.parametrize(
    ("length", "radius"),
    [([1, -1, 1], [1, 1, 1]), ([1, 1, 1], [1, 0, 1]), ([1, np.nan, 1], [1, 1, 1])],
)
def test_geometry_errors_name_the_vessel(length, radius):
    with pytest.raises(NetworkError, match="vessel 1"):
        Network.build(length, radius, [[1, 2], [], []])


def test_mapping_connectivity_and_labels():
    net = Network.build([1, 1, 1], [1, 1, 1], {0: [1, 2]}, labels=["MPA", "LPA", "RPA"])
    assert net.topology.index_of("RPA") == 2
    with pytest.raises(NetworkError, match="no vessel with id"):
        net.topology.index_of("XYZ")
    with pytest.raises(NetworkError, match="vessel LPA"):
        Network.build([1, -1, 1], [1, 1, 1], {0: [1, 2]}, labels=["MPA", "LPA", "RPA"])


def test_network_is_a_pytree_with_static_topology():
    net = small()
    leaves = jax.tree_util.tree_leaves(net)
    assert len(leaves) == 2  # length and radius; topology is static
    net2 = jax.tree_util.tree_map(lambda x: x * 2, net)
    assert net2.topology == net.topology
