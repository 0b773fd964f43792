"""Near-uniform triangulation of a garment outline (one flat panel).

Method (NumPy + scipy's Delaunay only, so it runs wherever JAX does):
  1. Place boundary vertices along each outline segment at the target spacing `h`
     (segment end points, i.e. corners and keypoints, are kept exactly).
  2. Split boundary edges until none is encroached by another boundary vertex (a vertex
     inside the edge's diametral circle). Every boundary edge is then a Gabriel edge and
     therefore an edge of the Delaunay triangulation: the triangulation conforms to the
     outline without a constrained-Delaunay solver.
  3. Fill the inside with an equilateral lattice of spacing `h`, dropping lattice points
     closer than 0.45 h to the outline or inside any boundary edge's diametral circle.
  4. Delaunay-triangulate, keep the triangles inside the outline, then a few rounds of
     Laplacian smoothing of the interior vertices (a move that would leave the outline or
     encroach a boundary edge is not taken) and one re-triangulation.
  5. Verify: the mesh boundary is exactly the outline's edge loop.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from mfjax.garments.outline import Outline


class MeshingError(ValueError):
    """The triangulation does not conform to the outline."""


@dataclasses.dataclass
class PanelMesh:
    """One flat panel.

    Attributes:
      points: float64 [n, 2]; the first `num_boundary` are the outline vertices in CCW order.
      triangles: int32 [t, 3], CCW.
      num_boundary: number of outline vertices.
      edge_segment: int32 [num_boundary]; outline segment of boundary edge i (i -> i+1).
      seam_vertex: bool [num_boundary]; the vertex touches a seam segment (it is shared by
        the front and back panel).
    """

    points: np.ndarray
    triangles: np.ndarray
    num_boundary: int
    edge_segment: np.ndarray
    seam_vertex: np.ndarray


def _arc_positions(length: float, n: int, h: float, grade_start: bool, grade_end: bool,
                  k: int = 4) -> np.ndarray:
    """n piece start positions along [0, length): uniform, except that next to a sharp
    wedge corner the first `k` pieces are exactly `h` long. Equal spacing on both sides of
    a narrow wedge (e.g. an armpit) keeps the two sides from encroaching on each other's
    edges (no cascade of splits down to the corner)."""
    n_fixed = k * (int(grade_start) + int(grade_end))
    if n_fixed == 0 or length < (n_fixed + 1) * h or n <= n_fixed:
        return np.arange(n) * (length / n)
    head = np.arange(k) * h if grade_start else np.zeros(0)
    mid_start = k * h if grade_start else 0.0
    mid_end = length - (k * h if grade_end else 0.0)
    n_mid = n - n_fixed
    mid = mid_start + np.arange(n_mid) * ((mid_end - mid_start) / n_mid)
    tail = length - np.arange(k, 0, -1) * h if grade_end else np.zeros(0)
    return np.concatenate([head, mid, tail])


def _resample(points: np.ndarray, n: int, h: float | None = None, grade_start: bool = False,
              grade_end: bool = False) -> np.ndarray:
    """n points along a polyline (start included, end excluded), see `_arc_positions`."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = _arc_positions(s[-1], n, h if h is not None else s[-1] / n, grade_start, grade_end)
    x = np.interp(t, s, points[:, 0])
    y = np.interp(t, s, points[:, 1])
    return np.stack([x, y], axis=1)


def _sharp_wedges(outline: Outline, max_wedge_deg: float = 60.0) -> np.ndarray:
    """bool [num_segments]: the joint at the start of segment k is a reflex corner whose
    outside wedge is narrower than `max_wedge_deg`."""
    segs = outline.segments
    prev = np.array([s.points[-2] for s in segs[-1:] + segs[:-1]])
    joint = np.array([s.points[0] for s in segs])
    nxt = np.array([s.points[1] for s in segs])
    u, v = prev - joint, nxt - joint
    # CCW polygon: interior angle measured from the next edge to the previous one.
    ang = np.mod(np.arctan2(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0], (u * v).sum(1)), 2 * np.pi)
    interior = 2 * np.pi - ang
    return interior > 2 * np.pi - np.radians(max_wedge_deg)


