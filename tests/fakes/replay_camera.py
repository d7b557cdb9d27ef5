"""A camera that replays given frames or renders one per grab, for the vision tests."""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence

import numpy as np

from flexflip_cli.errors import HardwareError


class ReplayCamera:
    """Replays `frames` in turn (cycling) or calls `renderer()` per grab; records every call.

    Faults: each grab is dropped with probability `drop_rate` (seeded), and the grabs whose
    0-based index is in `drop_at` are always dropped; a dropped frame is a recoverable
    `HardwareError`, as on the real camera.
    """

    def __init__(self, frames: Sequence[np.ndarray] | None = None,
                 renderer: Callable[[], np.ndarray] | None = None, *, seed: int = 0,
                 drop_rate: float = 0.0, drop_at: Collection[int] = ()) -> None:
        if (frames is None) == (renderer is None):
            raise ValueError("give either frames or a renderer")
        if frames is not None and len(frames) == 0:
            raise ValueError("frames is empty")
        if not 0.0 <= drop_rate <= 1.0:
            raise ValueError(f"drop_rate must be within 0..1, got {drop_rate}")
        self._frames = list(frames) if frames is not None else None
        self._renderer = renderer
        self._rng = np.random.default_rng(seed)
        self.drop_rate = drop_rate
        self.drop_at = frozenset(drop_at)
        self.calls: list[str] = []
        self.n_grabs = 0
        self.n_dropped = 0
        self.closed = False

    def grab(self) -> np.ndarray:
        """The next frame, or a recoverable HardwareError for a dropped one."""
        self.calls.append("grab")
        if self.closed:
            raise HardwareError("replay camera: grab after close")
        index = self.n_grabs
        self.n_grabs += 1
        # Draw every time so that the fault sequence does not depend on drop_at.
        dropped = self._rng.random() < self.drop_rate or index in self.drop_at
        if dropped:
            self.n_dropped += 1
            raise HardwareError(f"replay camera: dropped frame {index}")
        if self._frames is not None:
            return self._frames[index % len(self._frames)]
        assert self._renderer is not None
        return self._renderer()

    def close(self) -> None:
        self.calls.append("close")
        self.closed = True
