"""Import and export of garment meshes (OBJ / PLY / GLB through trimesh).

`load_garment(path, category=None)` turns any two-layer triangle garment mesh (front and
back panel joined along the seams, open at neck/hem/cuffs/waist, as in ClothesNet and
CLOTH3D) into a `Garment` in the mfjax frame:

  1. read (trimesh), validate (faces present and triangulable, coordinates finite);
  2. merge duplicate vertices, drop degenerate and duplicate faces, fail on zero area;
  3. table normal = the garment's thin direction (smallest principal axis, snapped to a
     coordinate axis when within 10 degrees). A y-up file (thin along y) is rotated
     (X, Y, Z) -> (X, -Z, Y), the inverse of the usual z-up -> y-up export, so file +Y
     becomes +z; a z-up file is kept;
  4. openings = boundary loops (when there are too many, loops that touch no seam are
     ignored as holes). The left/right openings are the pair of loops of most similar
     length (mirror images). Tops have 4: of the other two the hem is the straighter
     (loop length / twice its end-to-end distance), the neck the curved one. Pants have 3:
     two leg cuffs and the waist. The garment is turned in the table plane so that the neck/waist
     points to +y; the category, when not given, is classified from the loops;
  5. scale: a garment whose largest extent is outside [0.15, 3] m is converted by the
     unit factor (0.001, 0.01, 0.0254, 0.1, 10, 100, 1000) that brings it closest to a
     typical size of its category; none fitting => GarmentError (too small / too large);
  6. laid flat (lowest point at z = z_bottom, 1 mm by default), centred in x, y;
  7. remeshed to about `resolution` vertices: long edges subdivided (trimesh) or
     quadric-decimated (fast_simplification) when far off;
  8. keypoints inferred geometrically from the openings and the seams (edges whose two
     faces face opposite ways): e.g. hem corners = the hem loop's two ends, armpit = the
     seam vertex where the seam from the cuff's lower corner to the hem corner turns most.

`save_garment_obj(garment, path, up="y", scale=1.0)` writes an OBJ in y-up (X, Z, -Y) or
z-up orientation.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from mfjax.garments.garment import CATEGORIES, KEYPOINTS, Garment
from mfjax.garments.procedural import DEFAULT_RESOLUTION, DEFAULT_Z_BOTTOM
from mfjax.garments.topology import boundary_loops

PLAUSIBLE_EXTENT = (0.15, 3.0)  # metres, largest in-plane extent of a garment
TYPICAL_EXTENT = {"no-sleeve": 0.75, "short-sleeve": 0.85, "long-sleeve": 1.15, "pants": 0.95}
UNIT_FACTORS = (0.001, 0.01, 0.0254, 0.1, 10.0, 100.0, 1000.0)


class GarmentError(ValueError):
    """A mesh that cannot be made into a garment; the message names the problem."""


# ----------------------------------------------------------------------------- export


def save_garment_obj(garment: Garment, path, up: str = "y", scale: float = 1.0) -> str:
    """Writes the garment as an OBJ (v / f lines), `up` = "y" (X, Z, -Y) or "z" (as is)."""
    v = np.asarray(garment.vertices, np.float64) * float(scale)
    if up == "y":
        v = np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)
    elif up != "z":
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(f"# mfjax garment {garment.name} ({garment.category}), {up}-up, scale {scale}\n")
        np.savetxt(f, v, fmt="v %.7g %.7g %.7g")
        np.savetxt(f, np.asarray(garment.faces, np.int64) + 1, fmt="f %d %d %d")
    return path


# ----------------------------------------------------------------------------- import


def _read_mesh(path: str):
    import trimesh

    ext = os.path.splitext(path)[1].lower()
    if ext == ".obj":
        bad = 0
        with open(path, "r", errors="replace") as f:
            for line in f:
                if line.startswith("f ") and len(line.split()) < 4:
                    bad += 1
        if bad:
            raise GarmentError(f"{path}: {bad} faces have fewer than 3 vertices and cannot be "
                               "triangulated")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise GarmentError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))))
    return v, f


def _clean(v: np.ndarray, f: np.ndarray, where: str):
    if f.size == 0:
        raise GarmentError(f"{where}: mesh has no faces")
    if f.ndim != 2 or f.shape[1] != 3:
        raise GarmentError(f"{where}: faces are not triangles (shape {f.shape}) and cannot be "
                           "triangulated")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise GarmentError(f"{where}: faces index missing vertices")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise GarmentError(f"{where}: {int(bad.sum())} vertices have NaN/inf coordinates")
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    if diag == 0.0:
        raise GarmentError(f"{where}: zero area (all vertices coincide)")
    # Merge duplicate vertices (quantised to 1e-6 of the diagonal).
    q = np.round((v - v.min(0)) / (diag * 1e-6)).astype(np.int64)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)  # keep the file's vertex order
    rank[np.argsort(first)] = np.arange(len(first))
    v, f = v[np.sort(first)], rank[inv.ravel()][f]
    # Drop degenerate (repeated index or zero-area) and duplicate faces.
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area2 > 1e-12 * diag ** 2]
    if len(f) == 0:
        raise GarmentError(f"{where}: zero area (every face is degenerate)")
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f]


def _table_rotation(v: np.ndarray) -> np.ndarray:
    """3x3 proper rotation taking the garment's thin direction to +z."""
    c = v - v.mean(0)
    w, vecs = np.linalg.eigh(c.T @ c)
    n = vecs[:, 0]
    axis = int(np.argmax(np.abs(n)))
    if abs(n[axis]) > np.cos(np.radians(10.0)):
        if axis == 2:
            return np.eye(3)
        if axis == 1:  # y-up file: (X, Y, Z) -> (X, -Z, Y)
            return np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        return np.array([[0.0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])
    # Oblique: rotate n onto +z (sign: keep the up-most hemisphere of the file's y/z).
    if n[1] + n[2] < 0:
        n = -n
    z = np.array([0.0, 0.0, 1.0])
    k = np.cross(n, z)
    s, cth = np.linalg.norm(k), float(n @ z)
    k = k / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - cth) * K @ K


