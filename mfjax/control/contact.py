"""From per-point contact predictions to one or two grasps: NMS, grouping, region masks.

MetaFold runs the contact model with 160 latent samples, takes the heatmap peaks of each
sample and keeps the contacts that most samples agree on. The steps, all with static
shapes so that the whole selection is one jit-compiled function:

1. `nms`: per sample, the top 10 % of the heatmap (inside the region mask); a point
   survives if no higher-ranked top point lies within `nms_radius` (normalised units)
   and at least `nms_min_neighbors` other top points do (isolated spikes are noise).
   The best `num_grippers` survivors of each sample become candidates (masks mark
   empty slots).
2. `greedy_group`: candidates in order (sample 0 first, best peak first) join the first
   group whose seed lies within `group_position_threshold` in position and
   `group_direction_threshold` in direction (Euclidean distance of unit vectors);
   otherwise they start a new group (MetaFold's thresholds 0.5 and 1.0).
   A group takes at most one candidate of each sample (`one_vote_per_sample`, the
   default; candidates then join the nearest compatible seed): otherwise the two peaks
   of one sample merge whenever they lie within the position threshold (about 17 cm
   on a T-shirt, e.g. the two corners of a bottom edge), and the second contact is lost.
3. `pick_groups`: the largest group, and for a two-gripper stage the largest other group
   whose mean lies farther than `min_separation` from the first. As in the paper, the
   output contact is the member nearest the group mean, with that member's direction;
   the group size is the confidence.

With `SelectionConfig.primary_min_motion` (`select_moving`), a selection none of whose
contacts the plan moves at least that fraction of its most-moving point is redone in two
passes: the first contact among those points, the second elsewhere.

Region masks (`lower_half_mask`, `keep_grasp_mask`) restrict where contacts may be
chosen, and `select_without_model` is the paper's "w/o MF" ablation: random points
among those that move most in P' - P, grouped the same way.

Positions given to these functions are in world units (metres); the thresholds are in
the normalised frame of `geometry.normalize_cloud` (centroid at 0, largest radius 1),
as in MetaFold.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mfjax import geometry
from mfjax.models import contact_cvae
from mfjax.models.contact_cvae import ContactConfig

MAX_GRIPPERS = 2


@dataclasses.dataclass(frozen=True)
class SelectionConfig:
    """Static settings of the contact selection (hashable: pass as a static argument).

    Distances are in normalised units (cloud centred on its centroid, largest radius 1).
    """

    top_fraction: float = 0.1        # heatmap points considered per sample
    nms_radius: float = 0.167        # local-maximum radius
    nms_min_neighbors: int = 10      # top points required within nms_radius
    group_position_threshold: float = 0.5
    group_direction_threshold: float = 1.0   # |d_i - d_j| of unit vectors (1.0 = 60°)
    # Between the two contacts' group means in a two-gripper stage. 0.3 before session 4;
    # with one vote per sample the two contacts come from distinct NMS peaks of the
    # samples (a sample's peaks lie > nms_radius apart), and 0.3 (about 10 cm) dropped
    # the second corner of narrow bottom edges (held-out tuning split: start-0 hits
    # 91.1 % -> 92.0 %).
    min_separation: float = 0.167
    keep_radius: float = 0.2         # later steps of a stage: stay near the first grasp
    motion_fraction: float = 0.1     # "w/o MF": sample among this most-moving fraction
    # A group takes at most one candidate of each latent sample. Without it, the two
    # peaks of one sample (two grippers) fall into one group whenever they lie within
    # group_position_threshold (0.5, about 17 cm on a T-shirt), e.g. the two corners of
    # a bottom edge: one contact then sits between them and the other is lost.
    one_vote_per_sample: bool = True
    # Contacts only among points whose planned motion |P' - P| is at least this fraction
    # of the largest in the region (0: off). A gripper moves its point along the plan, so
    # a grasp on cloth the plan barely moves (a shoulder on the fold line of a side fold)
    # folds little however confident the heatmap is.
    min_motion_fraction: float = 0.0
    # At least one contact must be a point the plan moves at least this fraction of the
    # most (0: off; otherwise `select_moving` re-selects when none is): a stage's main grasp is
    # where the plan moves the cloth (the cuff of a sleeve fold, not the shoulder on its
    # fold line), while the other may move less (a sleeve fold's hem corner moves a fifth
    # to a third of what the cuff does, so one gate for both would drop it).
    primary_min_motion: float = 0.0

    @classmethod
    def for_points(cls, num_points: int, **overrides) -> "SelectionConfig":
        """The default selection for clouds of `num_points` points: MetaFold's NMS support
        of 10 top points is for 2048-point clouds, so it scales with the cloud.
        `overrides`: other fields."""
        return cls(**{"nms_min_neighbors": max(1, round(10 * num_points / 2048)), **overrides})

    def __post_init__(self):
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"SelectionConfig.top_fraction must be in (0, 1], got {self.top_fraction}")
        if not 0.0 < self.motion_fraction <= 1.0:
            raise ValueError(
                f"SelectionConfig.motion_fraction must be in (0, 1], got {self.motion_fraction}")
        for name in ("nms_radius", "group_position_threshold", "group_direction_threshold",
                     "keep_radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SelectionConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("min_motion_fraction", "primary_min_motion"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"SelectionConfig.{name} must be in [0, 1), got "
                                 f"{getattr(self, name)}")
        if self.nms_min_neighbors < 0 or self.min_separation < 0:
            raise ValueError("SelectionConfig.nms_min_neighbors and min_separation must be >= 0")


@struct.dataclass
class Contacts:
    """The chosen grasps of one call (slot g drives gripper g).

    Attributes:
      position: float32 [2, 3], world units; the cloud point chosen as the contact.
      direction: float32 [2, 3], unit motion direction (zero in invalid slots).
      vertex_index: int32 [2], index into the input cloud (-1 in invalid slots).
      confidence: int32 [2], the size of the contact's group (0 in invalid slots).
      valid: bool [2]; slot 1 is invalid for a one-gripper stage, and any slot is invalid
        when no candidate survived.
      group_mean: float32 [2, 3], world units; the mean of the group's members.
    """

    position: jax.Array
    direction: jax.Array
    vertex_index: jax.Array
    confidence: jax.Array
    valid: jax.Array
    group_mean: jax.Array


def no_contacts(dtype=jnp.float32) -> Contacts:
    """Contacts of two slots, all zero (not valid): the value where no selection runs."""
    zeros = jnp.zeros((2, 3), dtype)
    return Contacts(position=zeros, direction=zeros, vertex_index=jnp.zeros(2, jnp.int32),
                    confidence=jnp.zeros(2, jnp.int32), valid=jnp.zeros(2, bool),
                    group_mean=zeros)


def _num_top(num_points: int, fraction: float) -> int:
    return max(1, min(num_points, int(math.ceil(fraction * num_points))))


def nms(points: jax.Array, heat: jax.Array, mask: jax.Array, config: SelectionConfig,
        capacity: int) -> tuple[jax.Array, jax.Array]:
    """Heatmap peaks of one sample.

    Args:
      points: float [N, 3], normalised units.
      heat: float [N], the predicted contact heatmap.
      mask: bool [N], points allowed as contacts.
      config: thresholds (`top_fraction`, `nms_radius`, `nms_min_neighbors`).
      capacity: static number of peaks returned.

    Returns:
      (indices int32 [capacity] into the cloud, highest heat first, -1 where empty;
       valid bool [capacity]).
    """
    n = points.shape[0]
    k = _num_top(n, config.top_fraction)
    score = jnp.where(mask, heat, -jnp.inf)
    top_val, top_idx = geometry.top_k(score, k)  # descending; ties: lower index first
    top_ok = jnp.isfinite(top_val)
    # Masked-out slots (fewer allowed points than k) go far away, each its own place, so
    # they are nobody's neighbour.
    far = 1e4 * (1.0 + jnp.arange(k, dtype=points.dtype))[:, None]
    p = jnp.where(top_ok[:, None], points[top_idx], far)
    # Sorted descending, so an earlier neighbour has at least this heat: a point is the
    # local maximum when no earlier top point is near it (ties go to the earlier one).
    count, n_earlier = _neighbour_counts(p, config.nms_radius,
                                         loop=jax.default_backend() == "cpu")
    is_max = n_earlier == 0
    keep = top_ok & is_max & (count >= config.nms_min_neighbors)
    cap = min(capacity, k)
    # The first `cap` kept entries in rank order (cap is 1 or 2: a cumulative count and
    # one argmax per slot, cheaper than a TopK that XLA turns into a sort under vmap).
    order = jnp.cumsum(keep)
    slots = jnp.arange(1, cap + 1)
    hit = keep[None, :] & (order[None, :] == slots[:, None])  # [cap, k]
    ok = jnp.any(hit, axis=1)
    sel = jnp.argmax(hit, axis=1)
    idx = jnp.where(ok, top_idx[sel], -1).astype(jnp.int32)
    if cap < capacity:
        pad = capacity - cap
        idx = jnp.concatenate([idx, jnp.full((pad,), -1, jnp.int32)])
        ok = jnp.concatenate([ok, jnp.zeros((pad,), bool)])
    return idx, ok


def _neighbour_counts(p: jax.Array, radius: float, loop: bool) -> tuple[jax.Array, jax.Array]:
    """For k ranked points p [k, 3]: (other points within `radius` of each, float [k];
    earlier-ranked points within `radius`, float [k]). Two equal ways (tested):

    loop=True (the CPU's): one point j at a time into [k] counters, difference-form
    distances on x, y, z as separate arrays; under the ensemble's vmap the body works on
    [S, k] arrays that stay in cache instead of [S, k, k] distance and weight tensors
    (2-core CPU, S = 160, k = 205: NMS 20.5 -> 13.2 ms of CPU time).
    loop=False: one [k, k] matrix (a single fused pass on accelerators).
    """
    k = p.shape[0]
    r2 = radius ** 2
    if loop:
        rank = jnp.arange(k)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]

        def add(j, carry):
            cnt, earlier = carry
            near = (x - x[j]) ** 2 + (y - y[j]) ** 2 + (z - z[j]) ** 2 <= r2
            return cnt + near, earlier + (near & (rank > j))

        zero = jnp.zeros((k,), jnp.int32)
        count, n_earlier = jax.lax.fori_loop(0, k, add, (zero, zero), unroll=8)
        return (count - 1).astype(jnp.float32), n_earlier.astype(jnp.float32)
    near = geometry.pairwise_sq_dists(p, p) <= r2
    if k < 4096:
        # One weighted sum gives both numbers: sum_j near_ij * (1 + (k+1) [j < i]) =
        # (neighbours incl. itself) + (k+1) * (earlier neighbours); exact in float32 for
        # k < 4096. (Measured: 4x faster on the CPU than two boolean reductions.)
        w = 1.0 + (k + 1.0) * jnp.tril(jnp.ones((k, k), jnp.float32), -1)
        tot = jnp.sum(jnp.where(near, w, 0.0), axis=1)
        n_earlier = jnp.floor(tot / (k + 1.0))
        return tot - (k + 1.0) * n_earlier - 1.0, n_earlier
    count = jnp.sum(near, axis=1) - 1.0
    return count, jnp.sum(near & jnp.tril(jnp.ones((k, k), bool), -1), axis=1).astype(jnp.float32)


def _parallel_greedy() -> bool:
    """Whether `greedy_group` solves its recursion by parallel sweeps (accelerators) or
    by the sequential loop (the CPU, where a loop trip costs nothing extra)."""
    return geometry.sequential_unroll() > 1


def _fixed_point(update, init: jax.Array, m: int) -> jax.Array:
    """The solution of a triangular recursion x_i = F_i(x_0..x_{i-1}) over m entries, by
    sweeps x <- update(x) that evaluate every F_i at once, until nothing changes.

    Exact, not approximate: after t sweeps the first t entries are final whatever the
    start, so m + 1 sweeps always suffice (the cap), and a sweep that changes nothing
    has met every equation, whose only solution is the sequential one. The sweeps needed
    are the depth of the dependency chain plus one, a handful for the ensemble's
    clustered candidates, where the sequential loop runs m trips of several small kernels
    each (an H100 trace of the 160-sample ensemble, session 26: NMS and the groupings
    took about 4 of its 7 ms). `update` maps an [m] array to one of the same shape."""
    def cond(carry):
        _, changed, sweeps = carry
        return changed & (sweeps <= m)

    def body(carry):
        x, _, sweeps = carry
        new = update(x)
        return new, jnp.any(new != x), sweeps + 1

    x, _, _ = jax.lax.while_loop(cond, body, (init, jnp.array(True), jnp.int32(0)))
    return x


def greedy_group(positions: jax.Array, directions: jax.Array, valid: jax.Array,
                 position_threshold: float, direction_threshold: float,
                 sample_id: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Greedy grouping of (position, direction) entries in their given order.

    Entry i joins the first existing group whose seed j (an earlier entry) has
    |p_i - p_j| <= position_threshold and |d_i - d_j| <= direction_threshold; with
    none it seeds a new group. Invalid entries belong to no group.

    With `sample_id`, a group takes at most one entry of each sample (one vote per
    sample and group): entry i skips groups that already hold an earlier entry of its
    sample, and joins the compatible group whose seed is nearest in position (not the
    first: with two peaks per sample within the threshold of each other, "first" would
    send whichever peak ranks first in a sample to the older group and mix the two).

    Args:
      positions: float [M, 3].
      directions: float [M, 3].
      valid: bool [M].
      position_threshold, direction_threshold: static floats.
      sample_id: optional int [M], the latent sample each entry comes from.

    Returns:
      (label int32 [M]: the seed index of each entry's group, M for invalid entries;
       size int32 [M]: the number of members of the group seeded at j, 0 if j is no seed).
    """
    m = positions.shape[0]
    d2 = geometry.pairwise_sq_dists(positions, positions)
    compat = ((d2 <= position_threshold ** 2)
              & (geometry.pairwise_sq_dists(directions, directions) <= direction_threshold ** 2)
              & valid[:, None] & valid[None, :])
    order = jnp.arange(m)
    earlier = order[None, :] < order[:, None]                  # [i, j]: j < i
    if sample_id is None:
        def seeds(is_seed):
            """Entry i seeds a group unless an earlier seed is compatible with it."""
            return valid & ~jnp.any(compat & is_seed[None, :] & earlier, axis=1)

        if _parallel_greedy():
            is_seed = _fixed_point(seeds, valid, m)
        else:
            def body(i, is_seed):
                joins = jnp.any(compat[i] & is_seed & (order < i))
                return is_seed.at[i].set(valid[i] & ~joins)

            is_seed = jax.lax.fori_loop(0, m, body, jnp.zeros((m,), bool))
        # The first compatible seed; for a seed that is itself (no earlier one is
        # compatible).
        cand = compat & is_seed[None, :] & (order[None, :] <= order[:, None])
        label = jnp.where(valid & jnp.any(cand, axis=1), jnp.argmax(cand, axis=1), m)
    else:
        same_earlier = (sample_id[:, None] == sample_id[None, :]) & earlier

        def labels(label):
            """Every entry's group given the others' (the loop body below, for all i)."""
            # closed[i, g]: group g holds an earlier entry of i's sample (a product of
            # 0/1 matrices: exact counts at any matmul precision).
            member = (label[:, None] == order[None, :]).astype(jnp.float32)   # [e, g]
            closed = (same_earlier.astype(jnp.float32) @ member) > 0.5
            cand = compat & (label == order)[None, :] & earlier & ~closed
            li = jnp.where(jnp.any(cand, axis=1),
                           jnp.argmin(jnp.where(cand, d2, jnp.inf), axis=1), order)
            return jnp.where(valid, li, m)

        if _parallel_greedy():
            label = _fixed_point(labels, jnp.full((m,), m, jnp.int32), m)
        else:
            def body(i, label):
                # Groups already holding an earlier entry of this sample are closed to i.
                same = (sample_id == sample_id[i]) & (order < i)
                closed = jnp.zeros((m + 1,), bool).at[jnp.where(same, label, m)].set(True)[:m]
                cand = compat[i] & (label == order) & (order < i) & ~closed
                li = jnp.where(jnp.any(cand), jnp.argmin(jnp.where(cand, d2[i], jnp.inf)), i)
                return label.at[i].set(jnp.where(valid[i], li, m))

            label = jax.lax.fori_loop(0, m, body, jnp.full((m,), m, jnp.int32))
    label = label.astype(jnp.int32)
    size = jax.ops.segment_sum(valid.astype(jnp.int32), label, num_segments=m + 1)[:m]
    return label, size


def pick_groups(positions: jax.Array, directions: jax.Array, point_index: jax.Array,
                label: jax.Array, size: jax.Array, num_grippers: int,
                min_separation: float) -> dict[str, jax.Array]:
    """The modal group(s) and their representative members.

    Args:
      positions: float [M, 3] (normalised units), directions float [M, 3],
      point_index: int32 [M], cloud index of each entry.
      label, size: from `greedy_group`.
      num_grippers: static 1 or 2.
      min_separation: the second group's mean must lie farther than this from the first's.

    Returns:
      dict of `entry` int32 [2] (chosen member, -1 if none), `valid` bool [2],
      `size` int32 [2], `mean` float [2, 3] (normalised units).
    """
    m = positions.shape[0]
    member = label < m
    counts = jnp.maximum(size, 1).astype(positions.dtype)
    sums = jax.ops.segment_sum(jnp.where(member[:, None], positions, 0.0), label,
                               num_segments=m + 1)[:m]
    means = sums / counts[:, None]

    first = jnp.argmax(size)  # ties: the earlier seed
    first_ok = size[first] > 0
    far = jnp.sum((means - means[first]) ** 2, axis=-1) > min_separation ** 2
    other_size = jnp.where(far & (jnp.arange(m) != first), size, 0)
    second = jnp.argmax(other_size)
    second_ok = first_ok & (other_size[second] > 0) & (num_grippers >= 2)
    groups = jnp.stack([first, second])
    ok = jnp.stack([first_ok, second_ok])

    def representative(g):
        d2 = jnp.sum((positions - means[g]) ** 2, axis=-1)
        d2 = jnp.where(label == g, d2, jnp.inf)
        return jnp.argmin(d2).astype(jnp.int32)

    entry = jax.vmap(representative)(groups)
    entry = jnp.where(ok, entry, -1)
    return {
        "entry": entry,
        "valid": ok,
        "size": jnp.where(ok, size[groups], 0).astype(jnp.int32),
        "mean": jnp.where(ok[:, None], means[groups], 0.0),
    }


def select_from_predictions(points: jax.Array, heat: jax.Array, direction: jax.Array,
                            region_mask: jax.Array, num_grippers: int,
                            config: SelectionConfig = SelectionConfig()) -> Contacts:
    """Contacts from an ensemble of per-point predictions.

    Args:
      points: float [N, 3], world units (the current observation P).
      heat: float [S, N], per-sample contact heatmaps.
      direction: float [S, N, 3], per-sample unit motion directions.
      region_mask: bool [N], points allowed as contacts.
      num_grippers: static 1 or 2.
      config: `SelectionConfig`.

    Returns:
      `Contacts` in world units.
    """
    _check_grippers(num_grippers)
    s, n = heat.shape
    if points.shape != (n, 3) or direction.shape != (s, n, 3) or region_mask.shape != (n,):
        raise ValueError(
            f"select_from_predictions: shapes points {points.shape}, heat {heat.shape}, "
            f"direction {direction.shape}, region_mask {region_mask.shape} disagree "
            f"(want [N,3], [S,N], [S,N,3], [N])")
    pts_n, centre, scale, safe, ok = _peaks(points, heat, region_mask, num_grippers, config)
    dirs = jnp.take_along_axis(direction, safe[:, :, None], axis=1)  # [S, G, 3]
    return _group_and_pick(points, pts_n, centre, scale, safe.reshape(-1),
                           dirs.reshape(-1, 3), ok.reshape(-1), num_grippers, config)


def _peaks(points, heat, region_mask, num_grippers, config):
    """NMS of every sample: (normalised points, centre, scale, peak indices [S, G]
    clipped to >= 0, valid [S, G])."""
    pts_n, centre, scale = geometry.normalize_cloud(points)
    idx, ok = jax.vmap(lambda h: nms(pts_n, h, region_mask, config, num_grippers))(heat)
    return pts_n, centre, scale, jnp.maximum(idx, 0), ok


def _group_and_pick(points, pts_n, centre, scale, point_index, dirs, ok, num_grippers,
                    config):
    """point_index, dirs, ok: the S * G candidates, sample-major ([S, G] flattened)."""
    dirs = geometry.safe_normalize(dirs)
    pos = pts_n[point_index]
    sample_id = None
    if config.one_vote_per_sample:
        sample_id = jnp.arange(point_index.shape[0], dtype=jnp.int32) // num_grippers
    label, size = greedy_group(pos, dirs, ok, config.group_position_threshold,
                               config.group_direction_threshold, sample_id)
    pick = pick_groups(pos, dirs, point_index, label, size, num_grippers,
                       config.min_separation)
    entry = jnp.maximum(pick["entry"], 0)
    valid = pick["valid"]
    vidx = jnp.where(valid, point_index[entry], -1).astype(jnp.int32)
    position = jnp.where(valid[:, None], points[jnp.maximum(vidx, 0)], 0.0)
    contacts = Contacts(
        position=position,
        direction=jnp.where(valid[:, None], dirs[entry], 0.0),
        vertex_index=vidx,
        confidence=pick["size"],
        valid=valid,
        group_mean=jnp.where(valid[:, None], pick["mean"] * scale + centre, 0.0),
    )
    return _left_to_right(contacts)


def _left_to_right(contacts: Contacts) -> Contacts:
    """Two contacts go to the grippers left to right (smaller x first), so that slot g
    keeps meaning the same hand from one re-plan to the next."""
    valid, position = contacts.valid, contacts.position
    swap = valid[0] & valid[1] & (position[1, 0] < position[0, 0])
    return jax.tree_util.tree_map(lambda a: jnp.where(swap, a[::-1], a), contacts)


def _check_shapes(name: str, points, target_points, region_mask) -> int:
    """N of points [N, 3]; raises ValueError unless target_points is [N, 3] and
    region_mask [N]."""
    n = points.shape[0]
    if target_points.shape != points.shape or region_mask.shape != (n,):
        raise ValueError(
            f"{name}: shapes points {points.shape}, target_points "
            f"{target_points.shape}, region_mask {region_mask.shape} disagree")
    return n


def select_contacts(params: Any, config: ContactConfig, points: jax.Array,
                    target_points: jax.Array, key: jax.Array, num_grippers: int,
                    region_mask: jax.Array, num_samples: int = 160,
                    selection: SelectionConfig = SelectionConfig()) -> Contacts:
    """The contact model's ensemble and the selection, one pure jit-able function.

    The condition (PointNet++ features of P and P' - P) is computed once; the decoder
    runs for `num_samples` latents drawn with `jax.random.split(key, num_samples)`.
    Only the heatmaps are decoded at every point (`contact_cvae.ensemble_heat`); the
    directions only at each sample's NMS peaks (`contact_cvae.directions_at`), the
    only places the selection reads them. The result equals `select_from_predictions`
    on the full `contact_cvae.ensemble` up to float rounding (tested).

    Args:
      params: contact-model parameters; config: its `ContactConfig` (static).
      points: float [N, 3], world units (the observation P).
      target_points: float [N, 3], world units (the planned P', same point order).
      key: PRNG key of the ensemble (MetaFold used one fixed seed).
      num_grippers: static 1 or 2.
      region_mask: bool [N], points allowed as contacts (`lower_half_mask`,
        `keep_grasp_mask`, or all True).
      num_samples: static ensemble size.
      selection: `SelectionConfig` (static).

    Returns:
      `Contacts` in world units.
    """
    _check_grippers(num_grippers)
    _check_shapes("select_contacts", points, target_points, region_mask)
    motion = motion_fraction(points, target_points, region_mask)
    if selection.min_motion_fraction > 0.0:
        region_mask = region_mask & (motion >= selection.min_motion_fraction)
    inputs = contact_cvae.prepare_inputs(points, target_points, config)
    keys = jax.random.split(key, num_samples)
    heat, af, bz = contact_cvae.ensemble_heat(params, config, inputs, keys)

    def select_in(mask, ng):
        pts_n, centre, scale, idx, ok = _peaks(points, heat, mask, ng, selection)
        dirs = contact_cvae.directions_at(params, config, af, bz, idx)  # [S, G, 3]
        return _group_and_pick(points, pts_n, centre, scale, idx.reshape(-1),
                               dirs.reshape(-1, 3), ok.reshape(-1), ng, selection)

    if selection.primary_min_motion <= 0.0:
        return select_in(region_mask, num_grippers)
    return select_moving(select_in, points, motion, region_mask, num_grippers, selection)


def select_moving(select_in, points: jax.Array, motion: jax.Array, region_mask: jax.Array,
                  num_grippers: int, selection: SelectionConfig) -> Contacts:
    """The selection with `selection.primary_min_motion` (> 0): at least one contact
    among the points the plan moves most.

    When a contact of the one-pass selection `select_in(region_mask, num_grippers)` moves
    at least `primary_min_motion` (as a fraction of the most, `motion`), that selection.
    Otherwise two passes over the same predictions: the first contact among those
    points, and for two grippers the second among the region's points farther than
    `min_separation` (normalised) from the first's group; without a first contact there
    (no peak survives), the one-pass selection again.

    Args:
      select_in: (bool [N] mask, static gripper count) -> Contacts, the selection of one
        set of predictions restricted to a mask.
      points: float [N, 3], world units; motion: float [N] (`motion_fraction`).
      region_mask: bool [N]; num_grippers: static 1 or 2; selection: `SelectionConfig`.
    """
    plain = select_in(region_mask, num_grippers)
    plain_moves = jnp.any(plain.valid & (motion[jnp.maximum(plain.vertex_index, 0)]
                                         >= selection.primary_min_motion))
    first = select_in(region_mask & (motion >= selection.primary_min_motion), 1)
    if num_grippers == 2:
        pts_n, centre, scale = geometry.normalize_cloud(points)
        mean_n = (first.group_mean[0] - centre) / scale
        far = jnp.sum((pts_n - mean_n) ** 2, axis=-1) > selection.min_separation ** 2
        second = select_in(region_mask & far, 1)
        both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a[0], b[0]]), first, second)
        first = _left_to_right(both.replace(valid=both.valid & first.valid[0]))
    use_first = first.valid[0] & ~plain_moves
    return jax.tree_util.tree_map(lambda a, b: jnp.where(use_first, a, b), first, plain)


