"""The ``tune`` subcommand: its arguments and its runner (used by ``quadjax tune`` and ``python -m tuning``)."""

from __future__ import annotations


def add_arguments(parser) -> None:
    """Arguments of ``quadjax tune`` and ``python -m tuning``."""
    parser.add_argument("config", help="path to a tuning config (see configs/tuning/)")
    parser.add_argument("--out", help="output folder (default: the config's output.dir)")
    parser.add_argument("--resume", action="store_true", help="continue a killed job from the checkpoint in --out")
    parser.add_argument("--no-report", action="store_true", help="write the tuned gains and history only")
    parser.add_argument("--max-rollouts", type=int, metavar="N",
                        help="refuse a job of more than N rollouts (default: the config's memory.max_rollouts, 10,000,000)")


def main(args) -> int:
    """Run a tuning job from parsed arguments (the config is validated before anything compiles)."""
    from tuning.job import run_config

    run_config(args.config, args.out, resume=args.resume, report=False if args.no_report else None,
               max_rollouts=getattr(args, "max_rollouts", None))
    return 0
