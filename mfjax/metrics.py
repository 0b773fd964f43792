"""Fold metrics: covered area, rectangularity, area ratio, IoU and success (NumPy, deterministic).

All metrics look at the garment from above: points [N, 3] (or [N, 2]) in metres are
projected onto the table (z dropped; coincident points of stacked layers merged). The
covered region is built without randomness and independently of point density and of
in-plane rotation:

1. Spacing. r8 = the distance of each point to its 8th nearest neighbour; the typical
   spacing is s = median(r8) * sqrt(pi / (8 - 1/3)) (for points of density lambda,
   median(r8) ~ sqrt((8 - 1/3) / (pi lambda)), so s ~ 1 / sqrt(lambda)).
2. Region. The Delaunay triangles of the projected points whose longest edge is at most
   3 x the median r8 of their three corners are kept (an edge-length alpha shape with a
   local scale, so a sparse single layer next to a dense folded stack stays filled while
   gaps wider than ~3 local r8 ~ 5 local spacings stay open). Long thin triangles along a
   convex edge are kept, so no dents; isolated outliers make no triangle and are ignored.
3. Raster. Cells of the lattice of size h = s / 8 anchored at the origin are occupied when
   their centre lies in a kept triangle or within an edge allowance of 0.1 s of the
   region's boundary edges (the region's Minkowski sum with a disc, sampled exactly at the
   centres): each point stands for a patch, so the cloth's edge lies a little beyond its
   outermost points. 0.1 s balances the two ways of sampling a shape: mesh vertices
   (boundary vertices lie on the edge; best allowance 0) and uniformly random points
   (the outermost points lie ~0.3 s inside at N = 2048). The fine cell keeps the
   quantisation error along an axis-aligned edge (the worst case: coherent along it) below
   h / 2 = s / 16.

Measured (tests/test_metrics.py): 2048 vs 20000 points of a square, an L and a disc
(sampled from meshes of twice as many vertices, or uniformly at random) agree within 2 %,
in-plane rotations within 1 %; a square gives rectangularity 1 within 1 % (within 2.5 %
from uniformly random points), an L 0.75, a disc pi/4, a sheet folded in half area
ratio 0.5.

covered_area = occupied cells * h^2. rectangularity = covered area / area of the minimum-
area rectangle around the covered region (rotating calipers on the convex hull of the
covered points, grown by the edge allowance). area_ratio = final covered area / initial covered area.
iou = |A and B| / |A or B| of the two masks on one lattice (the finer of the two cells).

Success criterion: see `SUCCESS_THRESHOLDS` (the one place it is defined) and report it
next to every success rate (`success_rates` does).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

from mfjax.garments.garment import CATEGORIES

# Success = rectangularity >= min_rectangularity AND area_ratio <= max_area_ratio, per
# category. Why these numbers -- measured with ideal geometric folds (exact reflections
# across the fold lines) of 25 procedural garments per category (mfjax.garments,
# seed 1, 2048 points; ranges min-max):
#
#   category      flat rect   ideal fold: rect / area ratio   incomplete fold: area ratio
#   no-sleeve     0.66-0.86   0.81-0.99 / 0.56-0.64 (1)       0.67-0.74 (line at 1/4)
#   short-sleeve  0.59-0.80   0.75-0.97 / 0.21-0.28 (2)       0.56-0.63 (bottom-up only)
#   long-sleeve   0.48-0.71   0.60-0.73 / 0.23-0.31 (2)       0.59-0.69 (bottom-up only)
#   pants         0.68-0.95   0.82-0.98 / 0.25-0.32 (3)       0.45-0.49 (left leg only)
#
#   (1) bottom-up about the middle of the vertical extent: more than 0.5, because the wider
#       lower half covers the upper half with its neck and armhole cut-outs.
#   (2) sides folded in about lines a quarter of the body width inside the armpits (the
#       sleeves with them), then bottom-up. Long sleeves reflected straight across stick
#       out past the far side (rect 0.60-0.73): a neat oracle must tuck them (fold the
#       sleeve down along the body, or fold the side in further) to pass 0.70.
#   (3) left leg onto right about x = 0, then bottom-up.
#
# * Area ratio: each threshold sits between the ideal fold and the most likely incomplete
#   one (no-sleeve 0.66: the margin is thin on both sides, 0.02-0.01; sleeves 0.45: the
#   ideal is <= 0.31, bottom-up alone >= 0.56; pants 0.40: ideal <= 0.32, one fold
#   >= 0.45). An unfolded garment is 1.0. MetaFold's Table I reports 0.45 / 0.33 / 0.24 /
#   0.26 for its method on its garments.
# * Rectangularity 0.70 for all: a neat fold is a near-rectangle (ideal folds 0.75-0.99
#   except untucked long sleeves; Table I: 0.83-0.87 on average); 0.70 rejects crumpled,
#   slipped or diagonal folds (a triangle is 0.5, an L of three squares 0.75 is borderline).
#   Flat garments score 0.48-0.95, so rectangularity alone does not say "folded": the area
#   ratio does, and rectangularity says "neatly".
SUCCESS_THRESHOLDS: dict[str, dict[str, float]] = {
    "no-sleeve": {"min_rectangularity": 0.70, "max_area_ratio": 0.66},
    "short-sleeve": {"min_rectangularity": 0.70, "max_area_ratio": 0.45},
    "long-sleeve": {"min_rectangularity": 0.70, "max_area_ratio": 0.45},
    "pants": {"min_rectangularity": 0.70, "max_area_ratio": 0.40},
}
assert set(SUCCESS_THRESHOLDS) == set(CATEGORIES)

MIN_POINTS = 10          # distinct projected points needed for a region
NEIGHBOUR_K = 8          # r8 for spacing and alpha
EDGE_FACTOR = 3.0        # a triangle is kept if its longest edge <= EDGE_FACTOR * local r8
CELLS_PER_SPACING = 8.0  # raster cell h = s / CELLS_PER_SPACING
EDGE_ALLOWANCE = 0.10    # edge allowance (dilation radius) = EDGE_ALLOWANCE * s
MAX_CELLS = 40_000_000


@dataclasses.dataclass(frozen=True)
class CoverMask:
    """The covered region of a point cloud seen from above, as an occupancy grid.

    Attributes:
      mask: bool [nx, ny]; mask[i, j] is the cell [(i0 + i) h, (i0 + i + 1) h) x
        [(j0 + j) h, (j0 + j + 1) h) in metres.
      offset: int (i0, j0), the lattice index of mask[0, 0] (the lattice is anchored at 0).
      cell: h, metres.
      spacing: s, the point spacing it was built from, metres.
      hull: float64 [H, 2], convex-hull vertices of the points of the covered triangles
        (before the edge allowance), metres.
      allowance: the edge allowance (dilation radius), metres.
    """

    mask: np.ndarray
    offset: tuple[int, int]
    cell: float
    spacing: float
    hull: np.ndarray
    allowance: float

    @property
    def area(self) -> float:
        """Covered area in m^2."""
        return float(np.count_nonzero(self.mask)) * self.cell * self.cell


def _as_points2d(points: Any, name: str = "points") -> np.ndarray:
    try:
        p = np.asarray(points)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"{name}: not an array ({e})") from None
    if p.dtype == object or not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)):
        raise ValueError(f"{name}: expected a numeric array, got dtype {p.dtype}")
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"{name}: expected shape [N, 3] or [N, 2], got {p.shape}")
    p = p[:, :2].astype(np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains NaN or inf")
    p = np.unique(p, axis=0)  # stacked layers give coincident points in projection
    if p.shape[0] < MIN_POINTS:
        raise ValueError(f"{name}: too few distinct points in projection ({p.shape[0]} < {MIN_POINTS})")
    return p


def _neighbour_radius(p: np.ndarray) -> np.ndarray:
    k = min(NEIGHBOUR_K, p.shape[0] - 1)
    d, _ = cKDTree(p).query(p, k=k + 1)
    return d[:, k]


def point_spacing(points: Any) -> float:
    """Typical spacing s of the projected points (metres); see the module docstring."""
    p = _as_points2d(points)
    r = _neighbour_radius(p)
    k = min(NEIGHBOUR_K, p.shape[0] - 1)
    return float(np.median(r) * np.sqrt(np.pi / (k - 1.0 / 3.0)))


def _alpha_triangles(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Delaunay triangles [T, 3] of `p` with circumradius <= alpha."""
    try:
        simplices = Delaunay(p).simplices
    except QhullError:
        raise ValueError("points: degenerate in projection (collinear or too close together)") from None
    a, b, c = p[simplices[:, 0]], p[simplices[:, 1]], p[simplices[:, 2]]
    la = np.linalg.norm(b - c, axis=1)
    lb = np.linalg.norm(c - a, axis=1)
    lc = np.linalg.norm(a - b, axis=1)
    longest = np.maximum(np.maximum(la, lb), lc)
    local = np.median(r[simplices], axis=1)   # the median r8 of its three corners
    keep = longest <= EDGE_FACTOR * local
    return simplices[keep]


