"""PointNet++ (Qi et al. 2017) with static shapes, for one point cloud at a time.

Every function here works on a single cloud (`points` [N, 3]); batch with `jax.vmap`.
Padded clouds are supported through a boolean `mask` [N] (True = real point): masked
points are never sampled as centres, never grouped as neighbours, never propagated from,
and they are ignored by the global max-pool.

Pieces:
  * `farthest_point_sample`: a `lax.fori_loop` over the S samples with a running
    min-distance array, O(S * N) work and no [N, N] matrix.
  * `ball_query`: the first k points (in index order, as in the reference CUDA kernel)
    within `radius` of each centre; short balls are padded by repeating their first
    neighbour, an empty ball falls back to the nearest valid point, so every returned
    index is a valid point.
  * `group_points`, `three_nn_interpolate`: gathers.
  * `SetAbstraction`, `GlobalSetAbstraction`, `FeaturePropagation`: Flax modules.
  * `PointNet2Encoder`: per-point features [N, C] and a global feature [G].
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax import geometry

_BIG = 1e10


def _check_points(points: jax.Array, name: str = "points") -> None:
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {points.shape}")


def _squared_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """[A, 3], [B, 3] -> [A, B] squared Euclidean distances (exact differences, not
    the |a|^2 - 2ab + |b|^2 expansion, so small distances keep their precision)."""
    d = a[:, None, :] - b[None, :, :]
    return jnp.sum(d * d, axis=-1)


def farthest_point_sample(
    points: jax.Array,
    num_samples: int,
    key: jax.Array | None = None,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Farthest-point sampling.

    Args:
      points: float [N, 3].
      num_samples: S, static.
      key: PRNG key choosing the first sample uniformly among the valid points (by rank
        among them, so trailing padding does not change the choice); None starts at the
        first valid point.
      mask: optional bool [N], True for real points.

    Returns:
      int32 [S] indices into `points`. Sample i+1 is the valid point with the largest
      distance to samples 0..i (ties: the smallest index). With fewer than S valid
      points, the remaining slots repeat already-chosen valid points.
    """
    _check_points(points)
    n = points.shape[0]
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    if key is None:
        rank = jnp.int32(0)
    else:
        # The rank among the valid points, so padding at the end does not change it.
        count = jnp.maximum(jnp.sum(valid), 1)
        rank = jnp.minimum(
            (jax.random.uniform(key) * count).astype(jnp.int32), count - 1)
    first = jnp.argmax(valid & (jnp.cumsum(valid) == rank + 1)).astype(jnp.int32)
    pts = jnp.asarray(points, jnp.float32)
    # Invalid points get -1 so they are never the argmax (valid distances are >= 0).
    min_d = jnp.where(valid, jnp.inf, -1.0)
    idx = jnp.zeros((num_samples,), jnp.int32).at[0].set(first)

    # Coordinates as three [N] arrays: the loop body is then three fused [N] passes
    # instead of a sum over a minor axis of 3 (the same numbers and indices; 2x faster
    # on the CPU: 512 of 2048 points 10.2 -> 5.0 ms).
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]

    def body(i, carry):
        idx, min_d, last = carry
        d = (x - x[last]) ** 2 + (y - y[last]) ** 2 + (z - z[last]) ** 2
        min_d = jnp.where(valid, jnp.minimum(min_d, d), -1.0)
        nxt = jnp.argmax(min_d).astype(jnp.int32)
        return idx.at[i].set(nxt), min_d, nxt

    idx, _, _ = jax.lax.fori_loop(1, num_samples, body, (idx, min_d, first),
                                  unroll=geometry.sequential_unroll())
    return idx


