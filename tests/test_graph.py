"""Topology: Eq. 1 and Eq. 29, named graphs, and Assumption 1 (spanning tree at the leader)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from csmc.graph import TOPOLOGIES, TopologyError, build_topology


def test_eq29_complete_graph_three_followers():
    topo = build_topology("complete", 3)
    expected = np.array([[0, 0, 0, 0], [-1, 3, -1, -1], [-1, -1, 3, -1], [-1, -1, -1, 3]], dtype=float)
    np.testing.assert_array_equal(topo.l_bar, expected)
    np.testing.assert_array_equal(topo.in_degree, [3, 3, 3])
    assert topo.neighbours(1) == [0, 2]


def test_named_topologies_neighbours():
    assert build_topology("ring", 5).neighbours(0) == [1, 4]
    chain = build_topology("chain", 4)
    assert chain.neighbours(0) == [1] and chain.neighbours(2) == [1, 3]
    star = build_topology("star", 4)
    assert star.neighbours(0) == [1, 2, 3] and star.neighbours(3) == [0]
    np.testing.assert_array_equal(star.in_degree, [4, 2, 2, 2])


@given(st.sampled_from(TOPOLOGIES), st.integers(2, 12))
def test_l_ff_nonsingular_with_positive_real_eigenvalues(name, n):
    topo = build_topology(name, n)
    eig = np.linalg.eigvals(topo.l_ff)
    assert np.all(eig.real > 1e-9)
    np.testing.assert_allclose(topo.l_bar.sum(axis=1), 0.0, atol=1e-12)  # rows of a Laplacian sum to 0


def test_no_spanning_tree_is_refused():
    adjacency = [[0, 0, 0], [1, 0, 0], [0, 0, 0]]  # follower 2 hears nobody
    with pytest.raises(TopologyError, match=r"spanning tree.*followers \[2\]"):
        build_topology(adjacency, 3, leader_links=[1, 0, 0])


def test_spanning_tree_through_neighbours_is_accepted():
    adjacency = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]  # leader -> 0 -> 1 -> 2
    topo = build_topology(adjacency, 3, leader_links=[1, 0, 0])
    np.testing.assert_array_equal(topo.in_degree, [1, 1, 1])


@pytest.mark.parametrize(
    ("adjacency", "message"),
    [
        ([[0, 1], [1, 0], [0, 0]], "3 x 3|2 x 2"),
        ([[1, 0], [0, 0]], "zero diagonal"),
        ([[0, -1], [1, 0]], "non-negative"),
        ([[0, 1], [1]], r"expected a 2 x 2 matrix for 2 followers, got rows of \[2, 1\] entries"),
    ],
)
def test_malformed_adjacency(adjacency, message):
    with pytest.raises(TopologyError, match=message):
        build_topology(adjacency, 2)


@pytest.mark.parametrize("links", [[1, 0], [1, 1, 1, 1], [[1, 1, 1]]])
def test_leader_links_of_the_wrong_length_are_refused(links):
    with pytest.raises(TopologyError, match=r"leader links: expected one weight or 3 values \(one per follower\)"):
        build_topology("complete", 3, leader_links=links)


def test_unknown_name():
    with pytest.raises(TopologyError, match="expected one of complete, ring, chain, star"):
        build_topology("mesh", 3)


def test_a_directed_weighted_graph_by_hand():
    """leader -> 2 -> 1 -> 0 with a_01 = 2, a_12 = 0.5, b_2 = 1 (a_ij: i receives from j): Eq. 1 worked out by hand."""
    topo = build_topology([[0, 2, 0], [0, 0, 0.5], [0, 0, 0]], 3, leader_links=[0, 0, 1])
    l_ff = np.array([[2, -2, 0], [0, 0.5, -0.5], [0, 0, 1]])  # D - A + diag(b), D the row sums (in-degrees)
    np.testing.assert_array_equal(topo.l_ff, l_ff)
    np.testing.assert_array_equal(topo.l_bar, [[0, 0, 0, 0], [0, *l_ff[0]], [0, *l_ff[1]], [-1, *l_ff[2]]])
    np.testing.assert_array_equal(topo.in_degree, [2, 0.5, 1])
    assert [topo.neighbours(i) for i in range(3)] == [[1], [2], []]
    assert [topo.weights(i) for i in range(3)] == [{1: 2.0}, {2: 0.5}, {}]


@pytest.mark.parametrize(
    ("adjacency", "links", "message"),
    [
        ([[0, np.nan], [1, 0]], 1.0, r"adjacency: expected finite, non-negative weights, got \[\[0.0, nan\]"),
        ([[0, np.inf], [1, 0]], 1.0, r"adjacency: expected finite, non-negative weights, got \[\[0.0, inf\]"),
        ([[0, 1], [1, 0]], [1, -1], r"leader links: expected finite, non-negative weights, got \[1.0, -1.0\]"),
        ([[0, 1], [1, 0]], [np.nan, 1], r"leader links: expected finite, non-negative weights, got \[nan, 1.0\]"),
        ([[0, 1], [1, 0.5]], 1.0, r"expected a zero diagonal \(a_ii = 0, no self-loops\), got \[0.0, 0.5\]"),
    ],
)
def test_non_finite_or_negative_weights_are_refused_naming_them(adjacency, links, message):
    with pytest.raises(TopologyError, match=message):
        build_topology(adjacency, 2, leader_links=links)


def test_no_followers_is_refused():
    with pytest.raises(TopologyError, match="topology 'ring': expected at least one follower, got 0"):
        build_topology("ring", 0)
