"""An append-only file of records, crash-safe: each record is a 4-byte big-endian length,
a msgpack map and a CRC32 of it. On open, a torn or corrupt tail (a crash mid-write) is cut
at the last good record. Used by the mapping journal and the planner's state journal."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any

import msgpack

_LEN = struct.Struct(">I")
_CRC = struct.Struct(">I")
MAX_RECORD = 8 * 1024 * 1024


class RecordFile:
    """Append-only records (4-byte length + msgpack map + CRC32), torn tail cut on load."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.records, self.truncated_bytes = self._load()
        self._f = open(self.path, "ab")  # noqa: SIM115 - lives as long as the node

    def _load(self) -> tuple[list[dict[str, Any]], int]:
        if not self.path.exists():
            return [], 0
        data = self.path.read_bytes()
        out: list[dict[str, Any]] = []
        pos = good = 0
        while pos + 4 <= len(data):
            (n,) = _LEN.unpack_from(data, pos)
            end = pos + 4 + n + 4
            if n == 0 or n > MAX_RECORD or end > len(data):
                break
            body = data[pos + 4:pos + 4 + n]
            if zlib.crc32(body) != _CRC.unpack_from(data, pos + 4 + n)[0]:
                break
            try:
                rec = msgpack.unpackb(body, raw=False)
            except Exception:
                break
            if not isinstance(rec, dict):
                break
            out.append(rec)
            pos = good = end
        if good < len(data):
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        return out, len(data) - good

    def append(self, rec: dict[str, Any], sync: bool = False) -> None:
        body = msgpack.packb(rec, use_bin_type=True)
        self._f.write(_LEN.pack(len(body)) + body + _CRC.pack(zlib.crc32(body)))
        self._f.flush()
        if sync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
        finally:
            self._f.close()
