"""The tester behind `hil diag`: a UDS (ISO 14229-1) client over ISO-TP (ISO 15765-2) on a python-can bus, built
from the field's packages (udsoncan's ``Client``, can-isotp's ``CanStack``), and the ECU's answers as plain data.

:class:`Tester` opens the bus (only the response ID passes its filter), puts a ``CanStack`` on it (11-bit normal
addressing: requests on DiagRequest 0x740, responses on DiagResponse 0x748, frames padded to 8 bytes with 0xAA,
block size 0, STmin 0; the IDs are the DBC's) and a udsoncan client that knows every DID of
:data:`ecu.uds.DIDS` (:func:`hil.run.diaglink.client_config`). With ``functional=True`` requests go to
DiagFunctionalRequest (0x7DF), single frames only (ISO 15765-2 has no functional multi-frame); the answers still
come on 0x748, and the flow control of a multi-frame answer goes to the physical address 0x740 as the standard
has it. Each method is one service (or a few) and returns plain, JSON-able data: values in the DIDs' units (MPa,
mA, degC, ms; the DID table's fields), None where the ECU sent "not available".

Errors are the project's: a negative response raises :class:`NegativeResponseError` (``ECU answered NRC 0x31
requestOutOfRange for ReadDataByIdentifier 0x9999``), silence :class:`NoAnswerError` (a :class:`BusError`) with
how to check, malformed input :class:`ConfigError` naming it (:func:`parse_did`, :func:`parse_dtc`,
:func:`parse_hex`, :func:`parse_byte`, :func:`parse_values`). The tester is a client of the bus it is given: it
listens on no socket (the local bus is a TCP client of ``hil bus`` on 127.0.0.1).
"""

from __future__ import annotations

import difflib
import logging
import math
import re
import string
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from typing import Any, cast

import can
import isotp
import udsoncan
from udsoncan import exceptions as uds_errors
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection

from ecu.dtc import STATUS_BITS, dtc_display, lookup
from ecu.uds import DEFAULT, DIDS, EXTENDED, ROUTINES, SESSION_NAMES, Did, Field, Routine, RoutineState
from hil.errors import BusError, ConfigError, HilError
from hil.run.buses import open_bus
from hil.run.diaglink import client_config

__all__ = [
    "CALIBRATE", "DID_BY_NUMBER", "ISOTP_PARAMS", "NegativeResponseError", "NoAnswerError", "Tester", "decimals",
    "did_result", "dtc_entry", "field_value", "hexs", "nrc_name", "parse_byte", "parse_did", "parse_dtc",
    "parse_hex", "parse_values", "quiet_logs",
]

#: the tester's ISO-TP side, as the ECU's (hil.nodes.diag): classic frames padded to 8 bytes, no flow pauses
ISOTP_PARAMS: dict[str, Any] = {"tx_data_length": 8, "tx_data_min_length": 8, "tx_padding": 0xAA, "blocksize": 0,
                                "stmin": 0}
DID_BY_NUMBER: dict[int, Did] = {d.did: d for d in DIDS}
_DID_BY_NAME = {d.name: d for d in DIDS}
CALIBRATE: Routine = next(r for r in ROUTINES if r.name == "calibrate_valves")
#: services whose sub-function carries the suppressPosRspMsgIndicationBit (ISO 14229-1:2013)
_SPR_SERVICES = frozenset({0x10, 0x11, 0x27, 0x28, 0x29, 0x31, 0x3E, 0x83, 0x84, 0x85, 0x86, 0x87})
_HEX = frozenset(string.hexdigits)
_DISPLAY = re.compile(r"^([PCBU])([0-3])([0-9A-F]{3})-?([0-9A-F]{2})$", re.IGNORECASE)


class NegativeResponseError(HilError):
    """The ECU answered 0x7F: ``nrc`` is its negative response code."""

    def __init__(self, nrc: int, what: str) -> None:
        self.nrc = nrc
        super().__init__(f"ECU answered NRC 0x{nrc:02X} {nrc_name(nrc)} for {what}")


class NoAnswerError(BusError):
    """No ECU answered within the tester's timeout."""


_FLOAT_MAX = {"f4": 3.4028234663852886e38, "f8": 1.7976931348623157e308}  #: largest finite float32 / float64


