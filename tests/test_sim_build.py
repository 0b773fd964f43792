"""The host-side model builders (vectorised NumPy) against plain-loop references.

The references below walk the mesh face by face and vertex by vertex in Python, the
obvious way; the builders must produce the same lists in the same order, since slot order
sets the solver's summation order.
"""

import numpy as np
import pytest

from mfjax import sim
from mfjax.garments import sample_garments
from mfjax.sim import bending, collision, model as model_mod, tether


def _loop_bending_pairs(faces):
  opposite = {}
  for tri in faces.tolist():
    for k in range(3):
      a, b, c = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
      opposite.setdefault((min(a, b), max(a, b)), []).append(c)
  pairs = {(min(o[i], o[j]), max(o[i], o[j])) for o in opposite.values()
           for i in range(len(o)) for j in range(i + 1, len(o)) if o[i] != o[j]}
  return np.array(sorted(pairs), np.int64).reshape(-1, 2)


def _loop_incident(vertices, faces):
  rows = [[] for _ in range(len(vertices))]
  for tri in faces.tolist():
    for k in range(3):
      rows[tri[k]].append((tri[(k + 1) % 3], tri[(k + 2) % 3]))
  return rows


def _loop_rings(adj, rings):
  out = []
  for i in range(len(adj)):
    seen, frontier = {i}, [i]
    for _ in range(rings):
      nxt = []
      for a in frontier:
        for b in adj[a]:
          if b not in seen:
            seen.add(b)
            nxt.append(b)
      frontier = nxt
    out.append(sorted(seen - {i}))
  return out


def _meshes():
  yield sim.two_layer_cloth(6, 5, 0.02)[:2]
  yield sim.grid_cloth(7, 4, 0.03)
  for cat in ("short-sleeve", "pants", "long-sleeve"):
    g = sample_garments(2, cat, 1, resolution=300)[0]
    yield np.asarray(g.vertices), np.asarray(g.faces)
  # A non-manifold fan: three triangles on one edge (every opposite pair bends).
  v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1.0]])
  yield v, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])


@pytest.mark.parametrize("mesh", list(_meshes()), ids=lambda m: f"{len(m[0])}v")
def test_builders_equal_the_loop_references(mesh):
  v, f = mesh
  f = np.asarray(f, np.int64)
  np.testing.assert_array_equal(bending.bending_pairs(f), _loop_bending_pairs(f))

  cap = len(v) + 3  # (padding rows too)
  nbr, length, mask = tether.incident_triangles(v, f, cap)
  ref = _loop_incident(v, f)
  assert nbr.shape[1] == max(len(r) for r in ref)
  for c in range(cap):
    row = ref[c] if c < len(v) else []
    assert mask[c].sum() == len(row)
    assert [tuple(p) for p in nbr[c, :len(row)].tolist()] == row
    assert np.all(nbr[c, len(row):] == c) and np.all(length[c, len(row):] == 1.0)
    for s, (a, b) in enumerate(row):
      want = [np.linalg.norm(v[a] - v[b]), np.linalg.norm(v[a] - v[c]), np.linalg.norm(v[b] - v[c])]
      np.testing.assert_allclose(length[c, s], want, rtol=1e-6)

  edges = sim.mesh_edges(f)
  adj = [[] for _ in range(len(v))]
  for a, b in edges.tolist():
    adj[a].append(b)
    adj[b].append(a)
  indptr, indices = model_mod._pair_lists(edges, len(v))
  assert [indices[indptr[i]:indptr[i + 1]].tolist() for i in range(len(v))] == adj
  for rings in (1, 2, 3):
    assert collision.exclusion_lists(adj, rings) == _loop_rings(adj, rings)

  width = max(len(r) for r in adj) + 2
  out, m = model_mod._pad_csr(indptr, indices, cap, width, fill_self=True)
  for i in range(cap):
    row = adj[i] if i < len(v) else []
    assert out[i, :len(row)].tolist() == row and np.all(out[i, len(row):] == i)
    assert m[i].tolist() == [True] * len(row) + [False] * (width - len(row))
  out, _ = model_mod._pad_csr(indptr, indices, cap, width, fill_self=False)
  assert np.all(out[len(v):] == -1)


def test_build_batch_pads_each_garment_as_build_model_does():
  garments = sample_garments(4, "no-sleeve", 3, resolution=300)
  batch, mask = sim.build_batch(garments, round_to=64)
  caps = dict(vertex_capacity=batch.rest_positions.shape[1],
              edge_valence=batch.edge_nbr.shape[2], bend_valence=batch.bend_nbr.shape[2],
              exclude_valence=batch.exclude_nbr.shape[2], triangle_valence=batch.tri_nbr.shape[2],
              edge_capacity=batch.edges.shape[1], face_capacity=batch.faces.shape[1],
              cell_capacity=batch.cell_capacity, neighbour_capacity=batch.neighbour_capacity)
  assert caps["vertex_capacity"] % 64 == 0 and batch.cell_capacity % 8 == 0
  for i, g in enumerate(garments):
    alone = sim.build_model(g.vertices, g.faces, as_numpy=True, **caps)
    for name in ("rest_positions", "inv_mass", "edge_nbr", "edge_rest", "bend_nbr",
                 "colour_nbr", "colour_rest", "exclude_nbr", "tri_nbr", "tri_len", "faces"):
      np.testing.assert_array_equal(np.asarray(getattr(batch, name))[i], getattr(alone, name),
                                    err_msg=name)
    assert mask[i].sum() == g.num_vertices
  with pytest.raises(ValueError, match="edge_valence"):
    sim.build_model(garments[0].vertices, garments[0].faces, edge_valence=2)
