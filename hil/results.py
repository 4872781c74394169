"""The public JSON files, described as typed structures: what a user's scripts may rely on.

``summary.json`` (``hil run``), ``faults.json`` (``hil faults``), ``table2.json`` (``hil paper table2``) and
``campaign.json`` (``hil campaign``). Keys listed here are always there (``total=False`` blocks: when the run
got that far); blocks typed ``dict[str, Any]`` are diagnostics whose inner keys may change between versions.
Units are in the key names (``_MPa``, ``_s``, ``_ms``, ``_Hz``). :func:`problems` checks a loaded file
against its structure; the tests run it on files real runs wrote.
"""

from __future__ import annotations

import types
import typing
from typing import Any, Literal, TypedDict, Union, get_args, get_origin, get_type_hints

__all__ = ["Campaign", "ControllerSummary", "FaultCase", "FaultsReport", "RunSummary", "Table2", "Table2Row",
           "Tracking", "problems"]

Status = Literal["running", "ok", "degraded", "failed", "interrupted"]


class Tracking(TypedDict):
    """Wheel pressure against the rig's demand over the scenario window of the log."""

    window_s: list[float]
    span_s: float
    channels: int
    samples: int
    samples_failing_crc: int  #: wheel frames in the window left out because their E2E CRC fails
    rmse_MPa_by_channel: list[float]
    rmse_MPa: float
    reference: str


class _ControllerRequired(TypedDict):
    status: Status
    problems: list[str]


class ControllerSummary(_ControllerRequired, total=False):
    """One controller's run, judged from its candump.log (``controllers.NAME`` of summary.json)."""

    rmse_MPa: float
    rmse_MPa_by_channel: list[float]
    rmse_true_MPa: float  #: the plant's true wheel pressures against the demand it sent (not from the bus)
    rmse_true_MPa_by_channel: list[float]
    rmse_reference: str
    tracking: Tracking | None
    frames: dict[str, int]
    rates_hz: dict[str, float]
    max_gap_ms: dict[str, float]
    bad_frames: int
    unknown_ids: list[str]
    error_frames: int
    log_span_s: float
    log_problems: list[str]
    log: str
    timing: dict[str, Any]
    nodes: dict[str, Any]
    events: int
    injections: dict[str, Any]


class _RunRequired(TypedDict):
    status: Status
    problems: list[str]
    duration_s: float
    scenario: str
    seed: int
    mode: Literal["lockstep", "realtime"]
    controllers: dict[str, ControllerSummary]


class RunSummary(_RunRequired, total=False):
    """summary.json: the verdict first (``status``, ``problems``), then one block per controller."""

    scenario_source: str
    table: str | None
    params: dict[str, float]
    dbc: str | None
    faults: dict[str, Any]
    timing: dict[str, Any] | None
    bus: dict[str, Any] | None
    lockstep: dict[str, float]


class FaultCase(TypedDict):
    """One row of the fault matrix."""

    fault: str
    injected: int
    detected: int
    reaction_ms: float | None
    outcome: str
    protected: bool
    lost_frames: int
    expected_lost: int
    unexpected_lost: int
    false_alarms: int
    bound_ms: float | None


class FaultsReport(TypedDict):
    """faults.json."""

    mode: Literal["lockstep", "realtime"]
    controller: str
    scenario: str
    duration_s: float
    cases: list[FaultCase]
    all_pass: bool


class Table2Row(TypedDict):
    """One method of Table 2."""

    method: str
    rmse_MPa: float
    rmse_MPa_by_channel: list[float]
    improvement_vs_pwm: float


