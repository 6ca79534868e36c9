"""Pytree utilities: stack a list of pytrees, index a batched one, broadcast one to a batch, tie zeros to a tree,
register an options dataclass with traced fields."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def components(x) -> list:
    """The k entries of a (k, ...) array along its first axis, as k arrays of shape (...).

    The same slices as ``[x[i] for i in range(k)]`` (the compiled program is the same), in one
    ``unstack``: one operation to trace, where k NumPy-style indexings are 2k and the ``lax.split``
    with k squeezes used before was k + 1 and, under ``vmap``, often k transposes more (the
    default simulate program: 6,119 traced operations then, 4,967 now, the same optimised HLO).
    Its transpose (reverse mode) is one ``stack`` rather than k padded cotangents added up, a
    smaller program (``benchmarks/README.md``, sessions 24 and 28).
    """
    return list(jnp.unstack(jnp.asarray(x)))


def unstack(tree) -> list:
    """A pytree of (k, ...) leaves as k pytrees, entry i with the leaves ``leaf[i]`` (by
    ``components``); a 0-d leaf, common to the k entries (``Gains.delta``), is in each."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    count = next(jnp.shape(x)[0] for x in leaves if jnp.ndim(x))
    parts = [components(x) if jnp.ndim(x) else [x] * count for x in leaves]
    return [jax.tree_util.tree_unflatten(treedef, [p[i] for p in parts]) for i in range(count)]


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


def register_options(*traced: str):
    """Class decorator: a frozen options dataclass as a pytree whose fields named in ``traced``
    are its leaves and whose other fields are its static structure.

    Passed to ``jax.jit`` as an ordinary (not static) argument, such options compile once per
    structure: a change of a traced field (a number the program only computes with, such as a
    bound) reuses the compiled program, a change of any other field compiles a new one. Passed as
    a static argument they still hash and compare as the dataclass does. The leaves are rebuilt
    into an instance without ``__init__`` (they may be tracers), so validation runs only where a
    user constructs the options.
    """

    def register(cls):
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [n for n in traced if n not in names]
        if unknown:
            raise ValueError(f"{cls.__name__} has no field(s) {unknown}")
        static = tuple(n for n in names if n not in traced)

        def flatten_with_keys(options):
            return (tuple((jax.tree_util.GetAttrKey(n), getattr(options, n)) for n in traced),
                    tuple(getattr(options, n) for n in static))

        def unflatten(structure, leaves):
            options = object.__new__(cls)
            for name, value in (*zip(static, structure), *zip(traced, leaves)):
                object.__setattr__(options, name, value)
            return options

        flatten = lambda options: (tuple(getattr(options, n) for n in traced), tuple(getattr(options, n) for n in static))
        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
        return cls

    return register
