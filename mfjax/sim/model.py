"""`ClothModel`: what does not change during a rollout, built on the host in NumPy.

All per-vertex constraint data is stored as fixed-valence incidence lists ([V, K] arrays
of neighbour ids), so every solver pass is a gather (`x[nbr]`) followed by a sum over the
K axis; no scatter. Empty slots point at the vertex itself and are masked out.

Garments of different sizes are padded to one capacity (`vertex_capacity`, valences,
collision capacities) so that a batch of models can be stacked and `vmap`ped.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mfjax.sim import bending, collision, stretch, tether
from mfjax.sim.params import SimParams


@struct.dataclass
class ClothModel:
  """Static description of one cloth (or, stacked, a batch of cloths).

  V = vertex capacity, Ke / Kb / Kx = stretch / bending / exclusion valences, E / F = edge
  and face capacity. Padding vertices have `vertex_mask` False and zero inverse mass.

  Attributes:
    rest_positions: float32 [V, 3], the mesh as given (m).
    inv_mass: float32 [V], 1 / (density x area / 3 summed over adjacent faces); 0 padding.
    vertex_mask: bool [V].
    num_vertices: int32 [], real vertices (they occupy ids 0..num_vertices-1).
    edge_nbr: int32 [V, Ke], neighbours along mesh edges (stretch and shear).
    edge_rest: float32 [V, Ke], rest lengths of those edges.
    edge_mask: bool [V, Ke].
    bend_nbr: int32 [V, Kb], the vertices opposite this one across a shared edge.
    bend_rest: float32 [V, Kb], rest distances of those pairs.
    bend_mask: bool [V, Kb].
    colour_nbr: int32 [C, V], C = Ke + 1: a proper edge colouring as per-colour partner
      tables (vertex i's edge of colour c goes to colour_nbr[c, i]; itself if none), for
      the Gauss-Seidel stretch solver (`SimParams.stretch_solver`).
    colour_rest: float32 [C, V], the rest lengths of those edges.
    colour_mask: bool [C, V].
    exclude_nbr: int32 [V, Kx], vertices within two edge rings (geodesically closer than
      any colliding pair may be): self-collision skips them. -1 padding.
    edges: int32 [E, 2], each undirected edge once (for strain metrics), padding [0, 0].
    edge_list_mask: bool [E].
    tri_nbr: int32 [V, Kt, 2], for each vertex c its incident triangles (c, a, b) as (a, b).
    tri_len: float32 [V, Kt, 3], rest lengths |ab|, |ac|, |bc| (geodesic tethers).
    tri_mask: bool [V, Kt].
    faces: int32 [F, 3], padding [0, 0, 0].
    face_mask: bool [F].
    params: SimParams.
    cell_capacity: static int, max vertices in a run of 3 collision cells along x.
    neighbour_capacity: static int, max self-collision candidates per vertex.
  """

  rest_positions: jax.Array
  inv_mass: jax.Array
  vertex_mask: jax.Array
  num_vertices: jax.Array
  edge_nbr: jax.Array
  edge_rest: jax.Array
  edge_mask: jax.Array
  bend_nbr: jax.Array
  bend_rest: jax.Array
  bend_mask: jax.Array
  colour_nbr: jax.Array
  colour_rest: jax.Array
  colour_mask: jax.Array
  exclude_nbr: jax.Array
  edges: jax.Array
  edge_list_mask: jax.Array
  tri_nbr: jax.Array
  tri_len: jax.Array
  tri_mask: jax.Array
  faces: jax.Array
  face_mask: jax.Array
  params: SimParams
  cell_capacity: int = struct.field(pytree_node=False, default=8)
  neighbour_capacity: int = struct.field(pytree_node=False, default=16)

  @property
  def vertex_capacity(self) -> int:
    return self.rest_positions.shape[-2]


def _validate_mesh(vertices, faces):
  vertices = np.asarray(vertices)
  faces = np.asarray(faces)
  if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] < 3:
    raise ValueError(f"build_model: vertices must have shape [V>=3, 3], got {vertices.shape}")
  if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
    raise ValueError(f"build_model: faces must have shape [F>=1, 3], got {faces.shape}")
  if not np.all(np.isfinite(vertices)):
    raise ValueError("build_model: vertices contain NaN or inf")
  if not np.issubdtype(faces.dtype, np.integer):
    raise ValueError(f"build_model: faces must be integers, got {faces.dtype}")
  if faces.min() < 0 or faces.max() >= vertices.shape[0]:
    raise ValueError(
        f"build_model: face indices must be in [0, {vertices.shape[0]}), got "
        f"[{faces.min()}, {faces.max()}]")
  if np.any((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])):
    raise ValueError("build_model: faces with repeated vertex ids")
  v = vertices.astype(np.float64)
  area = 0.5 * np.linalg.norm(
      np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1)
  if np.any(area <= 1e-12):
    raise ValueError(f"build_model: {int(np.sum(area <= 1e-12))} zero-area faces")
  used = np.zeros(vertices.shape[0], bool)
  used[faces.ravel()] = True
  if not used.all():
    raise ValueError(f"build_model: {int((~used).sum())} vertices belong to no face")
  return v, faces.astype(np.int64), area


def _pad_csr(indptr, indices, num_rows, width, fill_self):
  """Rows of a CSR list (indptr [n + 1], indices) -> int32 [num_rows, width] (self id or -1
  padding) and mask bool [num_rows, width]; rows past n are empty."""
  n = len(indptr) - 1
  out = (np.tile(np.arange(num_rows, dtype=np.int32)[:, None], (1, width)) if fill_self
         else np.full((num_rows, width), -1, np.int32))
  mask = np.zeros((num_rows, width), bool)
  count = np.diff(indptr)
  rows = np.repeat(np.arange(n), count)
  cols = np.arange(len(indices)) - np.repeat(indptr[:-1], count)
  out[rows, cols] = indices
  mask[rows, cols] = True
  return out, mask


def _pair_lists(pairs, num_vertices):
  """Symmetric incidence lists of undirected pairs [P, 2] as CSR (indptr, indices):
  vertex a lists b and b lists a, each vertex's entries in pair order."""
  pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
  src = np.concatenate([pairs[:, 0], pairs[:, 1]])
  dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
  order = np.lexsort((np.tile(np.arange(len(pairs)), 2), src))
  count = np.bincount(src, minlength=num_vertices)
  return np.concatenate([[0], np.cumsum(count)]), dst[order]


def _colour_tables(edges, pos, capacity, num_colours):
  """Per-colour partner tables [C, capacity] of a proper edge colouring (see ClothModel)."""
  col = stretch.edge_colouring(edges, capacity, num_colours)
  nbr = np.tile(np.arange(capacity, dtype=np.int32), (num_colours, 1))
  rest = np.zeros((num_colours, capacity))
  mask = np.zeros((num_colours, capacity), bool)
  a, b = edges[:, 0], edges[:, 1]
  length = np.linalg.norm(pos[a] - pos[b], axis=-1)
  nbr[col, a], nbr[col, b] = b, a
  rest[col, a] = rest[col, b] = length
  mask[col, a] = mask[col, b] = True
  return nbr, rest, mask


def mesh_edges(faces: np.ndarray) -> np.ndarray:
  """int [E, 2] unique undirected edges (i < j) of a triangle list."""
  e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
  e = np.sort(e, axis=1)
  return np.unique(e, axis=0)


@dataclasses.dataclass(frozen=True)
class _Topology:
  """Host side: one mesh's unpadded constraint data (what `build_model` pads)."""
  v: np.ndarray            # float64 [nv, 3]
  f: np.ndarray            # int64 [F, 3]
  inv_mass: np.ndarray     # float64 [nv]
  edges: np.ndarray        # int64 [E, 2], i < j, sorted
  adj: tuple               # CSR (indptr, indices) of the edge lists
  badj: tuple              # CSR of the bending-pair lists
  excl: tuple              # CSR of the two-ring exclusion lists (rows sorted)
  triangle_valence: int    # most triangles at one vertex
  occupancy: tuple         # (cell, neighbour) occupancy of the rest mesh

  @property
  def valences(self) -> dict:
    width = lambda csr: max(1, int(np.max(np.diff(csr[0]), initial=0)))
    return dict(edge_valence=width(self.adj), bend_valence=width(self.badj),
                exclude_valence=width(self.excl), triangle_valence=self.triangle_valence)

  def collision_capacities(self, capacity_factor: float, min_cell_capacity: int,
                           min_neighbour_capacity: int) -> tuple[int, int]:
    """(cell, neighbour) capacities: the rest mesh's occupancy x `capacity_factor`, at
    least the floors (see `build_model`)."""
    scaled = lambda occ, floor: max(int(floor), int(np.ceil(occ * capacity_factor)))
    return (scaled(self.occupancy[0], min_cell_capacity),
            scaled(self.occupancy[1], min_neighbour_capacity))


def _topology(vertices, faces, params: SimParams) -> _Topology:
  """Validates the mesh and builds its unpadded constraint lists (vectorised NumPy)."""
  v, f, area = _validate_mesh(vertices, faces)
  nv = v.shape[0]
  mass = np.zeros(nv)
  np.add.at(mass, f.ravel(), np.repeat(area / 3.0, 3) * float(params.density))
  inv_mass = np.where(mass > 0, 1.0 / np.maximum(mass, 1e-30), 0.0)
  edges = mesh_edges(f)
  if float(params.collision_distance) > 1.5 * float(np.median(
      np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1))):
    raise ValueError(
        f"build_model: collision_distance {float(params.collision_distance):.4g} m is much "
        f"larger than the median rest edge length; pairs would collide at rest")
  adj = _pair_lists(edges, nv)
  badj = _pair_lists(bending.bending_pairs(f), nv)
  excl = collision.ring_neighbours(*adj, rings=2)
  cutoff = float(params.collision_distance) + float(params.collision_skin)
  return _Topology(v=v, f=f, inv_mass=inv_mass, edges=edges, adj=adj, badj=badj, excl=excl,
                   triangle_valence=int(np.bincount(f.ravel(), minlength=nv).max()),
                   occupancy=collision.measure_occupancy(v, cutoff))


