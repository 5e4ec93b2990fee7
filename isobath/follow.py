"""`isobath follow`: watch a running deployment (docker compose on the board, or services
started by hand) from any machine that reaches its router: which services are up, a
progress line per step, and exit 0 when the mission's last step has been executed, saying
what holds of the lower bound from the epoch and bound records (docs/guarantee.md).

It only listens (plus the planner's `auv/V/plan/records` query, or the logger's recent past
when the planner is gone, to fill what it missed when it joined late), so it can run next
to a mission at any time. The mission's length is the one its planner runs (the epochs'
`mission_steps`), whatever the local mission file says. Exit 1 with the reason when the
planner has been gone for `--lost-timeout` s before the mission completed. A service that
reports itself degraded (its input rejected persistently, or its work not advancing:
docs/design.md §6), and each clock event (a stamp dropped, a clock re-synced), is printed
when its vehicle event arrives, and the degraded ones again at the end. The mission's
summary comes afterwards from the log: `isobath report DATA_DIR --config MISSION.toml`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.queries import query_recent
from domain import config as mcfg
from isobath import procs
from isobath.mission import DEFAULT_CONFIG, Follower
from isobath.summary import guarantee, guarantee_text, health
from proto import keys

SERVICES = ("router", "logger", "mapping", "navigation", "gateway", "planner")


def session_config(args: Any) -> tuple[mcfg.MissionConfig, list[str], zenoh.Config]:
    """The local mission file, the router endpoints and the zenoh config of `args`."""
    cfg = mcfg.load(args.config or os.environ.get("ISOBATH_CONFIG") or DEFAULT_CONFIG)
    if args.vehicle:
        cfg = cfg.replace(mission={"vehicle": args.vehicle})    # validated like the file
    connect = [e for c in (args.connect or [os.environ.get("ISOBATH_CONNECT")
                                            or "tcp/127.0.0.1:7447"]) for e in c.split(",")]
    if args.identity:   # a TLS client of the router with that role's certificate (docs/security.md)
        from common import security
        conf = security.client_config(connect, args.identity, args.pki or security.DEFAULT_PKI)
    else:
        conf = procs.client_config(connect, args.zenoh_config)
    return cfg, connect, conf


def mission_steps(f: Follower, fallback: int) -> int:
    """The mission's length as its planner runs it (the epochs' `mission_steps`); `fallback`
    until an epoch says (or for epochs older than that field)."""
    return max((e.mission_steps for e in f.epochs.values()), default=0) or fallback


def from_logger(session: zenoh.Session, f: Follower) -> None:
    """Fill epochs and bounds from the logger's recent past (the planner is gone)."""
    v = f.vehicle
    try:
        rec = query_recent(session, v, [keys.plan_epoch(v), keys.plan_bound(v)])
    except Exception as ex:
        print(f"\nwarning: logger recent query failed: {ex}", file=sys.stderr)
        return
    for key, payload in rec.items if rec is not None else []:
        f.handle(key, payload)


