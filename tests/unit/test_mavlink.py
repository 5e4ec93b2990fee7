"""The gateway's MAVLink core (services/gateway/core/mavlink.py), fed MAVLink bytes as a
vehicle would send them: nav and pings as the TCP link's bus messages, beam orientations
against a closed-form quaternion, order and duplicates, the vehicle clock across reboots,
the mission upload state machine, link loss, and bad input (CRC errors, garbage, wrong
system id, 1,000,000 fuzzed frames) counted and dropped with bounded memory."""

from __future__ import annotations

import math
import random
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from domain.area import Area
from proto import messages as msg
from services.gateway.core import mavlink as core

AREA = Area([(-500.0, -500.0), (-500.0, 500.0), (500.0, 500.0), (500.0, -500.0)])


class Tally:
    def __init__(self) -> None:
        self.c: Counter[str] = Counter()

    def count(self, key: str, n: int = 1) -> int:
        self.c[key] += n
        return self.c[key]

    def reject(self, key: str, what: str, why: object = "", n: int = 1) -> int:
        return self.count(key, n)


class Vehicle:
    """A MAVLink vehicle's bytes (pymavlink's encoder, system `system`)."""

    def __init__(self, system: int = 1) -> None:
        self.mav = mav.MAVLink(None, srcSystem=system, srcComponent=1)

    def __call__(self, m) -> bytes:
        data = bytes(m.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data


def quat(janus_deg: float, az_deg: float) -> list[float]:
    """[w, x, y, z] = q_z(az) q_y(janus - 90°), written out (an independent formula)."""
    a, b = math.radians(az_deg) / 2, math.radians(janus_deg - 90.0) / 2
    return [math.cos(a) * math.cos(b), -math.sin(a) * math.sin(b),
            math.cos(a) * math.sin(b), math.sin(a) * math.cos(b)]


def heartbeat(armed: bool = True):
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, 3, mav.MAV_STATE_ACTIVE, 3)


def tick_msgs(ms: int, n: float = 10.0, e: float = 20.0, ranges=(30.0, 31.0, 32.0, 33.0)):
    out = [mav.MAVLink_attitude_message(ms, 0.01, -0.02, 0.5, 0, 0, 0),
           mav.MAVLink_local_position_ned_message(ms, n, e, 2.0, 1.2, 0.9, 0.0)]
    for i, r in enumerate(ranges):
        good = r is not None
        out.append(mav.MAVLink_distance_sensor_message(
            ms, 10, 8000, round(r * 100) if good else 65535, 0, i, 100, 255, 0, 0,
            quat(30.0, 45.0 + 90 * i), 100 if good else 1))
    return out


class Rig:
    def __init__(self, clock: str = "lockstep") -> None:
        self.tally, self.pub, self.out = Tally(), [], []
        self.rx = mav.MAVLink(None)
        self.s = core.MavlinkSession("690", AREA, clock, "udpin:test", self.out.append,
                                     self.pub.append, self.tally)
        self.v = Vehicle()
        self.now = 100.0

    def feed(self, *ms, vehicle: Vehicle | None = None) -> None:
        for m in ms:
            self.s.on_bytes((vehicle or self.v)(m), self.now)

    def sent(self) -> list:
        got = [m for b in self.out for m in (self.rx.parse_buffer(b) or [])]
        self.out.clear()
        return got

    def of(self, cls):
        return [m for m in self.pub if isinstance(m, cls)]

    def events(self, kind: str):
        return [m for m in self.of(msg.VehicleEvent) if m.kind == kind]


def test_nav_and_ping_are_the_tcp_links_messages():
    r = Rig()
    r.feed(heartbeat(), *tick_msgs(1500))
    r.feed(*tick_msgs(1600, ranges=(30.0, None, 32.0, 33.0)))
    assert [e.kind for e in r.of(msg.VehicleEvent)] == ["link_up"]
    navs, dvls = r.of(msg.Nav), r.of(msg.Dvl)
    assert [n.t for n in navs] == [1.5, 1.6]
    n = navs[0]
    assert (n.north, n.east, n.depth) == (10.0, 20.0, 2.0)
    assert n.heading == pytest.approx(0.5, abs=1e-7)
    assert n.pitch == pytest.approx(-0.02, abs=1e-7) and n.roll == pytest.approx(0.01, 1e-6)
    assert n.speed == pytest.approx(math.hypot(1.2, 0.9), abs=1e-6)
    # the first ping is whole when the next time's first beam arrives; later ones at once
    assert [d.ping for d in dvls] == [0, 1] and [d.t for d in dvls] == [1.5, 1.6]
    assert dvls[0].ranges.tolist() == [30.0, 31.0, 32.0, 33.0]
    assert dvls[1].valid.tolist() == [1, 0, 1, 1] and np.isnan(dvls[1].ranges[1])
    assert dvls[0].janus_deg == pytest.approx(30.0, abs=1e-5)
    assert dvls[0].azimuths_deg == pytest.approx((45.0, 135.0, -135.0, -45.0), abs=1e-5)
    # bus messages round-trip their own schema (what navigation decodes)
    for m in navs + dvls:
        assert type(m).decode(m.encode()).t == m.t


