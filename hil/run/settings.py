"""The run's fixed numbers: the controllers of `--controller all` and the start handshake's timing.

The periods are not here: they are the DBC's cycle times (:meth:`hil.sim.kernel.Schedule.from_codec`).
"""

from __future__ import annotations

#: `--controller all`: the paper's four methods in its order, then this project's adaptive law (Table 2's rows)
ALL_CONTROLLERS = ("pwm", "ol-lpd", "smc", "smc-lpd", "smc-lpd-adaptive")
MAX_DURATION_S = 7 * 86400.0  #: the longest run this tool takes (a week), from the command line or a scenario
START_DELAY_S = 0.3  #: from "everyone connected" to the common start instant [s]
READY_TIMEOUT_S = 30.0  #: longest wait for a child to report ready [s]

FRESH_WAIT_S = 0.0006
"""Real time: how long the ECU waits after draining for the PlantPressures frame of its own tick (the local
bus relays a frame in 0.15-0.3 ms, p99 under 1 ms here): controlling on it rather than on the frame 1 ms older
takes the sensor-to-valve latency from 2 ms to 1 ms in most periods (docs/performance.md). Lockstep never waits."""
