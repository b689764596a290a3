"""Host-side argument shaping: numpy for concrete arguments, jnp under a caller's trace.

A single query shaped with eager jnp ops pays one dispatch per reshape, mask and slice before its
one compiled program runs; concrete arguments are shaped in numpy instead, and traced ones (inside a
user's `jit` / `vmap`) keep jnp, where the same steps become part of the user's program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(*trees) -> bool:
    """Whether any leaf of the pytrees is a jax Tracer."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def array_module(*trees):
    """jnp when any leaf of the pytrees is traced, else numpy."""
    return jnp if is_traced(*trees) else np


_DEVICE_LEAVES: dict = {}


def device_leaves(tree, dtype=None):
    """`tree` with its Python-float leaves as device scalars, made once per distinct tree (a small
    cache): a Python float passed to a jitted function is copied to the device on every call, one
    host-to-device copy each, before the program can start (the geometric planner's config has 9
    such leaves; kernel_profile_graph_8165.md found 11 host-to-device copies per query). With
    `dtype` None the scalars are weakly typed, like the Python floats that a jitted function
    receives, so the program and its compile are the ones those floats gave; otherwise they have
    that dtype. Trees with other leaves, and any call inside a caller's trace, get `tree` back
    unchanged."""
    from jax._src import core

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    clean = getattr(core, "trace_state_clean", lambda: False)()
    if not clean or not leaves or not all(type(x) is float for x in leaves):
        return tree
    key = (treedef, tuple(leaves), bool(jax.config.jax_enable_x64), dtype)
    if key not in _DEVICE_LEAVES:
        if len(_DEVICE_LEAVES) >= 64:  # distinct configs are few; bound it anyway
            _DEVICE_LEAVES.clear()
        _DEVICE_LEAVES[key] = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, dtype) for x in leaves])
    return _DEVICE_LEAVES[key]