class Table2MethodRow(Table2Row, total=False):
    """A method's row: also the paper's figure (None for this project's adaptive law) and the same scenario
    through the CAN nodes."""

    paper_rmse_MPa: float | None
    rmse_MPa_1kHz: float
    rmse_true_MPa: float  #: no CAN, true wheel pressure
    #: through the CAN nodes in lockstep (classic DBC): what the ECU measured (the decoded frame less the
    #: sensor zero it learnt at the standstill)
    rmse_MPa_can: float
    rmse_MPa_frames_can: float  #: ... the decoded frames alone
    rmse_true_MPa_can: float  #: ... true wheel pressure
    rmse_MPa_can_fd: float  #: through the CAN FD variant (--dbc fd)
    rmse_MPa_frames_can_fd: float
    rmse_true_MPa_can_fd: float
    identified_lines_can_fd: list[dict[str, float]]  #: smc-lpd-adaptive: each channel's line at the end


class Table2(TypedDict):
    """table2.json (``rows``: the paper's methods and the printed-law variant)."""

    experiment: Literal["table2"]
    scenario: str
    seed: int
    rate_Hz: int
    rows: list[Table2MethodRow]


class CampaignController(TypedDict):
    rmse_MPa_mean: float
    rmse_MPa_median: float
    rmse_MPa_p95: float
    rmse_MPa_max: float


class CampaignPerValve(TypedDict):
    file: str  #: rmse.npy beside campaign.json: one row per controller, one column per valve
    rows: list[str]  #: the controllers, in row order
    unit: str


class Campaign(TypedDict):
    """campaign.json: every controller over the same drawn valves (the per-valve RMSE in rmse.npy)."""

    valves: int
    seed: int
    duration_s: float
    tolerances: dict[str, float | list[float]]
    controllers: dict[str, CampaignController]
    elapsed_s: float
    jobs: int
    engine: str  #: "dask" or "in-process"
    workers: int
    scheduler: str | None
    chunk_valves: int
    draw_block_valves: int
    valve_steps_per_s: float
    per_valve: CampaignPerValve


def problems(value: object, schema: Any, where: str = "$") -> list[str]:
    """Where ``value`` (loaded JSON) departs from ``schema`` (a TypedDict or a typing expression); [] if it
    conforms. Extra keys are allowed (diagnostics grow); missing required keys and wrong types are not."""
    origin = get_origin(schema)
    if schema is Any:
        return []
    if isinstance(schema, type) and typing.is_typeddict(schema):
        if not isinstance(value, dict):
            return [f"{where}: expected an object, got {type(value).__name__}"]
        required: frozenset[str] = getattr(schema, "__required_keys__", frozenset())
        out = [f"{where}: missing key '{k}'" for k in sorted(required) if k not in value]
        for key, hint in get_type_hints(schema).items():
            if key in value:
                out += problems(value[key], hint, f"{where}.{key}")
        return out
    if origin is Literal:
        return [] if value in get_args(schema) else [f"{where}: {value!r} is not one of {get_args(schema)}"]
    if origin in (Union, types.UnionType):
        options = [problems(value, arg, where) for arg in get_args(schema)]
        return [] if any(not o for o in options) else min(options, key=len)
    if schema is type(None):
        return [] if value is None else [f"{where}: expected null, got {type(value).__name__}"]
    if origin is list:
        if not isinstance(value, list):
            return [f"{where}: expected a list, got {type(value).__name__}"]
        (item,) = get_args(schema)
        return [p for i, v in enumerate(value) for p in problems(v, item, f"{where}[{i}]")]
    if origin is dict:
        if not isinstance(value, dict):
            return [f"{where}: expected an object, got {type(value).__name__}"]
        _, item = get_args(schema)
        return [p for k, v in value.items() for p in problems(v, item, f"{where}.{k}")]
    if schema is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return [] if ok else [f"{where}: expected a number, got {type(value).__name__}"]
    if schema in (int, str, bool):
        ok = isinstance(value, schema) and not (schema is int and isinstance(value, bool))
        return [] if ok else [f"{where}: expected {schema.__name__}, got {type(value).__name__}"]
    raise TypeError(f"{where}: no check for {schema!r}")
