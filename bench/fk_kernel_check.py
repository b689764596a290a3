"""GPU check of the fused FK kernel (jaxmotion_kernels/kinematics.py): compiled with Triton,
compared against the plain-jnp reference, and timed against the linkwise XLA layout.

    python -m bench.fk_kernel_check            # GPU: batches 1, 1000, 100k, 1M
    python -m bench.fk_kernel_check --sweep    # + launch-config variants at 1000 and 1M
    python -m bench.fk_kernel_check --sizes none --sweep --name fk_kernel_sweep   # the sweep only
    python -m bench.fk_kernel_check --quick    # CPU smoke run (interpret mode, batches 1, 64)

Robot: the Franka (15 links, tool frame, 61 spheres). Per batch, one row: the largest absolute
error, kernel vs reference (the backend's default XLA layout: linkwise on a GPU), of the tool
rotations / translations, the spheres, every link frame, and of the gradient in q of a fixed
random weighted sum of tool frames + spheres (relative to the gradient's largest entry); then the
median times of `frames_and_spheres(robot, q, robot.tool_links)` (what the costs call: tool frames
+ spheres) forward and forward + backward, kernel vs linkwise. Each row, and within it the error
and the timing part, is caught on its own: a failure prints its traceback and fills the row with
its message, the other rows still run. `--sweep` adds kernel-only timings of other
`FKKernelConfig`s (block size, column-tile width `chunk`; `chunk=1` = no joins) as a second table.
"""

from __future__ import annotations

import argparse
import dataclasses
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from bench._common import LiveRows, markdown_table, time_fn, write_table

HEADER = ["batch", "block / warps", "err tool R", "err tool t", "err spheres", "err all links",
          "err all poses", "rel err grad", "kernel fwd us", "linkwise fwd us", "fwd speedup", "kernel fwd+bwd us",
          "linkwise fwd+bwd us", "fwd+bwd speedup"]
TITLE = "FK kernel check: Franka tool frames + 61 spheres, fused Pallas kernel vs XLA"
NOTES = ("Errors: max |kernel - reference| (reference: jaxmotion.robot.kinematics in the backend's "
         "default layout, float32); 'rel err grad': max |d q kernel - d q reference| / max |d q "
         "reference| for a fixed random weighted sum of tool frames and spheres; 'err all poses': "
         "poses_and_spheres (what forward_kinematics runs in the kernel layout: every link pose "
         "[t, quat] written by the kernel) against the reference's poses, quaternions sign-aligned. Times: median wall "
         "time per call (bench._common.time_fn) of frames_and_spheres(robot, q, robot.tool_links) "
         "through the kernel (FKKernelConfig defaults) and through the linkwise layout; fwd+bwd is "
         "the gradient of the weighted sum. Targets (H100): 1M configurations <= 0.5 ms forward; "
         "batch 1000 >= 3x faster than MJX (~107 us).")
SWEEP_HEADER = ["batch", "outputs", "config", "block / warps", "fwd us", "fwd device us", "fwd+bwd us",
                "fwd GB/s written"]
SWEEP_NOTES = ("Outputs 'tool+spheres': frames_and_spheres(robot, q, robot.tool_links) (what the costs "
               "call; 12 + 244 floats written per configuration); 'all links': every link frame + "
               "spheres (15 x 12 + 244 floats), what forward_kinematics runs before its quaternion "
               "conversion. 'fwd us': median wall time per call (dispatch included); 'fwd device us': "
               "bench._common.loop_time (32 chained calls in one jitted loop, per call); fwd+bwd: the "
               "gradient of a fixed weighted sum, timed for tool+spheres only. 'GB/s written': output "
               "bytes / fwd device time. The 'XLA write floor' rows time a jnp op that reads q and "
               "writes an array of the same size (one fused XLA loop): the achievable write bandwidth.")


