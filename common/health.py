"""Container healthcheck: is this service's work loop still coming round, and advancing?

Every service's work loop rewrites the file named by ISOBATH_HEALTH_FILE with each
heartbeat (every 0.5 s, common/bus.py): `SERVICE PID WALL LOOPS`, then `degraded: WHY`
while the service says its work is not advancing (docs/design.md §6: input rejected
persistently, no soundings while the vehicle moves). This command exits 0 when the file is
younger than `--max-age` seconds and not degraded, 1 otherwise (missing, stale: the loop is
stalled or the process is frozen; degraded: the line says why), which is what docker's
HEALTHCHECK wants. It opens no zenoh session, so it is cheap enough to run every few
seconds on the planner board.

    python -m common.health [--file F] [--max-age 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

#: the file the work loop touches with each heartbeat (common/bus.py imports it from here:
#: this module must stay light, docker runs it every few seconds under a 4 s timeout)
HEALTH_FILE_ENV = "ISOBATH_HEALTH_FILE"
DEGRADED = "degraded:"


def line(service: str, pid: int, wall: float, loops: int, degraded: str | None) -> str:
    """The health file's one line (`degraded`: why the work is not advancing, or None)."""
    why = f" {DEGRADED} {' '.join(degraded.split())}" if degraded else ""
    return f"{service} {pid} {wall:.3f} {loops}{why}\n"


def check(path: str, max_age: float) -> tuple[bool, str]:
    try:
        st = os.stat(path)
    except OSError as e:
        return False, f"unhealthy: no health file {path} ({e.strerror})"
    age = time.time() - st.st_mtime
    if age > max_age:
        return False, f"unhealthy: work loop last seen {age:.1f} s ago (> {max_age:.0f} s)"
    try:
        with open(path) as f:
            what = f.read().strip()
    except OSError:
        what = ""
    head, _, why = what.partition(DEGRADED)
    if why:
        return False, f"degraded: {head.split(' ')[0]}: {why.strip()} ({age:.1f} s ago)"
    return True, f"healthy: {what} ({age:.1f} s ago)"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m common.health", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--file", default=os.environ.get(HEALTH_FILE_ENV),
                   help=f"the health file (default env {HEALTH_FILE_ENV})")
    p.add_argument("--max-age", type=float, default=10.0,
                   help="seconds since the work loop's last heartbeat (default 10)")
    a = p.parse_args(argv)
    if not a.file:
        print(f"unhealthy: no --file and {HEALTH_FILE_ENV} unset", file=sys.stderr)
        return 1
    ok, text = check(a.file, a.max_age)
    print(text)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
