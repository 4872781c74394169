"""The verdict of a run: ``ok``, ``degraded``, ``failed`` or ``interrupted``, and the problems behind it.

A run never says more than it saw. Everything here judges what the run left behind (the log read back, the
processes' reports, the broker's counters) against stated limits; none of it is the nodes' opinion of
themselves. The exit status of ``hil run`` follows the status (:data:`EXIT_CODES`).

Failed: a part died or reported no result, the recorder's log is missing or unreadable, or the log holds
less than :data:`MIN_FRACTION_FAILED` of the sensor frames the run should have produced. Degraded: the log is
short of frames (below :data:`MIN_FRACTION`), a message's rate is off by more than :data:`RATE_TOL`, the
sensor frame stream has a gap longer than one ECU period, the plant missed more than
:data:`MAX_OVERRUN_FRACTION` of its deadlines, frames came from a sender that is not part of the run (IDs
outside the DBC, extra bus clients, a flooding client), the broker or the recorder's kernel socket dropped
frames, a receiver saw frames
lost, repeated, out of sequence or corrupted, or the ECU went to its safe state. With a fault schedule the
last group is what the faults are for, so those checks are left out (and the summary says so). So are the
PlantPressures frames a plant restart removes by design (the plant's down time, as the runner measured it) and
the deadlines its replacement's loop catches up at its start; a run's own replacement processes are clients of
its bus, not someone else's; a restart the run could not carry out when scheduled degrades it.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EXIT_CODES", "STATUSES", "judge", "worst"]

STATUSES = ("ok", "degraded", "failed", "interrupted")
EXIT_CODES = {"ok": 0, "degraded": 1, "failed": 3, "interrupted": 130}
"""Exit status of ``hil run`` per verdict (2 stays for bad options and input: ``error: ...``)."""

MIN_FRACTION = 0.98  #: PlantPressures frames in the log / expected, below which the run is degraded
MIN_FRACTION_FAILED = 0.90  #: ... below which it failed
RATE_TOL = 0.02  #: relative error of a message's rate from its DBC cycle time
MAX_OVERRUN_FRACTION = 0.005  #: plant deadlines missed / ticks
#: the messages whose rates are judged, against the DBC's cycle times (:func:`rates_of`). The longest allowed
#: gap in the PlantPressures stream is one ECU period (ValveCommandA's cycle), so that no control period can
#: have been without fresh sensor data (the VM alone stalls a loop for up to 2-9 ms now and then)
RATED = ("PlantPressures", "ValveCommandA", "BrakePressureDemand")
BAD_E2E = ("OKSOMELOST", "REPEATED", "WRONGSEQUENCE", "ERROR")


def rates_of(codec: Any) -> dict[str, float]:
    """The rates [Hz] the DBC's cycle times give the judged messages."""
    out = {}
    for name in RATED:
        cycle = codec.cycle_time_s(name)
        if cycle:
            out[name] = 1.0 / cycle
    return out


_PACKAGED: dict[str, float] = {}


def _packaged_rates() -> dict[str, float]:
    if not _PACKAGED:
        from hil.wire.codec import Codec, load_database

        _PACKAGED.update(rates_of(Codec(load_database())))
    return _PACKAGED


def worst(statuses: list[str]) -> str:
    """The worst of several statuses (interrupted > failed > degraded > ok)."""
    return max(statuses, key=STATUSES.index) if statuses else "ok"


