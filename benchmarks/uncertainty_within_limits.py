"""Which of the default study's random inputs make tuned gains diverge within the rotor and tilt limits.

The robust job (configs/tuning/iaibsmc_hover_d6_robust.toml) with the default job's limits
added back (rotor speeds within [0, 2711] rad/s, commanded tilt within 60 deg, the actuator
penalty on) and its initial gains replaced by GAINS (e.g. the default job's tuned_gains.toml),
evaluated on the first ``--seeds`` validation seeds over ``--horizon`` s, with the study's random
inputs on one at a time: all of them, the sensors alone, each sensor channel alone, the delay
alone, everything but the sensors, the vehicle spread alone. Prints, per variant, the seeds that
diverged, their median divergence time and the median peak commanded rotor speed.

    .venv/bin/python benchmarks/uncertainty_within_limits.py GAINS [--horizon 5] [--seeds 16]

About 10 s per variant on 2 cores (one compile each).
"""

from __future__ import annotations

import argparse
import copy
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ROBUST_JOB = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6_robust.toml"
DEFAULT_JOB = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml"
CHANNELS = ("position_std", "attitude_std", "velocity_std", "rate_std")


def variants(sensors: dict) -> dict:
    """name -> (blocks to drop, sensors table or None for the study's)."""
    quiet = {k: 0.0 for k in CHANNELS}
    out = {"everything": ((), None), "sensors only": (("uncertainty", "disturbance", "wind"), None)}
    for channel in CHANNELS:
        out[f"{channel} only (with the delay)"] = (("uncertainty", "disturbance", "wind"), {**sensors, **quiet, channel: sensors[channel]})
    out["position_std only, no delay"] = (("uncertainty", "disturbance", "wind"), {**quiet, "position_std": sensors["position_std"]})
    out["position_std / 2 only"] = (("uncertainty", "disturbance", "wind"), {**sensors, **quiet, "position_std": sensors["position_std"] / 2})
    out["delay only"] = (("uncertainty", "disturbance", "wind"), {**sensors, **quiet})
    out["everything but the sensors"] = (("sensors",), None)
    out["vehicle spread only"] = (("disturbance", "wind", "sensors"), None)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("gains", type=Path)
    parser.add_argument("--horizon", type=float, default=5.0)
    parser.add_argument("--seeds", type=int, default=16)
    args = parser.parse_args(argv)

    import jax.numpy as jnp

    from tuning.config import parse_tuning
    from tuning.job import Problem

    base = tomllib.loads(ROBUST_JOB.read_text())
    default = tomllib.loads(DEFAULT_JOB.read_text())
    base["limits"], base["loss"] = default["limits"], {**base["loss"], "actuator_weight": default["loss"]["actuator_weight"]}
    base["loss"].pop("tilt_penalty_deg")  # the tilt limit's (60 deg)
    base["controller"] = {"gains_file": str(args.gains.resolve())}
    base["integration"] = {**base["integration"], "horizon": args.horizon}
    base["metrics"] = {"mse_window": [args.horizon / 2, args.horizon]}
    print(f"{args.gains}: within the limits, {args.seeds} validation seeds, {args.horizon:g} s")
    print(f"| random inputs on | diverged | median divergence time s | median peak commanded rotor speed rad/s |")
    print("|---|---:|---:|---:|")
    for name, (drop, sensors) in variants(base["sensors"]).items():
        table = copy.deepcopy(base)
        for block in drop:
            table.pop(block)
        if sensors is not None:
            table["sensors"] = sensors
        cfg = parse_tuning(table, "within_limits")
        problem = Problem(cfg)
        seeds = jnp.asarray(cfg.validation_seeds[:args.seeds], jnp.uint32)
        _, per = problem.evaluate(jnp.asarray(cfg.spec.initial()), seeds)
        diverged = np.asarray(per["diverged"])[0]
        times = np.asarray(per["divergence_time"])[0][diverged]
        speed = np.median(np.asarray(per["peak_command_speed"])[0])
        print(f"| {name} | {diverged.sum()}/{len(diverged)} | {np.median(times) if times.size else float('nan'):.2f} | {speed:,.0f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
