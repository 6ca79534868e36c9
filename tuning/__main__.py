"""``python -m tuning CONFIG [--out DIR] [--resume] [--no-report]``: the same as ``quadjax tune``."""

import argparse
import sys

from quadjax.cli import EXIT_CONFIG_ERROR, add_tune_arguments
from quadjax.errors import ConfigError


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tuning", description="Tune controller gains with optax from a TOML config.")
    add_tune_arguments(parser)
    args = parser.parse_args(argv)
    from tuning.job import run_config

    try:
        run_config(args.config, args.out, resume=args.resume, report=False if args.no_report else None, max_rollouts=args.max_rollouts)
    except ConfigError as exc:
        print(f"python -m tuning: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    except KeyboardInterrupt:
        print("python -m tuning: interrupted (resume with --resume)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
