"""FK benchmark (issue 2): Franka link poses + tool pose + 61 spheres at batch 1 .. 1M, forward and
forward+backward, both FK layouts; MJX `mjx.kinematics` on the same URDF and pinocchio (CPU) as peers.

    python -m bench.kinematics                           # GPU sizes
    python -m bench.kinematics --layouts linkwise,kernel  # the fused Pallas kernel vs linkwise
    python -m bench.kinematics --quick                   # CPU smoke run
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp

from bench._common import LiveRows, chain_time, loop_time, time_fn, write_table
from bench.kernel_profile import device_columns


def _jaxmotion_rows(sizes, layouts, rows, kernel_sizes=None):
    """`kernel_sizes`: the sizes for the "kernel" layout (on the CPU it runs in Pallas interpret
    mode, whose compile and run are slow: small batches only)."""
    import jaxmotion as jm

    robot = jm.load_robot("franka_panda")
    for layout in layouts:
        os.environ["JAXMOTION_FK_LAYOUT"] = layout
        fwd = jax.jit(lambda r, q: jm.forward_kinematics(r, q))
        bwd = jax.jit(jax.grad(lambda q, r: jnp.sum(jm.forward_kinematics(r, q).spheres)
                               + jnp.sum(jm.forward_kinematics(r, q).tool_poses)))
        for n in (kernel_sizes if layout == "kernel" and kernel_sizes is not None else sizes):
            q = jax.random.uniform(jax.random.PRNGKey(n), (n, 7), minval=robot.lower, maxval=robot.upper)
            tf = time_fn(fwd, robot, q)["median"]
            tb = time_fn(bwd, q, robot)["median"]
            lf = loop_time(lambda q: jm.forward_kinematics(robot, q), q)
            lb = loop_time(lambda q: bwd(q, robot), q)
            cf = chain_time(lambda q: jm.forward_kinematics(robot, q), q) * 1e6 if n <= CHAIN_MAX else "-"
            rows.append([f"jaxmotion ({layout})", n, tf * 1e6, tf / n * 1e9, tb * 1e6, tb / n * 1e9,
                         lf * 1e6, lf / n * 1e9, lb * 1e6, cf, *device_columns(fwd, (robot, q))])
    os.environ.pop("JAXMOTION_FK_LAYOUT", None)
    return rows


def set_fk_max_groups(n) -> str:
    """Make `FKKernelConfig(max_groups=n)` the FK kernel's default (for programs traced after this);
    returns a note for the table ('' when n is None)."""
    if n is None:
        return ""
    import dataclasses

    from jaxmotion_kernels import kinematics as K

    K.DEFAULT_FK_CONFIG = dataclasses.replace(K.DEFAULT_FK_CONFIG, max_groups=n)
    return f"\nFK kernel config: {K.DEFAULT_FK_CONFIG} (--fk-max-groups {n})."


def _mjx_model():
    """MuJoCo model of the same Franka URDF, for kinematics only: the URDF's inertias are not
    positive definite for MuJoCo's compiler, so they are rebalanced; static links are kept as bodies."""
    import mujoco
    from jaxmotion.robot.config import ROBOTS_DIR

    spec = mujoco.MjSpec.from_file(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"))
    spec.compiler.balanceinertia = True
    spec.compiler.fusestatic = False
    spec.compiler.discardvisual = True
    for b in spec.bodies:
        b.explicitinertial = True
        b.mass = max(b.mass, 1e-3)
        b.inertia = [1e-3, 1e-3, 1e-3]
        b.fullinertia = [float("nan")] * 6
    return spec.compile()


def _mjx_rows(sizes, rows):
    try:
        from mujoco import mjx

        m = _mjx_model()
        mx = mjx.put_model(m)
        fk = jax.jit(jax.vmap(lambda qpos: mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qpos)).xpos))
    except Exception as e:  # peer unavailable: say why in the table
        rows.append([f"mjx.kinematics (unavailable: {type(e).__name__}: {str(e)[:80]})"] + ["-"] * (len(HEADER) - 1))
        return rows
    for n in sizes:
        qpos = jax.random.uniform(jax.random.PRNGKey(n), (n, m.nq), minval=-1.0, maxval=1.0)
        t = time_fn(fk, qpos)["median"]
        lt = loop_time(fk, qpos)
        ct = chain_time(fk, qpos) * 1e6 if n <= CHAIN_MAX else "-"
        rows.append([f"mjx.kinematics ({m.nbody} bodies, link frames only)", n, t * 1e6, t / n * 1e9, "-", "-",
                     lt * 1e6, lt / n * 1e9, "-", ct, *device_columns(fk, (qpos,))])
    return rows


