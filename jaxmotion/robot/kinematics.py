"""Batched, differentiable forward kinematics.

The chain is unrolled over links at trace time. Four layouts of the same maths:

- "dense" (the default on the CPU): frames are (..., 3, 3) arrays and each joint is two dots with constant
  3x3 matrices (R J(theta) = R + sin(theta) R K + (1 - cos(theta)) R K^2, K the axis' cross matrix).
  Dots are fusion boundaries, so this layout compiles in seconds on the CPU (about 11 s for FK +
  gradient at batch 1000); on an H200 batch-1 FK costs ~310 us (bench/results/kinematics.md).
- "elementwise": every rotation / translation entry is its own array of the batch shape, so each
  link is a few multiply-adds that could fuse into one loop over configurations. XLA's fusion (CPU
  and GPU) duplicates producers into consumers along the deep unrolled chain: on the CPU its
  compile explodes, and on an H100 a batched forward-FK compile did not finish within 75 s, IK
  printed nothing in 170 s, and the trajopt cost built on it ran at ~7 ms per L-BFGS iteration
  (bench/results/h100_2026-12-13_run.log). Kept for experiments.
- "linkwise": (..., 3, 3) frames like "dense", but the 3x3 products written as three broadcast
  multiply-adds (no dots: on a GPU each tiny batched dot is a kernel launch of its own, and the
  dense layout's ~4 per joint made batch-1 FK cost ~310 us on an H200), with an
  `optimization_barrier` after every link so that XLA fuses each link into one loop instead of
  duplicating the chain into its consumers (what stalls the elementwise layout's compile). The
  default on a GPU: on an H100 batch-1 FK took 142 us, and IK compiled at batch 10 where the
  dense layout's compile had not finished when the 75 s run ended (bench/results/ik.md,
  ik_linkwise.md); on the CPU it is ~3x slower than dense (bench/results/kinematics_cpu.md).
- "kernel": one Pallas (Triton) kernel per FK call (`jaxmotion_kernels/kinematics.py`): each
  program walks the whole unrolled chain for a block of configurations in registers and writes
  only the requested frames and spheres, batch-first, once; the gradient in q is a second kernel
  (an analytic reverse pass over the tree), gradients in the robot's leaves come from the default
  layout's VJP. Reverse-mode AD only (a custom_vjp: no jvp / jacfwd). On the CPU it runs in Pallas
  interpret mode (slow, for tests). On an H100: 1M configurations' tool frames + spheres in 1.15
  ms against linkwise's 2.55 ms, batch-1 IK 10.9 ms against 14.3 ms, but batch-1000 IK 187 ms
  against 85 ms (bench/results/fk_kernel_check.md, ik_kernel.md), so the default only inside plan /
  solve_ik programs of a few problems on a GPU (`layout_for_batch`).

`JAXMOTION_FK_LAYOUT=elementwise|dense|linkwise|kernel` overrides every choice (experiments); inside
`fk_layout_scope(layout)` (at trace time: `PlanConfig.fk_layout`, `IKConfig.fk_layout`) that layout
replaces the backend's default.
"""

from __future__ import annotations

import contextlib
import contextvars
import os

import jax
import jax.numpy as jnp

from jaxmotion._pytree import pytree_dataclass
from jaxmotion.geometry.rotation import matrix_to_quat
from jaxmotion.robot.model import FIXED, PRISMATIC, REVOLUTE, Robot


@pytree_dataclass
class Kinematics:
    """FK outputs in the robot's base frame; poses are [x, y, z, qw, qx, qy, qz]."""

    link_poses: jax.Array  # (..., n_links, 7)
    tool_poses: jax.Array  # (..., n_tools, 7)
    spheres: jax.Array  # (..., n_spheres, 4) centre xyz + radius


LAYOUTS = ("dense", "elementwise", "linkwise", "kernel")


def default_layout() -> str:
    """The backend's layout when `JAXMOTION_FK_LAYOUT` is unset (an XLA one, never "kernel")."""
    # GPU: no dots (each tiny batched dot is a kernel launch, and XLA's GPU compile of the dense
    # layout's dots stalled IK at batch 10); CPU: dense, 3x faster there (bench/results/kinematics*.md)
    return "dense" if jax.default_backend() == "cpu" else "linkwise"


# the layout `fk_layout_scope` sets for the FK calls traced inside it (None: the backend's default)
_SCOPED = contextvars.ContextVar("jaxmotion_fk_layout", default=None)


