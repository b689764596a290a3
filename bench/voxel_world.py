"""Voxel grids and mesh obstacles: accuracy, build time, cost time against the same obstacle as an
analytic cuboid, and planning in the bundled mesh scene (scenes/franka_arch.yml).

(a) accuracy: a 0.3 x 0.2 x 0.5 m box given as a 12-triangle mesh, stored at several grid
    resolutions (0.15 m padding), against the exact box distance on 20k random points within
    10 cm of its surface; with the grid build time. Also the build time of the arch (28
    triangles) and of a Franka collision mesh (panda_link0, 200 triangles).
(b) cost time: discrete world cost value + gradient for a batch of Franka configurations (61
    spheres each, FK beforehand) against a world of 8 cuboids plus the box, the box either as a
    voxel grid (the reference path adds the grid lookup) or as a 9th cuboid (the peer); and the
    swept cost at a trajopt size (12 seeds x 32 steps).
(c) planning: each franka_arch problem planned with the default planner (warm wall time, second
    call) and validated with jaxmotion.validate (the robot's collision meshes against the arch's
    triangles, fcl).

Usage: python bench/voxel_world.py [--sizes 1000,100000] [--no-plan]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import device_name, markdown_table, time_fn, write_table  # noqa: E402
import jaxmotion as jm  # noqa: E402
from jaxmotion.world import World, WorldCapacity, read_scene  # noqa: E402

BOX = np.array([0.3, 0.2, 0.5])
BOX_POSE = [0.55, 0.0, 0.3, 0.9238795, 0.0, 0.0, 0.3826834]
SHELF = [{"name": f"c{i}", "dims": d, "pose": p} for i, (d, p) in enumerate([
    ([1.4, 1.6, 0.05], [0.4, 0.0, -0.035, 1, 0, 0, 0]), ([0.3, 0.02, 0.3], [0.5, 0.4, 0.14, 1, 0, 0, 0]),
    ([0.12, 0.12, 0.2], [0.4, -0.45, 0.09, 1, 0, 0, 0]), ([0.05, 0.8, 0.8], [-0.5, 0.0, 0.4, 1, 0, 0, 0]),
    ([0.6, 0.05, 0.5], [0.2, 0.7, 0.3, 1, 0, 0, 0]), ([0.6, 0.05, 0.5], [0.2, -0.7, 0.3, 1, 0, 0, 0]),
    ([0.8, 0.8, 0.04], [0.3, 0.0, 1.2, 1, 0, 0, 0]), ([0.1, 0.1, 0.1], [0.7, 0.3, 0.6, 1, 0, 0, 0])])]


def box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def accuracy_rows(resolutions):
    import trimesh

    m = trimesh.creation.box(extents=BOX)
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5 * BOX - 0.1, 0.5 * BOX + 0.1, (60000, 3))
    p = p[np.abs(box_sdf(p, 0.5 * BOX)) < 0.1][:20000]
    exact = box_sdf(p, 0.5 * BOX)
    look = jax.jit(jm.voxel_distance)
    rows = []
    for res in resolutions:
        t0 = time.perf_counter()
        g = jm.voxel_grid_from_mesh(m.vertices, m.faces, res)
        build = time.perf_counter() - t0
        half = 0.5 * np.asarray(g["dims"])
        d = np.asarray(look(jnp.asarray(p - g["center"], jnp.float32), half, g["sdf"]))
        err = np.abs(d - exact)
        rows.append([f"box mesh (12 triangles), {res}^3", f"{1000 * (2 * half.max()) / (res - 1):.1f}",
                     1000 * float(np.median(err)), 1000 * float(np.percentile(err, 99)), 1000 * float(err.max()),
                     build])
    root = Path(__file__).resolve().parents[1]
    for name, path in (("arch", root / "scenes/meshes/arch.obj"),
                       ("panda_link0 collision mesh", root / "robots/franka_panda/meshes/collision/link0.obj")):
        if not path.is_file():
            continue
        mesh = trimesh.load(str(path), force="mesh")
        t0 = time.perf_counter()
        g = jm.voxel_grid_from_mesh(mesh.vertices, mesh.faces, 32)
        build = time.perf_counter() - t0
        rows.append([f"{name}: {len(mesh.faces)} triangles, 32^3",
                     f"{1000 * float(np.max(g['dims'])) / 31:.1f}", "-", "-", "-", build])
    return rows


def worlds():
    import trimesh

    box = trimesh.creation.box(extents=BOX)
    mesh_world = World.from_obstacles({"cuboid": SHELF, "mesh": {"box": {"pose": BOX_POSE, "vertices": box.vertices,
                                                                      "faces": box.faces}}},
                                      WorldCapacity(cuboids=8, cylinders=0, capsules=0, spheres=0, voxels=1))
    cub_world = World.from_obstacles({"cuboid": SHELF + [{"name": "box", "dims": BOX.tolist(), "pose": BOX_POSE}]},
                                     WorldCapacity(cuboids=9, cylinders=0, capsules=0, spheres=0))
    return mesh_world, cub_world


def cost_rows(sizes):
    from jaxmotion.costs.backend import swept_cost, world_cost

    robot = jm.load_robot("franka_panda")
    mesh_world, cub_world = worlds()
    rows = []
    fk = jax.jit(lambda q: jm.forward_kinematics(robot, q).spheres)
    for n in sizes:
        u = jax.random.uniform(jax.random.PRNGKey(n), (n, robot.dof))
        spheres = jax.block_until_ready(fk(robot.lower + u * (robot.upper - robot.lower)))
        vg = jax.jit(jax.value_and_grad(lambda w, s: jnp.sum(world_cost(w, s, 0.025, "auto")), argnums=1))
        t_mesh = time_fn(vg, mesh_world, spheres)["median"]
        t_cub = time_fn(vg, cub_world, spheres)["median"]
        diff = float(jnp.max(jnp.abs(jax.vmap(lambda s: world_cost(mesh_world, s, 0.025, "auto"))(spheres)
                                     - jax.vmap(lambda s: world_cost(cub_world, s, 0.025, "auto"))(spheres))))
        rows.append([f"world cost value+grad, {n} configs", 1e9 * t_mesh / n, 1e9 * t_cub / n, "ns/config", diff])
    seeds, T = 12, 32
    q0 = robot.lower + jax.random.uniform(jax.random.PRNGKey(1), (seeds, 1, robot.dof)) * (robot.upper - robot.lower)
    q1 = robot.lower + jax.random.uniform(jax.random.PRNGKey(2), (seeds, 1, robot.dof)) * (robot.upper - robot.lower)
    q = q0 + jnp.linspace(0, 1, T)[None, :, None] * (q1 - q0)
    traj = jax.block_until_ready(fk(q))
    sg = jax.jit(jax.value_and_grad(lambda w, s: jnp.sum(swept_cost(w, s, 0.05, 0.025, 4, True, "auto")),
                                    argnums=1))
    t_mesh = time_fn(sg, mesh_world, traj)["median"]
    t_cub = time_fn(sg, cub_world, traj)["median"]
    rows.append([f"swept cost value+grad, {seeds} x {T} steps", 1e6 * t_mesh, 1e6 * t_cub, "us/call", "-"])
    return rows


def plan_rows():
    from jaxmotion.validate import validate

    robot = jm.load_robot("franka_panda")
    sc = read_scene("franka_arch")  # the smallest capacity that holds it, as `jaxmotion plan` does
    sc = read_scene("franka_arch", capacity=WorldCapacity(0, 0, 0, 0).fits(sc.world.counts()))
    rows = []
    for i, p in enumerate(sc.problems):
        gp = p["goal_pose"]
        goal = jnp.asarray(list(gp["position_xyz"]) + list(gp["quaternion_wxyz"]), jnp.float32)
        start = jnp.asarray(p["start"], jnp.float32)
        key = jax.random.PRNGKey(i)
        jax.block_until_ready(jm.plan(robot, sc.world, start, goal, key=key))  # compile (first problem)
        t0 = time.perf_counter()
        res = jax.block_until_ready(jm.plan(robot, sc.world, start, goal, key=key))
        wall = time.perf_counter() - t0
        ok = bool(res.success)
        v = validate(res, robot, sc.world, goal=goal, start=np.asarray(start)) if ok else None
        rows.append([p["name"], jm.status.name(res.status), "yes" if v is not None and v.valid else "no",
                     float(res.motion_time) if ok else "-", 1000 * v.min_distance if v is not None else "-",
                     1000 * wall])
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,100000")
    ap.add_argument("--resolutions", default="16,32,48,64")
    ap.add_argument("--no-plan", action="store_true")
    args = ap.parse_args()
    tag = "gpu" if jax.devices()[0].platform == "gpu" else "cpu"
    acc = accuracy_rows([int(r) for r in args.resolutions.split(",")])
    print(acc, flush=True)
    cost = cost_rows([int(s) for s in args.sizes.split(",")])
    print(cost, flush=True)
    sections = ["## Cost time: the box as a voxel grid vs as a cuboid (same 8 other cuboids)", "",
                *markdown_table(["cost", "box as voxel grid", "box as cuboid (peer)", "unit",
                         "max |cost difference|"], cost)]
    if not args.no_plan:
        sections += ["", "## Planning in scenes/franka_arch.yml (default PlanConfig, no robot-mesh check; "
                     "validated with jaxmotion.validate against the arch's triangles)", "",
                     *markdown_table(["problem", "status", "validated", "motion time (s)",
                              "min mesh distance (mm; any obstacle: the table is 1 cm below the base)",
                              "plan wall time, warm (ms)"], plan_rows())]
    write_table(f"voxel_world_{tag}", "Voxel grids and mesh obstacles",
                ["grid", "spacing (mm, largest axis)", "median |error| (mm)", "p99 |error| (mm)",
                 "max |error| (mm)", "build time (s)"], acc,
                notes=(f"Device: {device_name()}. Accuracy: the grid's trilinear distance vs the exact box "
                       "distance at 20k random points within 10 cm of the surface. Build time includes "
                       "the jit compile of the mesh distance for each new size."),
                extra_sections="\n".join(sections))


if __name__ == "__main__":
    main()
