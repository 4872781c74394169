"""`hil diag`: a UDS tester (ISO 14229-1 over ISO-TP) for the ECU on the bus; one action, one answer printed.

    hil diag --bus local -c 127.0.0.1:PORT read F195 wheel_pressures
    hil diag ... dtc [--mask 2F] | dtc --snapshot C1020-87 | clear [CODE|all]
    hil diag ... session default|extended | reset [hard|soft] | write DID VALUE... | raw 22 F1 95
    hil diag ... routine calibrate [--channels MASK] [--wait]

The client is :class:`hil.run.tester.Tester` (udsoncan over can-isotp). ``--json`` prints the answer as JSON;
``--functional`` sends to the functional address 0x7DF; ``--timeout S`` is the longest wait for an answer.
An NRC, silence and malformed input are one line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from hil.cli.common import bus_options, bus_spec, term_as_interrupt
from hil.errors import ConfigError

ACTIONS = ("read", "dtc", "clear", "session", "reset", "write", "routine", "raw")
_PHYSICAL_ONLY = ("write", "routine")


def _shared(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    p.add_argument("--functional", action="store_true",
                   help="send to the functional address (0x7DF, single frames) instead of the ECU's 0x740")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="seconds to wait for an answer (default: 2)")
    p.add_argument("--dbc", help="DBC file giving the diagnostic frame IDs (default: the packaged one)")
    bus_options(p)


_HELP = {
    "read": "ReadDataByIdentifier: DID ... (hex F195, 0x0102, or a name such as wheel_pressures), values with units",
    "dtc": "ReadDTCInformation: the DTCs by status mask [--mask 2F], or a freeze frame [--snapshot CODE]",
    "clear": "ClearDiagnosticInformation: [CODE|all]",
    "session": "DiagnosticSessionControl: default|extended",
    "reset": "ECUReset: [hard|soft]",
    "write": "WriteDataByIdentifier: DID VALUE... (in the extended session, read back)",
    "routine": "RoutineControl: calibrate [--channels MASK] [--wait|--results|--stop]",
    "raw": "HEX...: send request bytes, print the answer's bytes",
}


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("diag", help="UDS tester: read DIDs, DTCs and freeze frames, clear, session, reset, write, "
                                    "routines, raw requests", description=__doc__.split("\n\n")[0],
                       epilog="actions (`hil diag ACTION --help` for each):\n"
                              + "\n".join(f"  {k:8s} {v}" for k, v in _HELP.items()),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _shared(p)
    p.add_argument("action", choices=ACTIONS, metavar="ACTION", help=", ".join(ACTIONS))
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_diag, diag_parser=type(p))


def _action_parser(parser_class: type[argparse.ArgumentParser], action: str) -> argparse.ArgumentParser:
    """The action's own arguments, and the shared options again so that they may follow the action (parsed into
    the namespace of those before it: given twice, the later wins)."""
    a = parser_class(prog=f"hil diag {action}", description=_HELP[action])
    if action == "read":
        a.add_argument("dids", nargs="+", metavar="DID", help="hex (F195, 0x0102) or a name (wheel_pressures)")
    elif action == "dtc":
        a.add_argument("--mask", default="2F", metavar="HEX",
                       help="status mask in hex (default 2F: failed now, this cycle or since the clear, pending or "
                            "confirmed; FF: every DTC)")
        a.add_argument("--snapshot", metavar="CODE", help="the freeze frame (record 0x01) of one DTC: C1011-2A, "
                                                          "0x50112A or a name such as wheel1_stuck")
    elif action == "clear":
        a.add_argument("target", nargs="?", default="all", metavar="CODE|all", help="one DTC, or all (default)")
    elif action == "session":
        a.add_argument("name", choices=("default", "extended"))
    elif action == "reset":
        a.add_argument("kind", nargs="?", choices=("hard", "soft"), default="hard")
    elif action == "write":
        a.add_argument("did", metavar="DID")
        a.add_argument("values", nargs="+", metavar="VALUE", help="one per field, in its unit (e.g. mA/MPa then mA)")
    elif action == "routine":
        a.add_argument("routine", choices=("calibrate",))
        a.add_argument("--channels", metavar="MASK",
                       help="channel mask in hex, bit 0 channel 1 (default: every channel)")
        g = a.add_mutually_exclusive_group()
        g.add_argument("--wait", action="store_true", help="poll the results until it completes or fails")
        g.add_argument("--results", action="store_true", help="only ask for the results of the last run")
        g.add_argument("--stop", action="store_true", help="stop a running calibration")
        a.add_argument("--poll", type=float, default=0.5, metavar="S", help="with --wait: seconds between polls")
        a.add_argument("--max-wait", type=float, default=300.0, metavar="S",
                       help="with --wait: stop the routine after this long (default: 300)")
    else:
        a.add_argument("request", nargs="+", metavar="HEX", help="e.g. 22 F1 95")
    _shared(a)
    return a


def _seconds(value: float, option: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} {value}: give a positive number of seconds, e.g. {option} 2")
    return value


def _request(args: argparse.Namespace) -> Any:
    """Everything the action needs from the command line, checked before the bus is opened."""
    from ecu.dtc import ALL_DTCS
    from hil.run import tester as t

    if args.functional and args.action in _PHYSICAL_ONLY:
        raise ConfigError(f"hil diag {args.action} talks to one ECU: drop --functional (functional requests are for "
                          "read, dtc, clear, session, reset and raw)")
    if args.action == "read":
        return [t.parse_did(d) for d in args.dids]
    if args.action == "dtc":
        return (t.parse_byte(args.mask, "--mask"), None if args.snapshot is None else t.parse_dtc(args.snapshot))
    if args.action == "clear":
        return ALL_DTCS if args.target.lower() == "all" else t.parse_dtc(args.target)
    if args.action == "write":
        did = t.parse_did(args.did)
        return did, t.parse_values(did, args.values)
    if args.action == "routine":
        _seconds(args.poll, "--poll")
        _seconds(args.max_wait, "--max-wait")
        return None if args.channels is None else t.parse_byte(args.channels, "--channels")
    if args.action == "raw":
        return t.parse_hex(args.request)
    return None


@term_as_interrupt
def cmd_diag(args: argparse.Namespace) -> int:
    from hil.run import tester as t
    from hil.wire.dbcfile import load_database

    t.quiet_logs(getattr(args, "debug", False))
    _action_parser(args.diag_parser, args.action).parse_args(args.rest, namespace=args)
    req = _request(args)
    timeout = _seconds(args.timeout, "--timeout")
    db = load_database(args.dbc)
    names = ("DiagRequest", "DiagResponse", "DiagFunctionalRequest")
    try:
        ids = {n: db.get_message_by_name(n).frame_id for n in names}
    except KeyError as err:
        raise ConfigError(f"--dbc {args.dbc}: no frame {err}; the diagnostic frames are {', '.join(names)} "
                          "(the packaged DBC has them)") from None
    labels = {s.name: {int(k): str(v) for k, v in s.choices.items()}
              for m in db.messages for s in m.signals if s.choices}
    spec = bus_spec(args, may_start_broker=False)  # a tester joins a bus, it never starts one
    where = " ".join(str(spec.kwargs[k]) for k in ("interface", "channel") if k in spec.kwargs) or \
        "python-can's configured bus"
    out: Any
    with t.Tester(spec.kwargs, ids, functional=args.functional, timeout=timeout,
                  connect_timeout=args.connect_timeout, where=where, labels=labels) as tester:
        if args.action == "read":
            out = {"dids": tester.read(req)}
        elif args.action == "dtc":
            mask, code = req
            out = tester.dtcs(mask) if code is None else tester.snapshot(code)
        elif args.action == "clear":
            out = tester.clear(req)
        elif args.action == "session":
            out = tester.session(0x03 if args.name == "extended" else 0x01)
        elif args.action == "reset":
            out = tester.reset(0x01 if args.kind == "hard" else 0x03)
        elif args.action == "write":
            out = tester.write(*req)
        elif args.action == "routine":
            out = _routine(tester, args, req)
        else:
            out = tester.raw(req)
    print(json.dumps(out, indent=2) if args.json else _text(args.action, out), flush=True)
    if args.action == "raw" and "nrc" in out:
        raise t.NegativeResponseError(int(out["nrc"], 16), f"the request {out['request']}")
    missing = [d["did"] for d in out.get("dids", []) if d.get("supported") is False]
    if missing:
        print(f"the ECU does not support DID {', '.join(missing)} (left out of its answer)", file=sys.stderr)
        return 1
    return 0


def _routine(tester: Any, args: argparse.Namespace, mask: int | None) -> dict[str, Any]:
    from hil.run import tester as t

    if args.results:
        return tester.routine(3)  # allowed in the default session
    if args.stop:
        with tester.extended(restore=False):
            return tester.routine(2)
    # the routine runs only while the extended session lasts: without --wait the session is left to S3
    with tester.extended(restore=args.wait):
        try:
            started = tester.routine(1, mask)
        except t.NegativeResponseError as err:
            if err.nrc != 0x22:
                raise
            raise t.NegativeResponseError(0x22, "the calibration's start: the ECU calibrates only while no braking "
                                                "demand stands (every PressureDemand 0); bring the rig to rest, "
                                                "e.g. `hil plant --scenario calibration`, and start again") from None
        if not args.wait:
            return {**started, "note": "the extended session ends 5 s after the last request and stops the routine: "
                                       "keep it with --wait (TesterPresent) or poll `routine calibrate --results`"}
        say = (lambda line: None) if args.json else (lambda line: print(line, file=sys.stderr, flush=True))
        say(f"routine {started['rid']} {started['name']} {started['state']}; polling every {args.poll:g} s")
        return tester.routine_wait(args.poll, args.max_wait, say)


# --- text -------------------------------------------------------------------------------------------------------
def _value(v: dict[str, Any], f: Any = None) -> str:
    """One field as text, with the decimals of its resolution when its table entry ``f`` is known."""
    from hil.run.tester import decimals

    if v["value"] is None:
        return f"{v['name']} n/a"
    d = None if f is None else decimals(f)
    shown = f"{v['value']:.6g}" if f is not None and d is None else f"{v['value']:.{d}f}" if d else str(v["value"])
    label = f" ({v['label']})" if "label" in v else ""
    unit = f" {v['unit']}" if v["unit"] else ""
    return f"{v['name']} {shown}{unit}{label}"


def _did(d: dict[str, Any], indent: str = "") -> list[str]:
    from hil.run.tester import DID_BY_NUMBER

    head = f"{indent}{d['did']} {d['name'] or '(unknown DID)'}"
    if d.get("supported") is False:
        return [f"{head}: not supported by the ECU"]
    if "value" in d:
        return [f'{head}: "{d["value"]}"']
    if "raw" in d:
        return [f"{head}: {d['raw']}"]
    fields = DID_BY_NUMBER[int(d["did"], 16)].fields
    if len(d["values"]) == 1:
        return [f"{head}: {_value(d['values'][0], fields[0])}"]
    return [f"{head}:"] + [f"{indent}  {_value(v, f)}" for v, f in zip(d["values"], fields)]


def _dtc(e: dict[str, Any]) -> list[str]:
    return [f"{e['display']}  {e['name'] or '?'}  status {e['status']}", f"  {e['text']}",
            f"  status bits: {', '.join(e['status_bits']) or 'none set'}"]


def _results(res: list[dict[str, Any]]) -> list[str]:
    """The routine's result fields grouped by the channel number their names end with (slope1, offset1...)."""
    from hil.run.tester import CALIBRATE

    by_channel: dict[str, list[str]] = {}
    for v, f in zip(res, CALIBRATE.results):
        base = v["name"].rstrip("0123456789")
        shown = None if v["value"] is None else _value({**v, "name": base}, f)
        by_channel.setdefault(v["name"][len(base):], []).append(shown or "")
    return [f"  channel {ch}: {', '.join(vals) if all(vals) else 'not measured'}" for ch, vals in by_channel.items()]


