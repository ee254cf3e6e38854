"""Connected components of small undirected graphs (what joins line pieces, stalls and map segments)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_array
from scipy.sparse.csgraph import connected_components


def components(n: int, edges) -> np.ndarray:
    """Component label (n,) of each node 0..n-1 of the undirected graph with ``edges`` (M,2) node pairs.

    Two nodes share a label exactly when a chain of edges joins them; labels count 0, 1, ... in the order
    of each component's smallest node, so they depend only on the partition, not on the edges' order.
    """
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    graph = coo_array((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)  # first = smallest node
    return np.argsort(np.argsort(first))[inverse]
