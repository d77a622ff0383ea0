#!/usr/bin/env python3
"""PyRoki's online trajectory optimization on the problem `teleop bench solve
--horizon H` solves, timed on this machine's CPU, as JSON.

Not part of the test suite. Needs `pip install almond-pyroki` (the `pyroki`
module; it pulls JAX). Usage:

    python3 scripts/pyroki_horizon.py [--horizon 8] [--dt 0.04] [--obstacles 64]
        [--iterations 20] [--solves 200]

The problem follows PyRoki's online-planning example (knot 0 tied to the
start configuration by a stiff cost, then H knots; pose tracking at every
knot, velocity smoothness, velocity and joint limits, rest posture,
manipulability, world collision), warm-started from the previous solution
shifted by one knot, `--iterations` Levenberg-Marquardt steps per solve. The
robot is the repository's robots/fr3.urdf (its capsule collision model),
the obstacles a table half-space plus `--obstacles - 1` spheres around the
arm, the target circling like the bench's. Self-collision is left out, as
teleop-rt's optimizer has none.
"""

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--dt", type=float, default=0.04)
    ap.add_argument("--obstacles", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--solves", type=int, default=200)
    ap.add_argument("--urdf", default=os.path.join(os.path.dirname(__file__), "..", "robots", "fr3.urdf"))
    a = ap.parse_args()

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import jax_dataclasses as jdc
    import jaxlie
    import jaxls
    import numpy as onp
    import pyroki as pk
    import yourdfpy

    jax.config.update("jax_enable_x64", False)

    urdf = yourdfpy.URDF.load(a.urdf, load_meshes=False, build_collision_scene_graph=True, load_collision_meshes=True)
    robot = pk.Robot.from_urdf(urdf)
    robot_coll = pk.collision.RobotCollision.from_urdf(urdf)
    tip = "fr3_hand_tcp" if "fr3_hand_tcp" in robot.links.names else robot.links.names[-1]
    tip_index = jnp.array([robot.links.names.index(tip)], dtype=jnp.int32)

    ready = onp.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
    n_act = robot.joints.num_actuated_joints
    q0 = onp.zeros(n_act)
    q0[:7] = ready
    start_pose = jaxlie.SE3(robot.forward_kinematics(jnp.array(q0))[tip_index[0]])
    start_pos = onp.array(start_pose.translation())

    # Obstacles: the table and spheres 0.3-0.8 m from the tip (a few nearer).
    rng = onp.random.default_rng(42)
    n_sph = max(a.obstacles - 1, 0)
    centres, radii = [], []
    for k in range(n_sph):
        near = k < 6
        while True:
            d = rng.normal(size=3)
            d /= onp.linalg.norm(d)
            r = 0.02 + 0.04 * rng.random()
            c = start_pos + d * ((0.15 + 0.05 * rng.random()) if near else (0.3 + 0.5 * rng.random()))
            if c[2] - r > 0.0:
                break
        centres.append(c)
        radii.append(r)
    spheres = pk.collision.Sphere.from_center_and_radius(onp.array(centres), onp.array(radii))
    table = pk.collision.HalfSpace.from_point_and_normal(onp.zeros(3), onp.array([0.0, 0.0, 1.0]))
    world = [table] + ([spheres] if n_sph else [])

    steps = a.horizon + 1  # knot 0 = the start configuration

    @jdc.jit
    def solve(start_cfg, target_wxyz_xyz, init_traj, world_geoms, steps: jdc.Static[int]):
        traj = robot.joint_var_cls(jnp.arange(steps))
        prev = robot.joint_var_cls(jnp.arange(steps - 1))
        nxt = robot.joint_var_cls(jnp.arange(1, steps))
        target = jaxlie.SE3(target_wxyz_xyz[None])
        batched = jax.tree.map(lambda x: x[None], robot)
        batched_coll = jax.tree.map(lambda x: x[None], robot_coll)

        @jaxls.Cost.create_factory(name="StartCfg")
        def start_cost(vals, var):
            return (vals[var] - start_cfg).flatten() * 100.0

        costs = [
            start_cost(robot.joint_var_cls(0)),
            pk.costs.pose_cost(batched, traj, target, tip_index, pos_weight=100.0, ori_weight=50.0),
            pk.costs.smoothness_cost(prev, nxt, weight=10.0),
            pk.costs.limit_velocity_cost(batched, prev, nxt, dt=a.dt, weight=10.0),
            pk.costs.limit_cost(batched, traj, weight=100.0),
            pk.costs.rest_cost(traj, jnp.array(traj.default_factory())[None], weight=0.01),
            pk.costs.manipulability_cost(batched, traj, target_link_indices=tip_index, weight=0.01),
        ]
        for g in world_geoms:
            costs.append(
                pk.costs.world_collision_cost(
                    batched, batched_coll, traj, jax.tree.map(lambda x: x[None], g), margin=0.1, weight=20.0
                )
            )
        sol = (
            jaxls.LeastSquaresProblem(costs, [traj])
            .analyze()
            .solve(
                verbose=False,
                initial_vals=jaxls.VarValues.make([traj.with_value(init_traj)]),
                termination=jaxls.TerminationConfig(max_iterations=a.iterations),
            )
        )
        return sol[traj]

    def target_at(t):
        ang = t * 0.1 / 0.04
        p = start_pos + onp.array([0.04 * (math.cos(ang) - 1.0), 0.04 * math.sin(ang), 0.02 * math.sin(0.3 * t)])
        return jnp.array(onp.concatenate([onp.array(start_pose.rotation().wxyz), p]))

    traj = jnp.tile(jnp.array(q0)[None], (steps, 1))
    t0 = time.perf_counter()
    traj = solve(jnp.array(q0), target_at(0.0), traj, world, steps)
    traj.block_until_ready()
    compile_s = time.perf_counter() - t0

    times = []
    cfg = onp.array(traj[1])
    for k in range(a.solves):
        t = (k + 1) * a.dt
        init = jnp.concatenate([traj[1:], traj[-1:]], axis=0)  # shift by one knot
        t0 = time.perf_counter()
        traj = solve(jnp.array(cfg), target_at(t), init, world, steps)
        traj.block_until_ready()
        times.append(time.perf_counter() - t0)
        cfg = onp.array(traj[1])

    times_ms = sorted(x * 1e3 for x in times)

    def pct(p):
        return times_ms[min(len(times_ms) - 1, int(p * len(times_ms)))]

    print(
        json.dumps(
            {
                "solver": "pyroki (jaxls Levenberg-Marquardt)",
                "horizon": a.horizon,
                "knot_dt_s": a.dt,
                "obstacles": a.obstacles,
                "iterations_per_solve": a.iterations,
                "solves": len(times_ms),
                "compile_s": compile_s,
                "p50_ms": pct(0.5),
                "p99_ms": pct(0.99),
                "mean_ms": statistics.fmean(times_ms),
                "max_ms": times_ms[-1],
                "device": str(jax.devices()[0]),
                "jax": jax.__version__,
                "cpu": platform.processor() or platform.machine(),
                "robot_collision_links": int(robot_coll.num_links),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
