"""Forward kinematics in one fused Pallas (Triton) kernel, with an analytic backward kernel.

The function (per configuration q, shape (dof,)) is `jaxmotion.robot.kinematics`' FK: the frames
(rotation 3x3, translation 3) of a static tuple of links and the collision spheres (S, 4) = centre
xyz + radius, in the base frame. `frames_and_spheres_reference` is that module's plain-jnp math
(`jaxmotion.robot.kinematics.frames_and_spheres_xla` in the backend's default layout).

Kernel. The kinematic tree (parents, joint types, joint sources, sphere -> link map, which frames
are outputs) is static and unrolled in Python at trace time; the robot's FK leaves (joint origins,
axes, mimic multipliers / offsets, sphere centres, radii) are kernel inputs read as scalars, so the
kernel is differentiable in q, and one compile serves every robot of the same topology. One
program handles `block` configurations: every frame entry is a `(block,)` vector in registers,
each link is a few multiply-adds on its parent's entries (revolute: `R = R_p O J(theta)`, prismatic:
`t += (R a) theta`, mimic: `theta = multiplier * q[source] + offset`), and no intermediate frame
ever reaches memory.

Layout: inputs and outputs are batch-first, exactly the arrays the callers see (q (B, dof) in;
frames (B, 9 n) and (B, 3 n), spheres (B, 4 S) out, reshaped for free to (..., n, 3, 3),
(..., n, 3), (..., S, 4)), and every output element is written once. A batch-last output
((rows, B), coalesced one row at a time) would need an XLA transpose afterwards: at 1M Franka
configurations the spheres alone are 0.98 GB, ~0.3 ms to write once on an H100, so a second pass
would break the 0.5 ms target. Columns are written in tiles of up to `config.chunk` adjacent
columns: the `(block,)` vectors are joined in registers into a `(block, chunk)` tile (a binary
tree of 2-way joins, `tt.join`), so each row of a tile is contiguous in memory and Triton can
coalesce the store; the backward kernel reads cotangent tiles the same way (2-way `tt.split`s). Pallas'
Triton lowering needs power-of-two tile shapes: a row count that is not a multiple of `block` is
masked (never padded in memory), and a column count that is not a multiple of `chunk` is cut into
power-of-two pieces (244 sphere columns = 7 x 32 + 16 + 4). `chunk=1` stores / loads single
(strided) columns, with no joins. Row b of an n-column output starts (b n) % 8 floats into a
32-byte sector (244 sphere columns: every odd row 16 bytes in; 105 pose columns: rows 0-7 floats in);
with `FKKernelConfig.aligned_rows` the tiles of an output of at least 16 columns are uniform
`chunk`-wide windows, (b n) % 8 columns earlier on row b, stored through explicit element offsets
with the columns outside the row masked, so each tile row starts on a sector boundary (`_row_shift`,
`_Lanes.store_shifted`: a select stage per shift bit picks each row's columns).

Poses (`poses_and_spheres`, what `forward_kinematics` runs in the kernel layout): the same kernel
writes each frame as a pose (B, 7 n) [t, quat wxyz] instead of R (B, 9 n) and t (B, 3 n), the
quaternion computed in registers by `matrix_to_quat`'s branch-free Shepperd selection (`_quat`), so
no XLA pass reads the rotations back; its backward runs through the frames kernel's VJP.

Backward (a second Pallas kernel, `custom_vjp`). For a revolute joint j with world axis w_j and
origin o_j, every point p of j's subtree moves with d p / d theta_j = w_j x (p - o_j), and every
rotation with d R / d theta_j = [w_j]x R. With cotangents g_p of the points (sphere centres, frame
origins) and G_R of the rotations,

    d theta_j = w_j . (S_j - o_j x G_j),  G_j = sum_p g_p,  S_j = sum_p p x g_p + sum_R sum_c r_c x g_c

over j's subtree (r_c, g_c: columns c of R and G_R); a prismatic joint gives d theta_j = w_j . G_j.
The kernel recomputes the chain and, link by link, forms the link's own G and S -- with
M = sum g c^T over its points c in the link frame (+ G_R of its frame), S = t x G + the axial
vector of R M^T, 12 multiply-adds per sphere -- and adds `w_j . S - (w_j x o_j) . G` to the
accumulator of every ancestor joint j; d q[src] += multiplier_j d theta_j (mimic joints chain into
their source). Cotangents that are symbolic zeros (outputs nobody uses) are not read. Gradients
w.r.t. the robot's leaves are not computed by the kernel: when a leaf is being differentiated,
its cotangent comes from the reference's VJP (jax.vjp of the plain-jnp FK in the leaves at fixed
q), so `grad` w.r.t. a Robot stays correct, at the reference's cost.

Interpret mode (the CPU; tests): the same kernel code, with tweaks that only change how XLA
compiles it, not what it computes: after every link and before every tile store the values pass
through a `lax.cond` XLA cannot fold (`_fence`; XLA's CPU pipeline drops optimization barriers,
and without a boundary the unrolled chain fused into ~1 MB-of-LLVM-IR loops that took minutes to
compile), stores are unmasked (interpret mode pads the ref and drops the rows past the batch
itself), and the leaf arrays are read whole instead of as scalars (`_Leaf`). A program with the
Franka's forward + backward kernels still takes ~25 s of CPU to compile (~12 s with
`compiler_options={"xla_backend_optimization_level": 0}`, as tests/test_fk_kernel.py does); the
tests also run the untweaked (Triton) code path on a small robot (`_INTERPRET_TWEAKS`).

Limits: reverse mode only (no jvp / jacfwd through the custom_vjp); one Triton compile per batch
size (the batch is static: the grid and the row mask).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxmotion.robot import kinematics as _kin
from jaxmotion.robot.model import FIXED, PRISMATIC, REVOLUTE, Robot
from jaxmotion_kernels import config as _config

# Interpret mode's compile-time tweaks (module docstring); tests switch them off to run the exact
# Triton code path (masked stores, scalar leaf loads) in interpret mode.
_INTERPRET_TWEAKS = True

# the Robot leaves FK reads, in kernel-input order
FK_LEAVES = ("joint_origin_rot", "joint_origin_pos", "joint_axis", "joint_multiplier", "joint_offset",
             "sphere_centers", "sphere_radii")


@dataclasses.dataclass(frozen=True)
class FKKernelConfig:
    """Launch parameters of the FK kernels (not yet tuned on a GPU: bench/fk_kernel_check.py --sweep).

    Attributes:
        block_b: largest number of configurations per program (one per thread at 4 warps).
        min_block_b: smallest block the program-count rule below may shrink to.
        min_programs: halve the block (down to `min_block_b`) until the grid has this many
            programs, so a batch of ~1000 still spreads over many SMs.
        num_warps: warps per program (at most block / 32).
        chunk: columns per output store / cotangent load tile (1 = single strided columns).
        large_batch, large_chunk: from `large_batch` configurations on, the forward kernel stores
            `large_chunk`-column tiles instead. At 1M Franka configurations (tool frames +
            spheres) on an H200, with `aligned_rows`, 16 columns took 578 us of device time
            against 32 columns' 595 us and 64 columns' 694 us; without it 32 columns took 740 us
            and 64 columns 605 us (bench/results/fk_aligned_rows_s38.md, one run). Small batches
            (the planners' FK) and the backward kernel keep `chunk`: narrower tiles were not
            timed there.
        max_groups: the forward kernel's column groups (a second grid axis): when the batch
            leaves the grid short of `min_programs` even at `min_block_b`, the output tiles are
            split into up to this many groups, one program per (block, group); each program runs
            the chain up to the links its group needs and writes only that group's tiles. A small
            batch then spreads over more SMs, with shorter programs: 8 groups took the Franka's
            batch-1000 forward kernel from 20.9 to 12.7 us on an H200
            (bench/results/kernel_profile_fk_poses_1k*.md). 1 (off) stays the default until a GPU
            run also checks its values (`bench.fk_kernel_check --fk-max-groups 8`). Interpret mode with its
            compile-time tweaks (the CPU) runs one group: the grouping changes how a GPU schedules
            the work, not what is computed, and would only add compile time there.
        aligned_rows: an output whose rows are not a multiple of 8 float32 columns wide (the
            spheres of a robot with an odd sphere count: the Franka's 244; its 15 link poses'
            105) has rows that start inside a 32-byte sector, so every tile store of such a row
            writes partial sectors. With this on (the Triton code path) row b of an output of
            at least 16 columns stores its tiles (b n) % 8 columns earlier, from a sector
            boundary (`_row_shift`). At 1M Franka configurations on an H200 the same kernel
            with 3 zero spheres appended (1024-byte rows) took 512 against 621 us
            (bench/results/fk_variants_s38.md).
    All but `large_batch` and `aligned_rows` are powers of two.
    """

    block_b: int = 128
    min_block_b: int = 32
    min_programs: int = 256
    num_warps: int = 4
    chunk: int = 32
    large_batch: int = 65536
    large_chunk: int = 16
    max_groups: int = 1
    aligned_rows: bool = True

    def __post_init__(self):
        for name in ("block_b", "min_block_b", "min_programs", "num_warps", "chunk", "large_chunk",
                     "max_groups"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v & (v - 1):
                raise ValueError(f"FKKernelConfig.{name} must be a power of two, got {v!r}")
        if not isinstance(self.aligned_rows, bool):
            raise ValueError(f"FKKernelConfig.aligned_rows must be a bool, got {self.aligned_rows!r}")
        if not isinstance(self.large_batch, int) or self.large_batch < 1:
            raise ValueError(f"FKKernelConfig.large_batch must be a positive int, got {self.large_batch!r}")

    def launch(self, batch: int) -> tuple[int, int]:
        """(block, num_warps) for `batch` configurations."""
        block = self.block_b
        while block > self.min_block_b and -(-batch // block) < self.min_programs:
            block //= 2
        # no wider than the batch needs, but one warp's 32 lanes (or block_b, if smaller)
        block = max(min(block, pl.next_power_of_2(max(batch, 1))), min(self.block_b, 32))
        return block, max(1, min(self.num_warps, block // 32))

    def forward(self, batch: int) -> "FKKernelConfig":
        """The config the forward kernel runs at `batch` configurations (`large_chunk` tiles from
        `large_batch` on)."""
        if batch >= self.large_batch and self.large_chunk != self.chunk:
            return dataclasses.replace(self, chunk=self.large_chunk)
        return self

    def groups(self, batch: int, n_tiles: int) -> int:
        """Column groups of the forward kernel for `batch` configurations and `n_tiles` output
        tiles: doubled from 1 while the grid is short of `min_programs` (at most `max_groups`,
        at most one group per tile)."""
        programs = -(-batch // self.launch(batch)[0])
        g = 1
        while 2 * g <= min(self.max_groups, n_tiles) and programs * g < self.min_programs:
            g *= 2
        return g


# JAXMOTION_FK_MAX_GROUPS sets the default config's column groups (an A/B switch for whole programs)
DEFAULT_FK_CONFIG = FKKernelConfig(max_groups=_config._env_int("JAXMOTION_FK_MAX_GROUPS", 1))


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static about one FK kernel: topology, requested outputs, launch config."""

    parent: tuple
    joint_type: tuple
    joint_source: tuple
    sphere_link: tuple  # () when spheres are not requested
    dof: int
    links: tuple  # output frames, link indices
    cfg: FKKernelConfig
    interpret: bool  # Pallas interpret mode
    tweaks: bool  # interpret mode's compile-time tweaks (see the module docstring)
    poses: bool = False  # frames written as poses (B, 7 n) [t, quat wxyz] instead of R and t

    @property
    def n_links(self) -> int:
        return len(self.parent)

    @property
    def spheres(self) -> bool:
        return len(self.sphere_link) > 0


# ------------------------------------------------------------------------ trace-time algebra
# Frame entries are (block,) vectors, 0-d scalars (loaded robot leaves) or the Python floats 0.0 /
# 1.0 of the base frame; folding those keeps the first links free of dead multiply-adds. Two
# arrays of one shape and dtype go straight to lax (skips jnp's per-op dispatch and promotion).

def _is(x, c) -> bool:
    return isinstance(x, float) and x == c


def _same(a, b) -> bool:
    return (isinstance(a, jax.Array) and isinstance(b, jax.Array) and a.shape == b.shape
            and a.dtype == b.dtype)


def _mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    return lax.mul(a, b) if _same(a, b) else a * b


def _add(a, b):
    if _is(a, 0.0):
        return b
    if _is(b, 0.0):
        return a
    return lax.add(a, b) if _same(a, b) else a + b


def _sub(a, b):
    if _is(b, 0.0):
        return a
    if _is(a, 0.0):
        return -b
    return lax.sub(a, b) if _same(a, b) else a - b


def _dot(u, v):
    acc = 0.0
    for x, y in zip(u, v):
        acc = _add(acc, _mul(x, y))
    return acc


def _cross(a, b):
    return [_sub(_mul(a[1], b[2]), _mul(a[2], b[1])), _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
            _sub(_mul(a[0], b[1]), _mul(a[1], b[0]))]


def _matmul(A, B):
    return [[_dot(A[i], [B[0][j], B[1][j], B[2][j]]) for j in range(3)] for i in range(3)]


def _quat(R, vec):
    """`jaxmotion.geometry.rotation.matrix_to_quat` on one frame's entries ((block,) vectors or
    floats): the same Shepperd branch (the first largest trace term, written as comparisons, as
    the XLA version), guarded square roots, w >= 0, normalised (a zero quaternion -> identity).
    Returns [w, x, y, z]."""
    m = [[vec(R[a][b]) for b in range(3)] for a in range(3)]
    m00, m01, m02 = m[0]
    m10, m11, m12 = m[1]
    m20, m21, m22 = m[2]
    t = [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22]
    sq = [0.5 * jnp.sqrt(jnp.maximum(tk, 1e-12)) for tk in t]
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    a01, a02, a12 = m01 + m10, m02 + m20, m12 + m21
    cand = ((sq[0], d21 / (4 * sq[0]), d02 / (4 * sq[0]), d10 / (4 * sq[0])),
            (d21 / (4 * sq[1]), sq[1], a01 / (4 * sq[1]), a02 / (4 * sq[1])),
            (d02 / (4 * sq[2]), a01 / (4 * sq[2]), sq[2], a12 / (4 * sq[2])),
            (d10 / (4 * sq[3]), a02 / (4 * sq[3]), a12 / (4 * sq[3]), sq[3]))
    # branch k: t_k larger than every earlier term and not smaller than any later one (the first
    # maximum; no boolean negation, which keeps to ops every Triton lowering has)
    b0 = (t[0] >= t[1]) & (t[0] >= t[2]) & (t[0] >= t[3])
    b1 = (t[1] > t[0]) & (t[1] >= t[2]) & (t[1] >= t[3])
    b2 = (t[2] > t[0]) & (t[2] > t[1]) & (t[2] >= t[3])
    q = [jnp.where(b0, c0, jnp.where(b1, c1, jnp.where(b2, c2, c3))) for c0, c1, c2, c3 in zip(*cand)]
    q = [jnp.where(q[0] < 0, -c, c) for c in q]
    n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    safe = n2 > 1e-20
    inv = jnp.where(safe, 1.0 / jnp.sqrt(jnp.where(safe, n2, 1.0)), 0.0)
    return [jnp.where(safe, c * inv, 1.0 if k == 0 else 0.0) for k, c in enumerate(q)]


def _chunks(n: int, chunk: int) -> list[tuple[int, int]]:
    """Column tiles (start, size) covering n columns: `chunk`-wide, then power-of-two pieces."""
    out, start = [], 0
    while start < n:
        rest = n - start
        size = chunk if rest >= chunk else 1 << (rest.bit_length() - 1)
        out.append((start, size))
        start += size
    return out


def _join2(a, b):
    """(...,) x 2 -> (..., 2): `jnp.stack` on the last axis (the `stack` primitive), which Pallas'
    Triton lowering turns into one `tt.join` (in registers). The older spelling, a concatenate of
    [..., 1] arrays, lowers to expand_dims + reshape + join; Triton 3.6 (on the CPU) then routed
    every joined vector through a shared-memory layout conversion, ~420 per program at 64-column
    tiles for the Franka against 8 with `stack`. On the H100 image's Triton the change took the
    1M forward from 802 to 763 us (bench/results/fk_chunk_sweep_*.md)."""
    return jnp.stack([a, b], axis=-1)


def _unjoin2(t):
    """(..., 2) -> two (...,): `jnp.unstack` on the last axis (Triton: one `tt.split`)."""
    return tuple(jnp.unstack(t, axis=-1))


def _join_tree(vals):
    """n = 2^k vectors (block,) -> (block, 2, ..., 2) whose row-major flattening is `vals`: each
    level joins on a new last axis, so the last join picks the fastest-varying index."""
    if len(vals) == 1:
        return vals[0]
    return _join2(_join_tree(vals[0::2]), _join_tree(vals[1::2]))


def _split_tree(t, n: int):
    """Inverse of `_join_tree`: (block, 2, ..., 2) -> n vectors (block,)."""
    if n == 1:
        return [t]
    a, b = _unjoin2(t)
    out = [None] * n
    out[0::2], out[1::2] = _split_tree(a, n // 2), _split_tree(b, n // 2)
    return out


class _Lanes:
    """The program's `block` configurations: masked column-tile loads / stores of (B, n) refs."""

    def __init__(self, block: int, batch: int, chunk: int, dtype, tweaks: bool, b0=None,
                 interpret: bool = False):
        self.block, self.chunk, self.dtype, self.tweaks = block, chunk, dtype, tweaks
        self.batch, self.interpret = batch, interpret
        # b0: the block's first row, read by the caller outside a `pl.when` (interpret mode
        # resolves program ids only at the kernel's top level)
        self.b0 = pl.program_id(0) * block if b0 is None else b0
        self.mask = (self.b0 + jnp.arange(block)) < batch
        self.fence_pred = None

    def load_q(self, q_ref, dof: int):
        """The q columns; in interpret mode also `fence_pred`, true for every value of q[0, 0]
        (NaN included) but not foldable by XLA."""
        q = [None] * dof
        for start, size in _chunks(dof, self.chunk):
            q[start:start + size] = self.load(q_ref, start, size)
        if self.tweaks:
            v = q[0][0]
            self.fence_pred = (v == v) | (v != v)
        return q

    def vec(self, v):
        if isinstance(v, float) or jnp.ndim(v) == 0:
            return jnp.broadcast_to(jnp.asarray(v, self.dtype), (self.block,))
        return v

    def _mask2(self, n):
        return jnp.broadcast_to(self.mask[:, None], (self.block, n))

    def store(self, ref, start: int, vals):
        # Interpret mode stores unmasked: its discharge pads the ref by the tile and cuts the pad
        # off again, so rows past the batch are dropped anyway, while the masked discharge
        # (a select between the old and the new tile) makes every store read the previous state
        # twice, and XLA's CPU fusion of the chain of stores grows with it.
        vals = [self.vec(v) for v in vals]
        rows = pl.ds(self.b0, self.block)
        n = len(vals)
        if n == 1:
            # `jnp.int32(c)`: a static Python int index trips the interpret-mode masked discharge
            pltriton.store(ref.at[rows, jnp.int32(start)], vals[0],
                           mask=None if self.tweaks else self.mask)
            return
        tile = _join_tree(vals).reshape(self.block, n)
        if self.tweaks:
            tile = _fence(tile, self.fence_pred)
        # int32 starts: a Python int becomes int64 under jax_enable_x64, and interpret mode's
        # dynamic_slice then mixes index types with the int32 program id
        pltriton.store(ref.at[rows, pl.ds(jnp.int32(start), n)], tile,
                       mask=None if self.tweaks else self._mask2(n))

    def store_shifted(self, ref, start: int, window, width: int):
        """One tile of a `width`-column output whose rows start `(b * width) % 8` floats into a
        32-byte sector (row b): row b stores columns start - s_b + j, s_b = (b * width) % 8, so
        each row's tile starts on a sector. `window`: the values of columns start - m + i for
        i < m + n (m = the largest s_b, n the tile width; 0.0 for columns outside the row, which
        are masked). A barrel shifter (one select stage per bit of s_b that some row sets) picks
        each row's columns. Element offsets are explicit (block, n) index arrays."""
        m = _max_shift(width)
        n = len(window) - m
        r = self.b0 + jnp.arange(self.block, dtype=jnp.int32)
        s_b = ((r & 7) * jnp.int32(width % 8)) & 7  # (block,); r * width could overflow int32
        x = [self.vec(v) for v in window]
        for bit in _shift_bits(width):  # x[i] <- x[i - bit] in the rows whose shift has the bit
            on = (s_b & bit) != 0
            x = x[:bit] + [lax.select(on, x[i - bit], x[i]) for i in range(bit, len(x))]
        tile = _join_tree(x[m:]).reshape(self.block, n)  # x[m + j] = column start - s_b + j
        cols = (jnp.int32(start) - s_b)[:, None] + jnp.arange(n, dtype=jnp.int32)[None, :]
        mask = self.mask[:, None] & (cols >= 0) & (cols < width)
        rows = jnp.broadcast_to(r[:, None], (self.block, n))
        if self.interpret:
            # interpret mode's store is a scatter of every lane (masked lanes write back what they
            # read): a masked lane must not alias a stored one, so it goes past the last row, where
            # the scatter drops it. Triton never dereferences masked lanes (and a lane-dependent
            # row would hide the columns' contiguity from its vectoriser).
            rows = jnp.where(mask, rows, jnp.int32(self.batch))
        pltriton.store(ref.at[rows, cols], tile, mask=mask)

    def load(self, ref, start: int, n: int):
        rows = pl.ds(self.b0, self.block)
        if n == 1:
            return [pltriton.load(ref.at[rows, jnp.int32(start)], mask=self.mask, other=0.0)]
        tile = pltriton.load(ref.at[rows, pl.ds(jnp.int32(start), n)], mask=self._mask2(n),
                             other=0.0)
        return _split_tree(tile.reshape((self.block,) + (2,) * (n.bit_length() - 1)), n)

    def store_all(self, ref, vals):
        for start, size in _chunks(len(vals), self.chunk):
            self.store(ref, start, vals[start:start + size])


def _out_tiles(n: int, chunk: int, shift: int) -> list[tuple[int, int]]:
    """Tiles (start, size) of an n-column output: `_chunks`, or with a largest row `shift`
    (`_row_shift`), uniform `chunk`-wide tiles (masked outside the row) whose windows start up to
    `shift` columns earlier."""
    if not shift:
        return _chunks(n, chunk)
    return [(k * chunk, chunk) for k in range(-(-(n + shift) // chunk))]


def _shift_bits(n: int) -> list[int]:
    """The bits (1, 2, 4) set in some row shift (b * n) % 8 of an n-column float32 output."""
    shifts = {(b * n) % 8 for b in range(8)}
    return [bit for bit in (1, 2, 4) if any(x & bit for x in shifts)]


def _max_shift(n: int) -> int:
    """The largest row shift (b * n) % 8, in columns: 7 for odd n, 6 for n = 8 k +- 2, 4 for 8 k + 4."""
    return max((b * n) % 8 for b in range(8))


ALIGN_MIN_COLUMNS = 16  # narrower outputs (a tool's 9 R and 3 t columns) keep plain tiles: most
#   of a shifted window would be masked


def _row_shift(spec: "_Spec", n: int) -> int:
    """The largest row offset (columns) of an n-column float32 output's shifted tiles
    (`FKKernelConfig.aligned_rows`), 0 for plain tiles: row b starts (b n) % 8 floats into a
    32-byte sector, and its tiles start that much earlier, on the sector boundary. Only on the
    Triton code path (interpret mode's tweaked stores are unmasked slices), for outputs of at
    least ALIGN_MIN_COLUMNS columns; the values written are the same."""
    ok = spec.cfg.aligned_rows and not spec.tweaks and spec.cfg.chunk >= 8 and n >= ALIGN_MIN_COLUMNS
    return _max_shift(n) if ok else 0


class _Writer:
    """Streams the columns of one output in column order, each once its link's frame exists, and
    stores them a tile at a time (so a column's inputs need not stay live until the end)."""

    def __init__(self, lanes: _Lanes, ref, cols, keep=None, shift: int = 0):
        self.lanes, self.ref, self.cols, self.shift = lanes, ref, cols, shift  # cols: [(link, fn(frames) -> value)]
        self.tiles = _out_tiles(len(cols), lanes.chunk, shift)
        self.keep = set(range(len(self.tiles))) if keep is None else set(keep)  # tiles this program writes
        self.need = set().union(*(self._span(t) for t in self.keep))  # columns those tiles read
        self.next, self.tile, self.vals = 0, 0, {}

    def _span(self, t: int) -> range:
        """The columns tile t stores (any row)."""
        start, size = self.tiles[t]
        return range(max(0, start - self.shift), min(start + size, len(self.cols)))

    def links(self):
        """The links whose frames the kept tiles read."""
        return {self.cols[k][0] for k in self.need}

    def advance(self, frames, done: int):
        while self.next < len(self.cols):
            if self.next in self.need:  # another group's columns are skipped, whatever their link
                if self.cols[self.next][0] > done:
                    break
                self.vals[self.next] = self.cols[self.next][1](frames)
            self.next += 1
            while self.tile < len(self.tiles) and self.next >= self._span(self.tile).stop:
                if self.tile in self.keep:
                    self._store(self.tile)
                self.tile += 1
                lo = self._span(self.tile).start if self.tile < len(self.tiles) else len(self.cols)
                self.vals = {k: v for k, v in self.vals.items() if k >= lo}

    def _store(self, t: int):
        start, size = self.tiles[t]
        if not self.shift:
            self.lanes.store(self.ref, start, [self.vals[k] for k in range(start, start + size)])
            return
        n = len(self.cols)
        get = lambda k: self.vals[k] if 0 <= k < n else 0.0  # noqa: E731  (masked columns)
        window = [get(start - self.shift + i) for i in range(self.shift + size)]
        self.lanes.store_shifted(self.ref, start, window, n)


class _Reader:
    """Column access to a (B, n) cotangent ref; a column's tile is loaded on first use."""

    def __init__(self, lanes: _Lanes, ref, n: int):
        self.lanes, self.ref, self.vals = lanes, ref, {}
        self.tile_of = {}
        for start, size in _chunks(n, lanes.chunk):
            for k in range(start, start + size):
                self.tile_of[k] = (start, size)

    def __getitem__(self, k: int):
        if k not in self.vals:
            start, size = self.tile_of[k]
            self.vals.update(zip(range(start, start + size), self.lanes.load(self.ref, start, size)))
        return self.vals[k]


def _walk(spec: _Spec, lanes: _Lanes, q, leaf, visit, only=None):
    """Unrolled FK: frames[i] = (R 3x3 nested lists, t 3 list); `visit(i, frames, axis)` after
    each link (axis: the joint axis in the link frame, None for a fixed joint). `only`: a set of
    links closed under parents (None: all)."""
    frames = {}
    for i in range(spec.n_links):
        if only is not None and i not in only:
            continue
        p = spec.parent[i]
        if p < 0:
            R = [[1.0 if a == b else 0.0 for b in range(3)] for a in range(3)]
            t = [0.0, 0.0, 0.0]
            ax = None
        else:
            Rp, tp = frames[p]
            # scalars broadcast once: each is used up to three times
            O = [[lanes.vec(leaf("rot", i, a, b)) for b in range(3)] for a in range(3)]
            P = [lanes.vec(leaf("pos", i, k)) for k in range(3)]
            R = _matmul(Rp, O)
            t = [_add(tp[k], _dot(Rp[k], P)) for k in range(3)]
            jt = spec.joint_type[i]
            ax = None
            if jt != FIXED:
                ax = [lanes.vec(leaf("axis", i, k)) for k in range(3)]
                src = spec.joint_source[i]
                if src >= 0:
                    theta = _add(_mul(q[src], lanes.vec(leaf("mult", i))), lanes.vec(leaf("off", i)))
                else:  # locked joint: its value is the offset
                    theta = lanes.vec(leaf("off", i))
                if jt == REVOLUTE:
                    c, s = lax.cos(theta), lax.sin(theta)
                    C = _sub(lanes.vec(1.0), c)
                    x, y, z = ax
                    xC, yC, zC = _mul(x, C), _mul(y, C), _mul(z, C)
                    xs, ys, zs = _mul(x, s), _mul(y, s), _mul(z, s)
                    J = [[_add(c, _mul(x, xC)), _sub(_mul(x, yC), zs), _add(_mul(x, zC), ys)],
                         [_add(_mul(y, xC), zs), _add(c, _mul(y, yC)), _sub(_mul(y, zC), xs)],
                         [_sub(_mul(z, xC), ys), _add(_mul(z, yC), xs), _add(c, _mul(z, zC))]]
                    R = _matmul(R, J)
                elif jt == PRISMATIC:
                    t = [_add(t[k], _mul(_dot(R[k], ax), theta)) for k in range(3)]
        if spec.tweaks:
            R, t = _fence((R, t), lanes.fence_pred)
        frames[i] = (R, t)
        visit(i, frames, ax)
    return frames


def _fence(tree, pred):
    """Interpret mode only: route the array entries of `tree` through a `lax.cond`, a boundary
    XLA's CPU fusion does not cross. Without it the whole unrolled chain and its tile stores fuse
    into a few loop fusions of ~1 MB of LLVM IR each and the CPU compile takes minutes (XLA's CPU
    pipeline drops optimization barriers before fusion). `pred` is always true but computed from
    data (see `_Lanes.fence_pred`), so XLA cannot fold the cond away even when it unrolls the
    grid loop; the other branch (zeros) must differ from the identity, or jax forwards the
    operands and drops the cond. Python-float entries pass through."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    idx = [k for k, v in enumerate(leaves) if not isinstance(v, float)]
    arrays = [leaves[k] for k in idx]
    if arrays:
        arrays = lax.cond(pred, lambda a: a, lambda a: [jnp.zeros_like(x) for x in a], arrays)
    out = list(leaves)
    for k, v in zip(idx, arrays):
        out[k] = v
    return jax.tree_util.tree_unflatten(treedef, out)


class _Leaf:
    """Reads `leaf(name, *index)` of the robot's FK leaves ("rot", "pos", "axis", "mult", "off",
    "cen", "rad"), each once per trace. Triton: a scalar load (0-d). Interpret mode: each leaf
    array is read whole once, broadcast over the block and cut into (block,) vectors by nested
    `unstack`s, which gives the XLA program ~1 op per scalar instead of a clamped dynamic slice
    and a broadcast (a third of the interpret program's ops before)."""

    def __init__(self, refs: dict, tweaks: bool, block: int):
        self.refs, self.tweaks, self.block, self.whole, self.cache = refs, tweaks, block, {}, {}

    def __call__(self, name: str, *idx: int):
        key = (name,) + idx
        if key not in self.cache:
            if self.tweaks:
                if name not in self.whole:
                    arr = self.refs[name][...]
                    arr = jnp.broadcast_to(arr[..., None], arr.shape + (self.block,))
                    self.whole[name] = _unstack_all(arr)
                v = self.whole[name]
                for k in idx:
                    v = v[k]
                self.cache[key] = v
            else:
                self.cache[key] = self.refs[name][idx]
        return self.cache[key]


def _unstack_all(x):
    """(n1, ..., nk, block) -> nested lists of (block,) vectors."""
    if x.ndim == 1:
        return x
    return [_unstack_all(y) for y in jnp.unstack(x, axis=0)]


def _split_refs(spec: _Spec, refs, block: int):
    """q_ref, the `_Leaf` reader, and the remaining refs (cotangents, outputs)."""
    names = ["rot", "pos", "axis", "mult", "off"] + (["cen", "rad"] if spec.spheres else [])
    q_ref = refs[0]
    leaf = _Leaf(dict(zip(names, refs[1:1 + len(names)])), spec.tweaks, block)
    return q_ref, leaf, list(refs[1 + len(names):])


def _centres(lanes, leaf):
    cache = {}

    def get(s):
        if s not in cache:
            cache[s] = [lanes.vec(leaf("cen", s, a)) for a in range(3)]
        return cache[s]

    return get


# ------------------------------------------------------------------------------------ forward


def _output_columns(spec: _Spec) -> list[int]:
    """Columns of each forward output, in order (poses or R and t, then spheres)."""
    n, S = len(spec.links), len(spec.sphere_link)
    frames = ([7 * n] if spec.poses else [9 * n, 3 * n]) if n else []
    return frames + ([4 * S] if S else [])


def _tiles(spec: _Spec) -> list[tuple[int, int, int]]:
    """(output, tile index, columns) of every forward output tile, in order."""
    return [(o, t, size) for o, n in enumerate(_output_columns(spec))
            for t, (_, size) in enumerate(_out_tiles(n, spec.cfg.chunk, _row_shift(spec, n)))]


def _group_tiles(spec: _Spec, groups: int) -> list[list[set]]:
    """Per group, per output: the tile indices it writes. The tiles of all outputs, in order, are
    cut into `groups` contiguous runs of about equal column counts (spheres are stored by link,
    so a run needs few links)."""
    tiles = _tiles(spec)
    total = sum(size for *_, size in tiles)
    out = [[set() for _ in _output_columns(spec)] for _ in range(groups)]
    done = 0
    for o, t, size in tiles:
        g = min(groups - 1, (done * groups) // total)
        out[g][o].add(t)
        done += size
    return out


def _fk_kernel(*refs, spec: _Spec, block: int, batch: int, groups: int = 1):
    if groups == 1:
        return _fk_program(refs, spec, block, batch, None, None)
    b0, g = pl.program_id(0) * block, pl.program_id(1)
    for k, keep in enumerate(_group_tiles(spec, groups)):
        pl.when(g == k)(functools.partial(_fk_program, refs, spec, block, batch, keep, b0))


def _fk_program(refs, spec: _Spec, block: int, batch: int, keep, b0):
    """One program's outputs: every tile (keep None) or, per output, the tile indices in `keep`."""
    q_ref, leaf, outs = _split_refs(spec, refs, block)
    lanes = _Lanes(block, batch, spec.cfg.chunk, q_ref.dtype, spec.tweaks, b0, spec.interpret)
    q = lanes.load_q(q_ref, spec.dof)
    keeps = iter(keep if keep is not None else [None] * 3)
    writer = lambda ref, cols: _Writer(lanes, ref, cols, next(keeps), _row_shift(spec, len(cols)))  # noqa: E731
    writers = []
    if spec.links and spec.poses:
        P_ref, *outs = outs
        quats = {}

        def pose_col(F, l, c):
            if c < 3:
                return F[l][1][c]
            if l not in quats:  # once per link, for its four columns
                quats[l] = _quat(F[l][0], lanes.vec)
            return quats[l][c - 3]

        writers.append(writer(P_ref, [
            (l, functools.partial(pose_col, l=l, c=c)) for l in spec.links for c in range(7)]))
    elif spec.links:
        R_ref, t_ref, *outs = outs
        writers.append(writer(R_ref, [
            (l, functools.partial(lambda F, l, r, c: F[l][0][r][c], l=l, r=r, c=c))
            for l in spec.links for r in range(3) for c in range(3)]))
        writers.append(writer(t_ref, [
            (l, functools.partial(lambda F, l, r: F[l][1][r], l=l, r=r))
            for l in spec.links for r in range(3)]))
    if spec.spheres:
        (s_ref,) = outs
        centre = _centres(lanes, leaf)

        def sphere_col(F, s, c):
            if c == 3:
                return leaf("rad", s)
            R, t = F[spec.sphere_link[s]]
            return _add(_dot(R[c], centre(s)), t[c])

        writers.append(writer(s_ref, [
            (l, functools.partial(sphere_col, s=s, c=c))
            for s, l in enumerate(spec.sphere_link) for c in range(4)]))

    def visit(i, frames, ax):
        for w in writers:
            w.advance(frames, i)

    only = None
    if keep is not None:  # the chain up to the links this group's tiles read, and no further
        only = set()
        for l in set().union(*(w.links() for w in writers)):
            while l >= 0 and l not in only:
                only.add(l)
                l = spec.parent[l]
    _walk(spec, lanes, q, leaf, visit, only)


def _inputs(spec: _Spec, q2, leaves):
    dtype = q2.dtype
    ins = [q2] + [x.astype(dtype) for x in leaves[:5]]
    if spec.spheres:
        ins += [x.astype(dtype) for x in leaves[5:]]
    return ins


def _launch_fwd(spec: _Spec, q2, leaves):
    """q2 (B, dof) -> (R (B, 9 n), t (B, 3 n)) if links (spec.poses: (poses (B, 7 n),)), + (spheres
    (B, 4 S),) if spheres."""
    B = q2.shape[0]
    spec = dataclasses.replace(spec, cfg=spec.cfg.forward(B))
    block, warps = spec.cfg.launch(B)
    groups = 1 if spec.interpret and spec.tweaks else spec.cfg.groups(B, len(_tiles(spec)))
    outs = pl.pallas_call(
        functools.partial(_fk_kernel, spec=spec, block=block, batch=B, groups=groups),
        out_shape=_out_shapes(spec, B, q2.dtype),
        grid=(pl.cdiv(B, block),) if groups == 1 else (pl.cdiv(B, block), groups), interpret=spec.interpret,
        compiler_params=_config.compiler_params(num_warps=warps), name="jaxmotion_fk",
    )(*_inputs(spec, q2, leaves))
    return tuple(outs)


# ----------------------------------------------------------------------------------- backward


def _ancestor_joints(spec: _Spec):
    """Per link: the moving, q-driven joints on its path to the base (its own included)."""
    out = []
    for i in range(spec.n_links):
        js, j = [], i
        while j >= 0:
            if spec.joint_type[j] != FIXED and spec.joint_source[j] >= 0:
                js.append(j)
            j = spec.parent[j]
        out.append(tuple(js))
    return out


def _fk_bwd_kernel(*refs, spec: _Spec, block: int, batch: int, has: tuple):
    """Recompute the chain; per link, add its cotangent moments (G, S) to its ancestor joints."""
    q_ref, leaf, rest = _split_refs(spec, refs, block)
    has_R, has_t, has_s = has
    lanes = _Lanes(block, batch, spec.cfg.chunk, q_ref.dtype, spec.tweaks)
    rest = list(rest)
    gR = _Reader(lanes, rest.pop(0), 9 * len(spec.links)) if has_R else None
    gt = _Reader(lanes, rest.pop(0), 3 * len(spec.links)) if has_t else None
    gs = _Reader(lanes, rest.pop(0), 4 * len(spec.sphere_link)) if has_s else None
    (dq_ref,) = rest
    q = lanes.load_q(q_ref, spec.dof)
    centre = _centres(lanes, leaf) if has_s else None
    ancestors = _ancestor_joints(spec)
    spheres_of = {}
    if has_s:
        for s, l in enumerate(spec.sphere_link):
            spheres_of.setdefault(l, []).append(s)
    joints, acc = {}, {}

    def visit(i, frames, ax):
        R, t = frames[i]
        if ax is not None and spec.joint_source[i] >= 0:
            w = [_dot(R[k], ax) for k in range(3)]  # R J(theta) a = R a: the world axis
            joints[i] = (w, _cross(w, t) if spec.joint_type[i] == REVOLUTE else None)
        # the link's cotangent moments: G = sum of its point cotangents g, and M = sum g c^T over
        # its points c in the link frame (+ G_R of its frame rotation), so that
        # sum p x g + sum_c r_c x g_c = t x G + (the axial vector of R M^T)
        G, M = [0.0] * 3, [[0.0] * 3 for _ in range(3)]
        for k, l in enumerate(spec.links):
            if l != i:
                continue
            if has_t:
                G = [_add(G[r], gt[3 * k + r]) for r in range(3)]
            if has_R:
                M = [[_add(M[r][c], gR[9 * k + 3 * r + c]) for c in range(3)] for r in range(3)]
        for s in spheres_of.get(i, ()):
            g = [gs[4 * s + c] for c in range(3)]
            cs = centre(s)
            G = [_add(G[r], g[r]) for r in range(3)]
            M = [[_add(M[r][m], _mul(g[r], cs[m])) for m in range(3)] for r in range(3)]
        A = [[_dot(R[j], M[k]) for k in range(3)] for j in range(3)]  # R M^T
        S = [_add(a, b) for a, b in zip(_cross(t, G), [_sub(A[1][2], A[2][1]), _sub(A[2][0], A[0][2]),
                                                     _sub(A[0][1], A[1][0])])]
        if all(_is(v, 0.0) for v in G + S):
            return
        for j in ancestors[i]:
            w, v = joints[j]
            d = _dot(w, G) if v is None else _sub(_dot(w, S), _dot(v, G))
            acc[j] = _add(acc.get(j, 0.0), d)
        if spec.tweaks:
            acc.update(_fence(dict(acc), lanes.fence_pred))

    _walk(spec, lanes, q, leaf, visit)
    dq = [0.0] * spec.dof
    for j, d in acc.items():
        src = spec.joint_source[j]
        dq[src] = _add(dq[src], _mul(d, leaf("mult", j)))
    lanes.store_all(dq_ref, dq)


def _launch_bwd(spec: _Spec, q2, leaves, cts):
    """d q (B, dof) from the output cotangents `cts` (None where a symbolic zero)."""
    B = q2.shape[0]
    block, warps = spec.cfg.launch(B)
    ins = _inputs(spec, q2, leaves)
    if not spec.spheres:
        has = (cts[0] is not None, cts[1] is not None, False)
    elif spec.links:
        has = (cts[0] is not None, cts[1] is not None, cts[2] is not None)
    else:
        has = (False, False, cts[0] is not None)
    if not any(has):
        return jnp.zeros_like(q2)
    ins += [c.astype(q2.dtype) for c in cts if c is not None]
    return pl.pallas_call(
        functools.partial(_fk_bwd_kernel, spec=spec, block=block, batch=B, has=has),
        out_shape=jax.ShapeDtypeStruct(q2.shape, q2.dtype), grid=(pl.cdiv(B, block),),
        interpret=spec.interpret, compiler_params=_config.compiler_params(num_warps=warps),
        name="jaxmotion_fk_bwd",
    )(*ins)


# ------------------------------------------------------------------------------- custom VJP


def _reference_flat(spec: _Spec, template: Robot, q2, leaves):
    """The kernel's outputs, computed by the plain-jnp FK (for leaf cotangents)."""
    robot = template.replace(**dict(zip(FK_LEAVES, leaves)))
    R, t, s = _kin.frames_and_spheres_xla(robot, q2, spec.links, spec.spheres, _kin.default_layout())
    B = q2.shape[0]
    outs = [R.reshape(B, -1), t.reshape(B, -1)] if spec.links else []
    if spec.spheres:
        outs.append(s.reshape(B, -1))
    return tuple(outs)


def _make_fn(spec: _Spec, template: Robot):
    @jax.custom_vjp
    def fn(q2, leaves):
        return _launch_fwd(spec, q2, leaves)

    def fwd(q2, leaves):
        q_perturbed = q2.perturbed
        leaves_perturbed = any(x.perturbed for x in leaves)
        q2, leaves = q2.value, tuple(x.value for x in leaves)
        outs = _launch_fwd(spec, q2, leaves)
        leaf_vjp = None
        if leaves_perturbed:  # rare (e.g. fitting sphere radii): the reference's VJP
            _, leaf_vjp = jax.vjp(lambda lv: _reference_flat(spec, template, q2, lv), leaves)
        return outs, (q2 if q_perturbed else None, leaves, leaf_vjp)

    def bwd(res, cts):
        q2, leaves, leaf_vjp = res
        nonzero = tuple(None if isinstance(c, SymbolicZero) else c for c in cts)
        dq = None if q2 is None else _launch_bwd(spec, q2, leaves, nonzero)
        d_leaves = None
        if leaf_vjp is not None:
            full = tuple(jnp.zeros(c.aval.shape, c.aval.dtype) if isinstance(c, SymbolicZero) else c
                         for c in cts)
            (d_leaves,) = leaf_vjp(full)
        return dq, d_leaves

    fn.defvjp(fwd, bwd, symbolic_zeros=True)
    return fn


def _poses_from_frames(outs, n: int):
    """(R (B, 9 n), t (B, 3 n), *rest) -> (poses (B, 7 n), *rest), in XLA."""
    from jaxmotion.geometry.rotation import matrix_to_quat

    R, t, *rest = outs
    B = R.shape[0]
    P = jnp.concatenate([t.reshape(B, n, 3), matrix_to_quat(R.reshape(B, n, 3, 3))], axis=-1)
    return (P.reshape(B, 7 * n), *rest)


def _make_poses_fn(spec: _Spec, template: Robot):
    """The poses kernel (spec.poses) with a VJP through the frames kernel: its backward is the
    frames kernel's forward, XLA's matrix_to_quat VJP and the backward kernel (the pose outputs'
    quaternions are not a kernel's cotangent input); the forward writes the poses directly."""
    via_frames = lambda q2, lv: _poses_from_frames(  # noqa: E731
        _make_fn(dataclasses.replace(spec, poses=False), template)(q2, lv), len(spec.links))

    @jax.custom_vjp
    def fn(q2, leaves):
        return _launch_fwd(spec, q2, leaves)

    def fwd(q2, leaves):
        leaves_perturbed = any(x.perturbed for x in leaves)
        q2, leaves = q2.value, tuple(x.value for x in leaves)
        return _launch_fwd(spec, q2, leaves), (q2, leaves, leaves_perturbed)

    def bwd(res, cts):
        q2, leaves, leaves_perturbed = res
        full = tuple(jnp.zeros(c.aval.shape, c.aval.dtype) if isinstance(c, SymbolicZero) else c for c in cts)
        if leaves_perturbed:
            return jax.vjp(via_frames, q2, leaves)[1](full)
        (dq,) = jax.vjp(lambda q: via_frames(q, leaves), q2)[1](full)
        return dq, None

    fn.defvjp(fwd, bwd, symbolic_zeros=True)
    return fn


def _out_shapes(spec: _Spec, B: int, dtype):
    out = []
    if spec.links and spec.poses:
        out.append(jax.ShapeDtypeStruct((B, 7 * len(spec.links)), dtype))
    elif spec.links:
        out += [jax.ShapeDtypeStruct((B, 9 * len(spec.links)), dtype),
                jax.ShapeDtypeStruct((B, 3 * len(spec.links)), dtype)]
    if spec.spheres:
        out.append(jax.ShapeDtypeStruct((B, 4 * len(spec.sphere_link)), dtype))
    return out


# ----------------------------------------------------------------------------------- public API


def _template(robot: Robot) -> Robot:
    """The robot's static fields with every leaf FK does not read set to None (nothing traced is
    closed over by the custom_vjp)."""
    leaves = [f.name for f in dataclasses.fields(robot) if not f.metadata.get("static", False)]
    return robot.replace(**{name: None for name in leaves})


def _check(robot: Robot, q, links):
    robot.check_q(q)
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.float32)
    links = tuple(range(robot.n_links)) if links is None else tuple(int(l) for l in links)
    for l in links:
        if not 0 <= l < robot.n_links:
            raise ValueError(f"link index {l} outside [0, {robot.n_links}) for {robot.name!r}")
    return q, links


def frames_and_spheres_reference(robot: Robot, q, links=None, spheres: bool = True):
    """Plain-jnp FK (`jaxmotion.robot.kinematics.frames_and_spheres_xla` in the backend's default
    layout, whatever `JAXMOTION_FK_LAYOUT` says).

    Args:
        robot: the Robot.
        q: (..., dof) joint positions.
        links: static link indices whose frames are returned; None = every link.
        spheres: also return the collision spheres.

    Returns:
        R (..., n, 3, 3), t (..., n, 3) in the base frame, and spheres (..., S, 4) (xyz, radius)
        or None when `spheres` is False.
    """
    q, links = _check(robot, q, links)
    return _kin.frames_and_spheres_xla(robot, q, links, spheres, _kin.default_layout())


def frames_and_spheres(robot: Robot, q, links=None, spheres: bool = True, *, impl: str = "auto",
                       interpret: bool | None = None, config: FKKernelConfig | None = None):
    """Forward kinematics: frames of `links` and the collision spheres, one fused kernel.

    Args:
        robot: the Robot (its topology is static; its FK leaves are kernel inputs).
        q: (..., dof) joint positions, any batch shape.
        links: static link indices whose frames are returned (e.g. `robot.tool_links`); None =
            every link, () = none.
        spheres: also return the collision spheres.
        impl: "auto" (the kernel on a GPU, see `jaxmotion_kernels.config.use_kernels`), "kernel"
            or "reference".
        interpret: Pallas interpret mode; None = only when not on a GPU.
        config: launch parameters (`FKKernelConfig`).

    Returns:
        R (..., n, 3, 3), t (..., n, 3) in the base frame and spheres (..., S, 4) (centre xyz,
        radius), or None when `spheres` is False. Differentiable (reverse mode) in q through the
        backward kernel, and in the robot's leaves through the reference.

    Example:
        >>> from jaxmotion import load_robot
        >>> robot = load_robot("franka_panda")
        >>> R, t, s = frames_and_spheres(robot, robot.retract, robot.tool_links, impl="reference")
        >>> R.shape, s.shape
        ((1, 3, 3), (61, 4))
    """
    if _config.resolve_impl(impl) == "reference":
        return frames_and_spheres_reference(robot, q, links, spheres)
    q, links = _check(robot, q, links)
    batch, n, S, dtype = q.shape[:-1], len(links), robot.n_spheres, q.dtype
    outs, s = _run(robot, q, links, spheres, interpret, config, poses=False)
    if outs and n:
        R, t = outs.pop(0).reshape(batch + (n, 3, 3)), outs.pop(0).reshape(batch + (n, 3))
    else:
        R, t = jnp.zeros(batch + (n, 3, 3), dtype), jnp.zeros(batch + (n, 3), dtype)
    return R, t, s


def _run(robot: Robot, q, links: tuple, spheres: bool, interpret, config, poses: bool):
    """Launch the kernel on checked inputs: (its frame outputs as a list, flat (B, .); empty when
    nothing was launched) and the spheres (batch + (S, 4), zeros when the robot has none; None when
    not requested)."""
    batch = q.shape[:-1]
    B = int(np.prod(batch)) if batch else 1
    n, S = len(links), robot.n_spheres
    want_s = bool(spheres) and S > 0
    empty_s = jnp.zeros(batch + (S, 4), q.dtype) if spheres else None
    if B == 0 or (n == 0 and not want_s):
        return [], empty_s
    interp = _config.resolve_interpret(interpret)
    spec = _Spec(parent=tuple(robot.parent), joint_type=tuple(robot.joint_type),
                 joint_source=tuple(robot.joint_source),
                 sphere_link=tuple(int(l) for l in np.asarray(robot.sphere_link)) if want_s else (),
                 dof=robot.dof, links=links, cfg=config or DEFAULT_FK_CONFIG,
                 interpret=interp, tweaks=interp and _INTERPRET_TWEAKS, poses=poses and n > 0)
    leaves = tuple(getattr(robot, name) for name in FK_LEAVES)
    make = _make_poses_fn if spec.poses else _make_fn
    outs = list(make(spec, _template(robot))(q.reshape(B, robot.dof), leaves))
    s = outs.pop().reshape(batch + (S, 4)) if want_s else empty_s
    return outs, s


def poses_and_spheres_reference(robot: Robot, q, links=None, spheres: bool = True):
    """Plain-jnp reference of `poses_and_spheres`: `frames_and_spheres_reference` and
    `jaxmotion.geometry.rotation.matrix_to_quat`."""
    from jaxmotion.geometry.rotation import matrix_to_quat

    R, t, s = frames_and_spheres_reference(robot, q, links, spheres)
    return jnp.concatenate([t, matrix_to_quat(R)], axis=-1), s


def poses_and_spheres(robot: Robot, q, links=None, spheres: bool = True, *, impl: str = "auto",
                      interpret: bool | None = None, config: FKKernelConfig | None = None):
    """Forward kinematics as poses: `frames_and_spheres` with each frame written by the kernel as
    a pose [x, y, z, qw, qx, qy, qz] (`matrix_to_quat`'s convention: w >= 0), so that no XLA pass
    converts rotation matrices afterwards (at 1M Franka configurations that conversion and the
    concatenation took ~2 ms next to the kernel's 1.9 ms on an H100, kernel_profile_fk_kernel_1m.md).

    Args / differentiation: as `frames_and_spheres`; the backward pass runs through the frames
    kernel (`_make_poses_fn`).

    Returns:
        poses (..., n, 7) in the base frame and spheres (..., S, 4), or None when `spheres` is False.

    Example:
        >>> from jaxmotion import load_robot
        >>> robot = load_robot("franka_panda")
        >>> P, s = poses_and_spheres(robot, robot.retract, robot.tool_links, impl="reference")
        >>> P.shape, s.shape
        ((1, 7), (61, 4))
    """
    if _config.resolve_impl(impl) == "reference":
        return poses_and_spheres_reference(robot, q, links, spheres)
    q, links = _check(robot, q, links)
    batch, n = q.shape[:-1], len(links)
    outs, s = _run(robot, q, links, spheres, interpret, config, poses=True)
    P = outs[0].reshape(batch + (n, 7)) if outs and n else jnp.zeros(batch + (n, 7), q.dtype)
    return P, s