def _boundary(outline: Outline, h: float, min_opening_pieces: int = 2):
    sharp = _sharp_wedges(outline)
    m = len(outline.segments)
    # An opening needs >= 2 pieces (one free vertex per panel) to stay open.
    parts = {}
    for s in outline.segments:
        if not s.seam:
            parts[s.opening] = parts.get(s.opening, 0) + 1
    pts, seg_ids = [], []
    for k, s in enumerate(outline.segments):
        lo = 1 if s.seam else -(-min_opening_pieces // parts[s.opening])
        n = max(lo, int(round(s.length / h)))
        p = _resample(s.points, n, h, grade_start=bool(sharp[k]),
                      grade_end=bool(sharp[(k + 1) % m]))
        pts.append(p)
        seg_ids.append(np.full(n, k, np.int32))
    return np.concatenate(pts), np.concatenate(seg_ids)


def _encroached(points: np.ndarray, a: np.ndarray, b: np.ndarray, slack: float = 1.0,
                k: int = 8) -> np.ndarray:
    """bool [N]: point n lies inside some edge ab's diametral circle (scaled by slack).

    Returns, with `return_edges` semantics folded in, the first encroached edge per point
    in `_encroached_edges`; here only whether any is.
    """
    return _encroached_edges(points, a, b, slack, k)[0]


def _encroached_edges(points, a, b, slack=1.0, k=8):
    """(bool [N] any encroached, int [N, k] candidate edges, bool [N, k] encroached)."""
    mid = 0.5 * (a + b)
    r = 0.5 * np.linalg.norm(b - a, axis=1) * slack
    k = min(k, len(mid))
    d, j = cKDTree(mid).query(points, k=k)
    d, j = d.reshape(len(points), k), j.reshape(len(points), k)
    hit = d < r[j] * (1 - 1e-9)
    return hit.any(axis=1), j, hit


def _split_encroached_boundary(bpts: np.ndarray, bseg: np.ndarray, max_rounds: int = 12):
    for _ in range(max_rounds):
        a, b = bpts, np.roll(bpts, -1, axis=0)
        m = len(bpts)
        _, j, hit = _encroached_edges(bpts, a, b)
        own = (j == np.arange(m)[:, None]) | (j == (np.arange(m)[:, None] - 1) % m)
        hit &= ~own
        bad = np.zeros(m, bool)
        bad[j[hit]] = True
        if not bad.any():
            return bpts, bseg
        mids = 0.5 * (a[bad] + b[bad])
        order = np.argsort(np.concatenate([np.arange(m), np.nonzero(bad)[0] + 0.5]), kind="stable")
        bpts = np.concatenate([bpts, mids])[order]
        bseg = np.concatenate([bseg, bseg[bad]])[order]
    raise MeshingError("boundary edges stay encroached after repeated splitting")


def points_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: bool [N] for points [N, 2] inside the closed polygon [M, 2]."""
    a, b = poly, np.roll(poly, -1, axis=0)
    px, py = points[:, 0:1], points[:, 1:2]
    cond = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1])
    return (np.sum(cond & (px < xint), axis=1) % 2) == 1


def distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """float [N]: distance from each point to the closed polygon's edges."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.einsum("nmk,mk->nm", points[:, None] - a[None], ab) / np.maximum(
        np.sum(ab * ab, axis=1), 1e-30)[None]
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.sqrt(np.min(np.sum((points[:, None] - closest) ** 2, axis=-1), axis=1))