def _variants(spec=None):
    """FKKernelConfigs of the sweep: block size x warps x column-tile width (valid combinations), or
    the ones `spec` names ("chunk=4;block_b=256,chunk=4": ';' between configs, fields of the default
    overridden by 'name=value' pairs, see `parse_fk_config`)."""
    from jaxmotion_kernels import kinematics as K

    if spec:
        return [parse_fk_config(one) for one in spec.split(";")]
    out = [K.DEFAULT_FK_CONFIG, dataclasses.replace(K.DEFAULT_FK_CONFIG, chunk=1, large_chunk=1)]
    for b in (128, 256):
        for w in (2, 4, 8):
            if w * 32 > b:
                continue
            for c in (8, 16, 32, 64):
                out.append(K.FKKernelConfig(block_b=b, num_warps=w, chunk=c, large_chunk=c))
    return out


def parse_fk_config(spec: str):
    """The default FKKernelConfig with 'name=value' pairs (comma-separated; ints, True / False for
    `aligned_rows`) overridden; a `chunk` given without `large_chunk` holds at every batch
    (large_chunk = chunk)."""
    from bench._common import typed_override
    from jaxmotion_kernels import kinematics as K

    d = K.DEFAULT_FK_CONFIG
    fields = {k: typed_override(getattr(d, k), v, spec) for k, v in (kv.split("=") for kv in spec.split(",") if kv)}
    if "chunk" in fields:
        fields.setdefault("large_chunk", fields["chunk"])
    return dataclasses.replace(K.DEFAULT_FK_CONFIG, **fields)


def _sweep(robot, weights, interpret: bool, sizes, progress=None, variants=None, outputs=None, bwd=True,
           device=True):
    """Rows of SWEEP_HEADER: every variant at every size, both output sets (or those `outputs`
    names), plus the XLA write floor; `variants`: see `_variants`; bwd False: forward only; device
    False: no chained-loop device time for the kernels (GB/s from the wall time)."""
    from bench._common import loop_time
    from jaxmotion_kernels import kinematics as K

    rows = []
    n_tools = robot.n_tools
    for n in sizes:
        q = jax.random.uniform(jax.random.PRNGKey(n), (n, robot.dof), minval=robot.lower,
                               maxval=robot.upper)
        for outputs_name, links, floats in (("tool+spheres", robot.tool_links, 12 * n_tools + 4 * robot.n_spheres),
                                       ("all links", None, 12 * robot.n_links + 4 * robot.n_spheres)):
            if outputs and outputs_name not in outputs:
                continue
            floor = jax.jit(lambda q, f=floats: jnp.broadcast_to(jnp.sin(q[:, :1]), (q.shape[0], f)) * 1.5)
            try:
                tf = time_fn(floor, q)["median"]
                td = loop_time(floor, q)
                rows.append([n, outputs_name, "XLA write floor", "-", tf * 1e6, td * 1e6, "-",
                             n * floats * 4 / td / 1e9])
            except Exception as e:  # noqa: BLE001
                rows.append([n, outputs_name, "XLA write floor", "-", _message(e), "-", "-", "-"])
            print("sweep:", " | ".join(str(x) for x in rows[-1]), flush=True)
            seen = set()
            for v in _variants(variants):
                key = (v.launch(n), v.forward(n).chunk, v.aligned_rows)
                if key in seen:  # the same kernel as one timed already
                    continue
                seen.add(key)
                label = f"block_b={v.block_b} warps={v.num_warps} chunk={v.forward(n).chunk}"
                label += "" if v.aligned_rows else " aligned_rows=False"
                try:
                    fwd = jax.jit(lambda r, q, v=v, links=links: K.frames_and_spheres(
                        r, q, links, True, impl="kernel", interpret=interpret, config=v))
                    tf = time_fn(fwd, robot, q)["median"]
                    # the chained loop lowers (and Triton-compiles) the kernel a second time; without
                    # it the wall time stands in (dispatch and sync included: at 1M on an H100 it
                    # ran ~0.3-0.5 ms over the device time, bench/results/fk_chunk_sweep_device.md)
                    td = loop_time(lambda q, fwd=fwd: fwd(robot, q), q) if device else tf
                    tb = "-"
                    if links is not None and bwd:
                        bwd_fn = _fns(robot, v, interpret, weights)["kernel"][1]
                        tb = time_fn(bwd_fn, q, robot)["median"] * 1e6
                    rows.append([n, outputs_name, label, "%d / %d" % v.launch(n), tf * 1e6,
                                 td * 1e6 if device else "-", tb, n * floats * 4 / td / 1e9])
                except Exception as e:  # noqa: BLE001
                    traceback.print_exc()
                    rows.append([n, outputs_name, label, "%d / %d" % v.launch(n), _message(e), "-", "-", "-"])
                print("sweep:", " | ".join(str(x) for x in rows[-1]), flush=True)
                if progress:
                    progress(rows)
        del q
    return rows


