"""``python -m tuning CONFIG [--out DIR] [--resume] [--no-report]``: the same as ``quadjax tune``."""

import argparse
import sys

from quadjax.errors import run_reporting_errors
from tuning.cli import add_arguments, main as run


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tuning", description="Tune controller gains with optax from a TOML config.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_reporting_errors("python -m tuning", lambda: run(args), interrupted="interrupted (resume with --resume)")


if __name__ == "__main__":
    sys.exit(main())
