"""`hil plant` (the rig: plant emulator and sequencer) and `hil ecu` (the ECU alone), one process each."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from hil.cli.common import (
    MAX_CHANNELS,
    bus_options,
    bus_spec,
    dbc_path,
    gains_from_args,
    list_scenarios,
    node_fault_schedule,
    param_options,
    pick_controllers,
    positive_duration,
    scenario_from_args,
    scenario_options,
    table_from_args,
    term_as_interrupt,
)
from hil.errors import BusError, ConfigError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("plant", help="the rig: plant emulator and scenario sequencer (demand on the bus)")
    scenario_options(p, "scenario seconds to run, counted from the scenario start (default: the scenario's)")
    p.add_argument("--start", choices=("ecu", "now"), default="ecu",
                   help="ecu: start the scenario clock at the first valid EcuStatusA (default); now: at once")
    p.add_argument("--list-scenarios", action="store_true", help="list the built-in scenarios and exit")
    p.add_argument("--faults", metavar="FILE", help="fault schedule (TOML/YAML); the plant side's faults apply")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time with `hil ecu --lockstep` (and `hil record --lockstep`) on the same bus")
    p.add_argument("--wait-recorder", action="store_true",
                   help="with --lockstep: also wait for `hil record --lockstep` each period (a log without loss)")
    p.add_argument("--sync-timeout", type=float, default=30.0,
                   help="with --lockstep: seconds to wait for the other side's sync frame (default: 30)")
    bus_options(p)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("ecu", help="the ECU alone on a bus: tracks the BrakePressureDemand it receives")
    p.add_argument("--controller", default="smc-lpd", help="controller name (default: smc-lpd)")
    p.add_argument("--channels", type=int, default=4, help="valve channels the ECU drives, 1..4 (default: 4)")
    p.add_argument("--table", metavar="TABLE.json",
                   help="calibration table from `hil calibrate` (default: the packaged nominal table)")
    param_options(p)
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc); checked before anything runs")
    p.add_argument("--duration", type=float, help="seconds to run (default: until Ctrl-C)")
    p.add_argument("--faults", metavar="FILE", help="fault schedule (TOML/YAML); the ECU side's faults apply")
    p.add_argument("--zero-window", type=float, default=0.2, metavar="S",
                   help="seconds of PlantPressures at the rig's standstill from which each sensor's zero is learnt "
                        "(default 0.2; 0: no zero learning)")
    p.add_argument("--no-monitors", action="store_true",
                   help="hil ecu: turn the model-based sensor monitors off (docs/diagnostics.md), e.g. for a rig "
                        "whose valves do not follow eq (21); the range checks and the DTCs stay")
    p.add_argument("--no-diagnostics", action="store_true",
                   help="hil ecu: no UDS server and no DTCs (the ECU then ignores 0x740/0x7DF)")
    p.add_argument("--no-fifo", action="store_true", help="do not ask for SCHED_FIFO (same as HIL_NO_FIFO=1)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time, paced by `hil plant --lockstep`'s sync frames; ends with the rig's run")
    p.add_argument("--sync-timeout", type=float, default=30.0,
                   help="with --lockstep: seconds to wait for the other side's sync frame (default: 30)")
    bus_options(p)
    p.set_defaults(func=cmd_ecu)


def _run_node(role: str, args: argparse.Namespace) -> int:
    from hil.nodes import EcuNode
    from hil.run.buses import open_bus
    from hil.run.rt import PeriodicLoop
    from hil.sim.kernel import Schedule
    from hil.wire.codec import Codec, load_database

    node: Any
    if role == "plant":
        if args.list_scenarios:
            return list_scenarios()
        sc = scenario_from_args(args)
        duration = positive_duration(args.duration, sc.duration)
        controllers: list[str] = []
    else:
        controllers = pick_controllers(args.controller, allow_all=False)
        duration = positive_duration(args.duration, None)
        if not 1 <= args.channels <= MAX_CHANNELS:
            raise ConfigError(f"--channels {args.channels}: the DBC carries 1..{MAX_CHANNELS}, e.g. --channels 3")
        params = gains_from_args(args, controllers)
        table, table_source = table_from_args(args, args.channels)
        if not (math.isfinite(args.zero_window) and 0.0 <= args.zero_window <= 10.0):
            raise ConfigError(f"--zero-window {args.zero_window}: give 0 (no zero learning) to 10 seconds, "
                              "e.g. --zero-window 0.2")
    dbc = dbc_path(args)
    faults = node_fault_schedule(args, dbc, role, sc.channels if role == "plant" else None)
    spec = bus_spec(args, may_start_broker=False)
    codec = Codec(load_database(dbc))
    if getattr(args, "wait_recorder", False) and not args.lockstep:
        raise ConfigError("--wait-recorder is for --lockstep runs; add --lockstep or drop it")
    if args.lockstep:
        if faults is not None:
            raise ConfigError("--faults with --lockstep is not supported yet; drop one of them")
        if role == "ecu" and duration is not None:
            raise ConfigError("hil ecu --lockstep runs as long as the rig's run; drop --duration")
        return _lockstep_node(role, args, spec, codec, sc if role == "plant" else None,
                              duration, None if role == "plant" else (controllers[0], table, params))
    from hil.run.faultbus import FaultBus, SensorFaults
    from hil.run.faults import InjectionLog

    bus_faults = faults.for_bus(role, codec) if faults is not None else []
    inj = InjectionLog()
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as raw_bus:
        bus: Any = FaultBus(raw_bus, bus_faults, codec, inj, role) if bus_faults else raw_bus
        if role == "plant":
            from hil.nodes.rig import PlantNode

            node = PlantNode(bus, codec, sc, start=args.start, duration=duration)
            if faults is not None and faults.sensor():
                node.sensor_hook = SensorFaults(faults.sensor(), inj, faults.seed)
            period = Schedule.from_codec(codec).tick
            what = (f"rig: scenario {sc.name!r} ({sc.channels} channel(s), {duration:g} s"
                    f"{', starts when the ECU is on the bus' if args.start == 'ecu' else ''})")
        else:
            node = EcuNode(bus, codec, args.channels, controllers[0], table=table, table_source=table_source,
                           zero_window_s=args.zero_window, monitor=not args.no_monitors,
                           diagnostics=not args.no_diagnostics, params=params)
            from hil.run.settings import FRESH_WAIT_S

            node.fresh_wait_s = FRESH_WAIT_S
            period = Schedule.from_codec(codec).ecu_period
            what = f"ecu: {controllers[0]}, {args.channels} channel(s), table: {node.table_source}"
        node.hand_over = node.peer_waits_for()  # real time: the relay passes those frames on at once
        loop = PeriodicLoop(period, name=role)
        print(f"{what}; on {spec.text()}; Ctrl-C to stop", file=sys.stderr, flush=True)
        fbus = bus if isinstance(bus, FaultBus) else None

        from hil.bus.local import dead_reason

        gone: list[str] = []

        def work(k: int, t: float) -> None:
            if fbus is not None:
                fbus.advance(t)
            node.step(t)
            if k % 10 == 0:
                reason = dead_reason(raw_bus)  # the local bus gave up reconnecting (None on other interfaces)
                if reason is not None:
                    gone.append(reason)

        ticks = None
        if role == "ecu" and duration is not None:
            ticks = int(round(duration / period))
        def on_start(start_ns: int) -> None:  # the node's time 0 is the loop's first deadline, in wall time
            node.epoch = inj.epoch = time.time() - (time.perf_counter_ns() - start_ns) * 1e-9

        interrupted = False
        try:
            loop.run(work, ticks=ticks, on_start=on_start,
                     should_stop=(lambda: bool(gone) or node.finished) if role == "plant" else (lambda: bool(gone)),
                     idle=node.prefetch if role == "ecu" else None)  # the ECU takes frames as they come
        except KeyboardInterrupt:
            interrupted = True
        stats: dict[str, Any] = loop.stats()
        stats["node"] = dict(node.stats)
        stats["e2e"] = node.e2e_summary()
        stats["safety"] = node.safety()
        if role == "plant":
            t_sc = node.scenario_time()
            stats["scenario"] = {"name": sc.name, "source": sc.source, "duration_s": duration,
                                 "started": node.start_tick is not None, "demand_used": max(sc.demand.values) > 0,
                                 "scenario_time_s": None if t_sc is None else round(t_sc, 6),
                                 "completed": bool(node.finished), "interrupted": interrupted}
        else:
            stats["table"] = node.table_source
            stats["params"] = params
        if inj.records:
            stats["injections"] = len(inj.records)
        link = getattr(raw_bus, "link_stats", None)
        if callable(link):
            stats["bus_link"] = link()
    print(json.dumps(stats, indent=2))
    if gone:
        raise BusError(gone[0])
    problems = _own_problems(role, stats)
    for p in problems:  # what the node's own report shows went wrong: said, not only left in the JSON
        print(f"problem: {p}", file=sys.stderr)
    outages = int(stats.get("bus_link", {}).get("outages", 0) or 0)
    if outages:
        print(f"the bus was lost {outages} time(s) for {stats['bus_link'].get('outage_s', 0):.3f} s in all; "
              "frames were not sent meanwhile (see bus_link)", file=sys.stderr)
    if role == "plant" and not node.finished:
        why = "it never started (no valid EcuStatusA seen)" if node.start_tick is None else \
            f"stopped at scenario time {node.scenario_time():.3f} s of {duration:g} s"
        print(f"problem: scenario {sc.name!r} did not complete: {why}", file=sys.stderr)
        return 1
    return 1 if outages or problems else 0


def _own_problems(role: str, stats: dict[str, Any]) -> list[str]:
    """What a node's own report shows of a run that went wrong, by ``hil run``'s limits (:mod:`hil.run.verdict`):
    the rig's valves de-energised for command timeouts (in a scenario with a demand), ECU frames the rig received
    lost, repeated or out of sequence (a second ECU), more than 0.5 % of a loop's deadlines missed (the limit
    ``hil run`` applies to the plant's); an ECU that never left init."""
    from hil.run.verdict import BAD_E2E, MAX_OVERRUN_FRACTION

    out = []
    who = "rig" if role == "plant" else "ECU"
    if role == "plant" and (stats.get("scenario") or {}).get("demand_used", True):
        # (a scenario without demand, the calibration rig's, has nothing to control: its calibrator leaves when
        # done, and the valves it leaves de-energised are no fault of the run)
        safety = stats.get("safety", {})
        if safety.get("timeouts"):
            out.append(f"the rig de-energised valves {safety['timeouts']} time(s) for a command timeout (no valid "
                       f"ValveCommand within {safety.get('command_timeout_ms', 0):g} ms: the ECU stopped, or its "
                       "frames were lost)")
        never = [str(ch + 1) for ch, off in enumerate(safety.get("timed_out", [])) if off]
        if never and (stats.get("scenario") or {}).get("started"):
            out.append(f"valve(s) {', '.join(never)} ended the run de-energised, without valid commands (no ECU "
                       "ran, the ECU stopped, or it runs fewer --channels than the rig has)")
    elif stats.get("safety", {}).get("state") == 0:
        errors = int(stats.get("node", {}).get("rx_decode_errors", 0) or 0)
        why = (f"{errors} frames could not be decoded: is the rig's DBC this one (--dbc)?" if errors else
               "no rig's valid PlantPressures and demand came")
        out.append(f"the ECU never left init: {why}")
    for message, block in (stats.get("e2e") or {}).items() if role == "plant" else ():
        # (the ECU's are not judged: an ECU serving one rig after another sees each new rig's counters start
        # again, which its receivers count as a sequence error; the log, judged by `hil check-log`, tells)
        bad = {k: v for k, v in (block.get("counts") or {}).items() if k in BAD_E2E and v}
        if bad:
            shown = ", ".join(f"{k} {v}" for k, v in bad.items())
            out.append(f"the {who} received {message} with {shown} (frames lost, or a second sender of them)")
    over, ticks = int(stats.get("overruns", 0) or 0), int(stats.get("ticks", 0) or 0)
    if over > MAX_OVERRUN_FRACTION * (ticks + over):
        out.append(f"the {who} missed {over} of its {ticks + over} deadlines, ran {ticks} (limit "
                   f"{MAX_OVERRUN_FRACTION:.1%})")
    return out


