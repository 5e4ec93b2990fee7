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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.records import RecordFile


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
        self._file = RecordFile(self.path)
        self.loaded = self._aggregate(self._file.records, self._file.truncated_bytes)
        self._file.records = []          # the aggregate is what is kept
        self.records = self.loaded.records
        self.fsyncs = 0

    @staticmethod
    def _aggregate(records: list[dict[str, Any]], truncated: int) -> Loaded:
        out = Loaded(truncated_bytes=truncated)
        for rec in records:
            try:
                t, ping = float(rec["t"]), int(rec["ping"])
                samples = list(rec["samples"])
                n = int(rec.get("n", 0))
            except (KeyError, TypeError, ValueError):
                break                     # a malformed record ends the usable journal
            out.last_t, out.last_ping = t, ping
            out.samples.extend(samples)
            out.soundings += n
            out.records += 1
        return out

    def append(self, t: float, ping: int, samples: list[tuple[int, float, float, float, float]],
               n: int = 0) -> None:
        """One processed batch of `n` soundings and the samples it retained."""
        self._file.append({"v": 1, "t": float(t), "ping": int(ping), "n": int(n),
                           "samples": [list(x) for x in samples]}, sync=bool(samples))
        self.records += 1
        if samples:
            self.fsyncs += 1

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
