"""Connecting to a UR that is not there, or that accepts TCP and never speaks RTDE.

These use the real ur_rtde constructors behind UrArm's probe: the constructors hang forever,
holding the GIL, against a silent listener, so the probe must refuse before they are called; and
against a host that answers the handshake and then stalls, only a child process can try them.
"""

from __future__ import annotations

import threading
import time

import pytest

from flexflip_cli.backends.hw_config import ArmConfig, SafetyConfig
from flexflip_cli.backends.ur import UrArm, construct_with_watchdog, probe_rtde
from flexflip_cli.errors import HardwareError
from tests.fakes.listeners import tcp_listener, unused_loopback_host
from tests.helpers import interpreter_start, timed

SAFETY = SafetyConfig((-900.0, -900.0, -50.0), (900.0, 200.0, 600.0), -20.0, 100.0)


def test_nothing_listening_is_a_clear_error_quickly() -> None:
    host = unused_loopback_host()
    with timed() as t, pytest.raises(HardwareError, match=f"nothing listening at {host}:30004"):
        UrArm(ArmConfig(host=host, connect_timeout_s=2.0), SAFETY)
    assert t.within(0.0), t  # refused at once, not after the 2 s timeout


def test_silent_listener_times_out_within_the_connect_timeout() -> None:
    with tcp_listener("silent") as host:
        with timed() as t, pytest.raises(HardwareError) as err:
            UrArm(ArmConfig(host=host, connect_timeout_s=0.5), SAFETY)
    assert str(err.value) == f"no RTDE answer from {host}:30004 within 0.5 s"
    assert 0.4 < t.elapsed_s and t.within(0.5), t
    assert err.value.recoverable


def test_probe_accepts_a_host_that_answers_the_rtde_handshake() -> None:
    with tcp_listener("rtde") as host:
        probe_rtde(host, 1.0)


def test_watchdog_gives_up_and_discards_a_late_connection() -> None:
    release = threading.Event()
    discarded: list[str] = []

    def slow_build() -> str:
        release.wait(5.0)
        return "late link"

    with timed() as t, pytest.raises(HardwareError, match=r"^RTDE receive at h:30004: no answer within 0\.2 s$"):
        construct_with_watchdog(slow_build, 0.2, "RTDE receive at h:30004", discarded.append)
    assert 0.2 <= t.elapsed_s and t.within(0.2), t
    release.set()
    deadline = time.monotonic() + 30.0  # a wait for the late build, not a limit on it
    while not discarded and time.monotonic() < deadline:
        time.sleep(0.01)
    assert discarded == ["late link"]
    assert not [t for t in threading.enumerate() if t.name.startswith("flexflip-connect")]


def test_watchdog_passes_constructor_errors_through() -> None:
    def refuse() -> None:
        raise RuntimeError("One of the RTDE input registers are already in use!")

    with pytest.raises(HardwareError, match="input registers are already in use"):
        construct_with_watchdog(refuse, 1.0, "RTDE control at h:30004", lambda _: None)


def test_no_thread_outlives_a_failed_connect() -> None:
    before = set(threading.enumerate())
    with tcp_listener("silent") as host:
        with pytest.raises(HardwareError):
            UrArm(ArmConfig(host=host, connect_timeout_s=0.3), SAFETY)
    time.sleep(0.05)
    assert set(threading.enumerate()) <= before


def _rehearsal_children() -> list[str]:
    """Child processes of this one that run the connection check (Linux /proc)."""
    import os
    from pathlib import Path

    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        pids += (task / "children").read_text().split()
    found = []
    for pid in pids:
        try:
            if b"flexflip-rehearsal" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
        except FileNotFoundError:
            pass
    return found


@pytest.mark.slow
def test_a_host_that_answers_the_handshake_then_stalls_is_refused_in_time() -> None:
    child_start = interpreter_start("flexflip_cli.backends.ur", "rtde_control", "rtde_io", "rtde_receive")
    with tcp_listener("rtde") as host:
        with timed(child_start) as t, pytest.raises(
                HardwareError, match=r"answers RTDE but the connection did not complete within 1 s"):
            UrArm(ArmConfig(host=host, connect_timeout_s=1.0), SAFETY)
    # The timeout runs once ur_rtde is imported in the child: one child start, then 1 s.
    assert 1.0 <= t.elapsed_s and t.within(1.0, baselines=3), t
    assert _rehearsal_children() == []


def test_a_silent_dashboard_server_is_a_clear_error_within_the_timeout() -> None:
    from flexflip_cli.backends.ur import dashboard_query

    with tcp_listener("silent", port=29999) as host:
        with timed() as t, pytest.raises(HardwareError) as err:
            dashboard_query(host, ["PolyscopeVersion"], 0.3)
    assert str(err.value) == f"no answer from the dashboard server at {host}:29999 within 0.3 s"
    assert t.within(0.3), t


def test_no_dashboard_server_is_a_clear_error_at_once() -> None:
    from flexflip_cli.backends.ur import dashboard_query

    host = unused_loopback_host(29999)
    with pytest.raises(HardwareError, match=f"nothing listening at the dashboard server at {host}:29999"):
        dashboard_query(host, ["PolyscopeVersion"], 1.0)