def _rasterize(p: np.ndarray, tris: np.ndarray, h: float, pad: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Cells (lattice of size h anchored at 0) whose centre lies in one of `tris`.

    Scanline: for every (triangle, cell row) the span of the triangle at the row's centre
    height is marked in a difference array; a cumulative sum along x fills the spans.
    """
    used = p[np.unique(tris)]
    i0 = np.floor(used.min(axis=0) / h).astype(np.int64) - pad
    i1 = np.floor(used.max(axis=0) / h).astype(np.int64) + pad
    shape = i1 - i0 + 1
    if int(shape[0]) * int(shape[1]) > MAX_CELLS:
        raise ValueError(f"points: covered region spans {shape.tolist()} cells of {h:.2e} m "
                         "(spread too large for its point spacing)")
    verts = p[tris]                                                   # [T, 3, 2]
    ylo = np.ceil(verts[:, :, 1].min(axis=1) / h - 0.5).astype(np.int64)
    yhi = np.floor(verts[:, :, 1].max(axis=1) / h - 0.5).astype(np.int64)
    nrow = np.maximum(yhi - ylo + 1, 0)
    t = np.repeat(np.arange(tris.shape[0]), nrow)
    iy = ylo[t] + (np.arange(int(nrow.sum())) - np.repeat(np.cumsum(nrow) - nrow, nrow))
    yc = (iy + 0.5) * h
    xl = np.full(t.shape, np.inf)
    xr = np.full(t.shape, -np.inf)
    for e0, e1 in ((0, 1), (1, 2), (2, 0)):
        a, b = verts[t, e0], verts[t, e1]
        dy = b[:, 1] - a[:, 1]
        lo_y, hi_y = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
        hit = (yc >= lo_y) & (yc <= hi_y)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(dy != 0, (yc - a[:, 1]) / dy, 0.0)
        x = a[:, 0] + u * (b[:, 0] - a[:, 0])
        flat = hit & (dy == 0)   # a horizontal edge on the row: its whole extent
        xl = np.where(hit, np.minimum(xl, np.where(flat, np.minimum(a[:, 0], b[:, 0]), x)), xl)
        xr = np.where(hit, np.maximum(xr, np.where(flat, np.maximum(a[:, 0], b[:, 0]), x)), xr)
    ix0 = np.ceil(xl / h - 0.5)
    ix1 = np.floor(xr / h - 0.5)
    ok = np.isfinite(ix0) & np.isfinite(ix1) & (ix1 >= ix0)
    ix0, ix1, row = ix0[ok].astype(np.int64) - i0[0], ix1[ok].astype(np.int64) - i0[0], iy[ok] - i0[1]
    diff = np.zeros((int(shape[0]) + 1, int(shape[1])), np.int32)
    np.add.at(diff, (ix0, row), 1)
    np.add.at(diff, (ix1 + 1, row), -1)
    mask = np.cumsum(diff, axis=0)[:-1] > 0
    return mask, (int(i0[0]), int(i0[1]))


def _boundary_edges(tris: np.ndarray) -> np.ndarray:
    """Edges [E, 2] that belong to exactly one of the triangles [T, 3]."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    e = np.sort(e, axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def _rasterize_capsules(mask: np.ndarray, offset: tuple[int, int], p: np.ndarray,
                        edges: np.ndarray, delta: float, h: float) -> None:
    """Mark (in place) the cells whose centre is within `delta` of a boundary edge.

    With the triangles already marked this rasterises the region dilated by `delta`
    (its Minkowski sum with a disc) exactly at the cell centres.
    """
    if edges.shape[0] == 0:
        return
    i0 = np.asarray(offset)
    a, b = p[edges[:, 0]], p[edges[:, 1]]
    lo = np.ceil((np.minimum(a, b) - delta) / h - 0.5).astype(np.int64)
    hi = np.floor((np.maximum(a, b) + delta) / h - 0.5).astype(np.int64)
    nx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    ny = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    cnt = nx * ny
    t = np.repeat(np.arange(edges.shape[0]), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ix = lo[t, 0] + k % nx[t]
    iy = lo[t, 1] + k // nx[t]
    c = np.stack([(ix + 0.5) * h, (iy + 0.5) * h], axis=1)
    ab = b[t] - a[t]
    u = np.clip(np.einsum("ij,ij->i", c - a[t], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
    d2 = np.sum((a[t] + u[:, None] * ab - c) ** 2, axis=1)
    sel = d2 <= delta * delta
    mask[ix[sel] - i0[0], iy[sel] - i0[1]] = True


def occupancy_mask(points: Any, cell: float | None = None) -> CoverMask:
    """The covered region of `points` [N, 3] or [N, 2] (metres) as a `CoverMask`.

    `cell` overrides the raster cell size h (default s / 8); the edge allowance stays 0.1 s.
    """
    p = _as_points2d(points)
    r = _neighbour_radius(p)
    k = min(NEIGHBOUR_K, p.shape[0] - 1)
    s = float(np.median(r) * np.sqrt(np.pi / (k - 1.0 / 3.0)))
    if not s > 0:
        raise ValueError("points: zero spacing (all points nearly coincide)")
    h = s / CELLS_PER_SPACING if cell is None else float(cell)
    if not h > 0 or not np.isfinite(h):
        raise ValueError(f"cell must be a positive finite size, got {cell}")
    tris = _alpha_triangles(p, r)
    if tris.shape[0] == 0:
        raise ValueError("points: no covered region (points too sparse or collinear)")
    delta = EDGE_ALLOWANCE * s
    pad = int(np.ceil(delta / h)) + 2
    mask, offset = _rasterize(p, tris, h, pad)
    if delta > 0:
        _rasterize_capsules(mask, offset, p, _boundary_edges(tris), delta, h)
    used = p[np.unique(tris)]
    hull = used[ConvexHull(used).vertices]
    return CoverMask(mask=mask, offset=offset, cell=h, spacing=s, hull=hull, allowance=delta)


def covered_area(points: Any) -> float:
    """Area (m^2) of the table covered by `points` [N, 3] or [N, 2], seen from above."""
    return occupancy_mask(points).area


def min_area_rectangle(points2d: np.ndarray, grow: float = 0.0) -> tuple[float, float, float, float]:
    """Minimum-area rectangle around 2-D points [M, 2] grown by `grow` on every side.

    Returns (area, angle, width, height). That is the minimum-area rectangle around the
    points' convex hull dilated by a disc of radius `grow` (its extent in any direction is
    the hull's plus 2 * grow). Candidates: the hull-edge directions (rotating calipers,
    exact for grow = 0) and a 0.25-degree scan (grow > 0 rounds the corners).
    """
    q = np.asarray(points2d, dtype=np.float64)
    try:
        hull = q[ConvexHull(q).vertices]
    except QhullError:
        return 0.0, 0.0, 0.0, 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    if grow > 0:
        angles = np.concatenate([angles, np.linspace(0.0, np.pi / 2, 361)])
    c, s = np.cos(angles), np.sin(angles)
    u = hull[None, :, 0] * c[:, None] + hull[None, :, 1] * s[:, None]    # [E, H]
    v = -hull[None, :, 0] * s[:, None] + hull[None, :, 1] * c[:, None]
    w = u.max(axis=1) - u.min(axis=1) + 2 * grow
    hgt = v.max(axis=1) - v.min(axis=1) + 2 * grow
    areas = w * hgt
    i = int(np.argmin(areas))
    return float(areas[i]), float(angles[i]), float(w[i]), float(hgt[i])


def mask_rectangularity(m: CoverMask) -> float:
    """Covered area / minimum-area rectangle around the covered region, in (0, 1].

    The rectangle is exact for the region's convex hull (the hull of the covered points,
    grown by the edge allowance), not a rasterised one.
    """
    rect, _, _, _ = min_area_rectangle(m.hull, grow=m.allowance)
    if rect <= 0:
        raise ValueError("points: covered region has zero area")
    return float(min(1.0, m.area / rect))


def rectangularity(points: Any) -> float:
    """Covered area / area of the minimum-area rectangle around the covered region."""
    return mask_rectangularity(occupancy_mask(points))


def area_ratio(initial_points: Any, final_points: Any) -> float:
    """Covered area of `final_points` / covered area of `initial_points`."""
    a0 = occupancy_mask(initial_points).area
    return occupancy_mask(final_points).area / a0


def _aligned(ma: CoverMask, mb: CoverMask) -> tuple[np.ndarray, np.ndarray]:
    lo = np.minimum(ma.offset, mb.offset)
    hi = np.maximum(np.asarray(ma.offset) + ma.mask.shape, np.asarray(mb.offset) + mb.mask.shape)
    out = []
    for m in (ma, mb):
        g = np.zeros(tuple(int(x) for x in hi - lo), bool)
        o = np.asarray(m.offset) - lo
        g[o[0]:o[0] + m.mask.shape[0], o[1]:o[1] + m.mask.shape[1]] = m.mask
        out.append(g)
    return out[0], out[1]


def iou(points_a: Any, points_b: Any) -> float:
    """Intersection over union of the covered regions of two point clouds (common lattice).

    Both are rasterised with the finer of their two cell sizes.
    """
    sa, sb = point_spacing(points_a), point_spacing(points_b)
    h = min(sa, sb) / CELLS_PER_SPACING
    ga, gb = _aligned(occupancy_mask(points_a, cell=h), occupancy_mask(points_b, cell=h))
    union = np.count_nonzero(ga | gb)
    return float(np.count_nonzero(ga & gb) / union)


def _thresholds(category: str) -> dict[str, float]:
    if category not in SUCCESS_THRESHOLDS:
        raise ValueError(f"unknown category {category!r}; expected one of {tuple(SUCCESS_THRESHOLDS)}")
    return SUCCESS_THRESHOLDS[category]


def fold_metrics(category: str, initial_points: Any, final_points: Any,
                 oracle_final_points: Any | None = None) -> dict[str, Any]:
    """All metrics of one fold: rectangularity, area_ratio, success, thresholds (and iou).

    `iou` (with the oracle's final state) is included when `oracle_final_points` is given.
    """
    th = _thresholds(category)
    m0, m1 = occupancy_mask(initial_points), occupancy_mask(final_points)
    rect = mask_rectangularity(m1)
    ratio = m1.area / m0.area
    out = {"category": category, "rectangularity": rect, "area_ratio": ratio,
           "initial_area": m0.area, "final_area": m1.area,
           "success": bool(rect >= th["min_rectangularity"] and ratio <= th["max_area_ratio"]),
           "thresholds": dict(th)}
    if oracle_final_points is not None:
        out["iou"] = iou(final_points, oracle_final_points)
    return out


def success(category: str, initial_points: Any, final_points: Any) -> bool:
    """rectangularity(final) >= and area_ratio <= the category's `SUCCESS_THRESHOLDS`."""
    return fold_metrics(category, initial_points, final_points)["success"]


def success_rates(categories: Sequence[str], successes: Sequence[bool]) -> dict[str, Any]:
    """Success rate per category and overall, with the thresholds they were measured against.

    Returns {"overall": {"rate", "n"}, "per_category": {cat: {"rate", "n", "thresholds"}},
    "criterion": a one-line statement of the rule}.
    """
    cats, ok = list(categories), [bool(s) for s in successes]
    if len(cats) != len(ok):
        raise ValueError(f"{len(cats)} categories for {len(ok)} success flags")
    per = {}
    for c in sorted(set(cats)):
        flags = [s for cc, s in zip(cats, ok) if cc == c]
        per[c] = {"rate": float(np.mean(flags)), "n": len(flags), "thresholds": dict(_thresholds(c))}
    return {"overall": {"rate": float(np.mean(ok)) if ok else float("nan"), "n": len(ok)},
            "per_category": per,
            "criterion": "success = rectangularity >= min_rectangularity and area_ratio <= "
                         "max_area_ratio (mfjax.metrics.SUCCESS_THRESHOLDS)"}
