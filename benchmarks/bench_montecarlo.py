"""Monte Carlo throughput: the default study's trials through the batch engine, one controller.

Workload: ``configs/studies/hover_d6_distribution.toml`` (uncertain vehicle, randomised d2/d4,
light Dryden wind, sensor noise and a 2-step delay; ideal rotors with the true k_t, k_d) for one
controller, ``--trials`` trials of ``--horizon`` seconds at dt = 1 ms, through ``run_job`` exactly as
``quadjax montecarlo`` runs it (chunks from the memory budget, the decimated error signal for the
envelope). The first chunk compiles; the figure of merit is rollout-steps per second over a second,
compiled run of the same job, and the time 10,000 trials of 40 s would take at that rate.

    .venv/bin/python benchmarks/bench_montecarlo.py --trials 2000 --horizon 40
    .venv/bin/python benchmarks/bench_montecarlo.py --trials 256 --horizon 2 --no-effects
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from quadjax import montecarlo as mc  # noqa: E402
from quadjax import use_all_cores  # noqa: E402
from quadjax.config import load_toml  # noqa: E402
from quadjax.engine import run_job  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=2000)
    parser.add_argument("--horizon", type=float, default=40.0)
    parser.add_argument("--controller", default="IAIBSMC")
    parser.add_argument("--budget-mb", type=float, default=None, help="memory budget (chunk size); default the config's")
    parser.add_argument("--no-effects", action="store_true", help="drop wind, sensors and the rotor chain (the paper's model)")
    parser.add_argument("--no-envelope", action="store_true", help="keep no error signal (no trajectory in the scan)")
    args = parser.parse_args()
    use_all_cores()  # as the quadjax command does: one device per core (XLA_FLAGS or JAX_NUM_CPU_DEVICES override)

    table = load_toml(REPO / "configs" / "studies" / "hover_d6_distribution.toml")
    table.update(controller={"preset": [args.controller]}, integration={"horizon": args.horizon})
    table["sampling"] = {**table.get("sampling", {}), "trials": args.trials}
    if args.horizon < 40.0:
        h = args.horizon
        table["metrics"] = {"mse_window": [h / 2, h], "max_error_window": [h / 2, h], "step_window": [0.0, h], "steady_state_window": [h / 2, h]}
    if args.no_effects:
        for key in ("wind", "sensors", "actuators"):
            table.pop(key, None)
        table["uncertainty"] = {k: v for k, v in table["uncertainty"].items() if k not in ("thrust_coefficient", "drag_coefficient")}
    if args.no_envelope:
        table["plots"] = {**table.get("plots", {}), "envelope_points": 0}
    if args.budget_mb:
        table["memory"] = {"budget_mb": args.budget_mb}
    study = mc.parse_study(table)
    job = mc.build_job(study)
    steps = study.n_rollouts * study.n_steps
    print(f"{study.n_rollouts} trials x {study.n_steps} steps; effects {study.effect_options}; save_every {study.save_every}; "
          f"JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r}, {os.cpu_count()} CPUs, {len(jax.devices())} device(s)")
    times = []
    for run in range(2):
        folder = Path(tempfile.mkdtemp(prefix="bench_mc_"))
        start = time.perf_counter()
        run_job(job, folder / "out", memory_budget_mb=study.memory_budget_mb, progress=False)
        times.append(time.perf_counter() - start)
        shutil.rmtree(folder, ignore_errors=True)
        print(f"run {run}: {times[-1]:.1f} s ({'with compilation' if run == 0 else 'compiled'}): {steps / times[-1] / 1e6:.2f} M rollout-steps/s")
    rate = steps / times[-1]
    full = 10_000 * 40_000 / rate
    print(f"compile about {times[0] - times[1]:.1f} s; 10,000 trials x 40 s per controller at this rate: {full:.0f} s "
          f"(the issue's target, 60 s, needs {10_000 * 40_000 / 60 / 1e6:.1f} M rollout-steps/s)")


if __name__ == "__main__":
    main()