def _message(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}"


def _ratio(kernel, xla):
    """How many times faster the kernel is, or "-" when either time is missing."""
    return xla / kernel if isinstance(kernel, float) and isinstance(xla, float) else "-"


def _fns(robot, cfg, interpret: bool, weights):
    from jaxmotion.robot import kinematics as kin
    from jaxmotion_kernels import kinematics as K

    tools = robot.tool_links

    def kernel(r, q):
        return K.frames_and_spheres(r, q, tools, True, impl="kernel", interpret=interpret, config=cfg)

    def linkwise(r, q):
        return kin.frames_and_spheres_xla(r, q, tools, True, "linkwise")

    wR, wt, ws = weights

    def loss(fk):
        def f(q, r):
            R, t, s = fk(r, q)
            return jnp.sum(R * wR) + jnp.sum(t * wt) + jnp.sum(s * ws)

        return f

    def reference(r, q):
        return K.frames_and_spheres_reference(r, q, tools, True)

    out = {"kernel": (jax.jit(kernel), jax.jit(jax.grad(loss(kernel)))),
           "linkwise": (jax.jit(linkwise), jax.jit(jax.grad(loss(linkwise))))}
    # the reference is the default layout: on a GPU the linkwise functions above (no second compile)
    out["reference"] = (out["linkwise"] if kin.default_layout() == "linkwise"
                        else (jax.jit(reference), jax.jit(jax.grad(loss(reference)))))
    return out


def _errors(robot, q, fns, interpret: bool):
    from jaxmotion_kernels import kinematics as K

    fwd, bwd = fns["kernel"]
    ref_fwd, ref_bwd = fns["reference"]
    got = jax.block_until_ready(fwd(robot, q))
    want = ref_fwd(robot, q)
    errs = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(got, want)]
    links_k = jax.jit(lambda r, q: K.frames_and_spheres(r, q, None, False, impl="kernel",
                                                          interpret=interpret)[:2])(robot, q)
    links_r = jax.jit(lambda r, q: K.frames_and_spheres_reference(r, q, None, False)[:2])(robot, q)
    errs.append(max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(links_k, links_r)))
    # every link pose [t, quat] written by the kernel
    pk, sk = jax.jit(lambda r, q: K.poses_and_spheres(r, q, None, True, impl="kernel",
                                                       interpret=interpret))(robot, q)
    pr, sr = jax.jit(lambda r, q: K.poses_and_spheres_reference(r, q, None, True))(robot, q)
    dq = jnp.minimum(jnp.abs(pk[..., 3:] - pr[..., 3:]), jnp.abs(pk[..., 3:] + pr[..., 3:]))  # q ~ -q
    errs.append(max(float(jnp.max(jnp.abs(pk[..., :3] - pr[..., :3]))), float(jnp.max(dq)),
                    float(jnp.max(jnp.abs(sk - sr)))))
    g_k = bwd(q, robot)
    g_r = ref_bwd(q, robot)
    errs.append(float(jnp.max(jnp.abs(g_k - g_r)) / jnp.maximum(jnp.max(jnp.abs(g_r)), 1e-30)))
    if not all(np.isfinite(errs)):
        print(f"non-finite errors {errs}", flush=True)
    return errs


