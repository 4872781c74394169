"""Calibration tables on disk: the JSON ``hil calibrate`` writes and ``hil ecu --table`` reads.

Format (MPa and mA at this edge, SI inside :class:`ecu.calibration.CalibrationTable`)::

    {"temperature_C": 20.0, "source": "...",
     "channels": [{"channel": 1, "slope_mA_per_MPa": 43.5, "offset_mA": 85.8,
                   "points": [[current_mA, drop_MPa], ...], "residual_MPa": 0.004}, ...]}

``points`` are the measured (current, settled drop) pairs; the ECU uses the fitted line of eq (21)
(``slope``, ``offset``), as the paper's look-up table does.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from ecu.calibration import CalibrationTable, line_problem
from hil.errors import ConfigError

__all__ = ["load_table", "save_table", "table_entry"]

MPA = 1.0e6


#: the keys of a channel's entry: table_entry's, and what `hil calibrate` adds (hil.run.calibrate.write_table)
_ENTRY_KEYS = frozenset({"channel", "slope_mA_per_MPa", "offset_mA", "points", "residual_MPa", "excluded", "settled"})

def table_entry(channel: int, table: CalibrationTable, residual_MPa: float) -> dict[str, Any]:
    """One channel's entry of a table file."""
    return {"channel": channel, "slope_mA_per_MPa": table.slope * 1e3 * MPA, "offset_mA": table.offset * 1e3,
            "points": [[round(i * 1e3, 4), round(d / MPA, 6)] for i, d in zip(table.currents, table.drops)],
            "residual_MPa": residual_MPa}


def save_table(path: str | os.PathLike[str], entries: list[dict[str, Any]], temperature_C: float | None,
               **meta: Any) -> None:
    """Write a table file (entries from :func:`table_entry`)."""
    doc = {"temperature_C": temperature_C, **meta, "channels": entries}
    from hil.files import write_text_atomic

    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")  # a failed write keeps the old table whole


def _num(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: '{key}' is {v!r}, not a finite number; rerun `hil calibrate` or fix it")
    return float(v)


def load_table(path: str | os.PathLike[str]) -> tuple[list[CalibrationTable], str]:
    """Tables per channel (channel order) and a short description; ConfigError naming the problem."""
    from hil.files import read_regular

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"--table {p}: no such file; make one with `hil calibrate --out {p}`")
    raw = read_regular(p, "calibration table", 1024 * 1024, ConfigError)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"--table {p}: not a readable JSON table ({err}); make one with `hil calibrate`") from err
    except RecursionError as err:  # nested far deeper than any table: it was a traceback
        raise ConfigError(f"--table {p}: not a readable JSON table (nested too deeply); make one with "
                          "`hil calibrate`") from err
    if not isinstance(doc, dict) or not isinstance(doc.get("channels"), list) or not doc["channels"]:
        raise ConfigError(f"--table {p}: needs a non-empty 'channels' list; make one with `hil calibrate`")
    tables: list[tuple[int, CalibrationTable]] = []
    for j, entry in enumerate(doc["channels"]):
        where = f"--table {p}: channels[{j}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where} is not an object")
        unknown = sorted(set(entry) - _ENTRY_KEYS)
        if unknown:  # a typo ('slop') left the value it meant unread
            import difflib

            close = difflib.get_close_matches(unknown[0], sorted(_ENTRY_KEYS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown key '{unknown[0]}'{hint}; the keys are "
                              f"{', '.join(sorted(_ENTRY_KEYS))}")
        ch = entry.get("channel", j + 1)
        if isinstance(ch, bool) or not isinstance(ch, int) or not 1 <= ch <= 4:
            raise ConfigError(f"{where}: 'channel' is {ch!r}, not 1..4")
        slope = _num(where, "slope_mA_per_MPa", entry.get("slope_mA_per_MPa"))
        offset = _num(where, "offset_mA", entry.get("offset_mA"))
        problem = line_problem(slope * 1e-3 / MPA, offset * 1e-3)  # the rule of a UDS write
        if problem is not None:
            raise ConfigError(f"{where}: {problem}; recalibrate (`hil calibrate`)")
        base = CalibrationTable.from_line(slope * 1e-3 / MPA, offset * 1e-3)
        points = entry.get("points") or []
        try:
            cur = tuple(float(a) * 1e-3 for a, _ in points)
            drops = tuple(float(b) * MPA for _, b in points)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: 'points' must be [[current_mA, drop_MPa], ...]") from None
        table = CalibrationTable(cur, drops, base.slope, base.offset) if len(cur) >= 2 else base
        tables.append((ch, table))
    chans = [c for c, _ in tables]
    if sorted(chans) != list(range(1, len(chans) + 1)):
        raise ConfigError(f"--table {p}: channels {chans}; give channels 1..N once each")
    t = doc.get("temperature_C")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
        raise ConfigError(f"--table {p}: 'temperature_C' is {t!r}, not a finite number (or leave it out)")
    desc = f"{len(tables)} channel(s)" + (f", calibrated at {t:g} degC" if isinstance(t, (int, float)) else "")
    return [tb for _, tb in sorted(tables, key=lambda x: x[0])], desc
