"""Golden vectors: one canonical example of every bus message and every link frame.

`python -m proto.golden --write` regenerates `proto/golden/*.msgpack` (only when a schema
changes, with a version bump). The contract tests decode them with plain `msgpack` and with
our classes; a user's own client can test against them too.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from proto import frames as fr
from proto import messages as m
from proto.schema import Message

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"


def examples() -> dict[str, Message]:
    """name → example (bus messages as `bus.<name>`, frames as `frame.<type>`)."""
    pts = np.array([[10.0, -20.0], [11.5, -19.25]])
    seg = dict(seq=7, step=6, t=112.5, start=(30.0, 0.0), end=(60.0, 0.0), heading=0.0,
               speed=1.6, depth=2.0, valid_until=175.0, final=False, contingency=False)
    nav = dict(t=12.3, north=101.5, east=-40.25, depth=2.0, heading=1.5707963267948966,
               pitch=0.01, roll=-0.02, speed=1.6)
    dvl = dict(t=12.3, ping=123, ranges=np.array([22.5, 23.0, np.nan, 21.75]),
               valid=np.array([1, 1, 0, 1], np.uint8), janus_deg=30.0,
               azimuths_deg=(45.0, 135.0, 225.0, 315.0))
    epoch = m.Epoch(step=6, t=112.5, root=(0.0, 30.0, 0.0), planner="mcts-tr", horizon=5,
                    chosen_value=12.5, remainder_value=12.0, lawnmower_value=8.0,
                    iterations=300, plan_time_s=0.42,
                    path=np.array([[0.0, 60.0, 0.0], [1.5707963267948966, 60.0, 30.0]]),
                    segment=7, terminal=np.zeros((0, 3)), mission_steps=100)
    snd = m.Soundings(t=12.3, ping=123, points=pts, depths=np.array([19.5, 20.0]),
                      beams=np.array([0, 1], np.uint8))
    bound = m.Bound(step=6, t=131.25, realized_reward=1.25, cumulative_reward=9.5,
                    bound_to_go=40.0, certified_bound=49.5)
    # the same step with the per-step condition of docs/guarantee.md (optional fields):
    # V_6 = 12.5 (the epoch above), R_7 = 11.0, m_6 = 1.25 + 11.0 − 12.5 = −0.25 (it failed)
    bound_condition = m.Bound(step=6, t=131.25, realized_reward=1.25, cumulative_reward=9.5,
                              bound_to_go=40.0, certified_bound=49.5, chosen_value=12.5,
                              remainder_next=11.0, condition_margin=-0.25)
    model = m.MapModel(valid_from_seq=400, t=1230.5, sigma_f=3.25, length_scale=27.5,
                       sigma_n=0.75, local_radius=27.5, mean_b0=4.5, mean_b1=0.375,
                       log_likelihood=-812.25, n_fit=400)
    return {
        "bus.nav": m.Nav(**nav),
        "bus.dvl": m.Dvl(**dvl),
        # a single-beam sounder ([sensor] kind "single-beam"): one range, its axis tilted 5°
        # towards the bow
        "bus.dvl_single_beam": m.Dvl(t=12.3, ping=123, ranges=np.array([17.25]),
                                     valid=np.array([1], np.uint8), janus_deg=5.0,
                                     azimuths_deg=(0.0,)),
        "bus.soundings": snd,
        "bus.history_request": m.HistoryRequest(after=12.0),
        "bus.history": m.History(batches=[snd.encode()], complete=True),
        "bus.log_recent_request": m.LogRecentRequest(
            keys=["auv/690/nav", "auv/690/dvl"], since=12.0, last=["auv/690/soundings"]),
        "bus.log_recent": m.LogRecent(
            items=[("auv/690/nav", m.Nav(**nav).encode()), ("auv/690/dvl", m.Dvl(**dvl).encode())],
            last={"auv/690/soundings": snd.encode()}, complete=True),
        "bus.records_request": m.RecordsRequest(),
        "bus.records": m.Records(epochs=[epoch.encode()], bounds=[bound.encode()],
                                 segments=[m.Segment(**seg).encode()]),
        "bus.sample": m.Sample(seq=42, t=12.3, north=10.0, east=-20.0, depth=19.5),
        "bus.watermark": m.Watermark(t=12.3, seq=42, soundings=480),
        "bus.predict_request": m.PredictRequest(points=pts),
        "bus.predict_reply": m.PredictReply(mean=np.array([18.0, 18.5]),
                                            std=np.array([2.0, 2.5]), seq=42),
        "bus.snapshot_request": m.SnapshotRequest(after=10),
        "bus.snapshot": m.Snapshot(points=pts, depths=np.array([19.5, 20.0]), seq=42,
                                   times=np.array([12.0, 12.3]),
                                   seqs=np.array([41, 42], np.int64)),
        "bus.map_model": model,
        "bus.snapshot_models": m.Snapshot(points=pts, depths=np.array([19.5, 20.0]), seq=42,
                                          times=np.array([12.0, 12.3]),
                                          seqs=np.array([41, 42], np.int64),
                                          models=[model.encode()]),
        "bus.grid": m.Grid(t=12.3, seq=42, north=np.array([0.0, 10.0]),
                           east=np.array([0.0, 10.0, 20.0]),
                           mean=np.array([[15.0, 16.0, np.nan], [14.0, 15.5, 16.5]]),
                           std=np.array([[5.0, 4.0, np.nan], [3.0, 2.0, 1.0]])),
        "bus.isobath": m.Isobath(t=12.3, seq=42, level=15.0,
                                 lines=[np.array([[0.0, 5.0], [10.0, 7.5]])]),
        "bus.segment": m.Segment(**seg),
        "bus.epoch": epoch,
        "bus.bound": bound,
        "bus.bound_condition": bound_condition,
        "bus.bound_announced": dataclasses.replace(bound_condition, announced_bound=30.25,
                                                   announced_sd=4.5),
        "bus.epoch_fallback": dataclasses.replace(epoch, fallback_expected=40.5,
                                                  fallback_sd=6.0, fallback_bound=26.5),
        "bus.vehicle_event": m.VehicleEvent(t=131.25, kind="segment_reached", seq=7, step=6,
                                            north=60.0, east=0.0, detail=""),
        "bus.heartbeat": m.Heartbeat(service="mapping", pid=1234, wall=1.7e9, loops=10,
                                     counters={"rejected.soundings": 0}, t=12.3),
        "frame.hello": fr.Hello(role="vehicle", vehicle="690", protocol=1, last_seq=6,
                                clock="lockstep", t=112.5, boot=1234567, lseq=2241),
        "frame.heartbeat": fr.HeartbeatFrame(count=3, t=112.5),
        "frame.nav": fr.NavFrame(**nav, lseq=2245),
        "frame.dvl": fr.DvlFrame(**dvl, lseq=2246),
        "frame.segment": fr.SegmentFrame(**seg),
        "frame.segment_ack": fr.SegmentAck(seq=7, t=112.5, lseq=2247),
        "frame.segment_reached": fr.SegmentReached(seq=7, t=131.25, north=60.0, east=0.0,
                                                   lseq=2620),
        "frame.hold": fr.Hold(t=140.0, phase="hold", reason="gateway silent", lseq=2790),
        "frame.error": fr.Error(code="segment_rejected", message="segment leaves the area",
                                seq=8, t=140.0, lseq=2791),
        "frame.data_ack": fr.DataAck(lseq=2246, boot=1234567, t=112.5),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m proto.golden", description=__doc__)
    p.add_argument("--write", action="store_true", help="rewrite proto/golden/*.msgpack")
    args = p.parse_args(argv)
    ex = examples()
    if not args.write:
        for name, msg in ex.items():
            print(f"{name}: {len(msg.encode())} bytes")
        return 0
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, msg in ex.items():
        data = fr.encode_frame(msg) if name.startswith("frame.") else msg.encode()
        (GOLDEN_DIR / f"{name}.msgpack").write_bytes(data)
    print(f"wrote {len(ex)} vectors to {GOLDEN_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