def _times(robot, q, fns, name):
    """(forward us, forward + backward us), median."""
    fwd, bwd = fns[name]
    tf = time_fn(fwd, robot, q)["median"]
    tb = time_fn(bwd, q, robot)["median"]
    return tf * 1e6, tb * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="CPU smoke run (interpret mode)")
    ap.add_argument("--sweep", action="store_true", help="also time other FKKernelConfigs")
    ap.add_argument("--sizes", default=None,
                    help="comma-separated batches (default 1,1000,100000,1000000; 'none': no main table)")
    ap.add_argument("--name", default=None, help="result name (default fk_kernel_check[_cpu])")
    ap.add_argument("--sweep-sizes", default="1000,1000000", help="--sweep: batches")
    ap.add_argument("--fk-max-groups", type=int, default=None,
                    help="the FK kernel's FKKernelConfig.max_groups (column groups) for the main table")
    ap.add_argument("--sweep-variants", default=None,
                    help="--sweep: these FKKernelConfigs only, e.g. 'chunk=32;chunk=4;block_b=256,chunk=4'")
    ap.add_argument("--sweep-outputs", default=None, help="--sweep: 'tool+spheres' or 'all links' only")
    ap.add_argument("--sweep-no-bwd", action="store_true", help="--sweep: forward timings only")
    ap.add_argument("--sweep-wall-only", action="store_true",
                    help="--sweep: no chained-loop device time for the kernels (one Triton compile each)")
    args = ap.parse_args(argv)

    import jaxmotion as jm
    from jaxmotion_kernels import config as kcfg
    from jaxmotion_kernels import kinematics as K

    interpret = not kcfg.on_gpu()
    if args.sizes == "none":
        sizes = []
    elif args.sizes:
        sizes = [int(s) for s in args.sizes.split(",")]
    else:
        sizes = [1, 64] if args.quick or interpret else [1, 1000, 100_000, 1_000_000]
    robot = jm.load_robot("franka_panda")
    rng = np.random.default_rng(0)
    weights = (jnp.asarray(rng.normal(size=(robot.n_tools, 3, 3)), jnp.float32),
               jnp.asarray(rng.normal(size=(robot.n_tools, 3)), jnp.float32),
               jnp.asarray(rng.normal(size=(robot.n_spheres, 4)), jnp.float32))
    from bench.kinematics import set_fk_max_groups

    set_fk_max_groups(args.fk_max_groups)  # the default config: every kernel call of the table runs it
    cfg = K.DEFAULT_FK_CONFIG
    print(f"interpret={interpret} backend={jax.default_backend()} config={cfg}", flush=True)
    fns = _fns(robot, cfg, interpret, weights)
    name = args.name or ("fk_kernel_check" + ("_cpu" if interpret else ""))
    notes = NOTES + f" Kernel config of the main table: {cfg}."
    rows = LiveRows(name, TITLE, HEADER, notes)
    for n in sizes:
        row = [n, "%d / %d" % cfg.launch(n)]
        try:
            q = jax.random.uniform(jax.random.PRNGKey(n), (n, robot.dof), minval=robot.lower,
                                   maxval=robot.upper)
        except Exception as e:  # noqa: BLE001 - report and go on
            traceback.print_exc()
            rows.append(row + [_message(e)] + ["-"] * (len(HEADER) - 3))
            continue
        try:
            row += _errors(robot, q, fns, interpret)
        except Exception as e:  # noqa: BLE001
            traceback.print_exc()
            row += [_message(e)] + ["-"] * 5
        times = {}
        for impl in ("kernel", "linkwise"):
            try:
                times[impl] = _times(robot, q, fns, impl)
            except Exception as e:  # noqa: BLE001
                traceback.print_exc()
                times[impl] = (_message(e), "-")
        (kf, kb), (lf, lb) = times["kernel"], times["linkwise"]
        rows.append(row + [kf, lf, _ratio(kf, lf), kb, lb, _ratio(kb, lb)])
        del q

    extra = ""
    if args.sweep:
        sweep_sizes = [64] if interpret else [int(x) for x in args.sweep_sizes.split(",") if x]

        def section(sweep):
            return "\n".join(["## Launch-config sweep (kernel only)", "", SWEEP_NOTES, ""]
                             + markdown_table(SWEEP_HEADER, sweep))

        # rewritten after every row: a run cut at its time limit keeps what it measured
        extra = section(_sweep(robot, weights, interpret, sweep_sizes, progress=lambda sw: write_table(
            name, TITLE, HEADER, rows, notes=notes, extra_sections=section(sw), quiet=True),
            variants=args.sweep_variants, outputs=args.sweep_outputs and [args.sweep_outputs],
            bwd=not args.sweep_no_bwd, device=not args.sweep_wall_only))
    write_table(name, TITLE, HEADER, rows, notes=notes, extra_sections=extra)


if __name__ == "__main__":
    main()
