"""`isobath report`: rebuild summary.json, report.md and the figures from a mission's MCAP
log alone (plus the mission file and, for a simulated mission, the true terrain)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common import config as mcfg
from isobath.summary import build_summary, write_outputs
from proto import keys
from proto import messages as msg
from services.logger.core.recorder import read_log


class LogFollower:
    """The same view of a mission as `isobath.mission.Follower`, read from a log."""

    def __init__(self, log: Path, vehicle: str) -> None:
        self.epochs: dict[int, msg.Epoch] = {}
        self.bounds: dict[int, msg.Bound] = {}
        self.events: list[msg.VehicleEvent] = []
        self.track: list[tuple[float, float, float]] = []
        self.soundings_published = 0
        self.watermark: msg.Watermark | None = None
        self.segments: list[msg.Segment] = []
        samples: dict[int, msg.Sample] = {}
        self.rejected = 0
        seen_pings: set[int] = set()
        k = {name: getattr(keys, name)(vehicle) for name in (
            "plan_epoch", "plan_bound", "vehicle_event", "nav", "soundings", "map_watermark",
            "plan_segment", "map_samples")}
        for key, payload, _, _ in read_log(log):
            try:
                if key == k["plan_epoch"]:
                    e = msg.Epoch.decode(payload)
                    self.epochs[e.step] = e
                elif key == k["plan_bound"]:
                    b = msg.Bound.decode(payload)
                    self.bounds[b.step] = b
                elif key == k["vehicle_event"]:
                    self.events.append(msg.VehicleEvent.decode(payload))
                elif key == k["nav"]:
                    n = msg.Nav.decode(payload)
                    self.track.append((n.t, n.north, n.east))
                elif key == k["soundings"]:
                    s = msg.Soundings.decode(payload)
                    if s.ping not in seen_pings:   # a batch counts once
                        seen_pings.add(s.ping)
                        self.soundings_published += len(s.depths)
                elif key == k["map_watermark"]:
                    w = msg.Watermark.decode(payload)
                    if self.watermark is None or (w.t, w.seq) >= (self.watermark.t,
                                                                self.watermark.seq):
                        self.watermark = w
                elif key == k["plan_segment"]:
                    self.segments.append(msg.Segment.decode(payload))
                elif key == k["map_samples"]:
                    smp = msg.Sample.decode(payload)
                    samples.setdefault(smp.seq, smp)
            except Exception:
                self.rejected += 1
        order = sorted(samples)
        self.snapshot = msg.Snapshot(
            points=np.array([[samples[q].north, samples[q].east] for q in order]).reshape(-1, 2),
            depths=np.array([samples[q].depth for q in order]), seq=order[-1] if order else 0,
            times=np.array([samples[q].t for q in order]),
            seqs=np.array(order, np.int64))


def run(args: Any) -> int:
    folder = Path(args.mission)
    log = Path(args.log) if args.log else folder
    cfg_path = Path(args.config) if args.config else folder / "mission.toml"
    try:
        cfg = mcfg.load(cfg_path)
    except mcfg.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    terrain = Path(args.terrain) if args.terrain else Path(cfg["sim"]["terrain"])
    if not terrain.exists():
        print(f"error: terrain {terrain} not found (give --terrain)", file=sys.stderr)
        return 2
    f = LogFollower(log, cfg["mission"]["vehicle"])
    if not f.epochs:
        print(f"error: no planning epochs in {log}", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else folder
    out.mkdir(parents=True, exist_ok=True)
    old = folder / "summary.json"
    extra = json.loads(old.read_text()) if old.exists() else {}
    summary = build_summary(cfg, f, f.snapshot, terrain, extra.get("mission_wall_s", 0.0),
                            extra.get("exit_codes", {}))
    if "restarts" in extra:
        summary["restarts"] = extra["restarts"]
    write_outputs(out, cfg, summary, f, f.snapshot, terrain)
    print(f"report written to {out / 'report.md'} from {log}", file=sys.stderr)
    return 0
