"""The `Garment` record every stage of mfjax passes around.

Frame convention (the same in the simulator and the dataset): metres, z up, the table is
the plane z = 0. A garment lies face up with its own left at smaller x (the issue's
"left cuff has smaller x than right cuff"), its hem/waist towards -y and its neck/waist
towards +y, centred on the origin in x and y.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

CATEGORIES = ("no-sleeve", "short-sleeve", "long-sleeve", "pants")

# Semantic keypoints carried by every garment of a category (vertex ids).
TOP_KEYPOINTS = (
    "left_shoulder", "right_shoulder", "neck",
    "left_hem", "right_hem", "hem_middle",
    "left_armpit", "right_armpit",
)
SLEEVE_KEYPOINTS = ("left_cuff", "right_cuff", "left_sleeve_top", "right_sleeve_top")
PANTS_KEYPOINTS = (
    "left_cuff_inner", "left_cuff_outer", "right_cuff_inner", "right_cuff_outer",
    "left_waist", "right_waist", "crotch",
)
KEYPOINTS = {
    "no-sleeve": TOP_KEYPOINTS,
    "short-sleeve": TOP_KEYPOINTS + SLEEVE_KEYPOINTS,
    "long-sleeve": TOP_KEYPOINTS + SLEEVE_KEYPOINTS,
    "pants": PANTS_KEYPOINTS,
}


@dataclasses.dataclass(frozen=True)
class Garment:
    """A two-layer triangle-mesh garment lying flat on the table.

    Attributes:
      vertices: float32 [V, 3], metres, z up, table at z = 0.
      faces: int32 [F, 3], counter-clockwise seen from +z for the top (front) layer.
      keypoints: name -> vertex id; the names are `KEYPOINTS[category]`.
      category: one of `CATEGORIES`.
      params: the parameter vector it was built from (metres / radians), or what an
        imported mesh measured.
      layer: int8 [V]; 1 = front (top) panel, 0 = back (bottom) panel, 2 = seam vertex
        shared by both panels.
      name: a short identifier (e.g. "tshirt-000042").
    """

    vertices: np.ndarray
    faces: np.ndarray
    keypoints: dict[str, int]
    category: str
    params: dict[str, Any]
    layer: np.ndarray
    name: str = ""

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])
