"""Command line: ``quadjax reproduce``, ``simulate``, ``sweep`` and ``montecarlo``. Thin: parse, validate, call the library."""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

from quadjax.errors import ConfigError

EXIT_CONFIG_ERROR = 2


def _reproduce(args) -> int:
    from quadjax.paper import reproduce

    extra = {}
    for path in args.gains or ():
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"--gains: file {path!r} does not exist")
        extra[p.stem] = p
    if args.seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
    reproduce(args.out, seeds=args.seeds, extra_gains=extra, figures=not args.no_figures)
    return 0


def _write_csv(path: Path, header, rows) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    os.replace(tmp, path)


def _simulate(args) -> int:
    from quadjax.config import load_simulate

    experiment = load_simulate(args.config)  # validates everything before any compile
    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadjax import plots
    from quadjax.metrics import METRIC_NAMES
    from quadjax.params import PAPER_VEHICLE
    from quadjax.simulate import TrajectorySample, simulate_batch

    add_axis = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)
    metrics, traj = simulate_batch(
        add_axis(experiment.gains), add_axis(experiment.scenario.scenario), jnp.asarray([experiment.seed]),
        PAPER_VEHICLE, PAPER_VEHICLE, experiment.timing, experiment.options,
    )
    out = Path(args.out) if args.out else experiment.output_dir
    out.mkdir(parents=True, exist_ok=True)
    values = {name: np.asarray(metrics[name]).reshape(()).item() for name in METRIC_NAMES}
    print(f"{experiment.label} on {experiment.scenario.name} (seed {experiment.seed}): {experiment.scenario.description}")
    for name, value in values.items():
        print(f"  {name:<18} {value:.6g}" if isinstance(value, float) else f"  {name:<18} {value}")
    _write_csv(out / "metrics.csv", ["metric", "value"], list(values.items()))
    written = [out / "metrics.csv"]
    if traj is not None:
        traj = TrajectorySample(*(np.asarray(x)[0, 0, 0] for x in traj))
        header = ["time"] + [f"{n}" for n in ("x", "y", "z", "phi", "theta", "psi")]
        header += [f"{n}_dot" for n in ("x", "y", "z", "phi", "theta", "psi")]
        header += ["x_d", "y_d", "z_d", "psi_d", "phi_cmd", "theta_cmd"]
        header += [f"D_hat_{n}" for n in ("x", "y", "z", "phi", "theta", "psi")]
        header += [f"D_{n}" for n in ("x", "y", "z", "phi", "theta", "psi")] + ["U1", "U2", "U3", "U4"]
        table = np.column_stack([traj.time, traj.position, traj.velocity, traj.reference, traj.desired_attitude,
                                 traj.disturbance_estimate, traj.disturbance, traj.inputs])
        _write_csv(out / "trajectory.csv", header, [[f"{v:.8g}" for v in row] for row in table])
        title = f"{experiment.label}: {experiment.scenario.description}"
        written += [out / "trajectory.csv", plots.tracking_figure({experiment.label: traj}, out / "trajectory.png", title)]
    if values["diverged"]:
        print(f"  warning: the rollout diverged at t = {values['divergence_time']:.3f} s; metrics cover the time before")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _sweep(args) -> int:
    from quadjax.engine import Interrupted, initialize_distributed
    from quadjax.sweep import run_sweep

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    try:
        written = run_sweep(args.config, args.out, resume=args.resume, progress=not args.quiet, max_rollouts=args.max_rollouts)
    except Interrupted:
        return 130
    for name, path in written.items():
        if not name.startswith(("heatmap_", "slice_")):
            print(f"wrote {path}")
    plots = sum(name.startswith(("heatmap_", "slice_")) for name in written)
    if plots:
        print(f"wrote {plots} plots")
    return 0