def _pinocchio_rows(rows, n_calls=2000):
    try:
        import pinocchio as pin
    except ImportError as e:
        rows.append([f"pinocchio (not installed here: {e})"] + ["-"] * (len(HEADER) - 1))
        return rows
    from jaxmotion.robot.config import ROBOTS_DIR

    model = pin.buildModelFromUrdf(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"))
    data = model.createData()
    qs = [pin.randomConfiguration(model) for _ in range(n_calls)]
    t0 = time.perf_counter()
    for q in qs:
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
    t = (time.perf_counter() - t0) / n_calls
    rows.append(["pinocchio (CPU, one config per call)", 1, t * 1e6, t * 1e9] + ["-"] * (len(HEADER) - 4))
    return rows


HEADER = ["impl", "batch", "fwd us/call", "fwd ns/config", "fwd+bwd us/call", "fwd+bwd ns/config",
          "fwd device us/call", "fwd device ns/config", "fwd+bwd device us/call", "fwd chained us/call",
          "fwd kernel span us (profiler)", "fwd device busy us (profiler)", "fwd kernels per call"]
CHAIN_MAX = 100_000  # the chained column's largest batch (8 calls' outputs are kept: memory)
TITLE = "Forward kinematics: Franka, 15 links + tool + 61 spheres"
NOTES = ("Targets (H100): 1M configurations <= 0.5 ms forward; batch 1000 >= 3x faster than MJX.\n"
         "jaxmotion computes link poses + tool pose + 61 sphere centres (fwd+bwd: gradient of their sum "
         "w.r.t. q); MJX computes body frames (`mjx.kinematics`, vmapped). pinocchio runs on the host CPU, "
         "one configuration per call (forwardKinematics + updateFramePlacements); where it is not "
         "installed (the GPU image lacks it: its wheels exceed the device's upload limit) the row says "
         "so, and `python -m bench.kinematics --cpu` measures it beside jaxmotion on a CPU.\n"
         "Columns 'us/call': wall time of one jitted call from Python, results blocked (dispatch included); "
         "'device': `bench._common.loop_time`, 32 calls chained inside one jitted fori_loop, per call "
         "(no per-call dispatch; each call's input depends on the previous outputs); 'chained': "
         "`bench._common.chain_time`, 8 calls written out one after another in one jitted function, per "
         "call (no loop trip either: a GPU while loop's ~30 us per trip is most of a small FK call's "
         "'device' time), batches up to 100k; 'kernel span (profiler)': `bench.kernel_profile.device_time`, "
         "20 calls under jax.profiler.trace, median over the calls of first kernel start to last kernel end "
         "on the device (neither dispatch nor loop trips: the device's own time for the call), the device "
         "busy time within it (the union of its kernels: without the gaps between launches) and the "
         "kernels it ran (GPU only).\n"
         "Layouts: 'dense' ((..., 3, 3) frames and dots, the default everywhere); 'linkwise' (the same "
         "frames, products as multiply-adds, an optimization barrier per link); 'kernel' (one fused Pallas "
         "kernel for the chain and its spheres, a second one for the gradient, jaxmotion_kernels/"
         "kinematics.py; on a CPU it runs in Pallas interpret mode, timed at small batches only, which "
         "measures nothing but that it runs); 'elementwise' (one array per "
         "frame entry) is timed only with --elementwise: on an H100 its compile did not finish within "
         "75 s in an earlier run (XLA duplicates producers along the unrolled chain).")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    ap.add_argument("--cpu", action="store_true",
                    help="CPU run: jaxmotion (dense layout) and pinocchio on this machine, no MJX "
                         "(its kinematics compile takes minutes on the CPU); writes kinematics_cpu.md")
    ap.add_argument("--elementwise", action="store_true", help="also time the elementwise FK layout")
    ap.add_argument("--sizes", default=None, help="comma-separated batches (default: per mode)")
    ap.add_argument("--mjx-sizes", default=None, help="comma-separated MJX batches (default 1,1000,100000 on a GPU)")
    ap.add_argument("--name", default=None, help="result name (default kinematics[_cpu])")
    ap.add_argument("--layouts", default="dense,linkwise",
                    help="FK layouts timed at every size (of dense, linkwise, elementwise, kernel)")
    ap.add_argument("--fk-max-groups", type=int, default=None,
                    help="the FK kernel's FKKernelConfig.max_groups (column groups at small batches; default: the config's)")
    args = ap.parse_args(argv)
    on_cpu = args.quick or args.cpu
    label = set_fk_max_groups(args.fk_max_groups)
    if args.quick:
        sizes, mjx_sizes = [1, 100, 1000], []
    elif args.cpu:
        sizes, mjx_sizes = [1, 100, 1000, 10_000, 100_000], []
    else:
        sizes, mjx_sizes = [1, 100, 1000, 10_000, 100_000, 1_000_000], [1, 1000, 100_000]
    if args.sizes:
        sizes = [int(x) for x in args.sizes.split(",") if x]
    if args.mjx_sizes is not None:
        mjx_sizes = [int(x) for x in args.mjx_sizes.split(",") if x]
    name = args.name or ("kinematics_cpu" if on_cpu else "kinematics")
    rows = LiveRows(name, TITLE, HEADER, NOTES + label)
    layouts = args.layouts.split(",")
    from jaxmotion.robot.kinematics import LAYOUTS

    unknown = [lay for lay in layouts if lay not in LAYOUTS]
    if unknown:
        ap.error(f"--layouts: unknown {unknown}; choose from {LAYOUTS}")
    from jaxmotion_kernels.config import on_gpu

    interpret = not on_gpu()
    kernel_sizes = [n for n in sizes if n <= (100 if args.quick else 1000)] if interpret else None
    _jaxmotion_rows(sizes, layouts, rows, kernel_sizes)
    if mjx_sizes:
        _mjx_rows(mjx_sizes, rows)
    else:
        rows.append(["mjx.kinematics (not run on the CPU)"] + ["-"] * (len(HEADER) - 1))
    _pinocchio_rows(rows, 200 if args.quick else 5000)
    if args.elementwise:
        _jaxmotion_rows([1000, 1_000_000] if not on_cpu else [1000], ["elementwise"], rows)
    write_table(name, TITLE, HEADER, rows, notes=NOTES + label)


if __name__ == "__main__":
    main()
