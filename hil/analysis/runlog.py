"""What a candump log shows of the run it recorded, judged from the log alone (``hil check-log``).

A log recorded while the parts ran apart (``hil bus``, ``hil plant``, ``hil ecu``, ``hil record``) carries
no summary of the processes. It still says a lot about how the run went, and a verdict of ``ok`` must not
say more than it shows. :func:`run_problems` judges the frames of the rig's scenario (BrakePressureDemand's
``RigState``: wait, run, end):

* ``scenario``: the scenario never ran in the log, did not reach its end frame, began before the log did
  (the recorder started late), or ran more than once (the rig restarted);
* ``stream``: a message the run sends periodically stops before the scenario's end, or starts after its
  beginning (its sender died, left the bus, or came late);
* ``ecu_state``: EcuStatusA says the ECU was not running (init or safe) during the scenario (init in its first
  :data:`SETTLE_S` excepted: a rig without a standstill starts the scenario with the ECU's start-up);
* ``command_timeout``: the plant reports a valve de-energised for a command timeout during the scenario;
* ``deenergised``: a valve de-energised all through the scenario while its demand was not zero (an ECU that
  commands it Off: one run with fewer channels than the rig);
* ``frames``, ``rate``, ``gap``: the sensor frames short of the scenario's span, a judged message's rate off
  its DBC cycle, a gap in PlantPressures longer than one ECU period: the limits of ``hil run``'s verdict
  (:mod:`hil.run.verdict`);
* ``timestamps``: every frame at the same time (nothing to judge a rate or a window on).

Windows are in log time, from the first frame with RigState run to the end frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.analysis.logfile import Problem
from hil.run.verdict import MIN_FRACTION, RATE_TOL, RATED

__all__ = ["run_problems"]

RIG_WAIT, RIG_RUN, RIG_END = 0, 1, 2
ECU_RUN = 1
_STATE_NAMES = {0: "init", 1: "run", 2: "safe"}
STREAM_SLACK_CYCLES = 3.5
"""How many of its cycles a message may start after the scenario's start, or stop before its end, before the
log counts it as a sender that came late or stopped (three lost frames and scheduling jitter)."""


_ALWAYS = ("PlantStatusA", "AmbientTemperature", "BrakePressureDemandNext", "EcuStatusA")
_CHANNELS_3_4 = ("PlantStatusB", "ValveCommandB", "EcuStatusB")  #: sent by a run of 3 or 4 channels
SETTLE_S = 0.1
"""At the scenario's start, how long the ECU may still be in init and a valve de-energised before its first
command: a rig without a standstill (``standstill_s = 0``) starts its scenario with the ECU's first periods."""


def _rig_s_first_frame(log: Any, t_first: float) -> bool:
    """Whether the log's first BrakePressureDemand frame is the rig's first (a recorder started before the rig):
    within two demand cycles of the log's first frame, and the rig's messages in the log all begin with their
    alive counter's first value, 0, and the ECU's first EcuStatusA says it was not running yet. The counters of
    the rig's messages all pass 0 together every 150 ms (lockstep: exactly), so a recorder that joined late can
    meet them; it then finds the ECU running."""
    if t_first > 0.020:
        return False
    for name in ("BrakePressureDemand", "PlantPressures", "PlantStatusA"):
        if not log.counts().get(name):
            continue
        try:
            _, counter = log.series(f"{name}.AliveCounter", checked=True)
        except Exception:
            return False
        if not counter.size or int(counter[0]) != 0:
            return False
    if log.counts().get("EcuStatusA"):  # and an ECU that was still starting: a late recorder finds it running
        _, state = log.series("EcuState", checked=True)
        return bool(state.size) and int(state[0]) != ECU_RUN
    return True


def _spans(t: np.ndarray[Any, Any], bad: np.ndarray[Any, Any], t_end: float) -> tuple[float, float, int]:
    """(first time, total time, samples) of the samples ``bad`` over times ``t``: each bad sample lasts until the
    next sample (the last one until ``t_end``)."""
    ix = np.flatnonzero(bad)
    nxt = np.append(t[1:], t_end)
    return float(t[ix[0]]), float(np.sum(nxt[ix] - t[ix])), int(ix.size)


