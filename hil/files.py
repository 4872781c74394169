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

__all__ = ["cut_to_whole_lines", "lock_out_dir", "out_dir", "out_file", "read_regular", "unlock_out_dir"]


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


def out_file(path: str | os.PathLike[str], option: str, example: str = "bench.json") -> Path:
    """A file a command will write at its end (``hil bench --json``), checked now: one-line ConfigError;
    ``example`` is the file name its messages suggest."""
    text = os.fspath(path)
    if not text.strip():
        raise ConfigError(f"{option} '{text}' is empty; give a file name, e.g. {option} {example}")
    p = Path(text)
    if p.is_dir():
        raise ConfigError(f"{option} {text}: is a directory; give a file name, e.g. {option} {p / example}")
    if not p.parent.is_dir():
        raise ConfigError(f"{option} {text}: directory {p.parent} does not exist; create it first")
    real = Path(os.path.realpath(p))
    if real.is_file() and not os.access(real.parent, os.W_OK):  # the file is replaced through a temporary one
        raise ConfigError(f"{option} {text}: directory {real.parent} is not writable (the file is written beside "
                          "itself and renamed); choose another")
    existed = p.exists()
    try:
        with open(p, "a", encoding="utf-8"):
            pass
    except OSError as err:
        raise ConfigError(f"{option} {text}: cannot write the file ({err.strerror or err}); choose another") from err
    if not existed:
        p.unlink(missing_ok=True)
    return p


def cut_to_whole_lines(fd: int) -> int:
    """Cut the file open on ``fd`` back to the end of its last complete line (a write that filled the disk
    leaves half a line); returns the number of lines it keeps. Reads backwards for the last newline, then counts
    newlines in 1 MiB chunks, so the memory used does not grow with the file."""
    size = os.fstat(fd).st_size
    end = size
    while end > 0:
        start = max(0, end - (1 << 16))
        chunk = os.pread(fd, end - start, start)
        i = chunk.rfind(b"\n")
        if i >= 0:
            end = start + i + 1
            break
        end = start
    if end != size:
        os.ftruncate(fd, end)
    lines = 0
    pos = 0
    while pos < end:
        chunk = os.pread(fd, min(1 << 20, end - pos), pos)
        if not chunk:
            break
        lines += chunk.count(b"\n")
        pos += len(chunk)
    return lines


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``: a write that fails (a full
    disk) leaves the old file whole and no partial new one; the OSError is the caller's to report.

    A symlink is followed (the file it points to is replaced, the link kept), an existing file keeps its mode,
    and a target that is not a regular file (``/dev/stdout``, a FIFO, a device) is written in place, never
    replaced."""
    p = Path(os.path.realpath(path))
    try:
        st = p.stat()
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        with open(p, "w", encoding="utf-8") as fh:
            fh.write(text)
        return
    tmp = p.with_name(f".{p.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        if st is not None:
            os.chmod(tmp, stat.S_IMODE(st.st_mode))
        os.replace(tmp, p)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def check_removable(paths: list[Path], option: str = "--out") -> None:
    """ConfigError, before anything is removed, when one of the output files a run would replace is a directory
    (or anything else ``unlink`` cannot remove): nothing of the user's is deleted to make room for a file."""
    for p in paths:
        if p.is_dir() and not p.is_symlink():
            raise ConfigError(f"{option} {p.parent}: {p.name} there is a directory, where this run writes a file; "
                              "remove or rename it, or choose another folder")


def cut_log_back(path: str | os.PathLike[str]) -> int | None:
    """:func:`cut_to_whole_lines` on the file at ``path`` (a log whose writer failed, e.g. on a full disk);
    the number of lines kept, or None when the file could not be opened or cut."""
    try:
        fd = os.open(path, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return None
    try:
        return cut_to_whole_lines(fd)
    except OSError:
        return None
    finally:
        os.close(fd)


LOCK_NAME = ".hil-lock"  #: the file in an output folder whose flock a run holds while it writes there
_held_locks: dict[str, int] = {}  #: folder (resolved) -> descriptor of its lock file, in this process


def lock_out_dir(out: Path, option: str = "--out") -> None:
    """Hold an exclusive, non-blocking ``flock`` on ``out/.hil-lock`` for this process until
    :func:`unlock_out_dir` (or the process's end: the kernel releases it, even after SIGKILL). A folder another
    process holds is a one-line :class:`ConfigError` naming that process. The file stays (removing a lock file
    while others may have it open would let two runs hold two locks); it holds the holder's pid."""
    import fcntl

    key = str(out.resolve())
    if key in _held_locks:
        return  # this process holds it already (an earlier run here that ended without releasing it)
    path = out / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    except OSError as err:
        raise ConfigError(f"{option} {out}: cannot create the lock file {path} ({err.strerror or err}); "
                          "choose another folder") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        os.close(fd)
        import errno

        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise ConfigError(f"{option} {out}: cannot lock {path} ({err.strerror or err}); choose another "
                              "folder") from err
        holder = _lock_holder(path)
        raise ConfigError(f"{option} {out}: another hil run is writing into it (pid {holder}); choose another "
                          "folder or wait") from None
    try:  # who holds it, for the message of the run that finds it locked; best effort (a full disk)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError:
        pass
    _held_locks[key] = fd


def _lock_holder(path: Path) -> str:
    """The pid written in a lock file (the holder writes it right after locking: wait a moment for it)."""
    import time

    for _ in range(20):
        try:
            text = path.read_text(encoding="ascii", errors="replace").strip()
        except OSError:
            text = ""
        if text.isdigit():
            return text
        time.sleep(0.01)
    return "unknown"


def unlock_out_dir(out: Path) -> None:
    """Release this process's lock on ``out`` (nothing if it holds none)."""
    fd = _held_locks.pop(str(out.resolve()), None)
    if fd is not None:
        try:
            os.ftruncate(fd, 0)  # no stale pid for the next run's message
        except OSError:
            pass
        os.close(fd)  # closing the last descriptor releases the flock
