"""Self-collision: the largest penetration over a static table of sphere pairs, value and gradient
in one pass (Pallas, Triton backend), with a plain-jnp reference and a `custom_vjp`.

The function, per configuration (spheres `(S, 4)` = centre xyz + radius in one frame):

    pen_p  = (r_i + b_i) + (r_j + b_j) - ||c_i - c_j||          for each pair p = (i, j)
    cost   = max(0, max_p pen_p)

`b` is the per-sphere self-collision buffer. Its gradient is that of the maximising pair p* =
(i, j): with u = (c_i - c_j) / ||c_i - c_j||, d cost/d c_i = -u, d cost/d c_j = +u, d cost/d r_i =
d cost/d r_j = d cost/d b_i = d cost/d b_j = 1, and zero everywhere when cost = 0 (the same as
cuRobo's `self_collision_distance_kernel`). Exact ties pick one maximising pair. Coincident
centres give u = 0 (no NaN). Pairs with a disabled sphere (r <= 0, cuRobo's convention for unused
slots) are skipped, as in `jaxmotion.costs.collision.self_collision_cost`, which is the reference.

Kernel layout: spheres are moved batch-last, `(4, S, B)` with the buffer already added to the
radius and disabled spheres' radii set to -FAR_DISTANCE (one fused XLA transpose; inside a larger
jit it fuses into the producer, e.g. forward kinematics), so every load is a coalesced
`(BLOCK_B,)` row. One program handles `BLOCK_B` configurations. Three kernels compute the same
thing:

- pair loop (batches above `KernelConfig.self_gather_max_batch`): a `fori_loop` over the pair
  table, reading `(i, j)` as scalars and loading both spheres per pair; the running maximum, its
  pair and its unnormalised direction stay in registers. Measured on H100/H200
  (bench/results/collision.md): ~10 ns per configuration at batch 100k (value), but a few programs
  per small batch leave the GPU idle, so `impl="auto"` runs it only from
  `KernelConfig.self_auto_min_batch` configurations (the reference between the two thresholds,
  an empty range with the defaults).
- dense tile (`KernelConfig.self_tile_max_spheres`): all spheres of the block in registers as
  `(S_pad, BLOCK_B)` tiles, a loop over spheres i compares row i against every row at once under
  the static allowed-pair mask. ~S * S_pad evaluations instead of P but 4 loads per sphere instead
  of 8 per pair. (Unrolling the pair table at trace time was tried too: Triton took minutes to
  compile 694 unrolled pairs.)

- gather (`KernelConfig.self_gather_max_batch`, the default up to 16384 configurations): a few
  configurations per program and the pair table in static chunks, each chunk one (pairs,
  configurations) tile of spheres gathered by pair index (`_self_collision_gather_kernel`). On an
  H200 it beat the jnp reference from 384 configurations up (bench/results/self_collision.md). It
  also writes the signed distance (`self_collision_distance`, for validity checks).

The gradient leaves the kernel in factored form -- the pair `(i, j)` and the unit vector `u` per
configuration, i.e. the whole Jacobian, since it is nonzero on two spheres only -- and the VJP
expands it against the cotangent in one fused elementwise op, so no dense `(B, S, 4)` gradient is
written twice.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxmotion._pytree import StaticArray
from jaxmotion.costs import collision as _costs
from jaxmotion.world.world import FAR_DISTANCE
from jaxmotion_kernels import config as _config


# ----------------------------------------------------------------------------------- reference


def self_collision_reference(spheres: jax.Array, pairs, buffer: jax.Array) -> jax.Array:
    """Plain-jnp self-collision cost, `jaxmotion.costs.collision.self_collision_cost`:
    `max(0, max_p (r_i+b_i + r_j+b_j - ||c_i - c_j||))` over pairs of enabled spheres (r > 0).

    Args:
        spheres: (..., S, 4) centres xyz and radii, all in one frame.
        pairs: (P, 2) static integer table of sphere index pairs (numpy / StaticArray).
        buffer: (S,) per-sphere buffer added to the radius.

    Returns:
        (...,) largest penetration, >= 0. Differentiable in `spheres` and `buffer`; NaN-free.
    """
    return _costs.self_collision_cost(spheres, _check_pairs(pairs, jnp.shape(spheres)[-2]), buffer)


def self_collision_distance_reference(spheres: jax.Array, pairs, buffer: jax.Array) -> jax.Array:
    """Plain-jnp self-collision distance, `jaxmotion.costs.collision.self_collision_distance`: the
    smallest |c_i - c_j| - (r_i + b_i) - (r_j + b_j) over pairs of enabled spheres, FAR_DISTANCE with
    none. spheres (..., S, 4), pairs (P, 2) static, buffer (S,) -> (...,)."""
    return _costs.self_collision_distance(spheres, _check_pairs(pairs, jnp.shape(spheres)[-2]), buffer)


# -------------------------------------------------------------------------------------- kernel


def _lane_load(ref, c, s, b0, block, mask):
    # `jnp.int32(c)`: a static Python int index trips the interpret-mode discharge of masked loads.
    return pltriton.load(ref.at[jnp.int32(c), s, pl.ds(b0, block)], mask=mask, other=0.0)


def _self_collision_kernel(sph_ref, pairs_ref, cost_ref, *grad_refs, n_pairs: int, batch: int,
                           block_b: int):
    """One program: `block_b` configurations, all pairs. `sph_ref` is (4, S, B) with r + buffer."""
    b0 = pl.program_id(0) * block_b
    lanes = b0 + jnp.arange(block_b)
    mask = lanes < batch
    dtype = sph_ref.dtype
    with_grad = bool(grad_refs)

    def pen_of(p):
        i = pairs_ref[p, 0]
        j = pairs_ref[p, 1]
        dx = _lane_load(sph_ref, 0, i, b0, block_b, mask) - _lane_load(sph_ref, 0, j, b0, block_b, mask)
        dy = _lane_load(sph_ref, 1, i, b0, block_b, mask) - _lane_load(sph_ref, 1, j, b0, block_b, mask)
        dz = _lane_load(sph_ref, 2, i, b0, block_b, mask) - _lane_load(sph_ref, 2, j, b0, block_b, mask)
        rr = _lane_load(sph_ref, 3, i, b0, block_b, mask) + _lane_load(sph_ref, 3, j, b0, block_b, mask)
        dist = jnp.sqrt(dx * dx + dy * dy + dz * dz)
        return i, j, dx, dy, dz, dist, rr - dist

    zeros = jnp.zeros((block_b,), dtype)
    if not with_grad:
        def body(p, best):
            return jnp.maximum(best, pen_of(p)[-1])

        best = lax.fori_loop(0, n_pairs, body, zeros)
        pltriton.store(cost_ref.at[pl.ds(b0, block_b)], best, mask=mask)
        return

    def body(p, carry):
        best, bi, bj, ux, uy, uz, ud = carry
        i, j, dx, dy, dz, dist, pen = pen_of(p)
        better = pen > best  # strict: ties keep the earlier pair, zero penetration selects none
        return (jnp.where(better, pen, best), jnp.where(better, i, bi), jnp.where(better, j, bj),
                jnp.where(better, dx, ux), jnp.where(better, dy, uy), jnp.where(better, dz, uz),
                jnp.where(better, dist, ud))

    none = jnp.full((block_b,), -1, jnp.int32)
    best, bi, bj, ux, uy, uz, ud = lax.fori_loop(
        0, n_pairs, body, (zeros, none, none, zeros, zeros, zeros, zeros))
    pltriton.store(cost_ref.at[pl.ds(b0, block_b)], best, mask=mask)
    _store_grad(grad_refs, b0, block_b, mask, bi, bj, ux, uy, uz, ud, dtype)


def _store_grad(grad_refs, b0, block_b, mask, bi, bj, ux, uy, uz, ud, dtype):
    pair_ref, dir_ref = grad_refs
    inv = jnp.where(ud > 0, 1.0 / jnp.where(ud > 0, ud, 1.0), 0.0).astype(dtype)
    pltriton.store(pair_ref.at[jnp.int32(0), pl.ds(b0, block_b)], bi, mask=mask)
    pltriton.store(pair_ref.at[jnp.int32(1), pl.ds(b0, block_b)], bj, mask=mask)
    pltriton.store(dir_ref.at[jnp.int32(0), pl.ds(b0, block_b)], ux * inv, mask=mask)
    pltriton.store(dir_ref.at[jnp.int32(1), pl.ds(b0, block_b)], uy * inv, mask=mask)
    pltriton.store(dir_ref.at[jnp.int32(2), pl.ds(b0, block_b)], uz * inv, mask=mask)


def _self_collision_tile_kernel(sph_ref, allow_ref, cost_ref, *grad_refs, n_spheres: int,
                                s_pad: int, batch: int, block_b: int):
    """Dense variant: the program's spheres stay in registers as (s_pad, block_b) tiles; a loop
    over spheres i compares row i with every row j at once, masked by row i of the static
    allowed-pair matrix. ~S * s_pad pair evaluations instead of P, but 4 (block_b,) loads per
    sphere instead of 8 per pair: arithmetic is cheap, the pair loop's loads were not."""
    b0 = pl.program_id(0) * block_b
    cmask = (b0 + jnp.arange(block_b)) < batch
    rows = jnp.arange(s_pad)
    m2 = (rows < n_spheres)[:, None] & cmask[None, :]
    dtype = sph_ref.dtype
    X, Y, Z, R = (pltriton.load(sph_ref.at[jnp.int32(c), pl.ds(0, s_pad), pl.ds(b0, block_b)],
                                mask=m2, other=0.0) for c in range(4))

    def body(i, carry):
        best, bi = carry
        xi, yi, zi, ri = (_lane_load(sph_ref, c, i, b0, block_b, cmask) for c in range(4))
        allow = allow_ref[i, pl.ds(0, s_pad)] != 0
        dx, dy, dz = X - xi[None, :], Y - yi[None, :], Z - zi[None, :]
        pen = R + ri[None, :] - jnp.sqrt(dx * dx + dy * dy + dz * dz)
        better = allow[:, None] & (pen > best)  # strict: zero penetration selects nothing
        return jnp.where(better, pen, best), jnp.where(better, i, bi)

    best, bi = lax.fori_loop(0, n_spheres, body, (jnp.zeros((s_pad, block_b), dtype),
                                                  jnp.full((s_pad, block_b), -1, jnp.int32)))
    val = jnp.max(best, axis=0)
    pltriton.store(cost_ref.at[pl.ds(b0, block_b)], val, mask=cmask)
    if not grad_refs:
        return
    hit = val > 0
    row_b = jnp.broadcast_to(rows[:, None], (s_pad, block_b))
    bj = jnp.min(jnp.where(best == val[None, :], row_b, s_pad), axis=0)  # first maximising row
    at_j = row_b == bj[None, :]
    bi_sel = jnp.sum(jnp.where(at_j, bi, 0), axis=0)
    at_i = row_b == bi_sel[None, :]
    ux, uy, uz = (jnp.sum(jnp.where(at_i, A, 0.0), axis=0) - jnp.sum(jnp.where(at_j, A, 0.0), axis=0)
                  for A in (X, Y, Z))
    ud = jnp.sqrt(ux * ux + uy * uy + uz * uz)
    none = jnp.full((block_b,), -1, jnp.int32)
    _store_grad(grad_refs, b0, block_b, cmask, jnp.where(hit, bi_sel, none), jnp.where(hit, bj, none),
                ux, uy, uz, ud, dtype)


