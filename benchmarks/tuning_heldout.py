"""Held-out comparison of tuning methods (issue 10's table): each job's tuned gains on fresh seeds.

    .venv/bin/python benchmarks/tuning_heldout.py CONFIG OUT_DIR [OUT_DIR ...] [--seeds 256] [--label NAME ...]

CONFIG is the tuning config the jobs ran (its scenario, limits and test seeds); each OUT_DIR is a
finished job's output folder (tuned_gains.toml, and selection.json for the population and
baseline methods, history.csv for the single-start gradient method). Every gain set runs on the
first ``--seeds`` test seeds of CONFIG (never used for training or selection) on the config's
first scenario at that scenario's own horizon, within the limits; Table II runs with and without
them. Prints one markdown row per gain set: mean and p95 of the x MSE over the non-diverged seeds,
divergences with the 95 % Wilson upper bound, peak tilt and peak commanded rotor speed, and the
rollouts and time the job reported.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("outs", nargs="+")
    parser.add_argument("--label", action="append", default=[])
    parser.add_argument("--seeds", type=int, default=256)
    parser.add_argument("--no-table2", action="store_true", help="leave out the two Table II rows")
    args = parser.parse_args(argv)

    import numpy as np

    from quadjax.config import load_gains_file
    from tuning.config import load_tuning
    from tuning.report import PAPER_MODEL, evaluate, reference_gains, summarise

    cfg = load_tuning(args.config)
    scenario = cfg.scenario_names[0]
    seeds = list(cfg.test_seeds[:args.seeds])
    labels = args.label + [Path(o).name for o in args.outs[len(args.label):]]
    gains = {label: load_gains_file(Path(o) / "tuned_gains.toml", "tuned_gains.toml") for label, o in zip(labels, args.outs)}
    table2 = {} if args.no_table2 else {"Table II": reference_gains(cfg, scenario)}
    limited = evaluate(cfg, {**table2, **gains}, [scenario], cfg.controller_options, lambda l, s: seeds,
                       rotor_limits=cfg.rotor_limits)
    rows = []
    if table2:
        paper = evaluate(cfg, table2, [scenario], PAPER_MODEL, lambda l, s: seeds)
        rows = [("Table II, no limits", summarise(paper[("Table II", scenario)]), None),
                ("Table II, limits", summarise(limited[("Table II", scenario)]), None)]
    for label, o in zip(labels, args.outs):
        info = None
        path = Path(o) / "selection.json"
        if path.exists():
            info = json.loads(path.read_text())
        rows.append((label, summarise(limited[(label, scenario)]), info))
    print(f"{scenario}, {len(seeds)} held-out seeds (test seeds {seeds[0]}..{seeds[-1]}), x MSE over the MSE window in m^2\n")
    print("| gains | mean x MSE | p95 x MSE | diverged (95 % upper) | peak tilt deg | peak cmd rad/s | rollouts | job s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, r, info in rows:
        rollouts = info["rollouts_total"] if info else "-"
        seconds = f"{info['seconds']:.0f}" if info else "-"
        print(f"| {label} | {r['mse_x']:.3g} | {r['mse_x_p95']:.3g} | {r['diverged']}/{r['seeds']} ({100 * r['diverged_upper95']:.1f} %) | "
              f"{r['peak_tilt']:.1f} | {r['peak_command_speed']:.0f} | {rollouts} | {seconds} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
