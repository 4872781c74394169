"""`hil bus` (the local loopback broker) and `hil vcan` (how to create vcan0)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil.cli.common import term_as_interrupt
from hil.errors import BusError, ConfigError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("bus", help="start the local loopback bus broker and print its channel string")
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: chosen by the OS)")
    p.add_argument("--latency", action="store_true", help="measure one-way latency at 1000 frames/s and exit")
    p.set_defaults(func=cmd_bus)

    p = sub.add_parser("vcan", help="print (or with --apply, run) the commands that create vcan0")
    p.add_argument("--apply", action="store_true", help="run them (needs root and a kernel with vcan)")
    p.set_defaults(func=cmd_vcan)


VCAN_COMMANDS = ("modprobe vcan", "ip link add dev vcan0 type vcan", "ip link set up vcan0")


@term_as_interrupt
def cmd_bus(args: argparse.Namespace) -> int:
    from hil.analysis.buslatency import measure_latency
    from hil.bus.broker import Broker

    if args.latency:
        if args.port:
            raise ConfigError(f"--port {args.port} with --latency: the measurement runs a broker of its own on a "
                              "port the OS chooses; drop --port")
        print(json.dumps(measure_latency(), indent=2))
        return 0
    if not 0 <= args.port < 65536:
        raise ConfigError(f"--port {args.port} must be 0 (let the OS choose) or 1..65535")
    broker = Broker(port=args.port)
    try:  # from the first line printed on, a stop (Ctrl-C, SIGTERM) is the normal end of a bus
        print(broker.channel, flush=True)
        print(
            f"local bus on {broker.channel}; use --bus local -c {broker.channel}; Ctrl-C to stop",
            file=sys.stderr,
        )
        broker.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        broker.stop()
    print(json.dumps(broker.stats), file=sys.stderr)
    return 0


def cmd_vcan(args: argparse.Namespace) -> int:
    if not args.apply:
        for line in VCAN_COMMANDS:
            print(line)
        return 0
    if os.geteuid() != 0:
        raise ConfigError(
            "--apply needs root; run `sudo hil vcan --apply`, or run the printed commands yourself"
        )
    if Path("/sys/class/net/vcan0").exists():
        print("vcan0 already exists", file=sys.stderr)
        return 0
    no_vcan = (
        "this kernel has no vcan module (CONFIG_CAN_VCAN); "
        "use the local bus instead (`hil run` picks it when vcan0 is absent)"
    )
    for line in VCAN_COMMANDS:
        tool, *rest = line.split()
        exe = shutil.which(tool)
        if exe is None:
            if tool == "modprobe":  # vcan may be built into the kernel: let `ip link add` decide
                continue
            raise BusError(f"`{tool}` not found; install iproute2 (the `ip` command)")
        res = subprocess.run([exe, *rest], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            msg = " ".join((res.stderr or res.stdout).split())
            if tool == "modprobe" or "Unknown device type" in msg or "not supported" in msg.lower():
                raise BusError(f"`{line}` failed ({msg}): {no_vcan}")
            raise BusError(f"`{line}` failed: {msg}")
    print("vcan0 is up", file=sys.stderr)
    return 0