def test_beam_angles_of_any_orientation():
    rng = np.random.default_rng(3)
    for janus, az in zip(rng.uniform(0.5, 80, 50), rng.uniform(-179, 179, 50), strict=True):
        got = core.beam_angles(quat(janus, az))
        assert got == pytest.approx((janus, az), abs=1e-9)
    assert core.FIXED_BEAMS[mav.MAV_SENSOR_ROTATION_PITCH_270] == (0.0, 0.0)


def test_order_duplicates_and_wrong_system_are_dropped():
    r = Rig()
    r.feed(heartbeat(), *tick_msgs(1000), *tick_msgs(1100), *tick_msgs(1200))
    r.feed(*tick_msgs(1100))                      # late (out of order)
    r.feed(*tick_msgs(1200))                      # a duplicate
    r.feed(*tick_msgs(1300), vehicle=Vehicle(7))  # another system
    assert [n.t for n in r.of(msg.Nav)] == [1.0, 1.1, 1.2]
    assert [d.t for d in r.of(msg.Dvl)] == [1.0, 1.1, 1.2]
    r.feed(*tick_msgs(1300))
    assert [d.ping for d in r.of(msg.Dvl)] == [0, 1, 2, 3]
    assert r.tally.c["mavlink.wrong_system"] == 6
    assert r.tally.c["mavlink.stale.attitude"] == 2 and r.tally.c["mavlink.stale.position"] == 2
    assert r.tally.c["mavlink.stale.dvl"] == 8


def test_vehicle_clock_across_reboots():
    c = core.VehicleClock()
    assert c.time(5000) == 5.0 and c.time(4900) == 4.9     # small steps back: order's job
    c.system_time(1_700_000_010_000_000, 10_000)            # UTC 1.7e9 + 10 s at boot 10 s
    assert c.time(20_000) == 20.0
    assert c.time(100) is None and c.reboots == 1           # rebooted: wait for SYSTEM_TIME
    c.system_time(1_700_000_030_000_000, 200)               # 30 s of UTC since the first boot
    assert c.time(300) == 30.1
    assert c.time(9000) == pytest.approx(38.8)
    c.system_time(1_700_000_050_000_000, 100)               # rebooted again, SYSTEM_TIME first
    assert c.reboots == 2 and c.time(200) == 50.1
    d = core.VehicleClock()                                 # a vehicle without SYSTEM_TIME
    d.time(8000)
    assert d.time(500) == pytest.approx(8.0) and d.time(1500) == pytest.approx(9.0)


def segment(seq: int = 1, step: int = 0, valid_until: float = 1e4, final: bool = False):
    return msg.Segment(seq=seq, step=step, t=1.0, start=(10.0, 20.0), end=(40.0, 20.0),
                       heading=0.0, speed=1.6, depth=2.0, valid_until=valid_until,
                       final=final, contingency=False)


def upload(r: Rig) -> list:
    """Answer the gateway's MISSION_COUNT as an autopilot does; the items it sent."""
    count = [m for m in r.sent() if m.get_type() == "MISSION_COUNT"]
    assert len(count) == 1 and count[0].count == core.ITEMS_PER_SEGMENT
    items = []
    for i in range(count[0].count):
        r.feed(mav.MAVLink_mission_request_int_message(255, 191, i, 0))
        items += [m for m in r.sent() if m.get_type() == "MISSION_ITEM_INT"]
    r.feed(mav.MAVLink_mission_ack_message(255, 191, mav.MAV_MISSION_ACCEPTED, 0))
    return items


