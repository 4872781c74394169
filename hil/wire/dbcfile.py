"""The DBC file: read with a bound, parsed by cantools, and checked for what the project's frames need."""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from hil.errors import DbcError
from hil.wire import e2e

E2E_SIGNALS: dict[str, tuple[int, int]] = e2e.trailer_bits(8)
"""E2E trailer signals and their (start bit, length) in a classic 8-byte frame; a CAN FD frame carries them at
its own end (:func:`hil.wire.e2e.trailer_bits`), the layout :mod:`hil.wire.e2e` implements."""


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


PACKAGED = {"classic": "brake_hil.dbc", "fd": "brake_hil_fd.dbc"}
"""The DBCs shipped in the ``dbc`` package, by the short name ``--dbc`` also takes: classic CAN (the default),
and the CAN FD variant whose PlantPressures is one 12-byte FD frame with every sensor at 0.25 kPa."""


def default_dbc_path(variant: str = "classic") -> Path:
    """Path of a DBC shipped in the ``dbc`` package (:data:`PACKAGED`)."""
    return Path(str(importlib.resources.files("dbc").joinpath(PACKAGED[variant])))


def dbc_fingerprint(path: str | os.PathLike[str] | None = None) -> int:
    """The 24-bit fingerprint (:func:`hil.wire.sync.fingerprint`) of a DBC file's bytes (``None``: the packaged
    one; ``"fd"``: the packaged FD variant), so that lockstep peers can tell they use the same DBC."""
    from hil.wire import sync

    if path is not None and str(path) in PACKAGED:
        path = default_dbc_path(str(path))
    source = Path(path) if path is not None else default_dbc_path()
    try:
        return sync.fingerprint(source.read_bytes()[: 10 * 1024 * 1024])
    except OSError as err:
        raise DbcError(f"{source}: cannot read the DBC ({err.strerror or err})") from err


def brs_of(db: Database, msg: Message) -> bool:
    """Whether CAN FD message ``msg`` switches to the data bit rate: its ``CANFD_BRS`` attribute, else the DBC's
    default for it, else yes (the usual FD set-up); False for a classic message."""
    if not msg.is_fd:
        return False
    attr = (msg.dbc.attributes.get("CANFD_BRS") if msg.dbc is not None else None)
    value: object = 1
    if attr is not None:
        value = attr.value
    else:
        definition = db.dbc.attribute_definitions.get("CANFD_BRS") if db.dbc is not None else None
        if definition is not None and definition.default_value is not None:
            value = definition.default_value
    return str(value).strip() in ("1", "True", "true")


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

    if path is not None and str(path) in PACKAGED:  # --dbc fd / --dbc classic (./fd for a file named fd)
        path = default_dbc_path(str(path))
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


def structure_problems(db: Database, source: str) -> list[str]:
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
        if msg.is_extended_frame or msg.is_container:
            problems.append(
                f"{where} is not a CAN frame with an 11-bit ID (classic or FD); brake-hil uses only those"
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


def raw_limits(length: int, signed: bool) -> tuple[int, int]:
    return (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)


def _range_problems(sig: cantools.database.can.Signal, at: str) -> list[str]:
    if sig.scale == 0:
        return [f"{at} has scale 0; give it a non-zero factor"]
    raw_lo, raw_hi = raw_limits(sig.length, sig.is_signed)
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
    if msg.length not in e2e.E2E_LENGTHS:
        return [f"{where} is periodic and E2E-protected, so its DLC must be 8 (or a CAN FD length of 12, 16, 20, "
                f"24, 32, 48 or 64 bytes), not {msg.length}"]
    if msg.length > 8 and not msg.is_fd:
        return [f"{where} has {msg.length} bytes, which only CAN FD carries; give it BA_ \"VFrameFormat\" "
                "StandardCAN_FD (the FD variant dbc/brake_hil_fd.dbc shows how)"]
    for name, (start, length) in e2e.trailer_bits(msg.length).items():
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
    return problems


def validate_database(db: Database, source: str = "<dbc>") -> None:
    """Check ``db`` describes this project's bus; raise :class:`DbcError` naming the first problem found.

    Checked: every message and signal in :data:`REQUIRED_SIGNALS` is present and periodic, frame IDs and
    names are unique, every signal fits its message without overlapping another and is Intel-ordered, its
    [min|max] is representable, and every periodic message carries the E2E trailer where hil.wire.e2e expects it.
    """
    problems = structure_problems(db, source)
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
    raise_first(problems)


def raise_first(problems: list[str]) -> None:
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise DbcError(problems[0] + more)
