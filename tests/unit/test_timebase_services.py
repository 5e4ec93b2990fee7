"""The time windows and degraded states of navigation's stream, mapping's sequencer and the
healthcheck (docs/design.md §4.1, §6), pure: stamps an hour ahead, clocks that move, a DVL
that stops, the health file's degraded line."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common import health
from proto import messages as msg
from services.mapping.core import BatchSequencer
from services.navigation.core import Duplicate
from services.navigation.core.stream import NO_SOUNDINGS_S
from tests.unit.test_mapping_sequencer import batch, pings
from tests.unit.test_navigation_stream import batches, dvl, nav, stream

REPO = Path(__file__).resolve().parents[2]


def drive(s, t0: float, n: int, ping0: int, with_dvl: bool = True) -> list[msg.Soundings]:
    out = []
    for k in range(n):
        t = round(t0 + 0.1 * k, 6)
        out += batches(s.offer(nav(t, north=t), 0.0))
        if with_dvl:
            out += batches(s.offer(dvl(t, ping0 + k, r=20.0 + 0.3 * (k % 7)), 0.0))
    return out


def test_one_nav_and_one_ping_an_hour_ahead_are_dropped_and_noted_not_blinding() -> None:
    s = stream(history=1000)
    before = drive(s, 10.0, 50, 0)
    assert batches(s.offer(nav(3614.95), 0.0)) == []            # held
    assert batches(s.offer(dvl(3614.95, 50), 0.0)) == []        # held (its ping: the next)
    after = drive(s, 15.0, 50, 50)
    assert [b.ping for b in before + after] == list(range(100))  # nothing real lost
    assert all(len(b.depths) == 4 for b in after)
    assert sorted(n.key for n in s.notices) == ["clock.dvl_outliers", "clock.nav_outliers"]
    assert all("outlier" in n.why for n in s.notices)
    assert s.degraded(0.0) is None


def test_a_vehicle_clock_that_moved_is_followed_after_three_messages() -> None:
    for jump in (3600.0, -600.0):
        s = stream(history=1000)
        drive(s, 1000.0, 50, 0)
        after = drive(s, 1005.0 + jump, 50, 50)
        assert [b.ping for b in after] == list(range(50, 100))   # held ones released
        # forward, the pings follow the nav's new time (their reference); none is dropped
        assert {n.key for n in s.notices} == {"clock.nav_resyncs"} | (
            set() if jump > 0 else {"clock.dvl_resyncs"})
        assert s.vehicle_time == 1005.0 + jump + 4.9


def test_replayed_messages_are_still_duplicates() -> None:
    s = stream()
    drive(s, 1.0, 30, 0)
    d = s.offer(nav(2.0), 0.0)
    assert isinstance(d, Duplicate) and d.key == "nav_duplicates"
    assert isinstance(s.offer(dvl(2.0, 10), 0.0), Duplicate)
    assert s.notices == []


def test_navigation_is_degraded_while_the_vehicle_moves_without_soundings() -> None:
    s = stream(history=1000)
    drive(s, 0.0, 50, 0)
    drive(s, 5.0, int(NO_SOUNDINGS_S * 10) - 10, 0, with_dvl=False)
    assert s.degraded(0.0) is None                     # not yet 30 s of vehicle time
    drive(s, 5.0 + NO_SOUNDINGS_S - 1.0, 30, 0, with_dvl=False)
    why = s.degraded(0.0)
    assert why is not None and "no DVL soundings for 32 s" in why and "t=4.9" in why
    drive(s, 40.0, 2, 50)                              # soundings again: not degraded
    assert s.degraded(0.0) is None


def test_empty_pings_while_moving_are_no_soundings_either() -> None:
    s = stream(history=1000)
    for k in range(400):
        t = 0.1 * k
        s.offer(nav(t), 0.0)
        s.offer(msg.Dvl(t=t, ping=k, ranges=np.full(4, 23.0), valid=np.zeros(4, np.uint8),
                        janus_deg=30.0, azimuths_deg=(45.0, 135.0, 225.0, 315.0)), 0.0)
    assert "no DVL soundings" in (s.degraded(0.0) or "")


def test_mapping_holds_a_batch_an_hour_ahead_and_a_ping_far_ahead() -> None:
    seq = BatchSequencer()
    for p in range(1, 11):
        seq.offer(batch(p, n=2), 0.0)
    assert seq.offer(batch(11, t=3611.0, n=2), 0.0).ready == []     # time an hour ahead
    assert seq.offer(batch(10**6, n=2), 0.0).ready == []            # ping far ahead
    out = seq.offer(batch(11, n=2), 0.0)
    assert pings(out) == [11] and len(out.outliers) == 1           # the ping-far one
    assert [b.ping for b, _ in seq.offer(batch(12, n=2), 0.0).outliers] == []
    # the hour-ahead one was dropped when the far ping came (they do not agree)
    assert seq.last_ping == 12 and seq.degraded(0.0) is None


def test_mapping_follows_a_batch_time_that_moved() -> None:
    seq = BatchSequencer()
    for p in range(1, 11):
        seq.offer(batch(p), 0.0)
    got = [seq.offer(batch(p, t=p - 600.0), 0.0) for p in range(11, 20)]
    assert [r.batch.ping for g in got for r in g.ready] == list(range(11, 20))
    assert [len(g.resyncs) for g in got[:3]] == [0, 0, 1]


def test_mapping_is_degraded_by_persistent_outliers() -> None:
    seq = BatchSequencer()
    seq.offer(batch(1), 0.0)
    for k in range(12):            # pings far ahead that never agree: garbage
        seq.offer(batch(10**6 * (k + 1)), float(k))
    assert "rejected persistently" in (seq.degraded(12.0) or "")


def test_health_file_line_and_check() -> None:
    assert health.line("navigation", 7, 1.5, 3, None) == "navigation 7 1.500 3\n"
    line = health.line("navigation", 7, 1.5, 3, "no DVL soundings\nfor 31 s")
    assert line == "navigation 7 1.500 3 degraded: no DVL soundings for 31 s\n"


def test_healthcheck_command_exits_1_with_the_reason_when_degraded(tmp_path: Path) -> None:
    f = tmp_path / "health"
    run = [sys.executable, "-m", "common.health", "--file", str(f)]
    f.write_text(health.line("navigation", os.getpid(), time.time(), 5, None))
    ok = subprocess.run(run, capture_output=True, text=True, cwd=REPO, timeout=30)
    assert ok.returncode == 0 and ok.stdout.startswith("healthy: navigation")
    f.write_text(health.line("navigation", os.getpid(), time.time(), 5, "no DVL soundings"))
    bad = subprocess.run(run, capture_output=True, text=True, cwd=REPO, timeout=30)
    assert bad.returncode == 1
    assert bad.stdout.startswith("degraded: navigation: no DVL soundings (")
