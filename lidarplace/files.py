"""File helpers that every stage may use (no stage of its own: tests/test_import_graph.py's stage_of() ignores it).

`write_atomic` writes a file so that a reader finds it whole or not at all, and a crash leaves the old one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: str | os.PathLike, data: bytes, sync: bool = True) -> None:
    """Write a file so that it is either whole or absent: temporary file, fsync, rename.

    `sync=False` skips the fsync, for bulk writers that sync once when they are done."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(handle, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give what open() would
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            if sync:
                os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