def _batch_last(spheres, buffer, disabled: float):
    """spheres (B, S, 4), buffer (S,) -> the kernels' (4, S, B) input: centres and r + buffer, with
    `disabled` as the radius of spheres with r <= 0 (one fused XLA transpose)."""
    r = spheres[..., 3]
    rb = jnp.where(r > 0, r + buffer, disabled)
    return jnp.transpose(jnp.concatenate([spheres[..., :3], rb[..., None]], axis=-1), (2, 1, 0))


def _self_collision_gather_kernel(sph_ref, pi_ref, pj_ref, val_ref, *grad_refs, n_chunks: int, pc: int,
                                  block_b: int, distance: bool):
    """Gather variant, for small batches: one program takes `block_b` configurations and the pair
    table in `n_chunks` static chunks of `pc` pairs; each chunk is one (pc, block_b) tile whose
    spheres are gathered by pair index, so every pair of the chunk is evaluated at once (the pair
    loop walks them one at a time, and a trajopt-sized batch has too few programs to hide that).
    `sph_ref` is (4, S + 1, B_pad) with r + buffer, disabled spheres and the padding sphere S at
    -2 FAR_DISTANCE; padded pairs are (S, S). Writes the cost max(0, max pen) (`distance`: the
    signed distance min(-max pen, FAR_DISTANCE)) and, with `grad_refs`, the first maximising pair
    and its unit direction."""
    b0 = pl.program_id(0) * block_b
    cols = pl.ds(b0, block_b)
    rows = jnp.arange(pc, dtype=jnp.int32)[:, None]
    best = bk = None
    for c in range(n_chunks):
        ii = pi_ref[pl.ds(c * pc, pc)]
        jj = pj_ref[pl.ds(c * pc, pc)]
        dx, dy, dz, rr = (sph_ref[k, ii, cols] + (sph_ref[k, jj, cols] if k == 3 else -sph_ref[k, jj, cols])
                          for k in range(4))
        pen = rr - jnp.sqrt(dx * dx + dy * dy + dz * dz)
        if best is None:
            best, bk = pen, jnp.broadcast_to(rows, (pc, block_b))
        else:  # strict: ties keep the earlier chunk's pair
            better = pen > best
            best, bk = jnp.where(better, pen, best), jnp.where(better, rows + c * pc, bk)
    val = jnp.max(best, axis=0)  # (block_b,)
    if distance:
        val_ref[cols] = jnp.minimum(-val, FAR_DISTANCE).astype(val_ref.dtype)
        return
    val_ref[cols] = jnp.maximum(val, 0.0).astype(val_ref.dtype)
    if not grad_refs:
        return
    k = jnp.min(jnp.where(best == val[None, :], bk, n_chunks * pc), axis=0)  # the first maximising pair
    gi, gj = pi_ref[k], pj_ref[k]
    lanes = b0 + jnp.arange(block_b, dtype=jnp.int32)
    ux, uy, uz = (sph_ref[c, gi, lanes] - sph_ref[c, gj, lanes] for c in range(3))
    ud = jnp.sqrt(ux * ux + uy * uy + uz * uz)
    hit = val > 0
    none = jnp.full((block_b,), -1, jnp.int32)
    _store_grad(grad_refs, b0, block_b, lanes >= 0, jnp.where(hit, gi, none), jnp.where(hit, gj, none),
                ux, uy, uz, ud, sph_ref.dtype)


