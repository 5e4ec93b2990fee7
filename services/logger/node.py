"""Logger node: records every key under auv/** to MCAP with the raw msgpack payloads."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import msgpack

from common.bus import Runtime
from proto import keys
from services.logger.core.recorder import McapRecorder


def vehicle_time_ns(payload: bytes) -> int | None:
    """The payload's vehicle time `t` in ns, if it is a map carrying one."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    t = m.get("t") if isinstance(m, dict) else None
    if isinstance(t, (int, float)) and not isinstance(t, bool) and 0 <= t < 1e10:
        return int(t * 1e9)
    return None


class LoggerNode:
    def __init__(self, cfg: dict[str, Any], out_dir: Path, base_name: str = "log") -> None:
        lg = cfg.get("logger", {})
        self.rec = McapRecorder(out_dir, base_name=base_name,
                                chunk_size=int(lg.get("chunk_size", 32768)),
                                fsync_period=float(lg.get("fsync_period_s", 0.5)),
                                max_bytes=int(lg.get("max_bytes", 512 * 1024 * 1024)))
        self.counters: dict[str, int] = {}

    def start(self, rt: Runtime) -> None:
        self.rt = rt
        rt.subscribe(keys.all_keys(), self.on_sample)

    def on_sample(self, key: str, payload: bytes) -> None:
        self.rec.write(key, payload, time.time_ns(), vehicle_time_ns(payload), time.monotonic())
        self.counters["recorded"] = self.counters.get("recorded", 0) + 1

    def tick(self) -> None:
        self.rec.tick(time.monotonic())

    def close(self) -> None:
        self.rec.close()
