"""Pytree utilities: stack a list of pytrees, index a batched one, broadcast one to a batch, tie zeros to a tree."""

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


def tied_zero(tree):
    """A float 0 that JAX's transformations see as depending on every floating leaf of ``tree``.

    It is ``where(False, sum of the leaves' first elements, 0)``: exactly zero whatever the leaves
    hold (NaN included), and XLA removes the select and the sums. A scan whose first carry adds it
    has, under ``jvp`` or ``vmap`` of the whole loop, nonzero (batched) tangents in every carry
    component from the start, so scan's fixed point over which components carry them holds after
    one pass over the loop body instead of one pass per link of the chain from ``tree`` to the
    last component it reaches: trace time, not results (``benchmarks/README.md``).
    """
    leaves = [jnp.ravel(x)[0] for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.floating) and jnp.size(x)]
    total = sum(leaves, jnp.zeros((), jnp.result_type(float)))
    return jnp.where(False, total, 0.0)


def plus_tied_zero(tree, zero):
    """Every floating leaf of ``tree`` plus ``zero`` (``tied_zero``); other leaves as they are."""
    add = lambda x: x + zero.astype(x.dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x
    return jax.tree_util.tree_map(add, tree)
