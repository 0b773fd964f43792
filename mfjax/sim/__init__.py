"""XPBD cloth simulator: jit-compilable, vmappable, with table friction, self-collision and
grasping. Usage (one garment; vmap both for a batch, see `build_batch`):

  model = sim.build_model(garment.vertices, garment.faces, sim.SimParams())
  state = sim.init(model)
  state, frames = jax.jit(sim.rollout)(model, state, controls)
  if sim.check_overflow(state): ...  # or use sim.rollout_with_retry
"""

from mfjax.sim.driver import init_batch, rollout_with_retry
from mfjax.sim.grasp import grasped_vertex_ids
from mfjax.sim.model import ClothModel, build_batch, build_model, mesh_edges, stack_models, with_capacity
from mfjax.sim.params import SimParams
from mfjax.sim.state import (CELL_OVERFLOW, NEIGHBOUR_OVERFLOW, NONFINITE, OVERFLOW_BITS,
                             SKIN_EXCEEDED, ClothState, Control, check_overflow, describe_errors,
                             init)
from mfjax.sim.step import rollout, step
from mfjax.sim.stretch import edge_strain
from mfjax.sim.meshes import grid_cloth, two_layer_cloth

__all__ = [
    "SimParams", "ClothModel", "ClothState", "Control", "build_model", "build_batch",
    "stack_models", "with_capacity", "init", "init_batch", "step", "rollout", "rollout_with_retry",
    "check_overflow", "describe_errors", "grasped_vertex_ids", "edge_strain", "mesh_edges",
    "grid_cloth", "two_layer_cloth", "CELL_OVERFLOW", "NEIGHBOUR_OVERFLOW", "NONFINITE",
    "SKIN_EXCEEDED", "OVERFLOW_BITS",
]
