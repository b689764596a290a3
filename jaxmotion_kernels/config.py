"""Kernel configuration: block sizes, the kernel/reference switch, Triton compiler parameters.

Every public function in `jaxmotion_kernels` takes `impl="auto" | "kernel" | "reference"`:

- `"reference"`: the plain-jnp function (any backend; XLA fuses it).
- `"kernel"`: the Pallas kernel. On a GPU it is compiled with the Triton backend; elsewhere it
  runs in Pallas interpret mode (slow, for tests), unless `interpret` says otherwise.
- `"auto"`: the kernel where `use_kernels()` is true (a GPU backend and `JAXMOTION_KERNELS` not
  `0`), else the reference.

Block sizes live in `KernelConfig` (frozen, hashable, so it can be a static argument). Triton
needs power-of-two block dimensions; the batch is never padded in memory, the last block is masked.
"""

from __future__ import annotations

import dataclasses
import os

import jax
from jax.experimental.pallas import triton as _pltriton

IMPLS = ("auto", "kernel", "reference")


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Launch parameters of the collision kernels (defaults measured on H100 / H200, see
    bench/results/collision.md).

    Attributes:
        self_block_b: configurations per program of the pair-loop self-collision kernel.
        self_num_warps: warps per program of the self-collision kernels.
        self_auto_min_batch: with `impl="auto"`, self-collision batches smaller than this and
            larger than `self_gather_max_batch` use the reference, larger ones the pair-loop kernel:
            one program walks all P pairs serially, so a few programs cannot fill the GPU
            (measured: the pair loop loses at 384 and 1k configurations, wins at 100k).
        self_tile_max_spheres: use the dense register-tile self-collision kernel when the sphere
            count rounded up to a power of two is at most this (0 = never: the pair loop). The
            tile kernel is exact (tests) but not yet timed on a GPU, hence off by default.
        self_tile_block_b: configurations per program of the tile kernel.
        self_gather_max_batch: batches of at most this many configurations use the gather kernel
            (chunks of the pair table as gathered (pairs, configurations) tiles), for the cost, its
            gradient and `self_collision_distance`, also under `impl="auto"`; 0 = never.
            `JAXMOTION_SELF_GATHER_MAX_BATCH` sets the default config's. On an H200 it beat the
            reference and the pair loop at 384, 2048 and 16384 configurations for the cost's
            value+grad (9-12 against 14 us at 384, 20 against 63 us at 2048) and matched or beat the
            reference's distance (bench/results/self_collision.md), hence 16384.
        self_gather_pairs: pairs per chunk of the gather kernel.
        self_gather_block_b: configurations per program of the gather kernel.
        self_gather_num_warps: warps per program of the gather kernel.
        world_block: largest lane (sphere-timestep) block of the sphere-vs-world kernels.
        world_num_warps: warps per program of the sphere-vs-world kernels.
        world_min_programs: shrink the world block (down to 32 lanes) until the grid has at
            least this many programs, so small problems (one trajopt batch) still fill the GPU.
        world_skip_far: test each obstacle's bounding sphere first and skip the exact SDF for a
            whole block when no sphere of the block is near it (a uniform branch, no divergence).
        world_distance: `jaxmotion.costs.backend.world_distance` (the validity checks' clipped
            sphere-world distance, `in_collision`) runs the `world_distance` kernel under
            `impl="auto"` / `"kernel"`; False: the reference. `JAXMOTION_WORLD_DISTANCE=0` sets the
            default config's (an A/B switch for the benchmarks).
    All block sizes and warp counts are powers of two.
    """

    self_block_b: int = 128
    self_num_warps: int = 4
    self_auto_min_batch: int = 8192
    self_tile_max_spheres: int = 0
    self_tile_block_b: int = 32
    self_gather_max_batch: int = 16384
    self_gather_pairs: int = 128
    self_gather_block_b: int = 8
    self_gather_num_warps: int = 4
    world_block: int = 64
    world_num_warps: int = 1
    world_min_programs: int = 512
    world_skip_far: bool = True
    world_distance: bool = True

    def __post_init__(self):
        for name in ("self_block_b", "self_tile_block_b", "world_block", "self_num_warps",
                     "world_num_warps", "self_gather_pairs", "self_gather_block_b", "self_gather_num_warps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v & (v - 1):
                raise ValueError(f"KernelConfig.{name} must be a power of two, got {v!r}")

    def world_block_for(self, n_lanes: int) -> int:
        """The lane block for a problem of `n_lanes` sphere-timesteps."""
        block = self.world_block
        while block > 32 and -(-n_lanes // block) < self.world_min_programs:
            block //= 2
        return min(block, _next_pow2(max(n_lanes, 1)))


def _next_pow2(n: int) -> int:
    return 1 << (int(n) - 1).bit_length()


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name, "").strip()
    if not v:
        return default
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {v!r}") from None


DEFAULT_CONFIG = KernelConfig(self_gather_max_batch=_env_int("JAXMOTION_SELF_GATHER_MAX_BATCH", 16384),
                              world_distance=_env_int("JAXMOTION_WORLD_DISTANCE", 1) != 0)


def on_gpu() -> bool:
    """True when jax's default backend is a GPU (CUDA or ROCm)."""
    return jax.default_backend() in ("gpu", "cuda", "rocm")


def use_kernels() -> bool:
    """Whether `impl="auto"` picks the Pallas kernels: on a GPU, unless `JAXMOTION_KERNELS=0`."""
    if os.environ.get("JAXMOTION_KERNELS", "").strip().lower() in ("0", "false", "off", "no"):
        return False
    return on_gpu()


def resolve_impl(impl: str) -> str:
    """Map `impl` ("auto" | "kernel" | "reference") to "kernel" or "reference"."""
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        return "kernel" if use_kernels() else "reference"
    return impl


def resolve_interpret(interpret: bool | None) -> bool:
    """`None` means: interpret mode exactly when there is no GPU to compile for."""
    return (not on_gpu()) if interpret is None else bool(interpret)


def compiler_params(num_warps: int, num_stages: int | None = None):
    """Triton compiler parameters; the class is `CompilerParams` in jax >= 0.5 (0.10, 0.11) and
    `TritonCompilerParams` before. Passing it also selects the Triton backend over Mosaic GPU."""
    cls = getattr(_pltriton, "CompilerParams", None) or getattr(_pltriton, "TritonCompilerParams")
    return cls(num_warps=num_warps, num_stages=num_stages)
