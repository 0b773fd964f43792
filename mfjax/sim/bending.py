"""Bending: distance constraints between the two vertices opposite each shared edge.

For an edge (a, b) shared by triangles (a, b, c) and (a, b, d), the pair (c, d) keeps its
rest distance under a (large) compliance: a soft hinge that resists folding in proportion
to how much the fold shortens c-d. Across a seam (a front and a back triangle sharing an
edge) the rest state is the folded-flat seam, which the pair keeps. The solve is the same
gather pass as stretch (`stretch.distance_corrections`) on the bending incidence lists.
"""

from __future__ import annotations

import numpy as np


def bending_pairs(faces: np.ndarray) -> np.ndarray:
  """int [P, 2] unique vertex pairs opposite a shared edge (all pairs on non-manifold edges),
  sorted (lexicographically), each as (smaller id, larger id)."""
  faces = np.asarray(faces, np.int64).reshape(-1, 3)
  if not len(faces):
    return np.zeros((0, 2), np.int64)
  # Half-edge k of each face: the edge (f[k], f[k+1]) and the corner f[k+2] opposite it.
  a, b, c = faces.ravel(), faces[:, [1, 2, 0]].ravel(), faces[:, [2, 0, 1]].ravel()
  key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
  order = np.argsort(key, kind="stable")
  key, opp = key[order], c[order]
  starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
  sizes = np.diff(np.r_[starts, len(key)])
  two = starts[sizes == 2]  # manifold interior edges: one pair each
  pairs = [np.stack([opp[two], opp[two + 1]], axis=1)]
  for s0, n in zip(starts[sizes > 2], sizes[sizes > 2]):  # non-manifold: every pair
    i, j = np.triu_indices(int(n), 1)
    pairs.append(np.stack([opp[s0 + i], opp[s0 + j]], axis=1))
  pairs = np.concatenate(pairs)
  pairs = pairs[pairs[:, 0] != pairs[:, 1]]
  if not len(pairs):
    return np.zeros((0, 2), np.int64)
  return np.unique(np.sort(pairs, axis=1), axis=0)