def _assemble(topo: _Topology, params: SimParams, *, vertex_capacity=None,
              edge_valence=None, bend_valence=None, exclude_valence=None,
              triangle_valence=None, edge_capacity=None, face_capacity=None,
              cell_capacity=None, neighbour_capacity=None, capacity_factor=1.25,
              min_cell_capacity=8, min_neighbour_capacity=16) -> ClothModel:
  """Pads a `_Topology` to the given capacities (default: its own) as a NumPy ClothModel."""
  v, f, edges = topo.v, topo.f, topo.edges
  nv = v.shape[0]
  cap = nv if vertex_capacity is None else int(vertex_capacity)
  if cap < nv:
    raise ValueError(f"build_model: vertex_capacity {cap} < number of vertices {nv}")
  need = topo.valences

  def width(given, name):
    if given is None:
      return need[name]
    if given < need[name]:
      raise ValueError(f"build_model: {name} {given} < needed {need[name]}")
    return int(given)

  ke = width(edge_valence, "edge_valence")
  kb = width(bend_valence, "bend_valence")
  kx = width(exclude_valence, "exclude_valence")
  edge_nbr, edge_mask = _pad_csr(*topo.adj, cap, ke, True)
  bend_nbr, bend_mask = _pad_csr(*topo.badj, cap, kb, True)
  exclude_nbr, _ = _pad_csr(*topo.excl, cap, kx, False)

  pos = np.zeros((cap, 3))
  pos[:nv] = v
  inv_mass = np.zeros(cap)
  inv_mass[:nv] = topo.inv_mass
  tri_nbr, tri_len, tri_mask = tether.incident_triangles(v, f, cap, triangle_valence)
  edge_rest = np.linalg.norm(pos[edge_nbr] - pos[:, None, :], axis=-1) * edge_mask
  bend_rest = np.linalg.norm(pos[bend_nbr] - pos[:, None, :], axis=-1) * bend_mask
  colour_nbr, colour_rest, colour_mask = _colour_tables(edges, pos, cap, ke + 1)

  ecap = len(edges) if edge_capacity is None else int(edge_capacity)
  fcap = len(f) if face_capacity is None else int(face_capacity)
  if ecap < len(edges) or fcap < len(f):
    raise ValueError(f"build_model: edge/face capacity ({ecap}, {fcap}) < mesh "
                     f"({len(edges)}, {len(f)})")
  edges_p = np.zeros((ecap, 2), np.int32)
  edges_p[:len(edges)] = edges
  faces_p = np.zeros((fcap, 3), np.int32)
  faces_p[:len(f)] = f

  vertex_mask = np.zeros(cap, bool)
  vertex_mask[:nv] = True
  own_cell, own_nbr = topo.collision_capacities(capacity_factor, min_cell_capacity,
                                                min_neighbour_capacity)
  cell_cap = int(cell_capacity) if cell_capacity else own_cell
  nbr_cap = int(neighbour_capacity) if neighbour_capacity else own_nbr

  f32 = lambda a: np.asarray(a, np.float32)
  return ClothModel(
      rest_positions=f32(pos), inv_mass=f32(inv_mass), vertex_mask=vertex_mask,
      num_vertices=np.asarray(nv, np.int32),
      edge_nbr=edge_nbr, edge_rest=f32(edge_rest), edge_mask=edge_mask,
      bend_nbr=bend_nbr, bend_rest=f32(bend_rest), bend_mask=bend_mask,
      colour_nbr=colour_nbr, colour_rest=f32(colour_rest), colour_mask=colour_mask,
      exclude_nbr=exclude_nbr,
      edges=edges_p, edge_list_mask=np.arange(ecap) < len(edges),
      tri_nbr=tri_nbr, tri_len=f32(tri_len), tri_mask=tri_mask,
      faces=faces_p, face_mask=np.arange(fcap) < len(f),
      params=jax.tree.map(lambda a: np.asarray(a, np.float32), params),
      cell_capacity=cell_cap, neighbour_capacity=nbr_cap)