def test_mission_upload_ack_and_reached_once():
    r = Rig()
    r.feed(heartbeat(), *tick_msgs(1000))
    r.s.link.on_segment(segment(final=True))
    r.s.tick(r.now)
    items = upload(r)
    assert [i.seq for i in items] == [0, 1, 2]
    a, sp, b = items
    assert (a.x, a.y, b.x, b.y) == (100_000, 200_000, 400_000, 200_000)      # m × 1e4
    assert a.frame == b.frame == mav.MAV_FRAME_LOCAL_NED and b.z == 2.0
    assert sp.command == mav.MAV_CMD_DO_CHANGE_SPEED and sp.param2 == pytest.approx(1.6)
    assert [m.get_type() for m in r.sent()] == ["COMMAND_LONG"]   # MAV_CMD_MISSION_START
    acc = r.events("segment_accepted")
    assert [(e.seq, e.step) for e in acc] == [(1, 0)]
    r.feed(mav.MAVLink_mission_ack_message(255, 191, 0, 0))            # a repeated ack
    r.feed(mav.MAVLink_mission_item_reached_message(0))                # the start waypoint
    r.feed(mav.MAVLink_mission_item_reached_message(2))
    r.feed(mav.MAVLink_mission_item_reached_message(2))                # a repeat
    assert [(e.seq, e.step) for e in r.events("segment_reached")] == [(1, 0)]
    assert len(r.events("mission_complete")) == 1 and len(r.events("segment_accepted")) == 1
    r.s.link.on_segment(segment())                                     # the planner re-sends
    r.s.tick(r.now)
    assert not [m for m in r.sent() if m.get_type() == "MISSION_COUNT"]


def test_upload_waits_for_the_vehicle_then_retries_and_never_goes_stale():
    r = Rig()
    r.feed(heartbeat(), *tick_msgs(1000))
    r.s.link.on_segment(segment(1, 0))
    r.s.tick(r.now)
    upload(r)
    r.s.link.on_segment(segment(2, 1, valid_until=50.0))
    r.s.tick(r.now)
    assert not [m for m in r.sent() if m.get_type() == "MISSION_COUNT"]   # still driving 1
    r.feed(mav.MAVLink_mission_item_reached_message(2))
    assert [m.count for m in r.sent() if m.get_type() == "MISSION_COUNT"] == [3]
    r.now += core.UPLOAD_RETRY_S + 0.01
    r.feed(heartbeat())
    r.s.tick(r.now)
    assert [m.get_type() for m in r.sent()].count("MISSION_COUNT") == 1    # retried
    assert r.tally.c["mavlink.upload_retries"] == 1
    r.feed(*tick_msgs(60_000))                  # vehicle time 60 s: segment 2 went stale
    r.now += core.UPLOAD_RETRY_S + 0.01
    r.s.tick(r.now)
    assert not [m for m in r.sent() if m.get_type() == "MISSION_COUNT"]
    rej = r.events("segment_rejected")
    assert [(e.seq, e.step) for e in rej] == [(2, 1)] and "stale" in rej[0].detail


def test_link_loss_and_return():
    r = Rig()
    r.feed(heartbeat(), *tick_msgs(1000))
    r.s.link.on_segment(segment(1, 0))
    r.s.tick(r.now)
    r.sent()                                    # MISSION_COUNT, unanswered: the link dies
    r.now += 3.5
    r.s.tick(r.now)
    assert [e.kind for e in r.of(msg.VehicleEvent)] == ["link_up", "link_down"]
    r.sent()
    r.now += 10.0
    r.s.tick(r.now)
    assert [m.get_type() for m in r.sent()] == ["HEARTBEAT"]    # still heard by the vehicle
    r.feed(*tick_msgs(1100))                    # back: its first data is not lost
    r.s.tick(r.now)
    assert [e.kind for e in r.of(msg.VehicleEvent)][-1] == "link_up"
    assert [n.t for n in r.of(msg.Nav)] == [1.0, 1.1]
    upload(r)                                   # the upload starts again, exactly once
    assert [(e.seq, e.kind) for e in r.events("segment_accepted")] == [(1, "segment_accepted")]


def test_bad_nav_values_are_refused():
    r = Rig()
    r.feed(heartbeat(), mav.MAVLink_attitude_message(1000, 0, 0, float("nan"), 0, 0, 0),
           mav.MAVLink_local_position_ned_message(1000, 1, 2, 3, 0, 0, 0))
    assert not r.of(msg.Nav) and r.tally.c["rejected.nav"] == 1


