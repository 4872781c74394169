"""The runner's children report in typed messages, and a child's error arrives in the runner as its own class."""

from __future__ import annotations

import multiprocessing
import pickle

import pytest

from hil.errors import BusError, ConfigError, DbcError, HilError
from hil.run.faults import FaultError
from hil.run.protocol import ChildError, ChildMessage, Kind


@pytest.mark.parametrize("err", [ConfigError("bad --table"), DbcError("no PlantPressures"), FaultError("at -1 s")])
def test_a_project_error_keeps_its_class(err: HilError) -> None:
    msg = ChildMessage.failed("ecu", 123, err)
    back = pickle.loads(pickle.dumps(msg))  # what a multiprocessing queue does with it
    assert back.kind == Kind.ERROR and back.role == "ecu" and back.pid == 123
    rebuilt = back.payload.rebuild("the ecu process failed")
    assert type(rebuilt) is type(err)
    assert str(rebuilt) == f"the ecu process failed: {err}"


def test_a_foreign_error_becomes_a_bus_error_naming_its_type() -> None:
    rebuilt = ChildError.of(ZeroDivisionError("division by zero")).rebuild("the plant process failed")
    assert type(rebuilt) is BusError
    assert str(rebuilt) == "the plant process failed: ZeroDivisionError: division by zero"


@pytest.mark.parametrize("module,name", [("hil.nowhere", "ConfigError"), ("hil.errors", "NoSuchError"),
                                         ("hil.run.protocol", "Kind"), ("os", "system")])
def test_nothing_but_a_project_error_class_is_rebuilt(module: str, name: str) -> None:
    rebuilt = ChildError(module, name, "text").rebuild("ctx")
    assert type(rebuilt) is BusError and "text" in str(rebuilt)


def _child(q: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    try:
        raise ConfigError("--params gains.toml: no such file")
    except ConfigError as err:
        q.put(ChildMessage.failed("ecu", 1, err))


def test_the_class_crosses_a_real_process() -> None:
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(q,))
    p.start()
    msg = q.get(timeout=60)
    p.join(30)
    err = msg.payload.rebuild("the ecu process failed")
    assert isinstance(err, ConfigError) and "no such file" in str(err)
