"""The one codec for every frame on the bus, built from dbc/brake_hil.dbc.

Both nodes (plant and ECU) and every log analysis code frames through :class:`Codec`, so signal names,
scales and the E2E trailer have a single source: the DBC. cantools parses the DBC; at construction the
codec compiles each message into a small Python function of integer shifts and masks with the DBC's
constants inlined (see ``_generate``), because cantools' strict encode costs about 9 us per frame and the
plant sends one frame per millisecond. ``tests/test_codec.py`` proves the compiled path bit-exact against
cantools' own ``Message.encode``/``decode``.

What cantools does not do and this module adds:

* range checks on encode that cannot be bypassed (NaN, inf, out-of-range and misspelt signal names all raise
  :class:`~hil.errors.CodecError`), and optional range checks on decode;
* the E2E trailer (``AliveCounter``, ``Crc``) filled in by :mod:`hil.wire.e2e`;
* validation of the DBC itself (duplicate frame IDs are only a logged warning in cantools).
"""

from __future__ import annotations

import difflib
import importlib.resources
import math
import os
import timeit
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from hil.errors import CodecError, DbcError
from hil.wire import e2e

__all__ = [
    "E2E_SIGNALS",
    "REQUIRED_SIGNALS",
    "Codec",
    "benchmark",
    "default_dbc_path",
    "load_database",
    "validate_database",
]

E2E_SIGNALS: dict[str, tuple[int, int]] = {"AliveCounter": (52, 4), "Crc": (56, 8)}
"""E2E trailer signals and their (start bit, length); the layout :mod:`hil.wire.e2e` implements."""


def _channels(template: tuple[str, ...], channels: tuple[int, ...]) -> tuple[str, ...]:
    return tuple(f"{name}{ch}" for ch in channels for name in template)


_STATUS = ("CoilCurrent", "SpoolPosition", "Deenergised", "CommandTimeout")
_COMMAND = ("CoilCurrentCmd", "ValveMode", "PwmDuty")

REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    "PlantPressures": ("MasterPressure", *_channels(("WheelPressure",), (1, 2, 3, 4))),
    "PlantStatusA": _channels(_STATUS, (1, 2)),
    "PlantStatusB": _channels(_STATUS, (3, 4)),
    "AmbientTemperature": ("AmbientTemperature",),
    "ValveCommandA": _channels(_COMMAND, (1, 2)),
    "ValveCommandB": _channels(_COMMAND, (3, 4)),
    "EcuStatusA": ("ActiveController", "EcuFaults", "PressureRef1", "PressureRef2", "EcuState"),
    "EcuStatusB": ("PressureRef3", "PressureRef4"),
    "BrakePressureDemand": (*_channels(("PressureDemand",), (1, 2, 3, 4)), "RigState"),
    "BrakePressureDemandNext": _channels(("PressureDemandNext",), (1, 2, 3, 4)),
}
"""Messages the project's code relies on, with the payload signals each must carry (E2E trailer aside)."""

_FIX = "or use the packaged dbc/brake_hil.dbc"

# A value this many LSBs beyond a range limit still encodes to the limit's raw value. Without it a pressure
# computed in Pa and scaled to MPa could miss the upper limit by one ulp and be refused.
_RANGE_SLACK_LSB = 1e-6


