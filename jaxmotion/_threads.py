"""Give XLA's CPU compiler and executor large stacks.

Compiling and running whole planning programs (nested while loops over large fused bodies) on the
CPU recurses deeply; with the default 8 MiB stacks we saw segfaults, in the main thread (compile)
and in worker threads (execution). At import, before jax starts its backend: raise the soft stack
limit to the hard one (the main thread's stack may then grow on demand) and, through
`pthread_setattr_default_np`, the default stack of threads created afterwards. Linux only;
elsewhere a no-op.
"""

from __future__ import annotations

import ctypes
import os
import sys

_STACK_BYTES = int(os.environ.get("JAXMOTION_THREAD_STACK_MB", "512")) << 20


def grow_default_thread_stack(size: int = _STACK_BYTES) -> bool:
    if not sys.platform.startswith("linux") or size <= 0:
        return False
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_STACK)
        if soft != resource.RLIM_INFINITY and (hard == resource.RLIM_INFINITY or hard > soft):
            resource.setrlimit(resource.RLIMIT_STACK, (hard, hard))
    except (ImportError, ValueError, OSError):
        pass
    try:
        libc = ctypes.CDLL(None)
        attr = ctypes.create_string_buffer(128)  # >= sizeof(pthread_attr_t) (56 on x86-64)
        if libc.pthread_attr_init(attr) != 0:
            return False
        ok = libc.pthread_attr_setstacksize(attr, ctypes.c_size_t(size)) == 0
        ok = ok and libc.pthread_setattr_default_np(attr) == 0
        libc.pthread_attr_destroy(attr)
        return bool(ok)
    except (OSError, AttributeError):
        return False


# XLA's CPU backend hands some dots / elementwise fusions to YNNPACK (slinky); in this session that
# path segfaulted (in `slinky::internal::can_fuse`) while running the planning programs. Plain XLA
# codegen is used instead. XLA:CPU's MLIR fusion emitters spend most of the compile time of our
# large unrolled programs: without them a collision-free IK program compiled in 27 CPU-s instead of
# 43 (mean of two runs each, 2-core CPU) and ran as fast. CPU-only flags: no effect on the GPU backend.
_CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_use_xnnpack=false")
# jaxlib 0.11 no longer knows the flag (XLA aborts on an unknown flag), so only older ones get it
_OLD_JAXLIB_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def _jaxlib_before_0_11() -> bool:
    from importlib import metadata

    try:
        major, minor = (int(v) for v in metadata.version("jaxlib").split(".")[:2])
    except Exception:
        return False
    return (major, minor) < (0, 11)


def avoid_cpu_library_fusions() -> None:
    """Add the flags to XLA_FLAGS unless the user set them (read when jax starts its backends)."""
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = _CPU_FLAGS + (_OLD_JAXLIB_FLAGS if _jaxlib_before_0_11() else ())
    extra = [f for f in wanted if f.split("=")[0] not in flags]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags] + extra).strip()
