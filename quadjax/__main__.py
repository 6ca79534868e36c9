"""``python -m quadjax ...``: the same as the ``quadjax`` command (``quadjax.cli``)."""

import sys

from quadjax.cli import main

sys.exit(main())
