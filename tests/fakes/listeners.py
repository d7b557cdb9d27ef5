"""Local TCP listeners on port 30004 standing in for a UR controller that misbehaves.

ur_rtde always dials port 30004, so each listener takes its own loopback address
(127.x.y.z: all of 127/8 is loopback on Linux) to stay clear of other tests on the machine.
"""

from __future__ import annotations

import random
import socket
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager

RTDE_PORT = 30004


def _bind_free_loopback(port: int) -> socket.socket:
    rng = random.Random()
    for _ in range(200):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind((host, port))
        except OSError:
            sock.close()
            continue
        return sock
    raise RuntimeError("no free loopback address for port 30004")


def unused_loopback_host(port: int = RTDE_PORT) -> str:
    """A loopback address with nothing listening on `port`."""
    sock = _bind_free_loopback(port)
    host = sock.getsockname()[0]
    sock.close()
    return host


@contextmanager
def tcp_listener(mode: str = "silent", port: int = RTDE_PORT) -> Iterator[str]:
    """Accepts connections and either stays silent or answers the RTDE version handshake."""
    srv = _bind_free_loopback(port)
    srv.listen(8)
    srv.settimeout(0.05)
    stop = threading.Event()
    conns: list[socket.socket] = []

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conns.append(conn)
            if mode == "rtde":
                conn.settimeout(1.0)
                try:
                    head = conn.recv(3)
                    size, kind = struct.unpack(">HB", head)
                    conn.recv(size - 3)
                    conn.sendall(struct.pack(">HBB", 4, kind, 1))
                except (OSError, struct.error):
                    pass

    thread = threading.Thread(target=serve, name="fake-ur-listener", daemon=True)
    thread.start()
    try:
        yield srv.getsockname()[0]
    finally:
        stop.set()
        thread.join(2.0)
        srv.close()
        for c in conns:
            c.close()
