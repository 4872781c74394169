"""Boot a user-mode Linux guest on the host's file system, with vcan0/vcan1, run one command, return its status.

The guest's root is the host's ``/`` through hostfs, so the command sees the same files (a checkout, a
virtualenv, output directories) and what it writes lands on the host. Inside, the init script this module writes
mounts ``/proc``, ``/sys``, ``/dev/pts`` and a tmpfs on ``/dev/shm`` (multiprocessing's semaphores need one),
loads the CAN modules (``can``, ``can-raw``, ``can-bcm``, ``can-dev``, ``vcan``, ``can-gw``), creates the vcan
interfaces (MTU 72: CAN FD), exports the caller's environment, runs the command in the caller's directory,
writes its exit status to a file on the host and powers the guest off. The guest has no network device but ``lo``.

Costs measured here (UML 7.2, 2-vCPU VM): boot to the command about 2 s; inside, every system call traps to the
host kernel (``time.perf_counter_ns`` 65 us, a SocketCAN send and receive 146 us): real-time loops run, slowly.
"""

from __future__ import annotations

import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import HilError

__all__ = ["GuestError", "GuestResult", "Kernel", "candidates", "find_kernel", "kernel_at", "probe", "run"]

# load order matters: each module needs the ones before it
CAN_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
    "net/can/can-gw.ko",
)
IN_GUEST_ENV = "HIL_IN_GUEST"
_FP_REGS_PANIC = "ptrace set fp regs failed"


class GuestError(HilError):
    """The guest could not run the command (no kernel, a kernel that does not boot here, a timeout)."""


@dataclass(frozen=True)
class Kernel:
    """A ``linux.uml`` binary and the directory of its modules (the one holding ``kernel/``)."""

    path: Path
    modules: Path
    version: str


@dataclass
class GuestResult:
    returncode: int
    output: str
    seconds: float