def judge(entry: dict[str, Any] | None, info: dict[str, Any], duration: float, faults: bool,
          expected_clients: int = 3, rates: dict[str, float] | None = None, standstill: float = 0.0
          ) -> tuple[str, list[str], list[str]]:
    """(status, problems, checks left out) of one controller's run.

    ``entry`` is :func:`hil.analysis.report.analyse` of its log plus what the runner added (None when the log could
    not be read), ``info`` what the runner returned (``problems``, ``timing``, ``bus``). ``rates`` are those of the
    run's DBC (:func:`rates_of`; the packaged DBC's when not given).
    """
    expected_hz = rates if rates is not None else _packaged_rates()
    failed: list[str] = list(info.get("problems", []))
    degraded: list[str] = []
    skipped: list[str] = []
    if entry is None:
        failed.append("the run's candump.log could not be read back")
        return "failed", failed, skipped
    frames = entry.get("frames", {})
    run_s = standstill + duration  # the rig's standstill comes before the scenario's duration
    expected = int(round(run_s * expected_hz.get("PlantPressures", 1000.0)))
    got = int(frames.get("PlantPressures", 0))
    restarts = info.get("restarts") or {}
    removed = min(expected, int(round(float(restarts.get("plant_down_s", 0.0) or 0.0)
                                      * expected_hz.get("PlantPressures", 1000.0))))
    if removed:
        skipped.append(f"the {removed} PlantPressures frames of the {restarts['plant_down_s']:.3f} s the plant was "
                       "down for its restarts (of the frames the log must hold)")
    expected_all, expected = expected, expected - removed
    if expected > 0:
        frac = got / expected
        msg = f"the log holds {got} of the {expected} PlantPressures frames of a {run_s:g} s run ({frac:.1%})"
        if removed:
            msg = (f"the log holds {got} of the {expected} PlantPressures frames of a {run_s:g} s run outside the "
                   f"plant's restarts ({frac:.1%}; {expected_all} with them)")
        if frac < MIN_FRACTION_FAILED:
            failed.append(msg)
        elif frac < MIN_FRACTION:
            degraded.append(msg)
    span = float(entry.get("log_span_s", 0.0))
    if span < run_s - 0.05:
        (failed if span < MIN_FRACTION_FAILED * run_s else degraded).append(
            f"the log spans {span:.3f} s of a {run_s:g} s run")
    tracking = entry.get("tracking")
    if tracking is None:
        degraded.append("no demand frames of a running scenario in the log: tracking judged against PressureRef")
    elif abs(float(tracking.get("span_s", 0.0)) - duration) > 0.011:
        degraded.append(f"the scenario window in the log is {tracking['span_s']:.3f} s, not {duration:g} s")
    rates_hz = entry.get("rates_hz", {})
    timing = info.get("timing", {})
    realtime = timing.get("mode") == "realtime"
    if faults:
        skipped += ["rates", "gaps", "unknown IDs", "E2E statuses", "ECU safe state"]
    else:
        for name, hz in expected_hz.items():
            r = float(rates_hz.get(name, 0.0))
            if abs(r - hz) > RATE_TOL * hz:
                degraded.append(f"{name} at {r:.1f} Hz, outside {hz:g} Hz +- {RATE_TOL:.0%}")
        gap = entry.get("max_gap_ms", {}).get("PlantPressures")
        max_gap_ms = 1e3 / expected_hz.get("ValveCommandA", 100.0)
        if gap is not None and gap > max_gap_ms:
            degraded.append(f"a {gap:.1f} ms gap in PlantPressures (limit {max_gap_ms:g} ms, one ECU period)")
        if entry.get("unknown_ids"):
            degraded.append(f"frames from foreign senders: IDs {', '.join(entry['unknown_ids'])} are not in the DBC")
        for role, rep in entry.get("nodes", {}).items():
            for message, block in rep.get("e2e", {}).items():
                bad = {k: v for k, v in block.get("counts", {}).items() if k in BAD_E2E and v}
                if bad:
                    shown = ", ".join(f"{k} {v}" for k, v in bad.items())
                    degraded.append(f"the {role} received {message} with {shown}")
        safe = entry.get("nodes", {}).get("ecu", {}).get("safety", {}).get("safe_entries", 0)
        if safe:
            degraded.append(f"the ECU entered its safe state {safe} time(s)")
    zero = entry.get("nodes", {}).get("ecu", {}).get("safety", {}).get("sensor_zero") or {}
    refused = [j for j, bad in enumerate(zero.get("refused", [])) if bad]
    if refused:  # a sensor fault the ECU found at the standstill: its channels were held off all run
        which = ", ".join("master" if j == 0 else f"wheel {j}" for j in refused)
        degraded.append(f"the ECU refused the zero of the {which} sensor(s) at the standstill (beyond "
                        f"+-{zero.get('limit_MPa', 0.02):g} MPa, offsets {zero.get('offsets_MPa')} MPa): "
                        "those channels were held off")
    found = ((entry.get("nodes", {}).get("ecu", {}).get("safety", {}).get("monitor") or {}).get("found") or [])
    if found:  # the model-based monitors (ecu.monitor) found a sensor fault: its channel(s) were held off
        degraded.append("the ECU found sensor fault(s) " + ", ".join(found) + " (class:sensor, 0 the master) and "
                        "held their channels off")
    for problem in entry.get("log_problems", []) or []:
        degraded.append(f"log: {problem}")
    if entry.get("report_problem"):
        degraded.append(entry["report_problem"])
    if entry.get("bad_frames"):
        degraded.append(f"{entry['bad_frames']} frame(s) in the log fail their CRC or cannot be decoded")
    drops = int((info.get("recorder") or {}).get("kernel_drops", 0) or 0)
    if drops:
        degraded.append(f"the recorder's socket dropped {drops} frame(s): its receive queue overran (kernel count)")
    for late in restarts.get("schedule_not_kept", []) or []:
        degraded.append(f"restart not as scheduled: {late}")
    if realtime:
        plant = timing.get("plant", {})
        ticks = max(1, int(plant.get("ticks", 0) or expected))
        over = int(plant.get("overruns", 0) or 0)
        catch_up = min(over, int(restarts.get("plant_catch_up_ticks", 0) or 0))
        if catch_up:  # the replacement's loop starts behind its first tick (its start-up) and catches up
            skipped.append(f"the {catch_up} plant deadlines the restarted plant caught up at its start")
            over -= catch_up
        if over > MAX_OVERRUN_FRACTION * (ticks + over):
            degraded.append(f"the plant missed {over} of its {ticks + over} deadlines, ran {ticks} (limit "
                            f"{MAX_OVERRUN_FRACTION:.1%})")
    broker = info.get("bus", {}).get("broker", {})
    if broker:  # a local bus of the run's own, real time or lockstep across processes
        if broker.get("frames_dropped"):
            degraded.append(f"the local bus dropped {broker['frames_dropped']} frame(s)")
        clients = broker.get("clients_total")
        own = expected_clients + int(restarts.get("replacements", 0) or 0)  # and its replacement processes
        if clients is not None and clients > own:
            whose = f" ({expected_clients} and {own - expected_clients} replacement(s))" if own > expected_clients \
                else ""
            degraded.append(f"{clients} clients joined the local bus; the run has {own}{whose}: "
                            "someone else was on it")
        for flood in (broker.get("floods", []) or []) if realtime else []:  # lockstep runs faster on purpose
            degraded.append(f"a client flooded the local bus: {flood.get('client')} at {flood.get('frames_per_s')} "
                            f"frames/s" if isinstance(flood, dict) else f"a client flooded the local bus: {flood}")
        if broker.get("clients_dropped_stalled"):
            degraded.append(f"the local bus dropped {broker['clients_dropped_stalled']} client(s) that stopped "
                            "reading")
    status = "failed" if failed else "degraded" if degraded else "ok"
    return status, failed + degraded, skipped
