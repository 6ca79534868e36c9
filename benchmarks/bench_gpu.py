"""Closed-loop RK4 throughput on a GPU, and the GPU's metrics against the CPU's.

Workload: the one of ``bench_throughput.py`` with the issue's disturbance (hover from the origin
to (1, 0, 0), IAIBSMC hover gains, ``hover_d6``: pulse, step, sine and held noise on x), dt = 1e-3
s, RK4, all metrics in the carry, no trajectory, float32. The rollouts differ: epsilon is scaled
by a factor in [0.5, 1.5] across the batch and every rollout has its own noise seed.

For each N (default 1e4, 1e5, 1e6): compile (``lower().compile()``, timed apart), one warm-up
run, then the best of ``--repeats`` runs; rollout-steps/s = N * steps / run time. Then the first
``--check`` rollouts (default 1,024) are run again on the CPU backend of the same process and
their metrics compared with the GPU's:

- every metric to rtol ``--rtol`` (default 1e-3) plus an absolute floor of 1e-6 in its unit;
- the time metrics (rise and settling time, divergence time) are sample times on the dt grid,
  so a float32 rounding difference can move one threshold crossing by one sample: they must
  agree to within one dt;
- ``diverged`` exactly.

Why 1e-3: the GPU and the CPU evaluate the same float32 arithmetic with different fusion and
contraction (FMA) choices, so each step differs by float32 rounding (~1e-7 relative) and the
differences accumulate over the horizon through a stable closed loop; on CPU, differently
compiled versions of the same loop differed by at most 1.3e-5 relative in the batch metrics
(benchmarks/README.md). 1e-3 leaves a margin while still catching any real difference in the
model (a wrong term moves the metrics by far more).

Install and run on the GPU machine (it needs no network once installed)::

    pip install -e ".[cuda]"
    python benchmarks/bench_gpu.py                         # N = 1e4, 1e5, 1e6; 1 s horizon
    python benchmarks/bench_gpu.py --sizes 10000 --steps 200 --out /tmp/gpu.md

It also runs without a GPU (JAX's default backend then is the CPU, and the comparison is CPU
against CPU), which is how it was checked here: ``--sizes 64 --steps 50 --check 64``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as q
from quadjax.config import load_preset, load_scenario

DT = 1e-3
TIME_METRICS = ("rise_time", "settling_time", "divergence_time")


def inputs(n: int, steps: int):
    batch = lambda tree: jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)
    gains = batch(load_preset("IAIBSMC", "hover"))
    gains = gains._replace(epsilon=gains.epsilon * jnp.linspace(0.5, 1.5, n, dtype=jnp.float32)[:, None])
    horizon = steps * DT
    timing = q.make_timing(dt=DT, mse=(DT, horizon), horizon=horizon)
    return (gains, batch(load_scenario("hover_d6").scenario), jnp.arange(n), q.PAPER_VEHICLE, q.PAPER_VEHICLE, timing)


def measure(n: int, steps: int, repeats: int):
    args = jax.device_put(inputs(n, steps), jax.devices()[0])
    options = q.SimulationOptions(n_steps=steps)
    start = time.perf_counter()
    compiled = q.simulate_flat.lower(*args, options=options).compile()
    compile_s = time.perf_counter() - start
    columns = jax.device_put(q.simulate_flat.arguments(*args)[0])  # the arguments as simulate_flat passes them
    run = lambda: jax.block_until_ready(compiled(*columns, options=options))
    run()
    best = min(_timed(run) for _ in range(repeats))
    metrics, _ = run()
    return dict(n=n, steps=steps, compile_s=compile_s, run_s=best, rate=n * steps / best,
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0), metrics


def _timed(f) -> float:
    start = time.perf_counter()
    f()
    return time.perf_counter() - start


def compare(gpu: dict, n: int, steps: int, check: int, rtol: float) -> dict:
    """The first ``check`` rollouts on the CPU backend against the same rollouts' ``gpu`` metrics."""
    cpu_device = jax.devices("cpu")[0]
    full = inputs(n, steps)
    first = jax.tree_util.tree_map(lambda x: x[:check] if jnp.ndim(x) and jnp.shape(x)[0] == n else x, full[:3])
    args = jax.device_put((*first, *full[3:]), cpu_device)
    with jax.default_device(cpu_device):
        cpu, _ = q.simulate_flat(*args, q.SimulationOptions(n_steps=steps))
    worst, failures = {}, []
    for name in cpu:
        a, b = np.asarray(cpu[name]), np.asarray(gpu[name])[:check]
        if name == "diverged":
            ok = np.array_equal(a, b)
            worst[name] = int(np.sum(a != b))
        elif name in TIME_METRICS:
            gap = np.abs(a - b)
            ok = bool(np.all(gap <= DT * 1.001))
            worst[name] = float(np.max(gap))
        else:
            gap = np.abs(a.astype(np.float64) - b.astype(np.float64))
            ok = bool(np.all(gap <= rtol * np.abs(a) + 1e-6))
            worst[name] = float(np.max(gap / np.maximum(np.abs(a), 1e-30)))
        if not ok:
            failures.append(name)
    return dict(checked=check, worst=worst, failures=failures)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated N")
    parser.add_argument("--steps", type=int, default=1000, help="RK4 steps per rollout (dt = 1e-3 s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--check", type=int, default=1024, help="rollouts compared against the CPU (0: none)")
    parser.add_argument("--rtol", type=float, default=1e-3, help="relative tolerance of the CPU comparison")
    parser.add_argument("--out", help="also write the markdown report here")
    args = parser.parse_args(argv)

    device = jax.devices()[0]
    print(f"jax {jax.__version__}, default backend {jax.default_backend()}: {device.device_kind} ({len(jax.devices())} device(s))",
          flush=True)
    rows, checks = [], []
    for n in (int(s) for s in args.sizes.split(",")):
        row, metrics = measure(n, args.steps, args.repeats)
        rows.append(row)
        print(f"  N={n:>8}: {row['rate']:.3g} rollout-steps/s, compile {row['compile_s']:.1f} s, run {row['run_s']:.3f} s", flush=True)
        if args.check:
            result = compare(metrics, n, args.steps, min(args.check, n), args.rtol)
            checks.append(dict(n=n, **result))
            print(f"    vs CPU ({result['checked']} rollouts): {'OK' if not result['failures'] else 'FAILED ' + ', '.join(result['failures'])}; "
                  f"worst {json.dumps({k: float(f'{v:.3g}') for k, v in result['worst'].items()})}", flush=True)

    lines = [
        f"# GPU throughput, {datetime.date.today()}",
        "",
        f"Device: {device.device_kind} ({jax.default_backend()}, {len(jax.devices())} device(s)); host {platform.processor() or platform.machine()}; "
        f"jax {jax.__version__}. Workload: hover IAIBSMC, hover_d6, RK4, dt = 1e-3 s, {args.steps} steps, float32.",
        "",
        "| N | rollout-steps/s | compile s | run s | peak RSS MiB | metrics vs CPU |",
        "|---:|---:|---:|---:|---:|---|",
    ]
    for row in rows:
        check = next((c for c in checks if c["n"] == row["n"]), None)
        verdict = "" if check is None else (f"equal within rtol {args.rtol:g} ({check['checked']} rollouts)" if not check["failures"]
                                            else "DIFFER: " + ", ".join(check["failures"]))
        lines.append(f"| {row['n']:,} | {row['rate']:.3g} | {row['compile_s']:.1f} | {row['run_s']:.3f} | {row['peak_rss_mib']:.0f} | {verdict} |")
    text = "\n".join(lines)
    print("\n" + text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if any(c["failures"] for c in checks):
        sys.exit(1)


if __name__ == "__main__":
    main()
