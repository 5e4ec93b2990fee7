"""The zenoh side every service shares: flags, session config, and the service runtime
(docs/design.md §2; its exit codes: §3.5). The runtime follows MOOS's split of mail from
work: zenoh callbacks only enqueue into one inbox; one loop thread owns the node, dispatches
the inbox, runs the node's periodic `tick` and publishes the heartbeat.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from common import health
from common.health import HEALTH_FILE_ENV  # the file each heartbeat touches; unset = none
from domain import config as mission_config
from proto import keys
from proto.messages import Heartbeat, VehicleEvent
from proto.schema import Message, ProtoError

log = logging.getLogger("isobath")
M = TypeVar("M", bound=Message)

HEARTBEAT_PERIOD_S = 0.5
MAX_CALLBACK_ERRORS = 100
INBOX_SIZE = 200_000
#: a work loop that has not come round for this many seconds is hung: the service exits
#: (EXIT_HUNG) so its supervisor (docker's restart policy, `isobath mission`) restarts it;
#: 0 turns the watchdog off
WATCHDOG_ENV = "ISOBATH_WATCHDOG_S"
WATCHDOG_DEFAULT_S = 60.0
EXIT_HUNG = 70


def add_common_args(p: argparse.ArgumentParser, *, config_required: bool = True) -> None:
    """The one flag set every isobath process shares (zenoh's examples' set, plus the
    mission file). Environment defaults (ISOBATH_*) serve docker compose."""
    env = os.environ.get
    g = p.add_argument_group("mission and zenoh")
    g.add_argument("--config", default=env("ISOBATH_CONFIG"), required=config_required
                   and not env("ISOBATH_CONFIG"), help="mission file (TOML, docs/design.md §3.5)")
    g.add_argument("--mode", choices=("peer", "client", "router"),
                   default=env("ISOBATH_MODE", "peer"), help="zenoh mode (default peer)")
    g.add_argument("--connect", action="append", default=None,
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "env ISOBATH_CONNECT, comma-separated)")
    g.add_argument("--listen", action="append", default=None,
                   help="zenoh endpoint to listen on (repeatable; env ISOBATH_LISTEN)")
    g.add_argument("--zenoh-config", default=env("ISOBATH_ZENOH_CONFIG"),
                   help="a zenoh JSON5 config file applied first (e.g. ACL, TLS)")
    g.add_argument("--multicast-scouting", action="store_true",
                   default=env("ISOBATH_MULTICAST_SCOUTING") == "1",
                   help="enable zenoh multicast scouting (off by default)")
    g.add_argument("--log-level", default=env("ISOBATH_LOG_LEVEL", "INFO"))


def _endpoints(vals: list[str] | None, env_name: str) -> list[str]:
    """The endpoints of repeated (or comma-separated) flags, else of `env_name`."""
    return [e for v in (vals or [os.environ.get(env_name, "")]) for e in v.split(",") if e]


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """Build a zenoh config from the shared flags: explicit endpoints, no multicast."""
    zc = getattr(args, "zenoh_config", None)
    conf = zenoh.Config.from_file(zc) if zc else zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    connect = _endpoints(args.connect, "ISOBATH_CONNECT")
    listen = _endpoints(args.listen, "ISOBATH_LISTEN")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif args.mode == "peer":
        # a peer listens on an ephemeral loopback port so others can link to it directly
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.multicast_scouting)))
    if os.environ.get("ISOBATH_PEER_MESH", "1") == "0":
        conf.insert_json5("scouting/gossip/autoconnect", '{"router": [], "peer": ["router"]}')
    # a hung process loses its liveliness token in ~2 s instead of 10 s
    conf.insert_json5("transport/link/tx/lease", "2000")
    from common import security  # ISOBATH_ZENOH_IDENTITY: mTLS + ACL (docs/security.md)
    security.apply(conf)
    return conf


class Runtime:
    """One service's zenoh wiring and work loop. Nodes call these methods in `start`."""

    def __init__(self, name: str, session: zenoh.Session, vehicle: str) -> None:
        self.name = name
        self.session = session
        self.vehicle = vehicle
        self.counters: Counter[str] = Counter()
        self._inbox: queue.Queue[tuple[Callable[..., None], tuple[Any, ...]]] = queue.Queue(
            INBOX_SIZE)
        self._handles: list[Any] = []
        self._stop = threading.Event()
        self.loops = 0
        self.exit_code = 0
        self._hb_pub: Any = None
        self.events: Any = None    # the vehicle-event publisher (a node may declare it)
        self._node: Any = None
        self.degraded: str | None = None    # why the node's work is not advancing (§6)
        self._hb_last = 0.0
        self._loop_wall = time.monotonic()      # the loop's last turn (the watchdog reads it)
        self.health_file = os.environ.get(HEALTH_FILE_ENV) or None
        try:
            self.watchdog_s = float(os.environ.get(WATCHDOG_ENV, WATCHDOG_DEFAULT_S))
        except ValueError:
            self.watchdog_s = WATCHDOG_DEFAULT_S

    # -- declarations -------------------------------------------------------------------
    def publisher(self, key: str, *, reliable: bool = True) -> zenoh.Publisher:
        """BLOCK + express for data that must not be lost; DROP for views."""
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=cc, express=reliable)
        self._handles.append(pub)
        return pub

    def _callback(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A zenoh callback running `fn`: an exception is counted (`callback_errors`, see
        `run`), never left to make the subscriber deaf silently."""
        def cb(x: Any) -> None:
            try:
                fn(x)
            except Exception:
                self.counters["callback_errors"] += 1
        return cb

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> None:
        """`handler(key, payload)` runs later in the loop thread, in arrival order."""
        self._handles.append(self.session.declare_subscriber(key, self._callback(
            lambda s: self._enqueue(handler, (str(s.key_expr), s.payload.to_bytes())))))

    def subscribe_ordered(self, keyexpr: str,
                          handlers: dict[str, Callable[[str, bytes], None]]) -> None:
        """One subscriber for several keys whose relative order matters (docs/design.md §1,
        "Order across keys"); `keyexpr` covers every key of `handlers`, others are ignored."""
        def on(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            h = handlers.get(key)
            if h is not None:
                self._enqueue(h, (key, sample.payload.to_bytes()))
        self._handles.append(self.session.declare_subscriber(keyexpr, self._callback(on)))

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """`handler(query)` runs in the loop thread; reply with `reply()`."""
        self._handles.append(self.session.declare_queryable(key, self._callback(
            lambda q: self._enqueue(handler, (q,)))))

    def liveliness_subscribe(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """`handler(key, alive)` runs in the loop thread (history: the tokens already up)."""
        self._handles.append(self.session.liveliness().declare_subscriber(
            key, self._callback(lambda s: self._enqueue(
                handler, (str(s.key_expr), s.kind == zenoh.SampleKind.PUT))), history=True))

    def call_soon(self, fn: Callable[..., None], *args: Any) -> None:
        """Run `fn(*args)` in the loop thread (thread-safe; for I/O threads)."""
        self._enqueue(fn, args)

    def _enqueue(self, fn: Callable[..., None], args: tuple[Any, ...]) -> None:
        try:
            self._inbox.put_nowait((fn, args))
        except queue.Full:
            self.counters["inbox_full_waits"] += 1
            self._inbox.put((fn, args), timeout=5.0)

    def count(self, key: str, n: int = 1) -> int:
        """Add n to counter `key` (published with the heartbeat); returns its new value."""
        self.counters[key] += n
        return self.counters[key]

    def reject(self, key: str, what: str, why: object = "", n: int = 1,
               event: str | None = None) -> int:
        """Count a rejected or dropped input under `key` and log it sparsely (the first 20, then
        every 1000th: a flood of bad input must not flood the log), with a vehicle event of
        kind `event` as often; the counter's new value."""
        c = self.count(key, n)
        if c <= 20 or c % 1000 == 0:
            log.warning("%s %s (%s #%d)%s", self.name, what, key, c, f": {why}" if why else "")
            if event:
                self.event(event, f"{what} ({key} #{c}): {why}")
        return c

    def event(self, kind: str, detail: str) -> None:
        """Raise a vehicle event `kind` ("clock", "degraded": docs/design.md §6), stamped
        with the node's vehicle time, its detail prefixed with this service's name."""
        if self.events is None:
            self.events = self.publisher(keys.vehicle_event(self.vehicle))
        t = getattr(self._node, "vehicle_time", None) or 0.0
        self.events.put(VehicleEvent(t=max(0.0, t), kind=kind,
                                      detail=f"{self.name}: {detail}").encode())

    def decode(self, cls: type[M], payload: bytes, key: str = "") -> M | None:
        """Decode a payload; on failure count `rejected.<message>` and log, return None."""
        try:
            return cls.decode(payload)
        except Exception as e:   # ProtoError, or a decoder bug: a rejection either way
            if not isinstance(e, ProtoError):
                self.count(f"rejected_unexpected.{cls.NAME}")
            self.reject(f"rejected.{cls.NAME}", f"rejected {cls.NAME} on {key}", e)
            return None

    def stop(self, code: int = 0) -> None:
        self.exit_code = code
        self._stop.set()

    # -- loop ---------------------------------------------------------------------------
    def run(self, node: Any, *, tick_period: float = 0.05) -> int:
        """Run until stopped. Returns the exit code."""
        token = self.session.liveliness().declare_token(keys.health(self.name, self.vehicle))
        self._hb_pub = self.publisher(keys.heartbeat(self.name, self.vehicle), reliable=False)
        self._node = node
        node.start(self)
        next_tick = time.monotonic()
        self._loop_wall = next_tick
        if self.watchdog_s > 0:
            threading.Thread(target=self._watchdog, name=f"{self.name}-watchdog",
                             daemon=True).start()
        try:
            while not self._stop.is_set():
                # one queued item per turn, waiting at most until the next tick is due
                self._loop_wall = time.monotonic()
                with contextlib.suppress(queue.Empty):
                    fn, args = self._inbox.get(timeout=max(0.0, next_tick - self._loop_wall))
                    self._dispatch(fn, args)
                now = time.monotonic()
                if now >= next_tick:
                    next_tick = now + tick_period
                    self.loops += 1
                    self._dispatch(node.tick, handler=False)
                    self._heartbeat(node)
                if self.counters["callback_errors"] > MAX_CALLBACK_ERRORS:
                    log.error("too many callback errors (%d); exiting for a restart",
                              self.counters["callback_errors"])
                    self.exit_code = 3
                    break
        finally:
            try:
                self._dispatch(node.close, handler=False)
            finally:
                for h in reversed(self._handles):
                    with contextlib.suppress(Exception):
                        h.undeclare()
                token.undeclare()
        return self.exit_code

    def _watchdog(self) -> None:
        """Exit the process when the work loop is stuck (a handler that never returns, a
        deadlock): a hung service keeps its zenoh liveliness but does no work. A SIGSTOP
        freezes this thread too; after SIGCONT the loop comes round at once."""
        period = min(1.0, self.watchdog_s / 4)
        while not self._stop.wait(period):
            stuck = time.monotonic() - self._loop_wall
            if stuck > self.watchdog_s:
                log.error("work loop stuck for %.1f s (> %s=%.0f): exiting %d for a restart",
                          stuck, WATCHDOG_ENV, self.watchdog_s, EXIT_HUNG)
                logging.shutdown()
                os._exit(EXIT_HUNG)

    def _dispatch(self, fn: Callable[..., None], args: tuple[Any, ...] = (), *,
                  handler: bool = True) -> None:
        """Run `fn(*args)` in the loop: an error is counted and logged; past
        MAX_CALLBACK_ERRORS failed handlers (not the node's tick or close) the service
        exits 3 for a restart."""
        try:
            fn(*args)
        except Exception:
            self.counters["handler_errors"] += 1
            log.exception("%s%s failed", "handler " if handler else "",
                          getattr(fn, "__name__", fn))
            if handler and self.counters["handler_errors"] > MAX_CALLBACK_ERRORS:
                self.exit_code = 3
                self._stop.set()

    def _heartbeat(self, node: Any) -> None:
        wall = time.time()
        if wall - self._hb_last < HEARTBEAT_PERIOD_S:
            return
        self._hb_last = wall
        why = node.degraded() if hasattr(node, "degraded") else None
        if why != self.degraded:
            if why and not self.degraded:
                log.error("%s degraded: %s", self.name, why)
                self.event("degraded", why)
            elif not why:
                log.warning("%s no longer degraded (was: %s)", self.name, self.degraded)
            self.degraded = why
        if why or "degraded" in self.counters:
            self.counters["degraded"] = int(bool(why))
        counters = {**self.counters, **(getattr(node, "counters", None) or {})}
        hb = Heartbeat(service=self.name, pid=os.getpid(), wall=wall, loops=self.loops,
                       counters={k: int(v) for k, v in counters.items()},
                       t=getattr(node, "vehicle_time", None))
        self._hb_pub.put(hb.encode())
        if not self.health_file:
            return
        try:
            tmp = f"{self.health_file}.tmp"
            with open(tmp, "w") as f:
                f.write(health.line(self.name, os.getpid(), wall, self.loops, why))
            os.replace(tmp, self.health_file)
        except OSError as e:
            self.counters["health_file_errors"] += 1
            if self.counters["health_file_errors"] == 1:
                log.warning("cannot write health file %s: %s", self.health_file, e)


def serve(name: str, args: argparse.Namespace, make_node: Callable[[Any], Any], *,
          tick_period: float = 0.05, overrides: dict[str, dict[str, Any]] | None = None) -> int:
    """The `__main__` of every service: config, session, signals, liveliness, loop.
    `make_node` gets the MissionConfig (None without --config); a ConfigError, from the
    file or from the node, is one line on stderr and exit 2."""
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, str(args.log_level).upper(), 20),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    holder: list[Runtime] = []

    def on_signal(signum: int, frame: Any) -> None:
        """SIGTERM/SIGINT stop the loop (also as PID 1 in a container)."""
        if holder:
            holder[0].stop(0)
        else:
            raise SystemExit(0)
    try:
        cfg = mission_config.load(args.config, overrides) if args.config else None
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        node = make_node(cfg)
    except mission_config.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    vehicle = cfg.mission.vehicle if cfg else keys.DEFAULT_VEHICLE
    with zenoh.open(zenoh_config(args)) as session:
        rt = Runtime(name, session, vehicle)
        holder.append(rt)
        log.info("%s up (pid %d, zenoh %s)", name, os.getpid(), session.info.zid())
        code = rt.run(node, tick_period=tick_period)
    log.info("%s stopped (exit %d)", name, code)
    return code


def reply(query: zenoh.Query, msg: Message) -> None:
    """Reply to a query on its own key expression, then finalise it."""
    try:
        query.reply(query.key_expr, msg.encode())
    finally:
        query.drop()


def reply_error(query: zenoh.Query, text: str) -> None:
    try:
        query.reply_err(json.dumps({"error": text}).encode())
    finally:
        query.drop()


def help_epilog(subscribes: list[str], publishes: list[str], serves: list[str],
                config_keys: list[str]) -> str:
    """The interface a service prints in --help (MOOS `-i`)."""
    def block(title: str, items: list[str]) -> str:
        return f"{title}:\n" + ("\n".join(f"  {i}" for i in items) if items else "  (none)")
    return "\n\n".join([
        block("subscribes", subscribes), block("publishes", publishes),
        block("serves", serves), block("mission-file keys", config_keys),
        "V is [mission] vehicle (default 690). Stops cleanly (exit 0) on SIGTERM/SIGINT.",
    ])


def parser(prog: str, description: str, epilog: str) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
