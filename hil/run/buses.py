"""Which bus a command opens: the CLI's bus options resolved to python-can keyword arguments, and opening it."""

from __future__ import annotations

import errno
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from hil.bus import local as localbus
from hil.errors import BusError, ConfigError

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    pass


VCAN_SYS = Path("/sys/class/net/vcan0")


@dataclass
class BusSpec:
    """How to open the run's bus: keyword arguments for ``can.Bus`` and whether a broker must be started."""

    kind: str  # "local", "socketcan", "python-can", "virtual"
    kwargs: dict[str, Any] = field(default_factory=dict)
    start_broker: bool = False

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v for k, v in self.kwargs.items() if k != "preserve_timestamps"}}

    def text(self) -> str:
        """The bus in a few words, for messages: ``local bus 127.0.0.1:29536``, ``socketcan vcan0``, ..."""
        kw = self.kwargs
        if self.kind == "local":
            return f"local bus {kw.get('channel', '(its own broker)')}"
        extra = "".join(f", {k} {v}" for k, v in kw.items() if k not in ("interface", "channel",
                                                                         "preserve_timestamps"))
        return f"{kw.get('interface', 'python-can default interface')} {kw.get('channel', '')}".rstrip() + extra


def resolve_bus(
    mode: str = "auto",
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    *,
    may_start_broker: bool = True,
) -> BusSpec:
    """Turn the CLI's bus options into a :class:`BusSpec`; raise ConfigError saying how to fix bad ones.

    ``auto``: an explicit ``-i`` means python-can; a ``HOST:PORT`` channel means the local bus; else
    socketcan on vcan0 if ``/sys/class/net/vcan0`` exists, else the local bus (a broker started for the run).
    """
    if bitrate is not None and bitrate <= 0:
        raise ConfigError(f"bitrate {bitrate} must be positive, e.g. -b 500000")
    if mode not in ("auto", "local", "python-can"):
        raise ConfigError(f"--bus {mode!r}: choose auto, local or python-can")
    looks_local = channel is not None and ":" in channel
    mode_given = mode
    if interface is not None and interface not in can.interfaces.VALID_INTERFACES | {localbus.INTERFACE}:
        import difflib

        near = difflib.get_close_matches(interface, sorted(can.interfaces.VALID_INTERFACES), n=1)
        raise ConfigError(f"-i {interface}: python-can has no such interface"
                          + (f" (did you mean {near[0]}?)" if near else "")
                          + "; e.g. socketcan, pcan, kvaser, vector, hil-local")
    if mode == "auto":
        if interface is not None:
            mode = "python-can"
        elif looks_local:
            mode = "local"
        elif VCAN_SYS.exists():
            return BusSpec("socketcan", _kw("socketcan", channel or "vcan0", bitrate))
        else:
            mode = "local"
    if mode == "local":
        if interface not in (None, localbus.INTERFACE):
            raise ConfigError(
                f"--bus local uses the hil-local interface, not -i {interface}; "
                "drop -i or use --bus python-can"
            )
        if channel is not None:
            localbus.parse_channel(channel)  # raises ConfigError with the fix
            return BusSpec("local", _kw(localbus.INTERFACE, channel, None))
        if not may_start_broker:
            given = "--bus local needs the broker's channel" if mode_given == "local" else \
                "no vcan0 here and no local bus given"
            raise ConfigError(
                f"{given}: start one with `hil bus` and pass "
                "--bus local -c 127.0.0.1:PORT (the channel it prints), or -i/-c for a real interface"
            )
        return BusSpec("local", {"interface": localbus.INTERFACE}, start_broker=True)
    if interface == "virtual":
        raise ConfigError(
            "python-can's virtual interface works inside one process only; "
            "use --lockstep for a virtual-bus run"
        )
    if interface == localbus.INTERFACE and channel is not None:
        localbus.parse_channel(channel)  # as for --bus local: a malformed channel is refused now, not retried
    return BusSpec("python-can", _kw(interface, channel, bitrate))


def _kw(interface: str | None, channel: str | None, bitrate: int | None) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    if interface is not None:
        kw["interface"] = interface
    if channel is not None:
        kw["channel"] = channel
    if bitrate is not None:
        kw["bitrate"] = bitrate
    return kw


def open_bus(kwargs: dict[str, Any], connect_timeout: float = 0.0) -> can.BusABC:
    """``can.Bus(**kwargs)``, python-can's errors mapped to :class:`BusError` with a hint how to fix.

    ``connect_timeout`` > 0: keep retrying a bus that cannot be opened yet (``hil bus`` still starting, a
    container coming up) for that many seconds, saying once on stderr that it waits.
    """
    import sys

    if not (math.isfinite(connect_timeout) and connect_timeout >= 0):
        raise ConfigError(f"--connect-timeout {connect_timeout} must be a number of seconds >= 0")
    if kwargs.get("interface") == localbus.INTERFACE and localbus.INTERFACE not in can.interfaces.BACKENDS:
        localbus.register()  # not installed (a source tree): the entry point that names hil-local is missing
    t0 = time.monotonic()
    deadline = t0 + connect_timeout
    said = False
    while True:
        try:
            return can.Bus(**kwargs)
        except (can.CanError, NotImplementedError, ValueError, OSError) as err:
            shown = ", ".join(f"{k}={v!r}" for k, v in kwargs.items()) or "python-can's configuration"
            # a kernel without CAN (EAFNOSUPPORT) will not grow it while we wait; a bus still starting may come up
            retry = (isinstance(err, (can.CanInitializationError, OSError)) and time.monotonic() < deadline
                     and getattr(err, "errno", None) != errno.EAFNOSUPPORT
                     and "Address family not supported" not in str(err))
            if not retry:
                tried = time.monotonic() - t0
                waited = f" (tried for {tried:.1f} s)" if said else ""
                raise BusError(
                    f"cannot open the CAN bus ({shown}){waited}: {err}; "
                    "check -i/-c/-b, that the bus (e.g. `hil bus`) is up, the driver, or python-can's config file"
                ) from err
            if not said:
                print(f"waiting up to {connect_timeout:g} s for the bus ({shown}): {err}", file=sys.stderr,
                      flush=True)
                said = True
            time.sleep(0.2)
