"""Files in and out: input files read with a bound (scenario, fault schedule, calibration table); output
directories and files checked before any work.

Only a regular file is read, and at most a stated number of bytes: ``/dev/zero``, a FIFO or a runaway file
must end with one clear line, not fill the memory or hang.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from core.errors import ConfigError

__all__ = ["out_dir", "out_file", "read_regular"]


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


def _create_dir(path: str) -> Path:
    """Create the output directory now; an unwritable one is a one-line error, not a traceback later."""
    if not str(path).strip():
        raise ConfigError("--out '': give a directory, e.g. --out out/run (an empty path would write into the "
                          "current directory)")
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--out {path}: cannot create the directory ({err.strerror or err}); choose another") from err
    probe = out / ".hil-write-test"
    try:  # os.access says yes to root even on a read-only file system: try it
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--out {path}: the directory is not writable ({err.strerror or err}); choose another") \
            from err
    return out


def out_dir(path: str | os.PathLike[str], option: str = "--out") -> Path:
    """The output directory a command writes into, created and proven writable now, before any computing.

    Shared by ``hil run``, ``faults``, ``soak``, ``paper`` and ``campaign``: an empty path (which would mean the current
    directory), a file, a path that cannot be created or a directory that cannot be written to is a
    :class:`~hil.errors.ConfigError` of one line. The directory is created and a probe
    file really written, since ``os.access`` says yes to root even on a directory it cannot write to.
    """
    import tempfile

    text = os.fspath(path)
    if not text.strip():
        raise ConfigError(f"{option} '{text}' is empty (that would write into the current directory); "
                          f"give a directory, e.g. {option} out/run")
    if Path(text).exists() and not Path(text).is_dir():
        raise ConfigError(f"{option} {text}: exists and is not a directory; choose another")
    out = _create_dir(text)
    try:
        with tempfile.NamedTemporaryFile(dir=out, prefix=".hil-write-probe-"):
            pass
    except OSError as err:
        raise ConfigError(f"{option} {text}: cannot write in the directory ({err.strerror or err}); "
                          "choose another") from err
    return out


def out_file(path: str | os.PathLike[str], option: str) -> Path:
    """A file a command will write at its end (``hil bench --json``), checked now: one-line ConfigError."""
    text = os.fspath(path)
    if not text.strip():
        raise ConfigError(f"{option} '{text}' is empty; give a file name, e.g. {option} bench.json")
    p = Path(text)
    if p.is_dir():
        raise ConfigError(f"{option} {text}: is a directory; give a file name, e.g. {option} {p / 'bench.json'}")
    if not p.parent.is_dir():
        raise ConfigError(f"{option} {text}: directory {p.parent} does not exist; create it first")
    existed = p.exists()
    try:
        with open(p, "a", encoding="utf-8"):
            pass
    except OSError as err:
        raise ConfigError(f"{option} {text}: cannot write the file ({err.strerror or err}); choose another") from err
    if not existed:
        p.unlink(missing_ok=True)
    return p
