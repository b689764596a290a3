"""Give new native threads (XLA's CPU executor and thread pools) large stacks.

The CPU backend runs whole planning programs (nested while loops over large fused bodies) on its
worker threads; with glibc's default 8 MiB thread stacks we saw nondeterministic segfaults there.
`pthread_setattr_default_np` raises the default for threads created afterwards, so this runs when
jaxmotion is imported, before jax starts its backend. Linux/glibc only; elsewhere a no-op.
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
