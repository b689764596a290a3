"""FK benchmark (issue 2): Franka link poses + tool pose + 61 spheres at batch 1 .. 1M, forward and
forward+backward, both FK layouts; MJX `mjx.kinematics` on the same URDF and pinocchio (CPU) as peers.

    python -m bench.kinematics            # GPU sizes
    python -m bench.kinematics --quick    # CPU smoke run
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench._common import time_fn, write_table


def _jaxmotion_rows(sizes, layouts):
    import jaxmotion as jm

    robot = jm.load_robot("franka_panda")
    rows = []
    for layout in layouts:
        os.environ["JAXMOTION_FK_LAYOUT"] = layout
        fwd = jax.jit(lambda r, q: jm.forward_kinematics(r, q))
        bwd = jax.jit(jax.grad(lambda q, r: jnp.sum(jm.forward_kinematics(r, q).spheres)
                               + jnp.sum(jm.forward_kinematics(r, q).tool_poses)))
        for n in sizes:
            q = jax.random.uniform(jax.random.PRNGKey(n), (n, 7), minval=robot.lower, maxval=robot.upper)
            tf = time_fn(fwd, robot, q)["median"]
            tb = time_fn(bwd, q, robot)["median"]
            rows.append([f"jaxmotion ({layout})", n, tf * 1e6, tf / n * 1e9, tb * 1e6, tb / n * 1e9])
    os.environ.pop("JAXMOTION_FK_LAYOUT", None)
    return rows


def _mjx_rows(sizes):
    try:
        import mujoco
        from mujoco import mjx
    except ImportError as e:
        return [[f"mjx (not installed: {e})", "-", "-", "-", "-", "-"]]
    from jaxmotion.robot.config import ROBOTS_DIR

    spec = mujoco.MjSpec.from_file(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"))
    m = spec.compile()
    mx = mjx.put_model(m)
    rows = []
    fk = jax.jit(jax.vmap(lambda qpos: mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qpos)).xpos))
    for n in sizes:
        qpos = jnp.zeros((n, m.nq))
        t = time_fn(fk, qpos)["median"]
        rows.append(["mjx.kinematics", n, t * 1e6, t / n * 1e9, "-", "-"])
    return rows


def _pinocchio_rows(n_calls=2000):
    try:
        import pinocchio as pin
    except ImportError as e:
        return [[f"pinocchio (not installed: {e})", "-", "-", "-", "-", "-"]]
    from jaxmotion.robot.config import ROBOTS_DIR

    model = pin.buildModelFromUrdf(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"))
    data = model.createData()
    qs = [pin.randomConfiguration(model) for _ in range(n_calls)]
    t0 = time.perf_counter()
    for q in qs:
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
    t = (time.perf_counter() - t0) / n_calls
    return [["pinocchio (CPU, one config per call)", 1, t * 1e6, t * 1e9, "-", "-"]]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    sizes = [1, 100, 1000] if args.quick else [1, 100, 1000, 10_000, 100_000, 1_000_000]
    layouts = ["dense"] if args.quick else ["elementwise", "dense"]
    rows = _jaxmotion_rows(sizes, layouts)
    rows += _mjx_rows([1, 100] if args.quick else [1, 100, 1000, 10_000])
    rows += _pinocchio_rows(200 if args.quick else 2000)
    write_table("kinematics", "Forward kinematics: Franka, 15 links + tool + 61 spheres",
                ["impl", "batch", "fwd us/call", "fwd ns/config", "fwd+bwd us/call", "fwd+bwd ns/config"], rows,
                notes="Targets: 1M configurations <= 0.5 ms forward; batch 1000 >= 3x faster than MJX.")


if __name__ == "__main__":
    main()
