"""A TCP relay for the vehicle link, with network faults on demand: 127.0.0.1:`port` (the
gateway connects here) → 127.0.0.1:`upstream` (the sim).

- `pause()`: nothing is carried either way (and new connections wait without reaching
  upstream) until `reset()` or `resume()`;
- `reset()`: every connection is reset (RST, SO_LINGER 0: what the sockets held is lost),
  then it carries again;
- `drop(seconds)`: a reset, and connections made for `seconds` are reset at once (the far
  side unreachable, then back).
Sockets are blocking and polled with `select`: a socket timeout would also apply to the
other direction's `sendall` on the same socket and tear a slow link down."""

from __future__ import annotations

import select
import socket
import struct
import threading
import time


def read_chunk(src: socket.socket) -> bytes | None:
    """What `src` has within 50 ms (b"" if nothing yet); None once it is closed or failed."""
    try:
        if not select.select([src], [], [], 0.05)[0]:
            return b""
        return src.recv(65536) or None
    except (OSError, ValueError):
        return None


def shutdown(*socks: socket.socket) -> None:
    for s in socks:
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class Relay:
    def __init__(self, upstream: int) -> None:
        self.upstream = upstream
        self.ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.ls.bind(("127.0.0.1", 0))
        self.ls.listen(8)
        self.ls.settimeout(0.1)         # the accept loop notices it is stopping
        self.port = self.ls.getsockname()[1]
        self.paused = threading.Event()
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        self.socks: list[socket.socket] = []
        self.accepted = self.refused = self.forwarded = 0
        self.refuse_until = 0.0
        threading.Thread(target=self._accept, daemon=True).start()

    def _track(self, s: socket.socket) -> None:
        with self.lock:
            self.socks.append(s)

    def _accept(self) -> None:
        while not self.stopping.is_set():
            try:
                down, _ = self.ls.accept()
            except (TimeoutError, OSError):
                continue
            self.accepted += 1
            if time.monotonic() < self.refuse_until:
                self.refused += 1
                self._rst(down)
                continue
            self._track(down)
            threading.Thread(target=self._serve, args=(down,), daemon=True).start()

    def _serve(self, down: socket.socket) -> None:
        while self.paused.is_set() and not self.stopping.is_set() and down.fileno() >= 0:
            time.sleep(0.02)       # the far side is unreachable while paused
        if down.fileno() < 0 or self.stopping.is_set():
            return
        try:
            up = socket.create_connection(("127.0.0.1", self.upstream), timeout=2.0)
        except OSError:
            down.close()
            return
        self._track(up)
        for a, b in ((down, up), (up, down)):
            threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(None)
        while not self.stopping.is_set():
            if self.paused.is_set():
                time.sleep(0.02)
                continue
            data = read_chunk(src)
            if data == b"":
                continue
            if data is None:
                break
            try:
                dst.sendall(data)
                self.forwarded += len(data)
            except OSError:
                break
        shutdown(src, dst)

    @staticmethod
    def _rst(s: socket.socket) -> None:
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.close()
        except OSError:
            pass

    def pause(self) -> None:
        self.paused.set()

    def resume(self) -> None:
        self.paused.clear()

    def reset(self) -> None:
        with self.lock:
            socks, self.socks = self.socks, []
        for s in socks:
            self._rst(s)
        self.paused.clear()

    def drop(self, seconds: float) -> None:
        self.refuse_until = time.monotonic() + seconds
        self.reset()

    def close(self) -> None:
        self.stopping.set()
        self.reset()
        self.ls.close()
