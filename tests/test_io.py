"""quadjax.io and quadjax.errors: atomic writes that fail cleanly, CSV tables, the output-folder check, exit statuses."""

from __future__ import annotations

import csv
import errno
import io
import os

import pytest

from quadjax import io as qio
from quadjax.errors import (
    EXIT_CONFIG_ERROR, EXIT_FILESYSTEM_ERROR, EXIT_INTERRUPTED, ConfigError, FilesystemError, run_reporting_errors,
)


def failing_writer(code=errno.ENOSPC):
    """A ``_write_file`` that writes half the bytes, then fails as a full disk does."""

    def write(path, data):
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError(code, os.strerror(code), str(path))

    return write


def test_atomic_write_replaces_the_file(tmp_path):
    path = tmp_path / "a.txt"
    assert qio.atomic_write_text(path, "one\n") == path
    qio.atomic_write_bytes(path, b"two\n")
    assert path.read_bytes() == b"two\n" and os.listdir(tmp_path) == ["a.txt"]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EDQUOT])
def test_a_failed_write_keeps_the_old_file_and_no_temporary_one(tmp_path, monkeypatch, code):
    path = tmp_path / "table.csv"
    path.write_text("old\n")
    monkeypatch.setattr(qio, "_write_file", failing_writer(code))
    with pytest.raises(FilesystemError) as info:
        qio.write_csv(path, ["a"], [[1]])
    assert path.read_text() == "old\n" and os.listdir(tmp_path) == ["table.csv"]
    exc = info.value
    assert exc.path == str(path) and exc.errno == code and exc.code == errno.errorcode[code]
    assert str(exc) == f"cannot write {path}: {os.strerror(code)} ({errno.errorcode[code]})"
    assert not isinstance(exc, OSError)  # handlers of missing input files must not swallow it


def test_a_failed_rename_leaves_no_temporary_file(tmp_path, monkeypatch):
    def replace(src, dst):
        raise OSError(errno.EXDEV, os.strerror(errno.EXDEV))

    monkeypatch.setattr(qio.os, "replace", replace)
    with pytest.raises(FilesystemError, match="EXDEV"):
        qio.atomic_write_text(tmp_path / "x.md", "text")
    assert os.listdir(tmp_path) == []


def test_ctrl_c_during_a_write_leaves_no_temporary_file(tmp_path, monkeypatch):
    def write(path, data):
        path.write_bytes(data[:1])
        raise KeyboardInterrupt

    monkeypatch.setattr(qio, "_write_file", write)
    with pytest.raises(KeyboardInterrupt):
        qio.atomic_write_text(tmp_path / "x.md", "text")
    assert os.listdir(tmp_path) == []


def test_hint_is_kept_from_the_innermost_caller():
    exc = FilesystemError("/o/x.csv", errno.ENOSPC).with_hint("resume with A").with_hint("resume with B")
    assert str(exc).endswith("(ENOSPC); resume with A")


@pytest.mark.parametrize("terminator", ["\r\n", "\n"])
def test_csv_text_is_the_csv_modules_output(terminator):
    rows = [["a,b", 1, "1.5"], ['q"uote', "", 2]]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator=terminator)
    writer.writerow(["name", "x", "y"])
    writer.writerows(rows)
    assert qio.csv_text(["name", "x", "y"], rows, lineterminator=terminator) == buffer.getvalue()


def test_output_folder_check(tmp_path):
    assert qio.check_output_folder(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert os.listdir(tmp_path / "a" / "b") == []  # the write probe is gone
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        qio.check_output_folder(blocker)
    with pytest.raises(ConfigError, match=r"file.txt/run.* cannot be created: .*\(ENOTDIR\)"):
        qio.check_output_folder(blocker / "run")
    assert blocker.read_text() == "x"


def test_output_folder_that_cannot_be_written(tmp_path, monkeypatch):
    def mkstemp(**kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(qio.tempfile, "mkstemp", mkstemp)
    with pytest.raises(ConfigError, match=r"is not writable: .*\(EACCES\)"):
        qio.check_output_folder(tmp_path)


def test_exit_statuses(capsys):
    def raising(exc):
        def run():
            raise exc

        return run

    assert run_reporting_errors("q", lambda: 0) == 0
    assert run_reporting_errors("q", raising(ConfigError("bad key"))) == EXIT_CONFIG_ERROR == 2
    assert capsys.readouterr().err == "q: error: bad key\n"
    assert run_reporting_errors("q", raising(FilesystemError("/o/x", errno.ENOSPC))) == EXIT_FILESYSTEM_ERROR == 74
    assert capsys.readouterr().err == "q: filesystem error: cannot write /o/x: No space left on device (ENOSPC)\n"
    assert run_reporting_errors("q", raising(KeyboardInterrupt())) == EXIT_INTERRUPTED == 130
    with pytest.raises(RuntimeError):  # a bug keeps its traceback
        run_reporting_errors("q", raising(RuntimeError("bug")))
