"""The UR arm over ur_rtde: the only place that speaks metres and camelCase.

ur_rtde has no connect timeout, and against a host that accepts TCP but never speaks RTDE its
constructors block forever *holding the GIL* (checked with ur_rtde 1.6.5: no other Python thread
runs meanwhile), so a watchdog thread alone cannot rescue the process. Hence `probe_rtde` first
does the RTDE protocol-version handshake itself with socket timeouts. A host that answers it may
still stall later in the constructor, so `rehearse_connect` then builds each interface once in a
child interpreter that can be killed; only then are the constructors run here, under a watchdog
thread as a last line of defence. Moves are sent asynchronously and watched (`UrArm.move_to`), so
a signal or a safety stop halts the arm mid-move.
"""

from __future__ import annotations

import math
import re
import socket
import struct
import time
from collections.abc import Callable, Sequence
from typing import Any

from flexflip_cli.backends.base import ArmStatus
from flexflip_cli.backends.hw_config import ArmConfig, SafetyConfig, pose_limit_problems
from flexflip_cli.errors import HardwareError, SafetyStop
from flexflip_cli.geometry import Pose
from flexflip_cli.watchdog import call_with_timeout

RTDE_PORT = 30004
# RTDE package types (UR's RTDE guide): request protocol version 'V', controller version 'v'.
_RTDE_REQUEST_PROTOCOL_VERSION = 86
_RTDE_PROTOCOL_VERSION = 2
# stopL's deceleration (m/s²): ur_rtde's own default, hard enough to stop within millimetres.
_STOP_DECEL_M_S2 = 10.0
# A move runs asynchronously and is watched from Python every _POLL_S, so that a signal (Ctrl-C,
# SIGTERM) or a safety stop is acted on at once: a blocking moveL would hold Python until the
# arm arrived. It has arrived when the TCP is within these of the target and the controller's
# async operation has ended (or the arm is steady); it is stopped and reported if it takes longer
# than twice the trapezoidal-profile time plus _MOVE_SLACK_S.
_POLL_S = 0.01
_ARRIVE_MM, _ARRIVE_DEG = 1.0, 0.5
_MOVE_SLACK_S = 2.0
# The controller stamps every RTDE data package (125 Hz on CB3, 500 Hz on e-Series); a stream
# whose stamp has not moved for this long has stalled. ur_rtde itself only notices after 2.5 s and
# then reconnects from its own thread, and any command sent meanwhile waits up to 300 s for an
# answer holding the GIL: so a stalled or lost link is a fault at once, and no stop is sent on it
# (the controller's own RTDE watchdog, or the operator, has to stop the arm).
_STALE_S = 1.0
# The two RTDE streams (control, receive) are a package or so apart; this much controller time
# covers that on a loaded machine.
_CATCH_UP_S = 0.05

SAFETY_MODES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
    10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
ROBOT_MODES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE",
}
# Safety modes in which the arm will not move: a move attempted there fails or is unsafe.
_STOPPED_SAFETY_MODES = {3, 5, 6, 7, 8, 9, 12, 13}

Factory = Callable[[str, float], Any]


def check_pose_limits(pose: Pose, safety: SafetyConfig) -> list[str]:
    """What is wrong with a TCP target (base frame, mm) under the profile's limits; [] if ok."""
    return pose_limit_problems(pose.t_mm, safety.workspace_min_mm, safety.workspace_max_mm,
                               safety.table_z_mm, safety.min_tcp_height_mm)


def probe_rtde(host: str, timeout_s: float, port: int = RTDE_PORT) -> None:
    """Check within `timeout_s` that `host:port` accepts TCP and answers an RTDE handshake."""
    where = f"{host}:{port}"
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError:
        raise HardwareError(f"nothing listening at {where} (connection refused)") from None
    except TimeoutError:
        raise HardwareError(f"no TCP answer from {where} within {timeout_s:g} s") from None
    except OSError as e:
        raise HardwareError(f"cannot reach {where}: {e.strerror or e}") from None
    with sock:
        try:
            payload = struct.pack(">H", _RTDE_PROTOCOL_VERSION)
            sock.sendall(struct.pack(">HB", 3 + len(payload), _RTDE_REQUEST_PROTOCOL_VERSION)
                         + payload)
            reply = b""
            while len(reply) < 4:
                reply += _recv_before(sock, deadline, 64, f"{where} closed the connection without an RTDE answer")
        except TimeoutError:
            raise HardwareError(
                f"no RTDE answer from {where} within {timeout_s:g} s"
            ) from None
        except OSError as e:
            raise HardwareError(f"RTDE handshake with {where} failed: {e}") from None
    _size, kind, accepted = struct.unpack(">HBB", reply[:4])
    if kind != _RTDE_REQUEST_PROTOCOL_VERSION:
        raise HardwareError(f"{where} does not speak RTDE (reply type {kind})")
    if not accepted:
        raise HardwareError(f"{where} refused RTDE protocol version {_RTDE_PROTOCOL_VERSION}")