def _montecarlo(args) -> int:
    from quadjax.engine import Interrupted, initialize_distributed
    from quadjax.montecarlo import format_summary, run_study

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    try:
        written, analysis = run_study(args.config, args.out, resume=args.resume, progress=not args.quiet,
                                      max_rollouts=args.max_rollouts)
    except Interrupted:
        return 130
    if analysis is not None:
        print(format_summary(analysis), end="")
    for name, path in written.items():
        if not name.startswith("plot_"):
            print(f"wrote {path}")
    plots = sum(name.startswith("plot_") for name in written)
    if plots:
        print(f"wrote {plots} plots")
    return 0


def _tune(args) -> int:
    from tuning.job import run_config  # the tuning package validates the config before anything compiles

    run_config(args.config, args.out, resume=args.resume, report=False if args.no_report else None, max_rollouts=args.max_rollouts)
    return 0


def _add_max_rollouts(parser) -> None:
    parser.add_argument("--max-rollouts", type=int, metavar="N",
                        help="refuse a job of more than N rollouts (default: the config's memory.max_rollouts, 10,000,000)")


def _add_distributed_flags(parser) -> None:
    group = parser.add_argument_group("multi-process (JAX distributed runtime; defaults from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    group.add_argument("--coordinator", help="coordinator address host:port of process 0")
    group.add_argument("--num-processes", type=int, help="number of processes")
    group.add_argument("--process-id", type=int, help="this process's index")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quadjax", description="Batch simulator and gain tuner for the IAIBSMC quadrotor controllers.")
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="run the paper's experiments: Tables III-IV and Figs. 3-14")
    rep.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    rep.add_argument("--seeds", type=int, default=8, help="noise seeds per cell (default 8)")
    rep.add_argument("--gains", action="append", metavar="FILE", help="extra gains file to run beside the presets (repeatable)")
    rep.add_argument("--no-figures", action="store_true", help="write the tables only")
    rep.set_defaults(run=_reproduce)
    sim = sub.add_parser("simulate", help="simulate one scenario from a TOML config")
    sim.add_argument("config", help="path to a simulate config (see configs/simulate/)")
    sim.add_argument("--out", help="output folder (default: the config's output.dir)")
    sim.set_defaults(run=_simulate)
    swp = sub.add_parser("sweep", help="run a gain sweep from a TOML config (chunked, sharded, resumable)")
    swp.add_argument("config", help="path to a sweep config (see configs/sweeps/)")
    swp.add_argument("--out", help="output folder (default: out/sweeps/<config name>)")
    swp.add_argument("--resume", action="store_true", help="continue a killed sweep in --out, skipping finished chunks")
    swp.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_max_rollouts(swp)
    _add_distributed_flags(swp)
    swp.set_defaults(run=_sweep)
    mcs = sub.add_parser("montecarlo", help="run a Monte Carlo robustness study from a TOML config (chunked, sharded, resumable)")
    mcs.add_argument("config", help="path to a study config (see configs/studies/)")
    mcs.add_argument("--out", help="output folder (default: out/montecarlo/<config name>)")
    mcs.add_argument("--resume", action="store_true", help="continue a killed study in --out, skipping finished chunks")
    mcs.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_max_rollouts(mcs)
    _add_distributed_flags(mcs)
    mcs.set_defaults(run=_montecarlo)
    tun = sub.add_parser("tune", help="tune gains with optax from a TOML config (checkpointed, resumable)")
    add_tune_arguments(tun)
    tun.set_defaults(run=_tune)
    return parser


def add_tune_arguments(parser) -> None:
    """Arguments of ``quadjax tune`` (shared with ``python -m tuning``)."""
    parser.add_argument("config", help="path to a tuning config (see configs/tuning/)")
    parser.add_argument("--out", help="output folder (default: the config's output.dir)")
    parser.add_argument("--resume", action="store_true", help="continue a killed job from the checkpoint in --out")
    parser.add_argument("--no-report", action="store_true", help="write the tuned gains and history only")
    _add_max_rollouts(parser)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except ConfigError as exc:
        print(f"quadjax: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    except KeyboardInterrupt:
        print("quadjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
