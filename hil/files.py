"""Reading the project's input files with a bound: scenario, fault schedule and calibration table files.

Only a regular file is read, and at most a stated number of bytes: ``/dev/zero``, a FIFO or a runaway file
must end with one clear line, not fill the memory or hang.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["read_regular"]


def read_regular(p: Path, what: str, limit: int, error: type[Exception]) -> bytes:
    """The bytes of ``p`` if it is a regular file of at most ``limit`` bytes; otherwise ``error`` with the fix.

    Opened non-blocking and checked on the open descriptor, so a FIFO does not hang the open and a path
    swapped after a check is still caught; at most ``limit + 1`` bytes are ever read.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(p, flags)
    except OSError as err:
        raise error(f"{p}: cannot read the {what} ({err.strerror or err}); check the path") from err
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{p}: not a regular file (a device, FIFO or directory); give a {what} on disk")
        if st.st_size > limit:
            raise error(f"{p}: {st.st_size} bytes, more than the {limit // (1024 * 1024)} MiB a {what} may have; "
                        "give the right file")
        chunks = []
        left = limit + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as err:
        raise error(f"{p}: cannot read the {what} ({err.strerror or err}); check its permissions") from err
    finally:
        os.close(fd)
    raw = b"".join(chunks)
    if len(raw) > limit:
        raise error(f"{p}: more than the {limit // (1024 * 1024)} MiB a {what} may have; give the right file")
    return raw