def _loop_length(v, loop):
    p = v[loop]
    return float(np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum())


def _identify_openings(v: np.ndarray, faces: np.ndarray, category: str | None, where: str):
    """Classifies the boundary loops; returns (category, dict name -> loop, up vector 2-D)."""
    try:
        loops = boundary_loops(faces)
    except ValueError as e:
        raise GarmentError(f"{where}: not a manifold garment mesh ({e})") from e
    if len(loops) > 4 or (category == "pants" and len(loops) > 3):
        # Holes inside a panel (button holes, mesh defects) are not openings: an opening
        # ends at seams, so keep the loops that touch a seam (fold) vertex.
        seam_vertices = set(_fold_graph(v, faces))
        loops = [lp for lp in loops if seam_vertices.intersection(lp.tolist())]
    n = len(loops)
    want = {3: "pants", 4: "top"}
    if category is not None:
        need = 3 if category == "pants" else 4
        if n != need:
            raise GarmentError(f"{where}: a {category} garment needs {need} openings (boundary "
                               f"loops), this mesh has {n}")
    elif n not in want:
        raise GarmentError(f"{where}: cannot classify the garment: it has {n} openings "
                           "(boundary loops); expected 3 (pants) or 4 (tops)")
    lengths = np.array([_loop_length(v, lp) for lp in loops])
    cent = np.array([v[lp, :2].mean(0) for lp in loops])
    # The left/right openings (cuffs, armholes, leg cuffs) are mirror images: the pair of
    # loops with the most similar lengths.
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    pi, pj = min(pairs, key=lambda ij: abs(lengths[ij[0]] - lengths[ij[1]])
                 / max(lengths[ij[0]], lengths[ij[1]]))
    rest = [k for k in range(n) if k not in (pi, pj)]
    if n == 3:  # pants: up = the leg cuffs' midpoint -> waist
        waist = rest[0]
        up = cent[waist] - 0.5 * (cent[pi] + cent[pj])
        return "pants", {"waist": loops[waist], "cuffs": [loops[pi], loops[pj]]}, up
    # Tops: of the two loops on the symmetry axis the hem is the straight one (loop length
    # ~ twice the distance between its ends); a neckline is curved (ratio >= ~1.2).
    def straightness(k):
        a, b = _loop_ends(v, loops[k])
        return lengths[k] / (2 * np.linalg.norm(v[a, :2] - v[b, :2]) + 1e-30)
    hem_i, neck_i = sorted(rest, key=straightness)
    up = cent[neck_i] - cent[hem_i]
    return "top", {"hem": loops[hem_i], "neck": loops[neck_i],
                   "sides": [loops[pi], loops[pj]]}, up


