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


def tied_to(tree, source):
    """``tree`` with a zero added to every floating leaf that JAX's transformations see as
    depending on every floating leaf of ``source`` (other leaves as they are).

    The zero is ``where(False, sum of the source leaves' first elements, 0)``: exactly +0 whatever
    ``source`` holds (NaN included; a -0 leaf becomes +0), and XLA removes the select and the
    sums. A scan whose first carry is tied to its parameters has, under ``jvp`` or ``vmap`` of the
    whole loop, nonzero (batched) tangents in every carry component from the start, so scan's
    fixed point over which components carry them holds after one pass over the loop body instead
    of one pass per link of the chain from the parameters to the last component they reach:
    trace time, not results (``benchmarks/README.md``).
    """
    floating = lambda x: jnp.issubdtype(jnp.result_type(x), jnp.floating)
    firsts = [jnp.ravel(x)[0] for x in jax.tree_util.tree_leaves(source) if floating(x) and jnp.size(x)]
    zero = jnp.where(False, sum(firsts, jnp.zeros((), jnp.result_type(float))), 0.0)
    return jax.tree_util.tree_map(lambda x: x + zero.astype(x.dtype) if floating(x) else x, tree)
