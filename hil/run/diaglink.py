"""A tester in lockstep: the rig and the ECU node in simulated time, advanced as a UDS client waits.

:class:`LockstepRig` puts the plant (:class:`hil.nodes.rig.PlantNode`, with sensor faults if given) and the ECU
(:class:`hil.nodes.ecu.EcuNode`, with its diagnostics) on an in-process bus and runs them in the kernel's order
(:func:`hil.sim.kernel.simulate`'s) for as long as asked. :class:`LockstepIsoTpConnection` is a udsoncan
connection over can-isotp on a third node of that bus, the tester: sending a request puts its ISO-TP frames on
the bus, and waiting for the response advances the rig one plant tick at a time until the ECU has answered
(the wait's timeout counts simulated seconds). The same udsoncan client code runs against a real ECU over
``isotp.CanStack`` and a python-can bus (docs/diagnostics.md); here every run gives the same answers.

    rig = LockstepRig(scenario("tracking"), "smc-lpd", faults=schedule)
    rig.advance(1.5)
    with Client(LockstepIsoTpConnection(rig), config=client_config()) as client:
        client.read_data_by_identifier(0xF195)
"""

from __future__ import annotations

import os
import struct
from typing import Any

import isotp
import udsoncan
from udsoncan.connections import BaseConnection

from hil.bus.sim import SimHub
from hil.sim.kernel import Schedule
from hil.sim.scenario import Scenario
from hil.wire.codec import Codec, load_database

__all__ = ["LockstepIsoTpConnection", "LockstepRig", "TableCodec", "client_config"]

_STRUCT = {">u1": "B", ">i2": "h", ">u2": "H", ">u4": "I", ">f4": "f", ">f8": "d"}
_NOT_AVAILABLE = {"B": 0xFF, "h": -0x8000, "H": 0xFFFF, "I": 0xFFFFFFFF}


class TableCodec(udsoncan.DidCodec):  # type: ignore[misc]
    """A udsoncan codec for one DID of :data:`ecu.uds.DIDS`, built from its table entry: a dict of values by
    field name in the table's units (MPa, mA, degC, ms), None where the ECU sent "not available"."""

    def __init__(self, did: Any) -> None:
        self.did = did
        self.codes = [_STRUCT[f.dtype] for f in did.fields]
        super().__init__(">" + "".join(self.codes))

    def encode(self, *values: Any) -> bytes:
        (by_name,) = values
        raw = [v if c in "fd" else round(v / f.scale) for f, c, v in
               zip(self.did.fields, self.codes, (by_name[f.name] for f in self.did.fields))]
        return struct.pack(self.packstr or "", *raw)

    def decode(self, did_payload: bytes) -> dict[str, float | None]:
        raw = struct.unpack(self.packstr or "", did_payload)
        return {f.name: (r if c in "fd" else None if r == _NOT_AVAILABLE[c] else r * f.scale)
                for f, c, r in zip(self.did.fields, self.codes, raw)}


def client_config(request_timeout: float = 2.0) -> dict[str, Any]:
    """A udsoncan client configuration that knows every DID of this ECU (:data:`ecu.uds.DIDS`)."""
    from udsoncan.configs import default_client_config

    from ecu.uds import DIDS

    config = dict(default_client_config)
    config["data_identifiers"] = {d.did: udsoncan.AsciiCodec(d.ascii) if d.ascii else TableCodec(d) for d in DIDS}
    config["request_timeout"] = request_timeout
    return config


class LockstepRig:
    """Plant and ECU node on an in-process bus; :meth:`advance` runs them for a while in simulated time."""

    def __init__(self, sc: Scenario, controller: str, *, dbc: str | os.PathLike[str] | None = None,
                 faults: Any = None, ecu_options: dict[str, Any] | None = None) -> None:
        from hil.nodes import EcuNode, PlantNode
        from hil.run.faultbus import SensorFaults
        from hil.run.faults import InjectionLog

        self.codec = Codec(load_database(dbc))
        self.schedule = Schedule.from_codec(self.codec)
        self.hub = SimHub()
        self.plant = PlantNode(self.hub.bus(), self.codec, sc)
        self.ecu = EcuNode(self.hub.bus(), self.codec, sc.channels, controller, **(ecu_options or {}))
        self.injections = InjectionLog()
        if faults is not None and faults.sensor():
            self.plant.sensor_hook = SensorFaults(faults.sensor(), self.injections, faults.seed)
        self.k = 0  #: plant ticks run so far

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.k * self.schedule.tick

    def tick(self) -> None:
        """One plant tick, in the kernel's order: the ECU at the first tick of its period, then the plant."""
        t = self.k * self.schedule.tick
        if self.k % self.schedule.every == 0:
            self.ecu.step(t)
        self.plant.step(t)
        self.k += 1

    def advance(self, seconds: float) -> None:
        for _ in range(max(0, round(seconds / self.schedule.tick))):
            self.tick()

    def tester_bus(self) -> Any:
        """A new node on the rig's bus (it sees every frame sent from now on)."""
        return self.hub.bus()

    def close(self) -> None:
        self.plant.bus.shutdown()
        self.ecu.bus.shutdown()


class LockstepIsoTpConnection(BaseConnection):  # type: ignore[misc]
    """udsoncan connection: can-isotp's transport logic on a tester node of a :class:`LockstepRig`'s bus,
    physical requests to 0x740 (``functional``: 0x7DF), responses from 0x748. Waiting advances the rig."""

    def __init__(self, rig: LockstepRig, functional: bool = False, name: str | None = None) -> None:
        super().__init__(name)
        self.rig = rig
        self.bus = rig.tester_bus()
        ids = {n: rig.codec.frame_id(n) for n in ("DiagRequest", "DiagResponse", "DiagFunctionalRequest")}
        tx = ids["DiagFunctionalRequest" if functional else "DiagRequest"]
        self._rxid = ids["DiagResponse"]
        self.stack = isotp.TransportLayerLogic(
            rxfn=self._rxfn, txfn=self._txfn,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=self._rxid, txid=tx),
            params={"tx_data_length": 8, "tx_data_min_length": 8, "tx_padding": 0xAA, "blocksize": 0, "stmin": 0})
        self._open = False

    def _rxfn(self, _timeout: float) -> isotp.CanMessage | None:
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return None
            if msg.arbitration_id == self._rxid:
                return isotp.CanMessage(arbitration_id=msg.arbitration_id, dlc=msg.dlc, data=bytes(msg.data))

    def _txfn(self, m: isotp.CanMessage) -> None:
        import can

        self.bus.send(can.Message(timestamp=self.rig.t, arbitration_id=m.arbitration_id, data=bytes(m.data),
                                  is_extended_id=False))

    def open(self) -> LockstepIsoTpConnection:
        self._open = True
        return self

    def close(self) -> None:
        self._open = False

    def is_open(self) -> bool:
        return self._open

    def empty_rxqueue(self) -> None:
        while self.stack.available():
            self.stack.recv()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self.stack.send(payload)
        self.stack.process()

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        end = self.rig.t + (2.0 if timeout is None else timeout)
        while True:
            self.stack.process()
            if self.stack.available():
                data = self.stack.recv()
                return None if data is None else bytes(data)
            if self.rig.t >= end:
                return None
            self.rig.tick()