def _recv_before(sock: socket.socket, deadline: float, size: int, closed: str) -> bytes:
    """The next bytes from `sock` before `deadline` (time.monotonic); TimeoutError past it, a
    HardwareError saying `closed` when the peer closes."""
    remaining = deadline - time.monotonic()
    if remaining <= 0:
        raise TimeoutError
    sock.settimeout(remaining)
    chunk = sock.recv(size)
    if not chunk:
        raise HardwareError(closed)
    return chunk


DASHBOARD_PORT = 29999


def dashboard_query(host: str, commands: Sequence[str], timeout_s: float,
                    port: int = DASHBOARD_PORT) -> list[str]:
    """Send each line to the UR dashboard server and return its one-line answers, within
    `timeout_s` in all (UR's dashboard protocol: a welcome line, then one answer a command)."""
    where = f"dashboard server at {host}:{port}"
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError:
        raise HardwareError(f"nothing listening at the {where} (connection refused)") from None
    except OSError as e:
        raise HardwareError(f"cannot reach the {where}: {e.strerror or e}") from None
    buffer = b""

    def line() -> str:
        nonlocal buffer
        while b"\n" not in buffer:
            buffer += _recv_before(sock, deadline, 4096, f"the {where} closed the connection")
        text, buffer = buffer.split(b"\n", 1)
        return text.decode("utf-8", "replace").strip()

    with sock:
        try:
            line()  # "Connected: Universal Robots Dashboard Server"
            answers = []
            for command in commands:
                sock.sendall(command.encode() + b"\n")
                answers.append(line())
        except TimeoutError:
            raise HardwareError(f"no answer from the {where} within {timeout_s:g} s") from None
        except OSError as e:
            raise HardwareError(f"the {where} failed: {e}") from None
    return answers


def remote_control_problem(host: str, timeout_s: float) -> str | None:
    """Why ur_rtde could not take the arm over from its dashboard's answers, or None.

    PolyScope 5.6 and later run a program sent over the network only in Remote Control; earlier
    versions have no such mode (and no query for it).
    """
    version_text, = dashboard_query(host, ["PolyscopeVersion"], timeout_s)
    match = re.search(r"(\d+)\.(\d+)\.\d+", version_text)
    if match is None or (int(match[1]), int(match[2])) < (5, 6):
        return None
    answer, = dashboard_query(host, ["is in remote control"], timeout_s)
    if answer.strip().lower() != "true":
        return "not in remote control: switch the pendant to Remote Control, or no program can be sent"
    return None


def construct_with_watchdog(build: Callable[[], Any], timeout_s: float, what: str,
                            discard: Callable[[Any], None]) -> Any:
    """Run `build()` on a daemon thread; HardwareError if it takes longer than `timeout_s`.

    A build that finishes after we gave up is handed to `discard`, so no connection outlives
    the caller's decision.
    """
    outcome = call_with_timeout(build, timeout_s, f"flexflip-connect-{what}", on_late=discard)
    if outcome is None:
        raise HardwareError(f"{what}: no answer within {timeout_s:g} s")
    ok, value = outcome
    if not ok:
        raise HardwareError(f"{what}: {value}") from value
    return value


def _real_control(host: str, frequency: float) -> Any:
    import rtde_control

    return rtde_control.RTDEControlInterface(host, frequency)


def _real_receive(host: str, frequency: float) -> Any:
    import rtde_receive

    return rtde_receive.RTDEReceiveInterface(host, frequency)


# The checking child may take this long to start Python and import ur_rtde (not counted in the
# connect timeout, which runs from then).
_REHEARSAL_STARTUP_S = 10.0


