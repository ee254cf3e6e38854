"""Connected components: labels by partition, numbered by each component's smallest node."""

from __future__ import annotations

import numpy as np

from mapping.graph import components


def test_components_golden():
    labels = components(7, [(3, 1), (4, 0), (6, 4)])
    assert labels.tolist() == [0, 1, 2, 1, 0, 3, 0]


def test_components_do_not_depend_on_edge_order_or_direction():
    rng = np.random.default_rng(5)
    edges = rng.integers(0, 40, size=(30, 2))
    ref = components(40, edges)
    for _ in range(5):
        shuffled = rng.permutation(edges)
        flip = rng.random(len(edges)) < 0.5
        shuffled[flip] = shuffled[flip][:, ::-1]
        assert np.array_equal(components(40, shuffled), ref)
    # nodes share a label exactly when they are joined: every edge within a label, labels by smallest node
    assert all(ref[i] == ref[j] for i, j in edges)
    firsts = [int(np.flatnonzero(ref == k)[0]) for k in range(ref.max() + 1)]
    assert firsts == sorted(firsts)


def test_components_without_edges_or_nodes():
    assert components(3, []).tolist() == [0, 1, 2]
    assert components(0, []).tolist() == []
