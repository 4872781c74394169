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
cd {cwd} && {command}
echo $? > {rc}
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
    echo: Callable[[str], None] | None = None,
    check_kernel: bool = True,
) -> GuestResult:
    """Run ``argv`` in a fresh guest; its stdout and stderr go to the guest's console, returned (and echoed).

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
    with tempfile.TemporaryDirectory(prefix="hil-guest-") as tmp:
        rc_file = Path(tmp) / "rc"
        init = Path(tmp) / "init"
        init.write_text(_INIT.format(
            path=shlex.quote(path),
            modules=" ".join(shlex.quote(str(kernel.modules / "kernel" / m)) for m in CAN_MODULES),
            interfaces=" ".join(shlex.quote(i) for i in interfaces),
            exports="\n".join(f"export {k}={shlex.quote(v)}" for k, v in environ.items() if _SAFE_KEY.match(k)),
            cwd=shlex.quote(str(cwd or Path.cwd())),
            command=" ".join(shlex.quote(a) for a in argv) + " </dev/null 2>&1",
            rc=shlex.quote(str(rc_file)),
        ))
        init.chmod(0o755)
        cmd = [str(kernel.path), f"mem={mem}", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "rw",
               f"init={init}", "quiet", "con=null", "con0=fd:0,fd:1"]
        started = time.monotonic()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True, env={"PATH": "/usr/bin:/bin", "TMPDIR": tmp, "HOME": tmp})
        lines: list[str] = []
        deadline = started + timeout
        assert proc.stdout is not None
        try:
            import selectors

            sel = selectors.DefaultSelector()
            sel.register(proc.stdout, selectors.EVENT_READ)
            buf = b""
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise subprocess.TimeoutExpired(cmd, timeout)
                if not sel.select(min(left, 1.0)):
                    if proc.poll() is not None:
                        break
                    continue
                chunk = os.read(proc.stdout.fileno(), 65536)
                if not chunk:
                    break
                buf += chunk
                *done, buf = buf.split(b"\n")
                for raw in done:
                    line = raw.decode("utf-8", "replace").rstrip("\r")
                    lines.append(line)
                    if echo is not None and not line.startswith(_NOISE):
                        echo(line)
            proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _kill(proc)
            raise GuestError(f"the guest ran past {timeout:.0f} s and was killed; last output: "
                             + " | ".join(lines[-5:])) from None
        finally:
            _kill(proc)
        seconds = time.monotonic() - started
        output = "\n".join(lines)
        if _FP_REGS_PANIC in output:
            raise GuestError(f"{kernel.path} ({kernel.version}) panics at boot on this CPU ({_FP_REGS_PANIC}); "
                             "run `hil guest setup` for a kernel that boots here")
        try:
            status = rc_file.read_text().strip()
        except OSError:
            raise GuestError("the guest stopped before the command finished; last output: "
                             + " | ".join(lines[-5:])) from None
        if not status.isdigit():
            raise GuestError(f"guest set-up failed (CAN modules or vcan); output: {' | '.join(lines[-8:])}")
        return GuestResult(int(status), output, seconds)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
