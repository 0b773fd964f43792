"""Fold one garment in closed loop from an instruction, with the shipped checkpoints.

  python -m experiments.fold --category short-sleeve \
      --instruction "fold the left sleeve first, then the right, then bottom up" --out DIR
  python -m experiments.fold --mesh shirt.obj --category short-sleeve --instruction ... --out DIR

Writes DIR/fold.gif (the fold), DIR/final.png (the final state), DIR/metrics.json
(rectangularity, area ratio, success with its thresholds, IoU with the heuristic oracle's
final state, the matched task ids, `seconds_closed_loop`: the loop's wall time with its
compilation, while the oracle runs beside it) and DIR/config.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from mfjax.control.cli import add_grasp_round_flags, grasp_round_switches, shipped_loop_fields


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.fold", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--category", help="no-sleeve | short-sleeve | long-sleeve | pants")
    p.add_argument("--instruction", required=True, help="free-text folding instruction")
    p.add_argument("--mesh", help="OBJ/PLY/GLB garment mesh to fold instead of a sampled one")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=int, default=2000, help="vertices of a sampled garment")
    p.add_argument("--out", required=True)
    p.add_argument("--cvae", help="trajectory CVAE checkpoint stem (default: shipped)")
    p.add_argument("--contact", help="contact model checkpoint stem (default: shipped)")
    p.add_argument("--mode", default="full", choices=("full", "next_step", "no_contact", "open_loop"))
    p.add_argument("--replan-frames", type=int, default=15,
                   help="frames per plan (the paper's 10; stages keep about 40 frames of plans)")
    p.add_argument("--replan-tolerance", type=float, default=None,
                   help="metres: re-plan only when the observed cloud has left the plan by "
                        "more than this mean distance (0: re-plan every segment; full mode "
                        "with --observe vertices; default there 1000: each grasp round "
                        "follows its plan to the plan's end, then plans again; else 0)")
    add_grasp_round_flags(p)
    p.add_argument("--robot", default="floating", choices=("floating", "arm"),
                   help="floating grippers, or two xArm6 arms executing them (drawn in the GIF)")
    p.add_argument("--observe", default="vertices", choices=("vertices", "camera"),
                   help="fixed mesh vertex ids, or the partial cloud of a top-down D435")
    p.add_argument("--no-gif", action="store_true")
    return p.parse_args(argv)


def arm_meshes(mounts, q):
    """The two arms' link capsules as one mesh per frame: (vertices [T, Vo, 3], faces)
    for joint angles q [T, 2, 6] (garment 0's mounts)."""
    import jax
    import numpy as np

    from mfjax import robot
    from mfjax.control import episode

    arm = episode.default_arm()
    m = robot.Mount(pos=mounts.pos[0], yaw=mounts.yaw[0])
    p0, p1, r = jax.jit(jax.vmap(lambda qq: robot.arm_capsules(arm, m, qq)))(q)
    meshes = [robot.capsule_mesh(np.asarray(a), np.asarray(b), np.asarray(c))
              for a, b, c in zip(p0, p1, r)]
    return np.stack([mv for mv, _ in meshes]), meshes[0][1]


def fail(msg: str) -> int:
    print(f"fold: {msg}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    args = parse_args(argv)
    from mfjax.garments import CATEGORIES, load_garment, sample_garments

    if args.category is not None and args.category not in CATEGORIES:
        return fail(f"unknown category {args.category!r}; expected one of {', '.join(CATEGORIES)}")
    if args.mesh is None and args.category is None:
        return fail("give --category (and optionally --mesh)")
    try:
        if args.mesh:
            garment = load_garment(args.mesh, category=args.category)
        else:
            garment = sample_garments(args.seed, args.category, 1, resolution=args.resolution)[0]
    except (ValueError, OSError) as e:
        return fail(f"cannot use the garment: {e}")
    category = garment.category

    from mfjax import render
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig, replans_for
    from mfjax.language import InstructionError

    switches = grasp_round_switches(args)
    tolerance = args.replan_tolerance
    if tolerance is None:  # the shipped loop's, where it applies
        shipped = shipped_loop_fields({"mode": args.mode, "observe": args.observe})
        tolerance = shipped.get("replan_tolerance", 0.0)
    if args.mode == "open_loop":  # one grasp round: a later one would observe and plan again
        switches.setdefault("regrasps", 0)
    try:  # LoopConfig.validate bounds the loop's flags
        config = LoopConfig(mode=args.mode, replan_frames=args.replan_frames,
                            max_replans=replans_for(args.replan_frames), robot=args.robot,
                            observe=args.observe, replan_tolerance=tolerance,
                            **switches).validate()
    except ValueError as e:
        flag = ("--replan-tolerance" if "replan_tolerance" in str(e) else
                "--regrasps / --regrasp-motion / --regrasp-length" if "regrasp" in str(e)
                else "--replan-frames")
        return fail(f"{flag}: {e}")
    try:
        stages = episode.plan_stages(args.instruction, category)
    except InstructionError as e:
        return fail(str(e))
    try:
        planner = episode.load_planner(args.cvae, args.contact)
    except ValueError as e:
        return fail(str(e))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump({**vars(args), "task_ids": stages.task_ids, "loop": {
            "mode": config.mode, "replan_frames": config.replan_frames,
            "max_replans": config.max_replans, "robot": config.robot,
            "observe": config.observe, "replan_tolerance": config.replan_tolerance,
            "regrasps": config.regrasps, "regrasp_motion": config.regrasp_motion,
            "regrasp_length": config.regrasp_length,
            "contact_direction": config.contact_direction}}, f, indent=2)
    print(f"{garment.name}: {garment.num_vertices} vertices; stages {stages.task_ids}", flush=True)
    # The oracle (the IoU's reference) compiles and runs in a second thread beside the
    # closed loop: XLA compiles on one core, so the two compilations overlap.
    with ThreadPoolExecutor(max_workers=1) as pool:
        oracle_run = pool.submit(episode.run_oracle, [garment], stages.task_ids)
        t0 = time.time()
        out = episode.run_closed_loop(planner, [garment], stages, seed=args.seed, config=config)
        t_loop = time.time() - t0
        oracle = oracle_run.result()
    result = episode.score(category, garment, out["final"][0], oracle["final"][0])
    oracle_score = episode.score(category, garment, oracle["final"][0])
    result.update(task_ids=stages.task_ids, match_scores=stages.scores, category=category,
                  garment=garment.name, seconds_closed_loop=round(t_loop, 2),
                  plans_per_stage=out["trace"].plans_used[0].tolist(),
                  grasp_rounds_per_stage=out["trace"].rounds_used[0].tolist(),
                  oracle={k: oracle_score[k] for k in ("rectangularity", "area_ratio", "success")})
    tr = out["trace"]
    if tr.arm is not None:
        result["arm"] = {"unreachable_waypoints": tr.arm.unreachable[0].tolist(),
                         "colliding_waypoints": tr.arm.colliding[0].tolist(),
                         "speed_limited_waypoints": tr.arm.speed_limited[0].tolist(),
                         "grasps_skipped": tr.arm.grasp_skipped[0].tolist(),
                         "max_tracking_error_m": tr.arm.max_error[0].tolist(),
                         "bases": out["mounts"].pos[0].tolist()}
    if tr.camera is not None:
        result["camera"] = {"raster_overflow": bool(tr.camera.overflow[0]),
                            "garment_pixels_min": int(tr.camera.count[0].min())}
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump(result, f, indent=2)
    v = garment.num_vertices
    render.render_garment(garment.__class__(**{**garment.__dict__, "vertices": out["final"][0][:v]}),
                          os.path.join(args.out, "final.png"), keypoints=False)
    if not args.no_gif:
        frames = out["frames"][0][:, :v]
        if config.regrasps:  # rounds not run hold the stage's final state: leave them out
            per = config.frames_per_round
            ran = (np.arange(1 + config.regrasps)[None, :] < tr.rounds_used[0][:, None]).reshape(-1)
            frames = frames[np.repeat(ran, per)]
        overlay = None
        if tr.arm is not None:
            overlay = arm_meshes(out["mounts"], tr.arm.q[0][::2])
        render.render_mesh_gif(frames[::2], garment.faces, os.path.join(args.out, "fold.gif"),
                               overlay=overlay, size_px=400 if overlay is None else 520)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
