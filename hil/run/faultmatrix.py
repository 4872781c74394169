"""`hil faults`: the fault matrix. Every fault kind injected into a run, detection and reaction measured.

Each case is one run (lockstep by default: simulated time, so every figure is exact and the same on every
machine; ``--realtime`` runs the same cases as real processes over the default bus) with a
:class:`~hil.run.faults.FaultSchedule`. What is judged, and from where:

* ``injected``: fault events in the run's ``faults.jsonl`` (a burst or a window is one event);
* ``detected``: events for which the receiving node logged a matching reaction (an E2E status other than
  OK, a state-machine change, a timeout, a plausibility rejection, an unknown-ID or error-frame count) in
  ``events.jsonl`` from the injection to ``horizon`` after it;
* ``reaction_ms``: the largest time, over the case's events, from the injection to the safe reaction as
  the candump log shows it: ``CommandTimeout1=1`` in PlantStatusA (the plant de-energised channel 1),
  ``ValveMode1=Off`` with ``CoilCurrentCmd1=0`` in ValveCommandA (the ECU commands 0 mA);
* ``lost_frames``: frames of DBC messages that never arrived intact, counted from the log alone by
  unwrapping each message's alive counter (and its cycle time across gaps longer than the counter can
  tell); frames a node did not send because it was down or in bus-off are counted apart (``not_sent``).
  ``unexpected_lost`` is ``lost_frames`` minus the frames the injector removed or damaged: it must be 0.
* ``false_alarms``: node events of those kinds that no injection explains (after the start-up 0.2 s).

In ``--realtime`` mode a reaction bound gets :data:`REALTIME_SLACK_MS` on top (the log's timestamps are the
broker's receive times), lost frames are judged by the counters (a loop that overran sent nothing, which is no
loss) and alarms outside the injections are reported, not failed: they are the nodes reacting to real stalls.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.files import out_dir, write_text_atomic
from hil.run.faults import Fault, FaultSchedule
from hil.run.outputs import write_events
from hil.wire import e2e

__all__ = ["CASES", "Case", "frame_accounting", "run_matrix"]


ECU_PERIOD_MS = 10.0
REALTIME_SLACK_MS = 2.0  #: allowance for bus latency and loop jitter when judging real-time reaction bounds
PLANT_TICK_MS = 1.0

_E2E_ANOMALY = frozenset({"REPEATED", "OKSOMELOST", "WRONGSEQUENCE", "ERROR", "NONEWDATA"})
_ALARMS = _E2E_ANOMALY | {"VALID->INVALID", "INIT->INVALID", "TIMEOUT", "SAFE", "IMPLAUSIBLE", "CHANNEL_OFF",
                          "UNKNOWN_ID", "ERROR_FRAME", "SENSOR_FAULT"}
_DAMAGING = frozenset({"dropped", "mutated"})  # the intact frame never reaches the bus


@dataclass(frozen=True)
class Case:
    """One row of the matrix."""

    name: str
    faults: tuple[Fault, ...]
    detector: str  #: the node whose events count ("plant" or "ecu")
    detect: frozenset[str]  #: event names that count as detection
    where: str = ""  #: the message / channel the event must name ("" = any)
    protected: bool = True  #: a kind the rig must always detect (E2E, timeouts, plausibility)
    reaction: str | None = None  #: "deenergise" | "zero_current" | None
    bound_ms: float | None = None  #: the reaction must come within this
    horizon_s: float = 0.06
    note: str = ""


def case_folder(name: str) -> str:
    """A case's folder name after its number: lower case, alphanumerics and single dashes, at most 40 characters,
    a value's sign spelt out (``plus-0-3``, ``minus-0-3``: the folders of +0.3 and -0.3 MPa differ by more than
    their numbers)."""
    spelt = re.sub(r"(?<![\w.])([+-])(?=\d)", lambda m: " plus " if m.group(1) == "+" else " minus ", name)
    slug = re.sub(r"[^a-z0-9]+", "-", spelt.lower()).strip("-")
    return slug[:40].rstrip("-")


def _at(i: int, base: float = 1.0, step: float = 0.1, phase_ms: tuple[int, ...] = (0, 3, 5, 7, 9)) -> float:
    return round(base + i * step + phase_ms[i % len(phase_ms)] / 1000.0, 6)


def _five(kind: str, message: str, **kw: Any) -> tuple[Fault, ...]:
    return tuple(Fault(kind=kind, at=_at(i), message=message, **kw) for i in range(5))


_E2E = _E2E_ANOMALY
_LOSS_PLANT = frozenset({"TIMEOUT"})
_LOSS_ECU = frozenset({"SAFE"})
_DEENERGISE_BOUND = 3 * ECU_PERIOD_MS + PLANT_TICK_MS
_ZERO_BOUND = 3 * ECU_PERIOD_MS


_SENSOR = frozenset({"SENSOR_FAULT"})


def _sensor_case(name: str, kind: str, channel: int, horizon_s: float, **kw: Any) -> Case:
    """A sensor fault from 1.003 s to the end of the run: found by the monitors, channel 1 at 0 mA."""
    where = "master sensor" if channel == 0 else f"wheel sensor {channel}"
    return Case(name, (Fault(kind=kind, at=1.003, channel=channel, **kw),), "ecu", _SENSOR, where,
                reaction="zero_current", horizon_s=horizon_s)


def _cases() -> list[Case]:
    pp, vc = "PlantPressures", "ValveCommandA"
    cmd_loss = tuple(Fault(kind="drop", at=t, message="ValveCommandA", duration=0.1) for t in (0.6, 1.0, 1.4))
    return [
        Case("drop PlantPressures (single)", _five("drop", pp), "ecu", _E2E, pp),
        Case("drop ValveCommandA (single)", _five("drop", vc), "plant", _E2E, vc),
        Case("drop PlantPressures (burst of 5)", _five("drop", pp, count=5), "ecu", _E2E, pp),
        Case("command loss: drop ValveCommandA 100 ms", cmd_loss, "plant", _LOSS_PLANT, "channel 1",
             reaction="deenergise", bound_ms=_DEENERGISE_BOUND, horizon_s=0.05),
        Case("sensor loss: drop PlantPressures 100 ms",
             # phases 0, 1 and 5 ms after an ECU step: the best case, the worst case (29 ms) and between
             tuple(Fault(kind="drop", at=t, message=pp, duration=0.1) for t in (0.6, 1.001, 1.405)),
             "ecu", _LOSS_ECU, "ecu", reaction="zero_current", bound_ms=_ZERO_BOUND, horizon_s=0.05),
        Case("demand loss: drop BrakePressureDemand 100 ms",
             # the rig's demand stops: the ECU goes to its safe state as for lost sensors, then resumes
             tuple(Fault(kind="drop", at=t, message="BrakePressureDemand", duration=0.1) for t in (0.6, 1.001, 1.405)),
             "ecu", _LOSS_ECU, "ecu", reaction="zero_current", bound_ms=_ZERO_BOUND, horizon_s=0.05),
        Case("delay PlantPressures 3 ms (reorder)", _five("delay", pp, delay_ms=3.0), "ecu", _E2E, pp),
        Case("delay ValveCommandA 15 ms", _five("delay", vc, delay_ms=15.0), "plant", _E2E, vc),
        Case("duplicate PlantPressures", _five("duplicate", pp), "ecu", _E2E, pp),
        Case("duplicate ValveCommandA", _five("duplicate", vc), "plant", _E2E, vc),
        Case("stale counter PlantPressures", _five("stale_counter", pp), "ecu", _E2E, pp),
        Case("stale counter ValveCommandA (3 frames)", _five("stale_counter", vc, count=3), "plant", _E2E, vc),
        Case("corrupt CRC PlantPressures", _five("corrupt_crc", pp), "ecu", _E2E, pp),
        Case("corrupt CRC ValveCommandA", _five("corrupt_crc", vc), "plant", _E2E, vc),
        Case("corrupt payload PlantPressures (bit 3)", _five("corrupt_payload", pp, bit=3), "ecu", _E2E, pp),
        Case("corrupt payload ValveCommandA (bit 14)", _five("corrupt_payload", vc, bit=14), "plant", _E2E, vc),
        Case("bad ValveMode with a valid CRC (sender fault)",
             _five("corrupt_payload", vc, bit=15, fix_crc=True), "plant", frozenset({"IMPLAUSIBLE"}), vc,
             note="CRC recomputed after the flip: E2E passes, plausibility rejects ValveMode 3"),
        Case("wrong DLC PlantPressures (7)", _five("wrong_dlc", pp, dlc=7), "ecu", _E2E, pp),
        Case("wrong DLC ValveCommandA (4)", _five("wrong_dlc", vc, dlc=4), "plant", _E2E, vc),
        Case("unknown ID 0x7E5 from the ECU",
             tuple(Fault(kind="unknown_id", at=_at(i), node="ecu") for i in range(5)),
             "plant", frozenset({"UNKNOWN_ID"})),
        Case("error frame from the plant (emulated)",
             tuple(Fault(kind="error_frame", at=_at(i), node="plant") for i in range(5)),
             "ecu", frozenset({"ERROR_FRAME"})),
        Case("ECU bus-off 100 ms (emulated)", (Fault(kind="bus_off", at=1.003, node="ecu", duration=0.1),),
             "plant", _LOSS_PLANT, "channel 1", reaction="deenergise", bound_ms=_DEENERGISE_BOUND),
        Case("plant bus-off 100 ms (emulated)", (Fault(kind="bus_off", at=1.003, node="plant", duration=0.1),),
             "ecu", _LOSS_ECU, "ecu", reaction="zero_current", bound_ms=_ZERO_BOUND),
        Case("ECU kill and restart (down 200 ms)", (Fault(kind="ecu_restart", at=1.003, down=0.2),),
             "plant", _LOSS_PLANT, "channel 1", reaction="deenergise", bound_ms=_DEENERGISE_BOUND),
        Case("plant restart (down 200 ms)", (Fault(kind="plant_restart", at=1.003, down=0.2),),
             "ecu", _LOSS_ECU, "ecu", reaction="zero_current", bound_ms=_ZERO_BOUND),
        Case("sensor bias +2 MPa on wheel 1", (Fault(kind="sensor_bias", at=1.003, channel=1, value=2.0,
                                                     duration=0.3),),
             "ecu", _SENSOR | {"CHANNEL_OFF"}, "", reaction="zero_current",
             note="plausibility: wheel above master + 0.5 MPa; the jump monitor too"),
        Case("sensor drift +10 MPa/s on wheel 1", (Fault(kind="sensor_drift", at=1.003, channel=1, rate=10.0,
                                                         duration=0.3),),
             "ecu", _SENSOR | {"CHANNEL_OFF"}, "", reaction="zero_current", horizon_s=0.3),
        Case("sensor noise 0.3 MPa rms on wheel 1", (Fault(kind="sensor_noise", at=1.003, channel=1, sigma=0.3,
                                                           duration=0.3),),
             "ecu", _SENSOR | {"CHANNEL_OFF"}, "", protected=False, horizon_s=0.3,
             note="noise is not a fault class the monitors promise to catch"),
        # the model-based monitors (ecu.monitor): plausible readings that the valve's and the wheel cylinder's
        # model contradict; each must be found (SENSOR_FAULT naming the sensor) and the channel put at 0 mA
        _sensor_case("sensor stuck on wheel 1", "sensor_stuck", 1, 0.6),
        _sensor_case("sensor bias +0.3 MPa on wheel 1", "sensor_bias", 1, 0.1, value=0.3),
        _sensor_case("sensor bias -0.3 MPa on wheel 1", "sensor_bias", 1, 0.1, value=-0.3),
        _sensor_case("sensor bias +0.4 MPa on wheel 1", "sensor_bias", 1, 0.1, value=0.4),
        _sensor_case("sensor bias -0.5 MPa on wheel 1", "sensor_bias", 1, 0.1, value=-0.5),
        _sensor_case("sensor drift +0.5 MPa/s on wheel 1", "sensor_drift", 1, 0.9, rate=0.5),
        _sensor_case("sensor drift -0.5 MPa/s on wheel 1", "sensor_drift", 1, 0.9, rate=-0.5),
        _sensor_case("master sensor stuck", "sensor_stuck", 0, 0.6),
        _sensor_case("master sensor bias +0.3 MPa", "sensor_bias", 0, 0.6, value=0.3),
        _sensor_case("master sensor bias -0.3 MPa", "sensor_bias", 0, 0.6, value=-0.3),
    ]


CASES = _cases()


# --------------------------------------------------------------------------------------------- log analysis


@dataclass
class _Seq:
    hi: int | None = None
    hi_c: int = 0
    hi_t: float = 0.0
    gaps: dict[int, float] = field(default_factory=dict)  # unwrapped index -> expected time
    frames: int = 0
    duplicated: int = 0
    reordered: int = 0


def _signed(d: int) -> int:
    d %= e2e.COUNTER_MAX + 1
    return d - (e2e.COUNTER_MAX + 1) if d > (e2e.COUNTER_MAX + 1) // 2 else d


def frame_accounting(log: Any, excused: list[tuple[str, float, float]] | None = None,
                     restarts: list[tuple[str, float, float]] | None = None, clock: bool = True,
                     clock_windows: list[tuple[int, float, float]] | None = None) -> dict[str, Any]:
    """Frames missing from ``log`` (a :class:`hil.analysis.candump.Log`), per DBC message, from the counters alone.

    Only intact frames (8 bytes, CRC right) count as arrived. Within a gap shorter than 7 cycles the alive
    counter says how many frames are missing; across a longer gap the cycle time does. A missing frame whose
    expected time falls in an ``excused`` window ``(sender, t0, t1)`` (log time) is counted as not sent;
    across a ``restarts`` window ``(sender, t0, t1)`` (down from t0; t1 its first frame back, with its
    counters at 0) the clock decides.

    ``clock=False`` (real-time logs, where a sender that overran simply sent nothing for a while) lets the
    clock help only inside ``clock_windows`` ``(frame ID, t0, t1)`` (log time: where that message's frames
    were dropped or damaged on purpose); elsewhere a gap longer than
    7 cycles is judged by the counter alone and counted in ``long_gaps``, since the counter cannot tell 0
    lost frames from 15 and a stalled sender is the likelier cause.
    """
    codec = log.codec
    excused = excused or []
    restarts = restarts or []
    clock_windows = clock_windows or []
    per: dict[int, _Seq] = {}
    long_gaps: dict[int, int] = {}
    cycles: dict[int, float] = {}
    sender: dict[int, str] = {}
    for name in codec.message_names:
        if codec.has_e2e(name) and codec.cycle_time_s(name):
            fid = codec.frame_id(name)
            cycles[fid] = codec.cycle_time_s(name) or 0.0
            sender[fid] = "plant" if "PLANT" in codec.database.get_message_by_name(name).senders else "ecu"
            per[fid] = _Seq()
    for fr in log.frames:
        s = per.get(fr.id)
        if s is None or fr.is_error or not e2e.crc_ok(fr.id, fr.data):
            continue
        c = e2e.counter_of(fr.data)
        if c > e2e.COUNTER_MAX:
            continue
        s.frames += 1
        if s.hi is None:
            s.hi, s.hi_c, s.hi_t = 0, c, fr.t
            continue
        cycle = cycles[fr.id]
        dt = fr.t - s.hi_t
        by_clock = s.hi + max(1, int(round(dt / cycle)))
        u = s.hi + _signed(c - s.hi_c)
        # the first frame of a sender back from a restart (t1: its first frame), the previous one from before
        restarted = any(who == sender[fr.id] and s.hi_t < t1 - 1e-6 and fr.t >= t1 - 1e-6
                        for who, t0, t1 in restarts)
        if restarted:
            u = by_clock  # its sender came back with the counters at 0: only the clock can tell
        elif dt > 7.5 * cycle:
            step = (c - s.hi_c) % (e2e.COUNTER_MAX + 1) or e2e.COUNTER_MAX + 1
            if clock or any(fid == fr.id and t0 - 1e-6 <= fr.t and s.hi_t <= t1 + 1e-6
                            for fid, t0, t1 in clock_windows):
                # the counter says how many modulo 15, the clock which multiple: the nearest to it
                n = step + round((by_clock - s.hi - step) / (e2e.COUNTER_MAX + 1)) * (e2e.COUNTER_MAX + 1)
                u = s.hi + max(step, n)
            else:
                long_gaps[fr.id] = long_gaps.get(fr.id, 0) + 1  # a stalled sender: judge by the counter
                u = s.hi + step
        if u > s.hi:
            for j in range(s.hi + 1, u):
                s.gaps[j] = s.hi_t + (j - s.hi) * cycle
            s.hi, s.hi_c, s.hi_t = u, c, fr.t
        elif u in s.gaps:
            del s.gaps[u]
            s.reordered += 1
        else:
            s.duplicated += 1
    out: dict[str, Any] = {"by_message": {}, "lost": 0, "not_sent": 0, "duplicated": 0, "reordered": 0,
                           "long_gaps": sum(long_gaps.values())}
    for fid, s in per.items():
        name = codec.name_of(fid)
        lost = not_sent = 0
        for t in s.gaps.values():
            if any(who == sender[fid] and t0 - 1e-6 <= t <= t1 + 1e-6 for who, t0, t1 in excused):
                not_sent += 1
            else:
                lost += 1
        out["by_message"][name] = {"frames": s.frames, "lost": lost, "not_sent": not_sent,
                                   "duplicated": s.duplicated, "reordered": s.reordered,
                                   "long_gaps": long_gaps.get(fid, 0)}
        out["lost"] += lost
        out["not_sent"] += not_sent
        out["duplicated"] += s.duplicated
        out["reordered"] += s.reordered
    return out


def _first_after(log: Any, message: str, t0: float, pred: Any) -> float | None:
    try:
        t, _ = log.series(f"{message}.AliveCounter")
    except Exception:  # noqa: BLE001 - message absent from this DBC
        return None
    if not len(t):
        return None
    names = log.codec.signal_names(message)
    cols = {n: log.series(f"{message}.{n}")[1] for n in names}
    import numpy as np

    idx = np.nonzero(t >= t0 - 1e-9)[0]
    for i in idx:
        if pred({n: cols[n][i] for n in names}):
            return float(t[i])
    return None


def _last_before(log: Any, message: str, t0: float) -> float | None:
    t = log.messages(message)
    import numpy as np

    idx = np.nonzero(t < t0 - 1e-9)[0]
    return float(t[idx[-1]]) if idx.size else None


def _reaction(log: Any, kind: str, t0: float, channel: int = 1) -> float | None:
    if kind == "deenergise":
        return _first_after(log, "PlantStatusA", t0, lambda v: v[f"CommandTimeout{channel}"] == 1)
    if kind == "zero_current":
        return _first_after(log, "ValveCommandA", t0,
                            lambda v: v[f"ValveMode{channel}"] == 0 and v[f"CoilCurrentCmd{channel}"] == 0)
    raise ValueError(kind)


def _first_frame_of(log: Any, role: str, t0: float) -> float | None:
    """Log time of the first frame a ``role`` node sent at or after ``t0``."""
    codec = log.codec
    ids = {codec.frame_id(n) for n in codec.message_names
           if ("PLANT" in codec.database.get_message_by_name(n).senders) == (role == "plant")}
    for fr in log.frames:
        if fr.t >= t0 and fr.id in ids:
            return float(fr.t)
    return None


def _load_events(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def judge(case: Case, run_dir: Path, log: Any, realtime: bool = False) -> dict[str, Any]:
    """One row of faults.json from a case's run directory.

    Two time axes meet here: ``t`` of injections and node events is run time; the log's axis is
    ``timestamp - log.time_origin``. In a real-time run the counters alone judge lost frames (a loop that
    overran sent nothing, which is no loss), and alarms no injection explains are reported, not failed: they
    are the nodes reacting to real stalls of a shared machine.
    """
    from hil.run.faults import load_injections

    inj = load_injections(run_dir / "faults.jsonl") if (run_dir / "faults.jsonl").exists() else []
    events = _load_events(run_dir / "events.jsonl")
    origin = log.time_origin
    by_event: dict[int, list[dict[str, Any]]] = {}
    for r in inj:
        by_event.setdefault(int(r["event"]), []).append(r)
    windows: list[tuple[float, float]] = []
    excused: list[tuple[str, float, float]] = []
    restarts: list[tuple[str, float, float]] = []
    detected = 0
    reactions: list[float] = []
    since_valid: list[float] = []
    expected_lost = 0
    missing_reaction = 0
    skipped = 0
    for _, recs in sorted(by_event.items()):
        recs.sort(key=lambda r: r["t"])
        t_first = recs[0]["t"]
        t_last = recs[-1]["t"]
        kind = recs[0]["kind"]
        if all(r.get("action") == "skipped" for r in recs):
            skipped += 1
            continue
        expected_lost += sum(1 for r in recs if r.get("action") in _DAMAGING and not r.get("fix_crc"))
        if kind == "bus_off":
            sup = [r["timestamp"] for r in recs if r.get("action") == "suppressed"]
            if sup:
                slack = 0.011 if realtime else 0.0  # a real loop's jitter around the window
                excused.append((recs[0]["node"], min(sup) - origin - slack, max(sup) - origin + slack))
        if kind in ("ecu_restart", "plant_restart"):
            role = "ecu" if kind == "ecu_restart" else "plant"
            back = [r["timestamp"] for r in recs if r.get("action") != "killed"]
            kill_log = recs[0]["timestamp"] - origin
            back_log = (max(back) if back else recs[-1]["timestamp"]) - origin
            # down until the replacement's first frame, however long after the order it came
            end = _first_frame_of(log, role, kill_log + 1e-3) or back_log + 0.011
            excused.append((role, kill_log - 1e-3 - (0.011 if realtime else 0.0), end))
            restarts.append(excused[-1])
            back = [r["t"] for r in recs if r.get("action") != "killed"]
            t_last = max(back) if back else t_last
        hi = t_last + case.horizon_s
        if kind in ("sensor_bias", "sensor_drift", "sensor_noise", "sensor_stuck") \
                and not any(r.get("action") == "ended" for r in recs):
            windows.append((t_first, math.inf))  # the sensor stays faulty to the end: so do its consequences
        else:
            windows.append((t_first, hi))
        hit = [e for e in events if e["node"] == case.detector and e["what"] in case.detect
               and t_first - 1e-9 <= e["t"] <= hi and (not case.where or e["where"] == case.where)]
        if hit:
            detected += 1
        if case.reaction is not None:
            stamp = recs[0]["timestamp"] - origin
            t_r = _reaction(log, case.reaction, stamp)
            if t_r is None or t_r > hi - recs[0]["t"] + stamp + 1.0:
                missing_reaction += 1
            else:
                reactions.append((t_r - stamp) * 1e3)
                source = "ValveCommandA" if case.reaction == "deenergise" else "PlantPressures"
                last = _last_before(log, source, stamp)
                if last is not None and case.protected:  # a loss: how old the newest good frame was
                    since_valid.append((t_r - last) * 1e3)
    injected = len(by_event) - skipped
    false_alarms = [e for e in events if e["what"] in _ALARMS and e["t"] > 0.2
                    and not any(t0 - 1e-9 <= e["t"] <= t1 + 0.1 for t0, t1 in windows)]
    inj_windows = []  # where a message's own frames were removed: there the clock may help its counter
    for recs in by_event.values():
        for r in recs:
            if r.get("action") in _DAMAGING and "id" in r:
                t = r["timestamp"] - origin
                inj_windows.append((int(r["id"]), t - 0.011, t + 0.011))
    acc = frame_accounting(log, excused, restarts, clock=not realtime, clock_windows=inj_windows)
    reaction_ms = round(max(reactions), 3) if reactions else None
    ok = detected == injected or not case.protected
    # In real time the log's timestamps are the broker's receive times: the reaction as the bus shows it
    # includes the transport and the loops' wake-up jitter, which lockstep does not have.
    slack = REALTIME_SLACK_MS if realtime else 0.0
    bound_ok = case.bound_ms is None or (reaction_ms is not None and reaction_ms <= case.bound_ms + slack + 1e-6)
    unexpected = acc["lost"] - expected_lost
    parts = []
    if case.protected:
        parts.append("detected every event" if detected == injected else f"MISSED {injected - detected}")
    else:
        parts.append(f"detected {detected}/{injected} (not an E2E-protected kind)")
    if case.reaction is not None:
        what = "de-energised" if case.reaction == "deenergise" else "0 mA"
        if reaction_ms is None:
            parts.append(f"NO {what}")
        else:
            bound = "" if case.bound_ms is None else (
                f" (bound {case.bound_ms:g} ms + {slack:g} ms real-time transport)" if slack
                else f" (bound {case.bound_ms:g} ms)")
            parts.append(f"{what} after <= {reaction_ms:g} ms{bound}" + ("" if bound_ok else " TOO SLOW"))
            if since_valid:
                src = "command" if case.reaction == "deenergise" else "PlantPressures"
                parts.append(f"<= {max(since_valid):g} ms after the last {src} before it")
    if acc["lost"] and not unexpected:
        parts.append(f"the {acc['lost']} lost are the injected ones")
    if unexpected:
        parts.append(f"{unexpected} frame(s) lost beyond the injected")
    if acc["not_sent"]:
        parts.append(f"{acc['not_sent']} not sent while down")
    if false_alarms:
        parts.append(f"{len(false_alarms)} alarm(s) outside the injections"
                     + (" (real-time stalls)" if realtime else ""))
    if skipped:
        parts.append(f"{skipped} skipped (interface)")
    if case.note:
        parts.append(case.note)
    passed = ok and bound_ok and unexpected == 0 and not missing_reaction and (realtime or not false_alarms)
    return {
        "fault": case.name,
        "injected": injected,
        "detected": detected,
        "reaction_ms": reaction_ms,
        "lost_frames": acc["lost"],
        "outcome": ("PASS: " if passed else "FAIL: ") + "; ".join(parts),
        "pass": passed,
        "protected": case.protected,
        "expected_lost": expected_lost,
        "unexpected_lost": unexpected,
        "not_sent": acc["not_sent"],
        "duplicated": acc["duplicated"],
        "reordered": acc["reordered"],
        "false_alarms": len(false_alarms),
        "bound_ms": case.bound_ms,
        "since_last_valid_ms": round(max(since_valid), 3) if since_valid else None,
    }


def run_matrix(out: Path, *, controller: str = "smc-lpd", scenario_name: str = "tracking",
               duration: float = 2.0, realtime: bool = False, cases: list[Case] | None = None,
               spec: Any = None) -> dict[str, Any]:
    """Run every case into ``out/<n>-<slug>/`` and write ``out/faults.json``; returns its content."""
    from hil.analysis.candump import load_log
    from hil.nodes.base import TABLE_FREE_CONTROLLERS, make_table
    from hil.run.buses import resolve_bus
    from hil.run.children import RunOptions
    from hil.run.lockstep import run_lockstep
    from hil.run.realtime import run_realtime
    from hil.scenarios import scenario

    sc = scenario(scenario_name)
    out = out_dir(out)
    table = None if controller in TABLE_FREE_CONTROLLERS else make_table()
    rows = []
    if realtime and spec is None:
        spec = resolve_bus()
    for n, case in enumerate(cases if cases is not None else CASES, 1):
        run_dir = out / f"{n:02d}-{case_folder(case.name)}"
        schedule = FaultSchedule(case.faults, source=case.name)
        if realtime:
            info = run_realtime(sc, controller, run_dir, spec, table, duration, False,
                                options=RunOptions(faults=schedule))
        else:
            info = run_lockstep(sc, controller, run_dir, table, duration, faults=schedule)

        write_events(run_dir, info["nodes"])
        rows.append(judge(case, run_dir, load_log(run_dir / "candump.log"), realtime))
    result = {
        "mode": "realtime" if realtime else "lockstep",
        "controller": controller,
        "scenario": scenario_name,
        "duration_s": duration,
        "cases": rows,
        "all_pass": all(r["pass"] for r in rows),
    }
    write_text_atomic(out / "faults.json", json.dumps(result, indent=2) + "\n")
    return result


def table(result: dict[str, Any]) -> str:
    """faults.json as a fixed-width text table."""
    head = ("fault", "injected", "detected", "reaction_ms", "lost_frames", "outcome")
    rows = [(r["fault"], str(r["injected"]), str(r["detected"]),
             "-" if r["reaction_ms"] is None else f"{r['reaction_ms']:g}", str(r["lost_frames"]), r["outcome"])
            for r in result["cases"]]
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head[:-1])]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head[:-1], widths)) + "  " + head[-1]]
    lines.append("  ".join("-" * w for w in widths) + "  " + "-" * 7)
    for row in rows:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     + "  " + row[-1])
    return "\n".join(lines)