def build_model(vertices, faces, params: SimParams | None = None, *,
                vertex_capacity: int | None = None, edge_valence: int | None = None,
                bend_valence: int | None = None, exclude_valence: int | None = None,
                triangle_valence: int | None = None,
                edge_capacity: int | None = None, face_capacity: int | None = None,
                cell_capacity: int | None = None, neighbour_capacity: int | None = None,
                capacity_factor: float = 1.25, min_cell_capacity: int = 8,
                min_neighbour_capacity: int = 16, as_numpy: bool = False) -> ClothModel:
  """Builds a `ClothModel` from a triangle mesh (host side, NumPy).

  Args:
    vertices: float [V, 3] rest positions, metres.
    faces: int [F, 3].
    params: SimParams (defaults if None).
    vertex_capacity ... face_capacity: pad to these sizes (default: the mesh's own).
    cell_capacity, neighbour_capacity: self-collision capacities; default: the occupancy
      measured on the rest mesh x `capacity_factor` (jax-md style), at least the min_*
      floors (a flat rest mesh under-counts the layers of a fold). A fold that needs more
      sets an overflow bit: see `driver.rollout_with_retry`.
    as_numpy: keep NumPy leaves (for stacking many models cheaply on the host).
  Returns:
    ClothModel (unbatched).
  Raises:
    ValueError naming the problem for a bad mesh, bad params or too small a capacity.
  """
  params = (params or SimParams()).validate()
  model = _assemble(
      _topology(vertices, faces, params), params, vertex_capacity=vertex_capacity,
      edge_valence=edge_valence, bend_valence=bend_valence, exclude_valence=exclude_valence,
      triangle_valence=triangle_valence, edge_capacity=edge_capacity,
      face_capacity=face_capacity, cell_capacity=cell_capacity,
      neighbour_capacity=neighbour_capacity, capacity_factor=capacity_factor,
      min_cell_capacity=min_cell_capacity, min_neighbour_capacity=min_neighbour_capacity)
  return model if as_numpy else jax.tree.map(jnp.asarray, model)