def _text(action: str, out: dict[str, Any]) -> str:
    lines: list[str] = []
    if action == "read":
        for d in out["dids"]:
            lines += _did(d)
    elif action == "dtc" and "snapshots" in out:
        lines += _dtc(out)
        if not out["snapshots"]:
            lines.append("  no freeze frame stored (the DTC has not failed since the last clear)")
        for record in dict.fromkeys(s["record"] for s in out["snapshots"]):
            lines.append(f"  freeze frame (snapshot record {record}):")
            for s in out["snapshots"]:
                if s["record"] == record:
                    lines += _did(s, indent="    ")
    elif action == "dtc":
        n = len(out["dtcs"])
        lines.append(f"{n} DTC(s) with status & {out['mask']} (the ECU supports the status bits "
                     f"{out['availability_mask']})")
        for e in out["dtcs"]:
            lines += _dtc(e)
    elif action == "clear":
        lines.append(f"cleared {'all DTCs' if out['cleared'] == 'all' else out['cleared']} (group {out['group']})")
    elif action == "session":
        timing = "" if out["p2_server_max_ms"] is None else \
            f" (P2server_max {out['p2_server_max_ms']} ms, P2*server_max {out['p2_star_server_max_ms']} ms)"
        lines.append(f"the ECU is in the {out['session']} session{timing}")
        if out["session"] != "default":
            lines.append("it returns to the default session 5 s after the last request (S3server)")
    elif action == "reset":
        lines.append(f"ECUReset {out['reset']} accepted: the ECU restarts (new operation cycle, default session)")
    elif action == "write":
        lines += ["written; the ECU reads back:"] + _did(out["written"], indent="  ")
    elif action == "routine":
        lines.append(f"routine {out['rid']} {out['name']}: {out['state']}")
        lines += _results(out.get("results", []))
        if "note" in out:
            lines.append(out["note"])
    else:
        lines.append(out["response"] if out["response"] is not None else
                     "no response (the suppressPosRspMsgIndicationBit is set: none expected)")
    return "\n".join(lines)