def default_dbc_path() -> Path:
    """Path of the DBC shipped in the ``dbc`` package."""
    return Path(str(importlib.resources.files("dbc").joinpath("brake_hil.dbc")))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def load_database(path: str | os.PathLike[str] | None = None, max_bytes: int = 10 * 1024 * 1024) -> Database:
    """Load and validate a DBC file (the packaged one by default).

    Raises :class:`DbcError` with a one-line message naming the file and the problem when the file cannot be
    read or parsed, or when :func:`validate_database` rejects it. Only a regular file of at most
    ``max_bytes`` (10 MiB; the packaged DBC has a few kB) is read: ``/dev/zero``, a FIFO, a directory or a
    bigger file is refused without reading it.
    """
    import io
    import stat

    source = Path(path) if path is not None else default_dbc_path()
    try:
        # non-blocking: opening a FIFO must not wait for a writer; the checks are on the open descriptor
        fd = os.open(source, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise DbcError(f"{source}: not a regular file (a device, FIFO or directory); give a .dbc file {_FIX}")
            limit = f"more than the {max_bytes / 2**20:g} MiB a DBC file may have; give the right file {_FIX}"
            if st.st_size > max_bytes:
                raise DbcError(f"{source}: {st.st_size} bytes, {limit}")
            with os.fdopen(os.dup(fd), "rb") as fh:
                raw = fh.read(max_bytes + 1)
        finally:
            os.close(fd)
        if len(raw) > max_bytes:
            raise DbcError(f"{source}: {limit}")
        # as cantools.database.load_file reads a .dbc: cp1252, undecodable bytes replaced, universal newlines
        text = io.TextIOWrapper(io.BytesIO(raw), encoding="cp1252", errors="replace").read()
        # strict=False: cantools' own structural errors are terse; validate_database reports them with a fix.
        db = cantools.database.load_string(text, database_format="dbc", strict=False)
    except FileNotFoundError as err:
        raise DbcError(f"{source}: no such DBC file; check the path {_FIX}") from err
    except OSError as err:
        raise DbcError(
            f"{source}: cannot read the DBC file ({err.strerror or err}); check its permissions"
        ) from err
    except UnicodeDecodeError as err:
        raise DbcError(f"{source}: not a text DBC file ({err.reason}); save it as cp1252 or UTF-8") from err
    except (cantools.database.UnsupportedDatabaseFormatError, cantools.database.Error, ValueError) as err:
        raise DbcError(
            f"{source}: cannot parse the DBC ({_one_line(str(err))}); fix the syntax there {_FIX}"
        ) from err
    if not isinstance(db, Database):
        raise DbcError(f"{source}: not a CAN database; give a .dbc file {_FIX}")
    validate_database(db, str(source))
    return db


def _structure_problems(db: Database, source: str) -> list[str]:
    """Problems that would make frames ambiguous or the compiled codec wrong, for any database."""
    problems: list[str] = []
    by_id: dict[int, str] = {}
    by_name: set[str] = set()
    for msg in db.messages:
        where = f"{source}: message '{msg.name}'"
        if msg.frame_id in by_id:
            problems.append(
                f"{source}: frame ID {msg.frame_id:#x} is used by both '{by_id[msg.frame_id]}' and "
                f"'{msg.name}'; give each message its own ID"
            )
        by_id.setdefault(msg.frame_id, msg.name)
        if msg.name in by_name:
            problems.append(f"{where} is defined twice; remove or rename one of them")
        by_name.add(msg.name)
        if msg.is_extended_frame or msg.is_fd or msg.is_container:
            problems.append(
                f"{where} is not a classic CAN frame with an 11-bit ID; brake-hil uses only those"
            )
        owner: dict[int, str] = {}
        seen: set[str] = set()
        for sig in msg.signals:
            at = f"{where} signal '{sig.name}'"
            if sig.name in seen:
                problems.append(f"{at} is defined twice; rename one")
            seen.add(sig.name)
            if sig.byte_order != "little_endian":
                problems.append(f"{at} is big-endian (@0); brake-hil frames are Intel byte order, write @1")
                continue
            if sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
                problems.append(
                    f"{at} is a float or multiplexed signal; the codec supports plain integers only"
                )
                continue
            end = sig.start + sig.length
            if sig.length < 1 or end > 8 * msg.length:
                problems.append(
                    f"{at} occupies bits {sig.start}..{end - 1} but the message has only {msg.length} bytes "
                    f"(bits 0..{8 * msg.length - 1}); move or shorten the signal, or raise the DLC"
                )
                continue
            for bit in range(sig.start, end):
                if bit in owner:
                    problems.append(f"{at} overlaps signal '{owner[bit]}' at bit {bit}; move one of them")
                    break
                owner[bit] = sig.name
            problems.extend(_range_problems(sig, at))
        problems.extend(_e2e_problems(msg, where))
    return problems


def _raw_limits(length: int, signed: bool) -> tuple[int, int]:
    return (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)


def _range_problems(sig: cantools.database.can.Signal, at: str) -> list[str]:
    if sig.scale == 0:
        return [f"{at} has scale 0; give it a non-zero factor"]
    raw_lo, raw_hi = _raw_limits(sig.length, sig.is_signed)
    problems = []
    for label, value in (("minimum", sig.minimum), ("maximum", sig.maximum)):
        if value is None:
            continue
        raw = round((value - sig.offset) / sig.scale)
        if not raw_lo <= raw <= raw_hi:
            problems.append(
                f"{at} {label} {value} needs raw value {raw}, which {sig.length} bits cannot hold "
                f"({raw_lo}..{raw_hi}); narrow the range or widen the signal"
            )
    return problems


def _e2e_problems(msg: Message, where: str) -> list[str]:
    if not msg.cycle_time:
        return []
    problems = []
    names = {sig.name: sig for sig in msg.signals}
    for name, (start, length) in E2E_SIGNALS.items():
        sig = names.get(name)
        if sig is None:
            problems.append(
                f"{where} is periodic ({msg.cycle_time} ms) but lacks E2E signal '{name}' "
                f"(start bit {start}, length {length}); add it {_FIX}"
            )
        elif (sig.start, sig.length, sig.is_signed, sig.scale, sig.offset) != (start, length, False, 1, 0):
            problems.append(
                f"{where} E2E signal '{name}' is {sig.start}|{sig.length}; hil.wire.e2e expects "
                f"{start}|{length}@1+ (1,0); fix it {_FIX}"
            )
    if msg.length != e2e.FRAME_LENGTH:
        problems.append(f"{where} is periodic and E2E-protected, so its DLC must be 8, not {msg.length}")
    return problems


def validate_database(db: Database, source: str = "<dbc>") -> None:
    """Check ``db`` describes this project's bus; raise :class:`DbcError` naming the first problem found.

    Checked: every message and signal in :data:`REQUIRED_SIGNALS` is present and periodic, frame IDs and
    names are unique, every signal fits its message without overlapping another and is Intel-ordered, its
    [min|max] is representable, and every periodic message carries the E2E trailer where hil.wire.e2e expects it.
    """
    problems = _structure_problems(db, source)
    names = {msg.name: msg for msg in db.messages}
    for name, signals in REQUIRED_SIGNALS.items():
        msg = names.get(name)
        if msg is None:
            problems.append(f"{source}: message '{name}' is missing; add it {_FIX}")
            continue
        present = {sig.name for sig in msg.signals}
        for sig_name in signals:
            if sig_name not in present:
                problems.append(f"{source}: message '{name}' lacks signal '{sig_name}'; add it {_FIX}")
        if not msg.cycle_time:
            problems.append(
                f"{source}: message '{name}' has no cycle time; add "
                f'BA_ "GenMsgCycleTime" BO_ {msg.frame_id} <ms>;'
            )
    _raise_first(problems)


def _raise_first(problems: list[str]) -> None:
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise DbcError(problems[0] + more)


@dataclass(frozen=True, slots=True)
class _Field:
    name: str
    start: int
    mask: int
    sign_bit: int  # 0 for unsigned signals
    scale: float
    offset: float
    lo: float  # physical limits, inclusive, slack applied
    hi: float
    minimum: float  # physical limits as written in the DBC, for messages
    maximum: float
    unit: str


@dataclass(frozen=True, slots=True)
class _Compiled:
    name: str
    frame_id: int
    length: int
    fields: dict[str, _Field]  # every signal, DBC order, for lookups and messages
    payload: tuple[str, ...]  # payload signals, E2E trailer excluded
    payload_names: frozenset[str]
    e2e: bool
    choices: dict[str, dict[str, int]]  # signal -> label -> raw value
    encode: Callable[[Mapping[str, float | str], int], bytes]  # raises TypeError on a label
    decode: Callable[[int], dict[str, float]]  # payload as a little-endian integer -> values
    source: str  # the generated code of encode and decode, kept for debugging


def _compile_field(sig: cantools.database.can.Signal) -> _Field:
    raw_lo, raw_hi = _raw_limits(sig.length, sig.is_signed)
    field_lo = raw_lo * sig.scale + sig.offset
    field_hi = raw_hi * sig.scale + sig.offset
    if sig.scale < 0:
        field_lo, field_hi = field_hi, field_lo
    minimum = field_lo if sig.minimum is None else sig.minimum
    maximum = field_hi if sig.maximum is None else sig.maximum
    slack = abs(sig.scale) * _RANGE_SLACK_LSB
    return _Field(
        name=sig.name,
        start=sig.start,
        mask=(1 << sig.length) - 1,
        sign_bit=(1 << (sig.length - 1)) if sig.is_signed else 0,
        scale=sig.scale,
        offset=sig.offset,
        lo=minimum - slack,
        hi=maximum + slack,
        minimum=minimum,
        maximum=maximum,
        unit=sig.unit or "",
    )


def _generate(msg: Message, fields: dict[str, _Field], payload: tuple[_Field, ...], has_e2e: bool) -> str:
    """Python source of one message's encoder and decoder, every constant of the DBC inlined.

    Why generated code rather than a loop over a table: with the shifts, masks and scales as literals the
    1 kHz frame encodes in about 2 us instead of 3 and decodes in about 1 us instead of 2 on the project's
    VMs. Only numbers (``repr`` of int/float, which round-trips exactly) and ``repr`` of signal names
    reach the source. Each expression is the one cantools evaluates, ``round((v - offset) / scale)`` to
    encode and ``raw * scale + offset`` to decode, which is what makes the result bit-exact with cantools.
    """
    for f in fields.values():
        for value in (f.scale, f.offset, f.lo, f.hi):
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise DbcError(f"message '{msg.name}' signal '{f.name}' has a non-finite scale or range")
    enc = ["def encode(signals, counter):", "    get = signals.get", "    x = 0"]
    for i, f in enumerate(payload):
        enc += [
            f"    v = get({f.name!r}, 0)",
            # One chained comparison rejects NaN (every comparison is false), inf and out-of-range alike.
            f"    if not {f.lo!r} <= v <= {f.hi!r}:",
            f"        raise range_error(PAYLOAD[{i}], v)",
            f"    x |= (round((v - {f.offset!r}) / {f.scale!r}) & {f.mask:#x}) << {f.start}",
        ]
    if has_e2e:
        enc += [
            f"    if not 0 <= counter <= {e2e.COUNTER_MAX}:",
            "        raise counter_error(counter)",
            "    x |= counter << 52",
            "    return (x | crc_continue(REGISTER, x.to_bytes(7, 'little')) << 56).to_bytes(8, 'little')",
        ]
    else:
        enc.append(f"    return x.to_bytes({msg.length}, 'little')")
    dec = ["def decode(x):", "    return {"]
    for f in fields.values():
        raw = f"((x >> {f.start}) & {f.mask:#x})"
        if f.sign_bit:
            # (raw ^ s) - s sign-extends a two's-complement field whose sign bit is s.
            raw = f"(({raw} ^ {f.sign_bit:#x}) - {f.sign_bit:#x})"
        dec.append(f"        {f.name!r}: {raw} * {f.scale!r} + {f.offset!r},")
    dec.append("    }")
    return "\n".join(enc + [""] + dec) + "\n"


def _compile(msg: Message) -> _Compiled:
    fields = {sig.name: _compile_field(sig) for sig in msg.signals}
    has_e2e = set(E2E_SIGNALS) <= fields.keys()
    payload = tuple(f for f in fields.values() if not (has_e2e and f.name in E2E_SIGNALS))
    choices = {
        sig.name: {str(label): int(raw) for raw, label in sig.choices.items()}
        for sig in msg.signals
        if sig.choices
    }
    source = _generate(msg, fields, payload, has_e2e)
    name = msg.name

    def range_error(f: _Field, v: object) -> CodecError:
        return _range_error(name, f, v)

    def counter_error(counter: object) -> CodecError:
        return CodecError(
            f"{name}: alive counter {counter!r} outside 0..{e2e.COUNTER_MAX}; "
            "wrap it with hil.wire.e2e.next_counter()"
        )

    namespace: dict[str, object] = {
        "PAYLOAD": payload,
        "REGISTER": e2e.data_id_register(msg.frame_id) if has_e2e else 0,
        "crc_continue": e2e.crc_continue,
        "range_error": range_error,
        "counter_error": counter_error,
    }
    exec(compile(source, f"<codec {name}>", "exec"), namespace)  # noqa: S102 - see _generate
    return _Compiled(
        name=name,
        frame_id=msg.frame_id,
        length=msg.length,
        fields=fields,
        payload=tuple(f.name for f in payload),
        payload_names=frozenset(f.name for f in payload),
        e2e=has_e2e,
        choices=choices,
        encode=namespace["encode"],  # type: ignore[arg-type]
        decode=namespace["decode"],  # type: ignore[arg-type]
        source=source,
    )


class Codec:
    """Encodes and decodes every message of a cantools :class:`Database` through precompiled shift code.

    Values are physical (MPa, mA, mm, degC, %) as the DBC states. Build it once per process::

        codec = Codec(load_database())
        data = codec.encode("PlantPressures", {"MasterPressure": 2.5}, counter=0)
        name, values = codec.decode(0x100, data)
    """

    def __init__(self, db: Database, source: str = "<dbc>") -> None:
        _raise_first(_structure_problems(db, source))
        self.database = db
        compiled = [_compile(msg) for msg in db.messages]
        self._by_name = {c.name: c for c in compiled}
        self._by_id = {c.frame_id: c for c in compiled}
        self._cantools = {msg.name: msg for msg in db.messages}

    @property
    def message_names(self) -> tuple[str, ...]:
        """Message names in DBC order."""
        return tuple(self._by_name)

    def _compiled(self, name: str) -> _Compiled:
        try:
            return self._by_name[name]
        except KeyError:
            raise CodecError(
                f"unknown message {name!r}{_suggest(name, self._by_name)}; known: {', '.join(self._by_name)}"
            ) from None

    def frame_id(self, name: str) -> int:
        """Arbitration ID of message ``name``."""
        return self._compiled(name).frame_id

    def name_of(self, frame_id: int) -> str | None:
        """Name of the message with ``frame_id``, or None when the DBC does not define it."""
        compiled = self._by_id.get(frame_id)
        return None if compiled is None else compiled.name

    def signal_names(self, name: str) -> tuple[str, ...]:
        """Every signal of message ``name``, E2E trailer included, in DBC order."""
        return tuple(self._compiled(name).fields)

    def has_e2e(self, name: str) -> bool:
        """True when message ``name`` carries the AliveCounter/Crc trailer."""
        return self._compiled(name).e2e

    def cycle_time_s(self, name: str) -> float | None:
        """The DBC's GenMsgCycleTime of message ``name`` in seconds, or None for a non-periodic message."""
        cycle = self._cantools[self._compiled(name).name].cycle_time
        return cycle / 1000.0 if cycle else None

    def signal_range(self, name: str, signal: str) -> tuple[float, float]:
        """The DBC's [min|max] of ``signal`` in message ``name``, in its unit: what a sender may put on the bus
        (a sender clamps to it rather than hand-copying the limits)."""
        fields = self._compiled(name).fields
        f = fields.get(signal)
        if f is None:
            raise CodecError(f"message '{name}' has no signal '{signal}'{_suggest(signal, fields)}")
        return f.minimum, f.maximum

    def encode(self, name: str, signals: Mapping[str, float | str], counter: int) -> bytes:
        """Encode physical ``signals`` of message ``name``, E2E trailer filled with ``counter``.

        Signals left out encode as 0. Raises :class:`CodecError` for an unknown message or signal, a value
        that is NaN, infinite or outside the DBC range, or a counter outside 0..14. A signal with value
        labels (VAL_) also takes its label, e.g. ``ValveMode1="Current"``. ``counter`` is ignored for a
        message without E2E trailer.
        """
        c = self._compiled(name)
        if not c.payload_names.issuperset(signals):
            raise self._unknown_signals(c, signals)
        try:
            return c.encode(signals, counter)
        except TypeError:
            # Slow path: a value was not a number (a VAL_ label, or a mistake) or the counter was no int.
            resolved = self._resolve_labels(c, signals)
            if not isinstance(counter, int):
                raise CodecError(f"{c.name}: alive counter must be an int 0..14, got {counter!r}") from None
            return c.encode(resolved, counter)

    def decode(
        self, frame_id: int, data: bytes | bytearray, *, check_ranges: bool = False
    ) -> tuple[str, dict[str, float]]:
        """Decode a payload into (message name, physical values of every signal, E2E trailer included).

        Like cantools, decoding alone accepts any raw value (raw 0x3FF decodes to 10.23 MPa even when that
        is absurd); ``check_ranges=True`` raises :class:`CodecError` for a value outside the DBC range.
        The CRC is not judged here: use :func:`hil.wire.e2e.crc_ok`.
        """
        c = self._by_id.get(frame_id)
        if c is None:
            raise CodecError(f"unknown frame ID {frame_id:#x}; the DBC defines {_ids(self._by_id)}")
        if len(data) != c.length:
            raise CodecError(
                f"{c.name} ({frame_id:#x}) must be {c.length} bytes, got {len(data)}; check the sender's DLC"
            )
        out = c.decode(int.from_bytes(data, "little"))
        if check_ranges:
            for f in c.fields.values():
                v = out[f.name]
                if not f.lo <= v <= f.hi:
                    unit = f" {f.unit}" if f.unit else ""
                    raise CodecError(
                        f"{c.name}.{f.name} decoded to {v!r}{unit}, outside its range "
                        f"{f.minimum}..{f.maximum}{unit}; the sender is faulty or uses another DBC"
                    )
        return c.name, out

    def _unknown_signals(self, c: _Compiled, signals: Mapping[str, float | str]) -> CodecError:
        unknown = sorted(set(signals) - c.payload_names)
        first = unknown[0]
        if first in E2E_SIGNALS and c.e2e:
            return CodecError(
                f"{c.name}: '{first}' is filled in by the codec; pass the counter as the `counter` argument "
                "and leave AliveCounter/Crc out of the signals"
            )
        return CodecError(
            f"message '{c.name}' has no signal(s) {', '.join(map(repr, unknown))}"
            f"{_suggest(first, c.payload_names)}; its signals are {', '.join(c.payload)}"
        )

    def _resolve_labels(self, c: _Compiled, signals: Mapping[str, float | str]) -> dict[str, float]:
        # Slow path, taken only when a value is not a number: map VAL_ labels to raw numbers or explain.
        resolved: dict[str, float] = {}
        for key, value in signals.items():
            if isinstance(value, bool) or isinstance(value, (int, float)):
                resolved[key] = value
                continue
            labels = c.choices.get(key, {})
            if isinstance(value, str) and value in labels:
                resolved[key] = labels[value]
                continue
            hint = f"one of {', '.join(map(repr, labels))} or a number" if labels else "a number"
            raise CodecError(f"{c.name}.{key} = {value!r} ({type(value).__name__}); give {hint}")
        return resolved


def _range_error(message: str, f: _Field, v: object) -> CodecError:
    unit = f" {f.unit}" if f.unit else ""
    if isinstance(v, float) and math.isnan(v):
        what = "is NaN"
    elif isinstance(v, float) and math.isinf(v):
        what = f"is {v}"
    else:
        what = f"= {v!r}{unit} is"
    return CodecError(
        f"{message}.{f.name} {what} outside its range {f.minimum}..{f.maximum}{unit}; "
        "clamp or fix the value before encoding"
    )


def _suggest(name: str, known: object) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)  # type: ignore[call-overload]
    return f" (did you mean '{close[0]}'?)" if close else ""


