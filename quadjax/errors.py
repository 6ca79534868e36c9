"""The errors quadjax reports to its users, and the exit status of each; this module imports nothing of ours."""

from __future__ import annotations

import errno as _errno
import os

EXIT_CONFIG_ERROR = 2  # a config value or a command-line argument is wrong (argparse uses 2 too)
EXIT_FILESYSTEM_ERROR = 74  # a write failed (EX_IOERR of sysexits.h): disk full, permission, ...
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT)


class ConfigError(ValueError):
    """A config value is wrong; the message names the key and what is allowed."""


class FilesystemError(Exception):
    """Writing ``path`` failed with ``errno`` (ENOSPC, EACCES, ...); what was finished before is kept.

    ``hint`` says how to finish the job once the cause is fixed (e.g. the ``--resume`` command).
    Not an ``OSError`` on purpose: code that handles a missing input file must not swallow it.
    """

    def __init__(self, path, errno: int | None, strerror: str | None = None, hint: str = ""):
        self.path, self.errno, self.hint = os.fspath(path), errno, hint
        self.strerror = strerror or (os.strerror(errno) if errno else "unknown error")
        super().__init__(str(self))

    @classmethod
    def from_os_error(cls, path, exc: OSError) -> "FilesystemError":
        return cls(path, exc.errno, exc.strerror or str(exc))

    @property
    def code(self) -> str:
        """The errno's symbolic name, e.g. ``ENOSPC``."""
        return _errno.errorcode.get(self.errno, str(self.errno)) if self.errno else "?"

    def with_hint(self, hint: str) -> "FilesystemError":
        """The same error with ``hint`` (kept if one is set already, so the innermost caller wins)."""
        if not self.hint:
            self.hint = hint
        return self

    def __str__(self) -> str:
        text = f"cannot write {self.path}: {self.strerror} ({self.code})"
        return f"{text}; {self.hint}" if self.hint else text


def run_reporting_errors(prog: str, run, *, interrupted: str = "interrupted") -> int:
    """``run()`` with every user-facing error reported as one line on stderr and its own exit status.

    ConfigError -> 2, FilesystemError -> 74, KeyboardInterrupt -> 130; anything else is a bug and
    keeps its traceback.
    """
    import sys

    try:
        return run()
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    except FilesystemError as exc:
        print(f"{prog}: filesystem error: {exc}", file=sys.stderr)
        return EXIT_FILESYSTEM_ERROR
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return EXIT_INTERRUPTED
