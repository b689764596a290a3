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
    """Launch parameters of the collision kernels.

    Attributes:
        self_block_b: configurations per program of the self-collision kernel (power of two).
        self_num_warps: warps per program of the self-collision kernel.
        self_unroll_max_pairs: unroll the pair loop at trace time (static indices, spheres kept in
            registers per group pair) for tables of at most this many pairs; larger tables walk
            the table with a `fori_loop` (one compiled loop body, more loads).
        self_group: spheres per register group of the unrolled self-collision kernel.
        world_block: spheres per program of the (swept) sphere-vs-world kernels (power of two).
        world_num_warps: warps per program of the sphere-vs-world kernels.
        world_skip_far: test each obstacle's bounding sphere first and skip the exact SDF for a
            whole block when no sphere of the block is near it (a uniform branch, no divergence).
    """

    self_block_b: int = 128
    self_num_warps: int = 4
    self_unroll_max_pairs: int = 4096
    self_group: int = 16
    world_block: int = 128
    world_num_warps: int = 4
    world_skip_far: bool = True

    def __post_init__(self):
        for name in ("self_block_b", "world_block"):
            v = getattr(self, name)
            if v < 1 or v & (v - 1):
                raise ValueError(f"KernelConfig.{name} must be a power of two, got {v}")
        for name in ("self_num_warps", "world_num_warps"):
            v = getattr(self, name)
            if v < 1 or v & (v - 1):
                raise ValueError(f"KernelConfig.{name} must be a power of two, got {v}")


DEFAULT_CONFIG = KernelConfig()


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
