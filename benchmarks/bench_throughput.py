"""Closed-loop RK4 throughput of ``quadjax.simulate_flat``: rollout-steps per second, hover IAIBSMC, float32.

Workload (issue 9): N rollouts of the paper's hover from the origin to (1, 0, 0) with
the IAIBSMC hover gains (Table II) under hover_d6 (``--scenario``; d6 = pulse + step + sine +
held noise on x over the base of eq. 39, eq. 45; issue 3 measured hover_d1), dt = 1e-3 s, RK4, command filter, measured K, all metrics accumulated in the scan carry, no
trajectory stored. A rollout-step is one RK4 step of one rollout. The reference, the disturbance
and by default the one gain set are common to the batch, and ``simulate_flat`` holds them once
(``simulate.Shared``); ``--gains per-rollout`` gives every rollout its own gains, as a sweep does.

Every measurement runs in a fresh worker process (so each reports its own compile time and
peak RSS, and the XLA flags of the 2-device runs can be set before JAX starts):

- ``devices=1``: one process, one XLA CPU device.
- ``devices=2``: one process with ``--xla_force_host_platform_device_count=2`` (what
  ``quadjax.use_all_cores()`` and the ``quadjax`` command give on 2 cores), the batch sharded
  over both devices (``NamedSharding`` on a 1-D mesh, as ``simulate.run`` does by itself).
- ``processes=2``: two single-device processes started together, N/2 rollouts each; the
  figure is N * steps / (the later of the two to finish).

Every worker runs with XLA:CPU's small-loop threshold as ``quadjax.use_all_cores()`` sets it
(``quadjax.devices.SMALL_LOOP_BYTES``), unless XLA_FLAGS holds backend options already
(``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024`` gives XLA's default).

Each worker times the compile (``lower().compile()``) apart from the runs, runs once more to
warm up, then reports the best of ``--repeats`` runs, as wall time and as CPU time of the
process (all its threads). The machine is shared; CPU time is the steadier figure, and
rollout-steps per CPU-second is what one fully available core would deliver. Each worker also
runs ``numpy_rollout.BatchHover`` (vectorised NumPy, float32, the same closed loop) at the
same N in the same process for a few steps, for comparison.

Memory must not grow with the horizon: the N = 10,000 worker runs at two horizons, and the
report compares their peak RSS and XLA's own memory analysis of the compiled program.

Threads: "1 thread" runs set ``PJRT_NPROC=1``, which gives XLA:CPU a one-thread pool. For this
program of a few hundred small fused loops per step, XLA's default pool of one thread per core
spends about as much CPU time handing the loops of one device between its threads as running
them; with two devices each thread has a device's loops to run. So the single-device and the
two-process runs use one thread (one extra single-device run shows XLA's default), and the
two-device runs XLA's default pool. ``--threads 1|all`` forces one setting for every run.

With ``--baseline DIR`` (another checkout of quadjax, e.g. ``git worktree add /tmp/base
c2fa7cc``, the code issue 9 was filed against) the 1-device and 2-device runs are made by both
trees in turn, ``--pairs`` times each, the same worker (this file) importing quadjax from each
tree, with the same environment; the report adds the median of the paired ratios, this tree's
rate over the baseline's. That ratio is about the code, where the rates follow the machine.

    .venv/bin/python benchmarks/bench_throughput.py                       # ~3 minutes
    .venv/bin/python benchmarks/bench_throughput.py --sizes 1000 --horizon 0.5 --no-memory-check
    .venv/bin/python benchmarks/bench_throughput.py --baseline /tmp/base --pairs 2 --no-memory-check
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DT = 1e-3


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def worker(n: int, n_steps: int, repeats: int, numpy_steps: int) -> dict:
    """Runs in a child process whose environment (XLA_FLAGS, PJRT_NPROC) the parent has set."""
    import resource

    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sys.path.insert(0, str(HERE))
    import numpy_rollout

    import quadjax as q
    from quadjax.config import gains_to_table, load_preset, load_scenario

    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    along_batch, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    batch = lambda tree: jax.tree_util.tree_map(
        lambda x: jax.device_put(jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), along_batch), tree
    )
    horizon = n_steps * DT
    gains = batch(load_preset("IAIBSMC", "hover"))
    if os.environ.get("BENCH_GAINS") == "per-rollout":  # a sweep's batch: c_i within 1 % of the preset's, one per rollout
        gains = gains._replace(c_i=gains.c_i * jax.device_put(jnp.linspace(0.99, 1.01, n)[:, None], along_batch))
    args = (
        gains,
        batch(load_scenario(os.environ.get("BENCH_SCENARIO", "hover_d6")).scenario),
        jax.device_put(jnp.arange(n), along_batch),
        jax.device_put(q.PAPER_VEHICLE, replicated),
        jax.device_put(q.PAPER_VEHICLE, replicated),
        jax.device_put(q.make_timing(dt=DT, mse=(DT, horizon), horizon=horizon), replicated),
    )
    options = q.SimulationOptions(n_steps=n_steps)
    jax.block_until_ready(args)

    start = time.perf_counter()
    compiled = q.simulate_flat.lower(*args, options=options).compile()
    compile_s = time.perf_counter() - start
    memory = compiled.memory_analysis()
    xla_bytes = None if memory is None else int(
        memory.temp_size_in_bytes + memory.argument_size_in_bytes + memory.output_size_in_bytes
    )
    if hasattr(q.simulate_flat, "arguments"):
        columns = jax.device_put(q.simulate_flat.arguments(*args)[0])  # the arguments as simulate_flat passes them
        run = lambda: jax.block_until_ready(compiled(*columns, options=options))
    else:  # a --baseline tree from before simulate_flat took its options as a traced argument
        run = lambda: jax.block_until_ready(compiled(*args))
    start = time.perf_counter()
    metrics, _ = run()
    first_s = time.perf_counter() - start
    barrier = os.environ.get("BENCH_BARRIER")
    if barrier:  # processes run together: wait until every one has compiled and warmed up
        Path(barrier, f"ready-{os.getpid()}").touch()
        while not Path(barrier, "go").exists():
            time.sleep(0.01)
    began = time.time()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        metrics, _ = run()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    ended = time.time()
    diverged = int(np.sum(np.asarray(metrics["diverged"])))

    numpy_rate = None
    if numpy_steps:
        model = numpy_rollout.BatchHover(gains_to_table(load_preset("IAIBSMC", "hover")), dtype=np.float32)
        start = time.perf_counter()
        model.run(n, numpy_steps, DT, numpy_rollout.constant_disturbance())
        numpy_rate = n * numpy_steps / (time.perf_counter() - start)

    return dict(
        n=n, steps=n_steps, devices=len(devices), compile_s=compile_s, first_s=first_s,
        wall_s=min(wall), cpu_s=min(cpu), rate_wall=n * n_steps / min(wall), rate_cpu=n * n_steps / min(cpu),
        peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, xla_bytes=xla_bytes,
        diverged=diverged, mse_x=float(np.asarray(metrics["mse_x"])[0]), numpy_rate=numpy_rate,
        pjrt_nproc=os.environ.get("PJRT_NPROC", "default"), began=began, ended=ended, total_s=sum(wall),
        quadjax=str(Path(q.__file__).resolve().parent.parent),
    )


def spawn(n, n_steps, devices, repeats, numpy_steps, threads, barrier=None, tree=None):
    """Start one worker process (importing quadjax from ``tree``, default this checkout's);
    returns the Popen (its stdout carries one JSON line)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")])
    if barrier:
        env["BENCH_BARRIER"] = str(barrier)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    from quadjax.devices import with_small_loop_threshold

    env["XLA_FLAGS"] = with_small_loop_threshold(" ".join(flags))  # as use_all_cores sets it
    if threads == "1":
        env["PJRT_NPROC"] = "1"
    else:
        env.pop("PJRT_NPROC", None)
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", str(n), str(n_steps), str(repeats), str(numpy_steps)]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def collect(process) -> dict:
    out, err = process.communicate()
    if process.returncode != 0:
        raise RuntimeError(f"worker failed ({process.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_config(label, n, n_steps, devices, processes, args, threads, tree=None) -> dict:
    threads = args.threads or threads
    label = f"{label}, {'1 thread' if threads == '1' else 'XLA threads'}" + (", baseline" if tree else "")
    if processes == 1:
        result = collect(spawn(n, n_steps, devices, args.repeats, args.numpy_steps, threads, tree=tree))
    else:
        import tempfile

        with tempfile.TemporaryDirectory() as barrier:
            procs = [spawn(n // processes, n_steps, 1, args.repeats, 0, threads, barrier) for _ in range(processes)]
            while len(list(Path(barrier).glob("ready-*"))) < processes and all(p.poll() is None for p in procs):
                time.sleep(0.05)
            Path(barrier, "go").touch()
            parts = [collect(p) for p in procs]
        # The processes start their timed runs together; the pair's rate is all the rollout-steps
        # they did over the span from the first start to the last end. CPU time adds up.
        span = max(p["ended"] for p in parts) - min(p["began"] for p in parts)
        result = dict(parts[0])
        result.update(
            n=n, rate_wall=args.repeats * n * n_steps / span, rate_cpu=n * n_steps / sum(p["cpu_s"] for p in parts),
            compile_s=max(p["compile_s"] for p in parts), peak_rss_mib=sum(p["peak_rss_mib"] for p in parts),
            diverged=sum(p["diverged"] for p in parts), numpy_rate=None,
        )
    result["label"] = label
    print(f"  {label:>26}  N={n:>6}: {result['rate_wall'] / 1e6:6.2f} M rollout-steps/s wall, "
          f"{result['rate_cpu'] / 1e6:6.2f} M per CPU-second, compile {result['compile_s']:.1f} s", flush=True)
    return result


def table(rows) -> str:
    lines = [
        "| run | N | steps | rollout-steps/s (wall) | per CPU-second | ns CPU / rollout-step | compile s | first call s | peak RSS MiB | XLA memory MiB | NumPy rollout-steps/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        numpy_rate = "" if not r.get("numpy_rate") else f"{r['numpy_rate']:.3g}"
        xla = "" if r.get("xla_bytes") is None else f"{r['xla_bytes'] / 2**20:.1f}"
        lines.append(
            f"| {r['label']} | {r['n']:,} | {r['steps']} | {r['rate_wall']:.3g} | {r['rate_cpu']:.3g} | "
            f"{1e9 / r['rate_cpu']:.0f} | {r['compile_s']:.1f} | {r['first_s']:.2f} | {r['peak_rss_mib']:.0f} | {xla} | {numpy_rate} |"
        )
    return "\n".join(lines)


def baseline_runs(sizes, n_steps, args):
    """The 1-device (one thread) and 2-device runs, each made by this tree and the baseline in
    turn (the order swapped every other time), ``args.pairs`` times: (rows, {config: ratios})."""
    configs = [("1 device", n, 1, "1") for n in sizes] + [("2 devices", n, 2, "all") for n in sizes]
    trees = (None, args.baseline.resolve())
    rows, ratios = [], {}
    for pair in range(args.pairs):
        for index, (label, n, devices, threads) in enumerate(configs):
            done = {}
            for tree in trees if (pair + index) % 2 == 0 else trees[::-1]:
                done[tree] = run_config(label, n, n_steps, devices, 1, args, threads, tree=tree)
                if Path(done[tree]["quadjax"]) != (tree or HERE.parent):  # e.g. an installed quadjax ahead of PYTHONPATH
                    raise SystemExit(f"the worker imported quadjax from {done[tree]['quadjax']}, not {tree or HERE.parent}")
                rows.append(done[tree])
            ours, theirs = done[None], done[trees[1]]
            ratios.setdefault((label, n), []).append((ours["rate_wall"] / theirs["rate_wall"], ours["rate_cpu"] / theirs["rate_cpu"]))
    return rows, ratios


def setting(args) -> str:
    """The report's sentence on the machine, the software and the workload."""
    import jax
    import numpy as np

    held = ("the reference, disturbance and one gain set held once for the batch" if args.gains == "one"
            else "gains per rollout, the reference and disturbance held once")
    return (f"Machine: {platform.platform()}, {cpu_model()}, {os.cpu_count()} CPUs; "
            f"Python {platform.python_version()}, jax {jax.__version__}, NumPy {np.__version__}. "
            f"Workload: hover IAIBSMC, {args.scenario}, RK4, dt = 1e-3 s, float32, all metrics, {held}.")


def report_baseline(rows, ratios, args):
    import numpy as np

    lines = [
        f"# Throughput against {args.baseline}, {datetime.date.today()}",
        "",
        f"{setting(args)} This tree: {HERE.parent}; baseline: {args.baseline}. Load average at the end: {os.getloadavg()[0]:.2f}.",
        "",
        table(rows),
        "",
        "| run | N | this / baseline, wall rate (median of pairs) | per CPU-second | pairs |",
        "|---|---:|---:|---:|---:|",
    ]
    for (label, n), values in ratios.items():
        wall, cpu = np.median(np.asarray(values), axis=0)
        lines.append(f"| {label} | {n:,} | {wall:.2f} | {cpu:.2f} | {len(values)} |")
    text = "\n".join(lines)
    print("\n" + text)
    if args.out:
        Path(args.out).write_text(text + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="1000,10000", help="comma-separated N")
    parser.add_argument("--scenario", default="hover_d6", help="scenario of configs/scenarios (default hover_d6)")
    parser.add_argument("--gains", choices=("one", "per-rollout"), default="one",
                        help="one gain set for every rollout, held once as a study's chunk holds it (default), or "
                             "one per rollout as in a sweep (the preset's with c_i spread by 1 %%)")
    parser.add_argument("--horizon", type=float, default=1.0, help="simulated seconds per rollout (dt = 1e-3 s)")
    parser.add_argument("--long-horizon", type=float, default=4.0, help="second horizon of the memory check, s")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per worker (best is reported)")
    parser.add_argument("--numpy-steps", type=int, default=50, help="RK4 steps of the NumPy comparison (0: skip)")
    parser.add_argument("--threads", choices=("1", "all"), default=None,
                        help="force the XLA:CPU pool of every run: PJRT_NPROC=1, or XLA's default (default: per run, see the docstring)")
    parser.add_argument("--no-devices", action="store_true", help="skip the 2-device and 2-process runs")
    parser.add_argument("--no-memory-check", action="store_true")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another quadjax checkout: its 1- and 2-device runs alternate with this tree's")
    parser.add_argument("--pairs", type=int, default=2, help="alternations of the two trees with --baseline")
    parser.add_argument("--out", help="also write the markdown report here")
    parser.add_argument("--worker", nargs=4, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(*args.worker)))
        return

    os.environ["BENCH_SCENARIO"] = args.scenario  # the workers inherit it
    os.environ["BENCH_GAINS"] = args.gains
    sizes = [int(s) for s in args.sizes.split(",")]
    n_steps = int(round(args.horizon / DT))
    print(f"hover IAIBSMC, {args.scenario}, float32, dt = 1e-3 s, {n_steps} RK4 steps", flush=True)
    if args.baseline:
        report_baseline(*baseline_runs(sizes, n_steps, args), args)
        return
    rows = []
    for n in sizes:
        rows.append(run_config("1 device", n, n_steps, 1, 1, args, "1"))
    if args.threads is None:
        rows.append(run_config("1 device", max(sizes), n_steps, 1, 1, args, "all"))
    if not args.no_devices:
        for n in sizes:
            rows.append(run_config("2 devices", n, n_steps, 2, 1, args, "all"))
        for n in sizes:
            rows.append(run_config("2 processes", n, n_steps, 1, 2, args, "1"))
    memory = []
    if not args.no_memory_check:
        n = max(sizes)
        long_steps = int(round(args.long_horizon / DT))
        for steps in (n_steps, long_steps):
            r = collect(spawn(n, steps, 1, 1, 0, args.threads or "1"))
            memory.append(r)
            print(f"  memory: N={n} {steps} steps: peak RSS {r['peak_rss_mib']:.0f} MiB, XLA {r['xla_bytes'] / 2**20:.1f} MiB", flush=True)

    report = [
        f"# Throughput, {datetime.date.today()}",
        "",
        f"{setting(args)} Load average at the end: {os.getloadavg()[0]:.2f} (the machine is shared: wall figures vary).",
        "",
        table(rows),
    ]
    if memory:
        a, b = memory
        grows = b["peak_rss_mib"] - a["peak_rss_mib"]
        report += [
            "",
            f"Memory vs horizon, N = {a['n']:,}: {a['steps']} steps: peak RSS {a['peak_rss_mib']:.0f} MiB, XLA "
            f"{a['xla_bytes'] / 2**20:.2f} MiB; {b['steps']} steps: peak RSS {b['peak_rss_mib']:.0f} MiB, XLA "
            f"{b['xla_bytes'] / 2**20:.2f} MiB (difference {grows:+.0f} MiB RSS, "
            f"{(b['xla_bytes'] - a['xla_bytes']) / 2**20:+.2f} MiB XLA).",
        ]
    text = "\n".join(report)
    print("\n" + text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    bad = [r for r in rows if r["diverged"]]
    if bad:
        raise SystemExit(f"{len(bad)} runs had diverged rollouts")


if __name__ == "__main__":
    main()
