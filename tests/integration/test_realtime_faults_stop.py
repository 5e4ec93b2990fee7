"""The SIGSTOP half of the real-time fault matrix (test_realtime_faults.py says what is
checked): each service and the router frozen STOP_S (3 s: past the 2 s zenoh lease, 30 s of
vehicle time at x10, under the 60 s hold timeout) after epoch 3, then SIGCONT."""

from __future__ import annotations

import pytest

from .test_realtime_faults import SERVICES, measured_defect, process_fault

# the long acceptance cases: `make test-long` (CI runs it after `make test`)
pytestmark = [pytest.mark.integration, pytest.mark.long]


@pytest.mark.parametrize("service", [measured_defect(
    "navigation", "measured 2026-12-18: SIGSTOP of navigation 3 s at x10 lost 303 of 1,860 "
    "DVL pings (no soundings batch in the log or on the bus): navigation replays what it "
    "missed from the logger after a restart, not after a stall past its zenoh lease"),
    *[s for s in SERVICES if s != "navigation"]])
def test_sigstop_on_a_realtime_clock(tmp_path, service):
    process_fault(tmp_path, service, "stop")
