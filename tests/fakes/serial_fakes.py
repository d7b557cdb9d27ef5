"""Serial fakes: a scripted exchange (pymeasure's expected_protocol) and a bridge on a real pty."""

from __future__ import annotations

import os
import re
import select
import threading
import time
import tty
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field


class ScriptedPort:
    """A serial port that expects exactly the scripted writes and answers with the replies.

    A reply of None is a timeout (readline returns b""); a reply without "\\n" is a partial line.
    `stale` bytes sit in the input buffer until reset_input_buffer() drops them.
    """

    def __init__(self, script: Sequence[tuple[str, str | None]], stale: bytes = b"") -> None:
        self.script = list(script)
        self.used = 0
        self.pending: bytes = stale
        self.closed = False

    def write(self, data: bytes) -> int:
        assert not self.closed, "write on a closed port"
        assert self.used < len(self.script), f"unscripted write {data!r}"
        sent, reply = self.script[self.used]
        assert data == (sent + "\n").encode(), f"step {self.used}: expected {sent!r}, got {data!r}"
        self.used += 1
        if reply is not None:
            self.pending += reply.encode()
        return len(data)

    def readline(self) -> bytes:
        line, nl, rest = self.pending.partition(b"\n")
        self.pending = rest
        return line + nl

    def reset_input_buffer(self) -> None:
        self.pending = b""

    def close(self) -> None:
        self.closed = True


@contextmanager
def expected_protocol(script: Sequence[tuple[str, str | None]], stale: bytes = b""
                      ) -> Iterator[ScriptedPort]:
    """Yield a ScriptedPort; on exit assert every scripted exchange was used."""
    port = ScriptedPort(script, stale)
    yield port
    assert port.used == len(port.script), (
        f"unused exchanges: {port.script[port.used:]}"
    )


@dataclass
class PtyBridge:
    """The reference regulator bridge on the master side of a pty.

    mode: "ok" answers the protocol; "err" answers `ERR <reason>` to the commands in `err_on`
    (all by default); "silent" reads and never answers; "partial" answers without the newline.
    Pressures are quantised to `step_kpa` (a 12-bit DAC over 500 kPa by default). A command
    whose first word is in `hold_on` is answered only after `hold_s` (a slow bridge).
    """

    mode: str = "ok"
    err_on: tuple[str, ...] = ("ID?", "SET", "GET", "VENT")
    step_kpa: float = 500.0 / 4095.0
    max_kpa: float = 500.0
    ident: str = "ID itvbridge 1.2 2"
    kpa: dict[int, float] = field(default_factory=lambda: {1: 0.0, 2: 0.0})
    received: list[str] = field(default_factory=list)
    hold_s: float = 0.0
    hold_on: tuple[str, ...] = ()

    def answer(self, line: str) -> str | None:
        self.received.append(line)
        word = line.split(" ", 1)[0]
        if self.mode == "silent":
            return None
        if word in self.hold_on:
            time.sleep(self.hold_s)
        if self.mode == "err" and word in self.err_on:
            return "ERR overpressure alarm\n"
        reply = self._protocol(line)
        return reply[:-1] if self.mode == "partial" else reply

    def _protocol(self, line: str) -> str:
        if line == "ID?":
            return self.ident + "\n"
        if line == "VENT":
            self.kpa = {1: 0.0, 2: 0.0}
            return "OK VENT\n"
        m = re.fullmatch(r"SET ([12]) ([-+0-9.eE]+)", line)
        if m:
            ch, value = int(m.group(1)), float(m.group(2))
            if not 0.0 <= value <= self.max_kpa:
                return "ERR out of range\n"
            self.kpa[ch] = round(value / self.step_kpa) * self.step_kpa
            return f"OK {ch} {value:g}\n"
        m = re.fullmatch(r"GET ([12])", line)
        if m:
            ch = int(m.group(1))
            return f"P {ch} {self.kpa[ch]:.2f}\n"
        return f"ERR unknown command {line!r}\n"


@contextmanager
def pty_bridge(bridge: PtyBridge) -> Iterator[str]:
    """Run `bridge` on a pty's master; yield the slave's device name for serial.Serial."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    name = os.ttyname(slave)
    stop = threading.Event()

    def serve() -> None:
        buf = b""
        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.02)
            if not ready:
                continue
            try:
                chunk = os.read(master, 1024)
            except OSError:  # EIO once every slave descriptor is closed
                chunk = b""
            if not chunk:
                stop.wait(0.02)
                continue
            buf += chunk
            while b"\n" in buf:
                raw, _, buf = buf.partition(b"\n")
                reply = bridge.answer(raw.decode("ascii", errors="replace").strip())
                if reply:
                    os.write(master, reply.encode())

    thread = threading.Thread(target=serve, name="fake-regulator-bridge", daemon=True)
    thread.start()
    try:
        yield name
    finally:
        stop.set()
        thread.join(2.0)
        os.close(slave)
        os.close(master)