def _lockstep_node(role: str, args: argparse.Namespace, spec: Any, codec: Any, sc: Any, duration: float | None,
                   ecu: tuple[str, Any, Any] | None) -> int:
    """``hil plant/ecu --lockstep``: the node paced by the sync frames of :mod:`hil.run.busstep`."""
    from hil.run.buses import open_bus
    from hil.run.busstep import Link, ecu_lockstep, plant_lockstep
    from hil.sim.kernel import Schedule

    sched = Schedule.from_codec(codec)
    node: Any
    import math

    import can

    from hil.wire.dbcfile import dbc_fingerprint

    if not (math.isfinite(args.sync_timeout) and args.sync_timeout > 0):
        raise ConfigError(f"--sync-timeout {args.sync_timeout}: give a positive, finite number of seconds, e.g. 30")
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as raw:
        link = Link(raw, sched.tick, timeout=args.sync_timeout, every=sched.every,
                    fingerprint=dbc_fingerprint(args.dbc), role="rig" if role == "plant" else "ecu")
        nbus = link.bus()
        try:
            if role == "plant":
                from hil.nodes.rig import PlantNode

                assert duration is not None
                node = PlantNode(nbus, codec, sc, start_tick=0)
                print(f"rig (lockstep): scenario {sc.name!r}, {duration:g} s simulated; waits for `hil ecu "
                      f"--lockstep` on {spec.text()}", file=sys.stderr, flush=True)
                ticks = sched.ticks(sc.node_time(duration))
                plant_lockstep(link, lambda k, t: node.step(t), ticks, sched.every, wait_recorder=args.wait_recorder,
                               finish=node.send_end)
                count = {"ticks": node.ticks}
            else:
                from hil.nodes import EcuNode

                assert ecu is not None
                controller, table, params = ecu
                node = EcuNode(nbus, codec, args.channels, controller, table=table, params=params,
                               zero_window_s=args.zero_window, monitor=not args.no_monitors,
                               diagnostics=not args.no_diagnostics)
                print(f"ecu (lockstep): {controller}, {args.channels} channel(s); waits for `hil plant "
                      f"--lockstep` on {spec.text()}", file=sys.stderr, flush=True)
                count = {"steps": ecu_lockstep(link, lambda j, t: node.step(t), sched.every)}
        except can.CanError as err:
            raise BusError(f"lockstep: the bus failed: {err}") from err
        finally:
            nbus.shutdown()
    stats: dict[str, Any] = {"mode": "lockstep", **count, "node": dict(node.stats), "e2e": node.e2e_summary(),
                             "safety": node.safety(), "link": link.report()}
    if role == "plant":
        stats["scenario"] = {"name": sc.name, "started": True, "demand_used": max(sc.demand.values) > 0}
    print(json.dumps(stats, indent=2))
    problems = _own_problems(role, stats)  # as a real-time node's (no deadlines: lockstep has none)
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    if link.sync_gaps:
        print(f"{link.sync_gaps} lockstep sync frame(s) were lost on the bus (or this {role} joined late)",
              file=sys.stderr)
        return 1
    if role == "ecu" and node.receiver("PlantPressures").counts.get("OK", 0) == 0:
        print("the ECU never received a valid PlantPressures frame: is the rig's DBC this one (--dbc)?",
              file=sys.stderr)
        return 1
    return 1 if problems else 0


@term_as_interrupt
def cmd_plant(args: argparse.Namespace) -> int:
    return _run_node("plant", args)


@term_as_interrupt
def cmd_ecu(args: argparse.Namespace) -> int:
    return _run_node("ecu", args)