def check_layout(layout: str) -> str:
    if layout not in LAYOUTS:
        raise ValueError(f"FK layout must be one of {LAYOUTS}, got {layout!r}")
    return layout


@contextlib.contextmanager
def fk_layout_scope(layout: str | None):
    """FK traced inside uses `layout` (one of LAYOUTS; None: no change) unless JAXMOTION_FK_LAYOUT
    is set. A trace-time switch: a jitted function that calls FK must be retraced (e.g. carry the
    layout in a static argument) for another layout to take effect."""
    token = _SCOPED.set(check_layout(layout) if layout is not None else _SCOPED.get())
    try:
        yield
    finally:
        _SCOPED.reset(token)


# `layout_for_batch("auto", B)`: one Pallas kernel per FK call on a GPU for programs of B <= this many
# problems (motion generation's `plan`, `solve_ik`). On an H200, one MotionBenchMaker problem per plan
# call (56 problems, mesh check on, with the LM kernel) took 63.3 ms median against 91.3 ms with the
# linkwise layout in the same run, from 19.0k kernel launches against 39.4k (its IK L-BFGS iterations
# 55 launches each against 142, its trajopt iterations 81 against 146), and compiled in 86 s against
# 245 s (bench/results/motion_gen_latency_fkkernel*.md, motion_gen_latency_baseline8*.md; the 245 s
# compile is the same program's in motion_gen_latency_pose_mesh.md, same card and commit). Larger
# batches keep the XLA layout they were measured with (the kernel was 2.2x slower in batch-1000 IK,
# bench/results/ik_kernel.md); the crossover is not measured.
KERNEL_FK_MAX_BATCH = 8


def layout_for_batch(choice: str, batch: int) -> str:
    """The layout of a program solving `batch` problems for a config's `fk_layout = choice` ("auto"
    or one of LAYOUTS); its FK calls see it through `fk_layout_scope`."""
    if choice != "auto":
        return check_layout(choice)
    if jax.default_backend() == "cpu":
        return default_layout()
    return "kernel" if batch <= KERNEL_FK_MAX_BATCH else default_layout()


def check_config_layout(choice: str, owner: str) -> None:
    if choice != "auto" and choice not in LAYOUTS:
        raise ValueError(f"{owner}.fk_layout must be 'auto' or one of {LAYOUTS}, got {choice!r}")


def fk_layout() -> str:
    env = os.environ.get("JAXMOTION_FK_LAYOUT")
    if env:
        if env not in LAYOUTS:
            raise ValueError(f"JAXMOTION_FK_LAYOUT must be one of {LAYOUTS}, got {env!r}")
        return env
    return _SCOPED.get() or default_layout()


def _joint_value(robot: Robot, q, i):
    src = robot.joint_source[i]
    mult = robot.joint_multiplier[i].astype(q.dtype)
    off = robot.joint_offset[i].astype(q.dtype)
    if src >= 0:
        return q[..., src] * mult + off
    return jnp.broadcast_to(off, q.shape[:-1])


# ---------------- elementwise layout ----------------

def _mat_mul(A, B):
    return [[A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j] for j in range(3)] for i in range(3)]


def _mat_vec(A, v):
    return [A[i][0] * v[0] + A[i][1] * v[1] + A[i][2] * v[2] for i in range(3)]


def _frames_elementwise(robot: Robot, q):
    """Per link (R as 3x3 nested list, t as 3 list) of arrays with q's batch shape."""
    batch = q.shape[:-1]
    one = jnp.ones(batch, q.dtype)
    zero = jnp.zeros(batch, q.dtype)
    O = robot.joint_origin_rot.astype(q.dtype)
    P = robot.joint_origin_pos.astype(q.dtype)
    A = robot.joint_axis.astype(q.dtype)
    Rs, ts = [], []
    for i in range(robot.n_links):
        p = robot.parent[i]
        if p < 0:
            Rs.append([[one if a == b else zero for b in range(3)] for a in range(3)])
            ts.append([zero, zero, zero])
            continue
        Rp, tp = Rs[p], ts[p]
        Ri = _mat_mul(Rp, [[O[i, a, b] for b in range(3)] for a in range(3)])
        ti = [tp[k] + v for k, v in enumerate(_mat_vec(Rp, [P[i, 0], P[i, 1], P[i, 2]]))]
        jt = robot.joint_type[i]
        if jt != FIXED:
            theta = _joint_value(robot, q, i)
            x, y, z = A[i, 0], A[i, 1], A[i, 2]
            if jt == REVOLUTE:
                c, s = jnp.cos(theta), jnp.sin(theta)
                C = 1.0 - c
                J = [[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]]
                Ri = _mat_mul(Ri, J)
            elif jt == PRISMATIC:
                d = _mat_vec(Ri, [x * theta, y * theta, z * theta])
                ti = [ti[k] + d[k] for k in range(3)]
        Rs.append(Ri)
        ts.append(ti)
    R = jnp.stack([jnp.stack([jnp.stack(row, -1) for row in Ri], -2) for Ri in Rs], -3)
    t = jnp.stack([jnp.stack(ti, -1) for ti in ts], -2)
    return R, t


