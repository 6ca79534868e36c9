"""Output files: the output-folder check, atomic writes, CSV tables and TOML text; a failed write is a ``FilesystemError``.

Every file quadjax writes goes through ``atomic_write_bytes``: the bytes go to a temporary file
beside the target (``.NAME.PID.tmp``), are flushed to disk, then renamed over the target. So a
reader sees the old file or the new one, never half of one; and when the write fails (ENOSPC,
EACCES, Ctrl-C) the temporary file is removed and the target is left as it was. An ``OSError``
becomes ``quadjax.errors.FilesystemError`` naming the path and the errno, which the CLI reports in
one line with exit status 74 (``quadjax.errors.EXIT_FILESYSTEM_ERROR``).
"""

from __future__ import annotations

import csv
import errno
import io as _io
import math
import os
import tempfile
from pathlib import Path

from quadjax.errors import ConfigError, FilesystemError

__all__ = ["FilesystemError", "atomic_write_bytes", "atomic_write_text", "check_output_folder", "csv_text", "toml_text", "write_csv"]


def _write_file(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and flush it to disk (one place, so tests can make it fail)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, ``os.replace``); returns ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        _write_file(tmp, data)
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        raise FilesystemError.from_os_error(path, exc) from None
    except BaseException:  # Ctrl-C mid-write: leave no temporary file behind
        _remove(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """``atomic_write_bytes`` of ``text`` in UTF-8."""
    return atomic_write_bytes(path, text.encode())


def _remove(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:  # the folder itself went away or is read-only: nothing more to clean
        pass


def csv_text(header, rows, *, lineterminator: str = "\r\n") -> str:
    """A CSV table (``csv.writer``'s quoting) as text: the header row, then ``rows``.

    ``lineterminator`` defaults to csv's own ``\\r\\n``; the Monte Carlo tables use ``\\n``.
    Cells are written with ``str``; format floats before passing them.
    """
    buffer = _io.StringIO()
    writer = csv.writer(buffer, lineterminator=lineterminator)
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def toml_text(table: dict) -> str:
    """A config table as TOML text: the shapes the shipped configs use (nested tables, arrays of
    tables, inline tables in lists); ``tomllib.loads(toml_text(t)) == t`` for each of them
    (tests/test_config_kinds.py). For tools that write configs (benchmarks, tests)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return {math.inf: "inf", -math.inf: "-inf"}.get(v, "nan" if math.isnan(v) else repr(v))
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    is_tables = lambda v: isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    def emit(t, prefix):
        for k, v in t.items():
            if not isinstance(v, dict) and not is_tables(v):
                lines.append(f"{k} = {value(v)}")
        for k, v in t.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                lines.append(f"[{name}]")
                emit(v, name)
            elif is_tables(v):
                for item in v:
                    lines.append(f"[[{name}]]")
                    emit(item, name)

    emit(table, "")
    return "\n".join(lines) + "\n"


def write_csv(path, header, rows, *, lineterminator: str = "\r\n") -> Path:
    """Write a CSV table atomically; returns ``path``."""
    return atomic_write_text(path, csv_text(header, rows, lineterminator=lineterminator))


def check_output_folder(out) -> Path:
    """Create the output folder (and its parents) if needed and check that files can be written in it.

    Called before anything compiles, so that a bad ``--out`` fails at once. A path that is a file,
    under a file, or not writable is a ``ConfigError`` (the user picks another ``--out``); the
    probe is a temporary file, removed at once. Returns the folder as a ``Path``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"output folder {str(out)!r} is a file; allowed: a folder path (new, or one made by this config with --resume)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a parent is a file, no permission, read-only filesystem
        raise ConfigError(f"output folder {str(out)!r} cannot be created: {_describe(exc)}; allowed: a folder path") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".quadjax-probe-", dir=out)
    except OSError as exc:
        raise ConfigError(f"output folder {str(out)!r} is not writable: {_describe(exc)}; allowed: a folder you can write to") from None
    os.close(fd)
    _remove(Path(probe))
    return out


def _describe(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno, "") if exc.errno else ""
    return f"{exc.strerror or exc}" + (f" ({name})" if name else "")
