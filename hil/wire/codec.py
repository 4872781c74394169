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
import math
import timeit
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import cantools
from cantools.database.can import Database, Message

from core.units import CONVERSIONS
from hil.errors import CodecError, DbcError
from hil.wire import e2e
from hil.wire.dbcfile import (
    E2E_SIGNALS,
    REQUIRED_SIGNALS,
    default_dbc_path,
    load_database,
    raise_first,
    raw_limits,
    structure_problems,
    validate_database,
)

__all__ = [
    "E2E_SIGNALS",
    "REQUIRED_SIGNALS",
    "Codec",
    "benchmark",
    "default_dbc_path",
    "load_database",
    "validate_database",
]


# A value this many LSBs beyond a range limit still encodes to the limit's raw value. Without it a pressure
# computed in Pa and scaled to MPa could miss the upper limit by one ulp and be refused.
_RANGE_SLACK_LSB = 1e-6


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
    #: the SI interface generated the same way: SI values converted and saturated inline (raises TypeError
    #: on a label, which the slow path of Codec.encode_si handles), and a decoder straight to SI
    encode_si: Callable[[Mapping[str, float | str], int], bytes]
    decode_si: Callable[[int], dict[str, float]]
    source: str  # the generated code of encode and decode, kept for debugging


def _compile_field(sig: cantools.database.can.Signal) -> _Field:
    raw_lo, raw_hi = raw_limits(sig.length, sig.is_signed)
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


