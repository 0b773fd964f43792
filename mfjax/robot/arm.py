"""The xArm6 model: MJCF loading, mounting on the table, forward kinematics by MJX.

`Arm` holds what does not change (the MJX model, joint limits, site and geom ids); a
`Mount` places an arm's base in the table frame (metres, z up, table at z = 0), so two
arms (one per gripper) share one `Arm` and differ only in their `Mount` (vmap over it).
Joint vectors `q` are the six arm joints [6] in radians, the published joint angles.

  arm = robot.load_arm()
  mounts = robot.default_mounts()            # Mount with pos [2, 3], yaw [2]
  tip = robot.fingertip(arm, robot.mount_at(mounts, 0), q)   # [3], table frame
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

MJCF_PATH = Path(__file__).resolve().parents[2] / "data" / "robot" / "xarm6.xml"
NUM_JOINTS = 6
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 7))
# Capsules the cloth collides with (the fingers are left out: they close on the cloth).
CLOTH_GEOMS = ("link1", "link2", "link3", "link4", "link5", "link6", "palm")
# Capsules checked against the table (the fingers touch the cloth on the table).
TABLE_GEOMS = ("link2", "link3", "link4", "link5", "link6", "palm")
# xArm6 published maximum joint speed: 180 deg/s on every joint.
JOINT_SPEED_LIMIT = float(np.pi)
# A tool-down configuration above the table in front of the base (radians); the IK's
# default start. Fingertip at about (0.35, 0, 0.15) in the base frame.
HOME_Q = (0.0, -0.2, -1.0, 0.0, 1.2, 0.0)
# Out of the cloth's way: folded up over the base, tool down, fingertip at (0.15, 0, 0.5)
# in the base frame; every link at least 0.2 m above the table and within 0.2 m of the
# base axis towards the table (the closed loop parks an arm without a grasp here).
PARK_Q = (0.0, -0.7744, -1.4127, 0.0, 2.1871, 0.0)
# Clearance between the garment's widest point and an arm's base axis (the base link is
# a 0.06 m capsule): `garment_mounts`.
BASE_CLEARANCE = 0.12


@struct.dataclass
class Mount:
    """Where an arm's base stands in the table frame.

    pos: float32 [3] (or [G, 3] for several arms), base origin, metres.
    yaw: float32 [] (or [G]), rotation of the base about z, radians.
    """

    pos: jax.Array
    yaw: jax.Array

    def rotation(self) -> jax.Array:
        c, s = jnp.cos(self.yaw), jnp.sin(self.yaw)
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                          jnp.stack([z, z, o], -1)], -2)

    def to_table(self, p: jax.Array) -> jax.Array:
        """Base-frame points [..., 3] to the table frame (one mount)."""
        return p @ self.rotation().T + self.pos

    def to_base(self, p: jax.Array) -> jax.Array:
        """Table-frame points [..., 3] to the base frame (one mount)."""
        return (p - self.pos) @ self.rotation()


@struct.dataclass
class Arm:
    """One xArm6 (with gripper) for JAX.

    model: the MJX model (leaves: arrays).
    q_lower, q_upper: float32 [6], joint limits, rad.
    qd_max: float32 [6], joint speed limits, rad/s.
    home: float32 [6], the default start configuration.
    Static: mj_model (the MuJoCo C model, for rendering/host work), fingertip_site,
    flange_site, cloth_geoms / table_geoms (geom ids of the collision capsules), nq.
    """

    model: mjx.Model
    q_lower: jax.Array
    q_upper: jax.Array
    qd_max: jax.Array
    home: jax.Array
    mj_model: mujoco.MjModel = struct.field(pytree_node=False)
    fingertip_site: int = struct.field(pytree_node=False)
    flange_site: int = struct.field(pytree_node=False)
    cloth_geoms: tuple = struct.field(pytree_node=False)
    table_geoms: tuple = struct.field(pytree_node=False)
    nq: int = struct.field(pytree_node=False)


def load_arm(path: str | Path | None = None) -> Arm:
    """Loads the arm MJCF (default `data/robot/xarm6.xml`) and checks what mfjax needs."""
    path = Path(path or MJCF_PATH)
    if not path.is_file():
        raise ValueError(f"load_arm: no MJCF file at {path}")
    m = mujoco.MjModel.from_xml_path(str(path))
    names = [m.joint(i).name for i in range(m.njnt)]
    if tuple(names[:NUM_JOINTS]) != JOINT_NAMES:
        raise ValueError(f"load_arm: {path} must start with joints {JOINT_NAMES}, has {names}")
    ids = {}
    for site in ("fingertip", "flange"):
        ids[site] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
        if ids[site] < 0:
            raise ValueError(f"load_arm: {path} has no site {site!r}")

    def geoms(names):
        out = tuple(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in names)
        bad = [g for g, i in zip(names, out) if i < 0 or m.geom_type[i] != mujoco.mjtGeom.mjGEOM_CAPSULE]
        if bad:
            raise ValueError(f"load_arm: {path} lacks capsule geoms {bad}")
        return out

    lim = np.asarray(m.jnt_range[:NUM_JOINTS], np.float32)
    return Arm(model=mjx.put_model(m), q_lower=jnp.asarray(lim[:, 0]), q_upper=jnp.asarray(lim[:, 1]),
               qd_max=jnp.full(NUM_JOINTS, JOINT_SPEED_LIMIT, jnp.float32),
               home=jnp.asarray(HOME_Q, jnp.float32), mj_model=m,
               fingertip_site=ids["fingertip"], flange_site=ids["flange"],
               cloth_geoms=geoms(CLOTH_GEOMS), table_geoms=geoms(TABLE_GEOMS), nq=m.nq)


def default_mounts(x: float = 0.6, y: float = 0.0) -> Mount:
    """Two arms beside the table, at (-x, y) facing +x and (+x, y) facing -x.

    Arm 0 serves the left half (x < 0), arm 1 the right half (assign contacts with
    `robot.assign_arms`). With x = 0.6 each arm reaches 98.5 % of its half of the box
    |x| <= 0.45, |y| <= 0.5, z in {0, 0.15, 0.3} (0.1 m grid; misses: the far corners at
    x ~ 0, |y| = 0.5); one arm in front of the hem (y = -0.55) reached only ~60 % of the
    box, so the paper's two-gripper stages need two arms. Measured by `plan.reachability`.
    """
    pos = jnp.asarray([[-x, y, 0.0], [x, y, 0.0]], jnp.float32)
    return Mount(pos=pos, yaw=jnp.asarray([0.0, np.pi], jnp.float32))


def garment_mounts(half_width, x: float = 0.6, clearance: float = BASE_CLEARANCE) -> Mount:
    """`default_mounts`, moved out along x for a wide garment: each base stands at
    max(x, half_width + clearance) (a long-sleeve shirt spreads to |x| ~ 0.75 m, over
    where a base at 0.6 m would stand). half_width: float [] or [B] (a batch: pos
    [B, 2, 3], yaw [B, 2]); host or traced."""
    xx = jnp.maximum(x, jnp.asarray(half_width, jnp.float32) + clearance)
    z = jnp.zeros_like(xx)
    pos = jnp.stack([jnp.stack([-xx, z, z], -1), jnp.stack([xx, z, z], -1)], -2)
    yaw = jnp.stack([z, z + np.pi], -1).astype(jnp.float32)
    return Mount(pos=pos.astype(jnp.float32), yaw=yaw)


# Where the bases stand along the garment (y), as a fraction of its extent from the hem
# (`outline_mounts`): the two-gripper side folds grasp a cuff and the hem corner of one
# side, so both arms must reach across the garment's lower half.
MOUNT_Y_FRACTION = 0.45


def outline_mounts(vertices, y_fraction: float = MOUNT_Y_FRACTION,
                   clearance: float = BASE_CLEARANCE) -> Mount:
    """Two bases beside each garment, fitted to its outline (host, NumPy).

    Each base stands at y = y_min + y_fraction * (y_max - y_min) of the garment (its
    hem at y_min), facing it, on its side (-x for arm 0, +x for arm 1) as near as it can
    while every vertex of that side stays `clearance` (m, table plane) from the base's
    axis. A T-shirt's sleeves spread wider than its torso: a base beside the torso,
    below the sleeves, stands ~0.2 m nearer the middle than one beside the cuffs, so
    each arm reaches the other side's hem corner and cuff (the side folds are
    two-gripper stages: cuff and hem corner of one side). Measured on the grasp paths
    of the floating grippers' closed-loop folds of 6 short-sleeve garments (IK start
    and warm-started joint path per grasp, best assignment): bases at
    x = +-max(0.6, half width + 0.12) on the garment's middle line (the previous rule)
    left 10 of 36 grasps unreachable; y_fraction 0.45, clearance 0.12: none, and 6
    unreachable waypoints of 1440 (0.35: 1 grasp, 30 waypoints; nearer the hem, the
    bottom-up fold's path runs away from the bases; nearer the neck, it passes beside
    them). Closed loop with the arms, 12 short-sleeve garments at resolution 600 (CPU):
    no grasp skipped (previous rule: 11 skipped on 6 of them), arm success 11/12 vs
    floating 10/12, agreement 9/12; the bottom-up fold's hem corners still pass within
    0.04-0.11 m of a base's axis on some garments (unreachable waypoints). Clearance
    0.18 (bases ~6 cm further out): 6 grasps skipped, 67 unreachable waypoints instead
    of 306, agreement 10/12.

    Args:
      vertices: a sequence of B arrays [V_b, 3] (or [V_b, 2]), table frame.
    Returns:
      Mount with pos float32 [B, 2, 3], yaw float32 [B, 2].
    """
    pos = []
    for v in vertices:
        xy = np.asarray(v, np.float64)[:, :2]
        if xy.ndim != 2 or xy.shape[0] == 0 or not np.all(np.isfinite(xy)):
            raise ValueError("outline_mounts: each garment needs finite vertices [V, 2 or 3]")
        y0, y1 = xy[:, 1].min(), xy[:, 1].max()
        yb = y0 + y_fraction * (y1 - y0)
        row = []
        for side in (-1.0, 1.0):
            x = np.maximum(side * xy[:, 0], 0.0)
            dy = xy[:, 1] - yb
            near = np.abs(dy) < clearance
            xb = float(np.max(x[near] + np.sqrt(clearance ** 2 - dy[near] ** 2))) if near.any() else clearance
            row.append([side * xb, yb, 0.0])
        pos.append(row)
    pos = np.asarray(pos, np.float32).reshape(-1, 2, 3)
    yaw = np.broadcast_to(np.asarray([0.0, np.pi], np.float32), pos.shape[:2])
    return Mount(pos=jnp.asarray(pos), yaw=jnp.asarray(yaw))


def mount_at(mounts: Mount, i: int) -> Mount:
    """Mount i of a batch of mounts."""
    return jax.tree.map(lambda a: a[i], mounts)


def mjx_kinematics(arm: Arm, q: jax.Array) -> mjx.Data:
    """`mjx.kinematics` at joint angles q [6] (fingers open), base frame: the reference
    `frames` is tested against (it compiles to a much larger program: ~9 s on 2 cores)."""
    qpos = jnp.zeros(arm.nq, jnp.float32).at[:NUM_JOINTS].set(q.astype(jnp.float32))
    d = mjx.make_data(arm.model).replace(qpos=qpos)
    return mjx.kinematics(arm.model, d)


def _axis_angle(axis, angle):
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(angle), jnp.sin(angle)
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + s * k + (1.0 - c) * (k @ k)


@struct.dataclass
class Frames:
    """World (base-frame) placement of the arm's bodies, sites and geoms.

    body_pos [nbody, 3], body_rot [nbody, 3, 3]; site_pos [nsite, 3], site_rot
    [nsite, 3, 3]; geom_pos [ngeom, 3], geom_rot [ngeom, 3, 3].
    """

    body_pos: jax.Array
    body_rot: jax.Array
    site_pos: jax.Array
    site_rot: jax.Array
    geom_pos: jax.Array
    geom_rot: jax.Array


def _np_quat_to_mat(w):
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(w, np.float64))
    return out.reshape(3, 3)


def frames(arm: Arm, q: jax.Array) -> Frames:
    """Forward kinematics of the arm's tree at joint angles q [6] (fingers open).

    The same numbers as `mjx.kinematics` / MuJoCo's mj_kinematics for this model
    (tested), for a tree of bodies with at most one hinge or slide joint each. The fixed
    offsets (body, joint, site and geom placements of `arm.mj_model`) are constants,
    so the program is ~20x smaller than `mjx.kinematics`'s: IK differentiates it every
    iteration.
    """
    m = arm.mj_model
    qpos = jnp.zeros(arm.nq, jnp.float32).at[:NUM_JOINTS].set(q.astype(jnp.float32))
    pos = [jnp.zeros(3)]
    rot = [jnp.eye(3)]
    for b in range(1, m.nbody):
        par = int(m.body_parentid[b])
        p = pos[par] + rot[par] @ jnp.asarray(m.body_pos[b], jnp.float32)
        r = rot[par] @ jnp.asarray(_np_quat_to_mat(m.body_quat[b]), jnp.float32)
        if m.body_jntnum[b] == 1:
            j = int(m.body_jntadr[b])
            qj = qpos[int(m.jnt_qposadr[j])]
            jpos = jnp.asarray(m.jnt_pos[j], jnp.float32)
            axis = jnp.asarray(m.jnt_axis[j], jnp.float32)
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                rj = _axis_angle(axis, qj)
                p = p + r @ (jpos - rj @ jpos)
                r = r @ rj
            elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                p = p + r @ (axis * qj)
            else:
                raise ValueError(f"frames: body {b} has an unsupported joint type")
        elif m.body_jntnum[b] > 1:
            raise ValueError(f"frames: body {b} has {m.body_jntnum[b]} joints (at most 1)")
        pos.append(p)
        rot.append(r)
    bp, br = jnp.stack(pos), jnp.stack(rot)
    sb, gb = np.asarray(m.site_bodyid), np.asarray(m.geom_bodyid)
    site_r = jnp.asarray(np.stack([_np_quat_to_mat(w) for w in m.site_quat]), jnp.float32)
    geom_r = jnp.asarray(np.stack([_np_quat_to_mat(w) for w in m.geom_quat]), jnp.float32)
    sp = bp[sb] + jnp.einsum("nij,nj->ni", br[sb], jnp.asarray(m.site_pos, jnp.float32))
    gp = bp[gb] + jnp.einsum("nij,nj->ni", br[gb], jnp.asarray(m.geom_pos, jnp.float32))
    return Frames(body_pos=bp, body_rot=br, site_pos=sp, site_rot=br[sb] @ site_r,
                  geom_pos=gp, geom_rot=br[gb] @ geom_r)


def fingertip_pose(arm: Arm, mount: Mount, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(position [3], rotation [3, 3]) of the fingertip site in the table frame.

    The rotation's third column is the tool axis (it points from the flange to the tip).
    """
    f = frames(arm, q)
    r = mount.rotation()
    return mount.to_table(f.site_pos[arm.fingertip_site]), r @ f.site_rot[arm.fingertip_site]


def fingertip(arm: Arm, mount: Mount, q: jax.Array) -> jax.Array:
    """Fingertip position [3] in the table frame."""
    return fingertip_pose(arm, mount, q)[0]


def flange_pose(arm: Arm, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(position [3], rotation [3, 3]) of the flange (the DH frame 6) in the base frame."""
    f = frames(arm, q)
    return f.site_pos[arm.flange_site], f.site_rot[arm.flange_site]


def clip_to_limits(arm: Arm, q: jax.Array) -> jax.Array:
    return jnp.clip(q, arm.q_lower, arm.q_upper)