def _version(path: Path) -> str | None:
    try:
        res = subprocess.run([str(path), "--version"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    out = res.stdout.strip().splitlines()
    return out[0].strip() if res.returncode == 0 and out else None


def kernel_at(path: Path) -> Kernel | None:
    version = _version(path)
    if version is None:
        return None
    for base in (path.parent / "modules", Path("/usr/lib/uml/modules")):
        mods = base / version
        if (mods / "kernel" / CAN_MODULES[-1]).exists():
            return Kernel(path, mods, version)
    return None


def candidates() -> list[Path]:
    """Kernels in the order they are tried: ``$HIL_UML``, the one ``hil guest setup`` installed, ``linux.uml``."""
    from hil.guest.fetch import default_dir

    found = []
    if os.environ.get("HIL_UML"):
        found.append(Path(os.environ["HIL_UML"]))
    found.append(default_dir() / "linux.uml")
    system = shutil.which("linux.uml")
    if system:
        found.append(Path(system))
    return [p for p in dict.fromkeys(found) if p.exists()]


_PROBED: dict[Path, str | None] = {}


def probe(kernel: Kernel) -> str | None:
    """None if ``kernel`` boots here and has vcan; else why not (one line). Remembered per process."""
    if kernel.path not in _PROBED:
        try:
            res = run(["true"], kernel=kernel, timeout=60, check_kernel=False)
        except GuestError as err:
            _PROBED[kernel.path] = str(err)
        else:
            _PROBED[kernel.path] = None if res.returncode == 0 else f"guest check exited {res.returncode}"
    return _PROBED[kernel.path]


def find_kernel() -> tuple[Kernel | None, list[str]]:
    """The first candidate that boots here, and the reasons the others (or all) were passed over."""
    reasons = []
    for path in candidates():
        kernel = kernel_at(path)
        if kernel is None:
            reasons.append(f"{path}: no version or no CAN modules beside it")
            continue
        why = probe(kernel)
        if why is None:
            return kernel, reasons
        reasons.append(f"{path} ({kernel.version}): {why}")
    if not reasons:
        reasons.append("no user-mode Linux kernel: apt-get install user-mode-linux kmod, or `hil guest setup`")
    return None, reasons


_INIT = """#!/bin/sh
# written by hil.guest.uml: PID 1 of a user-mode Linux guest
export PATH={path}
mkdir -p /dev/shm /dev/pts
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devpts devpts /dev/pts 2>/dev/null
mount -t tmpfs -o size=512m tmpfs /dev/shm
ok=1
for m in {modules}; do insmod "$m" || ok=0; done
ip link set up lo
for i in {interfaces}; do ip link add dev "$i" type vcan && ip link set "$i" mtu 72 up || ok=0; done
if [ "$ok" = 1 ]; then
{exports}
cd {cwd} && {command} > {out} 2>&1
echo "$?" > {rc}
else
echo "guest set-up failed" > {rc}
fi
sync
poweroff -f
"""

# the host side's boot chatter, not the command's output: kept in the result, not echoed
_NOISE = ("Warning: tempdir ", "Failed to initialize ubd device", "Powering off.", "reboot: Power down")

_SAFE_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def run(
    argv: Sequence[str],
    *,
    kernel: Kernel | None = None,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float = 900.0,
    mem: str = "2G",
    interfaces: Sequence[str] = ("vcan0", "vcan1"),
    echo: Callable[[bytes], None] | None = None,
    check_kernel: bool = True,
) -> GuestResult:
    """Run ``argv`` in a fresh guest; its stdout and stderr, merged, are returned as text and handed to ``echo``
    as raw bytes while it runs (the kernel's own messages are not among them).

    Raise :class:`GuestError` if no kernel boots here, the guest's set-up fails, or ``timeout`` passes (the
    guest is then killed, with everything it started).
    """
    if kernel is None:
        kernel, reasons = find_kernel()
        if kernel is None:
            raise GuestError("no user-mode Linux guest can run here: " + "; ".join(reasons))
    elif check_kernel and (why := probe(kernel)) is not None:
        raise GuestError(f"{kernel.path} does not boot here: {why}")
    environ = dict(os.environ if env is None else env)
    environ[IN_GUEST_ENV] = "1"
    path = os.pathsep.join(dict.fromkeys([str(Path(sys.executable).parent), *environ.get("PATH", "").split(
        os.pathsep), "/usr/sbin", "/usr/bin", "/sbin", "/bin"]))
    environ["PATH"] = path
    if not (math.isfinite(timeout) and timeout > 0):
        raise GuestError(f"timeout {timeout!r}: give a positive, finite number of seconds")
    if not _MEM.match(mem) or not 64 <= _mem_mib(mem) <= 65536:
        raise GuestError(f"mem {mem!r}: give the guest's memory as e.g. 512M or 2G (64M..64G)")
    with tempfile.TemporaryDirectory(prefix="hil-guest-") as tmp:
        rc_file = Path(tmp) / "rc"
        out_file = Path(tmp) / "out"
        out_file.touch()
        init = Path(tmp) / "init"
        init.write_text(_INIT.format(
            path=shlex.quote(path),
            modules=" ".join(shlex.quote(str(kernel.modules / "kernel" / m)) for m in CAN_MODULES),
            interfaces=" ".join(shlex.quote(i) for i in interfaces),
            exports="\n".join(f"export {k}={shlex.quote(v)}" for k, v in environ.items() if _SAFE_KEY.match(k)),
            cwd=shlex.quote(str(cwd or Path.cwd())),
            command=" ".join(shlex.quote(a) for a in argv) + " </dev/null",
            out=shlex.quote(str(out_file)),
            rc=shlex.quote(str(rc_file)),
        ))
        init.chmod(0o755)
        cmd = [str(kernel.path), f"mem={mem}", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "rw",
               f"init={init}", "quiet", "con=null", "con0=fd:0,fd:1"]
        started = time.monotonic()
        # the console (the kernel's messages) comes through the pipe; the command's own output through a file on
        # the host, copied as it grows, byte for byte
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True, env={"PATH": "/usr/bin:/bin", "TMPDIR": tmp, "HOME": tmp},
                                preexec_fn=_die_with_parent)
        console = bytearray()
        captured = bytearray()
        deadline = started + timeout
        assert proc.stdout is not None
        import selectors

        sel = selectors.DefaultSelector()
        try:
            sel.register(proc.stdout, selectors.EVENT_READ)
            with open(out_file, "rb") as out:
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise subprocess.TimeoutExpired(cmd, timeout)
                    ready = sel.select(min(left, 0.2))
                    _copy(out, captured, echo)
                    if not ready:
                        if proc.poll() is not None:
                            break
                        continue
                    chunk = os.read(proc.stdout.fileno(), 65536)
                    if not chunk:
                        break
                    console += chunk[: max(0, _CONSOLE_KEEP - len(console))]
                proc.wait(timeout=max(1.0, deadline - time.monotonic()))
                _copy(out, captured, echo)
        except subprocess.TimeoutExpired:
            _kill(proc)
            raise GuestError(f"the guest ran past {timeout:.0f} s and was killed; last output: "
                             + _tail(captured, console)) from None
        finally:
            sel.close()
            _kill(proc)
        seconds = time.monotonic() - started
        output = captured.decode("utf-8", "replace")
        if _FP_REGS_PANIC.encode() in console:
            raise GuestError(f"{kernel.path} ({kernel.version}) panics at boot on this CPU ({_FP_REGS_PANIC}); "
                             "run `hil guest setup` for a kernel that boots here")
        try:
            status = rc_file.read_text().strip()
        except OSError:
            raise GuestError("the guest stopped before the command finished; last output: "
                             + _tail(captured, console)) from None
        if not status.isdigit():
            raise GuestError(f"guest set-up failed (CAN modules or vcan); output: {_tail(b'', console, 8)}")
        return GuestResult(int(status), output, seconds)


_CONSOLE_KEEP = 1 << 20  #: bytes of the kernel's console kept for error messages
_MEM = re.compile(r"^[1-9][0-9]*[MG]$")


def _mem_mib(mem: str) -> int:
    return int(mem[:-1]) * (1024 if mem.endswith("G") else 1)


def _copy(src: Any, sink: bytearray, echo: Callable[[bytes], None] | None) -> None:
    chunk = src.read()
    if chunk:
        sink += chunk
        if echo is not None:
            echo(chunk)


def _tail(captured: bytes | bytearray, console: bytes | bytearray, n: int = 5) -> str:
    lines = [ln for ln in bytes(console).decode("utf-8", "replace").splitlines()
             if ln.strip() and not ln.startswith(_NOISE)]
    own = bytes(captured).decode("utf-8", "replace").splitlines()
    return " | ".join((own + lines)[-n:]) or "(nothing)"


def _die_with_parent() -> None:
    """In the kernel's process, before exec: SIGKILL when the harness dies (PR_SET_PDEATHSIG), so a guest never
    outlives the command that started it."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _kill(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
