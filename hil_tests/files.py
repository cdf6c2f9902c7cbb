"""Reading a file that must be a regular file, without ever blocking on one that is not.

``lucy-hil compare`` and a sweep's resume read files a user (or an attacker) can put
anything in place of: a FIFO opened for reading blocks until someone writes it, and a
device may never end. :func:`read_regular_file` looks at the file first and opens it
non-blocking, so a FIFO is never waited on and a device never read.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from lucy_hil.errors import ParameterError


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words ("a FIFO"), for one that is not a
    regular file."""
    for is_kind, kind in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                          (stat.S_ISCHR, "a character device"),
                          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if is_kind(mode):
            return kind
    return "a special file"


def read_regular_file(path: Path) -> bytes:
    """A regular file's bytes; one ParameterError line otherwise (missing, unreadable,
    a folder, a FIFO, a device: stat first, so that a FIFO is never opened and no read
    blocks)."""
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise ParameterError(f"{path}: {file_kind(mode)}, not a regular file")
    try:  # O_NONBLOCK: a FIFO put in its place since the stat does not block the open
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with open(fd, "rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            if not stat.S_ISREG(mode):
                raise ParameterError(f"{path}: {file_kind(mode)}, not a regular file")
            return f.read()
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc.strerror or exc}") from None
