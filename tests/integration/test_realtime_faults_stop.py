"""The SIGSTOP half of the real-time fault matrix (test_realtime_faults.py says what is
checked): each service and the router frozen STOP_S (3 s: past the 2 s zenoh lease, 30 s of
vehicle time at x10, under the 60 s hold timeout) after epoch 3, then SIGCONT."""

from __future__ import annotations

import pytest

from .test_realtime_faults import SERVICES, process_fault

# the long acceptance cases: `make test-long` (CI runs it after `make test`)
pytestmark = [pytest.mark.integration, pytest.mark.long]


@pytest.mark.parametrize("service", SERVICES)
def test_sigstop_on_a_realtime_clock(tmp_path, service):
    process_fault(tmp_path, service, "stop")
