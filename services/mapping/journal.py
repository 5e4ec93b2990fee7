"""The mapping service's append-only journal of ingested batches (write-ahead).

One record per soundings batch processed: `{"v", "t", "ping", "samples": [[seq, t, n, e,
depth], ...]}`, framed as 4-byte big-endian length + msgpack body + 4-byte CRC32 of the body.
Policy: a record that retains samples is fsynced **before** those samples are published,
so a published seq is never reassigned after a crash; records without samples are written
but not fsynced (losing one only means that batch is processed again, retaining nothing
again). On load, a torn or corrupt tail (a crash mid-write) is cut off at the last good
record and the file truncated there.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

_LEN = struct.Struct(">I")
_CRC = struct.Struct(">I")
MAX_RECORD = 8 * 1024 * 1024


@dataclass
class Loaded:
    samples: list[list[float]] = field(default_factory=list)   # [seq, t, north, east, depth]
    last_t: float = float("-inf")                               # last batch processed
    last_ping: int = -2
    soundings: int = 0                                          # soundings ingested
    records: int = 0
    truncated_bytes: int = 0


class Journal:
    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.loaded = self._load()
        self._f = open(self.path, "ab")
        self.records = self.loaded.records
        self.fsyncs = 0

    def _load(self) -> Loaded:
        out = Loaded()
        if not self.path.exists():
            return out
        data = self.path.read_bytes()
        pos = 0
        good = 0
        while pos + 4 <= len(data):
            (n,) = _LEN.unpack_from(data, pos)
            end = pos + 4 + n + 4
            if n == 0 or n > MAX_RECORD or end > len(data):
                break
            body = data[pos + 4:pos + 4 + n]
            (crc,) = _CRC.unpack_from(data, pos + 4 + n)
            if zlib.crc32(body) != crc:
                break
            try:
                rec = msgpack.unpackb(body, raw=False)
                out.last_t, out.last_ping = float(rec["t"]), int(rec["ping"])
                out.samples.extend(rec["samples"])
                out.soundings += int(rec.get("n", 0))
            except Exception:
                break
            out.records += 1
            pos = good = end
        if good < len(data):
            out.truncated_bytes = len(data) - good
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        return out

    def append(self, t: float, ping: int, samples: list[tuple[int, float, float, float, float]],
               n: int = 0) -> None:
        """One processed batch of `n` soundings and the samples it retained."""
        body = msgpack.packb({"v": 1, "t": float(t), "ping": int(ping), "n": int(n),
                              "samples": [list(s) for s in samples]}, use_bin_type=True)
        self._f.write(_LEN.pack(len(body)) + body + _CRC.pack(zlib.crc32(body)))
        self.records += 1
        if samples:
            self._f.flush()
            os.fsync(self._f.fileno())
            self.fsyncs += 1

    def close(self) -> None:
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
        finally:
            self._f.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
