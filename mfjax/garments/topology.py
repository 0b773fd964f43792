"""Mesh topology checks shared by the generator, the importer and the tests."""

from __future__ import annotations

import numpy as np


def edge_face_counts(faces: np.ndarray, num_vertices: int | None = None):
    """Undirected edges and how many faces use each.

    Returns:
      edges: int64 [E, 2] (sorted pairs, unique), counts: int64 [E].
    """
    faces = np.asarray(faces, np.int64)
    n = int(faces.max()) + 1 if num_vertices is None else int(num_vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = e.min(axis=1) * n + e.max(axis=1)
    uniq, counts = np.unique(key, return_counts=True)
    return np.stack([uniq // n, uniq % n], axis=1), counts


def is_consistently_oriented(faces: np.ndarray) -> bool:
    """True when every interior edge is traversed once in each direction."""
    faces = np.asarray(faces, np.int64)
    n = int(faces.max()) + 1
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed = e[:, 0] * n + e[:, 1]
    return len(np.unique(directed)) == len(directed)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary of a manifold-with-boundary triangle mesh as closed vertex loops.

    Raises ValueError when the boundary is not a disjoint union of simple loops (a vertex
    with more than two boundary edges, or an edge in more than two faces).
    """
    faces = np.asarray(faces, np.int64)
    edges, counts = edge_face_counts(faces)
    if np.any(counts > 2):
        raise ValueError(f"{int(np.sum(counts > 2))} edges are shared by more than two faces")
    bnd = edges[counts == 1]
    if len(bnd) == 0:
        return []
    nbrs: dict[int, list[int]] = {}
    for a, b in bnd.tolist():
        nbrs.setdefault(a, []).append(b)
        nbrs.setdefault(b, []).append(a)
    if any(len(v) != 2 for v in nbrs.values()):
        raise ValueError("boundary is not a set of simple loops (a vertex has != 2 boundary edges)")
    loops, seen = [], set()
    for start in nbrs:
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            a, b = nbrs[cur]
            nxt = a if a != prev else b
            if nxt == start:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, cur = cur, nxt
        loops.append(np.asarray(loop, np.int64))
    return loops


def euler_characteristic(num_vertices: int, faces: np.ndarray) -> int:
    edges, _ = edge_face_counts(faces, num_vertices)
    return int(num_vertices) - len(edges) + len(faces)
