"""Levenberg-Marquardt IK on the pose residual, the whole iteration loop in one Pallas (Triton) kernel.

The function (per seed q0 (dof,) and goal frames, one per tool) is `jaxmotion.planning.ik.refine_pose`:
`iterations` damped Gauss-Newton steps on the residual r = [t - t_goal, vec(R_goal^T R - I)] per tool,

    dq = -(J^T J + (damping |r|^2 + floor) I)^-1 J^T r,   per joint at most `step_clamp`,

each iterate clipped to the joint limits (a joint at a limit that descent would push out of range is
held there: its row and column leave the system), returning the iterate with the smallest |r|.
`pose_lm_reference` is that jnp function, vmapped.

Kernel. One program runs `block` seeds, every quantity a `(block,)` vector in registers; a
`fori_loop` inside the kernel runs all the iterations, so a whole IK solve is one launch and no
intermediate reaches memory (the jnp version is a few dozen kernels per iteration on a GPU, and a
single query is launch-bound). Per iteration the kernel walks the chain to the tool links
(`kinematics._walk`, the FK kernel's unrolled algebra) and forms J^T J and J^T r in closed form
instead of from J: with w_j the world axis and o_j the origin of revolute joint j and R_g the goal
rotation, d t / d theta_j = w_j x (t - o_j) and d(R_g^T R) / d theta_j = [R_g^T w_j]x R_g^T R, whose
Frobenius products are 2 w_i . w_j (against another joint) and w_j . (R_g vee(R_g^T R)) (against the
rotation residual), vee(M) = (M21 - M12, M02 - M20, M10 - M01); a prismatic joint moves t along w_j
and leaves R. Mimic joints add `multiplier x` their column to their source's. The dof x dof system is
solved by an unrolled Cholesky factorisation (the matrix is positive definite: floor > 0).

Derivatives (`custom_vjp`): implicit differentiation at the solution, not through the iterations.
At a least-squares solution J^T r = 0; holding it as the goal (or a robot leaf) moves,
dq* = -J^+ dr over the joints not at a limit (those stay), J^+ the pseudo-inverse: for a redundant
arm the least-norm response, which is what LM's steps from a converged solution take. So the
cotangent of q* becomes w = -(J^+)^T q_bar on the residual, pulled back to the goals and the
robot's leaves by the residual's VJP (plain jnp). The seeds get a zero cotangent: a converged
solution does not move with its seed. Exact for converged, reachable goals (r = 0); a
Gauss-Newton approximation elsewhere.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl

from jaxmotion.robot.model import REVOLUTE, Robot
from jaxmotion_kernels import config as _config
from jaxmotion_kernels import kinematics as _fk


@dataclasses.dataclass(frozen=True)
class PoseLMConfig:
    """Launch parameters of the LM kernel (not tuned on a GPU yet).

    Attributes:
        block_b: seeds per program. Each seed keeps ~150 values live (the Jacobian columns and the
            normal matrix), so one warp per 32 seeds keeps them in registers.
        num_warps: warps per program (at most block_b / 32).
    """

    block_b: int = 32
    num_warps: int = 1

    def __post_init__(self):
        for name in ("block_b", "num_warps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v & (v - 1):
                raise ValueError(f"PoseLMConfig.{name} must be a power of two, got {v!r}")


DEFAULT_LM_CONFIG = PoseLMConfig()


@dataclasses.dataclass(frozen=True)
class _LMSpec:
    fk: _fk._Spec  # topology; links = the tool links
    only: frozenset  # links on the tools' paths to the base
    ancestors: tuple  # per tool: the q-driven moving joints on its path
    iterations: int
    damping: float
    step_clamp: float
    floor: float
    block: int
    warps: int


def _spec(robot: Robot, iterations, damping, step_clamp, floor, interpret, cfg: PoseLMConfig) -> _LMSpec:
    tools = tuple(robot.tool_links)
    fk = _fk._Spec(parent=tuple(robot.parent), joint_type=tuple(robot.joint_type),
                   joint_source=tuple(robot.joint_source), sphere_link=(), dof=robot.dof, links=tools,
                   cfg=_fk.DEFAULT_FK_CONFIG, interpret=interpret, tweaks=interpret and _fk._INTERPRET_TWEAKS)
    anc = _fk._ancestor_joints(fk)
    only = set()
    for t in tools:
        j = t
        while j >= 0:
            only.add(j)
            j = fk.parent[j]
    return _LMSpec(fk=fk, only=frozenset(only), ancestors=tuple(anc[t] for t in tools),
                   iterations=int(iterations), damping=float(damping), step_clamp=float(step_clamp),
                   floor=float(floor), block=cfg.block_b, warps=max(1, min(cfg.num_warps, cfg.block_b // 32)))


# ------------------------------------------------------------------------------------ kernel

A, S, M, D = _fk._add, _fk._sub, _fk._mul, _fk._dot


def _residual_and_normal(spec: _LMSpec, lanes, q, leaf, goals, need_normal: bool):
    """Chain to the tools -> (e = |r|^2, normal matrix J^T J (dof x dof nested lists), J^T r)."""
    fk = spec.fk
    joint = {}

    def visit(i, frames, ax):
        if ax is not None and fk.joint_source[i] >= 0:
            R, t = frames[i]
            joint[i] = ([D(R[k], ax) for k in range(3)], t)  # R J(theta) a = R a: the world axis

    frames = _fk._walk(fk, lanes, q, leaf, visit, only=spec.only)
    dof = fk.dof
    e = 0.0
    JtJ = [[0.0] * dof for _ in range(dof)]
    Jtr = [0.0] * dof
    for k, tool in enumerate(fk.links):
        R, t = frames[tool]
        gR, gt = goals[k]
        dp = [S(t[a], gt[a]) for a in range(3)]
        Rr = [[D([gR[c][a] for c in range(3)], [R[c][b] for c in range(3)]) for b in range(3)] for a in range(3)]
        e = A(e, D(dp, dp))
        for a in range(3):
            for b in range(3):
                d = S(Rr[a][b], 1.0) if a == b else Rr[a][b]
                e = A(e, M(d, d))
        if not need_normal:
            continue
        vee = [S(Rr[2][1], Rr[1][2]), S(Rr[0][2], Rr[2][0]), S(Rr[1][0], Rr[0][1])]
        v = [D(gR[a], vee) for a in range(3)]
        # per q column: position column (3) and rotation axis (3), mimic joints folded in
        cols = {}
        for j in spec.ancestors[k]:
            w, o = joint[j]
            mult = lanes.vec(leaf("mult", j))
            if fk.joint_type[j] == REVOLUTE:
                jp = _fk._cross(w, [S(t[a], o[a]) for a in range(3)])
                jw = w
            else:  # prismatic
                jp, jw = w, [0.0, 0.0, 0.0]
            src = fk.joint_source[j]
            pc, wc = cols.get(src, ([0.0] * 3, [0.0] * 3))
            cols[src] = ([A(pc[a], M(mult, jp[a])) for a in range(3)], [A(wc[a], M(mult, jw[a])) for a in range(3)])
        for d_, (pc, wc) in cols.items():
            Jtr[d_] = A(Jtr[d_], A(D(pc, dp), D(wc, v)))
            for e_, (pc2, wc2) in cols.items():
                if e_ <= d_:
                    JtJ[d_][e_] = A(JtJ[d_][e_], A(D(pc, pc2), M(2.0, D(wc, wc2))))
    return e, JtJ, Jtr


def _cholesky_solve(Amat, b, n: int, lanes):
    """Solve A x = b for SPD A (lower triangle given), every entry a (block,) vector."""
    L = [[None] * n for _ in range(n)]
    inv = [None] * n
    for i in range(n):
        for j in range(i + 1):
            s = lanes.vec(Amat[i][j])
            for k in range(j):
                s = S(s, M(L[i][k], L[j][k]))
            if i == j:
                d = lax.sqrt(jnp.maximum(s, 1e-30))
                L[i][i] = d
                inv[i] = 1.0 / d
            else:
                L[i][j] = M(s, inv[j])
    y = [None] * n
    for i in range(n):
        s = lanes.vec(b[i])
        for k in range(i):
            s = S(s, M(L[i][k], y[k]))
        y[i] = M(s, inv[i])
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = S(s, M(L[k][i], x[k]))
        x[i] = M(s, inv[i])
    return x


def _lm_kernel(*refs, spec: _LMSpec, batch: int):
    q_ref, g_ref, lo_ref, hi_ref, rot, pos, axis, mult, off, out_ref = refs
    fk = spec.fk
    dof, nt = fk.dof, len(fk.links)
    lanes = _fk._Lanes(spec.block, batch, fk.cfg.chunk, q_ref.dtype, fk.tweaks)
    leaf = _fk._Leaf(dict(rot=rot, pos=pos, axis=axis, mult=mult, off=off, lo=lo_ref, hi=hi_ref), fk.tweaks,
                     spec.block)
    q0 = lanes.load_q(q_ref, dof)
    gcols = []
    for start, size in _fk._chunks(12 * nt, fk.cfg.chunk):
        gcols += lanes.load(g_ref, start, size)
    goals = [([gcols[12 * k + 3 * a: 12 * k + 3 * a + 3] for a in range(3)], gcols[12 * k + 9: 12 * k + 12])
             for k in range(nt)]
    # every robot leaf read before the loop: loop-invariant values (and no tracer leaks from the
    # body's trace into the cache)
    for i in spec.only:
        if fk.parent[i] >= 0:
            for a in range(3):
                leaf("pos", i, a)
                leaf("axis", i, a)
                for b in range(3):
                    leaf("rot", i, a, b)
            leaf("mult", i)
            leaf("off", i)
    lo = [lanes.vec(leaf("lo", d)) for d in range(dof)]
    hi = [lanes.vec(leaf("hi", d)) for d in range(dof)]
    c = spec.step_clamp

    def body(_, carry):
        x, best, best_e = carry
        e, JtJ, Jtr = _residual_and_normal(spec, lanes, x, leaf, goals, True)
        e = lanes.vec(e)
        better = e < best_e
        best = [jnp.where(better, a, b) for a, b in zip(x, best)]
        best_e = jnp.where(better, e, best_e)
        lam = A(M(spec.damping, e), spec.floor)
        # the reference's active set: a joint at a limit that descent (-J^T r) pushes outwards leaves
        # the system (its row and column out, its step 0)
        g = [lanes.vec(Jtr[d]) for d in range(dof)]
        free = [~(((x[d] >= hi[d] - 1e-6) & (g[d] < 0)) | ((x[d] <= lo[d] + 1e-6) & (g[d] > 0))) for d in range(dof)]
        Amat = [[jnp.where(free[i], lanes.vec(A(JtJ[i][j], lam)), lam) if i == j else
                 (jnp.where(free[i] & free[j], lanes.vec(JtJ[i][j]), 0.0) if j < i else JtJ[i][j])
                 for j in range(dof)] for i in range(dof)]
        dq = _cholesky_solve(Amat, [jnp.where(free[d], g[d], 0.0) for d in range(dof)], dof, lanes)
        new = []
        for d in range(dof):
            step = -dq[d]
            step = jnp.where((step == step) & (jnp.abs(step) < jnp.inf), step, 0.0)  # NaN / inf -> no step
            step = jnp.minimum(jnp.maximum(step, -c), c)
            new.append(jnp.minimum(jnp.maximum(x[d] + step, lo[d]), hi[d]))
        if fk.tweaks:
            new, best, best_e = _fk._fence((new, best, best_e), lanes.fence_pred)
        return new, best, best_e

    inf = jnp.full((spec.block,), jnp.inf, q_ref.dtype)
    x, best, best_e = lax.fori_loop(0, spec.iterations, body, (q0, list(q0), inf))
    e, _, _ = _residual_and_normal(spec, lanes, x, leaf, goals, False)
    last = lanes.vec(e) < best_e
    lanes.store_all(out_ref, [jnp.where(last, a, b) for a, b in zip(x, best)])


def _launch(spec: _LMSpec, q2, g2, lo, hi, leaves):
    B = q2.shape[0]
    dtype = q2.dtype
    ins = [q2, g2.astype(dtype), lo.astype(dtype), hi.astype(dtype)] + [x.astype(dtype) for x in leaves]
    return pl.pallas_call(
        functools.partial(_lm_kernel, spec=spec, batch=B),
        out_shape=jax.ShapeDtypeStruct(q2.shape, dtype), grid=(pl.cdiv(B, spec.block),),
        interpret=spec.fk.interpret, compiler_params=_config.compiler_params(num_warps=spec.warps),
        name="jaxmotion_pose_lm",
    )(*ins)


# ------------------------------------------------------------------------------- custom VJP

_LEAVES = ("joint_origin_rot", "joint_origin_pos", "joint_axis", "joint_multiplier", "joint_offset")


def _residual(template: Robot, q, goals, leaves):
    """`ik._pose_residual` on the plain-jnp FK (forward-mode differentiable whatever the FK layout)."""
    from jaxmotion.planning.ik import _pose_residual
    from jaxmotion.robot import kinematics as kin

    return _pose_residual(template.replace(**dict(zip(_LEAVES, leaves))), q, goals, kin.default_layout())


def _make_fn(spec: _LMSpec, template: Robot):
    @jax.custom_vjp
    def fn(q2, goals, lo, hi, leaves):
        return _launch(spec, q2, _goal_frames(goals), lo, hi, leaves)

    def fwd(q2, goals, lo, hi, leaves):
        out = _launch(spec, q2, _goal_frames(goals), lo, hi, leaves)
        return out, (out, goals, lo, hi, leaves)

    def bwd(res, q_bar):
        out, goals, lo, hi, leaves = res
        free = (out > lo + 1e-6) & (out < hi - 1e-6)  # joints at a limit stay there

        def one(q, g, qb, fr):
            r_of_q = lambda x: _residual(template, x, g, leaves)  # noqa: E731
            J = jax.jacfwd(r_of_q)(q) * fr  # (m, dof), limit joints' columns out
            # w = -(J^+)^T q_bar through the SVD: J (J^T J + floor I)^-1 would scale the rounding
            # error of J n (n: a redundant arm's self-motion, J n = 0) by 1 / floor
            w = -(jnp.linalg.pinv(J).T @ (qb * fr))
            _, vjp = jax.vjp(lambda gg, lv: _residual(template, q, gg, lv), g, leaves)
            return vjp(w)

        g_bar, leaf_bar = jax.vmap(one, in_axes=(0, 0, 0, 0))(out, goals, q_bar, free)
        leaf_bar = jax.tree_util.tree_map(lambda x: x.sum(0), leaf_bar)
        return jnp.zeros_like(out), g_bar, jnp.zeros_like(lo), jnp.zeros_like(hi), leaf_bar

    fn.defvjp(fwd, bwd)
    return fn


def _goal_frames(goals):
    """(B, n_tools, 7) -> (B, 12 n_tools): per tool the goal rotation (row-major) and position."""
    from jaxmotion.planning.ik import goal_frames

    R, t = goal_frames(goals)
    return jnp.concatenate([R.reshape(R.shape[:-2] + (9,)), t], -1).reshape(goals.shape[0], -1)


# ----------------------------------------------------------------------------------- public API


def _check(robot: Robot, q, goals):
    q = jnp.asarray(q, jnp.float32)
    goals = jnp.asarray(goals, jnp.float32)
    nt = robot.n_tools
    if q.shape[-1:] != (robot.dof,):
        raise ValueError(f"q must have shape (..., {robot.dof}) for {robot.name!r}, got {q.shape}")
    if goals.shape[-2:] != (nt, 7) or goals.shape[:-2] != q.shape[:-1]:
        raise ValueError(f"goals must have shape q.shape[:-1] + ({nt}, 7) = {q.shape[:-1] + (nt, 7)}, "
                         f"got {goals.shape}")
    return q, goals


def pose_lm_reference(robot: Robot, q, goals, iterations: int, damping: float = 1.0, step_clamp: float = 0.2,
                      floor: float = 1e-6):
    """`jaxmotion.planning.ik.refine_pose` over a batch: q (..., dof) seeds, goals (..., n_tools, 7)."""
    from jaxmotion.planning.ik import refine_pose

    q, goals = _check(robot, q, goals)
    batch = q.shape[:-1]
    fn = jax.vmap(lambda x, g: refine_pose(robot, x, g, iterations, damping, step_clamp, floor))
    out = fn(q.reshape(-1, robot.dof), goals.reshape((-1,) + goals.shape[-2:]))
    return out.reshape(batch + (robot.dof,))


def pose_lm(robot: Robot, q, goals, iterations: int, damping: float = 1.0, step_clamp: float = 0.2,
            floor: float = 1e-6, *, impl: str = "auto", interpret: bool | None = None,
            config: PoseLMConfig | None = None):
    """Levenberg-Marquardt IK on the pose residual (see the module docstring), one kernel launch.

    Args:
        robot: the Robot (its topology is static; its FK leaves and limits are kernel inputs).
        q: (..., dof) seeds, any batch shape.
        goals: (..., n_tools, 7) goal poses [x, y, z, qw, qx, qy, qz], one per seed.
        iterations: (static) LM steps.
        damping, step_clamp, floor: (static) lambda = damping |r|^2 + floor; the largest step per
            joint (rad or m).
        impl: "auto" (the kernel on a GPU), "kernel" or "reference".
        interpret: Pallas interpret mode; None = only when not on a GPU.
        config: launch parameters (`PoseLMConfig`).

    Returns:
        (..., dof) the best iterate of each seed, within the joint limits. Differentiable (reverse
        mode) in the goals and the robot's leaves by implicit differentiation (module docstring).

    Example:
        >>> import jax.numpy as jnp
        >>> from jaxmotion import load_robot, forward_kinematics
        >>> robot = load_robot("franka_panda")
        >>> goal = forward_kinematics(robot, robot.retract + 0.3).tool_poses  # (1, 7)
        >>> q = pose_lm(robot, robot.retract[None], goal[None], 20, impl="reference")
        >>> bool(jnp.allclose(forward_kinematics(robot, q[0]).tool_poses, goal, atol=1e-4))
        True
    """
    if _config.resolve_impl(impl) == "reference":
        return pose_lm_reference(robot, q, goals, iterations, damping, step_clamp, floor)
    q, goals = _check(robot, q, goals)
    batch = q.shape[:-1]
    B = int(np.prod(batch)) if batch else 1
    if B == 0:
        return q
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    interp = _config.resolve_interpret(interpret)
    spec = _spec(robot, iterations, damping, step_clamp, floor, interp, config or DEFAULT_LM_CONFIG)
    leaves = tuple(getattr(robot, name) for name in _LEAVES)
    fn = _make_fn(spec, _fk._template(robot))
    out = fn(q.reshape(B, robot.dof), goals.reshape(B, robot.n_tools, 7), robot.lower, robot.upper, leaves)
    return out.reshape(batch + (robot.dof,))
