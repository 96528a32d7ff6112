"""Run-stacked trees as a checkpoint stores them.

PRNG keys travel in the metadata as lists of ints; zero-size leaves (orbax
refuses to write them) are stored as one-element placeholders; every leaf
gets a CRC32 (orbax does not checksum data), verified on load.
"""
from __future__ import annotations

import math
import zlib
from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np


def keys_to_list(keys) -> list:
    """Run keys [R] (raw uint32 or typed) as nested lists of ints."""
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        keys = jax.random.key_data(keys)
    return np.asarray(keys).tolist()


def keys_from_list(data) -> jax.Array:
    """Raw uint32 PRNG keys from :func:`keys_to_list`'s output."""
    return jnp.asarray(np.asarray(data, np.uint32))


def storable(tree):
    """``tree`` with every zero-size leaf (e.g. MJX's empty ``act`` for a model
    without actuator state) replaced by a one-element placeholder: orbax
    refuses to write zero-size arrays. :func:`restored` undoes it."""
    return jax.tree_util.tree_map(lambda a: np.zeros((1,), a.dtype) if a.size == 0 else a, tree)


def restored(tree, abstract):
    """Undo :func:`storable`: zero-size leaves of ``abstract`` get their own (empty) shape back."""
    return jax.tree_util.tree_map(
        lambda a, s: np.zeros(s.shape, s.dtype) if math.prod(s.shape) == 0 else a, tree, abstract)


def leaf_checksums(tree) -> Dict[str, int]:
    """CRC32 of every leaf's bytes (with its dtype and shape), keyed by its tree path."""
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        a = np.ascontiguousarray(np.asarray(x))
        head = f"{a.dtype.str}{a.shape}".encode()
        out[jax.tree_util.keystr(path)] = zlib.crc32(a.reshape(-1).view(np.uint8), zlib.crc32(head))
    return out
