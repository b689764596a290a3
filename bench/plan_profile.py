"""Benchmark: where `plan_batch`'s time goes, stage by stage and term by term, at several batch sizes.

Each stage of one motion-generation attempt (IK, seeding, trajopt stage 1 and 2, finish) is jitted
alone, vmapped over B MotionBenchMaker problems (pose goals, the first problems of every scene in
turn), and timed warm (`bench._common.time_fn`). The trajectory cost is then split into its terms,
each evaluated with its gradient for all B x N seeds at once: kinematics of the interpolated samples,
world collision, self collision, the whole cost. From these, the time of one L-BFGS iteration and the
number of cost evaluations per attempt give the expected stage times, so a slow stage shows whether
it is the cost or the solver around it.

    python -m bench.plan_profile --sizes 1,100,700

Writes bench/results/plan_profile.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="1,100,700")
    p.add_argument("--config", default="default", help="bench.motion_gen's --config")
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)

    import jaxmotion as jm
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench._common import LiveRows, device_name, time_fn, write_table
    from bench.motion_gen import capacity_for, load_dataset, plan_config, scenes_interleaved
    import dataclasses

    from jaxmotion.costs.backend import self_cost, world_cost
    from jaxmotion.costs.collision import _world_cost_autodiff
    from jaxmotion_kernels.config import resolve_impl
    from jaxmotion.planning import motion_gen as mg
    from jaxmotion.planning import trajopt as to
    from jaxmotion.robot.kinematics import tool_frames_and_spheres
    from jaxmotion.world import World, stack_worlds

    cfg, cfg_label = plan_config(args.config)
    tc = cfg.trajopt
    robot = jm.load_robot("franka_panda")
    problems, allp = load_dataset("mbm", None, cage_fix=True)
    cap = capacity_for(allp)
    order = scenes_interleaved(problems)
    fk_hand = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
    n_seeds = len(mg._seed_layout(cfg))
    ls = len(tc.lbfgs.line_search_scales)
    notes = (f"Measured on {device_name()}. Config: {cfg_label}; {n_seeds} trajopt seeds per problem, horizon "
             f"{tc.horizon}, interp_steps {tc.interp_steps}, {tc.stages} stages x {tc.lbfgs.max_iterations} L-BFGS "
             f"iterations, {ls} line-search scales; IK {cfg.ik.num_seeds} seeds. MotionBenchMaker pose goals, "
             "scenes interleaved; one attempt (attempt 0). Times: median wall time of the jitted, vmapped stage "
             "(ms per call and per problem). The cost rows are one evaluation for all B x N seeds; the last column "
             "says how many such evaluations one attempt makes. The term rows take the gradient of the term alone "
             "(spheres held fixed for the collision terms, so FK is not in them). Peers in the same run: stage 1 "
             "with LBFGSConfig(trial_gradients=True) (gradients at every line-search trial, the default before "
             "the values-first search) and, where the reference collision cost runs, its derivative by autodiff "
             "(before the closed-form JVP).")
    title = "Plan stages and cost terms by batch size"
    header = ["batch", "stage / term", "ms per call", "ms per problem", "evaluations"]
    rows = LiveRows(args.name or "plan_profile", title, header, notes)
    for B in [int(s) for s in args.sizes.split(",")]:
        sel = order[:B]
        worlds = stack_worlds([World.from_obstacles(q["obstacles"], cap) for q in sel])
        starts = jnp.asarray(np.asarray([q["start"] for q in sel], np.float32))
        gq = jnp.asarray(np.asarray([q["goal"] for q in sel], np.float32))
        gp = fk_hand(gq)[:, None, None, :]  # (B, G=1, n_tools=1, 7)
        keys = jax.random.split(jax.random.PRNGKey(0), B)

        ik = jax.jit(jax.vmap(lambda w, s, g, q, k: mg._ik_targets(robot, w, s, g, q, k, cfg, False)))
        targets, target_ok = ik(worlds, starts, gp, gq, keys)[:2]
        seeds_fn = jax.jit(jax.vmap(lambda w, s, t, ok, k: to.prepare_seeds(
            mg._seeds(robot, w, s, t, ok, jnp.int32(0), k, cfg)[0], tc.seed_timing)))
        seeds = seeds_fn(worlds, starts, targets, target_ok, keys)
        dt0 = jnp.full(seeds.shape[:2], tc.initial_dt, seeds.dtype)
        def stage_fn(c):
            return jax.jit(jax.vmap(
                lambda w, s, x, d, g, q, k, i: to.trajopt_stage(robot, w, s, x, d, g, q, k, i, c, False),
                in_axes=(0, 0, 0, 0, 0, 0, 0, None)))
        stage = stage_fn(tc)
        tr1, dt1, opt1 = stage(worlds, starts, seeds, dt0, gp, targets[:, 0], keys, jnp.int32(0))
        finish = jax.jit(jax.vmap(lambda w, x, d, x0, d0, g, q: to.finish_stages(robot, w, x, d, x0, d0, g, q, tc,
                                                                                 False)))

        def row(name, sec, evals=None):
            rows.append([B, name, sec["median"] * 1e3, sec["median"] * 1e3 / B, evals if evals else "-"])

        row("IK (_ik_targets)", time_fn(ik, worlds, starts, gp, gq, keys, repeat=5, min_time=0.0))
        row("seeding", time_fn(seeds_fn, worlds, starts, targets, target_ok, keys, repeat=5, min_time=0.0))
        row("trajopt stage 1", time_fn(stage, worlds, starts, seeds, dt0, gp, targets[:, 0], keys, jnp.int32(0),
                                       repeat=5, min_time=0.0))
        row("trajopt stage 2", time_fn(stage, worlds, starts, tr1, dt1, gp, targets[:, 0], keys, jnp.int32(1),
                                       repeat=5, min_time=0.0))
        # the peer in the same run: the line search with every trial's gradient (the earlier default)
        stage_all = stage_fn(dataclasses.replace(tc, lbfgs=dataclasses.replace(tc.lbfgs, trial_gradients=True)))
        row("  trajopt stage 1, gradients at every line-search trial", time_fn(
            stage_all, worlds, starts, seeds, dt0, gp, targets[:, 0], keys, jnp.int32(0), repeat=5, min_time=0.0))
        row("finish (retime, check, interpolate)", time_fn(finish, worlds, opt1, dt0, seeds, dt0, gp, targets[:, 0],
                                                            repeat=5, min_time=0.0))

        # the cost's terms, with gradients, for all B x N seeds
        held_x = seeds  # (B, N, T, dof)

        def per_seed(f):
            return jax.jit(jax.vmap(jax.vmap(f, in_axes=(0, 0, None, None, None, None)),
                                    in_axes=(0, 0, 0, 0, 0, 0)))

        def cost(x, d, w, s, g, q):
            return to.trajectory_cost(x, d, robot, w, s, g, x[-1], tc, True)
        vg = per_seed(jax.value_and_grad(cost))
        c_only = per_seed(cost)
        args_ = (held_x, dt0, worlds, starts, gp, targets[:, 0])
        row("cost + gradient (all seeds)", time_fn(vg, *args_, repeat=10, min_time=0.0),
            f"x {tc.stages * tc.lbfgs.max_iterations} per attempt")
        row("cost only (all seeds)", time_fn(c_only, *args_, repeat=10, min_time=0.0),
            f"x {tc.stages * tc.lbfgs.max_iterations * ls} per attempt (line search)")
        m = max(tc.interp_steps, 1)

        def fk_term(x, d, w, s, g, q):
            qs = to.sample_segments(x, d, m) if tc.interp_steps > 0 else x
            R, t, sp = tool_frames_and_spheres(robot, qs)
            return jnp.sum(sp) + jnp.sum(R) + jnp.sum(t)

        def world_term_of(cost):
            def term(x, d, w, s, g, q):
                qs = to.sample_segments(x, d, m) if tc.interp_steps > 0 else x
                sp = jax.lax.stop_gradient(tool_frames_and_spheres(robot, qs)[2]) + 0.0 * x[0, 0]
                return jnp.sum(cost(w, sp))
            return term
        world_term = world_term_of(lambda w, sp: world_cost(w, sp, tc.activation_distance, tc.collision_impl))
        # the reference's derivative by autodiff (before its closed form)
        world_term_autodiff = world_term_of(
            lambda w, sp: _world_cost_autodiff(w, sp, jnp.asarray(tc.activation_distance, sp.dtype)))

        def self_term(x, d, w, s, g, q):
            sp = jax.lax.stop_gradient(tool_frames_and_spheres(robot, x)[2]) + 0.0 * x[0, 0]
            return jnp.sum(self_cost(sp, robot.self_collision_pairs, robot.self_collision_buffer, tc.collision_impl))

        terms = [("kinematics of the samples", fk_term), ("world collision of the samples", world_term)]
        if resolve_impl(tc.collision_impl) == "reference":
            terms.append(("world collision of the samples, autodiff of the reference", world_term_autodiff))
        for name, f in terms + [("self collision of the waypoints", self_term)]:
            row(f"  {name} (+ gradient)", time_fn(per_seed(jax.value_and_grad(f)), *args_, repeat=10, min_time=0.0))
        jax.clear_caches()

    write_table(args.name or "plan_profile", title, header, list(rows), notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
