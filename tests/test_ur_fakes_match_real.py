"""Every method the fake RTDE interfaces offer exists on the installed ur_rtde class, with the
same parameters, so a test passing against the fakes exercises a real API."""

from __future__ import annotations

import inspect
import re

import pytest

from tests.fakes.fake_rtde import FakeAsyncStatus, FakeRtdeControl, FakeRtdeIO, FakeRtdeReceive

rtde_control = pytest.importorskip("rtde_control")
rtde_receive = pytest.importorskip("rtde_receive")
rtde_io = pytest.importorskip("rtde_io")

PAIRS = [
    (FakeRtdeControl, rtde_control.RTDEControlInterface),
    (FakeRtdeReceive, rtde_receive.RTDEReceiveInterface),
    (FakeRtdeIO, rtde_io.RTDEIOInterface),
    (FakeAsyncStatus, rtde_control.AsyncOperationStatus),
]


def real_overloads(cls: type, name: str) -> list[list[str]]:
    """Parameter names (without self) of each overload, from pybind11's signature docstring."""
    doc = getattr(cls, name).__doc__ or ""
    found = []
    for m in re.finditer(rf"^(?:\d+\. )?{name}\((.*)\) -> ", doc, flags=re.M):
        params = [p.split(":")[0].strip() for p in re.split(r",\s*(?![^\[]*\])", m.group(1))]
        found.append([p for p in params if p and p != "self"])
    return found


def fake_methods(fake: type) -> list[str]:
    return [n for n, v in vars(fake).items() if callable(v) and not n.startswith("_")]


@pytest.mark.parametrize(("fake", "real"), PAIRS, ids=lambda c: c.__name__)
def test_fake_methods_exist_on_the_real_class(fake: type, real: type) -> None:
    missing = [n for n in fake_methods(fake) if not hasattr(real, n)]
    assert missing == []


@pytest.mark.parametrize(("fake", "real"), PAIRS, ids=lambda c: c.__name__)
def test_fake_parameters_match_a_real_overload(fake: type, real: type) -> None:
    for name in fake_methods(fake):
        fake_params = list(inspect.signature(getattr(fake, name)).parameters)[1:]
        overloads = real_overloads(real, name)
        assert overloads, f"{real.__name__}.{name}: no signature in its docstring"
        assert fake_params in overloads, (name, fake_params, overloads)


def test_the_introspection_can_fail() -> None:
    class Drifted:
        def moveL(self, pose: list[float], speed: float, acceleration: float,
                  async_: bool) -> bool:
            return True

        def moveLinear(self) -> None:
            pass

    assert not hasattr(rtde_control.RTDEControlInterface, "moveLinear")
    params = list(inspect.signature(Drifted.moveL).parameters)[1:]
    assert params not in real_overloads(rtde_control.RTDEControlInterface, "moveL")