def _mesh_of(item):
  if hasattr(item, "vertices") and hasattr(item, "faces"):
    return np.asarray(item.vertices), np.asarray(item.faces)
  vertices, faces = item
  return np.asarray(vertices), np.asarray(faces)


# Self-collision capacities of padded batches (`build_batch(round_to=...)`) and of
# gen_data's shards are rounded up to a multiple of this, so garments of similar size
# share one compiled program.
COLLISION_QUANTUM = 8


def round_up(n: int, multiple: int) -> int:
  """The least multiple of `multiple` >= n."""
  return -(-int(n) // multiple) * multiple


def grown_capacity(have: int, need: int, growth: float = 1.5, quantum: int = 1) -> int:
  """A self-collision capacity after an overflow: `have` x `growth`, at least 1.25 x the
  measured `need`, rounded up to a multiple of `quantum`."""
  return round_up(max(int(np.ceil(have * growth)), int(np.ceil(need * 1.25))), quantum)


def grown_collision_capacities(model: ClothModel, state, growth: float = 1.5,
                               quantum: int = 1) -> ClothModel:
  """The model with both self-collision capacities grown (`grown_capacity`) to what
  `state` (one cloth or a batch) measured when it overflowed."""
  need_cell = int(np.max(np.asarray(state.max_cell_occupancy)))
  need_nbr = int(np.max(np.asarray(state.max_neighbours)))
  return with_capacity(
      model, cell_capacity=grown_capacity(model.cell_capacity, need_cell, growth, quantum),
      neighbour_capacity=grown_capacity(model.neighbour_capacity, need_nbr, growth, quantum))


def build_batch(meshes: Sequence, params: SimParams | None = None, *,
                capacity_factor: float = 1.25, min_cell_capacity: int = 8,
                min_neighbour_capacity: int = 16, round_to: int | None = None,
                **capacities) -> tuple[ClothModel, np.ndarray]:
  """Pads a list of garments (or (vertices, faces) pairs) to one capacity and stacks them.

  `round_to` (e.g. 256): the vertex, edge and face capacities are rounded up to a
  multiple of it and the self-collision capacities to a multiple of 8, so batches of
  garments of similar size share one compiled program (padding changes no result; the
  valences, which set the edge colouring, are left as measured).

  Returns:
    (model with a leading batch axis B on every array leaf, vertex_mask bool [B, V]).
    `jax.vmap(rollout, in_axes=(0, 0, None or 0))` then simulates all of them.
  """
  if len(meshes) == 0:
    raise ValueError("build_batch: empty list of meshes")
  params = (params or SimParams()).validate()
  # Each mesh's lists are built once; the capacities are the batch's largest.
  topos = [_topology(*_mesh_of(m), params) for m in meshes]
  valences = [t.valences for t in topos]
  collide = [t.collision_capacities(capacity_factor, min_cell_capacity,
                                    min_neighbour_capacity) for t in topos]
  caps = dict(
      vertex_capacity=max(t.v.shape[0] for t in topos),
      **{k: max(val[k] for val in valences) for k in valences[0]},
      edge_capacity=max(len(t.edges) for t in topos),
      face_capacity=max(len(t.f) for t in topos),
      cell_capacity=max(c for c, _ in collide),
      neighbour_capacity=max(n for _, n in collide))
  if round_to is not None:
    if int(round_to) < 1:
      raise ValueError(f"build_batch: round_to must be >= 1, got {round_to}")
    for k in ("vertex_capacity", "edge_capacity", "face_capacity"):
      caps[k] = round_up(caps[k], int(round_to))
    for k in ("cell_capacity", "neighbour_capacity"):
      caps[k] = round_up(caps[k], COLLISION_QUANTUM)
  caps.update({k: v for k, v in capacities.items() if v is not None})
  padded = [_assemble(t, params, **caps) for t in topos]
  model = jax.tree.map(jnp.asarray, stack_models(padded, xp=np))
  return model, np.asarray(model.vertex_mask)


def stack_models(models: Sequence[ClothModel], xp=jnp) -> ClothModel:
  """Stacks models of identical capacities along a new leading batch axis."""
  statics = {(m.cell_capacity, m.neighbour_capacity) for m in models}
  if len(statics) != 1:
    raise ValueError(f"stack_models: models differ in static capacities {statics}")
  return jax.tree.map(lambda *xs: xp.stack(xs), *models)


def with_capacity(model: ClothModel, *, cell_capacity: int | None = None,
                  neighbour_capacity: int | None = None) -> ClothModel:
  """Returns the model with larger self-collision capacities (recompiles its users)."""
  return model.replace(cell_capacity=int(cell_capacity or model.cell_capacity),
                       neighbour_capacity=int(neighbour_capacity or model.neighbour_capacity))
