"""Fixed-step explicit integrators over pytrees (one step each); the time scan is ``quadjax.rollout.scan``."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from quadjax.tree import components, tied_to

# The classical Runge-Kutta tableau: node c_i (also the a_{i,i-1} that scales the previous
# stage) and weight 6 b_i of stages 1-4.
_RK4_NODES = (0.0, 0.5, 0.5, 1.0)
_RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)
# Leaves per packed array: XLA:CPU computes the leaves of a stack of at most 8 inside the loop
# that writes it (a longer one it copies from separately computed arrays).
_GROUP = 8


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def packing(y):
    """(pack, unpack) between the pytree y and a tuple of arrays that stack its leaves.

    Leaves of the same shape and dtype are stacked, in order, at most ``_GROUP`` to an array,
    along a new leading axis: a batch of N rollouts split into scalar components packs to a
    few (8, N) arrays, each leaf a contiguous row, and a batch sharded over devices stays
    sharded along its own axis. ``unpack(pack(y))`` is ``y``.
    """
    leaves, treedef = jax.tree_util.tree_flatten(y)
    kinds = {}
    for i, x in enumerate(leaves):
        kinds.setdefault((jnp.shape(x), jnp.result_type(x)), []).append(i)
    groups = [idx[a : a + _GROUP] for idx in kinds.values() for a in range(0, len(idx), _GROUP)]

    def pack(tree):
        parts = jax.tree_util.tree_leaves(tree)
        return tuple(jnp.stack([parts[i] for i in group]) for group in groups)

    def unpack(packed):
        parts = [None] * len(leaves)
        for group, array in zip(groups, packed):
            for i, row in zip(group, components(array)):
                parts[i] = row
        return jax.tree_util.tree_unflatten(treedef, parts)

    return pack, unpack


class Integrator(NamedTuple):
    """A fixed-step integrator whose scratch buffers cross steps with the time loop's carry.

    workspace(vector_field, t, y): the buffers a step works in (zeros; None if it needs none).
    step(vector_field, t, y, dt, workspace) -> (y after dt, aux at (t, y), the workspace to hand
    the next step). The workspace's values are never read, only its buffers reused: a time loop
    that carries it saves XLA writing fresh zeros into new buffers at every step (14 copies a
    step for RK4 in the nominal program: 0.93-0.96 x its time in three of four paired runs,
    benchmarks/README.md, session 22).
    """

    workspace: Callable
    step: Callable


def rk4_workspace(vector_field: Callable, t, y):
    """Zeros shaped as RK4's stage loop carries its increment (packed as ``packing`` packs y)
    and the vector field's aux (``rk4_step_in``)."""
    pack, unpack = packing(y)
    y0 = pack(y)
    zero = tied_to(jax.tree_util.tree_map(jnp.zeros_like, y0), y0)  # see tree.tied_to
    aux_shapes = jax.eval_shape(lambda packed: vector_field(t, unpack(packed))[1], y0)
    no_aux = tied_to(jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), aux_shapes), y0)
    return zero, no_aux


def rk4_step_in(vector_field: Callable, t, y, dt, workspace):
    """One classical Runge-Kutta step of y' = f(t, y) in the buffers of ``workspace``
    (``rk4_workspace``; its values are not read): (y after dt, aux, the workspace).

    vector_field(t, y) returns (dy/dt, aux); the aux of the first stage (at t, y) is returned
    with the new state, so outputs computed at the start of the step cost nothing extra.

    The same arithmetic in the same order as the four stages written out, arranged for XLA
    (see benchmarks/README.md): the four stages run as a ``lax.scan`` over the tableau
    (k_i = f(t + c_i dt, y + c_i dt k_{i-1}), increment = 6 b_1 k_1 at stage 1, then
    increment += 6 b_i k_i; stage 1 reads y itself, since 0 * dt * 0 adds nothing), which makes
    each stage's input a stored loop value, so XLA cannot inline one stage's whole expression
    into every fused loop of the next, and traces and compiles the vector field once, not once
    per stage (a third less compilation for the rollouts' gradients); the state, the slopes and
    the increment are packed (``packing``) into a few arrays of at most 8 leaves, which XLA:CPU
    writes in one fused loop each. The first stage's aux rides in the loop's carry, replaced
    only at stage 1 (c_1 = 0): as the scan's output it would be stacked over the four stages by
    a separate in-place update per leaf and stage, 44 small loops a step, 4 % of the nominal
    step (benchmarks/README.md, session 20). Stage 1 writes both the increment and the aux, so
    the buffers they start in may hold anything (the previous step's).
    """
    pack, unpack = packing(y)
    y0 = pack(y)
    dtype = jnp.result_type(dt, float)

    def stage(carry, following):
        # The stage's node and weight arrive in the carry, not as the scan's input: XLA reads a
        # carried scalar as a plain invariant of each fused loop, whereas indexing the tableau
        # inside the loops keeps LLVM from vectorising them. The carry holds the stage's input
        # state itself, so each fused loop of the vector field reads one stored row per state
        # component instead of recomputing y + c dt k from two.
        y_stage, increment, node, weight, first_aux = carry
        next_node, next_weight = following
        slope, aux = vector_field(t + node * dt, unpack(y_stage))
        k = pack(slope)
        first = node == 0
        increment = jax.tree_util.tree_map(lambda s, ki: jnp.where(first, weight * ki, s + weight * ki), increment, k)
        first_aux = jax.tree_util.tree_map(lambda new, kept: jnp.where(first, new, kept), aux, first_aux)
        return (_axpy(next_node * dt, k, y0), increment, next_node, next_weight, first_aux), None

    nodes, weights = jnp.asarray(_RK4_NODES, dtype), jnp.asarray(_RK4_WEIGHTS, dtype)
    following = (jnp.append(nodes[1:], 0.0), jnp.append(weights[1:], 0.0))
    increment, no_aux = workspace
    (_, increment, _, _, aux), _ = jax.lax.scan(stage, (y0, increment, nodes[0], weights[0], no_aux), following)
    return unpack(_axpy(dt / 6.0, increment, y0)), aux, (increment, aux)


def rk4_step(vector_field: Callable, t, y, dt):
    """One classical Runge-Kutta step of y' = f(t, y): (y after dt, aux at (t, y)); ``rk4_step_in``
    in a fresh workspace."""
    return rk4_step_in(vector_field, t, y, dt, rk4_workspace(vector_field, t, y))[:2]


def euler_step(vector_field: Callable, t, y, dt):
    """One explicit Euler step, same signature as ``rk4_step`` (for comparisons and tests)."""
    k1, aux = vector_field(t, y)
    return _axpy(dt, k1, y), aux


def euler_step_in(vector_field: Callable, t, y, dt, workspace):
    """``euler_step`` with ``rk4_step_in``'s signature (Euler needs no workspace: None)."""
    return (*euler_step(vector_field, t, y, dt), None)


INTEGRATORS = {
    "rk4": Integrator(rk4_workspace, rk4_step_in),
    "euler": Integrator(lambda vector_field, t, y: None, euler_step_in),
}