def nrc_name(nrc: int) -> str:
    """ISO 14229-1's name of an NRC, as the standard writes it: ``0x31`` -> ``requestOutOfRange``."""
    name = udsoncan.Response.Code.get_name(nrc)
    return name[:1].lower() + name[1:] if name[:1].isalpha() else "(ISO reserved or manufacturer specific)"


def hexs(data: bytes) -> str:
    return " ".join(f"{b:02X}" for b in data)


def quiet_logs(debug: bool = False) -> None:
    """udsoncan and can-isotp log every NRC and timeout as warnings: the tester reports them once itself
    (``debug``: everything they log, on stderr)."""
    if debug:
        logging.basicConfig(level=logging.DEBUG, format="%(name)s: %(message)s")
        return
    for name in ("UdsClient", "Connection", "isotp"):
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


# --- what the user types ------------------------------------------------------------------------------------
def _near(text: str, names: Iterable[str]) -> str:
    near = difflib.get_close_matches(text, list(names), n=1)
    return f" (did you mean {near[0]}?)" if near else ""


def _hex_int(text: str, digits: int, exact: bool = False) -> int | None:
    t = text.strip()
    if t[:2].lower() == "0x":
        t = t[2:]
    ok = len(t) == digits if exact else 0 < len(t) <= digits
    return int(t, 16) if ok and set(t) <= _HEX else None


def parse_did(text: str) -> int:
    """A DID as hex (``F195``, ``0x0102``) or by its name in :data:`ecu.uds.DIDS` (``wheel_pressures``)."""
    if text in _DID_BY_NAME:
        return _DID_BY_NAME[text].did
    n = _hex_int(text, 4)
    if n is None:
        raise ConfigError(f"DID {text!r}: give 4 hex digits (F195, 0x0102) or a DID's name such as "
                          f"wheel_pressures{_near(text, _DID_BY_NAME)}")
    return n


def parse_dtc(text: str) -> int:
    """A DTC as SAE J2012 displays it (``C1011-2A``), as its 24-bit code (``0x50112A``) or by its catalogue name
    (``wheel1_stuck``)."""
    t = text.strip()
    m = _DISPLAY.match(t)
    if m:
        return ("PCBU".index(m[1].upper()) << 14 | int(m[2]) << 12 | int(m[3], 16)) << 8 | int(m[4], 16)
    n = _hex_int(t, 6, exact=True)
    if n is not None:
        return n
    try:
        return lookup(t).code
    except KeyError:
        from ecu.dtc import CATALOGUE

        raise ConfigError(f"DTC {text!r}: give it as displayed (C1011-2A), as a 24-bit code (0x50112A) or by name "
                          f"(wheel1_stuck){_near(t, [e.name for e in CATALOGUE])}") from None


def parse_byte(text: str, what: str) -> int:
    """A byte in hex, ``0x`` optional (``2F``, ``0x2F``)."""
    n = _hex_int(text, 2)
    if n is None:
        raise ConfigError(f"{what} {text!r}: give one byte in hex, e.g. 0x2F")
    return n


def parse_hex(parts: Sequence[str]) -> bytes:
    """Request bytes in hex, spaces, commas or colons between bytes optional: ``22 F1 95``, ``22F195``."""
    text = " ".join(parts).strip()
    out = b""
    for tok in re.split(r"[\s,:]+", text) if text else []:
        tok = tok[2:] if tok[:2].lower() == "0x" else tok
        if not tok or len(tok) % 2 or not set(tok) <= _HEX:
            raise ConfigError(f"request {text!r}: give hex bytes, e.g. `22 F1 95` or `22F195`")
        out += bytes.fromhex(tok)
    if not out:
        raise ConfigError("an empty request: give hex bytes, e.g. `3E 00`")
    return out


