"""Procedural two-layer garments: parameter vector -> outline -> panel mesh -> garment.

The front panel lies at z = `z_bottom + thickness`, the back panel at z = `z_bottom`, and
the vertices along the seams (shoulders, sides, sleeve undersides and tops, inseams,
outseams) are shared by both panels at mid-height. Openings (neck, hem, cuffs, armholes,
waist, leg cuffs) keep separate front and back vertices, so the mesh is a connected,
consistently oriented manifold with boundary whose boundary loops are exactly the
openings: tops with sleeves 4 (neck, hem, two cuffs), no-sleeve 4 (neck, hem, two
armholes), pants 3 (waist, two leg cuffs).

Keypoints are outline corners: a keypoint on a seam corner is the shared seam vertex; one
in the middle of an opening (hem_middle, neck, left/right_cuff of tops) is the front-layer
vertex. For sleeved tops `left_cuff` is the middle of the cuff opening and
`left_sleeve_top` the cuff's upper corner (where the sleeve's top seam meets the cuff).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mfjax.garments import outline as outline_lib
from mfjax.garments.garment import CATEGORIES, KEYPOINTS, Garment
from mfjax.garments.mesh2d import MeshingError, PanelMesh, triangulate_outline
from mfjax.garments.outline import NUM_PARAMS, P_INDEX, PARAM_NAMES, SUBTYPES

DEFAULT_RESOLUTION = 3000  # target vertices per garment
DEFAULT_THICKNESS = 0.004  # metres between the front and back panel
DEFAULT_Z_BOTTOM = 0.001  # height of the back panel above the table

_USED = {
    "tops": ("body_length", "chest_width", "hem_width", "shoulder_width", "shoulder_drop",
             "neck_width", "neck_depth", "neck_v", "armhole_depth", "waist_shaping",
             "hem_curve"),
    "sleeves": ("sleeve_length", "sleeve_angle", "sleeve_width", "cuff_width"),
    "pants": ("waist_width", "hip_width", "rise", "inseam", "leg_opening", "leg_angle"),
}


def _used_params(category: str) -> tuple[str, ...]:
    if category == "pants":
        return _USED["pants"]
    if category == "no-sleeve":
        return _USED["tops"]
    return _USED["tops"] + _USED["sleeves"]


def make_rng(key, salt: int = 0) -> np.random.Generator:
    """A NumPy generator from an int seed, a jax PRNG key (raw uint32 or typed) or a
    `np.random.Generator` (returned as is). `salt` separates streams (e.g. categories)."""
    if isinstance(key, np.random.Generator):
        return key
    if isinstance(key, (int, np.integer)):
        if key < 0:
            raise ValueError(f"seed must be non-negative, got {key}")
        return np.random.default_rng([int(key), salt])
    try:
        import jax
        if jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key):
            key = jax.random.key_data(key)
    except ImportError:  # pragma: no cover
        pass
    words = np.asarray(key)
    if words.dtype.kind not in "ui" or words.size == 0:
        raise ValueError(f"expected an int seed or a jax PRNG key, got {type(key).__name__}")
    return np.random.default_rng([*words.astype(np.uint32).ravel().tolist(), salt])


def _check_category(category: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown garment category {category!r}; expected one of {CATEGORIES}")


def sample_params(key, category: str, n: int,
                  subtype_weights: dict[str, float] | None = None) -> np.ndarray:
    """`n` parameter vectors of `category`, float32 [n, NUM_PARAMS] (`PARAM_NAMES` order).

    Same key (and `subtype_weights`, which replace the category's subtype mix, e.g.
    {"shorts": 4, "trousers": 1}) => same vectors; the first k of n are the vectors
    `n = k` would give.
    """
    _check_category(category)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = make_rng(key, salt=CATEGORIES.index(category))
    vec = outline_lib.sample_params(rng, category, n, subtype_weights)
    if category in ("short-sleeve", "long-sleeve"):
        for v in vec:  # armhole depth is derived from the sleeve geometry: record it
            kp = outline_lib.build_outline(category, v).keypoints
            v[P_INDEX["armhole_depth"]] = kp["right_shoulder"][1] - kp["right_armpit"][1]
    return vec.astype(np.float32)


def _edge_length_for(outline: outline_lib.Outline, resolution: int) -> float:
    """Target edge length so the two-layer mesh has about `resolution` vertices.

    Counting model for an equilateral mesh of spacing h: a panel has about
    A / (0.866 h^2) + L / (2 h) vertices (A area, L outline length); the two panels share
    the seam vertices (seam length S / h). Solve 2A/0.866 u^2 + (L - S) u = V for u = 1/h;
    the 0.99 factor is calibrated on sampled garments (measured ~3000 at 3000).
    """
    area = outline.area()
    total = sum(s.length for s in outline.segments)
    seam = sum(s.length for s in outline.segments if s.seam)
    qa, qb = 2 * area / 0.866, total - seam
    u = (-qb + np.sqrt(qb * qb + 4 * qa * resolution / 0.99)) / (2 * qa)
    return float(1.0 / u)


def _split_seam_chords(panel: PanelMesh) -> PanelMesh:
    """Splits interior edges joining two seam vertices.

    Both panels would own such an edge, so it would lie in four faces (non-manifold).
    Splitting it at its midpoint (a new interior vertex) separates the two copies.
    """
    points, tri = panel.points, panel.triangles
    seam = np.zeros(len(points), bool)
    seam[:panel.num_boundary] = panel.seam_vertex
    for _ in range(1000):
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        uniq, counts = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
        chord = (counts == 2) & seam[uniq[:, 0]] & seam[uniq[:, 1]]
        if not chord.any():
            break
        a, b = uniq[np.argmax(chord)]
        m = len(points)
        points = np.concatenate([points, 0.5 * (points[a] + points[b])[None]])
        seam = np.concatenate([seam, [False]])
        new = []
        for t in np.nonzero((tri == a).any(axis=1) & (tri == b).any(axis=1))[0]:
            i, j, k = tri[t]
            # rotate so that the chord is (i, j)
            while {i, j} != {a, b}:
                i, j, k = j, k, i
            new.append((t, [i, m, k], [m, j, k]))
        keep = np.ones(len(tri), bool)
        add = []
        for t, t1, t2 in new:
            keep[t] = False
            add += [t1, t2]
        tri = np.concatenate([tri[keep], np.asarray(add, np.int32)]).astype(np.int32)
    return PanelMesh(points, tri, panel.num_boundary, panel.edge_segment, panel.seam_vertex)


def build_garment(category: str, vec: np.ndarray, resolution: int = DEFAULT_RESOLUTION,
                  edge_length: float | None = None, thickness: float = DEFAULT_THICKNESS,
                  z_bottom: float = DEFAULT_Z_BOTTOM, name: str = "") -> Garment:
    """Builds the two-layer garment of one parameter vector.

    Args:
      category: one of `CATEGORIES`.
      vec: float [NUM_PARAMS] parameter vector (see `outline.PARAM_NAMES`).
      resolution: target number of vertices (ignored when `edge_length` is given).
      edge_length: target triangle edge length in metres.
      thickness: distance between the front and back panel (metres).
      z_bottom: height of the back panel above the table (metres).
    """
    _check_category(category)
    vec = np.asarray(vec, np.float64)
    if vec.shape != (NUM_PARAMS,):
        raise ValueError(f"parameter vector must have shape ({NUM_PARAMS},), got {vec.shape}")
    ol = outline_lib.build_outline(category, vec)
    h = edge_length if edge_length is not None else _edge_length_for(ol, resolution)
    if not h > 0:
        raise ValueError(f"edge_length must be positive, got {h}")
    for attempt in range(4):
        try:  # a rare non-conforming triangulation is retried at a slightly finer spacing
            panel = _split_seam_chords(triangulate_outline(ol, h * 0.97 ** attempt))
            break
        except MeshingError:
            if attempt == 3:
                raise
    pts, tri, nb = panel.points, panel.triangles, panel.num_boundary
    n = len(pts)
    merged = np.zeros(n, bool)
    merged[:nb] = panel.seam_vertex

    back_id = np.empty(n, np.int64)
    back_id[merged] = np.nonzero(merged)[0]
    back_id[~merged] = n + np.arange(int((~merged).sum()))
    centre = 0.5 * (pts.min(0) + pts.max(0))
    xy = pts - centre
    z_front, z_back = z_bottom + thickness, z_bottom
    front_v = np.column_stack([xy, np.where(merged, 0.5 * (z_front + z_back), z_front)])
    back_v = np.column_stack([xy[~merged], np.full(int((~merged).sum()), z_back)])
    vertices = np.concatenate([front_v, back_v]).astype(np.float32)
    faces = np.concatenate([tri, back_id[tri][:, ::-1]]).astype(np.int32)
    layer = np.concatenate([np.where(merged, 2, 1), np.zeros(len(back_v))]).astype(np.int8)

    keypoints = {}
    for kname in KEYPOINTS[category]:
        p = ol.keypoints[kname]
        d = np.linalg.norm(pts[:nb] - p, axis=1)
        i = int(np.argmin(d))
        if d[i] > 1e-6:  # pragma: no cover - keypoints are segment end points
            raise RuntimeError(f"keypoint {kname} is not an outline vertex")
        keypoints[kname] = i  # a seam vertex, or the front copy of an opening vertex

    subtype = SUBTYPES[category][int(round(vec[0]))]
    params: dict[str, Any] = {k: float(vec[P_INDEX[k]]) for k in _used_params(category)}
    params.update(subtype=subtype, vector=vec.astype(np.float32), edge_length=float(h),
                  thickness=float(thickness), z_bottom=float(z_bottom))
    return Garment(vertices=vertices, faces=faces, keypoints=keypoints, category=category,
                   params=params, layer=layer, name=name or subtype)


def sample_garments(key, category: str, n: int, resolution: int = DEFAULT_RESOLUTION,
                    edge_length: float | None = None, **kwargs) -> list[Garment]:
    """`n` random garments of `category` (see `build_garment` for the keyword arguments).

    Args:
      key: an int seed or a jax PRNG key; the same key gives identical garments, and the
        first k of n garments are the ones `n = k` would give.
      category: "no-sleeve", "short-sleeve", "long-sleeve" or "pants".
      n: number of garments.
      resolution: target vertex count per garment (default 3000).
      edge_length: target edge length in metres (overrides `resolution`).
    Returns:
      list of `Garment`, named "<subtype>-<i:05d>".
    """
    vecs = sample_params(key, category, n)
    out = []
    for i, v in enumerate(vecs):
        st = SUBTYPES[category][int(round(v[0]))]
        out.append(build_garment(category, v, resolution=resolution, edge_length=edge_length,
                                 name=f"{st}-{i:05d}", **kwargs))
    return out


__all__ = ["sample_garments", "sample_params", "build_garment", "make_rng", "PARAM_NAMES",
           "NUM_PARAMS", "DEFAULT_RESOLUTION"]
