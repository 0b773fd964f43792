"""Garment parameter distributions and the flat 2-D outline each parameter vector defines.

A garment lying flat is two copies of one planar outline (front and back panel) sewn
along part of the outline (the seams) and open along the rest (the openings). This module
turns a parameter vector into that outline: an ordered, counter-clockwise (seen from +z)
list of `Segment`s, each a dense polyline labelled seam or opening, plus the 2-D positions
of the semantic keypoints (all of them segment end points).

Outline frame: metres, x from the garment's own left (smaller x) to its right, y from the
hem / leg cuffs (bottom) to the neck / waist (top). The outline is symmetric in x and is
built in a frame with the hem near y = 0; `procedural.py` centres it afterwards.

Parameter vector (`PARAM_NAMES`, float32 [P]; entries a category does not use are 0):
  subtype         index into `SUBTYPES[category]`
  body_length     hem to neck point (tops)
  chest_width     flat width at the armpits (tops)
  hem_width       flat width at the hem (tops)
  shoulder_width  distance between the two shoulder points (tops)
  shoulder_drop   how far the shoulder points sit below the neck points (tops)
  neck_width      distance between the two neck points (tops)
  neck_depth      depth of the (front) neckline below the neck points (tops)
  neck_v          0 = round (elliptic) neckline ... 1 = V neckline
  armhole_depth   vertical distance shoulder point -> armpit (tops; derived for sleeves)
  waist_shaping   how far the side seam curves inwards at mid-height (tops)
  hem_curve       how far the hem's middle sits below its corners (tops)
  sleeve_length   along the sleeve's top seam, shoulder point -> cuff (sleeved tops)
  sleeve_angle    sleeve axis below the horizontal, radians (sleeved tops)
  sleeve_width    sleeve width at its root, perpendicular to its axis (sleeved tops)
  cuff_width      flat width of the sleeve opening (sleeved tops)
  waist_width     flat waist width (pants)
  hip_width       flat width at the hips (pants)
  rise            waist to crotch (pants)
  inseam          crotch to the inner leg cuff (pants)
  leg_opening     flat width of a leg opening (pants)
  leg_angle       inseam angle from the vertical, radians (pants)
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

PARAM_NAMES = (
    "subtype", "body_length", "chest_width", "hem_width", "shoulder_width",
    "shoulder_drop", "neck_width", "neck_depth", "neck_v", "armhole_depth",
    "waist_shaping", "hem_curve", "sleeve_length", "sleeve_angle", "sleeve_width",
    "cuff_width", "waist_width", "hip_width", "rise", "inseam", "leg_opening",
    "leg_angle",
)
P_INDEX = {name: i for i, name in enumerate(PARAM_NAMES)}
NUM_PARAMS = len(PARAM_NAMES)

SUBTYPES = {
    "no-sleeve": ("tank-top", "vest", "sleeveless-dress"),
    "short-sleeve": ("t-shirt", "short-sleeve-dress"),
    "long-sleeve": ("shirt", "sweater"),
    "pants": ("shorts", "trousers"),
}
SUBTYPE_PROBS = {
    "no-sleeve": (0.4, 0.3, 0.3),
    "short-sleeve": (0.65, 0.35),
    "long-sleeve": (0.5, 0.5),
    "pants": (0.45, 0.55),
}

_DEG = np.pi / 180.0
# Uniform ranges per subtype. hem_width and shoulder_width are drawn as fractions of
# chest_width, hip_width as a fraction of waist_width (see _RELATIVE).
_RANGES = {
    "tank-top": dict(
        body_length=(0.56, 0.72), chest_width=(0.40, 0.54), hem_width=(0.95, 1.12),
        shoulder_width=(0.56, 0.72), shoulder_drop=(0.01, 0.04), neck_width=(0.15, 0.21),
        neck_depth=(0.08, 0.18), neck_v=(0.0, 0.3), armhole_depth=(0.20, 0.28),
        waist_shaping=(0.0, 0.02), hem_curve=(0.0, 0.02)),
    "vest": dict(
        body_length=(0.52, 0.66), chest_width=(0.44, 0.58), hem_width=(0.92, 1.02),
        shoulder_width=(0.68, 0.82), shoulder_drop=(0.02, 0.05), neck_width=(0.16, 0.22),
        neck_depth=(0.12, 0.25), neck_v=(0.6, 1.0), armhole_depth=(0.18, 0.26),
        waist_shaping=(0.0, 0.01), hem_curve=(0.0, 0.01)),
    "sleeveless-dress": dict(
        body_length=(0.85, 1.15), chest_width=(0.38, 0.50), hem_width=(1.2, 1.7),
        shoulder_width=(0.60, 0.76), shoulder_drop=(0.01, 0.04), neck_width=(0.15, 0.21),
        neck_depth=(0.07, 0.16), neck_v=(0.0, 0.5), armhole_depth=(0.18, 0.25),
        waist_shaping=(0.01, 0.04), hem_curve=(0.0, 0.05)),
    "t-shirt": dict(
        body_length=(0.62, 0.80), chest_width=(0.44, 0.60), hem_width=(0.95, 1.05),
        shoulder_width=(0.88, 1.0), shoulder_drop=(0.02, 0.045), neck_width=(0.16, 0.22),
        neck_depth=(0.06, 0.12), neck_v=(0.0, 0.4), waist_shaping=(0.0, 0.01),
        hem_curve=(0.0, 0.02), sleeve_length=(0.16, 0.28), sleeve_angle=(10 * _DEG, 35 * _DEG),
        sleeve_width=(0.17, 0.24), cuff_width=(0.13, 0.20)),
    "short-sleeve-dress": dict(
        body_length=(0.85, 1.10), chest_width=(0.40, 0.52), hem_width=(1.15, 1.6),
        shoulder_width=(0.85, 0.98), shoulder_drop=(0.02, 0.045), neck_width=(0.15, 0.21),
        neck_depth=(0.06, 0.14), neck_v=(0.0, 0.5), waist_shaping=(0.01, 0.04),
        hem_curve=(0.0, 0.05), sleeve_length=(0.10, 0.22), sleeve_angle=(15 * _DEG, 40 * _DEG),
        sleeve_width=(0.15, 0.21), cuff_width=(0.12, 0.18)),
    "shirt": dict(
        body_length=(0.70, 0.84), chest_width=(0.48, 0.62), hem_width=(0.95, 1.02),
        shoulder_width=(0.88, 1.0), shoulder_drop=(0.02, 0.045), neck_width=(0.14, 0.19),
        neck_depth=(0.04, 0.09), neck_v=(0.0, 0.2), waist_shaping=(0.0, 0.01),
        hem_curve=(0.0, 0.03), sleeve_length=(0.55, 0.68), sleeve_angle=(30 * _DEG, 55 * _DEG),
        sleeve_width=(0.15, 0.20), cuff_width=(0.09, 0.13)),
    "sweater": dict(
        body_length=(0.60, 0.72), chest_width=(0.48, 0.62), hem_width=(0.88, 0.98),
        shoulder_width=(0.88, 1.0), shoulder_drop=(0.02, 0.045), neck_width=(0.15, 0.20),
        neck_depth=(0.06, 0.12), neck_v=(0.0, 0.3), waist_shaping=(0.0, 0.01),
        hem_curve=(0.0, 0.01), sleeve_length=(0.52, 0.64), sleeve_angle=(30 * _DEG, 55 * _DEG),
        sleeve_width=(0.15, 0.21), cuff_width=(0.08, 0.12)),
    "shorts": dict(
        waist_width=(0.34, 0.46), hip_width=(1.05, 1.2), rise=(0.24, 0.32),
        inseam=(0.10, 0.24), leg_opening=(0.22, 0.30), leg_angle=(15 * _DEG, 35 * _DEG)),
    "trousers": dict(
        waist_width=(0.32, 0.44), hip_width=(1.05, 1.18), rise=(0.22, 0.30),
        inseam=(0.66, 0.84), leg_opening=(0.16, 0.26), leg_angle=(4 * _DEG, 10 * _DEG)),
}
_RELATIVE = {"hem_width": "chest_width", "shoulder_width": "chest_width",
             "hip_width": "waist_width"}


class OutlineError(ValueError):
    """A parameter vector whose outline is not a valid garment (self-intersecting etc.)."""


@dataclasses.dataclass
class Segment:
    """One labelled piece of the outline.

    Attributes:
      name: e.g. "right_side", "neck_left", "left_cuff_lo".
      seam: True where front and back panels are sewn together, False for an opening.
      opening: the opening this piece belongs to ("neck", "hem", "left_cuff", ...), or "".
      points: float64 [k, 2], k >= 2, the dense polyline from its start to its end.
    """

    name: str
    seam: bool
    opening: str
    points: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclasses.dataclass
class Outline:
    """A garment outline: CCW segments (each ends where the next starts) and keypoints."""

    segments: list[Segment]
    keypoints: dict[str, np.ndarray]  # name -> float64 [2]
    openings: tuple[str, ...]

    def polygon(self) -> np.ndarray:
        """float64 [M, 2]: the dense closed polygon (last point not repeated)."""
        return np.concatenate([s.points[:-1] for s in self.segments], axis=0)

    def area(self) -> float:
        p = self.polygon()
        x, y = p[:, 0], p[:, 1]
        return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def subtype_probabilities(category: str, weights: dict[str, float] | None = None) -> tuple:
    """The probability of each of `SUBTYPES[category]`: `SUBTYPE_PROBS` unless `weights`
    (subtype name -> weight >= 0; subtypes left out weigh 0) is given, normalised."""
    if category not in SUBTYPES:
        raise ValueError(f"unknown garment category {category!r}; expected one of {tuple(SUBTYPES)}")
    if weights is None:
        return tuple(SUBTYPE_PROBS[category])
    subtypes = SUBTYPES[category]
    unknown = sorted(set(weights) - set(subtypes))
    if unknown:
        raise ValueError(f"unknown {category} subtype(s) {unknown}; expected some of {subtypes}")
    w = np.array([float(weights.get(st, 0.0)) for st in subtypes])
    if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"{category} subtype weights must be finite, >= 0 and not all 0; "
                         f"got {dict(weights)}")
    return tuple(float(x) for x in w / w.sum())


def sample_params(rng: np.random.Generator, category: str, n: int,
                  subtype_weights: dict[str, float] | None = None) -> np.ndarray:
    """Samples `n` valid parameter vectors of `category`, float64 [n, NUM_PARAMS].

    Rejection sampling: a draw whose outline fails `check_outline` is redrawn, so every
    returned vector builds a simple (non-self-intersecting) outline. `subtype_weights`
    (see `subtype_probabilities`) replaces the category's subtype mix.
    """
    probs = subtype_probabilities(category, subtype_weights)
    out = np.zeros((n, NUM_PARAMS))
    subtypes = SUBTYPES[category]
    for i in range(n):
        for _attempt in range(100):
            st = int(rng.choice(len(subtypes), p=probs))
            ranges = _RANGES[subtypes[st]]
            vec = np.zeros(NUM_PARAMS)
            vec[0] = st
            for name, (lo, hi) in ranges.items():
                vec[P_INDEX[name]] = rng.uniform(lo, hi)
            for name, base in _RELATIVE.items():
                if name in ranges:
                    vec[P_INDEX[name]] *= vec[P_INDEX[base]]
            try:
                outline = build_outline(category, vec)
                check_outline(outline)
            except OutlineError:
                continue
            out[i] = vec
            break
        else:  # pragma: no cover - the ranges above make this practically impossible
            raise RuntimeError(f"could not sample a valid {category} outline in 100 tries")
    return out


def _line(a, b) -> np.ndarray:
    return np.stack([np.asarray(a, float), np.asarray(b, float)])


def _mirror_half(right: list[Segment]) -> list[Segment]:
    """Mirror a right-half path (bottom centre -> top centre) into the left half."""
    left = []
    for s in reversed(right):
        pts = s.points[::-1].copy()
        pts[:, 0] *= -1.0
        left.append(Segment(s.name.replace("right", "left"), s.seam,
                            s.opening.replace("right", "left"), pts))
    return right + left


def _mirror_keypoints(kp: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = dict(kp)
    for name, p in kp.items():
        if name.startswith("right_"):
            out["left_" + name[len("right_"):]] = np.array([-p[0], p[1]])
    return out


def build_outline(category: str, vec: np.ndarray) -> Outline:
    """The outline of one parameter vector (see the module docstring)."""
    g = {name: float(vec[i]) for i, name in enumerate(PARAM_NAMES)}
    if category == "pants":
        return _pants_outline(g)
    if category in ("no-sleeve", "short-sleeve", "long-sleeve"):
        return _top_outline(category, g)
    raise ValueError(f"unknown garment category {category!r}")


def _top_outline(category: str, g: dict) -> Outline:
    L, W, Wh = g["body_length"], g["chest_width"], g["hem_width"]
    sw, drop, nw, nd = g["shoulder_width"], g["shoulder_drop"], g["neck_width"], g["neck_depth"]
    hem_curve = g["hem_curve"]
    if (sw - nw) / 2 < 0.03:
        raise OutlineError("shoulder seam shorter than 3 cm")
    neck_pt = np.array([nw / 2, L])
    shoulder = np.array([sw / 2, L - drop])
    sleeved = category != "no-sleeve"
    if sleeved:
        a = g["sleeve_angle"]
        d = np.array([np.cos(a), -np.sin(a)])          # sleeve axis, outwards
        nrm = np.array([-np.sin(a), -np.cos(a)])       # perpendicular, downwards
        dx = W / 2 - shoulder[0]
        # Armpit on the side line x = W/2, `sleeve_width` below the sleeve's top seam.
        armpit_y = shoulder[1] - (g["sleeve_width"] + np.sin(a) * dx) / np.cos(a)
        g["armhole_depth"] = shoulder[1] - armpit_y
    else:
        armpit_y = shoulder[1] - g["armhole_depth"]
    armpit = np.array([W / 2, armpit_y])
    hem_corner = np.array([Wh / 2, 0.0])
    hem_mid = np.array([0.0, -hem_curve])

    segs: list[Segment] = []
    # Hem, right half: a gentle curve whose middle sits `hem_curve` below its corners.
    t = np.linspace(0.0, 1.0, 24)
    hem = np.stack([t * Wh / 2, -hem_curve * (1.0 - t ** 2)], axis=1)
    segs.append(Segment("hem_right", False, "hem", hem))
    # Side seam, with optional waist shaping (inward bulge at mid-height).
    t = np.linspace(0.0, 1.0, 32)
    side = hem_corner[None] + t[:, None] * (armpit - hem_corner)[None]
    side[:, 0] -= g["waist_shaping"] * np.sin(np.pi * t)
    segs.append(Segment("right_side", True, "", side))
    kp = {"hem_middle": hem_mid, "right_hem": hem_corner, "right_armpit": armpit,
          "right_shoulder": shoulder}
    if sleeved:
        cuff_top = shoulder + g["sleeve_length"] * d
        cuff_bot = cuff_top + g["cuff_width"] * nrm
        cuff_mid = 0.5 * (cuff_top + cuff_bot)
        underside = np.linalg.norm(cuff_bot - armpit)
        if underside < max(0.04, 0.3 * g["sleeve_length"]) or g["cuff_width"] > g["sleeve_width"]:
            raise OutlineError("sleeve underside too short (armpit next to the cuff)")
        segs.append(Segment("right_underside", True, "", _line(armpit, cuff_bot)))
        segs.append(Segment("right_cuff_lo", False, "right_cuff", _line(cuff_bot, cuff_mid)))
        segs.append(Segment("right_cuff_hi", False, "right_cuff", _line(cuff_mid, cuff_top)))
        segs.append(Segment("right_sleeve_top", True, "", _line(cuff_top, shoulder)))
        kp.update(right_cuff=cuff_mid, right_sleeve_top=cuff_top)
        openings = ("hem", "neck", "left_cuff", "right_cuff")
    else:
        # Armhole: a quarter ellipse around the corner (W/2, shoulder_y).
        t = np.linspace(0.0, np.pi / 2, 40)
        rx, ry = armpit[0] - shoulder[0], shoulder[1] - armpit[1]
        arm = np.stack([armpit[0] - rx * np.sin(t), shoulder[1] - ry * np.cos(t)], axis=1)
        segs.append(Segment("right_armhole", False, "right_armhole", arm))
        openings = ("hem", "neck", "left_armhole", "right_armhole")
    segs.append(Segment("right_shoulder_seam", True, "", _line(shoulder, neck_pt)))
    # Neckline, right half: a cubic Bezier that leaves the neck point at right angles to
    # the shoulder seam (as sewn necklines do) and reaches the centre horizontally (round)
    # or along the straight line to the centre (V), blended by `neck_v`.
    centre = np.array([0.0, L - nd])
    seam_dir = (neck_pt - shoulder) / np.linalg.norm(neck_pt - shoulder)
    start_dir = np.array([-seam_dir[1], seam_dir[0]])  # seam direction turned left (CCW)
    if start_dir[1] > 0:
        start_dir = -start_dir
    chord = centre - neck_pt
    end_dir_round = np.array([-1.0, 0.0])
    end_dir_vee = chord / np.linalg.norm(chord)
    v = g["neck_v"]
    end_dir = (1 - v) * end_dir_round + v * end_dir_vee
    end_dir /= np.linalg.norm(end_dir)
    k = 0.45 * np.linalg.norm(chord)
    c0, c1, c2, c3 = neck_pt, neck_pt + k * start_dir, centre - k * end_dir, centre
    t = np.linspace(0.0, 1.0, 40)[:, None]
    neck = ((1 - t) ** 3 * c0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t ** 2 * c2
            + t ** 3 * c3)
    segs.append(Segment("neck_right", False, "neck", neck))
    kp["neck"] = np.array([0.0, L - nd])
    return Outline(_mirror_half(segs), _mirror_keypoints(kp), openings)


def _pants_outline(g: dict) -> Outline:
    Ww, H, R = g["waist_width"], g["hip_width"], g["rise"]
    phi = g["leg_angle"]
    top = R + g["inseam"] * np.cos(phi)
    crotch = np.array([0.0, top - R])
    inner = crotch + g["inseam"] * np.array([np.sin(phi), -np.cos(phi)])
    psi = 0.35 * phi  # the cuff is roughly perpendicular to the (outward-leaning) leg axis
    outer = inner + g["leg_opening"] * np.array([np.cos(psi), np.sin(psi)])
    hip = np.array([H / 2, top - 0.65 * R])
    waist = np.array([Ww / 2, top])
    segs = [Segment("right_inseam", True, "", _line(crotch, inner)),
            Segment("right_cuff", False, "right_cuff", _line(inner, outer))]
    t = np.linspace(0.0, 1.0, 32)
    hip_curve = np.stack([Ww / 2 + (H / 2 - Ww / 2) * np.sin(np.pi / 2 * t),
                          top - 0.65 * R * t], axis=1)[::-1]
    outseam = np.concatenate([_line(outer, hip)[:1], hip_curve], axis=0)
    segs.append(Segment("right_outseam", True, "", outseam))
    segs.append(Segment("waist_right", False, "waist", _line(waist, [0.0, top])))
    kp = {"right_cuff_inner": inner, "right_cuff_outer": outer, "right_waist": waist,
          "crotch": crotch}
    return Outline(_mirror_half(segs), _mirror_keypoints(kp), ("waist", "left_cuff", "right_cuff"))


def _segments_intersect(p1, p2, q1, q2) -> np.ndarray:
    """Proper intersection of segment arrays p1p2 [A,2] and q1q2 [B,2] -> bool [A, B]."""
    def orient(a, b, c):
        return ((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))
    # Bounding-box prefilter, then the orientation test on the few candidate pairs.
    lo_p, hi_p = np.minimum(p1, p2), np.maximum(p1, p2)
    lo_q, hi_q = np.minimum(q1, q2), np.maximum(q1, q2)
    cand = ((lo_p[:, None, 0] <= hi_q[None, :, 0]) & (lo_q[None, :, 0] <= hi_p[:, None, 0])
            & (lo_p[:, None, 1] <= hi_q[None, :, 1]) & (lo_q[None, :, 1] <= hi_p[:, None, 1]))
    i, j = np.nonzero(cand)
    P1, P2, Q1, Q2 = p1[i], p2[i], q1[j], q2[j]
    d1, d2 = orient(P1, P2, Q1), orient(P1, P2, Q2)
    d3, d4 = orient(Q1, Q2, P1), orient(Q1, Q2, P2)
    out = np.zeros(cand.shape, bool)
    out[i, j] = (d1 * d2 < 0) & (d3 * d4 < 0)
    return out


def check_outline(outline: Outline, min_gap: float = 0.01, min_angle_deg: float = 6.0) -> None:
    """Raises `OutlineError` unless the outline is a simple CCW polygon without needles.

    Checks: positive (CCW) area; no two non-adjacent edges intersect; every corner's
    interior angle and every exterior wedge (e.g. between a sleeve and the body) is at least
    `min_angle_deg`; non-adjacent parts of the outline stay `min_gap` apart.
    """
    poly = outline.polygon()
    if outline.area() <= 0:
        raise OutlineError("outline is not counter-clockwise / has no area")
    a, b = poly, np.roll(poly, -1, axis=0)
    m = len(poly)
    hit = _segments_intersect(a, b, a, b)
    idx = np.arange(m)
    near = np.abs(idx[:, None] - idx[None]) % (m - 1) <= 1
    near |= (np.abs(idx[:, None] - idx[None]) >= m - 1)
    if np.any(hit & ~near):
        raise OutlineError("outline self-intersects")
    # Angles at the segment joints (the only places with corners).
    joints = np.array([s.points[0] for s in outline.segments])
    prev = np.array([s.points[-2] for s in outline.segments[-1:] + outline.segments[:-1]])
    nxt = np.array([s.points[1] for s in outline.segments])
    u, v = prev - joints, nxt - joints
    ang = np.arctan2(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0], (u * v).sum(1))
    interior = np.mod(ang, 2 * np.pi)  # CCW polygon: angle from next to prev, inside
    interior = 2 * np.pi - interior
    lo = min_angle_deg * np.pi / 180
    if np.any(interior < lo) or np.any(interior > 2 * np.pi - lo):
        raise OutlineError("outline has a needle-sharp corner or wedge")
    # Clearance between points of the outline that are far apart along it.
    seg_len = np.linalg.norm(b - a, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    total = seg_len.sum()
    pairs = cKDTree(poly).query_pairs(min_gap, output_type="ndarray")
    if len(pairs):
        along = np.abs(s[pairs[:, 0]] - s[pairs[:, 1]])
        if np.any(np.minimum(along, total - along) > 0.3):
            raise OutlineError("two parts of the outline come closer than min_gap")
