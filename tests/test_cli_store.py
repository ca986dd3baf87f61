"""`lipsdf serve` and `lipsdf worker` on a store they cannot write: one line naming the directory, the uid and
the fix, and an exit code, never a traceback."""

from __future__ import annotations

import os
import tempfile

import pytest

from lipsdf.service.cli import serve_main
from lipsdf.worker.jobs import EXIT_CANNOT_RUN, worker_main


def _denied(*args, **kwargs):
    raise PermissionError(13, "Permission denied")


@pytest.mark.parametrize("command, main, code", [("serve", serve_main, 1), ("worker", worker_main, EXIT_CANNOT_RUN)])
@pytest.mark.parametrize("case", ["permission denied", "a file, not a directory"])
def test_an_unwritable_store_is_one_line(tmp_path, monkeypatch, capsys, command, main, code, case):
    store = tmp_path / "store"
    if case == "permission denied":
        # the tests run as root, which no mode bit stops: refuse the probe write as the kernel would
        monkeypatch.setattr(tempfile, "NamedTemporaryFile", _denied)
    else:
        store.write_text("not a directory")
    assert main(["--store", str(store)]) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith(f"lipsdf {command}: error: cannot write the store directory {store}")
    assert f"uid {os.getuid()}" in line and "chown" in line
    if case == "a file, not a directory":
        assert store.read_text() == "not a directory", "nothing is replaced"
