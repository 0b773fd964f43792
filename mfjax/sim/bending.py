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
  """int [P, 2] unique vertex pairs opposite a shared edge (all pairs on non-manifold edges)."""
  faces = np.asarray(faces, np.int64)
  opposite = {}
  for tri in faces:
    for k in range(3):
      a, b, c = int(tri[k]), int(tri[(k + 1) % 3]), int(tri[(k + 2) % 3])
      opposite.setdefault((min(a, b), max(a, b)), []).append(c)
  pairs = set()
  for (a, b), opp in opposite.items():
    for i in range(len(opp)):
      for j in range(i + 1, len(opp)):
        c, d = opp[i], opp[j]
        if c != d:
          pairs.add((min(c, d), max(c, d)))
  if not pairs:
    return np.zeros((0, 2), np.int64)
  return np.array(sorted(pairs), np.int64)
