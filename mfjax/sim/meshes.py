"""Plain test meshes: a flat grid cloth and a two-layer cloth (two grids joined along their
side edges, like the front and back panels of a garment joined at the side seams)."""

from __future__ import annotations

import numpy as np


def grid_cloth(nx: int, ny: int, spacing: float, z: float = 0.0, centre: bool = True):
  """A flat triangulated grid of nx x ny vertices (alternating diagonals).

  Returns (vertices float32 [nx*ny, 3], faces int32 [2(nx-1)(ny-1), 3]), faces counter-
  clockwise seen from +z; vertex id = j * nx + i for column i, row j.
  """
  if nx < 2 or ny < 2 or not spacing > 0:
    raise ValueError(f"grid_cloth: need nx, ny >= 2 and spacing > 0, got {nx}, {ny}, {spacing}")
  i, j = np.meshgrid(np.arange(nx), np.arange(ny))
  xy = np.stack([i.ravel(), j.ravel()], 1) * spacing
  if centre:
    xy = xy - xy.mean(0)
  v = np.concatenate([xy, np.full((nx * ny, 1), z)], 1).astype(np.float32)
  faces = []
  for jj in range(ny - 1):
    for ii in range(nx - 1):
      a, b, c, d = jj * nx + ii, jj * nx + ii + 1, (jj + 1) * nx + ii + 1, (jj + 1) * nx + ii
      if (ii + jj) % 2 == 0:
        faces += [(a, b, c), (a, c, d)]
      else:
        faces += [(a, b, d), (b, c, d)]
  return v, np.asarray(faces, np.int32)


def two_layer_cloth(nx: int, ny: int, spacing: float, gap: float = 0.004):
  """Two stacked grids (bottom at z=0, top at z=gap) sharing their left and right columns.

  Returns (vertices float32 [V, 3], faces int32 [F, 3], layer int8 [V]: 1 top, 0 bottom,
  2 seam). The top layer's vertex (i, j) has id j * nx + i (as in `grid_cloth`).
  """
  top, faces_top = grid_cloth(nx, ny, spacing, z=gap)
  col = np.arange(nx * ny) % nx
  seam = (col == 0) | (col == nx - 1)
  top[seam, 2] = 0.5 * gap
  inner = np.nonzero(~seam)[0]
  bottom_ids = np.arange(nx * ny)
  bottom_ids[inner] = nx * ny + np.arange(len(inner))
  bottom = top[inner].copy()
  bottom[:, 2] = 0.0
  faces_bottom = bottom_ids[faces_top][:, ::-1]
  v = np.concatenate([top, bottom]).astype(np.float32)
  faces = np.concatenate([faces_top, faces_bottom]).astype(np.int32)
  layer = np.concatenate([np.where(seam, 2, 1), np.zeros(len(inner))]).astype(np.int8)
  return v, faces, layer