# ---------------- dense layout ----------------

def _cross_matrix(a):
    z = jnp.zeros((), a.dtype)
    return jnp.stack([jnp.stack([z, -a[2], a[1]]), jnp.stack([a[2], z, -a[0]]), jnp.stack([-a[1], a[0], z])])


def _frames_3x3(robot: Robot, q, mm, mv, barrier: bool):
    """(..., 3, 3) frames along the chain; `mm(A, B)` / `mv(A, v)` are the 3x3 matrix-matrix /
    matrix-vector products, `barrier` puts an optimization barrier after every link."""
    batch = q.shape[:-1]
    O = robot.joint_origin_rot.astype(q.dtype)
    P = robot.joint_origin_pos.astype(q.dtype)
    A = robot.joint_axis.astype(q.dtype)
    Rs = [jnp.broadcast_to(jnp.eye(3, dtype=q.dtype), batch + (3, 3))]
    ts = [jnp.zeros(batch + (3,), q.dtype)]
    for i in range(1, robot.n_links):
        p = robot.parent[i]
        Ri = mm(Rs[p], O[i])
        ti = ts[p] + mv(Rs[p], P[i])
        jt = robot.joint_type[i]
        if jt != FIXED:
            theta = _joint_value(robot, q, i)[..., None]
            if jt == REVOLUTE:
                K = _cross_matrix(A[i])
                s, c = jnp.sin(theta)[..., None], jnp.cos(theta)[..., None]
                Ri = Ri + s * mm(Ri, K) + (1.0 - c) * mm(Ri, mm(K, K))
            elif jt == PRISMATIC:
                ti = ti + mv(Ri, A[i]) * theta
        if barrier:
            Ri, ti = jax.lax.optimization_barrier((Ri, ti))
        Rs.append(Ri)
        ts.append(ti)
    return jnp.stack(Rs, -3), jnp.stack(ts, -2)


def _matmul(a, b):
    # full float32: the default precision computes float32 dots in TF32 on recent GPUs (~1e-3
    # relative); the likely cause of the dense layout's 0.5 mm IK errors on an H100, against
    # 0.009 mm with the dot-free linkwise layout (bench/results/ik.md, ik_linkwise.md)
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _frames_dense(robot: Robot, q):
    return _frames_3x3(robot, q, _matmul, _matmul, barrier=False)


# ---------------- linkwise layout ----------------

def _mm3(A, B):
    """A (..., 3, 3) @ B (..., 3, 3) as broadcast multiply-adds (no dot)."""
    return A[..., :, 0:1] * B[..., 0:1, :] + A[..., :, 1:2] * B[..., 1:2, :] + A[..., :, 2:3] * B[..., 2:3, :]


def _mv3(A, v):
    """A (..., 3, 3) @ v (3,) as multiply-adds."""
    return A[..., :, 0] * v[0] + A[..., :, 1] * v[1] + A[..., :, 2] * v[2]


def _frames_linkwise(robot: Robot, q):
    return _frames_3x3(robot, q, _mm3, _mv3, barrier=True)


def _kernel_fk(robot: Robot, q, links, spheres: bool):
    # imported here: jaxmotion_kernels imports jaxmotion
    from jaxmotion_kernels.kinematics import frames_and_spheres

    return frames_and_spheres(robot, q, links, spheres, impl="kernel")


def _kernel_poses(robot: Robot, q, links, spheres: bool):
    # the kernel writes poses itself: no XLA matrix_to_quat pass over its rotation outputs
    from jaxmotion_kernels.kinematics import poses_and_spheres

    return poses_and_spheres(robot, q, links, spheres, impl="kernel")


