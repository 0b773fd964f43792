"""Long-range attachments (tethers, Kim, Chentanez & Mueller 2012) from held vertices.

A local Jacobi solver cannot carry the weight of a hanging garment through the few edges
next to the gripper without large strain (the correction per substep is local, the load
is global). An inextensible cloth cannot be farther from a held vertex than its geodesic
rest distance, so every free vertex gets a unilateral constraint |x_i - x_anchor| <= d_i
to its nearest held vertex (its anchor): the load is carried directly and the edges stay
near rest. The triangle (virtual-source) update is used only when both known corners
share an anchor (mixing two sources would under-estimate the distance to either);
otherwise the edge paths give an upper bound, so a tether is never too short.

d_i is the intrinsic geodesic rest distance, computed under jit by a Jacobi fast-iterative
eikonal solve on the rest triangles (exact virtual-source unfolding of each triangle, edge
paths as fallback), `tether_iterations` sweeps per step starting on the grasp's rising
edge. Until a vertex is reached its distance is +inf (no tether); intermediate values are
upper bounds, so a tether never pulls tighter than the cloth's true geodesic distance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim.stretch import safe_norm, take_columns

FAR = 1e9


def incident_triangles(vertices: np.ndarray, faces: np.ndarray, capacity: int,
                       width: int | None = None):
  """Host side: per vertex c its triangles (c, a, b) as (a, b) and lengths |ab|, |ac|, |bc|.

  Vertex c's triangles are listed in face order, (a, b) following c around the face.
  Returns (tri_nbr int32 [capacity, Kt, 2] (self padding), tri_len float32 [capacity, Kt, 3],
  tri_mask bool [capacity, Kt]).
  """
  f = np.asarray(faces, np.int64).reshape(-1, 3)
  nv = len(vertices)
  # Corner k of each face, flattened face-major (so a stable sort keeps face order).
  c, a, b = f.ravel(), f[:, [1, 2, 0]].ravel(), f[:, [2, 0, 1]].ravel()
  count = np.bincount(c, minlength=nv)
  need = int(count.max())
  kt = need if width is None else int(width)
  if kt < need:
    raise ValueError(f"incident_triangles: width {kt} < needed {need}")
  order = np.argsort(c, kind="stable")
  c, a, b = c[order], a[order], b[order]
  slot = np.arange(len(c)) - np.repeat(np.cumsum(count) - count, count)
  nbr = np.tile(np.arange(capacity, dtype=np.int32)[:, None, None], (1, kt, 2))
  length = np.ones((capacity, kt, 3), np.float32)
  mask = np.zeros((capacity, kt), bool)
  v = np.asarray(vertices, np.float64)
  dist = lambda p, q: np.sqrt(np.sum((v[p] - v[q]) ** 2, axis=-1))
  nbr[c, slot] = np.stack([a, b], axis=1)
  length[c, slot] = np.stack([dist(a, b), dist(a, c), dist(b, c)], axis=1)
  mask[c, slot] = True
  return nbr, length, mask


def eikonal_sweep(dist: jax.Array, anchor: jax.Array, tri_nbr: jax.Array, tri_len: jax.Array,
                  tri_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """One Jacobi sweep of the distance field to the nearest source.

  Args:
    dist: float32 [V] current upper bounds (FAR: unknown); anchor: int32 [V] the source
      each distance is measured to; tri_*: the model's incident-triangle lists.
  Returns:
    (dist, anchor) after the sweep; dist never increases.
  """
  a, b = tri_nbr[..., 0], tri_nbr[..., 1]
  da, db = dist[a], dist[b]                              # [V, Kt]
  lab, lac, lbc = tri_len[..., 0], tri_len[..., 1], tri_len[..., 2]
  # Unfold: a = (0, 0), b = (lab, 0), c above ab; virtual source S below ab.
  cx = (lac ** 2 - lbc ** 2 + lab ** 2) / (2 * lab)
  cy = jnp.sqrt(jnp.maximum(lac ** 2 - cx ** 2, 1e-20))
  reach = (da < FAR) & (db < FAR)
  dda = jnp.where(reach, da, 0.0)
  ddb = jnp.where(reach, db, 0.0)
  sx = (dda ** 2 - ddb ** 2 + lab ** 2) / (2 * lab)
  sy2 = dda ** 2 - sx ** 2
  sy = -jnp.sqrt(jnp.maximum(sy2, 1e-20))
  t = -sy / (cy - sy)
  xint = sx + t * (cx - sx)
  same = anchor[a] == anchor[b]
  ok = reach & same & (sy2 > 0.0) & (xint >= 0.0) & (xint <= lab)
  d_tri = jnp.where(ok, jnp.sqrt((cx - sx) ** 2 + (cy - sy) ** 2), FAR)
  via_a = jnp.where(da < FAR, da + lac, FAR)
  via_b = jnp.where(db < FAR, db + lbc, FAR)
  cand = jnp.minimum(d_tri, jnp.minimum(via_a, via_b))
  cand = jnp.where(tri_mask, cand, FAR)
  anc = jnp.where(ok | (via_a <= via_b), anchor[a], anchor[b])
  best = jnp.argmin(cand, axis=1)
  dbest = jnp.take_along_axis(cand, best[:, None], axis=1)[:, 0]
  abest = jnp.take_along_axis(anc, best[:, None], axis=1)[:, 0]
  better = dbest < dist
  return jnp.where(better, dbest, dist), jnp.where(better, abest, anchor)


def project_tethers(x: jax.Array, w: jax.Array, dist: jax.Array, anchor: jax.Array) -> jax.Array:
  """Moves each free vertex back inside its tether spheres.

  x: float32 [3, V] (structure of arrays); dist float32 [G, V]; anchor int32 [G, V].
  """
  for g in range(dist.shape[0]):
    d = x - take_columns(x, anchor[g])  # (a 2-D gather transposes under vmap)
    r = safe_norm(d, axis=0)
    over = (w > 0.0) & (dist[g] < FAR) & (r > dist[g])
    x = jnp.where(over[None], x - d * (1.0 - dist[g] / r)[None], x)
  return x
