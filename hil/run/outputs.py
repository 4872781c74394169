"""A run's output files: node reports, events.jsonl, the fault log, summary.json written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    pass
from hil.run.settings import ALL_CONTROLLERS


def node_report(node: Any) -> dict[str, Any]:
    """What a node knows at the end of its life: stats, E2E counts and transitions, safe-state figures."""
    out = {"stats": dict(node.stats), "e2e": node.e2e_summary(), "safety": node.safety(),
           "events": node.event_list()}
    true = getattr(node, "true_tracking", None)
    if callable(true):
        out["true_tracking"] = true()
    return out


def merge_reports(role: str, reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One role's report over all its instances (a restarted node is a new instance)."""
    if not reports:
        return {"instances": 0}
    last = reports[-1]
    events: list[Any] = []
    for r in reports:
        events.extend(r.get("events", []))
    return {**{k: v for k, v in last.items() if k != "events"}, "instances": len(reports),
            "previous": [{k: v for k, v in r.items() if k != "events"} for r in reports[:-1]],
            "events": events}


def write_events(out_dir: Path, nodes: dict[str, dict[str, Any]]) -> int:
    """DIR/events.jsonl: every node event (E2E status other than OK, transitions, timeouts ...), time order."""
    rows = []
    for role, rep in nodes.items():
        for t, what, where, detail in rep.get("events", []):
            rows.append({"t": t, "node": role, "what": what, "where": where, "detail": detail})
    rows.sort(key=lambda r: r["t"])
    with open(out_dir / "events.jsonl", "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    return len(rows)


def merge_fault_logs(out_dir: Path) -> None:
    """faults.<who>.jsonl of every process -> one DIR/faults.jsonl in time order (the parts are removed)."""
    parts = sorted(out_dir.glob("faults.*.jsonl"))
    if not parts:
        return
    rows = []
    for part in parts:
        for line in part.read_text(encoding="utf-8").splitlines():
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a process killed mid-line: the line is incomplete
        part.unlink()
    rows.sort(key=lambda r: (r.get("t", 0.0), r.get("event", 0)))
    with open(out_dir / "faults.jsonl", "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")


def read_fault_log(out_dir: Path) -> list[dict[str, Any]]:
    path = out_dir / "faults.jsonl"
    if not path.exists():
        return []
    from hil.run.faults import load_injections

    return load_injections(path)

#: what a run writes into its output folder; a new run removes these first, so a folder never mixes two runs
RUN_OUTPUTS = ("summary.json", "candump.log", "report.png", "events.jsonl", "faults.jsonl", "candump.mf4")


def write_mf4(entry: dict[str, Any], dbc: str | None) -> None:
    """``hil run --mf4``: candump.mf4 beside the controller's candump.log (``entry["log"]``), in ``entry["mf4"]``;
    when it cannot be written, no file and no ``mf4`` key: the reason joins ``report_problem`` (the run is
    degraded, its figures stand)."""
    from hil.analysis.export import export_log
    from hil.errors import HilError

    target = Path(entry["log"]).with_name("candump.mf4")
    try:
        export_log(entry["log"], target, "mf4", dbc)
    except (HilError, OSError) as err:
        problem = f"{target}: not written ({err})"
        entry["report_problem"] = f"{entry['report_problem']}; {problem}" if entry.get("report_problem") else problem
        return
    entry["mf4"] = str(target)


def clear_outputs(out: Path, controllers: list[str]) -> list[str]:
    """Remove what an earlier run left in ``out`` (its files and its per-controller folders); returns them.

    Takes the folder's lock first (:func:`hil.files.lock_out_dir`, released by the run's last
    :func:`write_summary`): a second run into a folder a run is writing into ends here, before it touches
    anything, with one line naming the first run's pid."""
    from hil.files import check_removable, lock_out_dir

    lock_out_dir(out)
    removed = []
    folders = [d for d in [out, *[out / c for c in sorted({*ALL_CONTROLLERS, *controllers})]] if d.is_dir()]
    check_removable([d / name for d in folders for name in RUN_OUTPUTS]
                    + [f for d in folders for f in d.glob("faults.*.jsonl")])
    for d in folders:
        for name in RUN_OUTPUTS:
            f = d / name
            if f.exists() or f.is_symlink():
                f.unlink()
                removed.append(str(f))
        for f in d.glob("faults.*.jsonl"):
            f.unlink()
            removed.append(str(f))
        if d != out and not any(d.iterdir()):
            d.rmdir()  # only when empty: a user's own files are never deleted
    return removed


#: a file of this size is held back beside summary.json while a run goes on, so that a run that filled the disk can
#: still write its verdict (the final summary of a run is 15-70 kB)
RESERVE_NAME = ".hil-summary-reserve"
RESERVE_BYTES = 128 * 1024


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """summary.json, atomically (temp file + rename): a reader sees the old file or the whole new one.

    The first summary of a run (status "running") also holds back :data:`RESERVE_BYTES` on the disk; a later one
    that finds the disk full gives that space up and is written into it, then says so as a one-line
    :class:`~hil.errors.ConfigError` (a full disk is exit status 2). The last summary of a run (any other status),
    or one that cannot be written, ends the run's hold on the folder: the reserve goes and the lock is released.
    """
    import errno

    from hil.errors import ConfigError as _CE
    from hil.files import unlock_out_dir

    reserve = out / RESERVE_NAME
    done = summary.get("status") != "running"
    try:
        try:
            _write_json(out, summary)
        except OSError as err:
            if err.errno != errno.ENOSPC or not reserve.exists():
                raise _CE(f"{out / 'summary.json'}: cannot write the summary ({err.strerror or err}); "
                          "free space or choose another --out") from err
            reserve.unlink()
            try:
                _write_json(out, summary)
            except OSError as again:
                raise _CE(f"{out / 'summary.json'}: cannot write the summary ({again.strerror or again}), not even "
                          "into the space held back for it; free space or choose another --out") from again
            raise _CE(f"{out / 'summary.json'}: the disk is full ({err.strerror or err}); the summary (status "
                      f"{summary.get('status')}) was written into the space held back for it; free space or "
                      "choose another --out") from err
        if not done and not reserve.exists():
            _hold_back(reserve)
    except BaseException:
        done = True  # the run does not go on after a summary it could not write
        raise
    finally:
        if done:
            reserve.unlink(missing_ok=True)
            unlock_out_dir(out)


def _write_json(out: Path, summary: dict[str, Any]) -> None:
    tmp = out / ".summary.json.tmp"
    try:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / "summary.json")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _hold_back(reserve: Path) -> None:
    """Write the reserve file; a disk too full for it already is no error (the run finds out soon enough)."""
    try:
        with open(reserve, "wb") as fh:
            fh.write(bytes(RESERVE_BYTES))
    except OSError:
        reserve.unlink(missing_ok=True)
