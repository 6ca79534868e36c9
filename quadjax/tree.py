"""Pytree utilities: stack a list of pytrees, index a batched one, broadcast one to a batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def stack(trees):
    """Stack pytrees of identical structure along a new leading axis (jax arrays)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *trees)


def stack_numpy(trees):
    """``stack`` with NumPy arrays (host memory; nothing is placed on a device)."""
    return jax.tree_util.tree_map(lambda *leaves: np.stack([np.asarray(v) for v in leaves]), *trees)


def index(tree, i):
    """Leaf-wise ``x[i]`` of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def add_axis(tree):
    """Every leaf with a new leading axis of size 1 (a batch of one)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)


def broadcast(tree, n: int):
    """Every leaf repeated ``n`` times along a new leading axis: a batch of ``n`` copies (Python
    numbers become floats; arrays keep their dtype)."""
    as_array = lambda x: jnp.asarray(x, dtype=float) if isinstance(x, (int, float)) else jnp.asarray(x)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(as_array(x), (n,) + jnp.shape(x)), tree)


def to_numpy(tree):
    """Every leaf as a NumPy array (copied to the host)."""
    return jax.tree_util.tree_map(np.asarray, tree)
