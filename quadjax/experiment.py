"""The ``simulate`` job: one experiment (a simulate config) to metrics.csv, trajectory.csv and its figure.

    quadjax simulate configs/simulate/NAME.toml [--out DIR]

The config is parsed and the output folder checked before anything compiles; the files are
written atomically (``quadjax.io``), so a failed write leaves no partial or temporary file and a
rerun writes them all.
"""

from __future__ import annotations

from pathlib import Path

from quadjax.disturbances import AXES
from quadjax.errors import FilesystemError

TRAJECTORY_HEADER = (
    ["time", *AXES, *(f"{n}_dot" for n in AXES), "x_d", "y_d", "z_d", "psi_d", "phi_cmd", "theta_cmd"]
    + [f"D_hat_{n}" for n in AXES] + [f"D_{n}" for n in AXES] + ["U1", "U2", "U3", "U4"]
)


def run_experiment(config_path, out_dir=None, log=print) -> list[Path]:
    """Simulate one config (one rollout), print its metrics and write its files; returns the paths written."""
    from quadjax.config import load_simulate
    from quadjax.io import check_output_folder

    experiment = load_simulate(config_path)  # validates everything before any compile
    out = check_output_folder(out_dir if out_dir else experiment.output_dir)
    import jax.numpy as jnp
    import numpy as np

    from quadjax.metrics import METRIC_NAMES
    from quadjax.params import PAPER_VEHICLE
    from quadjax.simulate import simulate_batch
    from quadjax.tree import add_axis

    metrics, traj = simulate_batch(
        add_axis(experiment.gains), add_axis(experiment.scenario.scenario), jnp.asarray([experiment.seed]),
        experiment.vehicle, PAPER_VEHICLE, experiment.timing, experiment.options,
    )
    values = {name: np.asarray(metrics[name]).reshape(()).item() for name in METRIC_NAMES}
    log(f"{experiment.label} on {experiment.scenario.name} (seed {experiment.seed}): {experiment.scenario.description}")
    for name, value in values.items():
        log(f"  {name:<18} {value:.6g}" if isinstance(value, float) else f"  {name:<18} {value}")
    try:
        written = _write_files(out, experiment, values, traj)
    except FilesystemError as exc:
        raise exc.with_hint("free space, then run the same command again") from None
    if values["diverged"]:
        log(f"  warning: the rollout diverged at t = {values['divergence_time']:.3f} s; metrics cover the time before")
    return written


def _write_files(out: Path, experiment, values: dict, traj) -> list[Path]:
    import numpy as np

    from quadjax import plots
    from quadjax.io import write_csv
    from quadjax.simulate import TrajectorySample

    written = [write_csv(out / "metrics.csv", ["metric", "value"], list(values.items()))]
    if traj is not None:
        traj = TrajectorySample(*(np.asarray(x)[0, 0, 0] for x in traj))
        table = np.column_stack([traj.time, traj.position, traj.velocity, traj.reference, traj.desired_attitude,
                                 traj.disturbance_estimate, traj.disturbance, traj.inputs])
        written.append(write_csv(out / "trajectory.csv", TRAJECTORY_HEADER, [[f"{v:.8g}" for v in row] for row in table]))
        title = f"{experiment.label}: {experiment.scenario.description}"
        written.append(plots.tracking_figure({experiment.label: traj}, out / "trajectory.png", title))
    return written


def main(args) -> int:
    """``quadjax simulate``."""
    written = run_experiment(args.config, args.out)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