def select_without_model(points: jax.Array, target_points: jax.Array, key: jax.Array,
                         num_grippers: int, region_mask: jax.Array, num_samples: int = 160,
                         config: SelectionConfig = SelectionConfig()) -> Contacts:
    """The "w/o MF" ablation: random most-moving points, grouped like the model's.

    Each of `num_samples` draws picks `num_grippers` points uniformly among the
    `motion_fraction` of region points that move most in `target_points - points`;
    the direction of an entry is its own normalised motion. Grouping and picking are
    those of `select_from_predictions`.

    Args:
      points: float [N, 3], world units (P).
      target_points: float [N, 3], world units (P', the same point order).
      key: PRNG key.
      num_grippers: static 1 or 2.
      region_mask: bool [N].
      num_samples: static number of draws.
      config: `SelectionConfig`.

    Returns:
      `Contacts` in world units.
    """
    _check_grippers(num_grippers)
    n = _check_shapes("select_without_model", points, target_points, region_mask)
    pts_n, centre, scale = geometry.normalize_cloud(points)
    motion = target_points - points
    mag = jnp.where(region_mask, jnp.linalg.norm(motion, axis=-1), -jnp.inf)
    k = _num_top(n, config.motion_fraction)
    top_val, top_idx = geometry.top_k(mag, k)
    logits = jnp.where(jnp.isfinite(top_val), 0.0, -jnp.inf)
    keys = jax.random.split(key, num_samples)
    picks = jax.vmap(lambda kk: jax.random.categorical(kk, logits, shape=(num_grippers,)))(keys)
    ok = jnp.isfinite(top_val[picks]).reshape(-1) & (top_val[picks].reshape(-1) > 0)
    point_index = top_idx[picks].reshape(-1)
    return _group_and_pick(points, pts_n, centre, scale, point_index,
                           motion[point_index], ok, num_grippers, config)