def parse_values(did: int, texts: Sequence[str]) -> dict[str, float]:
    """The values to write to ``did``, one per field of its table entry, in the field's unit."""
    d = DID_BY_NUMBER.get(did)
    if d is None or not d.fields:
        raise ConfigError(f"DID 0x{did:04X}{' ' + d.name if d else ''}: the tester writes the DIDs of numbers "
                          "only; the writable ones: "
                          + ", ".join(x.name for x in DIDS if x.write))
    if len(texts) != len(d.fields):
        raise ConfigError(f"DID 0x{d.did:04X} {d.name} takes {len(d.fields)} value(s) "
                          f"({', '.join(f.describe() for f in d.fields)}), got {len(texts)}")
    out = {}
    for f, t in zip(d.fields, texts):
        try:
            v = float(t)
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise ConfigError(f"value {t!r} for {f.name} of DID 0x{d.did:04X}: give a finite number"
                              f"{' in ' + f.unit if f.unit else ''}")
        if f.is_float and abs(v) > _FLOAT_MAX.get(f.dtype[-2:], math.inf):  # it overflowed the packing
            raise ConfigError(f"value {t!r} for {f.name} of DID 0x{d.did:04X}: beyond what its {f.dtype[-2:]} "
                              f"field carries (+-{_FLOAT_MAX[f.dtype[-2:]]:.3g}); give a smaller number"
                              f"{' in ' + f.unit if f.unit else ''}")
        out[f.name] = v
    return out


# --- the ECU's answers as data --------------------------------------------------------------------------------
def decimals(f: Field) -> int | None:
    """Decimals that carry a field's resolution (None: a float, shown with its own precision)."""
    if f.is_float:
        return None
    return 0 if f.scale >= 1 else math.ceil(-math.log10(f.scale) - 1e-9)


def field_value(f: Field, value: Any, labels: Mapping[str, Mapping[int, str]]) -> dict[str, Any]:
    v: Any = None
    if value is not None and math.isfinite(float(value)):
        d = decimals(f)
        v = float(f"{float(value):.{7 if f.size == 4 else 15}g}") if d is None else \
            int(round(float(value))) if d == 0 else round(float(value), d)
    out: dict[str, Any] = {"name": f.name, "value": v, "unit": f.unit}
    if isinstance(v, int) and v in labels.get(f.name, {}):
        out["label"] = labels[f.name][v]
    return out


def did_result(did: int, value: Any, labels: Mapping[str, Mapping[int, str]]) -> dict[str, Any]:
    d = DID_BY_NUMBER.get(did)
    if d is None:
        return {"did": f"0x{did:04X}", "name": None, "raw": hexs(bytes(value))}
    out: dict[str, Any] = {"did": f"0x{did:04X}", "name": d.name, "text": d.text}
    if d.ascii:
        out["value"] = str(value).rstrip()
    else:
        out["values"] = [field_value(f, value.get(f.name), labels) for f in d.fields]
    return out


def dtc_entry(code: int, status: int) -> dict[str, Any]:
    """A DTC with its catalogue entry and its status byte decoded into the ISO 14229-1 bit names."""
    try:
        e = lookup(code)
        name, text = e.name, e.text
    except KeyError:
        name, text = None, "not in this ECU's catalogue"
    return {"code": f"0x{code:06X}", "display": dtc_display(code), "name": name, "text": text,
            "status": f"0x{status:02X}", "status_bits": [n for bit, n, _ in STATUS_BITS if status & bit]}


def _ms(seconds: float | None) -> int | None:
    return None if seconds is None else round(seconds * 1000)


class _RawCodec(udsoncan.DidCodec):  # type: ignore[misc]
    """A DID the table does not know: its bytes (the rest of the answer; our ECU leaves such DIDs out)."""

    def decode(self, did_payload: bytes) -> bytes:
        return bytes(did_payload)

    def __len__(self) -> int:
        raise udsoncan.DidCodec.ReadAllRemainingData


class _FunctionalConnection(PythonIsoTpConnection):  # type: ignore[misc]
    """Requests as functional single frames on their own ID (can-isotp's logic, tx only), answers through the
    physical stack (which sends a multi-frame answer's flow control to the physical request ID)."""

    def __init__(self, stack: isotp.CanStack, bus: can.BusABC, txid: int, rxid: int) -> None:
        super().__init__(stack)
        # its receive side is never fed (rxfn gives nothing): the answers arrive through ``stack``

        def tx(m: isotp.CanMessage) -> None:
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))

        self._tx = isotp.TransportLayerLogic(
            rxfn=lambda _timeout: None, txfn=tx, params={**ISOTP_PARAMS, "default_target_address_type": 1},
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid))

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        if len(payload) > 7:
            raise ConfigError(f"a functional request is one single frame, at most 7 bytes; this one has "
                              f"{len(payload)}: send it physically (drop --functional)")
        self._tx.send(payload, target_address_type=isotp.TargetAddressType.Functional)
        self._tx.process()


