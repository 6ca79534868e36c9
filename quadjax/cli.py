"""Command line: the ``quadjax`` subcommands and their arguments; it only dispatches.

Each subcommand's runner is the ``main(args)`` of its job module: ``reproduce`` -> ``quadjax.paper``,
``simulate`` -> ``quadjax.experiment``, ``sweep`` -> ``quadjax.sweep``, ``montecarlo`` ->
``quadjax.montecarlo``, ``tune`` -> ``tuning.cli``. Errors become one line and an exit status
(``quadjax.errors.run_reporting_errors``).
"""

from __future__ import annotations

import argparse
import sys

from tuning.cli import add_arguments as add_tune_arguments

from quadjax.errors import EXIT_CONFIG_ERROR, EXIT_FILESYSTEM_ERROR, run_reporting_errors  # noqa: F401 (re-exported)


def _runner(module: str):
    """The ``main(args)`` of a job module, imported when its subcommand runs (so ``--help`` stays fast)."""

    def run(args) -> int:
        import importlib

        return importlib.import_module(module).main(args)

    return run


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
    rep.set_defaults(run=_runner("quadjax.paper"))
    sim = sub.add_parser("simulate", help="simulate one scenario from a TOML config")
    sim.add_argument("config", help="path to a simulate config (see configs/simulate/)")
    sim.add_argument("--out", help="output folder (default: the config's output.dir)")
    sim.set_defaults(run=_runner("quadjax.experiment"))
    swp = sub.add_parser("sweep", help="run a gain sweep from a TOML config (chunked, sharded, resumable)")
    swp.add_argument("config", help="path to a sweep config (see configs/sweeps/)")
    swp.add_argument("--out", help="output folder (default: out/sweeps/<config name>)")
    swp.add_argument("--resume", action="store_true", help="continue a killed sweep in --out, skipping finished chunks")
    swp.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_max_rollouts(swp)
    _add_distributed_flags(swp)
    swp.set_defaults(run=_runner("quadjax.sweep"))
    mcs = sub.add_parser("montecarlo", help="run a Monte Carlo robustness study from a TOML config (chunked, sharded, resumable)")
    mcs.add_argument("config", help="path to a study config (see configs/studies/)")
    mcs.add_argument("--out", help="output folder (default: out/montecarlo/<config name>)")
    mcs.add_argument("--resume", action="store_true", help="continue a killed study in --out, skipping finished chunks")
    mcs.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_max_rollouts(mcs)
    _add_distributed_flags(mcs)
    mcs.set_defaults(run=_runner("quadjax.montecarlo"))
    tun = sub.add_parser("tune", help="tune gains with optax from a TOML config (checkpointed, resumable)")
    add_tune_arguments(tun)
    tun.set_defaults(run=_runner("tuning.cli"))
    return parser


def main(argv=None) -> int:
    """Parse ``argv`` and run the subcommand; a user-facing error is one line on stderr and an exit status
    (2: config, 74: filesystem, 130: interrupted; ``quadjax.errors``). Runs on the devices JAX has
    (``command`` is the ``quadjax`` program, which first makes every core a device)."""
    args = build_parser().parse_args(argv)
    return run_reporting_errors("quadjax", lambda: args.run(args))


def command(argv=None) -> int:
    """The ``quadjax`` program (console script and ``python -m quadjax``): ``main`` in a process of its own.

    Before JAX starts it makes every CPU core a JAX device (``quadjax.devices.use_all_cores``; the
    jobs split their batches over them) and keeps compiled programs on disk
    (``use_compilation_cache``: a rerun of the same job shape loads its program instead of
    compiling it). A choice already made (XLA_FLAGS or JAX_NUM_CPU_DEVICES,
    JAX_COMPILATION_CACHE_DIR) is kept. ``main`` alone, called from Python, changes neither.
    """
    from quadjax.devices import use_all_cores, use_compilation_cache

    use_all_cores()
    use_compilation_cache()
    return main(argv)


if __name__ == "__main__":
    sys.exit(command())
