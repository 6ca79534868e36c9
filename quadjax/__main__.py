"""``python -m quadjax ...``: the ``quadjax`` command (``quadjax.cli.command``)."""

import sys

from quadjax.cli import command

sys.exit(command())
