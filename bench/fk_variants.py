"""What limits the FK kernel at large batches: the forward kernel (tool frames + 61 spheres) timed
with one change at a time, each patched in for its own trace (the library code is unchanged).

    python -m bench.fk_variants --batch 1000000 --config chunk=64 --name fk_variants

Variants ('+' joins changes):
- base: the kernel as it is;
- leaf_evict_last: the robot-leaf scalar loads with `eviction_policy="evict_last"` (the same ~440
  scalars per program, kept in L1 while the outputs stream past);
- store_evict_first: the output tile stores with `eviction_policy="evict_first"`;
- const_leaves: the robot's leaves as compile-time constants (no leaf loads at all): the ceiling
  of any cheaper way to read them, not a usable kernel (one compile per robot value);
- no_chain: every link frame made of q entries instead of the joint chain (no matmuls, no sin /
  cos): the outputs' cost (sphere transforms, tile assembly, stores) without the chain; wrong
  values by design (its error column is not a check);
- spheres_only: no frame outputs (links=(), what `sphere_positions` runs): the tool frames'
  narrow (9- and 3-column) arrays left out;
- all_links: every link's frame (R 9 n and t 3 n columns) instead of the tool frames: what
  `forward_kinematics` writes before its quaternion conversion;
- poses: every link's pose (7 n columns, [t, quat] computed in the kernel, `poses_and_spheres`):
  what `forward_kinematics` runs in the kernel layout (with no_chain: the outputs' cost alone);
- pad64: 3 zero spheres appended (64 spheres, 256-float rows of 1024 bytes, so every row starts on
  a 128-byte line; the Franka's 244-float rows start mid-sector on odd rows): what the row stride's
  misalignment costs (since FKKernelConfig.aligned_rows the base kernel stores odd rows from a sector
  boundary; `--config aligned_rows=False` compares against the unshifted stores).
`--config` sets the FKKernelConfig of every variant; `min_programs=65536,min_block_b=128,max_groups=4`
forces 4 column groups at 1M (each program runs the chain up to its group's links and writes a
quarter of the tiles).
Times: device time per call (bench._common.loop_time: 32 chained calls in one jitted loop) and the
wall time of one call (time_fn); 'GB/s' = bytes written / device time.
"""

from __future__ import annotations

import argparse
import types

import jax
import numpy as np

from bench._common import loop_time, time_fn, write_table

HEADER = ["batch", "variant", "config (forward)", "block / warps", "floats / config", "fwd wall us", "fwd device us",
          "GB/s written", "max |err| vs the first variant with the same outputs"]


def _padded(robot, n_spheres: int):
    """`robot` with zero-radius spheres at the origin of its last sphere link appended, up to n_spheres."""
    import dataclasses as dc

    import jax.numpy as jnp

    from jaxmotion._pytree import StaticArray

    extra = n_spheres - robot.n_spheres
    links = np.asarray(robot.sphere_link.array)
    return dc.replace(
        robot, sphere_centers=jnp.concatenate([robot.sphere_centers, jnp.zeros((extra, 3), robot.sphere_centers.dtype)]),
        sphere_radii=jnp.concatenate([robot.sphere_radii, jnp.zeros((extra,), robot.sphere_radii.dtype)]),
        self_collision_buffer=jnp.concatenate([robot.self_collision_buffer,
                                               jnp.zeros((extra,), robot.self_collision_buffer.dtype)]),
        sphere_link=StaticArray(np.concatenate([links, np.full(extra, links.max())])))


def _outputs(robot, changes):
    """(the robot a variant runs, the frame links it writes, floats written per configuration):
    pad64's padded robot; no frames for spheres_only, every link for all_links / poses, else the
    tool frames."""
    rv = _padded(robot, 64) if "pad64" in changes else robot
    every = bool({"all_links", "poses"} & changes)
    links = () if "spheres_only" in changes else tuple(range(rv.n_links)) if every else rv.tool_links
    return rv, links, (7 if "poses" in changes else 12) * len(links) + 4 * rv.n_spheres


