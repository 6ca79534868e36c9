"""Forward-mode derivatives of a batch of rollouts, with the tangents laid out as rollouts.

``value_and_jacobian(f, U, rollouts)``: f maps M parameter rows U (M, P) to M values
(and an aux), each value depending only on its own row, all of them computed as one flat batch
of rollouts (``tuning.loss.many_losses``, a population's ``indexed_rollouts``). Its Jacobian
(M, P) is P directional derivatives.

The plain way is one ``jvp`` per tangent, ``vmap``-ped: the primal is computed once and every
array of the time loop gets a leading tangent axis, (P, ..., n) with n the rollouts on a device.
For a tuning minibatch n is tiny (8 seeds over 2 devices: 4), and XLA:CPU's loops over such a
minor axis hardly vectorise: LLVM's vector loop takes 8 float32 lanes twice (AVX2, interleaved
by 2), so a loop of fewer than 16 runs scalar. Measured (benchmarks/README.md, session 18), the
default tuning step's value and gradient on 2 devices: 16 seeds took 1.7 x as long as 8, but 32
seeds only 1.36 x.

So here the rows are copied g times into one batch, copy c carrying k = ceil(P / g) of the
tangents, and the ``jvp`` is vmapped over those k only: every array of the loop is (k, ..., g n),
with g the fewest copies that give a device at least ``LANES`` rollouts. The primal is then
computed g times (the copies' rollouts are the same), which costs less than scalar loops. With
n >= ``LANES`` already, g = 1: the plain way. The values, the aux and the derivatives are those
of the plain way (same rollouts, same tangents; XLA may fuse the sums over seeds differently,
so the value can differ by an ulp).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax import simulate

# Rollouts a device should hold in the tangents' loops: two AVX2 vectors of float32 (see above).
LANES = 16


def copies_for(n_params: int, rollouts: int) -> int:
    """Copies g of a batch of ``rollouts`` rollouts that give each device at least ``LANES`` of
    them (at most one per parameter: then every copy carries one tangent)."""
    per_device = -(-rollouts // simulate.batch_device_count())
    return max(1, min(n_params, -(-LANES // max(per_device, 1))))


def value_and_jacobian(f, U: jnp.ndarray, rollouts: int):
    """(values (M,), aux of the first copy), Jacobian (M, P) of ``f(U) -> (values (M,), aux)``.

    f must accept any number of rows (it is called on g M of them: g copies of U stacked), give
    each row's value from that row alone, and return an aux whose leaves have the rows as their
    leading axis. ``rollouts``: the rollouts f(U) flies (for M rows; g copies fly g times as many)."""
    M, P = U.shape
    g = copies_for(P, rollouts)
    k = -(-P // g)
    rows = jnp.tile(U, (g, 1))  # copy c is rows c M .. c M + M - 1
    # Tangent j of copy c is the unit vector of parameter c k + j (zero past P), for each of its rows.
    units = jnp.eye(g * k, P, dtype=U.dtype).reshape(g, k, P).transpose(1, 0, 2)  # (k, g, P)
    tangents = jnp.repeat(units, M, axis=1)  # (k, g M, P)
    one = lambda t: jax.jvp(f, (rows,), (t,), has_aux=True)
    values, derivatives, aux = jax.vmap(one, out_axes=(None, 0, None))(tangents)
    # derivatives[j, c M + m] = d values[m] / d u[c k + j]
    jacobian = derivatives.reshape(k, g, M).transpose(2, 1, 0).reshape(M, g * k)[:, :P]
    return (values[:M], jax.tree_util.tree_map(lambda x: x[:M], aux)), jacobian