def rehearse_connect(kind: str, host: str, frequency: float, timeout_s: float) -> None:
    """Build the ur_rtde `kind` interface ("receive", "control" or "io") once in a child process.

    ur_rtde's constructors hold the GIL while they wait, so a controller that answers the RTDE
    handshake and then stalls would freeze this process for good, watchdog thread and signal
    handlers included. A child can be killed: only if it connects (and disconnects) in time is
    the real interface built here. HardwareError if it stalls or fails. The child is a fresh
    interpreter running only `rehearsal_main` (never the caller's main module).
    """
    import os
    import subprocess
    import sys
    from pathlib import Path

    where = f"RTDE {kind} at {host}:{RTDE_PORT}"
    # The child imports this module, from where this process found it.
    package_root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    code = "from flexflip_cli.backends.ur import rehearsal_main; rehearsal_main()"
    # The child dies with this process even if it is killed outright (SIGKILL: no clean-up
    # here runs); it is told our pid to check. The last argument only names it in `ps`.
    try:
        child = subprocess.Popen(
            [sys.executable, "-c", code, kind, host, repr(float(frequency)), str(os.getpid()), "flexflip-rehearsal"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    except OSError as e:
        raise HardwareError(f"{where}: cannot start the connection check: {e}") from e
    # Killed and reaped on every way out: an answer, a timeout, an error, or a stop signal
    # (SIGTERM, Ctrl-C) raised while we wait for it.
    try:
        # "ready" once ur_rtde is imported; the connect timeout runs from there.
        lines = _ChildLines(child)
        message = lines.next(_REHEARSAL_STARTUP_S)
        if message == "ready":
            message = lines.next(timeout_s)
        if message is None:
            hint = ("; ur_rtde waits up to 5 s for its control script to start: can the controller "
                    "run a program (powered on, brakes released, Remote Control)?") if kind == "control" else ""
            raise HardwareError(f"{where}: the controller answers RTDE but the connection did not "
                                f"complete within {timeout_s:g} s{hint}")
        if message != "ok":
            raise HardwareError(f"{where}: {message.removeprefix('error ')}")
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
        if child.stdout is not None:
            child.stdout.close()


_TAG = "flexflip-rehearsal: "


def rehearsal_main() -> None:
    """The checking child (`python -c` ... `rehearsal_main()` kind host frequency parent-pid): say "ready"
    once ur_rtde is imported, then "ok" or "error <text>" after one connect and disconnect."""
    import sys

    def say(text: str) -> None:
        sys.stdout.write(_TAG + text.replace("\n", " ") + "\n")
        sys.stdout.flush()

    kind, host, frequency, parent = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    _die_with_parent(parent)
    try:
        import rtde_control  # noqa: F401 - imported before "ready", so start-up is not timed
        import rtde_io  # noqa: F401
        import rtde_receive  # noqa: F401

        say("ready")
        builders = {"control": lambda: _real_control(host, frequency),
                    "receive": lambda: _real_receive(host, frequency), "io": lambda: _real_io(host)}
        disconnect_quietly(builders[kind]())
        say("ok")
    except BaseException as e:  # noqa: BLE001 - reported to the parent as text
        say("error " + (str(e) or type(e).__name__))


def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this process when its parent dies; exit now if it already has."""
    import ctypes
    import os
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the parent's own clean-up is the only guard
    if os.getppid() != parent_pid:
        os._exit(1)


class _ChildLines:
    """Reads the child's tagged lines with a timeout; ur_rtde's own output is skipped."""

    def __init__(self, child: Any) -> None:
        self.child = child
        self.buffer = b""

    def next(self, timeout_s: float) -> str | None:
        """The next tagged line within timeout_s, None if none came; an ended child says so."""
        import os
        import selectors

        deadline = time.monotonic() + timeout_s
        fd = self.child.stdout.fileno()
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while True:
                while b"\n" in self.buffer:
                    line, self.buffer = self.buffer.split(b"\n", 1)
                    text = line.decode("utf-8", "replace")
                    if text.startswith(_TAG):
                        return text[len(_TAG):]
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not sel.select(remaining):
                    return None
                chunk = os.read(fd, 4096)
                if not chunk:
                    return f"error the connection check ended without an answer (exit code {self.child.wait()})"
                self.buffer += chunk


def _real_io(host: str) -> Any:
    import rtde_io

    return rtde_io.RTDEIOInterface(host)


def abandon(iface: Any) -> None:
    """Never disconnect or destroy a ur_rtde interface whose link broke under it: with the
    socket gone, its disconnect() and its destructor write to it, and the exception boost throws
    there ends the process (std::terminate; seen with RTDEIOInterface, ur_rtde 1.6.5). One extra
    reference it never loses keeps the destructor from running; the controller closes its side."""
    import ctypes

    ctypes.pythonapi.Py_IncRef(ctypes.py_object(iface))


def disconnect_quietly(iface: Any) -> None:
    try:
        iface.disconnect()
    except Exception:  # noqa: BLE001 - best effort on a link that may be gone
        pass


class UrArm:
    """A UR arm: moveL with every target checked before it is sent; stops become SafetyStop."""

    def __init__(
        self,
        config: ArmConfig,
        safety: SafetyConfig,
        *,
        control_factory: Factory | None = None,
        receive_factory: Factory | None = None,
        probe: Callable[[str, float], None] | None = None,
    ) -> None:
        self.config = config
        self.safety = safety
        self._link_lost: str | None = None  # why commands can no longer be sent, once they cannot
        real = control_factory is None and receive_factory is None
        if probe is None and real:
            probe = probe_rtde
        make_control = control_factory or _real_control
        make_receive = receive_factory or _real_receive
        host, timeout_s = config.host, config.connect_timeout_s
        frequency = config.rtde_frequency_hz if config.rtde_frequency_hz is not None else -1.0
        if probe is not None:
            probe(host, timeout_s)
        if real:
            rehearse_connect("receive", host, frequency, timeout_s)
            rehearse_connect("control", host, frequency, timeout_s)
        where = f"{host}:{RTDE_PORT}"
        self._receive: Any = None
        self._control: Any = None
        self._receive = construct_with_watchdog(
            lambda: make_receive(host, frequency), timeout_s, f"RTDE receive at {where}",
            disconnect_quietly)
        try:
            self._control = construct_with_watchdog(
                lambda: make_control(host, frequency), timeout_s, f"RTDE control at {where}",
                disconnect_quietly)
            self.set_tcp(config.tcp_offset)
            if config.payload_kg is not None:
                self.set_payload(config.payload_kg, config.payload_cog_m)
            self._await_stream()
        except BaseException:
            self.close()
            raise

    # -- queries ---------------------------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], Any]) -> Any:
        if self._control is None or self._receive is None:
            raise HardwareError("UR arm: not connected (closed)")
        try:
            return fn()
        except RuntimeError as e:
            raise HardwareError(f"UR arm: {what} failed: {e}") from e

    def read_pose(self) -> Pose:
        """The actual TCP pose in the base frame (mm, rotvec)."""
        return Pose.from_ur(self._call("getActualTCPPose", self._receive_().getActualTCPPose))

    def is_pose_safe(self, pose: Pose) -> bool:
        """The robot's own limits: safety planes, orientation limits and reach."""
        ur = pose.to_ur()
        return bool(self._call("isPoseWithinSafetyLimits",
                               lambda: self._control_().isPoseWithinSafetyLimits(ur)))

    def status(self) -> ArmStatus:
        """Connection and safety state as the controller reports it."""
        if self._control is None or self._receive is None:
            return ArmStatus(connected=False, safety_mode="UNKNOWN", robot_mode="UNKNOWN")
        rx = self._receive

        def read() -> ArmStatus:
            safety = int(rx.getSafetyMode())
            robot = int(rx.getRobotMode())
            return ArmStatus(
                connected=bool(rx.isConnected() and self._control_().isConnected()),
                protective_stopped=bool(rx.isProtectiveStopped()),
                emergency_stopped=bool(rx.isEmergencyStopped()),
                safety_mode=SAFETY_MODES.get(safety, f"MODE_{safety}"),
                robot_mode=ROBOT_MODES.get(robot, f"MODE_{robot}"),
            )

        return self._call("reading the safety state", read)

    def _stop_reason(self) -> str | None:
        """Why the arm cannot move (emergency / protective / other safety stop), or None."""
        rx = self._receive_()
        if rx.isEmergencyStopped():
            return "emergency stop"
        if rx.isProtectiveStopped():
            return "protective stop"
        mode = int(rx.getSafetyMode())
        if mode in _STOPPED_SAFETY_MODES:
            return f"safety mode {SAFETY_MODES.get(mode, mode)}"
        return None

    # -- commands --------------------------------------------------------------------------

    def set_tcp(self, offset: Sequence[float]) -> None:
        """The TCP offset from the flange as a UR pose (m, rad)."""
        values = [float(v) for v in offset]
        if len(values) != 6:
            raise ValueError(f"a TCP offset is a UR pose of 6 numbers, got {len(values)}")
        if not self._call("setTcp", lambda: self._control_().setTcp(values)):
            raise HardwareError("UR arm: setTcp was refused")

    def set_payload(self, mass_kg: float, cog_m: Sequence[float] | None = None) -> None:
        """The payload's mass (kg) and centre of gravity from the flange (m); without a centre
        of gravity the controller keeps the one it has (e-Series)."""
        cog = [float(v) for v in cog_m] if cog_m is not None else []
        if not self._call("setPayload", lambda: self._control_().setPayload(float(mass_kg), cog)):
            raise HardwareError("UR arm: setPayload was refused")

    def move_to(self, pose: Pose, *, speed_mm_s: float, accel_mm_s2: float) -> None:
        """Linear move to `pose` (base frame, mm); refuses (SafetyStop) before sending if unsafe."""
        problems = check_pose_limits(pose, self.safety)
        top_speed = max(self.config.speed_mm_s, self.config.approach_speed_mm_s)
        if not 0.0 < speed_mm_s <= top_speed:
            problems.append(f"speed {speed_mm_s:g} mm/s outside (0, {top_speed:g}]")
        if not 0.0 < accel_mm_s2 <= self.config.accel_mm_s2:
            problems.append(f"acceleration {accel_mm_s2:g} mm/s² outside "
                            f"(0, {self.config.accel_mm_s2:g}]")
        if problems:
            raise SafetyStop(f"refusing move to {_fmt(pose)}: " + "; ".join(problems))
        reason = self._call("reading the safety state", self._stop_reason)
        if reason is not None:
            raise SafetyStop(f"UR arm in {reason}; clear it on the pendant before moving")
        if not self.is_pose_safe(pose):
            raise SafetyStop(f"refusing move to {_fmt(pose)}: outside the robot's safety limits")
        target = pose.to_ur()
        start = self.read_pose()
        control = self._control_()
        try:
            accepted = control.moveL(target, speed_mm_s / 1000.0, accel_mm_s2 / 1000.0, asynchronous=True)
        except RuntimeError as e:
            self._stop_quietly()
            raise HardwareError(f"UR arm: moveL failed: {e}") from e
        if not accepted:
            self._stop_quietly()
            reason = self._stop_reason_quietly()
            if reason is not None:
                raise SafetyStop(f"UR arm: {reason} at the start of a move to {_fmt(pose)}")
            raise HardwareError(f"UR arm: moveL to {_fmt(pose)} was refused")
        # moveL plans the tool's translation and rotation under the same v and a (m/s or rad/s).
        v, a = speed_mm_s / 1000.0, accel_mm_s2 / 1000.0
        path = max(start.distance_mm(pose) / 1000.0, math.radians(start.angle_to_deg(pose)))
        budget = 2.0 * (path / v + v / a) + _MOVE_SLACK_S
        try:
            self._watch_move(pose, time.monotonic() + budget)
        except BaseException:
            # A fault, a safety stop, Ctrl-C or SIGTERM: the arm is told to stop before anything else.
            self._stop_quietly()
            raise

    def _watch_move(self, pose: Pose, deadline: float) -> None:
        """Poll an asynchronous move until it arrives; raise on a stop, a lost link or a timeout."""
        control, receive = self._control_(), self._receive_()
        stamp, stamp_seen = None, time.monotonic()
        while True:
            try:
                reason = self._stop_reason()
                running = bool(control.getAsyncOperationProgressEx().isAsyncOperationRunning())
                here = Pose.from_ur(receive.getActualTCPPose())
                linked = bool(receive.isConnected() and control.isConnected())
                playing = bool(control.isProgramRunning())
                now_stamp = float(receive.getTimestamp())
            except RuntimeError as e:
                self._link_lost = str(e)
                raise HardwareError(f"UR arm: lost during the move to {_fmt(pose)}: {e}") from e
            if reason is not None:
                raise SafetyStop(f"UR arm: {reason} during move to {_fmt(pose)}")
            now = time.monotonic()
            if now_stamp != stamp:
                stamp, stamp_seen = now_stamp, now
            elif now - stamp_seen > _STALE_S:
                self._link_lost = "the RTDE stream stalled"
                raise HardwareError(f"UR arm: the RTDE stream stalled during the move to {_fmt(pose)} "
                                    f"(no data for {now - stamp_seen:.1f} s)")
            if not linked:
                self._link_lost = "the connection was lost"
                raise HardwareError(f"UR arm: the connection was lost during the move to {_fmt(pose)}")
            if not playing:
                # A safety stop pauses the program, and the control interface's stream may show
                # that before the receive stream shows the stop: give the receive stream time
                # (the controller's clock) to catch up before calling it a stopped program.
                reason = self._stop_reason_after(receive, now_stamp + _CATCH_UP_S)
                if reason is not None:
                    raise SafetyStop(f"UR arm: {reason} during move to {_fmt(pose)}")
                raise HardwareError(f"UR arm: the control script stopped during the move to {_fmt(pose)} "
                                    "(program not running: stopped on the pendant or by the controller)")
            if here.distance_mm(pose) <= _ARRIVE_MM and here.angle_to_deg(pose) <= _ARRIVE_DEG:
                # Not every controller reports moveL as an async operation; at rest is as good.
                try:
                    if not running or control.isSteady():
                        return
                except RuntimeError as e:
                    raise HardwareError(f"UR arm: lost during the move to {_fmt(pose)}: {e}") from e
            if time.monotonic() > deadline:
                raise HardwareError(f"UR arm: moveL to {_fmt(pose)} did not complete "
                                    f"(stopped {here.distance_mm(pose):.1f} mm and "
                                    f"{here.angle_to_deg(pose):.1f}° short)")
            time.sleep(_POLL_S)

    def _await_stream(self) -> None:
        """Wait until the receive stream carries data sent after the TCP was set (controller time
        _CATCH_UP_S on): the packages before it report the TCP pose of the old offset, and a move
        back to a pose read from them would go where the arm never was (the offset away)."""
        receive = self._receive_()
        give_up = time.monotonic() + _STALE_S
        try:
            stamp = float(receive.getTimestamp()) + _CATCH_UP_S
            while float(receive.getTimestamp()) < stamp and time.monotonic() < give_up:
                time.sleep(_POLL_S / 5)
        except RuntimeError as e:
            raise HardwareError(f"UR arm: the receive stream failed after setTcp: {e}") from e

    def _stop_reason_after(self, receive: Any, stamp: float) -> str | None:
        """The stop reason once the receive stream has reached controller time `stamp` (or has
        not within _STALE_S: then what it says now)."""
        give_up = time.monotonic() + _STALE_S
        try:
            while float(receive.getTimestamp()) < stamp and time.monotonic() < give_up:
                time.sleep(_POLL_S / 5)
            return self._stop_reason()
        except RuntimeError:
            return None

    def _stop_reason_quietly(self) -> str | None:
        try:
            return self._stop_reason()
        except (RuntimeError, HardwareError):
            return None

    def stop(self) -> None:
        """Decelerate the TCP to rest now."""
        if self._link_lost is not None:
            raise HardwareError(f"UR arm: cannot send a stop: {self._link_lost}; stop the arm on the pendant")
        self._call("stopL", lambda: self._control_().stopL(_STOP_DECEL_M_S2))

    def _stop_quietly(self) -> None:
        try:
            if self._control is not None and self._link_lost is None:
                self._control.stopL(_STOP_DECEL_M_S2)
        except Exception:  # noqa: BLE001 - already on an error path; the first error wins
            pass

    @property
    def receive(self) -> Any:
        """The RTDE receive interface (for judges that read the UR's inputs)."""
        return self._receive

    def close(self) -> None:
        """Disconnect both interfaces; idempotent."""
        control, receive = self._control, self._receive
        self._control = self._receive = None
        if control is not None:
            disconnect_quietly(control)
        if receive is not None:
            disconnect_quietly(receive)

    def _control_(self) -> Any:
        if self._control is None:
            raise HardwareError("UR arm: not connected (closed)")
        return self._control

    def _receive_(self) -> Any:
        if self._receive is None:
            raise HardwareError("UR arm: not connected (closed)")
        return self._receive

    def __enter__(self) -> UrArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt(pose: Pose) -> str:
    x, y, z = pose.t_mm
    return f"({x:.1f}, {y:.1f}, {z:.1f}) mm"