def _patched(K, changes, robot):
    """Context: the kernel module K with `changes` patched in; restores on exit."""
    import contextlib

    from jax.experimental.pallas import triton as pltriton

    @contextlib.contextmanager
    def ctx():
        saved_call, saved_pl, saved_walk = K._Leaf.__call__, K.pltriton, K._walk
        try:
            if "const_leaves" in changes:
                arrays = {"rot": robot.joint_origin_rot, "pos": robot.joint_origin_pos, "axis": robot.joint_axis,
                          "mult": robot.joint_multiplier, "off": robot.joint_offset,
                          "cen": robot.sphere_centers, "rad": robot.sphere_radii}
                arrays = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
                K._Leaf.__call__ = lambda self, name, *idx: float(arrays[name][idx])
            else:
                hint = {"eviction_policy": "evict_last"} if "leaf_evict_last" in changes else None
                if hint:
                    def call(self, name, *idx, hint=hint):
                        key = (name,) + idx
                        if key not in self.cache:
                            self.cache[key] = pltriton.load(self.refs[name].at[idx], **hint)
                        return self.cache[key]
                    K._Leaf.__call__ = call
            if "no_chain" in changes:
                def walk(spec, lanes, q, leaf, visit, only=None):
                    frames = {}
                    for i in range(spec.n_links):
                        if only is not None and i not in only:
                            continue
                        d = len(q)
                        frames[i] = ([[q[(i + 3 * a + b) % d] for b in range(3)] for a in range(3)],
                                     [q[(i + k) % d] for k in range(3)])
                        visit(i, frames, None)
                    return frames
                K._walk = walk
            if "store_evict_first" in changes:
                ns = types.SimpleNamespace(**{k: getattr(pltriton, k) for k in dir(pltriton) if not k.startswith("__")})
                ns.store = lambda *a, **kw: pltriton.store(*a, eviction_policy="evict_first", **kw)
                K.pltriton = ns
            yield
        finally:
            K._Leaf.__call__, K.pltriton, K._walk = saved_call, saved_pl, saved_walk

    return ctx()


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1_000_000)
    ap.add_argument("--config", default="", help="FKKernelConfig fields, 'name=value' pairs (bench.fk_kernel_check.parse_fk_config)")
    ap.add_argument("--variants", default="base,leaf_evict_last,store_evict_first,leaf_evict_last+store_evict_first,"
                                          "const_leaves")
    ap.add_argument("--name", default="fk_variants")
    args = ap.parse_args(argv)

    import jaxmotion as jm
    from bench.fk_kernel_check import parse_fk_config
    from jaxmotion_kernels import config as kcfg
    from jaxmotion_kernels import kinematics as K

    interpret = not kcfg.on_gpu()
    cfg = parse_fk_config(args.config)
    robot = jm.load_robot("franka_panda")
    n = args.batch
    q = jax.random.uniform(jax.random.PRNGKey(0), (n, robot.dof), minval=robot.lower, maxval=robot.upper)
    rows, bases = [], {}
    notes = (__doc__.split("\n\n", 2)[2].strip() + f"\n\nRobot: Franka Panda (15 links, {robot.n_spheres} spheres, "
             f"{12 * robot.n_tools + 4 * robot.n_spheres} floats written per configuration with the tool frames); "
             f"interpret={interpret}.")
    for v in args.variants.split(","):
        changes = set(v.split("+"))
        rv, links, floats = _outputs(robot, changes)
        run = K.poses_and_spheres if "poses" in changes else K.frames_and_spheres
        try:
            with _patched(K, changes, rv):
                # the robot is closed over (not an argument) so that const_leaves can bake it in
                fwd = jax.jit(lambda q, rv=rv, links=links, run=run: run(
                    rv, q, links, True, impl="kernel", interpret=interpret, config=cfg))
                out = jax.block_until_ready(fwd(q))
                tw = time_fn(fwd, q)["median"]
                td = loop_time(fwd, q)
            flat = np.concatenate([np.asarray(o).reshape(n, -1) for o in out], axis=1)
            # against the first variant with the same outputs (the same robot and frame set)
            base = bases.setdefault(tuple(t in changes for t in ("pad64", "spheres_only", "all_links", "poses")), flat)
            err = float(np.max(np.abs(flat - base)))
            rows.append([n, v, str(cfg.forward(n)).replace("FKKernelConfig", ""), "%d / %d" % cfg.launch(n), floats,
                         tw * 1e6, td * 1e6, n * floats * 4 / td / 1e9, err])
        except Exception as e:  # noqa: BLE001 - report and go on
            import traceback

            traceback.print_exc()
            rows.append([n, v, str(cfg), "-", floats, f"{type(e).__name__}: {str(e).splitlines()[0][:100] if str(e) else ''}",
                         "-", "-", "-"])
        print("row:", " | ".join(str(x) for x in rows[-1]), flush=True)
        write_table(args.name, "FK kernel at a large batch: one change at a time", HEADER, rows, notes=notes,
                    quiet=True)
    write_table(args.name, "FK kernel at a large batch: one change at a time", HEADER, rows, notes=notes)


if __name__ == "__main__":
    main()