def run_problems(log: Any, codec: Any, channels: int) -> list[Problem]:
    """The run's problems that ``log`` (a :class:`hil.analysis.log.Log`, in time order) shows; empty for a log
    without a rig's demand frames (nothing of a scenario to judge) or a clean run. ``channels``: those tracking
    is judged on (their valves' command timeouts count)."""
    out: list[Problem] = []
    counts = log.counts()
    if len(log.frames) > 1 and log.duration <= 0.0:
        return [Problem("timestamps", None, f"all {len(log.frames)} frames have the same timestamp: no rate, gap "
                        "or scenario window can be judged (a lockstep recorder that got no sync frames?)",
                        len(log.frames))]
    if not counts.get("BrakePressureDemand"):
        return out
    t, state = log.series("RigState", checked=True)
    if not t.size:
        return out
    end = float(log.duration)  # log time runs from 0 at the first frame
    running = np.flatnonzero(state == RIG_RUN)
    ends = np.flatnonzero(state == RIG_END)
    if not running.size and not ends.size:
        out.append(Problem("scenario", None, f"the rig's scenario never ran in the log: RigState is wait in all "
                           f"{t.size} BrakePressureDemand frames (no ECU answered the rig, or the recording stopped "
                           "before the scenario began)", int(t.size)))
        return out
    first = int(running[0]) if running.size else int(ends[0])
    if first == 0 and not _rig_s_first_frame(log, float(t[0])):
        out.append(Problem("scenario", None, f"the log begins inside the rig's scenario: its first BrakePressureDemand "
                           f"(t={float(t[0]):.3f} s) already says RigState {('run', 'end')[int(state[0]) - 1]} (the "
                           "recorder started after the scenario; start it before the rig)", 1))
    # a rig restarted within the log: its scenario starts again (RigState goes back: end -> wait or run,
    # run -> wait)
    restarts = np.flatnonzero(state[1:] < state[:-1]) + 1
    if restarts.size:
        out.append(Problem("scenario", None, f"the rig's scenario runs {restarts.size + 1} times in the log: it starts "
                           f"again at t={float(t[restarts[0]]):.3f} s (a rig restarted; judge each run's log apart)",
                           int(restarts.size)))
    t0 = float(t[first])
    if ends.size:
        t1 = float(t[ends[0]])
    else:
        t1 = float(t[running[-1]])
        out.append(Problem("scenario", None, f"the rig's scenario does not end in the log: the last of its "
                           f"BrakePressureDemand frames (t={t1:.3f} s) says RigState run and no end frame follows "
                           f"(the log ends at t={end:.3f} s: the rig stopped, or the recording was cut short)", 1))
    if t1 <= t0:
        return out
    if ends.size and counts.get("PlantPressures"):  # a rig stops at its end frame: its frames after it are no end
        slack = codec.cycle_time_s("BrakePressureDemand") or 0.010  # a demand period: what a rig's last tick sends
        tp = log.messages("PlantPressures")
        after = tp[tp > t1 + slack]
        if after.size and not restarts.size:
            out.append(Problem("scenario", None, f"the rig sent PlantPressures for {float(after[-1]) - t1:.3f} s "
                               f"after its end frame at t={t1:.3f} s (an end frame in the middle of a run?)",
                               int(after.size)))
    # every periodic message the run sends covers the scenario's window
    for name, n in counts.items():
        cycle = codec.cycle_time_s(name)
        if not n or not cycle:
            continue
        ts = log.messages(name)
        inside = ts[(ts >= t0 - STREAM_SLACK_CYCLES * cycle) & (ts <= t1 + STREAM_SLACK_CYCLES * cycle)]
        slack = STREAM_SLACK_CYCLES * cycle
        if not inside.size:
            out.append(Problem("stream", None, f"{name}: no frame during the scenario ({t0:.3f}..{t1:.3f} s); its "
                               f"{n} frames lie outside it", n))
        elif inside[-1] < t1 - slack:
            out.append(Problem("stream", None, f"{name} stops at t={float(inside[-1]):.3f} s, "
                               f"{t1 - float(inside[-1]):.3f} s before the scenario's end (its sender died or left "
                               "the bus)", 1))
        elif inside[0] > t0 + slack:
            out.append(Problem("stream", None, f"{name} starts at t={float(inside[0]):.3f} s, "
                               f"{float(inside[0]) - t0:.3f} s after the scenario's start (its sender came late)", 1))
    sent = [*RATED, *_ALWAYS, *(_CHANNELS_3_4 if channels >= 3 else ())]
    for name in dict.fromkeys(sent):  # what a run of this many channels sends: the rig's and the ECU's frames
        if name not in codec.message_names:
            continue
        if not counts.get(name) and codec.cycle_time_s(name):
            fid = codec.frame_id(name)
            if any(f.id == fid for f, _ in log.undecodable):  # there, but not decodable: a problem listed already
                continue
            out.append(Problem("stream", None, f"{name}: no frame in the log (its sender was not on the bus)", 0))
    settle = t0 + SETTLE_S  # a rig without a standstill starts its scenario with the ECU's first periods
    if counts.get("EcuStatusA"):
        te, es = log.series("EcuState", checked=True)
        sel = (te >= t0) & (te <= t1)
        if sel.any():
            te, es = te[sel], es[sel]
            ran = np.flatnonzero(es == ECU_RUN)
            if ran.size and te[ran[0]] <= settle:  # init before the ECU's first run, at the start: its start-up
                te, es = te[ran[0]:], es[ran[0]:]
            for value in sorted({int(v) for v in es if int(v) != ECU_RUN}):
                since, span, k = _spans(te, es == value, t1)
                faults = ""
                if value == 2:  # safe: the faults behind it, as the ECU sent them then
                    tf, fv = log.series("EcuFaults", checked=True)
                    at = fv[tf >= since]
                    faults = f", EcuFaults 0x{int(at[0]):02X}" if at.size else ""
                out.append(Problem("ecu_state", None, f"the ECU was in state {_STATE_NAMES.get(value, value)} for "
                                   f"{span:.3f} s of the scenario ({t0:.3f}..{t1:.3f} s), first at t={since:.3f} s"
                                   f"{faults}: not controlling", k))
    for ch in range(1, channels + 1):
        sig = f"CommandTimeout{ch}"
        try:
            tc, cv = log.series(sig, checked=True)
        except Exception:  # the DBC has no such signal, or its frames are not in the log
            continue
        sel = (tc >= t0) & (tc <= t1)
        tc, cv = tc[sel], cv[sel]
        commanded = np.flatnonzero(cv == 0)
        if commanded.size and tc[commanded[0]] <= settle:  # de-energised until the ECU's first command: start-up
            tc, cv = tc[commanded[0]:], cv[commanded[0]:]
        if cv.size and (cv != 0).any():
            since, span, k = _spans(tc, cv != 0, t1)
            out.append(Problem("command_timeout", None, f"the plant de-energised valve {ch} for a command timeout "
                               f"for {span:.3f} s of the scenario, first at t={since:.3f} s (no valid ValveCommand "
                               "came)", k))
    for ch in range(1, channels + 1):
        try:
            tdn, dn = log.series(f"Deenergised{ch}", checked=True)
            tdm, dm = log.series(f"PressureDemand{ch}", checked=True)
        except Exception:
            continue
        sel = (tdn >= settle) & (tdn <= t1)
        wanted = dm[(tdm >= t0) & (tdm <= t1)]
        if sel.any() and (dn[sel] != 0).all() and wanted.size and float(wanted.max()) > 0.0:
            out.append(Problem("deenergised", None, f"valve {ch} was de-energised all through the scenario while its "
                               f"demand rose to {float(wanted.max()):.3f} MPa (an ECU that does not control channel "
                               f"{ch}: run it with --channels {channels}?)", 1))
    # timing, with hil run's limits
    span = t1 - t0
    for name in RATED:
        cycle = codec.cycle_time_s(name)
        if not cycle or not counts.get(name):
            continue
        ts = log.messages(name)
        inside = ts[(ts >= t0) & (ts <= t1)]
        if name == "PlantPressures":
            expected = int(round(span / cycle))
            if expected and inside.size < MIN_FRACTION * expected:
                out.append(Problem("frames", None, f"the log holds {inside.size} of the {expected} PlantPressures "
                                   f"frames of the scenario's {span:.3f} s ({inside.size / expected:.1%}; limit "
                                   f"{MIN_FRACTION:.0%})", expected - int(inside.size)))
            ecu_cycle = codec.cycle_time_s("ValveCommandA") or 0.010
            if inside.size > 1:
                gaps = np.diff(inside)
                worst = int(np.argmax(gaps))
                long_gaps = int(np.count_nonzero(gaps > ecu_cycle + 1e-9))
                if long_gaps:
                    out.append(Problem("gap", None, f"PlantPressures: {long_gaps} gap(s) in the scenario longer than "
                                       f"one ECU period ({ecu_cycle * 1e3:g} ms), the longest "
                                       f"{gaps[worst] * 1e3:.1f} ms at t={float(inside[worst]):.3f} s", long_gaps))
        if inside.size > 1 and inside[-1] > inside[0]:
            rate = (inside.size - 1) / float(inside[-1] - inside[0])
            hz = 1.0 / cycle
            if abs(rate - hz) > RATE_TOL * hz:
                out.append(Problem("rate", None, f"{name} at {rate:.1f} Hz during the scenario, outside {hz:g} Hz "
                                   f"+- {RATE_TOL:.0%}", 1))
    return out
