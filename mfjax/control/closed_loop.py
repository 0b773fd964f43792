"""Closed-loop folding: observe -> plan (trajectory CVAE) -> act (contact model) -> repeat.

For each fold stage the loop observes the garment's point cloud (fixed mesh vertex ids,
2048 points), generates the stage's future trajectory with the CVAE, takes the frame
`replan_frames` ahead as the sub-goal, picks the grasp(s) with the contact ensemble, and
executes `replan_frames` frames in the simulator before it observes and plans again. A
grasp round ends when the plan predicts (almost) no more motion or after `max_replans`;
the grippers then let go and the cloth settles. The loop then looks again: while a fresh
plan of the stage still moves the cloth a lot (`LoopConfig.regrasps`, `regrasp_motion`),
the stage grasps anew and runs another round.

Execution of one segment: a gripper closes on the chosen contact and follows the planned
path of that point for `replan_frames` frames, its end point turned towards the contact
model's direction (the plan's path shape — its lift — is kept). Later segments of a stage
keep the same grasp (MetaFold's rule) and follow the new plan of the held point.
With `LoopConfig.grasp_stack` (off by default: see its note) the gripper pinches the
whole cloth stack at the contact, as the dataset's bottom-up grasps do: it closes at the
contact's xy at half the height of the observed stack there (not at the observed point,
which may lie on the top layer alone or on the bottom one), and it moves so that the
held point follows its plan.

Everything is one pure function of one garment (`fold_closed_loop`); `jit` it, and `vmap`
it over garments for an evaluation. Consecutive stages of one gripper count are one
`lax.scan` over stages (a stage's kind is a traced flag), so a three-stage fold traces and
compiles its stage body (CVAE, contact ensemble, simulator) once, not three times. The
ablations of the paper's Table III are switches of `LoopConfig` (all static).

Hardware switches (`LoopConfig.robot`, `.observe`): with `robot="arm"` two xArm6 arms
execute the grippers' waypoints (`mfjax.robot.loop`: arms assigned at a stage's first
plan, IK joint paths within joint and speed limits, the simulator's grippers at the arms'
fingertips, the links collision capsules for the cloth, unreachable grasps skipped and
every unreachable / colliding waypoint counted); with `observe="camera"` each plan sees
the partial point cloud of a top-down D435 (`mfjax.perception.observe`) instead of fixed
vertex ids (with the arms, their links and fingers hide the garment under them), and a
held grasp is the observed point nearest its gripper.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mfjax import geometry, sim
from mfjax.control import contact as contact_sel
from mfjax.folding.plans import PLACE_RADIUS, FoldTiming, pinch_point
from mfjax.models import trajectory_cvae

MODES = ("full", "next_step", "no_contact", "open_loop")
ROBOTS = ("floating", "arm")
OBSERVATIONS = ("vertices", "camera")


@struct.dataclass
class LoopConfig:
    """Static settings of the closed loop.

    replan_frames: frames executed per plan: 15 (the paper's is 10; Table III's ablations
      are 5, 10 and 15). Session 18 chose 15 on a validation draw of garments (seed 4321,
      32 per cell, CPU), where it raised pants from 0.84 / 0.75 (held-out / zero-shot) to
      0.91 / 0.84 and long-sleeve from 0.91 / 0.91 to 0.97 / 0.97, with no-sleeve 1.00 /
      1.00 and short-sleeve 1.00 / 0.97. Fewer, longer segments carry more of each plan
      out before the CVAE re-plans from a mid-fold state, which it sees in training only
      as frames of the oracle's folds; with floating grippers nothing slips, so closing
      the loop less often costs little here. At resolution 2000 (session 34, 32 held-out
      pants, CPU): test draw (seed 1234) 15 frames 0.91, 10 frames 0.81, 5 frames 0.50;
      validation draw (seed 4321) 15 frames 0.84, 20 frames (2 plans) 0.78. Session 42
      (the plan-following shipped loop, one H200, 64 pants a cell, against it in the same
      process): 20 frames with 2 plans gained 4 garments and lost 10 (held-out and
      zero-shot validation draws).
    max_replans: plans per grasp round at most (a round is `max_replans * replan_frames`
      frames at most, before its settle; `replans_for` gives the count that keeps a round
      about 40 frames long: 3 at 15 frames, 4 at 10, 8 at 5; see `regrasps`). Four
      plans of 15 frames scored the default's 0.84 on session 34's validation pants
      (resolution 2000), their misses at rectangularity 0.61-0.67 instead of the area bound.
      Session 42 (the plan-following shipped loop, where a fourth plan finishes the second
      plan; one H200, 64 pants a cell, same process): 9 garments gained, 12 lost over two
      held-out and two zero-shot cells.
    settle_frames: frames after each release. Session 35 (validation draw, seed 4321, 32
      held-out pants, resolution 2000, CPU): 12 instead of 6 lowered pants from 0.84 to
      0.72 (four more shorts lost, none gained). Session 43 (the plan-following shipped
      loop, one H200, 64 held-out pants of the validation draw, same process): 12 folded
      60 against 61 (1 gained, 2 lost).
    steps_per_frame: simulator steps per dataset frame (as in the dataset: 6). Slower
      execution folded more of the smallest zero-shot shorts on the CPU (session 42: 12
      steps 6 of 11, 9 steps 4, against 1), but lost on the GPU's whole cells (session 43,
      one H200, 64 pants a cell, against the shipped loop in the same process: 12 steps
      gained 13 and lost 22 over three zero-shot draws and one held-out draw, and folded 3
      of those 11 shorts against the shipped loop's 5 there).
    mode: "full"; "next_step" (plan only the next frame); "no_contact" (random contacts
      among the most-moving points: the paper's w/o MF); "open_loop" (plan once per stage).
    num_samples: contact-ensemble size. 320 instead of 160 folded session 35's validation
      pants (as for settle_frames) exactly as 160, garment for garment: the selection
      picks the same contacts from the larger ensemble.
    done_motion: metres; a stage is done when the plan moves no point more than this.
      0.01 instead of 0.02 scored the default's 0.84 on the same pants (the same five
      shorts missed; 25 of 32 folds unchanged).
    robot: "floating" (grippers go where they are told) or "arm" (two xArm6 execute them;
      `fold_closed_loop` then needs `arm_setup`).
    observe: "vertices" (fixed mesh vertex ids) or "camera" (a rendered partial cloud;
      needs `camera`).
    arm_splits: capsule push-outs of the cloth per simulator step (divides the substeps).
    camera_tile: raster tile (pixels) of the camera's z-buffer (`perception.tile_for`).
    grasp_stack: close each gripper at half the observed stack height at its contact's xy
      (`folding.plans.STACK_RADIUS`), so it holds every layer there as the oracle's
      grasps do; off (the default): at the observed point itself. Session 9 measured it
      on the shipped models (16 garments per cell): pants held-out 0.62 -> 0.75, but the
      mean over the 8 cells of 4 categories x held-out / zero-shot fell 0.88 -> 0.85.
      "bottom_up": only in the bottom-up stages (those `fold_closed_loop`'s
      `stage_lower_half` flags, as `StagePlan.lower_half` does: their first grasp is
      restricted to the lower half), where the oracle's grasps go through all layers; the
      side folds grasp the observed point (every shipped stage uses two grippers, so the
      stage's kind, not its gripper count, decides). At resolution 2000 "bottom_up" scored
      the default's 0.84 on session 34's validation pants (one miss folded, one lost).
      Session 42 (the plan-following shipped loop, one H200, 64 pants a cell, same
      process): "bottom_up" gained 11 and lost 9 over one held-out and three zero-shot
      cells.
    contact_primary_motion: at least one contact of a stage's grasp among the points its
      plan moves at least this fraction of the most (`SelectionConfig.primary_min_motion`;
      0 turns it off). Session 10 found the shipped contact model grasping a long
      sleeve's shoulder (on the fold line, so nothing folded) instead of its cuff; with
      0.5, long-sleeve success went 0.75 -> 0.81 held-out and 0.88 -> 0.94 zero-shot,
      the other six cells unchanged (16 garments per cell, CPU). At 0.8 session 34's
      validation pants (resolution 2000) folded exactly as at 0.5, garment for garment.
    finish_plan: mode "full" only: the stage's last plan (the max_replans-th) is executed
      to its end (its M frames resampled to replan_frames) instead of its first
      replan_frames frames. Were each plan to spread what is left of a stage over its M
      frames, R plans of k frames would leave (1 - k / M)^R of it undone (6 % at 10
      frames and 4 plans), and nearly every stage runs to the cap; but the CVAE is trained from
      random start frames too (`TrainConfig.max_start_frame`), and session 16 measured
      this no better (pants 0.84 -> 0.81, long-sleeve 0.91 -> 0.78 held-out, 32
      garments per cell, CPU), so it is off.
    replan_tolerance: metres; 0 (the default): every segment executes a new plan. Above
      0, a segment re-plans only when the observed cloud has left the plan it is
      executing (mean point distance from the plan's frame for this moment above the
      tolerance) or that plan has no frames left; otherwise it executes the plan's next
      `replan_frames` frames (mode "full" with fixed vertex ids only). Session 19, pants
      on the validation draw (seed 4321, 32 garments per cell, CPU), held-out / zero-shot:
      0 (re-plan always) 0.91 / 0.84, 0.05 m 1.00 / 0.75, 1000 m (keep the first plan
      while it lasts) 1.00 / 0.69: the first plan from the flat garment folds in-range
      shapes better unchanged, re-plans rescue out-of-range ones; no tolerance beat
      re-planning always on both, so it is off. A tuple gives one tolerance per stage
      (its length the stage count; 0 for a stage that re-plans every segment). Session
      20, same draw: 0.02 m 0.88 / 0.75; pants' leg fold kept and its bottom-up fold
      re-planned, (1000, 0), 0.94 / 0.69; the other way round, (0, 1000), 0.81 / 0.88:
      re-planning the leg fold is what zero-shot pants need.
      Session 42 (one H200, 64 pants a cell, each against the shipped 1000 in the same
      process, one held-out and three zero-shot cells): (1000, 0.05) gained 3 and lost 3,
      0.05 everywhere 6 / 6, (1000, 0.1) 1 / 0.
      With 1000 m a grasp round executes its first plan to its end (20 frames, then its
      last frame held for the rest of the segment), plans once more, and may regrasp:
      the open loop plus a re-plan at the plan's horizon. Session 40 (the session-38
      CVAE, resolution 2000, the validation draw's 64 held-out pants in one batch, CPU):
      61 against the default's 58 (four shorts gained, one lost), zero-shot pants 47
      against 46 (seven gained, six lost); on one H100 the open
      loop itself folded 182 against the default's 176 of 192 held-out pants over three
      draws. Session 41 (one H100, every cell of both settings in one session, 64 garments
      a cell), 1000 against 0: pants held-out 62 / 59, 59 / 60, 62 / 57 on the validation,
      third and test draws (183 / 176 of 192; 12 garments gained, 5 lost), zero-shot 51 /
      45, 55 / 48, 53 / 50 (159 / 143 of 192; 26 gained, 10 lost, two-sided sign test
      p = 0.01); the tops, test draw, held-out no-sleeve 64 / 63, short- and long-sleeve
      64 / 64, zero-shot no-sleeve 64 / 62, short-sleeve 60 / 63 (and 63 / 61 on the
      third draw), long-sleeve 62 / 64: 441 / 441 of 448; long-sleeve zero-shot on the
      third draw 64 / 61 (one batch, CPU). So the shipped loop sets 1000
      (`cli.SHIPPED_REPLAN_TOLERANCE`: `experiments.fold`'s default, `experiments.evaluate`'s
      main row); this default stays 0, the re-planning loop the other modes and the
      camera observation share.
    regrasps: extra grasp rounds a stage may run (default 1; 0: one round). After a
      round's release and settle the loop observes and plans the stage once more; while
      that plan still moves some point more than `regrasp_motion`, the stage grasps anew
      (a fresh contact selection, its first plan's grasp rule) and runs another round of
      up to `max_replans` plans, release and settle, at most `regrasps` times. Rounds not
      run repeat the stage's final state in the trace, so every stage keeps
      `frames_per_stage` frames. Not with mode "open_loop" (a later round observes and
      plans again). Session 24 (test draw, seed 1234, 32 held-out pants, resolution 600,
      CPU): after the loop's bottom-up fold a fresh plan moves some point 1.0-1.2 m in
      the four garments that miss on area (the grippers carried one leg and left the
      other on the table), at most 0.59 m in the 26 successes; a second round folds all
      four. With 1 (the default), pants went 0.91 / 0.84 -> 0.97 / 0.84 (held-out /
      zero-shot) on the validation draw (seed 4321) and 0.81 / 0.81 -> 0.94 / 0.88 on the
      test draw; every top's cell measured stayed as it was (32 garments a cell).
    regrasp_motion: metres; the plan motion above which a stage grasps again (`regrasps`;
      between the misses' 1.0 m and the successes' 0.6 m above).
    regrasp_length: with `regrasps`, the threshold is also at most this fraction of the
      garment's length (the y extent of its first observation, waist or collar to hem);
      0.8 by default (session 26), 0 turns it off. Shorts are 0.36-0.50 m long, so
      their plans never pass 0.8 m. Session 26 (CPU, resolution 600, 32 garments a cell,
      the same keys with and without): validation zero-shot pants 0.84 -> 0.97 (four
      misses folded by a second round, none lost), held-out short- and long-sleeve
      unchanged garment for garment (1.00 and 0.97; no top ran another round). Session
      25 (test draw, 32 held-out pants, resolution 2000, CPU): after the bottom-up fold
      the check plan moved 0.38-0.55 m (1.0-1.52 lengths) in the three shorts that
      missed on area with one leg left behind, at most 0.30 m (0.66 lengths) in the
      successes, 0.03 m in every pair of trousers. Session 42 (the plan-following loop,
      one H200, 64 pants a cell): after the bottom-up fold the check plan moved 0.031 m
      (median; 10-90 %: 0.020-0.118) in the 24 shorts that missed and 0.032 m in the 73
      that folded, so the check does not see those misses (the smallest shorts, which the
      CVAE takes as folded).
    contact_direction: each grasp's first segment ends along the contact model's
      direction (at the plan's length; on, the default) or follows the plan's path of the
      grasped point (off). Session 25 (resolution 2000, the test draw's 11 shorts): the
      loop's leg fold leaves the folded leg's hem 2-5 cm below the other leg's (the
      oracle's within 2 cm), which the bottom-up grasp at the lowest corners then half
      misses. The CVAE's first plan already ends the folded cuff up to 4.5 cm below its
      mirror position (at resolution 600 mostly above it); turning to the direction moves that
      end by -3 to +3 cm more; with it off the cuffs ended 2.6-7.5 cm low after the
      release, so the switch alone does not align the hems.
    uniform_pace: re-time every plan so that its points move at an even pace over its
      frames (`uniform_pace`: the same paths, the same end, the plan's mean point motion
      spread evenly over the M frames) before the loop executes it. The CVAE's bottom-up
      plans of small shorts carry the hem to the waist in 6-8 of their 20 frames and then
      hold, and the executed fold ends 6-10 cm (mean point distance) from the plan's last
      frame. Session 42 (the 11 zero-shot shorts under 0.34 m of the validation draw,
      resolution 2000, the shipped loop, CPU): 1 of 11 folded as with the shipped loop's
      timing (one gained, one lost), where executing every frame in 9 or 12 simulator
      steps instead of 6 (`steps_per_frame`) folded 4 and 6. Off by default.
    place_frames: frames, after a round's last plan and before its release, in which the
      closed grippers come down to `PLACE_HEIGHT` above the stack that lay under them when
      the round began (`place_grasps`), as the oracle places its grasps; 0 (the default):
      release where the plan ended. Session 43 (the 11 zero-shot shorts under 0.34 m of
      the validation draw, the shipped loop, CPU): while still held at the end of the
      bottom-up round, 8 of the 11 met the success bounds; after the release and settle 1
      did (the area ratio rose from 0.24-0.41 to 0.39-0.49). The grasped hem corners then
      hung 0.1-5.4 cm above the stack that had lain under them (at 1.4-6.5 cm height; the
      stack there 0-5.4 cm). Placing first did not keep those folds: 2 frames folded 2 of the
      11 (2 gained, 1 lost), 4 frames 1 (1 gained, 1 lost), against the shipped loop in
      the same process [CPU]. Off by default.
    release_ease: with `place_frames`, the fraction of each gripper's horizontal travel
      since its grasp that the placing takes back before the release (0, the default:
      none). Session 43 (the 11 shorts above, still held): near the grasped hem corners
      the cloth was stretched (the 99th percentile of the edge strain 0.06-0.63, the
      largest edge 1.3-2.4 times its rest length), the corners mostly carried 0-6 cm past
      the waist, and at the release the stretched flap sprang back or slid on. Taking back
      0.1 or 0.2 of the travel (with 2 placing frames) folded 3 and 2 of the 11 (3 gained
      and 1 lost; 2 and 1), against the shipped loop's 1 in the same process [CPU].
    target_inset: metres, or None (the default: off). Every waypoint of a grasp round is
      kept (in xy) inside the box of the cloud observed when the round began, this far in
      from its edges, so that no grasp is carried past the garment's edge (the smallest
      shorts' hem corners above went 0-6 cm past the waist). Session 43 (those 11 shorts,
      against the shipped loop's 1 in the same process [CPU]): an inset of 0 folded 1 (1
      gained, 1 lost), 0.02 m 2 (2 gained, 1 lost).
    record_plans: keep each stage's first plan (the CVAE's trajectory from the stage's
      first observation) in `LoopTrace.plans` (off by default: the trace stays small and
      the default loop compiles as before).
    """

    replan_frames: int = struct.field(pytree_node=False, default=15)
    max_replans: int = struct.field(pytree_node=False, default=3)
    settle_frames: int = struct.field(pytree_node=False, default=6)
    steps_per_frame: int = struct.field(pytree_node=False, default=6)
    mode: str = struct.field(pytree_node=False, default="full")
    num_samples: int = struct.field(pytree_node=False, default=160)
    done_motion: float = struct.field(pytree_node=False, default=0.02)
    robot: str = struct.field(pytree_node=False, default="floating")
    observe: str = struct.field(pytree_node=False, default="vertices")
    arm_splits: int = struct.field(pytree_node=False, default=3)
    camera_tile: int = struct.field(pytree_node=False, default=16)
    record_plans: bool = struct.field(pytree_node=False, default=False)
    grasp_stack: bool | str = struct.field(pytree_node=False, default=False)
    contact_primary_motion: float = struct.field(pytree_node=False, default=0.5)
    finish_plan: bool = struct.field(pytree_node=False, default=False)
    replan_tolerance: float | tuple[float, ...] = struct.field(pytree_node=False, default=0.0)
    regrasps: int = struct.field(pytree_node=False, default=1)
    regrasp_motion: float = struct.field(pytree_node=False, default=0.8)
    regrasp_length: float = struct.field(pytree_node=False, default=0.8)
    contact_direction: bool = struct.field(pytree_node=False, default=True)
    uniform_pace: bool = struct.field(pytree_node=False, default=False)
    place_frames: int = struct.field(pytree_node=False, default=0)
    release_ease: float = struct.field(pytree_node=False, default=0.0)
    target_inset: float | None = struct.field(pytree_node=False, default=None)

    def validate(self) -> "LoopConfig":
        if self.mode not in MODES:
            raise ValueError(f"LoopConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.robot not in ROBOTS:
            raise ValueError(f"LoopConfig.robot must be one of {ROBOTS}, got {self.robot!r}")
        if self.observe not in OBSERVATIONS:
            raise ValueError(f"LoopConfig.observe must be one of {OBSERVATIONS}, got {self.observe!r}")
        if self.arm_splits < 1 or self.camera_tile < 1:
            raise ValueError("LoopConfig.arm_splits and camera_tile must be >= 1")
        if not 1 <= self.replan_frames <= 20:
            raise ValueError(f"replan_frames must be in 1..20, got {self.replan_frames}")
        if self.grasp_stack not in (False, True, "bottom_up"):
            raise ValueError(f"LoopConfig.grasp_stack must be False, True or 'bottom_up', "
                             f"got {self.grasp_stack!r}")
        if not 0.0 <= self.contact_primary_motion < 1.0:
            raise ValueError(f"contact_primary_motion must be in [0, 1), got {self.contact_primary_motion}")
        if isinstance(self.replan_tolerance, (list, np.ndarray)):  # the config is a cache key
            raise ValueError(f"replan_tolerance must be a number or a tuple (hashable), got "
                             f"{type(self.replan_tolerance).__name__}")
        tolerances = np.atleast_1d(np.asarray(self.replan_tolerance, np.float64))
        if tolerances.ndim != 1 or not tolerances.size or not np.all(tolerances >= 0.0):
            raise ValueError(f"replan_tolerance must be >= 0 (metres; one number, or one per "
                             f"stage), got {self.replan_tolerance}")
        if self.tolerance_on and (self.mode != "full" or self.observe != "vertices"
                                  or self.finish_plan):
            raise ValueError('replan_tolerance needs mode="full", observe="vertices" and no '
                             "finish_plan (it compares the cloud with the plan point by point)")
        if not isinstance(self.regrasps, int) or isinstance(self.regrasps, bool) or self.regrasps < 0:
            raise ValueError(f"LoopConfig.regrasps must be an int >= 0, got {self.regrasps!r}")
        if self.regrasps and not self.regrasp_motion > 0.0:
            raise ValueError(f"LoopConfig.regrasp_motion must be > 0 (metres), got "
                             f"{self.regrasp_motion}")
        if not self.regrasp_length >= 0.0:
            raise ValueError(f"LoopConfig.regrasp_length must be >= 0 (a fraction of the "
                             f"garment's length; 0 = off), got {self.regrasp_length}")
        if self.regrasps and self.mode == "open_loop":
            raise ValueError('LoopConfig.regrasps: a grasp round after the first observes and '
                             'plans again, which the open loop does not; set regrasps=0 with '
                             'mode="open_loop"')
        if not isinstance(self.place_frames, int) or self.place_frames < 0:
            raise ValueError(f"LoopConfig.place_frames must be an int >= 0, got {self.place_frames!r}")
        if self.place_frames and (self.robot != "floating" or self.observe != "vertices"):
            raise ValueError('LoopConfig.place_frames needs robot="floating" and '
                             'observe="vertices" (it lowers the grippers themselves onto the '
                             'observed stack)')
        if not 0.0 <= self.release_ease < 1.0:
            raise ValueError(f"LoopConfig.release_ease must be in [0, 1), got {self.release_ease}")
        if self.release_ease and not self.place_frames:
            raise ValueError("LoopConfig.release_ease needs place_frames >= 1 (the frames in "
                             "which the grippers ease back before the release)")
        if self.target_inset is not None:
            if not self.target_inset >= 0.0:
                raise ValueError(f"LoopConfig.target_inset must be None or >= 0 (metres), got "
                                 f"{self.target_inset}")
            if self.robot != "floating" or self.observe != "vertices":
                raise ValueError('LoopConfig.target_inset needs robot="floating" and '
                                 'observe="vertices" (it bounds the grippers by the observed cloud)')
        if self.max_replans < 1 or self.settle_frames < 0 or self.steps_per_frame < 1:
            raise ValueError("max_replans >= 1, settle_frames >= 0, steps_per_frame >= 1")
        return self

    @property
    def tolerance_on(self) -> bool:
        """Whether any stage keeps a followed plan (`replan_tolerance` above 0)."""
        return bool(np.any(np.asarray(self.replan_tolerance) > 0.0))

    def stage_tolerances(self, num_stages: int) -> np.ndarray:
        """float32 [num_stages]: each stage's replan_tolerance."""
        tol = np.asarray(self.replan_tolerance, np.float32)
        if tol.ndim == 0:
            return np.full(num_stages, tol, np.float32)
        if tol.shape != (num_stages,):
            raise ValueError(f"replan_tolerance has {tol.size} per-stage values for "
                             f"{num_stages} stages")
        return tol

    @property
    def frames_per_round(self) -> int:
        """Frames of one grasp round: its plans' segments, the placing, then the settle."""
        return self.max_replans * self.replan_frames + self.place_frames + self.settle_frames

    @property
    def frames_per_stage(self) -> int:
        return (1 + self.regrasps) * self.frames_per_round

    def selection(self, num_points: int, **overrides) -> contact_sel.SelectionConfig:
        """The contact selection the loop runs on clouds of `num_points` points
        (`SelectionConfig.for_points` with this config's motion gate; `overrides`: other
        fields)."""
        return contact_sel.SelectionConfig.for_points(
            num_points, primary_min_motion=self.contact_primary_motion, **overrides)


STAGE_FRAMES = 40  # frames of plans a stage may run (before its settle), at least


def replans_for(replan_frames: int) -> int:
    """Plans per stage that give a stage at least `STAGE_FRAMES` frames of plans when each
    plan runs `replan_frames` frames (8 at 5, 4 at 10, 3 at 15, 2 at 20)."""
    if replan_frames < 1:
        raise ValueError(f"replan_frames must be >= 1, got {replan_frames}")
    return -(-STAGE_FRAMES // replan_frames)


@struct.dataclass
class Planner:
    """The two learned models (parameters are leaves; configs static)."""

    cvae_params: Any
    contact_params: Any
    cvae_config: Any = struct.field(pytree_node=False)
    contact_config: Any = struct.field(pytree_node=False)


@struct.dataclass
class LoopTrace:
    """What the loop did (one garment).

    frames: float32 [S * frames_per_stage, V, 3], positions after every frame.
    contacts: float32 [S, R, 2, 3] grasp positions chosen per plan.
    contact_valid: bool [S, R, 2].
    plans_used: int32 [S], plans executed before the stage was judged done (over all its
      grasp rounds).
    rounds_used: int32 [S], grasp rounds each stage ran (1 without `LoopConfig.regrasps`;
      the frames of rounds not run hold the stage's final state).
    check_motion: float32 [S], metres: the regrasp check after each stage's last round,
      the farthest any point moves in a fresh (z = 0) plan from what the loop then
      observed; a stage ran another round while this exceeded the threshold. NaN without
      `LoopConfig.regrasps` (no check runs).
    error_bits: int32, the simulator's error bits.
    arm: `robot.ArmTrace` with robot="arm", else None.
    camera: `perception.CameraTrace` with observe="camera", else None.
    plans: float32 [S, M, N, 3] with config.record_plans (each stage's first plan, world
      coordinates, frame 0 = the stage's first observation), else None.
    """

    frames: jax.Array
    contacts: jax.Array
    contact_valid: jax.Array
    plans_used: jax.Array
    error_bits: jax.Array
    rounds_used: jax.Array
    check_motion: jax.Array
    arm: Any = None
    camera: Any = None
    plans: Any = None


PLACE_HEIGHT = FoldTiming().place_height  # m above the stack, as the oracle places


def _segment_controls(start, waypoints, on, steps_per_frame: int):
    """Per-step gripper positions [k*spf, G, 3] through frame waypoints [G, k, 3]."""
    g, k, _ = waypoints.shape
    pts = jnp.concatenate([start[:, None], waypoints], axis=1)  # [G, k+1, 3]
    t = (jnp.arange(k * steps_per_frame, dtype=jnp.float32) + 1.0) / steps_per_frame
    i0 = jnp.clip(jnp.floor(t).astype(jnp.int32), 0, k - 1)
    a = (t - i0)[None, :, None]
    pos = pts[:, i0] * (1.0 - a) + pts[:, i0 + 1] * a  # [G, T, 3]
    return sim.Control(gripper_pos=jnp.swapaxes(pos, 0, 1),
                       gripper_on=jnp.broadcast_to(on, (k * steps_per_frame, g)))


def pinch_points(points: jax.Array, contacts: jax.Array) -> jax.Array:
    """Where grippers close to pinch the whole cloth stack at their contacts.

    points: float [N, 3], the observed cloud; contacts: float [G, 3], points of it.
    Returns float [G, 3]: each contact's xy at half the height of the observed stack
    within `STACK_RADIUS` of it (`folding.plans.pinch_point`, the oracle's bottom-up grasp
    rule), so a gripper of `SimParams.grasp_radius` reaches the layers above and below,
    not one layer alone.
    """
    return jax.vmap(lambda q: pinch_point(points, q))(contacts)


def uniform_pace(traj: jax.Array, eps: float = 1e-6) -> jax.Array:
    """A plan re-timed to an even pace: the same paths and end, new timing.

    traj: float [M+1, N, 3], frame 0 the observation. The plan's progress after frame t
    is its points' mean path length up to t over the whole (plus `eps` per frame, so a
    plan that holds still keeps its timing); frame j of the result is the plan at the
    moment its progress is j / M, linear between frames. Returns float [M+1, N, 3] with
    frames 0 and M unchanged.
    """
    m = traj.shape[0] - 1
    step = jnp.mean(jnp.linalg.norm(traj[1:] - traj[:-1], axis=-1), axis=-1) + eps  # [M]
    progress = jnp.concatenate([jnp.zeros(1, step.dtype), jnp.cumsum(step)]) / jnp.sum(step)
    when = jnp.interp(jnp.linspace(0.0, 1.0, m + 1), progress,
                      jnp.arange(m + 1, dtype=progress.dtype))  # [M+1] fractional frames
    i0 = jnp.clip(jnp.floor(when).astype(jnp.int32), 0, m - 1)
    a = (when - i0)[:, None, None]
    return traj[i0] * (1.0 - a) + traj[i0 + 1] * a


def _plan(planner: Planner, points, text_embedding, key):
    return trajectory_cvae.sample_trajectory(planner.cvae_params, planner.cvae_config,
                                             points, text_embedding, key, z_scale=0.0)


def stack_grasp_flags(config: LoopConfig, lower_half) -> jax.Array:
    """bool [S]: the stages that pinch through the stack under `config.grasp_stack`
    (every stage for True, the `lower_half` ones for "bottom_up", none for False)."""
    lower_half = jnp.asarray(lower_half, bool)
    if config.grasp_stack == "bottom_up":
        return lower_half
    return jnp.full(lower_half.shape, bool(config.grasp_stack))


def fold_closed_loop(planner: Planner, model: sim.ClothModel, state: sim.ClothState,
                     point_ids, stage_embeddings, stage_grippers: Sequence[int], key,
                     config: LoopConfig = LoopConfig(),
                     stage_lower_half: Sequence[bool] | None = None,
                     arm_setup=None, camera=None, stage_tolerances=None,
                     stage_stack_grasp=None, regrasp_motion=None, regrasp_length=None):
    """Folds one garment through its stages in closed loop.

    Args:
      planner: the CVAE and contact-model parameters and configs.
      model, state: the garment in the simulator (one garment).
      point_ids: int32 [N], mesh vertex ids observed as the point cloud (N = the CVAE's
        num_points).
      stage_embeddings: float32 [S, D], the instruction embedding of each stage.
      stage_grippers: static tuple of S gripper counts (1 or 2).
      key: PRNG key.
      config: LoopConfig (static).
      stage_lower_half: S flags (a tuple, or a bool array [S] that may be traced):
        restrict the stage's first grasp to the lower half of the garment (MetaFold's
        rule for bottom-up folds). Default: the two-gripper stages.
      arm_setup: `robot.ArmSetup` of this garment (robot="arm"; gripper g = arm g).
      camera: `perception.Camera` (observe="camera"; point_ids then only sets N).
      stage_tolerances: float [S] (may be traced), each stage's replan tolerance in place
        of `config.replan_tolerance`'s values, which then only say whether the tolerance
        is on; so loops that differ only in tolerance values share one compilation.
      stage_stack_grasp: bool [S] (may be traced), which stages pinch through the stack
        when `config.grasp_stack` is on; default: every stage for True, the
        `stage_lower_half` stages for "bottom_up". So the two settings can share one
        compilation (`episode` passes the flags).
      regrasp_motion: float (may be traced), metres, in place of `config.regrasp_motion`
        (with `config.regrasps`), so loops that differ only in it share one compilation.
      regrasp_length: float (may be traced), in place of `config.regrasp_length`'s value
        (`config.regrasp_length > 0` still says whether it is on), likewise.
    Returns:
      (final ClothState, LoopTrace).
    """
    config.validate()
    arm_mode, camera_mode = config.robot == "arm", config.observe == "camera"
    if arm_mode:
        from mfjax import robot
        if arm_setup is None:
            raise ValueError('fold_closed_loop: robot="arm" needs arm_setup (robot.make_arm_setup)')
    if camera_mode:
        from mfjax import perception
        if camera is None:
            raise ValueError('fold_closed_loop: observe="camera" needs a camera (perception.d435())')
    k, spf = config.replan_frames, config.steps_per_frame
    horizon = 1 if config.mode == "next_step" else k
    if stage_lower_half is None:
        stage_lower_half = tuple(g == 2 for g in stage_grippers)
    if not len(stage_grippers):
        raise ValueError("fold_closed_loop: no stages")
    lower_flags = jnp.asarray(stage_lower_half, bool)
    if lower_flags.shape != (len(stage_grippers),):
        raise ValueError(f"fold_closed_loop: {len(stage_grippers)} stage gripper counts but "
                         f"stage_lower_half of shape {lower_flags.shape}")
    if stage_tolerances is None:
        tolerances = jnp.asarray(config.stage_tolerances(len(stage_grippers)))
    else:
        tolerances = jnp.asarray(stage_tolerances, jnp.float32)
        if tolerances.shape != (len(stage_grippers),):
            raise ValueError(f"fold_closed_loop: {len(stage_grippers)} stages but "
                             f"stage_tolerances of shape {tolerances.shape}")
    if stage_stack_grasp is not None:
        stack_flags = jnp.asarray(stage_stack_grasp, bool)
        if stack_flags.shape != lower_flags.shape:
            raise ValueError(f"fold_closed_loop: {len(stage_grippers)} stages but "
                             f"stage_stack_grasp of shape {stack_flags.shape}")
    else:
        stack_flags = stack_grasp_flags(config, lower_flags)
    regrasp_above = jnp.asarray(config.regrasp_motion if regrasp_motion is None
                                else regrasp_motion, jnp.float32)

    def camera_cloud(st, q, kk):
        """The camera's partial cloud of the garment (points, count, overflow); with the
        arms at joint angles q, the camera sees them, not the garment under them."""
        occluders = None
        if arm_mode:
            caps = jax.vmap(lambda m, qq: robot.camera_capsules(arm_setup.arm, m, qq))(
                arm_setup.mounts, q)
            occluders = tuple(a.reshape((-1,) + a.shape[2:]) for a in caps)
        return perception.observe(
            camera, st.positions, model.faces, kk, num_points=point_ids.shape[0],
            tile=config.camera_tile, face_mask=model.face_mask,
            table_height=model.params.table_height, occluders=occluders)

    if config.regrasps and config.regrasp_length > 0.0:
        # The garment's length as it first lies (its y extent, waist or collar to hem: the
        # axis of the lower-half rule), from the first observation: with regrasp_length
        # a small garment's threshold scales with it.
        first = (camera_cloud(state, arm_setup.q_park if arm_mode else None,
                              jax.random.fold_in(key, 7))[0]
                 if camera_mode else state.positions[point_ids])
        length = jnp.max(first[:, 1]) - jnp.min(first[:, 1])
        frac = jnp.asarray(config.regrasp_length if regrasp_length is None
                           else regrasp_length, jnp.float32)
        regrasp_above = jnp.minimum(regrasp_above, frac * length)

    def plan_motion(traj):
        """Metres: the farthest any point moves over a plan [M, N, 3]."""
        return jnp.max(jnp.linalg.norm(traj[-1] - traj[0], axis=-1))

    def round_bounds(cloud):
        """{} without `target_inset`, else {"lo", "hi"} [2]: the xy box of `cloud` [N, 3]
        (the round's first observation), `target_inset` inside its edges (a box thinner
        than twice the inset is its midline), which bounds the round's waypoints."""
        if config.target_inset is None:
            return {}
        xy = cloud[:, :2]
        lo, hi = jnp.min(xy, axis=0) + config.target_inset, jnp.max(xy, axis=0) - config.target_inset
        mid = 0.5 * (lo + hi)
        return {"lo": jnp.minimum(lo, mid), "hi": jnp.maximum(hi, mid)}

    def place_grasps(state, under, grasped_at):
        """Moves each closed gripper, over `place_frames` frames and still closed, back
        by `release_ease` of its horizontal travel since `grasped_at` [2, 3] (where the
        round grasped), and down to `FoldTiming.place_height` above the highest observed
        point within `PLACE_RADIUS` of that xy in `under` [N, 3] (the cloud when the round
        began, before the fold covered that spot), as the oracle places its grasps; a
        gripper already lower keeps its height. Returns (state, frames [place_frames, V, 3])."""
        pos = state.gripper_pos  # [2, 3]
        xy = pos[:, :2] - config.release_ease * (pos[:, :2] - grasped_at[:, :2])
        top = jax.vmap(lambda p: geometry.stack_height(under, p, PLACE_RADIUS))(xy)
        end = jnp.concatenate([xy, jnp.minimum(pos[:, 2], top + PLACE_HEIGHT)[:, None]], axis=1)
        k = config.place_frames
        blend = (jnp.arange(1, k + 1, dtype=jnp.float32) / k)[None, :, None]
        way = pos[:, None, :] + blend * (end - pos)[:, None, :]  # [2, k, 3]
        return sim.rollout(model, state, _segment_controls(pos, way, state.gripper_on, spf), spf)

    def run_stage(num_grippers, carry, stage_in):
        """One stage (plans, then release and settle). The stage's kind (`lower_half`,
        `stack_grasp`) is a traced flag, so consecutive stages of one gripper count are
        one `scan` and compile once, not once per stage."""
        state, key, q_arm = carry
        emb, lower_half, stack_grasp, tolerance = stage_in
        key, k_stage = jax.random.split(key)

        def one_plan(carry, r):
            st, held_idx, held_valid, done, first_traj, cur_traj, plan_t, kk, ext = carry
            kk, k_plan, k_cont = jax.random.split(kk, 3)
            ext_out = {}
            if camera_mode:
                pts, count, overflow = camera_cloud(st, ext.get("q"), jax.random.fold_in(k_plan, 1))
                ext_out.update(points=pts, count=count, overflow=overflow)
                if config.mode != "open_loop":  # (open loop indexes its first cloud)
                    # No fixed correspondence between two observations: the held grasp
                    # is the observed point nearest its gripper.
                    held_idx = perception.nearest_point(pts, st.gripper_pos)
            else:
                pts = st.positions[point_ids]
            traj = _plan(planner, pts, emb, k_plan)  # [21, N, 3]
            if config.uniform_pace:
                traj = uniform_pace(traj)
            last_frame = traj.shape[0] - 1
            # The k frames of a plan after its frame t.
            window = lambda plan, t: plan[jnp.clip(t + jnp.arange(1, k + 1), 0, last_frame)]
            motion = plan_motion(traj)  # the new plan's
            keep = jnp.asarray(False)  # go on with the current plan, not the new one
            if config.tolerance_on:
                # Keep executing the current plan while the garment follows it.
                expected = cur_traj[jnp.clip(plan_t, 0, last_frame)]
                dev = jnp.mean(jnp.linalg.norm(pts - expected, axis=-1))
                keep = (r > 0) & (plan_t < last_frame) & (dev <= tolerance)
                traj = jnp.where(keep, cur_traj, traj)
                t0 = jnp.where(keep, plan_t, 0)
                cur_traj, plan_t = traj, t0 + k
            if config.mode == "open_loop" or config.record_plans:
                first_traj = jnp.where(r == 0, traj, first_traj)
            if config.mode == "open_loop":
                # Execute the one plan made at the stage's start, segment after segment.
                seg = window(first_traj, r * k)  # [k, N, 3]
                goal = seg[-1]
            elif config.tolerance_on:
                seg = window(traj, t0)
                goal = seg[-1]
            else:
                seg = traj[1:horizon + 1]
                goal = traj[horizon]
                if horizon < k:  # next-step: hold the one-frame goal for k frames
                    seg = jnp.concatenate([seg, jnp.repeat(seg[-1:], k - horizon, axis=0)])
                if config.finish_plan and config.mode == "full" and k < last_frame:
                    # The cap's last plan runs to its end, not to its frame k.
                    end = np.round(np.linspace(0, last_frame, k + 1)[1:]).astype(np.int32)
                    last = r == config.max_replans - 1
                    seg = jnp.where(last, traj[end], seg)
                    goal = jnp.where(last, traj[last_frame], goal)
            # A kept plan is not done; a new one is when it plans no motion.
            now_done = done | ((r > 0) & ~keep & (motion < config.done_motion))
            # Grasp: a new one at the stage's first plan; afterwards keep the held points.
            region = contact_sel.lower_half_mask(pts) | ~lower_half

            def choose(_):
                if config.mode == "no_contact":
                    return contact_sel.select_without_model(pts, goal, k_cont, num_grippers,
                                                            region, config.num_samples)
                selection = config.selection(pts.shape[0])
                return contact_sel.select_contacts(planner.contact_params, planner.contact_config,
                                                   pts, goal, k_cont, num_grippers, region,
                                                   config.num_samples, selection)

            # Later plans keep the held grasp, so only the first plan's contacts are used:
            # the ensemble runs there alone (r is the scan index, not batched: a real
            # branch under vmap too).
            # (Zeros built directly: taking them from choose's shapes traced the ensemble
            # once more.)
            c = jax.lax.cond(r == 0, choose, lambda _: contact_sel.no_contacts(pts.dtype), None)
            if arm_mode:
                # Which arm takes which contact, and the arms' start, at the stage's first
                # plan only (r is not batched: a real branch under vmap too).
                def assign(_):
                    return robot.start_stage(arm_setup, pts[jnp.clip(c.vertex_index, 0)], c.valid,
                                             jax.random.fold_in(k_cont, 1))

                def keep(_):
                    return (jnp.arange(2, dtype=jnp.int32), ext["q"], jnp.ones(2, bool),
                            jnp.zeros(2, bool))

                perm, q0, ok, skipped = jax.lax.cond(r == 0, assign, keep, None)
                c = c.replace(vertex_index=c.vertex_index[perm], valid=c.valid[perm] & ok,
                              direction=c.direction[perm])
            new_idx = jnp.clip(c.vertex_index, 0)
            idx = jnp.where(r == 0, new_idx, held_idx)
            valid = jnp.where(r == 0, c.valid, held_valid)
            # Waypoints: the plan's path of the grasped point, its end turned to the
            # contact model's direction (kept at the plan's length).
            path = jnp.swapaxes(seg[:, idx], 0, 1)  # [2, k, 3]
            p0 = pts[idx]  # [2, 3]
            disp = path[:, -1] - p0
            length = jnp.linalg.norm(disp, axis=-1, keepdims=True)
            use_dir = (r == 0) & (config.mode != "no_contact") & config.contact_direction
            d_end = jnp.where(use_dir, c.direction * length, disp)
            blend = (jnp.arange(1, k + 1, dtype=jnp.float32) / k)[None, :, None]
            way = path + blend * (d_end - disp)[:, None, :]
            active = valid & ~now_done
            if config.grasp_stack:
                grip0 = jnp.where(stack_grasp, pinch_points(pts, p0), p0)
            else:
                grip0 = p0
            start = jnp.where((r == 0)[None, None] | ~st.gripper_on[:, None], grip0, st.gripper_pos)
            if config.grasp_stack:
                # The gripper keeps its offset from the held point: the point follows its plan.
                way = jnp.where(stack_grasp, way + (start - p0)[:, None, :], way)
            if config.target_inset is not None:
                # Over the garment as it lay when the round began, inset from its edges.
                way = way.at[..., :2].set(jnp.clip(way[..., :2], ext["lo"], ext["hi"]))
            way = jnp.where(active[:, None, None], way, start[:, None, :])
            if arm_mode:
                # The arms execute the waypoints; the grippers go where the fingertips are.
                st, fr, q1, qf, gp, gon, stats = robot.execute_segment(
                    arm_setup, model, st, q0, way, active, spf, splits=config.arm_splits)
                ext = {"q": q1}
                ext_out.update(q=qf, gripper_pos=gp, gripper_on=gon, stats=stats, perm=perm,
                               ok=ok, skipped=skipped)
            else:
                ctrl = _segment_controls(start, way, active, spf)
                st, fr = sim.rollout(model, st, ctrl, spf)
            return (st, idx, valid, now_done, first_traj, cur_traj, plan_t, kk, ext), (fr, pts[idx], valid & (r == 0) | (valid & ~now_done), ~now_done, ext_out)

        def run_round(state, k_round, q_arm):
            """One grasp round: up to max_replans plans (a new grasp at the first), then
            release and settle. Returns (state, q_arm, per-round outputs)."""
            no_plan = jnp.zeros((planner.cvae_config.num_frames, point_ids.shape[0], 3), jnp.float32)
            # The round's first cloud: the stack its grasps are placed on, the box that
            # bounds its waypoints (only the floating grippers observing vertices use it).
            under = (state.positions[point_ids]
                     if config.place_frames or config.target_inset is not None else None)
            init = (state, jnp.zeros(2, jnp.int32), jnp.zeros(2, bool), jnp.asarray(False),
                    no_plan, no_plan, jnp.asarray(0, jnp.int32), k_round,
                    {"q": q_arm} if arm_mode else round_bounds(under))
            (state, _, _, _, first_plan, _, _, _, ext), (fr, cpos, cval, active, ext_out) = jax.lax.scan(
                one_plan, init, jnp.arange(config.max_replans))
            out = dict(contacts=cpos, valid=cval, used=jnp.sum(active.astype(jnp.int32)),
                       plan=first_plan if config.record_plans else None)
            if camera_mode:
                out["camera"] = ext_out
            if arm_mode:
                # Release; the fingertips rise while the cloth settles.
                flat = lambda a: a.reshape((-1,) + a.shape[2:])
                q_arm = ext["q"]
                rec = [flat(ext_out["q"]), flat(ext_out["gripper_pos"]), flat(ext_out["gripper_on"])]
                fr = flat(fr)
                if config.settle_frames:
                    state, settle, q_arm, *rec_settle = robot.retreat(
                        arm_setup, model, state, q_arm, config.settle_frames, spf,
                        splits=config.arm_splits)
                    fr = jnp.concatenate([fr, settle], axis=0)
                    rec = [jnp.concatenate([a, b], axis=0) for a, b in zip(rec, rec_settle)]
                stats = ext_out["stats"]
                out["arm"] = dict(
                    q=rec[0], gripper_pos=rec[1], gripper_on=rec[2], perm=ext_out["perm"][0],
                    grasp_ok=ext_out["ok"][0], grasp_skipped=ext_out["skipped"][0],
                    unreachable=jnp.sum(stats.unreachable), colliding=jnp.sum(stats.colliding),
                    speed_limited=jnp.sum(stats.speed_limited), max_error=jnp.max(stats.max_error))
            else:
                fr = fr.reshape((-1,) + fr.shape[2:])
                if config.place_frames:
                    state, placed = place_grasps(state, under, cpos[0])
                    fr = jnp.concatenate([fr, placed], axis=0)
                # Release and settle.
                off = sim.Control(
                    gripper_pos=jnp.broadcast_to(state.gripper_pos, (config.settle_frames * spf, 2, 3)),
                    gripper_on=jnp.zeros((config.settle_frames * spf, 2), bool))
                if config.settle_frames:
                    state, settle = sim.rollout(model, state, off, spf)
                    fr = jnp.concatenate([fr, settle], axis=0)
            out["frames"] = fr
            return state, q_arm, out

        if not config.regrasps:
            state, q_arm, out = run_round(state, k_stage, q_arm)
            return (state, key, q_arm), {**out, "rounds": jnp.asarray(1, jnp.int32),
                                         "check_motion": jnp.asarray(jnp.nan, jnp.float32)}
        state, q_arm, out = regrasp_rounds(run_round, state, k_stage, q_arm, emb)
        return (state, key, q_arm), out

    def regrasp_rounds(run_round, state, k_stage, q_arm, emb):
        """Grasp rounds of one stage while a fresh plan after a round's settle still moves
        some point more than `regrasp_motion` (at most 1 + regrasps rounds). A
        `while_loop`: unbatched it stops at the first round that leaves the stage done;
        under `vmap` it runs while any garment needs another round, the others kept as
        they are. Round 0 uses the stage's key, so its result is the one-round loop's.
        Returns (state, q_arm, the stage's outputs as one round's, rounds concatenated)."""
        rounds = 1 + config.regrasps

        # Per-round output buffers (shapes by tracing alone, no compilation).
        shapes = jax.eval_shape(lambda st, q: run_round(st, k_stage, q)[2], state, q_arm)
        buf = jax.tree.map(lambda a: jnp.zeros((rounds,) + a.shape, a.dtype), shapes)

        def again(c):
            j, _, _, need, _, _ = c
            return need & (j < rounds)

        def one_round(c):
            j, st, q, _, _, buf = c
            k_round = jax.lax.cond(j == 0, lambda: k_stage,
                                   lambda: jax.random.fold_in(k_stage, j))
            st, q, o = run_round(st, k_round, q)
            buf = jax.tree.map(lambda b, a: b.at[j].set(a), buf, o)
            k_check = jax.random.fold_in(k_round, rounds + 1)
            # (the retreated arms may still hide some of the garment from the camera)
            pts = camera_cloud(st, q, k_check)[0] if camera_mode else st.positions[point_ids]
            motion = plan_motion(_plan(planner, pts, emb, k_check))
            return j + 1, st, q, motion > regrasp_above, motion, buf

        # (under vmap a garment whose rounds are over keeps its carry, so `motion` stays
        # its own last round's check)
        j, state, q_arm, _, motion, buf = jax.lax.while_loop(
            again, one_round, (jnp.asarray(0, jnp.int32), state, q_arm, jnp.asarray(True),
                               jnp.asarray(jnp.nan, jnp.float32), buf))
        ran = jnp.arange(rounds) < j

        def hold(a):
            """Per-frame [rounds, F, ...]: rounds not run repeat the last frame run (the
            stage's final state; the arms retreated, the grippers open)."""
            keep = ran.reshape((rounds,) + (1,) * (a.ndim - 1))
            return jnp.where(keep, a, a[j - 1, -1])

        merge = lambda a: a.reshape((-1,) + a.shape[2:])  # [rounds, R, ...] -> [rounds*R, ...]
        # Buffers of rounds not run stay zero: their contacts invalid, their counts 0.
        out = dict(frames=merge(hold(buf["frames"])), contacts=merge(buf["contacts"]),
                   valid=merge(buf["valid"]), used=jnp.sum(buf["used"]), rounds=j,
                   check_motion=motion,
                   plan=buf["plan"][0] if config.record_plans else None)
        if camera_mode:
            out["camera"] = jax.tree.map(merge, buf["camera"])
        if arm_mode:
            arm = buf["arm"]
            out["arm"] = dict(
                q=merge(hold(arm["q"])), gripper_pos=merge(hold(arm["gripper_pos"])),
                gripper_on=merge(hold(arm["gripper_on"])),
                perm=arm["perm"][0],  # (the assignment of the stage's first plan)
                grasp_ok=jnp.any(arm["grasp_ok"], axis=0),
                grasp_skipped=jnp.any(arm["grasp_skipped"], axis=0),
                unreachable=jnp.sum(arm["unreachable"]), colliding=jnp.sum(arm["colliding"]),
                speed_limited=jnp.sum(arm["speed_limited"]), max_error=jnp.max(arm["max_error"]))
        return state, q_arm, out

    # Consecutive stages with one gripper count run as one scan over stages (their
    # contact selection's static shapes differ between counts).
    carry = (state, key, arm_setup.q_park if arm_mode else jnp.zeros(()))
    outs, a = [], 0
    for num_grippers, run in itertools.groupby(stage_grippers):
        b = a + len(list(run))
        xs = (stage_embeddings[a:b], lower_flags[a:b], stack_flags[a:b], tolerances[a:b])
        carry, out = jax.lax.scan(functools.partial(run_stage, int(num_grippers)), carry, xs)
        outs.append(out)
        a = b
    state = carry[0]
    out = jax.tree.map(lambda *runs: jnp.concatenate(runs, axis=0), *outs)
    per_stage_frames = lambda a: a.reshape((-1,) + a.shape[2:])  # [S, F, ...] -> [S*F, ...]
    arm_trace = cam_trace = None
    if arm_mode:
        per_frame = ("q", "gripper_pos", "gripper_on")
        arm_trace = robot.ArmTrace(**{
            name: per_stage_frames(v) if name in per_frame else v
            for name, v in out["arm"].items()})
    if camera_mode:
        cam = out["camera"]
        cam_trace = perception.CameraTrace(points=cam["points"], count=cam["count"],
                                           overflow=jnp.any(cam["overflow"]))
    trace = LoopTrace(frames=per_stage_frames(out["frames"]),
                      contacts=out["contacts"], contact_valid=out["valid"],
                      plans_used=out["used"], error_bits=state.error_bits,
                      rounds_used=out["rounds"], check_motion=out["check_motion"],
                      arm=arm_trace, camera=cam_trace, plans=out["plan"])
    return state, trace
