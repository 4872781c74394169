"""Write tests/data/sample_candump.log: half a second of plausible brake-hil traffic on vcan0.

Re-run it (``python tests/data/make_sample_log.py``) after a DBC change; the output is deterministic
(fixed seed, fixed start time), so the committed log only changes when this script or the DBC does.

What the log contains, so tests can state expectations:

* PlantPressures every 1 ms, with 15 us timing jitter (none on the very first frame, at t = 0 exactly);
  the frame due at t = 250 ms is missing, as after a skipped overrun, so the worst gap is about 2 ms and
  ends at about t = 0.251 s;
* ValveCommandA, EcuStatusA every 10 ms (phases 0.3 and 0.35 ms), PlantStatusA every 10 ms (phase 5.2 ms),
  AmbientTemperature every 100 ms (phase 7.4 ms), 23.5 degC;
* channel 1 tracks a ramp: PressureRef1 rises from 0 at t = 0.1 s to 4 MPa at t = 0.4 s and holds;
  WheelPressure1 follows 4 ms behind with 8 kPa noise; MasterPressure stays near 5 MPa;
* valve 1 is Off until t = 0.1 s, then in Current mode at 800 mA; its coil current follows with a 3 ms time
  constant, so CoilCurrent1 (sampled by PlantStatusA) first exceeds 400 mA at t = 0.1052 s.

Times in the log are absolute (epoch 1 700 000 000 s); hil.analysis.candump makes them relative to the first frame,
which is at START exactly, so relative times equal the times above.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import can
import numpy as np

from hil.analysis.candump import open_writer
from hil.wire.codec import Codec, load_database
from hil.wire.e2e import next_counter

START = 1_700_000_000.0
DURATION = 0.5
SEED = 20171
JITTER_S = 15e-6
DROPPED_PRESSURE_FRAME = 250
RAMP_T0, RAMP_T1, RAMP_TOP = 0.1, 0.4, 4.0  # s, s, MPa
VALVE_ON_AT, COIL_CMD_MA, COIL_TAU_S = 0.1, 800.0, 0.003


def ramp(t: float) -> float:
    return RAMP_TOP * min(max((t - RAMP_T0) / (RAMP_T1 - RAMP_T0), 0.0), 1.0)


def coil_current(t: float) -> float:
    return 0.0 if t < VALVE_ON_AT else COIL_CMD_MA * (1.0 - math.exp(-(t - VALVE_ON_AT) / COIL_TAU_S))


def frames() -> list[tuple[float, str, dict[str, float]]]:
    rng = np.random.default_rng(SEED)
    out: list[tuple[float, str, dict[str, float]]] = []

    def jitter() -> float:
        return float(np.clip(rng.normal(0.0, JITTER_S), -3 * JITTER_S, 3 * JITTER_S))

    for k in range(int(DURATION * 1000)):
        t = k * 1e-3
        if k == DROPPED_PRESSURE_FRAME:
            continue
        wheel1 = ramp(t - 0.004) + rng.normal(0.0, 0.008)
        signals = {
            "MasterPressure": 5.0 + rng.normal(0.0, 0.004),
            "WheelPressure1": min(max(wheel1, 0.0), 10.23),
            "WheelPressure2": abs(rng.normal(0.0, 0.004)),
            "WheelPressure3": abs(rng.normal(0.0, 0.004)),
            "WheelPressure4": abs(rng.normal(0.0, 0.004)),
        }
        out.append((t + jitter() if k else t, "PlantPressures", signals))
    for k in range(int(DURATION * 100)):
        base = k * 10e-3
        on = base + 3e-4 >= VALVE_ON_AT
        out.append(
            (
                base + 3e-4 + jitter(),
                "ValveCommandA",
                {
                    "ValveMode1": 1 if on else 0,
                    "CoilCurrentCmd1": COIL_CMD_MA if on else 0.0,
                    "ValveMode2": 0,
                },
            )
        )
        out.append(
            (
                base + 3.5e-4 + jitter(),
                "EcuStatusA",
                {"ActiveController": 3, "EcuState": 1, "PressureRef1": ramp(base), "PressureRef2": 0.0},
            )
        )
        t_status = base + 5.2e-3
        current = coil_current(t_status)
        out.append(
            (
                t_status + jitter(),
                "PlantStatusA",
                {
                    "CoilCurrent1": current,
                    "SpoolPosition1": 0.25 * current / COIL_CMD_MA,
                    "Deenergised1": 0 if t_status >= VALVE_ON_AT else 1,
                    "Deenergised2": 1,
                },
            )
        )
    for k in range(int(DURATION * 10)):
        out.append((k * 0.1 + 7.4e-3 + jitter(), "AmbientTemperature", {"AmbientTemperature": 23.5}))
    out.sort(key=lambda item: item[0])
    return out


def write(path: Path) -> int:
    codec = Codec(load_database())
    counters = dict.fromkeys(codec.message_names, 0)
    count = 0
    with open_writer(path, channel="vcan0") as writer:
        for t, name, signals in frames():
            data = codec.encode(name, signals, counters[name])
            counters[name] = next_counter(counters[name])
            msg = can.Message(
                timestamp=START + t,
                arbitration_id=codec.frame_id(name),
                is_extended_id=False,
                data=data,
                channel="vcan0",
            )
            writer.on_message_received(msg)
            count += 1
    return count


def main(argv: list[str]) -> int:
    path = Path(argv[1]) if len(argv) > 1 else Path(__file__).with_name("sample_candump.log")
    count = write(path)
    print(f"wrote {count} frames to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
