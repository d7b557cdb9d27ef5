"""A call on a daemon thread with a deadline: what a driver that can hang is run under."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


def call_with_timeout(call: Callable[[], Any], timeout_s: float, name: str,
                      on_late: Callable[[Any], None] | None = None) -> tuple[bool, Any] | None:
    """Run `call()` on a daemon thread and wait up to `timeout_s`.

    Returns (True, value) or (False, the exception it raised), or None if it has not returned
    in time; a value that arrives after that is handed to `on_late` (so that, say, a late
    connection is closed rather than leaked). The wait itself can be interrupted by a signal.
    """
    lock = threading.Lock()
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome = (True, call())
        except BaseException as e:  # noqa: BLE001 - handed to the waiting thread
            outcome = (False, e)
        with lock:
            late = box.get("abandoned", False)
            if not late:
                box["outcome"] = outcome
        if late and outcome[0] and on_late is not None:
            on_late(outcome[1])

    worker = threading.Thread(target=run, name=name, daemon=True)
    worker.start()
    worker.join(timeout_s)
    with lock:
        if "outcome" in box:
            return box["outcome"]
        box["abandoned"] = True
    return None
