"""The palm webcam through OpenCV.

It implements `backends.base.Camera`: `grab()` returns one undistorted frame (uint8, H×W or
H×W×3 BGR) or raises a recoverable `HardwareError`, so a dropped frame becomes a trial fault.
The mock rig's camera is `backends.mock.MockCamera`; tests replay rendered frames through
`tests/fakes/replay_camera.py`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from flexflip_cli.errors import HardwareError
from flexflip_cli.vision.config import CameraConfig
from flexflip_cli.watchdog import call_with_timeout

# OpenCV's own read timeout is honoured by some backends only; the watchdog allows this beyond it.
_WATCHDOG_SLACK_S = 1.0


class Undistorter:
    """Removes lens distortion, keeping the camera matrix K (so detection can use it as is)."""

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        self._maps: tuple[Any, Any] | None = None
        if config.distorted:
            import cv2

            self._cv2 = cv2
            k = config.matrix()
            self._maps = cv2.initUndistortRectifyMap(
                k, np.asarray(config.dist), None, k, (config.width, config.height), cv2.CV_16SC2
            )

    def size_problem(self, frame: np.ndarray) -> str | None:
        """Why `frame` cannot be used with these intrinsics, or None."""
        h, w = frame.shape[:2]
        if (w, h) != (self.config.width, self.config.height):
            return f"the frame is {w}×{h} px, the camera's intrinsics are for {self.config.width}×{self.config.height}"
        return None

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """The undistorted frame; ValueError if its size does not match the intrinsics."""
        problem = self.size_problem(frame)
        if problem:
            raise ValueError(problem)
        if self._maps is None:
            return frame
        return self._cv2.remap(frame, self._maps[0], self._maps[1], self._cv2.INTER_LINEAR)


def undistort(frame: np.ndarray, config: CameraConfig) -> np.ndarray:
    """One frame undistorted with `config`'s intrinsics (a no-op without distortion)."""
    return Undistorter(config)(frame)


class OpenCvCamera:
    """A camera opened through cv2.VideoCapture: a device index, a device path or a video file."""

    def __init__(self, config: CameraConfig) -> None:
        import cv2

        self._cv2 = cv2
        self.config = config
        self._undistort = Undistorter(config)
        self._name = f"camera {config.device!r}"
        self._hung: str | None = None
        timeout_ms = int(config.timeout_s * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms]
        # OpenCV logs its own warnings when a device is missing; the HardwareError says it once.
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            cap = cv2.VideoCapture(config.device, cv2.CAP_ANY, params)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            raise HardwareError(f"{self._name}: could not be opened (is it connected, and not in use?)")
        self._cap = cap
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        # A one-frame driver queue keeps frames fresh; not every backend honours it.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        try:
            first = self._read()
        except HardwareError:
            self.close()
            raise
        problem = self._undistort.size_problem(first)
        if problem:
            self.close()
            raise HardwareError(f"{self._name}: {problem}")

    def _guarded(self, call: Callable[[], Any], what: str) -> Any:
        """Run one driver call under a watchdog: a driver that hangs (a USB camera pulled out,
        a stalled network stream) fails the grab after timeout_s + 1 s instead of freezing the
        sweep; the camera is then unusable until it is opened again."""
        if self._hung:
            raise HardwareError(f"{self._name}: hung on an earlier {self._hung}; reconnect it and resume")
        limit = self.config.timeout_s + _WATCHDOG_SLACK_S
        outcome = call_with_timeout(call, limit, f"camera {what}")
        if outcome is None:
            self._hung = what
            raise HardwareError(f"{self._name}: {what} did not return within {limit:g} s (driver hung)")
        ok, value = outcome
        if not ok:
            raise HardwareError(f"{self._name}: {what} failed: {value}") from value
        return value

    def _read(self) -> np.ndarray:
        t0 = time.monotonic()
        ok, frame = self._guarded(self._cap.read, "read")
        if not ok or frame is None:
            raise HardwareError(f"{self._name}: dropped a frame (none within {self.config.timeout_s:g} s)")
        if time.monotonic() - t0 > self.config.timeout_s:
            raise HardwareError(f"{self._name}: a frame took longer than {self.config.timeout_s:g} s")
        return frame

    def grab(self) -> np.ndarray:
        """A fresh undistorted frame (uint8 BGR): the queued stale ones are discarded first."""
        for _ in range(self.config.drop_frames):
            self._guarded(self._cap.grab, "grab")
        frame = self._read()
        try:
            return self._undistort(frame)
        except ValueError as exc:
            raise HardwareError(f"{self._name}: {exc}") from None

    def close(self) -> None:
        # A hung driver would block release as well; the daemon worker is abandoned with it.
        if not self._hung:
            self._cap.release()