def link_frames(robot: Robot, q, layout: str | None = None):
    """Rotation (..., n_links, 3, 3) and translation (..., n_links, 3) of every link.

    `layout` (one of LAYOUTS) overrides `fk_layout()`."""
    robot.check_q(q)
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.float32)
    layout = check_layout(layout or fk_layout())
    if layout == "kernel":
        R, t, _ = _kernel_fk(robot, q, None, False)
        return R, t
    if layout == "dense":
        return _frames_dense(robot, q)
    if layout == "linkwise":
        return _frames_linkwise(robot, q)
    return _frames_elementwise(robot, q)


def _spheres_from_frames(robot: Robot, R, t):
    # spheres are stored grouped by link (loader order): per-link slices instead of a gather keep
    # the backward pass free of scatters
    L = robot.sphere_link.array.tolist()
    C = robot.sphere_centers.astype(R.dtype)
    out, start = [], 0
    while start < len(L):
        end = start
        while end < len(L) and L[end] == L[start]:
            end += 1
        Rk, tk = R[..., L[start], None, :, :], t[..., L[start], None, :]
        out.append(jnp.sum(Rk * C[start:end, None, :], axis=-1) + tk)
        start = end
    if not out:
        return jnp.zeros(R.shape[:-3] + (0, 4), R.dtype)
    c = jnp.concatenate(out, axis=-2)
    r = jnp.broadcast_to(robot.sphere_radii.astype(R.dtype)[:, None], c.shape[:-1] + (1,))
    return jnp.concatenate([c, r], axis=-1)


def forward_kinematics(robot: Robot, q) -> Kinematics:
    """Link poses, tool poses and collision spheres for joint positions `q` (..., dof).

    Any batch shape; differentiable in `q` and in the robot's dynamic leaves. Outputs are in the
    base-link frame. In the XLA layouts unused outputs cost nothing under jit (XLA removes them);
    the kernel layout writes all of them, so callers that need only some use `sphere_positions` /
    `tool_poses`.

    >>> from jaxmotion import load_robot
    >>> robot = load_robot("franka_panda")
    >>> forward_kinematics(robot, robot.retract).spheres.shape
    (61, 4)
    """
    if fk_layout() == "kernel":
        link_poses, spheres = _kernel_poses(robot, q, None, True)
    else:
        R, t = link_frames(robot, q)
        spheres = _spheres_from_frames(robot, R, t)
        link_poses = jnp.concatenate([t, matrix_to_quat(R)], axis=-1)
    tools = list(robot.tool_links)
    return Kinematics(link_poses=link_poses, tool_poses=link_poses[..., tools, :], spheres=spheres)


def sphere_positions(robot: Robot, q) -> jax.Array:
    """Collision spheres (..., n_spheres, 4) [x, y, z, r] in the base frame."""
    if fk_layout() == "kernel":
        return _kernel_fk(robot, q, (), True)[2]
    R, t = link_frames(robot, q)
    return _spheres_from_frames(robot, R, t)


def tool_poses(robot: Robot, q) -> jax.Array:
    """Tool-frame poses (..., n_tools, 7)."""
    if fk_layout() == "kernel":
        return _kernel_poses(robot, q, robot.tool_links, False)[0]
    R, t = link_frames(robot, q)
    tools = list(robot.tool_links)
    return jnp.concatenate([t[..., tools, :], matrix_to_quat(R[..., tools, :, :])], axis=-1)


def frames_and_spheres_xla(robot: Robot, q, links, spheres: bool = True, layout: str | None = None):
    """Frames of the static link indices `links`: R (..., n, 3, 3), t (..., n, 3), and the spheres
    (..., n_spheres, 4) (None when `spheres` is False), through `link_frames` (`layout`, default
    `fk_layout()`); with an XLA layout, the jnp reference of the FK kernel's outputs."""
    R, t = link_frames(robot, q, layout)
    idx = list(links)
    return R[..., idx, :, :], t[..., idx, :], (_spheres_from_frames(robot, R, t) if spheres else None)


def tool_frames_and_spheres(robot: Robot, q):
    """One FK pass for the costs: tool rotations (..., n_tools, 3, 3), translations (..., n_tools, 3)
    and spheres (..., n_spheres, 4). No quaternion conversion, so gradients stay cheap to compile."""
    if fk_layout() == "kernel":
        return _kernel_fk(robot, q, robot.tool_links, True)
    return frames_and_spheres_xla(robot, q, robot.tool_links)