class Tester:
    """A udsoncan client on a bus, one ECU's request/response IDs; a context manager (the bus closes on exit).

    Parameters: ``bus_kwargs`` for ``can.Bus`` (:class:`hil.run.buses.BusSpec`'s); ``ids`` the IDs of
    DiagRequest, DiagResponse and DiagFunctionalRequest; ``functional`` send requests functionally;
    ``timeout`` [s] the longest wait for an answer; ``connect_timeout`` [s] for opening the bus; ``where``
    names the bus in messages; ``labels`` value names of fields by field name (the DBC's value tables).
    """

    def __init__(self, bus_kwargs: Mapping[str, Any], ids: Mapping[str, int], *, functional: bool = False,
                 timeout: float = 2.0, connect_timeout: float = 10.0, where: str = "the bus",
                 labels: Mapping[str, Mapping[int, str]] | None = None) -> None:
        self.bus_kwargs = dict(bus_kwargs)
        self.request_id, self.response_id = ids["DiagRequest"], ids["DiagResponse"]
        self.functional_id = ids["DiagFunctionalRequest"]
        self.functional = functional
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.where = where
        self.labels: dict[str, Mapping[int, str]] = {"session": SESSION_NAMES, **(labels or {})}
        self.bus: can.BusABC | None = None
        self.client: Any = None
        self.last_request = -math.inf  #: time.monotonic() of the last answer

    def __enter__(self) -> Tester:
        self.bus = open_bus(self.bus_kwargs, connect_timeout=self.connect_timeout)
        try:
            self.bus.set_filters([{"can_id": self.response_id, "can_mask": 0x7FF, "extended": False}])
            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=self.request_id, rxid=self.response_id)
            stack = isotp.CanStack(bus=self.bus, address=address, params=dict(ISOTP_PARAMS))
            conn = (_FunctionalConnection(stack, self.bus, self.functional_id, self.response_id) if self.functional
                    else PythonIsoTpConnection(stack))
            config = client_config(self.timeout)
            # the tester's P2 is its own timeout: the server's 50 ms leaves nothing for a loaded host's scheduling
            config.update(p2_timeout=self.timeout, p2_star_timeout=max(self.timeout, 5.0), use_server_timing=False)
            self.client = Client(conn, config=cast(Any, config))
            self.client.open()
        except BaseException:
            self.bus.shutdown()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.bus is not None:
                self.bus.shutdown()

    # --- plumbing ----------------------------------------------------------------------------------------------
    def no_answer(self, what: str) -> NoAnswerError:
        via = f"functionally on 0x{self.functional_id:03X}" if self.functional else f"to 0x{self.request_id:03X}"
        hint = (" An ECU also stays silent on a functional request it does not support (NRC 0x11/0x12/0x31/0x7E/0x7F "
                "are suppressed): try it without --functional.") if self.functional else ""
        return NoAnswerError(f"no ECU answered {what} (sent {via}, answers awaited on 0x{self.response_id:03X}) "
                             f"within {self.timeout:g} s on {self.where}: is `hil ecu` running on the same bus "
                             f"(the same --bus/-c as here)?{hint}")

    @contextmanager
    def asking(self, what: str) -> Iterator[None]:
        """udsoncan's and python-can's exceptions around one request, as the project's."""
        try:
            yield
        except uds_errors.NegativeResponseException as err:
            raise NegativeResponseError(int(err.response.code or 0), what) from err
        except uds_errors.TimeoutException as err:
            raise self.no_answer(what) from err
        except (uds_errors.InvalidResponseException, uds_errors.UnexpectedResponseException) as err:
            raise BusError(f"the answer to {what} is not what ISO 14229-1 says: {err}") from err
        except uds_errors.ConfigError as err:
            raise ConfigError(f"{what}: {err}") from err
        except (can.CanError, isotp.IsoTpError) as err:
            raise BusError(f"{what}: the bus failed on {self.where}: {err}") from err
        self.last_request = time.monotonic()

    # --- services ----------------------------------------------------------------------------------------------
    def read(self, dids: Sequence[int]) -> list[dict[str, Any]]:
        """ReadDataByIdentifier (0x22) of one or more DIDs; a DID the ECU left out comes back as unsupported."""
        dids = list(dict.fromkeys(dids))
        codecs = self.client.config["data_identifiers"]
        for d in dids:
            codecs.setdefault(d, _RawCodec())
        what = "ReadDataByIdentifier " + ", ".join(f"0x{d:04X}" for d in dids)
        with self.asking(what):
            try:
                resp = self.client.read_data_by_identifier(dids)
            except uds_errors.UnexpectedResponseException as err:  # some DIDs left out: keep the others
                if err.response.service_data is None:
                    raise
                resp = err.response
        values = resp.service_data.values
        return [did_result(d, values[d], self.labels) if d in values else
                {"did": f"0x{d:04X}", "name": getattr(DID_BY_NUMBER.get(d), "name", None), "supported": False}
                for d in dids]

    def active_session(self) -> int | None:
        """The ECU's session from DID 0xF186 (None if it does not tell)."""
        with suppress(NegativeResponseError), self.asking("ReadDataByIdentifier 0xF186"):
            value = self.client.read_data_by_identifier([0xF186]).service_data.values[0xF186]
            return int(value["session"])
        return None

    def session(self, session: int) -> dict[str, Any]:
        """DiagnosticSessionControl (0x10): the session and the server's timing it reports."""
        with self.asking(f"DiagnosticSessionControl 0x{session:02X} ({SESSION_NAMES.get(session, '?')} session)"):
            sd = self.client.change_session(session).service_data
        return {"session": SESSION_NAMES.get(session, f"0x{session:02X}"), "p2_server_max_ms": _ms(sd.p2_server_max),
                "p2_star_server_max_ms": _ms(sd.p2_star_server_max)}

    @contextmanager
    def extended(self, restore: bool = True) -> Iterator[None]:
        """In the extended session for the block; back to the default one after it (``restore``) if the ECU was
        there before."""
        before = self.active_session()
        if before != EXTENDED:
            self.session(EXTENDED)
        back = restore and before in (DEFAULT, None)
        try:
            yield
        except BaseException:
            if back:
                with suppress(HilError):
                    self.session(DEFAULT)
            raise
        if back:
            self.session(DEFAULT)

    def tester_present(self) -> None:
        with self.asking("TesterPresent"):
            self.client.tester_present()

    def reset(self, kind: int) -> dict[str, Any]:
        """ECUReset (0x11): 0x01 hardReset, 0x03 softReset."""
        name = {1: "hardReset", 3: "softReset"}.get(kind, f"0x{kind:02X}")
        with self.asking(f"ECUReset 0x{kind:02X} ({name})"):
            self.client.ecu_reset(kind)
        return {"reset": name}

    def dtcs(self, mask: int) -> dict[str, Any]:
        """ReadDTCInformation 0x02: the DTCs whose status has a bit of ``mask`` set."""
        with self.asking(f"ReadDTCInformation 0x02 (reportDTCByStatusMask 0x{mask:02X})"):
            sd = self.client.get_dtc_by_status_mask(mask).service_data
        return {"mask": f"0x{mask:02X}", "availability_mask": f"0x{sd.status_availability.get_byte_as_int():02X}",
                "dtcs": [dtc_entry(d.id, d.status.get_byte_as_int()) for d in sd.dtcs]}

    def snapshot(self, code: int) -> dict[str, Any]:
        """ReadDTCInformation 0x04: snapshot record 0x01 (the freeze frame) of one DTC, decoded."""
        with self.asking(f"ReadDTCInformation 0x04 (snapshot record 0x01 of {dtc_display(code)})"):
            sd = self.client.get_dtc_snapshot_by_dtc_number(code, record_number=0x01).service_data
        found = [d for d in sd.dtcs if d.id == code]
        if not found:
            raise BusError(f"the answer to the snapshot request names no DTC {dtc_display(code)}")
        d = found[0]
        out = dtc_entry(code, d.status.get_byte_as_int())
        out["snapshots"] = [{"record": f"0x{s.record_number:02X}", **did_result(s.did, s.data, self.labels)}
                            for s in d.snapshots]
        return out

    def clear(self, group: int) -> dict[str, Any]:
        """ClearDiagnosticInformation (0x14) of a groupOfDTC (0xFFFFFF: all)."""
        what = "all DTCs" if group == 0xFFFFFF else dtc_display(group)
        with self.asking(f"ClearDiagnosticInformation 0x{group:06X} ({what})"):
            self.client.clear_dtc(group)
        return {"cleared": "all" if group == 0xFFFFFF else dtc_entry(group, 0)["display"],
                "group": f"0x{group:06X}"}

    def write(self, did: int, values: Mapping[str, float]) -> dict[str, Any]:
        """WriteDataByIdentifier (0x2E) in the extended session (entered first, left if it was not the ECU's
        session before), and the DID read back."""
        d = DID_BY_NUMBER[did]
        with self.extended():
            with self.asking(f"WriteDataByIdentifier 0x{did:04X} {d.name}"):
                try:
                    self.client.write_data_by_identifier(did, dict(values))
                except struct.error as err:
                    raise ConfigError(f"values {dict(values)} do not fit DID 0x{did:04X} {d.name}: {err}") from err
            (back,) = self.read([did])
        return {"written": back}

    def routine(self, control: int, mask: int | None = None) -> dict[str, Any]:
        """RoutineControl (0x31) of the calibration routine: 0x01 start (option: channel mask), 0x02 stop,
        0x03 results; its status record decoded."""
        r = CALIBRATE
        verb = {1: "startRoutine", 2: "stopRoutine", 3: "requestRoutineResults"}[control]
        call = {1: self.client.start_routine, 2: self.client.stop_routine, 3: self.client.get_routine_result}[control]
        with self.asking(f"RoutineControl {verb} 0x{r.rid:04X} {r.name}"):
            sd = call(r.rid, data=None if mask is None else bytes((mask,))).service_data
        record = bytes(sd.routine_status_record)
        state = record[0] if record else None
        out: dict[str, Any] = {"rid": f"0x{r.rid:04X}", "name": r.name,
                               "state": RoutineState(state).name.lower() if state in set(RoutineState) else state}
        if control == 3:
            at, values = 1, []
            for f in r.results:
                chunk = record[at:at + f.size]
                values.append(field_value(f, f.decode(chunk) / f.si if len(chunk) == f.size else None, {}))
                at += f.size
            out["results"] = values
        return out

    def routine_wait(self, poll: float, max_wait: float, progress: Callable[[str], None]) -> dict[str, Any]:
        """Poll the routine's results (TesterPresent before each poll keeps the extended session) until it is
        no longer running; ``progress`` hears every 10 s that it still runs; stop it on Ctrl-C or after
        ``max_wait`` seconds."""
        t0 = time.monotonic()
        deadline, said = t0 + max_wait, 0
        try:
            while True:
                time.sleep(poll)
                self.tester_present()
                res = self.routine(3)
                if res["state"] != "running":
                    return res
                if time.monotonic() - t0 >= 10 * (said + 1):
                    said += 1
                    progress(f"routine 0x{CALIBRATE.rid:04X} still running after {10 * said} s")
                if time.monotonic() > deadline:
                    self.routine(2)
                    raise HilError(f"routine 0x{CALIBRATE.rid:04X} still running after {max_wait:g} s: stopped it; "
                                   "is the rig running its calibration scenario (`hil plant --scenario "
                                   "calibration`)? or give --max-wait")
        except KeyboardInterrupt:
            with suppress(HilError):
                self.routine(2)
            raise

    def raw(self, payload: bytes) -> dict[str, Any]:
        """The request as given, the answer's bytes (response pending 0x78 waited out); ``response`` None when
        none came and the request's suppressPosRspMsgIndicationBit said none would."""
        conn = self.client.conn
        silent_ok = len(payload) >= 2 and payload[0] in _SPR_SERVICES and bool(payload[1] & 0x80)
        what = f"the request {hexs(payload)}"
        with self.asking(what):
            conn.empty_rxqueue()
            conn.send(payload)
            deadline = time.monotonic() + self.timeout
            while True:
                resp = conn.wait_frame(timeout=max(deadline - time.monotonic(), 0.0), exception=False)
                if resp is None:
                    if silent_ok:
                        return {"request": hexs(payload), "response": None}
                    raise self.no_answer(what)
                if len(resp) >= 3 and resp[0] == 0x7F and resp[2] == 0x78:  # responsePending: P2* from now
                    deadline = time.monotonic() + max(self.timeout, 5.0)
                    continue
                break
        out: dict[str, Any] = {"request": hexs(payload), "response": hexs(resp)}
        if len(resp) >= 3 and resp[0] == 0x7F:
            out["nrc"] = f"0x{resp[2]:02X}"
            out["nrc_name"] = nrc_name(resp[2])
        return out
