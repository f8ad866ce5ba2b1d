"""Reading a user's file: only a regular file (never a FIFO or a device), and its sha256."""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path
from typing import BinaryIO

from runtime.core.errors import InputError


def open_regular_file(path: Path, field: str = "file") -> BinaryIO:
    """A regular file opened for binary reading. A missing path, a directory, a FIFO or a device is refused with
    a one-line InputError; the path is opened without blocking (a plain open of a FIFO would hang) and then
    checked, so nothing can be swapped in between."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise InputError(path, field, "not found") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL byte or a lone surrogate in the path
        raise InputError(path, field, f"cannot open: {getattr(e, 'strerror', None) or e}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise InputError(path, field, "not a file (a directory)" if stat.S_ISDIR(mode) else "not a regular file")
    return os.fdopen(fd, "rb")


def read_regular_file(path: Path, field: str = "file") -> bytes:
    """The bytes of a regular file, refused as open_regular_file says."""
    with open_regular_file(path, field) as f:
        try:
            return f.read()
        except OSError as e:
            raise InputError(path, field, f"cannot read: {e.strerror}") from None


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
