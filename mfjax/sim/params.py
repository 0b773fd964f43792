"""Physical and numerical parameters of the XPBD cloth simulator.

Every float is a traced leaf (changing it does not recompile, and `jax.grad` can flow into
it); the loop counts are static (`pytree_node=False`: changing one recompiles).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from mfjax.sim_options import STRETCH_KERNELS, STRETCH_SOLVERS


@struct.dataclass
class SimParams:
  """Simulation parameters, SI units.

  Defaults are tuned for cotton-like two-layer garments meshed at edge lengths of about
  1-2.5 cm: a T-shirt dropped from 10 cm settles flat in well under 1 s. Held by one
  shoulder it hangs with a max edge strain of 2.4 % with the default Gauss-Seidel solver at
  a 3.4 cm edge length (4.7 % at 2 cm; the Jacobi solver: 10.5 % and 15.9 %; see
  tests/test_sim_garment.py).

  Attributes:
    dt: seconds per `step` (one recorded frame), e.g. 1/60.
    substeps: XPBD substeps per step (static). Small steps (Macklin et al. 2019): many
      substeps with one iteration each converge better than few substeps with many.
    iterations: constraint iterations per substep (static).
    collision_every: substeps between two checks of the self-collision neighbour list
      (static); `substeps` must be divisible by it. The list is kept in the state and
      rebuilt at a check only when a vertex could otherwise move more than skin / 2
      (relative to the garment's mean motion) before the next check.
    tether_iterations: geodesic-distance sweeps per step for the tethers of held vertices
      (static; 0 disables tethers). A sweep advances the distance front by about one edge.
    contact_passes: alternating self-collision / table passes per iteration (static).
    stretch_solver: "gauss_seidel" (edge-coloured Gauss-Seidel sweeps, the default) or
      "jacobi" (averaged Jacobi over each vertex's incident edges: about 1.5x cheaper on
      the CPU, but a hanging T-shirt stretches ~10 % instead of ~2.4 %, see
      tests/test_sim_garment.py) (static).
    gauss_seidel_sweeps: coloured sweeps of the stretch constraints per iteration when
      stretch_solver is "gauss_seidel" (static; bending stays one Jacobi pass).
    stretch_kernel: how the Gauss-Seidel sweeps run (static): "xla" (one XLA pass per
      colour), "pallas" (all sweeps of a substep and the bending pass in one Pallas kernel
      per garment, `stretch_kernel.coloured_sweeps`: the same arithmetic, equal results on
      an H100, and the XLA passes' gradient; off a GPU it runs in Pallas's slow
      interpreter) or "auto" (the default: "pallas" when JAX's default back end is a GPU,
      else "xla"; `stretch_kernel.uses_kernel`).
    gravity: float32 [3], m/s^2.
    density: kg/m^2 of one cloth layer (cotton about 0.15-0.2).
    stretch_compliance: XPBD compliance of the edge (stretch and shear) constraints, m/N.
      0 is inextensible up to the solver's convergence.
    compression_compliance: compliance of compressed edges in the Gauss-Seidel solver,
      m/N (PBD-style, see `stretch.coloured_sweep`): cloth buckles below the mesh's
      resolution instead of resisting compression, and a soft compression keeps the stiff
      tension of Gauss-Seidel from standing folds up or popping (0: as stiff as tension;
      then 4 sweeps hang at 2.5 % but folds hit the speed clamp, see
      tests/test_sim_garment.py). Unused by the Jacobi solver.
    bend_compliance: XPBD compliance of the bending constraints (a distance constraint
      between the two vertices opposite a shared edge), m/N. Larger is softer.
    relaxation: Jacobi over-relaxation factor omega; each vertex moves by omega times the
      average of its constraint corrections (stable for omega < 2).
    damping: velocity damping rate, 1/s (v *= exp(-damping * h) every substep).
    max_speed: speed clamp, m/s; exceeding it sets the instability error bit.
    table_height: z of the table plane, m (vertices are kept at z >= table_height).
    friction_static: static Coulomb coefficient of the table.
    friction_kinetic: kinetic Coulomb coefficient of the table.
    collision_distance: self-collision thickness, m: non-excluded vertex pairs are kept at
      least this far apart. Keep it at 0.6-1.0 x the rest edge length so a vertex cannot
      slip between the three vertices of a triangle.
    collision_skin: extra radius of the neighbour search, m: the list holds all pairs
      within collision_distance + skin, valid while no vertex moves more than skin / 2
      since it was built (else the skin error bit is set).
    self_friction: Coulomb coefficient between touching cloth layers (static = kinetic).
    grasp_radius: a gripper turning on grabs the free vertices within this distance, m.
  """

  dt: float = 1.0 / 60.0
  substeps: int = struct.field(pytree_node=False, default=15)
  iterations: int = struct.field(pytree_node=False, default=1)
  collision_every: int = struct.field(pytree_node=False, default=5)
  tether_iterations: int = struct.field(pytree_node=False, default=2)
  contact_passes: int = struct.field(pytree_node=False, default=1)
  stretch_solver: str = struct.field(pytree_node=False, default="gauss_seidel")
  gauss_seidel_sweeps: int = struct.field(pytree_node=False, default=2)
  stretch_kernel: str = struct.field(pytree_node=False, default="auto")
  gravity: jnp.ndarray = struct.field(default_factory=lambda: jnp.array([0.0, 0.0, -9.81], jnp.float32))
  density: float = 0.18
  stretch_compliance: float = 0.0
  compression_compliance: float = 0.2
  bend_compliance: float = 0.3
  relaxation: float = 1.0
  damping: float = 1.0
  max_speed: float = 8.0
  table_height: float = 0.0
  friction_static: float = 0.6
  friction_kinetic: float = 0.5
  collision_distance: float = 0.012
  collision_skin: float = 0.006
  self_friction: float = 0.4
  grasp_radius: float = 0.02

  def validate(self) -> "SimParams":
    """Raises ValueError naming the first bad field; returns self."""
    if (int(self.substeps) < 1 or int(self.iterations) < 1 or int(self.collision_every) < 1
        or int(self.tether_iterations) < 0 or int(self.contact_passes) < 1):
      raise ValueError(
          f"SimParams: substeps ({self.substeps}), iterations ({self.iterations}) and "
          f"collision_every ({self.collision_every}) must be >= 1")
    if self.stretch_solver not in STRETCH_SOLVERS:
      raise ValueError(f"SimParams.stretch_solver must be one of {STRETCH_SOLVERS}, got "
                       f"{self.stretch_solver!r}")
    if self.stretch_kernel not in STRETCH_KERNELS:
      raise ValueError(f"SimParams.stretch_kernel must be one of {STRETCH_KERNELS}, got "
                       f"{self.stretch_kernel!r}")
    if int(self.gauss_seidel_sweeps) < 1:
      raise ValueError(f"SimParams.gauss_seidel_sweeps must be >= 1, got "
                       f"{self.gauss_seidel_sweeps}")
    if int(self.substeps) % int(self.collision_every):
      raise ValueError(
          f"SimParams: substeps ({self.substeps}) must be divisible by collision_every "
          f"({self.collision_every})")
    positive = ("dt", "density", "max_speed", "collision_distance", "grasp_radius")
    for name in positive:
      v = float(getattr(self, name))
      if not v > 0.0:
        raise ValueError(f"SimParams.{name} must be > 0, got {v}")
    nonneg = ("stretch_compliance", "compression_compliance", "bend_compliance", "damping",
              "friction_static", "friction_kinetic", "collision_skin", "self_friction")
    for name in nonneg:
      v = float(getattr(self, name))
      if not v >= 0.0:
        raise ValueError(f"SimParams.{name} must be >= 0, got {v}")
    if not 0.0 < float(self.relaxation) < 2.0:
      raise ValueError(f"SimParams.relaxation must be in (0, 2), got {self.relaxation}")
    if jnp.shape(self.gravity) != (3,):
      raise ValueError(f"SimParams.gravity must have shape (3,), got {jnp.shape(self.gravity)}")
    return self

  @property
  def substep_dt(self):
    return self.dt / self.substeps