def _lattice(poly: np.ndarray, h: float) -> np.ndarray:
    lo, hi = poly.min(0), poly.max(0)
    dy = h * np.sqrt(3.0) / 2
    ys = np.arange(lo[1] + 0.5 * dy, hi[1], dy)
    xs = np.arange(lo[0], hi[0] + h, h)
    X, Y = np.meshgrid(xs, ys)
    X = X + (np.arange(len(ys)) % 2)[:, None] * (h / 2)
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def _densify(poly: np.ndarray, step: float) -> np.ndarray:
    """Points along the closed polygon's edges at spacing <= step (vertices included)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step)).astype(int)
    seg = np.repeat(np.arange(len(a)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return a[seg] + t[:, None] * (b - a)[seg]


def _delaunay_inside(points: np.ndarray, poly: np.ndarray, nb: int) -> np.ndarray:
    """Delaunay triangles of `points` inside the outline (its first `nb` points), CCW.

    Valid because every outline edge is a Delaunay edge (Gabriel): each triangle is then
    wholly inside or wholly outside. A triangle with an interior vertex is inside; the
    rest (all three vertices on the outline) are classified by their centroid.
    """
    # A ring of far-away helper points keeps every garment point off the convex hull:
    # Qhull drops points that lie on a straight hull edge (collinear outline vertices).
    lo, hi = points.min(0), points.max(0)
    centre, radius = 0.5 * (lo + hi), 2.0 * np.linalg.norm(hi - lo) + 1.0
    ang = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    ring = centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    tri = Delaunay(np.concatenate([points, ring])).simplices.astype(np.int32)
    tri = tri[(tri < len(points)).all(axis=1)]
    on_outline = (tri < nb).all(axis=1)
    keep = ~on_outline
    if on_outline.any():
        cent = points[tri[on_outline]].mean(axis=1)
        keep[on_outline] = points_in_polygon(cent, poly)
    tri = tri[keep]
    p = points[tri]
    cross = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
             - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    flip = cross < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def _neighbour_mean(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    n = len(points)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.unique(e.min(axis=1).astype(np.int64) * n + e.max(axis=1))
    i, j = e // n, e % n
    acc = np.zeros_like(points)
    np.add.at(acc, i, points[j])
    np.add.at(acc, j, points[i])
    deg = np.bincount(np.concatenate([i, j]), minlength=n).astype(float)
    return acc / np.maximum(deg, 1)[:, None]


def triangulate_outline(outline: Outline, h: float, smoothing_rounds: int = 3) -> PanelMesh:
    """Triangulates one panel at target edge length `h` (metres). See the module docstring."""
    bpts, bseg = _boundary(outline, h)
    bpts, bseg = _split_encroached_boundary(bpts, bseg)
    nb = len(bpts)
    a, b = bpts, np.roll(bpts, -1, axis=0)
    dense = cKDTree(_densify(bpts, h / 8))

    def clear_of_outline(q, min_dist):
        return (dense.query(q)[0] > min_dist) & ~_encroached(q, a, b, slack=1.05)

    cand = _lattice(bpts, h)
    cand = cand[points_in_polygon(cand, bpts)]
    cand = cand[clear_of_outline(cand, 0.45 * h)]
    points = np.concatenate([bpts, cand])
    tri = _delaunay_inside(points, bpts, nb)

    # Laplacian smoothing on the first triangulation's connectivity, then re-triangulate
    # once (the moves are a fraction of h, so the connectivity barely changes).
    near = dense.query(points[nb:])[0] < 2.0 * h
    for _ in range(smoothing_rounds):
        inner = points[nb:].copy()
        target = _neighbour_mean(points, tri)[nb:]
        ok = np.ones(len(inner), bool)
        # Only a point near the outline can cross or crowd it: test those.
        ok[near] = clear_of_outline(target[near], 0.3 * h)
        risky = ok & near
        ok[risky] = points_in_polygon(target[risky], bpts)
        inner[ok] = target[ok]
        points = np.concatenate([bpts, inner])
    if smoothing_rounds:
        tri = _delaunay_inside(points, bpts, nb)

    # Drop interior points no triangle uses (cannot normally happen) and re-index.
    used = np.zeros(len(points), bool)
    used[tri.ravel()] = True
    if not used[:nb].all():
        raise MeshingError("an outline vertex is not part of any triangle")
    remap = np.cumsum(used) - 1
    points, tri = points[used], remap[tri].astype(np.int32)

    # The mesh boundary must be exactly the outline loop i -> i+1.
    n = len(points)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).astype(np.int64)
    key = e.min(axis=1) * n + e.max(axis=1)
    uniq, counts = np.unique(key, return_counts=True)
    if counts.max() > 2:
        raise MeshingError("non-manifold edge in the panel triangulation")
    ring = np.arange(nb)
    want = np.sort(np.minimum(ring, (ring + 1) % nb) * n + np.maximum(ring, (ring + 1) % nb))
    if not np.array_equal(np.sort(uniq[counts == 1]), want):
        raise MeshingError("panel triangulation does not conform to the outline")

    seam = np.array([s.seam for s in outline.segments])
    edge_seam = seam[bseg]
    seam_vertex = edge_seam | np.roll(edge_seam, 1)
    return PanelMesh(points, tri, nb, bseg, seam_vertex)


def triangle_angles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """float [t, 3]: interior angles (degrees) of triangles in 2-D or 3-D."""
    p = points[tri]
    out = []
    for i in range(3):
        u = p[:, (i + 1) % 3] - p[:, i]
        v = p[:, (i + 2) % 3] - p[:, i]
        c = np.sum(u * v, axis=1) / np.maximum(
            np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-30)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.stack(out, axis=1)
