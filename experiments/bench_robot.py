"""Cost of the arm and the camera per closed-loop step, compile timed apart from run.

  python -m experiments.bench_robot --batch 1,16 [--out FILE.jsonl]

One closed-loop step (segment) = `--frames` frames (default 10) for B garments x 2 arms:
  segment_ik      execute_waypoints: warm-started IK per frame (12 its, joint limits) + the
                  speed-box IK the arm executes (12 its)
  stage_start     assign_arms: multistart IK (6 starts x 60 its) to both contacts
  servo           MJX stepping of both arms through the segment (8 steps of 2 ms a frame)
  capsule_push    push 2000 cloth vertices out of the 2 x 7 link capsules, per frame
  observe         render 640x480 depth + noise + 2048-point partial cloud (1200-vertex mesh)
  segment_floating  one closed-loop segment in the simulator, floating grippers (a
                  `--resolution` T-shirt, 6 steps a frame, self-collision on)
  segment_arm     the same segment executed by the arms (robot.execute_segment: IK path,
                  fingertip grippers, capsule push-out 3x a step); its line also gives
                  the arm's overhead over segment_floating
Prints one JSON line per (bench, batch) with "device".
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_robot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", default="1,16", help="comma-separated garment batch sizes")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", default="", help="comma-separated subset of benches")
    p.add_argument("--resolution", type=int, default=1200, help="T-shirt vertices (segment benches)")
    p.add_argument("--out", help="also append the JSON lines to this file")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from mfjax import perception, robot

    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    arm = robot.load_arm()
    mounts = robot.default_mounts()
    k = args.frames
    dt = 1.0 / 60.0
    only = set(filter(None, args.only.split(",")))
    out = open(args.out, "a") if args.out else None

    def timed(name, fn, inputs, b, per, extra=None):
        if only and name not in only:
            return None
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*inputs).compile()
        t_compile = time.perf_counter() - t0
        jax.block_until_ready(compiled(*inputs))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*inputs))
            times.append(time.perf_counter() - t0)
        t = float(np.median(times))
        rec = {"bench": name, "device": device, "batch": b, "frames": k, "compile_s": round(t_compile, 2),
               "run_s": round(t, 5), "per_garment_ms": round(1e3 * t / b, 4),
               "per_garment_frame_ms": round(1e3 * t / b / per, 4), **(extra(t) if extra else {})}
        line = json.dumps(rec)
        print(line, flush=True)
        if out:
            out.write(line + "\n")
            out.flush()
        return t

    rng = np.random.default_rng(0)
    g = sample = None
    for b in [int(x) for x in args.batch.split(",")]:
        start = np.stack([np.array([[-0.3, 0.1, 0.0], [0.3, 0.1, 0.0]])] * b).astype(np.float32)
        start[..., :2] += rng.uniform(-0.05, 0.05, start[..., :2].shape)
        tt = np.linspace(0, 1, k + 1)[1:, None]
        way = start[:, :, None, :] + tt * np.array([0.2, 0.0, 0.0]) * np.array([1, 1, 1]) \
            + np.sin(np.pi * tt) * np.array([0, 0, 0.1])
        way[:, 1] -= 2 * tt * np.array([0.2, 0, 0])  # the right arm folds towards -x
        way = jnp.asarray(way.astype(np.float32))
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        valid = jnp.ones((b, 2), bool)

        def stage_start(c, v, kk):
            return jax.vmap(lambda c1, v1, k1: robot.assign_arms(arm, mounts, c1, v1, k1))(c, v, kk)

        timed("stage_start", stage_start, (jnp.asarray(start), valid, keys), b, 1)
        q0 = jax.jit(stage_start)(jnp.asarray(start), valid, keys)[1].q

        def segment_ik(w, q):
            return jax.vmap(lambda w1, q1: robot.execute_waypoints(
                arm, mounts, w1, q1, jnp.ones(2, bool), dt)[0])(w, q)

        timed("segment_ik", segment_ik, (way, q0), b, k)
        q_path = jax.jit(lambda w, q: jax.vmap(lambda w1, q1: robot.execute_waypoints(
            arm, mounts, w1, q1, jnp.ones(2, bool), dt)[1].q)(w, q))(way, q0)

        def servo(q_start, qp):
            def one(m, q1, qp1):
                d0 = robot.init_data(arm, q1)
                return robot.track_joint_path(arm, m, d0, qp1, 8)[2]
            return jax.vmap(lambda qs, qps: jax.vmap(one)(mounts, qs, qps))(q_start, qp)

        timed("servo", servo, (q0, q_path), b, k)

        x = jnp.asarray(rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.2], (b, 2000, 3)).astype(np.float32))

        def push(x, q):
            def one(x1, q1):
                p0, p1, r = jax.vmap(lambda m, qq: robot.capsules(arm, m, qq))(mounts, q1)
                return robot.push_out_of_capsules(x1, p0.reshape(-1, 3), p1.reshape(-1, 3), r.reshape(-1))
            return jax.vmap(one)(x, q)

        timed("capsule_push", push, (x, q0), b, 1)

        if not only or "observe" in only:
            if sample is None:
                from mfjax.garments import sample_garments
                g = sample_garments(0, "short-sleeve", 1, resolution=1200)[0]
                sample = True
            cam = perception.d435()
            v = jnp.asarray(np.broadcast_to(np.asarray(g.vertices, np.float32), (b,) + g.vertices.shape))
            f = jnp.asarray(np.asarray(g.faces, np.int32))
            tile = perception.tile_for(cam, g.vertices, g.faces)

            def observe(v, kk):
                return jax.vmap(lambda v1, k1: perception.observe(cam, v1, f, k1, tile=tile)[0])(v, kk)

            timed("observe", observe, (v, keys), b, 1)

        if not only or only & {"segment_floating", "segment_arm"}:
            from mfjax import sim
            from mfjax.control.closed_loop import _segment_controls
            from mfjax.garments import sample_garments
            spf = 6
            gs = sample_garments(1, "short-sleeve", b, resolution=args.resolution)
            model, _ = sim.build_batch(gs)
            state = jax.jit(jax.vmap(lambda m: sim.init(m)))(model)
            setup = robot.make_arm_setup(vertices=[g.vertices for g in gs], arm=arm)
            y0 = np.array([g.vertices[:, 1].min() + 0.02 for g in gs], np.float32)
            grip = np.stack([np.stack([-0.15 + 0 * y0, y0, 0.006 + 0 * y0], -1),
                             np.stack([0.15 + 0 * y0, y0, 0.006 + 0 * y0], -1)], 1)  # [B, 2, 3]
            tt = np.linspace(0, 1, k + 1)[1:, None]
            seg = (grip[:, :, None] + tt * np.array([0.0, 0.15, 0.0])
                   + np.sin(np.pi * tt) * np.array([0.0, 0.0, 0.08])).astype(np.float32)
            on = jnp.ones(2, bool)
            grip, seg = jnp.asarray(grip), jnp.asarray(seg)

            def seg_floating(model, state, grip, seg):
                return jax.vmap(lambda m, s, g0, w: sim.rollout(
                    m, s, _segment_controls(g0, w, on, spf), spf)[0].positions)(model, state, grip, seg)

            t_float = timed("segment_floating", seg_floating, (model, state, grip, seg), b, k)
            q0 = jax.jit(jax.vmap(lambda mo, qp, c: robot.start_stage(
                robot.ArmSetup(arm=arm, mounts=mo, q_park=qp), c, on, jax.random.PRNGKey(0))[1]))(
                setup.mounts, setup.q_park, grip)

            def seg_arm(model, state, mounts, q_park, q0, seg):
                def one(m, s, mo, qp, q, w):
                    su = robot.ArmSetup(arm=arm, mounts=mo, q_park=qp)
                    return robot.execute_segment(su, m, s, q, w, on, spf)[0].positions
                return jax.vmap(one)(model, state, mounts, q_park, q0, seg)

            timed("segment_arm", seg_arm, (model, state, setup.mounts, setup.q_park, q0, seg), b, k,
                  extra=(lambda t: {"overhead_vs_floating": round(t / t_float, 3),
                                    "vertices": int(max(g.num_vertices for g in gs))})
                  if t_float else None)
    if out:
        out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