_MISSING = object()  #: a signal left out of an encode_si call (None is a value: the slow path refuses it)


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
        n = msg.length  # the trailer ends the frame: counter in the high nibble of byte n-2, CRC in byte n-1
        trailer = e2e.trailer_bits(n)
        enc += [
            f"    if not 0 <= counter <= {e2e.COUNTER_MAX}:",
            "        raise counter_error(counter)",
            f"    x |= counter << {trailer['AliveCounter'][0]}",
            f"    return (x | crc_continue(REGISTER, x.to_bytes({n - 1}, 'little')) << {trailer['Crc'][0]})"
            f".to_bytes({n}, 'little')",
        ]
    else:
        enc.append(f"    return x.to_bytes({msg.length}, 'little')")
    dec = ["def decode(x):", "    return {"]
    dec_si = ["def decode_si(x):", "    return {"]
    for f in fields.values():
        raw = f"((x >> {f.start}) & {f.mask:#x})"
        if f.sign_bit:
            # (raw ^ s) - s sign-extends a two's-complement field whose sign bit is s.
            raw = f"(({raw} ^ {f.sign_bit:#x}) - {f.sign_bit:#x})"
        dec.append(f"        {f.name!r}: {raw} * {f.scale!r} + {f.offset!r},")
        if f.unit in CONVERSIONS:  # the DBC's unit to SI, the expression of Codec.to_si
            (mul, div), _ = CONVERSIONS[f.unit]
            dec_si.append(f"        {f.name!r}: ({raw} * {f.scale!r} + {f.offset!r}) * {mul!r} / {div!r},")
        else:
            dec_si.append(f"        {f.name!r}: {raw} * {f.scale!r} + {f.offset!r},")
    dec.append("    }")
    dec_si.append("    }")
    # encode_si: each given value converted from SI and saturated to the DBC's [min|max] as Codec.encode_si's
    # slow path does it, then the lines of encode; a signal left out encodes as raw 0, unconverted
    enc_si = ["def encode_si(signals, counter):", "    get = signals.get", "    x = 0"]
    for i, f in enumerate(payload):
        _, (mul, div) = CONVERSIONS.get(f.unit, ((1.0, 1.0), (1.0, 1.0)))
        enc_si += [
            f"    v = get({f.name!r}, MISSING)",
            "    if v is MISSING:",
            "        v = 0",
            "    else:",
            f"        v = v * {mul!r} / {div!r}",
            f"        v = {f.minimum!r} if v < {f.minimum!r} else {f.maximum!r} if v > {f.maximum!r} else v",
        ]
        enc_si += enc[4 + 4 * i: 7 + 4 * i]  # the range check and the packing of encode
    enc_si += enc[3 + 4 * len(payload):]
    return "\n".join(enc + [""] + dec + [""] + enc_si + [""] + dec_si) + "\n"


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
        "MISSING": _MISSING,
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
        encode_si=namespace["encode_si"],  # type: ignore[arg-type]
        decode_si=namespace["decode_si"],  # type: ignore[arg-type]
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
        raise_first(structure_problems(db, source))
        self.database = db
        compiled = [_compile(msg) for msg in db.messages]
        self._by_name = {c.name: c for c in compiled}
        self._by_id = {c.frame_id: c for c in compiled}
        self._cantools = {msg.name: msg for msg in db.messages}
        # the SI interface: per message, signal -> (mul, div, lo, hi) from SI to the DBC's unit and its range,
        # and signal -> (mul, div) from the DBC's unit to SI (core.units.CONVERSIONS; others pass unchanged)
        self._from_si: dict[str, dict[str, tuple[float, float, float, float]]] = {}
        self._to_si: dict[str, dict[str, tuple[float, float]]] = {}
        for c in compiled:
            out, back = {}, {}
            for f in c.fields.values():
                to_si, from_si = CONVERSIONS.get(f.unit, ((1.0, 1.0), (1.0, 1.0)))
                out[f.name] = (*from_si, f.minimum, f.maximum)
                if f.unit in CONVERSIONS:
                    back[f.name] = to_si
            self._from_si[c.name] = out
            self._to_si[c.name] = back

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

    def sender_role(self, name: str) -> str:
        """Which side sends message ``name``, from the DBC's sender: "plant" (node PLANT, the rig side) or
        "ecu" (any other sender, the ECU side)."""
        self._compiled(name)  # an unknown message: CodecError with suggestions
        return "plant" if "PLANT" in self._cantools[name].senders else "ecu"

    def is_fd(self, name: str) -> bool:
        """True when the DBC makes message ``name`` a CAN FD frame (VFrameFormat StandardCAN_FD)."""
        self._compiled(name)
        return bool(self._cantools[name].is_fd)

    def brs(self, name: str) -> bool:
        """True when CAN FD message ``name`` uses the bit-rate switch (``CANFD_BRS``, default 1)."""
        from hil.wire.dbcfile import brs_of

        self._compiled(name)
        return brs_of(self.database, self._cantools[name])

    @property
    def has_fd(self) -> bool:
        """True when any message of the DBC is a CAN FD frame: the bus must be opened with ``fd=True``."""
        return any(m.is_fd for m in self._cantools.values())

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

    def signal_range_si(self, name: str, signal: str) -> tuple[float, float]:
        """:meth:`signal_range` in SI (Pa, A, m, a fraction for ``%``)."""
        lo, hi = self.signal_range(name, signal)
        unit = self._compiled(name).fields[signal].unit
        (mul, div), _ = CONVERSIONS.get(unit, ((1.0, 1.0), (1.0, 1.0)))
        return lo * mul / div, hi * mul / div

    def signal_resolution_si(self, name: str, signal: str) -> float:
        """One step of ``signal`` (its DBC scale) in SI: the finest change a receiver can see."""
        self.signal_range(name, signal)  # the same error for an unknown signal
        f = self._compiled(name).fields[signal]
        (mul, div), _ = CONVERSIONS.get(f.unit, ((1.0, 1.0), (1.0, 1.0)))
        return abs(f.scale) * mul / div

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

    def encode_si(self, name: str, signals: Mapping[str, float | str], counter: int) -> bytes:
        """:meth:`encode` from SI values (Pa, A, m, fractions for ``%``), converted to the DBC's units and
        saturated to the DBC's ranges: what a sender puts on the bus when its value is beyond what the frame
        can carry (a sensor's reading past the top of the signal, a current beyond CoilCurrentCmd; +-inf goes
        to the range's ends). NaN is not saturated: :class:`CodecError`, as in :meth:`encode`. Labels pass
        unchanged."""
        fast = self._by_name.get(name)
        if fast is not None and fast.payload_names.issuperset(signals):
            try:  # the generated SI encoder; a label or a counter that is no int takes the path below
                return fast.encode_si(signals, counter)
            except TypeError:
                pass
        conv = self._from_si.get(name)
        if conv is None:
            self._compiled(name)  # the unknown-message error, with suggestions
            raise AssertionError(name)
        edge: dict[str, float | str] = {}
        for key, v in signals.items():
            c = conv.get(key)
            if c is None or isinstance(v, str):
                edge[key] = v
                continue
            x = v * c[0] / c[1]
            edge[key] = c[2] if x < c[2] else c[3] if x > c[3] else x  # NaN fails neither test: encode refuses it
        return self.encode(name, edge, counter)

    def to_si(self, name: str, values: dict[str, float]) -> dict[str, float]:
        """Decoded ``values`` of message ``name`` converted in place from the DBC's units to SI; returns them."""
        for key, (mul, div) in self._to_si[name].items():
            if key in values:
                values[key] = values[key] * mul / div
        return values

    def decode_si(self, frame_id: int, data: bytes | bytearray) -> tuple[str, dict[str, float]]:
        """:meth:`decode` with every value in SI (:meth:`to_si`), by the generated SI decoder."""
        c = self._by_id.get(frame_id)
        if c is None or len(data) != c.length:
            name, values = self.decode(frame_id, data)  # the errors of decode
            return name, self.to_si(name, values)
        return c.name, c.decode_si(int.from_bytes(data, "little"))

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
