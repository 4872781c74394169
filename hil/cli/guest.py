"""`hil guest`: SocketCAN where the host has none, in a user-mode Linux guest (see :mod:`hil.guest`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.errors import ConfigError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("guest", help="run a command where vcan0/vcan1 exist, in a user-mode Linux guest")
    gsub = p.add_subparsers(dest="guest_command", required=True)
    s = gsub.add_parser("setup", help="install a user-mode Linux kernel that boots on this host (from Debian)")
    s.add_argument("--dir", help="install directory (default: $HIL_UML_DIR or ~/.cache/hil/uml)")
    s.add_argument("--suite", default=None, help="Debian suite to take it from (default: testing)")
    s.add_argument("--mirror", default=None, help="Debian mirror (default: http://deb.debian.org/debian)")
    s.add_argument("--force", action="store_true", help="install even if a kernel that boots is already here")
    s.set_defaults(func=cmd_setup)
    c = gsub.add_parser("check", help="say which kernel would be used, or why none can")
    c.set_defaults(func=cmd_check)
    r = gsub.add_parser("run", help="boot a guest, run COMMAND in the current directory, exit with its status")
    r.add_argument("--timeout", type=float, default=900.0, help="seconds before the guest is killed")
    r.add_argument("--mem", default="2G", help="guest memory (default: 2G)")
    r.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    r.set_defaults(func=cmd_run)


def cmd_setup(args: argparse.Namespace) -> int:
    from hil.guest import fetch, uml

    if not args.force:
        kernel, _ = uml.find_kernel()
        if kernel is not None:
            print(f"{kernel.path} ({kernel.version}) boots here; nothing to do (--force to reinstall)")
            return 0
    path = fetch.install(Path(args.dir) if args.dir else None, suite=args.suite or fetch.DEFAULT_SUITE,
                         mirror=args.mirror or fetch.DEFAULT_MIRROR)
    kernel = uml.kernel_at(path)
    why = "no CAN modules beside it" if kernel is None else uml.probe(kernel)
    if why is not None:
        print(f"error: installed {path}, but it does not boot here: {why}", file=sys.stderr)
        return 1
    print(f"{path} ({kernel.version if kernel else '?'}) boots here")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from hil.guest import uml

    kernel, reasons = uml.find_kernel()
    for why in reasons:
        print(f"passed over: {why}", file=sys.stderr)
    if kernel is None:
        print("no guest can run here; `hil guest setup` installs a kernel that boots", file=sys.stderr)
        return 1
    print(f"{kernel.path} {kernel.version} (modules {kernel.modules})")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from hil.guest import uml

    command = list(args.command)
    if command[:1] == ["--"]:
        command = command[1:]
    if not command:
        raise ConfigError("hil guest run: give the command after --, e.g. hil guest run -- candump -L vcan0")
    import math

    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError(f"--timeout {args.timeout}: must be a positive, finite number of seconds")

    def echo(chunk: bytes) -> None:
        sys.stdout.buffer.write(chunk)
        sys.stdout.buffer.flush()

    res = uml.run(command, timeout=args.timeout, mem=args.mem, echo=echo)
    print(f"guest: exit {res.returncode} after {res.seconds:.1f} s", file=sys.stderr)
    return res.returncode