def motion_fraction(points: jax.Array, target_points: jax.Array,
                    region_mask: jax.Array) -> jax.Array:
    """float [N]: each point's motion |target - points| over the largest motion in the
    region (1 everywhere when the region does not move)."""
    mag = jnp.linalg.norm(target_points - points, axis=-1)
    top = jnp.max(jnp.where(region_mask, mag, 0.0))
    return jnp.where(top > 0.0, mag / jnp.where(top > 0.0, top, 1.0), 1.0)


def lower_half_mask(points: jax.Array, axis: int = 1) -> jax.Array:
    """bool [N]: points in the lower (hem, -y) half of the garment's extent along `axis`.

    The first grasp of a two-gripper (bottom-up) stage is restricted to it.
    """
    c = points[:, axis]
    return c <= 0.5 * (jnp.min(c) + jnp.max(c))


def keep_grasp_mask(points: jax.Array, previous: Contacts,
                    config: SelectionConfig = SelectionConfig()) -> jax.Array:
    """bool [N]: points within `keep_radius` (normalised) of a valid previous contact.

    Later steps of a stage keep the grasp they started with. When no previous contact is
    valid every point is allowed.
    """
    pts_n, centre, scale = geometry.normalize_cloud(points)
    prev_n = (previous.position - centre) / scale
    d2 = geometry.pairwise_sq_dists(pts_n, prev_n)  # [N, 2]
    near = jnp.any((d2 <= config.keep_radius ** 2) & previous.valid[None, :], axis=1)
    return jnp.where(jnp.any(previous.valid), near, jnp.ones_like(near))