def watch(session: zenoh.Session, f: Follower, fallback: int, args: Any, t0: float,
          turn: Callable[[], None] | None = None) -> int:
    """The loop of `follow` and `view` until the mission completes: services up, progress,
    `turn()` after each poll. Returns the exit code (0 complete, 1 timeout or planner lost)."""
    live = procs.Liveliness(session, f.vehicle)
    up: set[str] | None = None
    seen: set[str] = set()
    lost_at: float | None = None
    told = 0         # vehicle events looked at for degraded / clock ones
    try:
        f.reconcile(session)     # joined late: what the planner published before this session
        while len(f.bounds) < (steps := mission_steps(f, fallback)):
            f.poll(session)
            if turn is not None:
                turn()
            for e in f.events[told:]:
                if e.kind in ("degraded", "clock"):
                    print(f"\n{e.kind}: {e.detail} (vehicle t {e.t:.1f} s)", file=sys.stderr)
            told = len(f.events)
            alive = {s for s in SERVICES if live.alive(s)}
            if alive != up:
                gone, came = sorted((up or set()) - alive), sorted(alive - (up or set()))
                print(("\n" if sys.stderr.isatty() and f.last_line else "")
                      + f"services up: {', '.join(sorted(alive)) or 'none'}"
                      + (f" (lost {', '.join(gone)})" if gone else "")
                      + (f" (new {', '.join(came)})" if up and came else ""),
                      file=sys.stderr)
                up = alive
            seen |= alive
            now = time.monotonic()
            lost_at = (lost_at or now) if "planner" in seen - alive else None
            if lost_at is not None and now - lost_at > args.lost_timeout:
                from_logger(session, f)
                if len(f.bounds) >= mission_steps(f, fallback):
                    continue
                print(f"\nerror: the mission's services vanished before it completed: the "
                      f"planner has been gone for {args.lost_timeout:.0f} s "
                      f"({len(f.bounds)}/{steps} steps; services up: "
                      f"{', '.join(sorted(alive)) or 'none'})", file=sys.stderr)
                return 1
            f.show(steps, t0, args.interval)
            if args.timeout and now - t0 > args.timeout:
                print(f"\nerror: mission not complete after {args.timeout:.0f} s "
                      f"({len(f.bounds)}/{steps} steps)", file=sys.stderr)
                return 1
        f.drain(0.2)
        f.show(steps, t0)
        last = f.bounds[max(f.bounds)]
        print(f"mission complete: {steps} steps, cumulative reward "
              f"{last.cumulative_reward:.3f}, certified bound {last.certified_bound:.3f}",
              file=sys.stderr)
        g = guarantee(list(f.epochs.values()), list(f.bounds.values()), steps)
        print("\n".join(guarantee_text(g)).replace("**", ""), file=sys.stderr)
        h = health(f.events)
        for d in h["degraded"]:
            print(f"degraded: {d}", file=sys.stderr)
        if h["clock_events"]:
            print(f"clock events: {len(h['clock_events'])}", file=sys.stderr)
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    finally:
        live.undeclare()


def run(args: Any) -> int:
    cfg, connect, conf = session_config(args)
    fallback = args.steps or cfg.mission.steps
    vehicle = cfg.mission.vehicle
    t0 = time.monotonic()
    with zenoh.open(conf) as session:
        f = Follower(session, vehicle)
        print(f"isobath follow: vehicle {vehicle}, via {','.join(connect)} (the mission's "
              f"length from its planner; {fallback} steps until it says)", file=sys.stderr)
        try:
            return watch(session, f, fallback, args, t0)
        finally:
            f.close()


def add_parser(sub: Any, name: str = "follow", **kw: Any) -> Any:
    """The `follow` subcommand (or another with the same flags, e.g. `view`)."""
    fo = sub.add_parser(name, **(kw or dict(
        help="watch a running deployment (e.g. docker compose): services up, progress; exit "
        "0 when the mission is complete", description=__doc__)))
    fo.add_argument("--config", help="the deployment's mission file (default env "
                    "ISOBATH_CONFIG, else configs/claytor.toml)")
    fo.add_argument("--connect", action="append", help="the router's endpoint (repeatable; "
                    "default env ISOBATH_CONNECT, else tcp/127.0.0.1:7447)")
    fo.add_argument("--zenoh-config", default=os.environ.get("ISOBATH_ZENOH_CONFIG") or None,
                    help="a zenoh JSON5 file applied first (credentials: docs/security.md)")
    fo.add_argument("--identity", default=os.environ.get("ISOBATH_ZENOH_IDENTITY") or None,
                    help="on a secured bus: the role whose certificate to present, e.g. "
                    "shore (default env ISOBATH_ZENOH_IDENTITY)")
    fo.add_argument("--pki", default=os.environ.get("ISOBATH_ZENOH_PKI") or None,
                    help="folder with ca.pem and ROLE.pem/.key (default env "
                    "ISOBATH_ZENOH_PKI, else /etc/isobath/pki)")
    fo.add_argument("--vehicle", help="override [mission] vehicle")
    fo.add_argument("--steps", type=int, help="the mission's length until its planner's "
                    "epochs say (default [mission] steps)")
    fo.add_argument("--timeout", type=float, default=0.0,
                    help="give up (exit 1) after this many wall seconds (default: never)")
    fo.add_argument("--interval", type=float, default=10.0,
                    help="seconds between progress lines when not on a terminal")
    fo.add_argument("--lost-timeout", type=float, default=15.0, metavar="S",
                    help="exit 1 when the planner has been gone this many wall seconds "
                    "before the mission completed (default 15)")
    return fo
