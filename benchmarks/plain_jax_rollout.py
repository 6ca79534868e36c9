"""The closed loop of ``numpy_rollout.BatchHover`` written plainly in jax.numpy: a yardstick for issue 9.

The same model (paper eqs. 4, 18, 20, 29, 33-38; measured K, command filter, RK4 over the
augmented state, hover_d1's constant disturbance, IAIBSMC hover gains), the state laid out (40, N),
four RK4 stages written out in one ``lax.scan`` over the steps, accumulating only the MSE: no
noise, no other metrics, no divergence test, XLA's own sin, cos and arcsin. It shows what XLA:CPU
makes of a straightforward JAX program of this closed loop, against which ``quadjax.simulate_flat``
(with all that and hover_d6's noise) can be timed side by side. Prints one JSON line: CPU-ns per
rollout-step (best of 3 runs, one XLA thread unless PJRT_NPROC is set), the first call's seconds,
and rollout 0's MSE of x, y, z beside ``BatchHover``'s in float32 (they agree to float32 rounding).

    XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1048576 \
        .venv/bin/python benchmarks/plain_jax_rollout.py 10000 1000     # N, steps
"""
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PJRT_NPROC", "1")  # before JAX starts: one thread, as a device of quadjax's runs has
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import numpy_rollout as nr  # noqa: E402
from quadjax.config import gains_to_table, load_preset  # noqa: E402

dtype = jnp.float32
# The gains, set point, filter and plant constants as BatchHover derives them, in float32.
REFERENCE = nr.BatchHover(gains_to_table(load_preset("IAIBSMC", "hover")), dtype=np.float32)
G, inv_delta, target = REFERENCE.G, REFERENCE.inv_delta, REFERENCE.target
wn2, two_zeta_wn, a, b_inv = REFERENCE.wn2, REFERENCE.two_zeta_wn, REFERENCE.a, REFERENCE.b_inv
D = jnp.asarray(nr.constant_disturbance()(0.0), dtype).reshape(6, 1)  # hover_d1, held constant


def law(rows, z, zdot, e_i, e_next, d_hat, accel_ref):
    s = G["c_i"][rows] * z + zdot + G["lambda_i"][rows] * e_i
    sat = jnp.clip(s * inv_delta, -1.0, 1.0)
    acc = (accel_ref - G["one_plus_lambda"][rows] * z - G["c_i"][rows] * zdot - G["lambda_next"][rows] * e_next
           - G["epsilon"][rows] * sat - G["k_total"][rows] * s - d_hat)
    return s, sat, acc


def control(X):
    q, qd = X[0:6], X[6:12]
    zp = q[:3] - target
    sp, satp, ap = law(slice(0, 3), zp, qd[:3], X[12:15], X[18:21], X[24:27], 0.0)
    tilt = jnp.cos(q[3]) * jnp.cos(q[4])
    U1 = nr.MASS * (nr.GRAVITY - ap[2]) / tilt
    ux, uy = nr.MASS * ap[0] / U1, nr.MASS * ap[1] / U1
    phi_d = jnp.arcsin(jnp.clip(uy, -1.0, 1.0))  # u_x, u_y (33, 34) inverted through eq. (3) at the hover's yaw reference 0
    theta_d = jnp.arcsin(jnp.clip(-ux / jnp.cos(phi_d), -1.0, 1.0))
    commanded = jnp.stack([phi_d, theta_d])
    f_ang, f_rate = X[36:38], X[38:40]
    f_acc = wn2 * (commanded - f_ang) - two_zeta_wn * f_rate
    za = q[3:] - jnp.concatenate([f_ang, jnp.zeros_like(q[5:6])])
    zda = qd[3:] - jnp.concatenate([f_rate, jnp.zeros_like(q[5:6])])
    acc_ref = jnp.concatenate([f_acc, jnp.zeros_like(q[5:6])])
    sa, sata, aa = law(slice(3, 6), za, zda, X[15:18], X[21:24], X[27:30], acc_ref)
    w = qd[3:]
    U2 = (aa[0] - a[0] * w[1] * w[2]) * b_inv[0]
    U3 = (aa[1] - a[1] * w[0] * w[2]) * b_inv[1]
    U4 = (aa[2] - a[2] * w[0] * w[1]) * b_inv[2]
    return (U1, U2, U3, U4), jnp.concatenate([zp, za]), jnp.concatenate([sp, sa]), jnp.concatenate([satp, sata]), commanded, f_acc


def derivative(X, D, s0):
    (U1, U2, U3, U4), z, s, sat, _, f_acc = control(X)
    q, qd = X[0:6], X[6:12]
    phi, theta, psi = q[3], q[4], q[5]
    cphi, sphi, cth, sth, cpsi, spsi = jnp.cos(phi), jnp.sin(phi), jnp.cos(theta), jnp.sin(theta), jnp.cos(psi), jnp.sin(psi)
    thrust = U1 / nr.MASS
    acc = jnp.stack([-(cphi * sth * cpsi + sphi * spsi) * thrust + D[0], -(cphi * sth * spsi - sphi * cpsi) * thrust + D[1],
                     nr.GRAVITY - cphi * cth * thrust + D[2], a[0] * qd[4] * qd[5] + nr.INPUT_GAIN[0] * U2 + D[3],
                     a[1] * qd[3] * qd[5] + nr.INPUT_GAIN[1] * U3 + D[4], a[2] * qd[3] * qd[4] + nr.INPUT_GAIN[2] * U4 + D[5]])
    K = s - s0 + X[30:36]
    dj = z + G["lambda_next"] * X[18:24] + G["epsilon"] * sat + G["k_total"] * s
    dd = G["gamma"] * (s + G["beta"] * K)
    return jnp.concatenate([qd, acc, z, s, dd, dj, X[38:40], f_acc])


def run(X0, s0, n_steps, h):
    def step(carry, _):
        X, sq = carry
        k1 = derivative(X, D, s0)
        k2 = derivative(X + (0.5 * h) * k1, D, s0)
        k3 = derivative(X + (0.5 * h) * k2, D, s0)
        k4 = derivative(X + h * k3, D, s0)
        X = X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return (X, sq + (X[0:3] - target) ** 2), None
    (X, sq), _ = jax.lax.scan(step, (X0, jnp.zeros((3, X0.shape[1]), dtype)), None, length=n_steps)
    return X, sq / n_steps


def initial(n):
    X = jnp.zeros((40, n), dtype)
    X = X.at[36:38].set(control(X)[4])
    return X, control(X)[2]


def main():
    n, steps = int(sys.argv[1]), int(sys.argv[2])
    X0, s0 = initial(n)
    f = jax.jit(run, static_argnums=(2,))
    h = jnp.asarray(1e-3, dtype)
    start = time.perf_counter()
    out = jax.block_until_ready(f(X0, s0, steps, h))
    first = time.perf_counter() - start
    cpu = []
    for _ in range(3):
        start = time.process_time()
        out = jax.block_until_ready(f(X0, s0, steps, h))
        cpu.append(time.process_time() - start)
    reference = REFERENCE.run(4, steps, 1e-3, nr.constant_disturbance())[1][:, 0]
    print(json.dumps(dict(n=n, steps=steps, cpu_ns_per_rollout_step=min(cpu) / (n * steps) * 1e9, first_call_s=first,
                          mse=np.asarray(out[1])[:, 0].tolist(), numpy_mse=reference.tolist())))


if __name__ == "__main__":
    main()