def _loop_ends(v, loop):
    """The two vertices of an opening loop farthest apart (the opening's seam corners)."""
    p = v[loop, :2]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return int(loop[i]), int(loop[j])


def _fold_graph(v, faces):
    """Seam ('fold') edges: interior edges whose two faces point opposite ways."""
    faces = np.asarray(faces, np.int64)
    nrm = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    nv = len(v)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fid = np.tile(np.arange(len(faces)), 3)
    key = e.min(1) * nv + e.max(1)
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    same = key[1:] == key[:-1]
    i = np.nonzero(same)[0]
    fold = (nrm[fid[i]] * nrm[fid[i + 1]]).sum(1) < -0.3
    k = key[i][fold]
    nbrs: dict[int, list[int]] = {}
    for a, b in zip((k // nv).tolist(), (k % nv).tolist()):
        nbrs.setdefault(a, []).append(b)
        nbrs.setdefault(b, []).append(a)
    return nbrs


def _walk(nbrs, start: int, max_len: int = 100000) -> list[int]:
    """Follows the seam from a corner until it ends or branches."""
    path, prev, cur = [start], None, start
    for _ in range(max_len):
        nxt = [u for u in nbrs.get(cur, []) if u != prev]
        if len(nxt) != 1 or (prev is not None and len(nbrs.get(cur, [])) != 2):
            break
        prev, cur = cur, nxt[0]
        path.append(cur)
    return path


def _farthest_from_chord(v, path) -> int:
    p = v[path, :2]
    a, b = p[0], p[-1]
    d = b - a
    dist = np.abs((p[:, 0] - a[0]) * d[1] - (p[:, 1] - a[1]) * d[0]) / (np.linalg.norm(d) + 1e-30)
    return int(path[int(np.argmax(dist))])


def _sharpest_turn(v, path, window: float = 0.04) -> int:
    """The path vertex where the seam turns most, measured over +-`window` metres."""
    p = v[path, :2]
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if len(p) < 3:
        return int(path[len(path) // 2])
    w = min(window, 0.3 * s[-1])
    idx = np.arange(len(p))
    back = np.clip(np.minimum(np.searchsorted(s, s - w, side="right") - 1, idx - 1), 0, None)
    fwd = np.clip(np.maximum(np.searchsorted(s, s + w), idx + 1), None, len(p) - 1)
    u, t = p - p[back], p[fwd] - p
    cos = (u * t).sum(1) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(t, axis=1), 1e-30)
    turn = np.arccos(np.clip(cos, -1, 1))
    turn[[0, -1]] = -1.0
    return int(path[int(np.argmax(turn))])


def _front_vertex_near(v, loop, target_xy) -> int:
    """The loop vertex nearest `target_xy`, preferring the upper (front) copy."""
    p = v[loop]
    d = np.linalg.norm(p[:, :2] - target_xy, axis=1)
    step = np.median(np.linalg.norm(p[:, :2] - np.roll(p[:, :2], -1, axis=0), axis=1))
    cand = np.nonzero(d <= d.min() + 0.5 * step)[0]
    return int(loop[cand[np.argmax(p[cand, 2] - 1e-3 * d[cand])]])


def infer_keypoints(vertices: np.ndarray, faces: np.ndarray, category: str,
                    openings: dict | None = None) -> dict[str, int]:
    """Geometric keypoints (see the module docstring) of a garment in the mfjax frame."""
    v = np.asarray(vertices, np.float64)
    if openings is None:
        _, openings, _ = _identify_openings(v, faces, category, "mesh")
    nbrs = _fold_graph(v, faces)
    kp: dict[str, int] = {}
    if category == "pants":
        cuffs = sorted(openings["cuffs"], key=lambda lp: v[lp, 0].mean())
        for side, lp in zip(("left", "right"), cuffs):
            a, b = _loop_ends(v, lp)
            inner, outer = (a, b) if abs(v[a, 0]) < abs(v[b, 0]) else (b, a)
            kp[f"{side}_cuff_inner"], kp[f"{side}_cuff_outer"] = inner, outer
        a, b = _loop_ends(v, openings["waist"])
        kp["left_waist"], kp["right_waist"] = (a, b) if v[a, 0] < v[b, 0] else (b, a)
        chain = _walk(nbrs, kp["left_cuff_inner"])
        kp["crotch"] = int(chain[int(np.argmax(v[chain, 1]))])
        return {k: kp[k] for k in KEYPOINTS[category]}

    hem = openings["hem"]
    a, b = _loop_ends(v, hem)
    kp["left_hem"], kp["right_hem"] = (a, b) if v[a, 0] < v[b, 0] else (b, a)
    mid = 0.5 * (v[kp["left_hem"], :2] + v[kp["right_hem"], :2])
    kp["hem_middle"] = _front_vertex_near(v, hem, np.array([mid[0], v[hem, 1].min()]))
    neck = openings["neck"]
    lowest = v[neck, 1].min()
    kp["neck"] = _front_vertex_near(v, neck, np.array([v[neck, 0].mean(), lowest]))
    na, nb_ = _loop_ends(v, neck)
    neck_pts = {"left": na if v[na, 0] < v[nb_, 0] else nb_,
                "right": nb_ if v[na, 0] < v[nb_, 0] else na}
    sides = sorted(openings["sides"], key=lambda lp: v[lp, 0].mean())
    for side, lp in zip(("left", "right"), sides):
        a, b = _loop_ends(v, lp)
        lo, hi = (a, b) if v[a, 1] < v[b, 1] else (b, a)
        if category == "no-sleeve":
            kp[f"{side}_armpit"], kp[f"{side}_shoulder"] = lo, hi
            continue
        kp[f"{side}_sleeve_top"] = hi
        centre = v[lp, :2].mean(0)
        kp[f"{side}_cuff"] = _front_vertex_near(v, lp, centre)
        under = _walk(nbrs, lo)  # cuff's lower corner -> sleeve underside -> side -> hem
        kp[f"{side}_armpit"] = _sharpest_turn(v, under)
        top = _walk(nbrs, hi)  # cuff's upper corner -> sleeve top -> shoulder -> neck point
        if top[-1] != neck_pts[side] and neck_pts[side] in top:
            top = top[:top.index(neck_pts[side]) + 1]
        kp[f"{side}_shoulder"] = _sharpest_turn(v, top)
    return {k: kp[k] for k in KEYPOINTS[category]}


def _classify_top(v, openings) -> str:
    """no-sleeve / short-sleeve / long-sleeve from the side openings.

    Each side opening has an upper and a lower end (its two seam corners). An armhole's
    upper end (the shoulder point) lies closer to the centre line than its lower end (the
    armpit); a cuff, cut across a sleeve that points outwards and down, has its upper end
    farther out than its lower end. Long and short sleeves differ in how far the cuff lies
    from the neck, relative to the garment's height.
    """
    neck, sides = openings["neck"], openings["sides"]
    height = np.ptp(v[:, 1])
    outward = []
    for lp in sides:
        a, b = _loop_ends(v, lp)
        lo, hi = (a, b) if v[a, 1] < v[b, 1] else (b, a)
        outward.append(abs(v[hi, 0]) - abs(v[lo, 0]))
    if np.mean(outward) < 0:
        return "no-sleeve"
    neck_top = v[neck, 1].max()
    reach = np.mean([np.linalg.norm(v[lp, :2].mean(0) - np.array([0.0, neck_top])) for lp in sides])
    return "long-sleeve" if reach / height > 0.85 else "short-sleeve"


def _pick_scale(extent: float, category: str, where: str, rescale) -> float:
    lo, hi = PLAUSIBLE_EXTENT
    if isinstance(rescale, str) and rescale == "typical":
        return TYPICAL_EXTENT[category] / extent
    if rescale is not True and rescale not in ("auto",) and rescale is not False:
        s = float(rescale)
        if not s > 0:
            raise GarmentError(f"{where}: rescale factor must be positive, got {rescale}")
        return s
    if lo <= extent <= hi:
        return 1.0
    if rescale is False:
        raise GarmentError(f"{where}: mesh is too {'small' if extent < lo else 'large'} to be a "
                           f"garment (largest extent {extent:.4g} m, expected {lo}..{hi} m)")
    fits = [s for s in UNIT_FACTORS if lo <= extent * s <= hi]
    if not fits:
        raise GarmentError(f"{where}: mesh is too {'small' if extent < lo else 'large'} to be a "
                           f"garment (largest extent {extent:.4g} in file units; no unit factor "
                           f"of {UNIT_FACTORS} brings it into {lo}..{hi} m)")
    typical = TYPICAL_EXTENT[category]
    return min(fits, key=lambda s: abs(np.log(extent * s / typical)))


def _resize(v, f, resolution: int):
    """Subdivide long edges or decimate so the mesh has about `resolution` vertices."""
    nv = len(v)
    if nv > 1.5 * resolution:
        import fast_simplification

        target = 1.0 - resolution / nv
        v2, f2 = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                              target_reduction=target)
        return np.asarray(v2, np.float64), np.asarray(f2, np.int64)
    if nv < resolution / 1.5:
        import trimesh

        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1).sum()
        h = np.sqrt(area / (0.866 * resolution))
        v2, f2 = trimesh.remesh.subdivide_to_size(v, f, max_edge=1.5 * h, max_iter=12)
        return np.asarray(v2, np.float64), np.asarray(f2, np.int64)
    return v, f


def load_garment(path, category: str | None = None, resolution: int = DEFAULT_RESOLUTION,
                 rescale="auto", remesh: bool = True,
                 z_bottom: float = DEFAULT_Z_BOTTOM) -> Garment:
    """Imports a two-layer garment mesh file as a `Garment` (see the module docstring).

    Args:
      path: an OBJ, PLY or GLB (anything trimesh reads as a triangle mesh).
      category: one of `CATEGORIES`, or None to classify it from its shape.
      resolution: target vertex count after remeshing (subdivide / decimate when the mesh
        has more than 1.5x or fewer than 1/1.5x as many).
      rescale: "auto" (convert implausible sizes by a unit factor), "typical" (scale to
        the category's typical largest extent, `TYPICAL_EXTENT`), False (raise on
        implausible sizes) or a number (multiply coordinates by it).
      remesh: False keeps the mesh's own resolution.
      z_bottom: height of the lowest point above the table (default 1 mm, where the
        procedural garments' back panel lies; 0 puts it on the table).
    Raises:
      GarmentError (a ValueError) naming the problem: no faces, faces that cannot be
      triangulated, NaN/inf coordinates, zero area, too small / too large, not a
      manifold two-layer garment, openings that do not match the category.
    """
    where = os.fspath(path)
    if category is not None and category not in CATEGORIES:
        raise ValueError(f"unknown garment category {category!r}; expected one of {CATEGORIES}")
    if not os.path.isfile(where):
        raise GarmentError(f"{where}: file not found")
    v, f = _read_mesh(where)
    v, f = _clean(v, f, where)
    R = _table_rotation(v)
    v = v @ R.T
    kind, openings, up = _identify_openings(v, f, category, where)
    # Turn in the plane so the neck / waist points to +y.
    ang = np.arctan2(up[0], up[1])  # rotate by +ang about z maps `up` onto +y
    c, s = np.cos(ang), np.sin(ang)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    v = v @ Rz.T
    if category is None:
        category = "pants" if kind == "pants" else _classify_top(v, openings)
    extent = float(np.ptp(v[:, :2], axis=0).max())
    scale = _pick_scale(extent, category, where, rescale)
    v = v * scale
    v[:, 2] -= v[:, 2].min()
    v[:, :2] -= 0.5 * (v[:, :2].min(0) + v[:, :2].max(0))
    nv_in = len(v)
    if remesh:
        v, f = _resize(v, f, resolution)
        if len(v) != nv_in:
            v, f = _clean(v, f, where)
            v[:, 2] -= v[:, 2].min()
            _, openings, _ = _identify_openings(v, f, category, where)
    keypoints = infer_keypoints(v, f, category, openings)
    v[:, 2] += z_bottom
    z = v[:, 2]
    zmid, thick = 0.5 * (z.min() + z.max()), np.ptp(z)
    layer = np.where(z > zmid + 0.25 * thick, 1, np.where(z < zmid - 0.25 * thick, 0, 2))
    params: dict[str, Any] = {
        "source": where, "import_scale": float(scale), "import_rotation": (Rz @ R).tolist(),
        "extent": [float(x) for x in np.ptp(v, axis=0)], "source_vertices": int(nv_in),
    }
    name = os.path.splitext(os.path.basename(where))[0]
    return Garment(vertices=v.astype(np.float32), faces=f.astype(np.int32), keypoints=keypoints,
                   category=category, params=params, layer=layer.astype(np.int8), name=name)
