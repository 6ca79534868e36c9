"""What the plant-side effects cost per step, against the nominal step, measured side by side.

All variants are compiled in one process first; then their runs alternate (the order reversed
every other round), and the report gives each one's fastest run and the median of its paired
ratios to the nominal program, and the ratio of the fastest runs. On a shared, drifting machine
two processes running the same program differ by 5-13 %; runs a second apart in one process do
not (benchmarks/README.md, session 16). Brief slowdowns still hit single runs: over six runs in
one hour of a slow phase the study's effects read 1.53-1.93 as the median paired ratio and
1.56-1.85 as the ratio of the fastest runs (session 29), so both are reported; only many runs
settle a few %.

XLA:CPU runs the one device with a one-thread pool (``PJRT_NPROC=1``, unless it is set): each
device of a study or sweep has one core (``quadjax.use_all_cores``), and with XLA's default pool
of one thread per core the step spends as much CPU time handing its small loops between the two
threads as running them (the nominal step 870 us of CPU at N = 1,024 against 507 with one thread,
session 29; ``bench_throughput.py`` does the same).

Workload: hover_d6 with IAIBSMC's hover gains, ``simulate_rollouts`` at dt = 1 ms on one device,
N rollouts of ``--steps`` steps, the reference and the gains held once as the study holds them
(``simulate.Shared``; the variants named ``*_per_rollout`` give them per rollout). Effects (the default study's
kinds, fixed values):
    sensors   noise of std 0.01 on all 12 channels, drawn every step, no delay
    delay     the same with a 2-step delay
    all       light wind (Dryden, drag 0.3 N s/m), the rotor chain, sensors with the 2-step delay

    .venv/bin/python benchmarks/effects_step.py --n 1024 --steps 2000 --pairs 15
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PJRT_NPROC", "1")  # before JAX starts: see the docstring

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import quadjax as q  # noqa: E402
from quadjax import effects as fx  # noqa: E402
from quadjax import simulate  # noqa: E402
from quadjax.config import load_preset, load_scenario  # noqa: E402
from quadjax.tree import broadcast  # noqa: E402

VARIANTS = {
    "nominal": fx.EffectOptions(),
    "sensors": fx.EffectOptions(sensors=True),
    "delay": fx.EffectOptions(sensors=True, max_delay=2),
    "all": fx.EffectOptions(wind=True, rotors=True, sensors=True, max_delay=2),
}
# The same programs with the reference and the gains given per rollout instead of held once
# (``simulate.Shared``, as the study holds them): what sharing them saves.
VARIANTS.update({f"{name}_per_rollout": options for name, options in list(VARIANTS.items())})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--pairs", type=int, default=15)
    parser.add_argument("--variants", default="nominal,sensors,delay,all,nominal_per_rollout,all_per_rollout")
    args = parser.parse_args()
    names = args.variants.split(",")
    n, steps = args.n, args.steps
    batch = lambda tree: broadcast(tree, n)
    one_gain_set, one_scenario = load_preset("IAIBSMC", "hover"), load_scenario("hover_d6").scenario
    gains, scenario = batch(one_gain_set), batch(one_scenario)
    # The study's one reference and a chunk's one gain set held once, as montecarlo.run holds them;
    # its disturbances are drawn per trial, so they stay per rollout.
    shared = (simulate.Shared(one_gain_set), scenario._replace(reference=simulate.Shared(one_scenario.reference)))
    vehicle = batch(q.PAPER_VEHICLE)
    timing = q.make_timing(dt=1e-3, mse=(0.0, steps * 1e-3), horizon=steps * 1e-3)
    values = fx.no_effects()._replace(
        wind_mean=jnp.array([1.0, 0.5, 0.0]), wind_sigma=jnp.array([0.5, 0.5, 0.3]), wind_time=jnp.array([2.0, 2.0, 1.0]),
        drag=jnp.asarray(0.3), sensor_std=jnp.full(12, 0.01), delay=jnp.asarray(2, jnp.int32))
    programs = {}
    for name in names:
        options = q.SimulationOptions(n_steps=steps, effects=VARIANTS[name])
        effects = values if VARIANTS[name].max_delay else values._replace(delay=jnp.asarray(0, jnp.int32))
        call = (gains, scenario, jnp.arange(n), vehicle, vehicle, timing, options) + ((batch(effects),) if VARIANTS[name].active else ())
        if not name.endswith("_per_rollout"):
            call = shared + call[2:]
        start = time.perf_counter()
        compiled = simulate.simulate_rollouts.lower(*call).compile()
        columns = simulate.as_columns(call)
        jax.block_until_ready(compiled(*columns))
        programs[name] = (compiled, columns)
        print(f"{name}: compiled and run once in {time.perf_counter() - start:.1f} s", flush=True)
    seconds = {name: [] for name in names}
    for round_ in range(args.pairs):
        for name in names if round_ % 2 == 0 else names[::-1]:
            compiled, columns = programs[name]
            start = time.process_time()
            jax.block_until_ready(compiled(*columns))
            seconds[name].append(time.process_time() - start)
    base = np.asarray(seconds[names[0]])
    print(f"\nN = {n}, {steps} steps, {args.pairs} alternating rounds; CPU us per step; jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs, {len(jax.devices())} device(s), PJRT_NPROC={os.environ['PJRT_NPROC']}")
    print(f"| program | fastest us/step | median paired ratio to {names[0]} | ratio of the fastest runs |\n|---|---:|---:|---:|")
    for name in names:
        ratio = np.median(np.asarray(seconds[name]) / base)
        print(f"| {name} | {min(seconds[name]) / steps * 1e6:.1f} | {ratio:.3f} | {min(seconds[name]) / base.min():.3f} |")


if __name__ == "__main__":
    main()