def ball_query(
    points: jax.Array,
    centers: jax.Array,
    radius: float,
    k: int,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Fixed-size ball neighbourhoods.

    Args:
      points: float [N, 3].
      centers: float [S, 3].
      radius: ball radius (a point is inside when its distance is < radius).
      k: neighbours per centre, static.
      mask: optional bool [N], True for real points.

    Returns:
      int32 [S, k]: for each centre, the first k valid points inside the ball in index
      order; a ball with m < k points repeats its first neighbour in slots m..k-1; an
      empty ball is filled with the nearest valid point.
    """
    _check_points(points)
    _check_points(centers, "centers")
    n = points.shape[0]
    k_eff = min(k, n)
    d2 = _squared_distances(jnp.asarray(centers, jnp.float32), jnp.asarray(points, jnp.float32))
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    inside = (d2 < radius * radius) & valid[None, :]
    # The first k inside points in index order: the running count of inside points is
    # non-decreasing along N, so the j-th inside point is where the count first reaches
    # j + 1 (a binary search, O(S k log N); n when there are fewer than j + 1).
    count = jnp.cumsum(inside, axis=1, dtype=jnp.int32)
    targets = jnp.arange(1, k_eff + 1, dtype=jnp.int32)
    idx = jax.vmap(lambda c: geometry.searchsorted(c, targets, side="left"))(count)
    idx = idx.astype(jnp.int32)  # [S, k_eff], ascending; n marks an empty slot.
    nearest = jnp.argmin(jnp.where(valid[None, :], d2, _BIG), axis=-1).astype(jnp.int32)
    first = jnp.where(idx[:, 0] < n, idx[:, 0], nearest)
    idx = jnp.where(idx < n, idx, first[:, None]).astype(jnp.int32)
    if k_eff < k:
        idx = jnp.concatenate([idx, jnp.repeat(first[:, None], k - k_eff, axis=1)], axis=1)
    return idx


def group_points(values: jax.Array, idx: jax.Array) -> jax.Array:
    """values [N, C], idx [S, k] -> [S, k, C]."""
    return jnp.asarray(values)[idx]


def three_nn_interpolate(
    unknown: jax.Array,
    known: jax.Array,
    known_features: jax.Array,
    known_mask: jax.Array | None = None,
    eps: float = 1e-8,
) -> jax.Array:
    """Inverse-squared-distance interpolation from the 3 nearest known points.

    Args:
      unknown: [N, 3] where features are wanted.
      known: [S, 3] where features are known.
      known_features: [S, C].
      known_mask: optional bool [S].

    Returns:
      [N, C].
    """
    s = known.shape[0]
    kk = min(3, s)
    d2 = _squared_distances(jnp.asarray(unknown, jnp.float32), jnp.asarray(known, jnp.float32))
    if known_mask is not None:
        d2 = jnp.where(known_mask[None, :], d2, _BIG)
    neg, idx = jax.lax.top_k(-d2, kk)
    w = 1.0 / (-neg + eps)
    if known_mask is not None:
        w = w * known_mask[idx]
    w = w / jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), 1e-12)
    return jnp.einsum("nk,nkc->nc", w.astype(known_features.dtype), known_features[idx])


class SharedMLP(nn.Module):
    """Pointwise MLP (Dense + LayerNorm + GELU per layer) over the last axis."""

    features: Sequence[int]
    final_activation: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, f in enumerate(self.features):
            x = nn.Dense(f, name=f"dense_{i}")(x)
            if self.final_activation or i < len(self.features) - 1:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
                x = nn.gelu(x)
        return x


class SetAbstraction(nn.Module):
    """FPS centres + ball grouping + pointwise MLP + max-pool.

    Call: (xyz [N, 3], features [N, C] | None, mask [N] | None, key) ->
      (new_xyz [S, 3], new_features [S, mlp[-1]], centre_idx [S] int32).
    """

    num_points: int
    radius: float
    num_neighbors: int
    mlp: Sequence[int]

    @nn.compact
    def __call__(self, xyz, features, mask, key):
        xyz = jnp.asarray(xyz, jnp.float32)
        centre_idx = farthest_point_sample(xyz, self.num_points, key, mask)
        new_xyz = xyz[centre_idx]
        nbr = ball_query(xyz, new_xyz, self.radius, self.num_neighbors, mask)
        rel = (group_points(xyz, nbr) - new_xyz[:, None, :]) / self.radius
        grouped = rel if features is None else jnp.concatenate(
            [rel, group_points(features, nbr)], axis=-1)
        h = SharedMLP(self.mlp, name="mlp")(grouped)
        return new_xyz, jnp.max(h, axis=1), centre_idx


class GlobalSetAbstraction(nn.Module):
    """MLP on every (masked) point, then a max-pool: (xyz [S,3], feat [S,C], mask) -> [G]."""

    mlp: Sequence[int]

    @nn.compact
    def __call__(self, xyz, features, mask=None):
        h = SharedMLP(self.mlp, name="mlp")(jnp.concatenate([xyz, features], axis=-1))
        if mask is not None:
            h = jnp.where(mask[:, None], h, -jnp.inf)
        return jnp.max(h, axis=0)


class FeaturePropagation(nn.Module):
    """3-NN interpolation from a coarse level, concat with the skip features, MLP.

    Call: (xyz [N,3], skip [N,C1] | None, known_xyz [S,3], known_feat [S,C2],
      known_mask [S] | None) -> [N, mlp[-1]].
    """

    mlp: Sequence[int]

    @nn.compact
    def __call__(self, xyz, skip, known_xyz, known_features, known_mask=None):
        interp = three_nn_interpolate(xyz, known_xyz, known_features, known_mask)
        h = interp if skip is None else jnp.concatenate([interp, skip], axis=-1)
        return SharedMLP(self.mlp, name="mlp")(h)


@dataclasses.dataclass(frozen=True)
class SALevel:
    """One set-abstraction level: S centres, ball radius, k neighbours, MLP widths."""

    num_points: int
    radius: float
    num_neighbors: int
    mlp: tuple[int, ...]


# MetaFold's trajectory-model sizes (DESIGN.md), on clouds normalised to unit radius.
METAFOLD_SA = (SALevel(512, 0.2, 32, (64, 128, 128)), SALevel(128, 0.4, 64, (128, 256, 512)))


class PointNet2Encoder(nn.Module):
    """PointNet++ segmentation-style encoder.

    Attributes:
      sa_levels: the set-abstraction levels, finest first.
      global_mlp: widths of the group-all level (its last width is the global size G).
      fp_mlps: one MLP per FP step, coarsest first (len = len(sa_levels) + 1: the last
        one propagates onto the input points). The last width is the per-point size C.

    Call: (xyz [N, 3], mask [N] | None, key) -> dict with
      "point_features" [N, C], "global_feature" [G], and for each SA level l
      "level{l}_xyz" [S_l, 3], "level{l}_features" [S_l, C_l] (after propagation),
      "level{l}_idx" [S_l] int32 (indices of the centres in the input).
    """

    sa_levels: tuple[SALevel, ...] = METAFOLD_SA
    global_mlp: tuple[int, ...] = (256, 512)
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128))

    @nn.compact
    def __call__(self, xyz: jax.Array, mask: jax.Array | None, key: jax.Array):
        _check_points(xyz, "xyz")
        xyz = jnp.asarray(xyz, jnp.float32)
        if len(self.fp_mlps) != len(self.sa_levels) + 1:
            raise ValueError(
                f"fp_mlps needs {len(self.sa_levels) + 1} entries (one per SA level + the "
                f"input level), got {len(self.fp_mlps)}")
        keys = jax.random.split(key, len(self.sa_levels))
        xyzs, feats, idxs = [xyz], [None], []
        cur_xyz, cur_feat, cur_mask = xyz, None, mask
        for l, lvl in enumerate(self.sa_levels):
            cur_xyz, cur_feat, idx = SetAbstraction(
                lvl.num_points, lvl.radius, lvl.num_neighbors, lvl.mlp, name=f"sa{l}")(
                    cur_xyz, cur_feat, cur_mask, keys[l])
            cur_mask = None  # FPS only returns valid points (repeats if too few)
            xyzs.append(cur_xyz)
            feats.append(cur_feat)
            idxs.append(idx)
        glob = GlobalSetAbstraction(self.global_mlp, name="global_sa")(cur_xyz, cur_feat)
        # The coarsest level gets the global feature broadcast as its coarser "level".
        top = jnp.broadcast_to(glob, (cur_xyz.shape[0], glob.shape[-1]))
        h = SharedMLP(self.fp_mlps[0], name="fp_global")(jnp.concatenate([top, cur_feat], -1))
        out = {"global_feature": glob}
        nl = len(self.sa_levels)
        out[f"level{nl - 1}_xyz"], out[f"level{nl - 1}_features"] = cur_xyz, h
        out[f"level{nl - 1}_idx"] = idxs[-1]
        for j, l in enumerate(range(nl - 1, -1, -1)):
            # propagate from level l (xyzs[l+1]) onto level l-1 (xyzs[l])
            h = FeaturePropagation(self.fp_mlps[j + 1], name=f"fp{l}")(
                xyzs[l], feats[l], xyzs[l + 1], h)
            if l >= 1:
                out[f"level{l - 1}_xyz"], out[f"level{l - 1}_features"] = xyzs[l], h
                out[f"level{l - 1}_idx"] = idxs[l - 1]
        out["point_features"] = h
        return out
