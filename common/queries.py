"""Blocking clients of two queryables: the logger's `auv/V/log/recent` and the planner's
`auv/V/plan/records`. The request and reply messages are in `proto.messages`
(LogRecentRequest/LogRecent, RecordsRequest/Records); this only does the zenoh get, so the
services and `isobath mission` share one client without importing each other's nodes."""

from __future__ import annotations

import math

import zenoh

from proto import keys
from proto import messages as msg


def query_recent(session: zenoh.Session, vehicle: str, want: list[str],
                 since: float = -math.inf, last: list[str] | None = None,
                 timeout: float = 2.0) -> msg.LogRecent | None:
    """The logger's recorded payloads on `want` with vehicle time t >= `since` (s) and the
    latest payload on each key of `last`; None when no logger answered. Raises ProtoError
    (a ValueError) on a malformed reply."""
    req = msg.LogRecentRequest(keys=list(want), since=since, last=list(last or ())).encode()
    for r in session.get(keys.log_recent(vehicle), payload=req, timeout=timeout):
        if r.ok is not None:
            return msg.LogRecent.decode(r.ok.payload.to_bytes())
    return None


def query_records(session: zenoh.Session, vehicle: str,
                  timeout: float = 2.0) -> msg.Records | None:
    """The planner's epochs, bounds and segments so far (encoded payloads); None when no
    planner answered. Raises ProtoError (a ValueError) on a malformed reply."""
    req = msg.RecordsRequest().encode()
    for r in session.get(keys.plan_records(vehicle), payload=req, timeout=timeout):
        if r.ok is not None:
            return msg.Records.decode(r.ok.payload.to_bytes())
    return None