def frames(n: int, seed: int) -> list[bytes]:
    v, rng = Vehicle(), random.Random(seed)
    return [v(m) for k in range(n) for m in tick_msgs(1000 + 100 * k, rng.uniform(-400, 400))]


def test_crc_errors_and_garbage_are_counted_and_dropped():
    r = Rig()
    r.feed(heartbeat())
    good = frames(3, 1)
    bad = bytearray(good[0])
    bad[-1] ^= 0xFF                              # the CRC
    r.s.on_bytes(bytes(bad), r.now)
    r.s.on_bytes(bytes(random.Random(2).randbytes(500)), r.now)
    for f in good:
        r.s.on_bytes(f, r.now)
    assert r.tally.c["mavlink.bad_crc"] >= 1 and r.tally.c["mavlink.garbage"] >= 1
    assert [n.t for n in r.of(msg.Nav)] == [1.0, 1.1, 1.2]   # the valid frames after it


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def test_a_million_fuzzed_frames():
    """The core's parser fed 1,000,000 datagrams: valid frames with random bit flips,
    truncations, or random bytes. No exception; every bad one counted and dropped; memory
    bounded (at most one partial frame held, no growth of the process)."""
    tally = Tally()
    dec = core.Decoder(tally)
    base = frames(50, 4)
    rng = random.Random(5)
    good = held = 0
    rss0 = None
    for n in range(1_000_000):
        b = bytearray(base[rng.randrange(len(base))])
        k = rng.randrange(4)
        if k == 0:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif k == 1:
            del b[rng.randrange(1, len(b)):]
        elif k == 2:
            b = bytearray(rng.randbytes(rng.randrange(1, 60)))
        good += len(dec.feed(bytes(b)))
        held = max(held, len(dec.mav.buf) - dec.mav.buf_index)
        if n == 50_000:
            rss0 = rss_bytes()
    c = tally.c
    dropped = c["mavlink.bad_crc"] + c["mavlink.garbage"] + c["mavlink.bad_frame"] + c[
        "mavlink.unknown"]
    assert good > 100_000 and dropped > 500_000, (good, c)   # a cut frame takes the next
    assert held <= 280, held                                  # one MAVLink 2 frame at most
    assert len(c) <= 4, c                                     # counters do not grow either
    assert rss_bytes() - rss0 < 16 << 20, (rss_bytes(), rss0)


def test_global_position_with_a_mission_origin():
    """With [mission] origin, GLOBAL_POSITION_INT is the position (LOCAL_POSITION_NED is
    ignored): a point 100 m north and 50 m east of the origin by pyproj's geodesic."""
    from pyproj import Geod

    from domain.geodesy import LocalFrame
    lat0, lon0 = 37.2, -80.4
    frame = LocalFrame(lat0, lon0)
    r = Rig()
    r.s.local = lambda la, lo: tuple(float(v) for v in frame.to_local(la, lo))
    g = Geod(ellps="WGS84")
    lon1, lat1, _ = g.fwd(lon0, lat0, 0.0, 100.0)
    lon2, lat2, _ = g.fwd(lon1, lat1, 90.0, 50.0)
    r.feed(heartbeat(), mav.MAVLink_attitude_message(1000, 0, 0, 0.3, 0, 0, 0),
           mav.MAVLink_local_position_ned_message(1000, 9, 9, 9, 0, 0, 0),
           mav.MAVLink_global_position_int_message(
               1000, round(lat2 * 1e7), round(lon2 * 1e7), 0, -2500, 120, 90, 0, 0))
    (n,) = r.of(msg.Nav)
    assert (n.north, n.east) == pytest.approx((100.0, 50.0), abs=0.05)   # degE7: ~1 cm
    assert n.depth == 2.5 and n.speed == pytest.approx(1.5)


@pytest.mark.parametrize("key,value,text", [
    ("link", "serial", "[vehicle] link: 'serial' is not one of ['tcp', 'mavlink']"),
    ("mavlink_system", 0, "[vehicle] mavlink_system: must be >= 1, got 0"),
    ("mavlink", 14550, "[vehicle] mavlink:")])
def test_bad_vehicle_link_keys_are_one_line_errors(key, value, text):
    from domain import config as mcfg
    from isobath.procs import REPO
    with pytest.raises(mcfg.ConfigError) as e:
        mcfg.load(REPO / "configs" / "claytor.toml", {"vehicle": {key: value}})
    assert str(e.value).startswith(text) and "\n" not in str(e.value)
