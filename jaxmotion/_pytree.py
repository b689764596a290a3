"""Pytree dataclasses: the field's declared kind decides static (hashed) vs dynamic (leaf).

`static_field()` marks topology (ints, names, index tables); everything else is a leaf that can be
vmapped and differentiated. Index tables are stored as `StaticArray`, a read-only numpy array that
hashes by content once, so jit's cache lookup stays cheap.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np


class StaticArray:
    """A hashable, immutable numpy array for pytree metadata (index tables, masks of topology)."""

    __slots__ = ("array", "_hash")

    def __init__(self, array: Any):
        a = np.array(array)
        a.setflags(write=False)
        self.array = a
        self._hash = hash((a.shape, a.dtype.str, a.tobytes()))

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other: object) -> bool:
        if self is other:
            return True
        if not isinstance(other, StaticArray) or self._hash != other._hash:
            return False
        return self.array.shape == other.array.shape and bool(np.array_equal(self.array, other.array))

    def __array__(self, dtype=None, copy=None):
        return self.array if dtype is None else self.array.astype(dtype)

    def __len__(self) -> int:
        return len(self.array)

    def __getitem__(self, item):
        return self.array[item]

    @property
    def shape(self):
        return self.array.shape

    def __repr__(self) -> str:
        return f"StaticArray(shape={self.array.shape}, dtype={self.array.dtype})"


def static_field(**kwargs):
    """A dataclass field that is pytree metadata (hashed, never traced)."""
    metadata = dict(kwargs.pop("metadata", {}) or {})
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree; `static_field` fields are metadata."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls
