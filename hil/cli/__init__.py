"""The `hil` command line: one subcommand per module, errors as `error: ...` and exit status 2."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from hil.errors import HilError
from hil.run import interrupts


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error format: one line, `error: ...`, exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"error: {self.prog}: {message} (see `{self.prog} --help`)\n")


#: every subcommand and the module under ``hil.cli`` that defines it (with ``add_subparser``). Only the
#: module of the command asked for is imported (all of them for ``hil --help``), so that ``hil ecu`` runs
#: without the plant's code: a real ECU knows nothing of the rig.
COMMANDS = {
    "run": "run", "plant": "node", "ecu": "node", "record": "record", "bus": "bus", "vcan": "bus",
    "check-log": "check_log", "faults": "faults", "soak": "soak", "calibrate": "calibrate", "paper": "paper",
    "bench": "bench", "campaign": "campaign", "guest": "guest", "export": "export",
    "diag": "diag",
}


class _Version(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked (it costs ~20 ms)."""

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            text = version("brake-hil")
        except PackageNotFoundError:  # run from a checkout that was never installed
            text = "not installed (run from a source tree)"
        print(f"hil (brake-hil) {text}")
        parser.exit(0)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or (``command`` given and known) the parser of that command's module only."""
    import importlib

    parser = _Parser(prog="hil", description="Brake-pressure HIL emulator over CAN.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--version", action=_Version, nargs=0, help="show the installed version and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    if command == "--version":  # nothing but the version: no subcommand's module is needed
        wanted = []
    else:
        wanted = [COMMANDS[command]] if command in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for module in wanted:
        importlib.import_module(f"hil.cli.{module}").add_subparser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), "--version" if argv == ["--version"] else None)
    interrupts.install()
    try:
        parser = build_parser(command)  # imports most of the package: a Ctrl-C here is an interrupt too
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        _ignore_further_interrupts()
        interrupts.forget_caught()
        print("interrupted", file=sys.stderr)
        return 130
    try:
        return int(args.func(args) or 0)
    except HilError as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _ignore_further_interrupts()
        interrupts.forget_caught()
        print("interrupted", file=sys.stderr)
        return 130


def _ignore_further_interrupts() -> None:
    """A second Ctrl-C while the first one is being handled (a terminal's double press, GNU timeout forwarding
    SIGINT to the group) must not break the way out: from here on the command only ends."""
    import signal

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except (ValueError, OSError):  # not the main thread
        pass


if __name__ == "__main__":
    sys.exit(main())