def _check_grippers(num_grippers: int) -> None:
    if num_grippers not in (1, 2):
        raise ValueError(f"num_grippers must be 1 or 2, got {num_grippers!r}")


def benchmark_ensemble(num_samples: int = 160, num_points: int = 2048, repeats: int = 20,
                       params: Any = None, config: ContactConfig | None = None,
                       num_grippers: int = 2, seed: int = 0,
                       selection: SelectionConfig | None = None) -> dict[str, Any]:
    """Latency of `select_contacts` (ensemble + selection) on a synthetic cloud.

    `selection`: default `SelectionConfig.for_points(num_points)` (one pass); pass the
    closed loop's (with `primary_min_motion`, whose two extra passes always run) to time
    what the loop runs.

    Compiles once (timed apart), then reports the median and minimum of `repeats`
    blocked calls, the median process CPU time of a call ("cpu_ms", all threads; steadier
    than wall time on a shared machine), and the network part alone
    (`contact_cvae.ensemble_heat` on prepared inputs, what `select_contacts` runs).
    Returns a JSON-able dict with "what": "ensemble" and "ms" (the median of the whole
    call) for `experiments.bench_models`.
    """
    import time

    import numpy as np

    config = ContactConfig() if config is None else config
    if params is None:
        params = contact_cvae.init_params(config, jax.random.key(seed), num_points)
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-0.25, 0.25, 64), np.linspace(-0.35, 0.35, 64))
    flat = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, 0.002)]
    pts = flat[rng.choice(len(flat), num_points, replace=False)].astype(np.float32)
    tgt = pts.copy()
    lower = pts[:, 1] < -0.2
    tgt[lower, 1] += 0.3
    tgt[lower, 2] += 0.1
    mask = np.ones(num_points, bool)
    key = jax.random.key(seed)
    selection = SelectionConfig.for_points(num_points) if selection is None else selection

    def whole(params, p, t, m, k):
        return select_contacts(params, config, p, t, k, num_grippers, m, num_samples, selection)

    def network(params, inputs, keys):
        return contact_cvae.ensemble_heat(params, config, inputs, keys)[0]

    def timed(fn, *args):
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(*args))
        ts, cs = [], []
        for _ in range(repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
        return (compile_s, 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts)),
                1e3 * float(np.median(cs)))

    c_s, ms, ms_min, cpu_ms = timed(whole, params, pts, tgt, mask, key)
    inputs = jax.jit(lambda p, t: contact_cvae.prepare_inputs(p, t, config))(pts, tgt)
    keys = jax.random.split(key, num_samples)
    _, net_ms, net_min, _ = timed(network, params, inputs, keys)
    dev = jax.devices()[0]
    return {"what": "ensemble", "ms": ms, "ms_min": ms_min, "cpu_ms": cpu_ms,
            "network_ms": net_ms,
            "network_ms_min": net_min, "compile_s": c_s, "num_samples": num_samples,
            "num_points": num_points, "num_params": contact_cvae.num_params(params),
            "primary_min_motion": selection.primary_min_motion,
            "device": dev.device_kind, "platform": dev.platform, "repeats": repeats}