def _gather_launch(spheres, buffer, pairs_np, mode: str, cfg: _config.KernelConfig, interpret: bool):
    """spheres (B, S, 4) -> mode "cost": cost (B,); "grad": cost, pair (2, B) int32, u (3, B);
    "distance": signed distance (B,)."""
    B, S, _ = spheres.shape
    dtype = spheres.dtype
    # a small batch is padded to one whole block (the tile shapes timed on the GPU), not shrunk
    block_b = cfg.self_gather_block_b
    pc = min(cfg.self_gather_pairs, pl.next_power_of_2(pairs_np.shape[0]))
    n_chunks = -(-pairs_np.shape[0] // pc)
    b_pad = -(-B // block_b) * block_b
    # padded configurations and the padding sphere S have r = 0: disabled, like r <= 0 spheres
    # (4, S+1, B_pad); disabled spheres at -2 FAR_DISTANCE, so that a disabled pair's -pen exceeds FAR_DISTANCE
    sph_t = _batch_last(jnp.pad(spheres, ((0, b_pad - B), (0, 1), (0, 0))),
                        jnp.concatenate([buffer.astype(dtype), jnp.zeros((1,), dtype)]), -2.0 * FAR_DISTANCE)
    padded = np.full((n_chunks * pc, 2), S, np.int32)
    padded[: pairs_np.shape[0]] = pairs_np
    out_shape = [jax.ShapeDtypeStruct((b_pad,), dtype)]
    if mode == "grad":
        out_shape += [jax.ShapeDtypeStruct((2, b_pad), jnp.int32), jax.ShapeDtypeStruct((3, b_pad), dtype)]
    outs = pl.pallas_call(
        functools.partial(_self_collision_gather_kernel, n_chunks=n_chunks, pc=pc, block_b=block_b,
                          distance=mode == "distance"),
        out_shape=out_shape, grid=(b_pad // block_b,), interpret=interpret,
        compiler_params=_config.compiler_params(num_warps=cfg.self_gather_num_warps),
        name="jaxmotion_self_collision_gather",
    )(sph_t, jnp.asarray(padded[:, 0]), jnp.asarray(padded[:, 1]))
    outs = [o[..., :B] for o in outs]
    return outs if mode == "grad" else outs[0]


def _launch(spheres, buffer, pairs_np, with_grad: bool, cfg: _config.KernelConfig, interpret: bool):
    """spheres (B, S, 4) -> cost (B,) [, pair (2, B) int32, u (3, B)]."""
    B, S, _ = spheres.shape
    if B <= cfg.self_gather_max_batch:
        return _gather_launch(spheres, buffer, pairs_np, "grad" if with_grad else "cost", cfg, interpret)
    dtype = spheres.dtype
    sph_t = _batch_last(spheres, buffer.astype(dtype), -FAR_DISTANCE)  # (4, S, B); disabled: never penetrates
    s_pad = pl.next_power_of_2(S)
    tile = s_pad <= cfg.self_tile_max_spheres
    block_b = min(cfg.self_tile_block_b if tile else cfg.self_block_b, pl.next_power_of_2(max(B, 1)))
    out_shape = [jax.ShapeDtypeStruct((B,), dtype)]
    if with_grad:
        out_shape += [jax.ShapeDtypeStruct((2, B), jnp.int32), jax.ShapeDtypeStruct((3, B), dtype)]
    if tile:
        allow = np.zeros((S, s_pad), np.int32)
        allow[pairs_np[:, 0], pairs_np[:, 1]] = 1
        allow[pairs_np[:, 1], pairs_np[:, 0]] = 1
        allow = np.triu(allow, 1)  # each pair once, at row min(i, j)
        kernel = functools.partial(_self_collision_tile_kernel, n_spheres=S, s_pad=s_pad, batch=B,
                                   block_b=block_b)
        args = (sph_t, jnp.asarray(allow))
    else:
        kernel = functools.partial(_self_collision_kernel, n_pairs=int(pairs_np.shape[0]), batch=B,
                                   block_b=block_b)
        args = (sph_t, jnp.asarray(pairs_np, jnp.int32))
    outs = pl.pallas_call(
        kernel, out_shape=out_shape, grid=(pl.cdiv(B, block_b),), interpret=interpret,
        compiler_params=_config.compiler_params(num_warps=min(cfg.self_num_warps,
                                                              max(1, block_b // 32))),
        name="jaxmotion_self_collision",
    )(*args)
    return outs if with_grad else outs[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _self_collision_kernel_fn(spheres, buffer, pairs_key, cfg, interpret):
    return _launch(spheres, buffer, pairs_key.array, False, cfg, interpret)


def _fwd(spheres, buffer, pairs_key, cfg, interpret):
    cost, pair, u = _launch(spheres, buffer, pairs_key.array, True, cfg, interpret)
    return cost, (pair, u)


def _bwd(pairs_key, cfg, interpret, res, g):
    pair, u = res
    return _costs.pair_gradient(pair, jnp.swapaxes(u, 0, 1), g, pairs_key.n_spheres)


_self_collision_kernel_fn.defvjp(_fwd, _bwd)


# ----------------------------------------------------------------------------------- public API


def _check_pairs(pairs, n_spheres: int) -> np.ndarray:
    try:
        arr = np.asarray(pairs)
    except Exception as e:  # a traced array
        raise TypeError("pairs must be a static (P, 2) integer table (numpy or StaticArray), "
                        "not a traced array") from e
    if arr.size == 0:
        return np.zeros((0, 2), np.int32)
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"pairs must be a (P, 2) integer table, got shape {arr.shape} {arr.dtype}")
    if arr.min() < 0 or arr.max() >= n_spheres:
        raise ValueError(f"pairs index spheres outside [0, {n_spheres})")
    return arr.astype(np.int32)


def _checked(spheres, pairs, buffer):
    """The public functions' arguments, checked: spheres (..., S, 4) floating (integers as float32),
    buffer (S,) in the spheres' dtype, pairs as a (P, 2) int32 numpy table."""
    spheres = jnp.asarray(spheres)
    if spheres.ndim < 2 or spheres.shape[-1] != 4:
        raise ValueError(f"spheres must be (..., S, 4), got {spheres.shape}")
    if not jnp.issubdtype(spheres.dtype, jnp.floating):
        spheres = spheres.astype(jnp.float32)
    S = spheres.shape[-2]
    buffer = jnp.asarray(buffer)
    if buffer.shape != (S,):
        raise ValueError(f"buffer must be ({S},), got {buffer.shape}")
    return spheres, buffer.astype(spheres.dtype), _check_pairs(pairs, S)


def self_collision(spheres: jax.Array, pairs, buffer: jax.Array, *, impl: str = "auto",
                   interpret: bool | None = None,
                   config: _config.KernelConfig | None = None) -> jax.Array:
    """Self-collision cost per configuration: largest pair penetration, >= 0.

    Args:
        spheres: (..., S, 4) sphere centres xyz and radii (metres), one frame per configuration.
        pairs: (P, 2) static integer table of sphere pairs to check (e.g. Robot.self_collision_pairs).
        buffer: (S,) per-sphere self-collision buffer added to the radius.
        impl: "auto" (on a GPU, see `config.use_kernels`: the gather kernel for batches up to
            `config.self_gather_max_batch`, the pair-loop kernel from `config.self_auto_min_batch`,
            the reference between), "kernel" or "reference".
        interpret: Pallas interpret mode; None = only when not on a GPU.
        config: block sizes (`KernelConfig`).

    Returns:
        (...,) cost; differentiable in `spheres` and `buffer` (a custom VJP on the kernel path).

    Example:
        >>> import numpy as np, jax.numpy as jnp
        >>> s = jnp.array([[0., 0, 0, .1], [.15, 0, 0, .1]])
        >>> round(float(self_collision(s, np.array([[0, 1]]), jnp.zeros(2), impl="reference")), 6)
        0.05
    """
    spheres, buffer, pairs_np = _checked(spheres, pairs, buffer)
    S = spheres.shape[-2]
    cfg = config or _config.DEFAULT_CONFIG
    batch = spheres.shape[:-2]
    n = int(np.prod(batch))
    use = _config.resolve_impl(impl)
    if use == "reference" or (impl == "auto" and cfg.self_auto_min_batch > n > cfg.self_gather_max_batch):
        return self_collision_reference(spheres, pairs_np, buffer)
    if pairs_np.shape[0] == 0 or n == 0:
        return jnp.zeros(batch, spheres.dtype)
    flat = spheres.reshape((-1, S, 4))
    cost = _self_collision_kernel_fn(flat, buffer, _costs.PairTable(StaticArray(pairs_np), S), cfg,
                                     _config.resolve_interpret(interpret))
    return cost.reshape(batch)


def self_collision_distance(spheres: jax.Array, pairs, buffer: jax.Array, *, impl: str = "auto",
                            interpret: bool | None = None,
                            config: _config.KernelConfig | None = None) -> jax.Array:
    """Smallest signed surface distance over the sphere pairs, as
    `jaxmotion.costs.collision.self_collision_distance` (the reference): min over pairs of enabled
    spheres of |c_i - c_j| - (r_i + b_i) - (r_j + b_j), FAR_DISTANCE with none. For validity checks
    (no gradient).

    Args:
        spheres: (..., S, 4); pairs: (P, 2) static table; buffer: (S,).
        impl: "auto" (the gather kernel on a GPU for batches up to `config.self_gather_max_batch`,
            else the reference), "kernel" (the gather kernel) or "reference".
    Returns:
        (...,) distances.
    """
    spheres, buffer, pairs_np = _checked(spheres, pairs, buffer)
    S = spheres.shape[-2]
    cfg = config or _config.DEFAULT_CONFIG
    batch = spheres.shape[:-2]
    n = int(np.prod(batch))
    if _config.resolve_impl(impl) == "reference" or (impl == "auto" and n > cfg.self_gather_max_batch):
        return self_collision_distance_reference(spheres, pairs_np, buffer)
    if pairs_np.shape[0] == 0 or n == 0:
        return jnp.full(batch, FAR_DISTANCE, spheres.dtype)
    d = _gather_launch(spheres.reshape((-1, S, 4)), buffer, pairs_np, "distance", cfg,
                       _config.resolve_interpret(interpret))
    return d.reshape(batch)
