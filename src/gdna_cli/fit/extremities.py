"""Geodesic extremities of a surface: the tips of the head, hands and feet, found without labels.

On a human surface the points geodesically farthest from the torso, each the farthest in its
own neighbourhood, are the tips of the limbs and the top of the head, whatever the pose (the
distances along the surface do not change when the limbs move). Registration uses them as
long-range targets for the body's own tips (``gdna_cli.fit.register``).
"""

from __future__ import annotations

import numpy as np


def knn_graph(points: np.ndarray, neighbours: int, max_edge: float):
    """Symmetric sparse graph (N, N) joining each of points (N, 3) to its nearest neighbours,
    edges longer than max_edge dropped; weights are the Euclidean lengths."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(points).query(points, k=neighbours + 1, workers=1)
    rows = np.repeat(np.arange(len(points)), neighbours)
    cols, w = idx[:, 1:].ravel(), dist[:, 1:].ravel()
    keep = w <= max_edge
    g = coo_matrix((w[keep], (rows[keep], cols[keep])), shape=(len(points), len(points))).tocsr()
    return g.maximum(g.T)


def bridge_parts(points: np.ndarray, graph, max_gap: float, min_size: int):
    """The graph (N, N) with its connected components of at least min_size points joined where
    they come nearest (a minimum spanning tree over the components, each edge the closest pair
    of points between two components, edges longer than max_gap left out).

    A character mesh made of separate parts (head, limbs, torso), or decimated so that the
    parts' seams open wider than the graph's edges, falls apart into components; geodesics
    then stop at the largest one (the torso) and its corners pass for the tips. Bridged, the
    distances run from the torso into every part, as across the seams of one surface.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
    from scipy.spatial import cKDTree

    _, label = connected_components(graph, directed=False)
    sizes = np.bincount(label)
    big = np.flatnonzero(sizes >= min_size)
    if len(big) < 2:
        return graph
    members = [np.flatnonzero(label == c) for c in big]
    k = len(big)
    gap = np.full((k, k), np.inf)
    pair = {}
    for i in range(k - 1):
        tree = cKDTree(points[members[i]])
        for j in range(i + 1, k):
            d, idx = tree.query(points[members[j]], k=1, workers=1)
            m = int(np.argmin(d))
            gap[i, j] = d[m]
            pair[i, j] = (int(members[i][idx[m]]), int(members[j][m]))
    weights = np.where(np.isfinite(gap) & (gap <= max_gap), np.maximum(gap, 1e-9), 0.0)
    tree = minimum_spanning_tree(coo_matrix(np.triu(weights, 1))).tocoo()
    if tree.nnz == 0:
        return graph
    rows, cols, w = [], [], []
    for i, j, length in zip(tree.row, tree.col, tree.data):
        a, b = pair[min(i, j), max(i, j)]
        rows += [a, b]
        cols += [b, a]
        w += [length, length]
    bridges = coo_matrix((w, (rows, cols)), shape=graph.shape).tocsr()
    return (graph + bridges).tocsr()


def mesh_graph(vertices: np.ndarray, faces: np.ndarray):
    """Symmetric sparse graph (V, V) of a triangle mesh's edges weighted by their lengths."""
    from scipy.sparse import coo_matrix

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    g = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(vertices), len(vertices))).tocsr()
    return g.maximum(g.T)


def geodesic_extremities(points: np.ndarray, graph, count: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The geodesic extremities of points (N, 3) joined by graph (N, N): indices (<= count,)
    and their geodesic distances from the centre, farthest first.

    Distances are taken on the largest connected component from the point nearest its
    centroid. An extremity is a point farther than every other point within ``radius`` of it
    along the graph (so the fingertips of one hand or the toe and heel of a foot count once).
    """
    from scipy.sparse.csgraph import connected_components, dijkstra

    _, label = connected_components(graph, directed=False)
    main = np.flatnonzero(label == np.bincount(label).argmax())
    sub = graph[main][:, main]
    pts = points[main]
    root = int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))
    dist = dijkstra(sub, directed=False, indices=root)
    picked: list[int] = []
    done = np.zeros(len(pts), bool)
    for i in np.argsort(-dist):  # farthest first: every farther point has been visited
        if done[i]:
            continue  # within radius of a farther point: not an extremity
        ball = np.isfinite(dijkstra(sub, directed=False, indices=int(i), limit=radius))
        if dist[ball].max() <= dist[i]:
            picked.append(int(i))
            if len(picked) == count:
                break
        done |= ball  # the ball's other points are nearer than i, which is within radius of them
    picked_arr = np.array(picked, dtype=int)
    return main[picked_arr], dist[picked_arr]
