"""A service whose work loop hangs exits (EXIT_HUNG) so its supervisor restarts it, and its
health file (what the container healthcheck reads) goes stale while the loop is frozen."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time

from common import health
from common.bus import EXIT_HUNG
from isobath.procs import READY_S

from .conftest import REPO

# a real service process (common.bus.serve: zenoh session, runtime, heartbeat) whose node
# hangs in its handler once told to, by a file appearing
SERVICE = textwrap.dedent("""
    import os, sys, time
    from common import bus
    class Node:
        counters = {}
        def start(self, rt): pass
        def tick(self):
            if os.path.exists(sys.argv[1]):
                time.sleep(3600)          # a handler that never returns
        def close(self): pass
    p = bus.parser("hang", "test", "")
    bus.add_common_args(p, config_required=False)
    args = p.parse_args(["--listen", "tcp/127.0.0.1:0"])
    raise SystemExit(bus.serve("hang", args, lambda cfg: Node()))
""")


def start(tmp_path, watchdog: str) -> tuple[subprocess.Popen[str], str, str]:
    trigger, hfile = str(tmp_path / "hang-now"), str(tmp_path / "health")
    env = dict(os.environ, ISOBATH_WATCHDOG_S=watchdog, ISOBATH_HEALTH_FILE=hfile,
               PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, "-c", SERVICE, trigger], env=env, cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + READY_S       # a loaded machine starts a process slowly
    while not health.check(hfile, 2.0)[0]:
        assert p.poll() is None, p.communicate()[0]
        assert time.monotonic() < deadline, "the service never wrote its health file"
        time.sleep(0.1)
    return p, trigger, hfile


def test_hung_loop_exits_for_a_restart(tmp_path):
    p, trigger, hfile = start(tmp_path, "2")
    try:
        time.sleep(3.0)                       # healthy and idle: the watchdog stays quiet
        assert p.poll() is None
        assert health.check(hfile, 2.0)[0]
        open(trigger, "w").close()
        t0 = time.monotonic()
        code = p.wait(timeout=60)
        out = p.communicate()[0]
        assert code == EXIT_HUNG, out
        # the 2 s watchdog, not sooner: by the test's clock, and by the service's own
        # measure of how long its loop was stuck (not how long a loaded machine took to
        # schedule the exit)
        assert time.monotonic() - t0 >= 1.5
        stuck = re.search(r"work loop stuck for ([\d.]+) s", out)
        assert stuck and 2.0 <= float(stuck.group(1)) < 2.0 + 5.0, out
        ok, why = health.check(hfile, 1.0)
        assert not ok and "last seen" in why
    finally:
        if p.poll() is None:
            p.kill()


def test_frozen_process_turns_unhealthy_and_recovers(tmp_path):
    p, _, hfile = start(tmp_path, "0")         # watchdog off: only the health file
    try:
        os.kill(p.pid, signal.SIGSTOP)
        time.sleep(2.5)
        ok, why = health.check(hfile, 2.0)
        assert not ok, why
        os.kill(p.pid, signal.SIGCONT)
        deadline = time.monotonic() + 30
        while not health.check(hfile, 2.0)[0]:
            assert time.monotonic() < deadline, "healthy again after SIGCONT"
            time.sleep(0.1)
        assert p.poll() is None
        assert health.main(["--file", hfile, "--max-age", "2"]) == 0
        assert health.main(["--file", str(tmp_path / "none"), "--max-age", "2"]) == 1
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10) == 0