def _ids(by_id: Mapping[int, _Compiled]) -> str:
    return ", ".join(f"{fid:#x}" for fid in sorted(by_id))


def benchmark(n: int = 20000, message: str = "PlantPressures", repeat: int = 5) -> dict[str, float]:
    """Microseconds per call of the compiled codec and of cantools, for one message of the packaged DBC.

    Each figure is the best of ``repeat`` runs of ``n`` calls, the usual way to keep a noisy, shared machine
    out of the number. Reads the wall clock; for comparison only, never for assertions.
    """
    db = load_database()
    codec = Codec(db)
    msg = db.get_message_by_name(message)
    compiled = codec._compiled(message)
    values = {
        sig: (compiled.fields[sig].minimum + compiled.fields[sig].maximum) / 2 for sig in compiled.payload
    }
    data = codec.encode(message, values, 3)
    full = msg.decode(data, decode_choices=False)
    frame_id = msg.frame_id
    cases: dict[str, Callable[[], object]] = {
        "encode_us": lambda: codec.encode(message, values, 3),
        "decode_us": lambda: codec.decode(frame_id, data),
        "decode_checked_us": lambda: codec.decode(frame_id, data, check_ranges=True),
        "cantools_encode_us": lambda: msg.encode(full),
        "cantools_encode_nonstrict_us": lambda: msg.encode(full, strict=False),
        "cantools_decode_us": lambda: msg.decode(data, decode_choices=False),
    }
    return {key: min(timeit.repeat(fn, number=n, repeat=repeat)) / n * 1e6 for key, fn in cases.items()}
