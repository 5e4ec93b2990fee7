"""kill -9 the logger after it has recorded for a while: at least 99 % of the messages it
received up to one second before the kill are readable from its file."""

from __future__ import annotations

import signal
import time

import msgpack

from proto import keys
from services.logger.core.recorder import read_log


def test_killed_logger_leaves_a_readable_file(stack_factory, tmp_path):
    st = stack_factory()
    out = tmp_path / "log"
    st.start("logger", extra=["--out", str(out)])
    pub = st.session.declare_publisher(keys.nav(st.vehicle))
    deadline = time.monotonic() + 20
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    sent = []
    t_end = time.monotonic() + 4.0
    i = 0
    while time.monotonic() < t_end:
        pub.put(msgpack.packb({"v": 1, "t": i * 0.01, "north": 0.0, "east": 0.0, "depth": 2.0,
                               "heading": 0.0, "pitch": 0.0, "roll": 0.0, "speed": 1.6,
                               "i": i}))
        sent.append((time.monotonic(), i))
        i += 1
        time.sleep(0.002)
    st.ps.kill("logger", signal.SIGKILL)
    killed = time.monotonic()
    st.ps.procs["logger"].popen.wait(timeout=5)
    got = {msgpack.unpackb(p)["i"] for k, p, _, _ in read_log(out) if k == keys.nav(st.vehicle)}
    due = [n for ts, n in sent if ts <= killed - 1.0]
    assert len(due) > 500
    recovered = sum(1 for n in due if n in got) / len(due)
    assert recovered >= 0.99, f"only {recovered:.3%} of {len(due)} messages readable"
