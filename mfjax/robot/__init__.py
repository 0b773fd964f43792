"""A uFactory xArm6 in MuJoCo MJX executing the folds (one arm per gripper).

  arm = robot.load_arm()                    # data/robot/xarm6.xml
  mounts = robot.default_mounts()           # two arms beside the table
  res = robot.solve_ik(arm, robot.mount_at(mounts, 0), target)   # one target, jit/vmap it
  path = robot.plan_joint_path(arm, mount, waypoints, q0, dt)    # [k, 3] -> q [k, 6]
  pos, paths, q_end = robot.execute_waypoints(arm, mounts, way, q0, active, dt)  # [G, k, 3]
  setup = robot.make_arm_setup(vertices=[g.vertices])   # the closed loop's arms (robot/loop.py)
  p0, p1, r = robot.capsules(arm, mount, q); x = robot.push_out_of_capsules(x, p0, p1, r)
"""

from mfjax.robot.arm import (HOME_Q, JOINT_SPEED_LIMIT, MJCF_PATH, PARK_Q, Arm, Frames, Mount,
                             clip_to_limits, default_mounts, fingertip, fingertip_pose,
                             flange_pose, frames, garment_mounts, load_arm, mjx_kinematics,
                             mount_at, outline_mounts)
from mfjax.robot.capsules import camera_capsules, capsule_mesh, capsules, closest_on_segments, push_out_of_capsules, table_clearance
from mfjax.robot.coupling import (apply_capsules, arm_capsules, interpolate_joint_path,
                                   rollout_with_arms, split_model,
                                   step_with_arms, step_with_capsules)
from mfjax.robot.dh import XARM6_DH, XARM6_LIMITS_DEG, dh_forward
from mfjax.robot.dynamics import init_data, track_joint_path
from mfjax.robot.ik import IKResult, aimed_starts, solve_ik, solve_ik_multistart
from mfjax.robot.loop import (ArmSetup, ArmTrace, SegmentStats, execute_segment, fingertips, park_target,
                              make_arm_setup, retreat, start_stage)
from mfjax.robot.plan import (JointPath, assign_arms, execute_waypoints, plan_joint_path,
                              reach_start, reachability, workspace_grid)

__all__ = [
    "Arm", "Mount", "Frames", "IKResult", "JointPath", "HOME_Q", "JOINT_SPEED_LIMIT",
    "MJCF_PATH", "XARM6_DH", "XARM6_LIMITS_DEG", "load_arm", "default_mounts", "mount_at",
    "frames", "mjx_kinematics", "fingertip", "fingertip_pose", "flange_pose", "clip_to_limits",
    "dh_forward", "solve_ik", "solve_ik_multistart", "aimed_starts", "plan_joint_path", "reach_start",
    "execute_waypoints", "assign_arms", "reachability", "workspace_grid", "capsules",
    "push_out_of_capsules", "camera_capsules", "closest_on_segments", "table_clearance", "init_data",
    "track_joint_path", "apply_capsules", "arm_capsules", "step_with_arms", "rollout_with_arms",
    "step_with_capsules", "split_model", "interpolate_joint_path", "capsule_mesh",
    "PARK_Q", "garment_mounts", "outline_mounts", "ArmSetup", "ArmTrace", "SegmentStats", "make_arm_setup", "fingertips",
    "start_stage", "execute_segment", "retreat", "park_target",
]
