"""Atomic file output: a reader never sees a partial file, a failure leaves none behind."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from .errors import DataFileError

__all__ = ["atomic_file"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give a new file


@contextmanager
def atomic_file(path: str | os.PathLike[str], *, what: str, binary: bool = False) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on success move it into place.

    The file is flushed, synced and given ordinary permissions before ``os.replace``; on
    any error the temporary file is removed and ``path`` is left as it was. OS errors are
    raised as DataFileError naming the file and ``what`` it is ("figure", ...).
    """
    target = Path(path)
    tmp = ""
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        fh: IO[Any] = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline="")
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, target)
        tmp = ""
    except OSError as err:
        raise DataFileError(f"{target}: cannot write {what}: {err.strerror or err}") from err
    finally:
        if tmp:
            Path(tmp).unlink(missing_ok=True)
