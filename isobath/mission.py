"""`isobath mission`: a whole simulated mission, every service its own process, started,
supervised, followed on the bus and stopped as docs/design.md §1 says; when the last step's
bound is published it snapshots the map and writes the mission folder (§3.5)."""

from __future__ import annotations

import json
import queue
import signal
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from common.queries import query_records
from domain import config as mcfg
from isobath import procs
from isobath.summary import build_summary, write_outputs
from isobath.view import MissionView
from proto import keys
from proto import messages as msg
from sim.terrain import Terrain, TerrainError

REPO = procs.REPO
DEFAULT_CONFIG = REPO / "configs" / "claytor.toml"
MAX_RESTARTS = 3
# no new bound for this long (wall): ask the planner for the records we may have missed
RECONCILE_S = 3.0
RESTART_READY_S = 60.0


def resolve_config(args: Any) -> mcfg.MissionConfig:
    over: dict[str, dict[str, Any]] = {"planner": {}, "mission": {}, "sim": {}}
    if args.planner:
        over["planner"]["kind"] = args.planner
    if args.steps is not None:
        over["mission"]["steps"] = args.steps
    if args.seed is not None:
        over["planner"]["seed"] = over["sim"]["seed"] = args.seed
    if args.clock:
        over["sim"]["clock"] = args.clock
    if args.terrain:
        over["sim"]["terrain"] = str(Path(args.terrain).resolve())
    if getattr(args, "link", None):
        over["vehicle"] = {"link": args.link}
    return mcfg.load(args.config or DEFAULT_CONFIG, over)


def ensure_terrain(cfg: mcfg.MissionConfig) -> mcfg.MissionConfig:
    """The mission with its terrain file, checked (the default lake is generated from its
    seed if absent)."""
    path = Path(cfg.sim.terrain or REPO / "configs" / "claytor_terrain.npz")
    if not path.exists():
        if path.name != "claytor_terrain.npz":
            raise mcfg.ConfigError(f"[sim] terrain: file {path} does not exist")
        from sim import claytor
        print(f"generating the default lake terrain into {path}", file=sys.stderr)
        claytor.generate_claytor().save(path)
    try:
        Terrain.load(path)
    except TerrainError as e:
        raise mcfg.ConfigError(f"[sim] terrain: {e}") from None
    return cfg.replace(sim={"terrain": str(path)})


class Follower(MissionView):
    """Collects what the summary needs from the bus."""

    def __init__(self, session: zenoh.Session, vehicle: str) -> None:
        super().__init__(vehicle)
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.subs = [session.declare_subscriber(k, self._cb) for k in self.keys()]
        # bounds seen (-1: not polled yet), when the last new one came, when the planner was
        # last asked for its records
        self._n_bounds, self._last_new, self._last_rec = -1, 0.0, 0.0
        self.last_line = 0.0    # when the last progress line was written (0: never)

    def _cb(self, s: zenoh.Sample) -> None:
        self.q.put((str(s.key_expr), s.payload.to_bytes()))

    def drain(self, timeout: float) -> None:
        """Handle every queued message, waiting up to `timeout` s for the first."""
        try:
            key, payload = self.q.get(timeout=timeout)
            while True:
                try:
                    self.handle(key, payload)
                except Exception as ex:  # a bad message must not stop the bookkeeping
                    print(f"\nwarning: undecodable message on {key}: {ex}", file=sys.stderr)
                key, payload = self.q.get_nowait()
        except queue.Empty:
            return

    def poll(self, session: zenoh.Session) -> None:
        """One turn of a follow loop: drain the bus for 0.2 s, and ask the planner for the
        records missed after RECONCILE_S without a new bound (joined late, or a put missed)."""
        self.drain(0.2)
        now = time.monotonic()
        if len(self.bounds) != self._n_bounds:
            self._n_bounds, self._last_new = len(self.bounds), now
        elif now - self._last_new > RECONCILE_S and now - self._last_rec > RECONCILE_S:
            self._last_rec = now
            self.reconcile(session)

    def show(self, steps: int, t0: float, every: float | None = None) -> None:
        """The progress line when `every` s have passed since the last one (0.5 s on a
        terminal, where it is redrawn in place); every=None: now, and the line is ended."""
        tty, now = sys.stderr.isatty(), time.monotonic()
        if every is not None and now - self.last_line <= (0.5 if tty else every):
            return
        k = len(self.bounds)
        last = self.bounds[max(self.bounds)] if self.bounds else None
        e = max(self.epochs) + 1 if self.epochs else 0
        w = self.watermark
        done = int(24 * k / steps)
        line = (f"\r[{'#' * done}{'.' * (24 - done)}] step {k:3d}/{steps} planned {e:3d} "
                f"reward {last.cumulative_reward if last else 0.0:8.2f} "
                f"bound {last.certified_bound if last else float('nan'):8.2f} "
                f"samples {w.seq if w else 0:5d} vehicle t {w.t if w else 0.0:7.1f} s "
                f"wall {now - t0:6.1f} s")
        if not tty:
            line = line.lstrip("\r") + "\n"
        elif every is None:
            line += "\n"
        sys.stderr.write(line)
        sys.stderr.flush()
        self.last_line = now

    def reconcile(self, session: zenoh.Session) -> int:
        """Fill epochs, bounds and segments this session missed (a put made while a link
        was being re-established reaches nobody) from the planner's own record of them.
        Returns how many were missing; 0 also when the planner did not answer."""
        try:
            rec = query_records(session, self.vehicle)
        except Exception as ex:
            print(f"\nwarning: planner records query failed: {ex}", file=sys.stderr)
            return 0
        if rec is None:
            return 0
        n = 0
        seen = {s.seq for s in self.segments}
        for payloads, kind, by_step in ((rec.epochs, msg.Epoch, self.epochs),
                                        (rec.bounds, msg.Bound, self.bounds)):
            for p in payloads:
                r = kind.decode(p)
                if r.step not in by_step:
                    by_step[r.step] = r
                    n += 1
        for p in rec.segments:
            sg = msg.Segment.decode(p)
            if sg.seq not in seen:
                self.segments.append(sg)
                seen.add(sg.seq)
                n += 1
        if n:
            print(f"\nwarning: {n} planner records missed on the bus, recovered from the "
                  f"planner", file=sys.stderr)
        return n

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def snapshot(session: zenoh.Session, vehicle: str) -> msg.Snapshot:
    for r in session.get(keys.map_snapshot(vehicle), timeout=10.0):
        if r.ok is not None:
            return msg.Snapshot.decode(r.ok.payload.to_bytes())
    raise RuntimeError("the mapping service did not answer the snapshot query")


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run(args: Any) -> int:
    # a SIGTERM to the mission stops every service it started (the finally below)
    signal.signal(signal.SIGTERM, _terminate)
    cfg = ensure_terrain(resolve_config(args))
    terrain_path = Path(cfg.sim.terrain)
    steps, vehicle = cfg.mission.steps, cfg.mission.vehicle
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else REPO / "runs" / f"{stamp}-{cfg.planner.kind}"
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.mapping.journal:
        cfg = cfg.replace(mapping={"journal": str(out / "mapping.journal")})
    # a new mission in a used folder: its services' state files belong to the old one (a
    # restarted service would resume that mission)
    for stale in (out / "planner.state", Path(cfg.mapping.journal)):
        if stale.parent == out and stale.exists():
            print(f"warning: removing {stale} (left by an earlier mission)", file=sys.stderr)
            stale.unlink()
    mavlink = None
    if cfg.vehicle.link == "mavlink":   # the sim's MAVSDK sends to the gateway's UDP port
        port = procs.free_port()
        cfg, mavlink = (cfg.replace(vehicle={"mavlink": f"udpin:127.0.0.1:{port}"}),
                        f"udpout://127.0.0.1:{port}")
    cfg_path = out / "mission.toml"
    cfg_path.write_text(mcfg.dumps(cfg))
    router_port = procs.free_port()
    sim_port, vehicle_link, sim_args = (args.sim_port or procs.free_port(), args.vehicle_link,
                                        args.sim_arg)
    router = f"tcp/127.0.0.1:{router_port}"
    ps = procs.ProcessSet(out / "logs")
    wall0 = time.monotonic()
    print(f"isobath mission: {steps} steps, planner {cfg.planner.kind}, clock "
          f"{cfg.sim.clock}, seed {cfg.planner.seed} → {out}", file=sys.stderr)
    if vehicle_link or sim_args:
        print(f"vehicle link: sim listens on 127.0.0.1:{sim_port} (sim args: "
              f"{' '.join(sim_args) or 'none'}), gateway connects to "
              f"{vehicle_link or f'127.0.0.1:{sim_port}'}", file=sys.stderr)
    timeout = float(args.timeout) if args.timeout else max(600.0, 20.0 * steps)
    with zenoh.open(procs.client_config(router)) as session:
        live = procs.Liveliness(session, vehicle)
        follower = Follower(session, vehicle)
        try:
            procs.start_stack(ps, cfg_path, router_port=router_port, sim_port=sim_port,
                              out_dir=out, live=live, sim_args=sim_args,
                              vehicle_link=vehicle_link, mavlink=mavlink)
            print(f"all services up in {time.monotonic() - wall0:.1f} s", file=sys.stderr)
            (out / "pids.json").write_text(json.dumps(ps.pids()))
            restarting: dict[str, float] = {}     # restarted, liveliness not seen yet
            while len(follower.bounds) < steps:
                follower.poll(session)
                follower.show(steps, wall0, 10.0)    # a log file gets a line every 10 s
                # the supervisor: a crashed service is restarted and catches up. The router
                # first (services started after it rely on it for discovery); never blocked
                # waiting for one restart while another service is down
                for d in sorted(ps.dead(), key=lambda p: p.name != "router"):
                    if d.restarts >= MAX_RESTARTS:
                        raise RuntimeError(f"{d.name} died {d.restarts + 1} times (exit "
                                           f"{d.popen.returncode}):\n{d.tail()}")
                    print(f"\nwarning: {d.name} died (exit {d.popen.returncode}); restarting",
                          file=sys.stderr)
                    ps.restart(d.name)
                    restarting[d.name] = time.monotonic() + RESTART_READY_S
                    (out / "pids.json").write_text(json.dumps(ps.pids()))
                for name, deadline in list(restarting.items()):
                    if live.alive(name):
                        del restarting[name]
                    elif time.monotonic() > deadline:
                        raise TimeoutError(f"{name} restarted but not up after "
                                           f"{RESTART_READY_S:.0f} s:\n{ps.procs[name].tail()}")
                if time.monotonic() - wall0 > timeout:
                    raise TimeoutError(f"mission not complete after {timeout:.0f} s")
            follower.show(steps, wall0)
            for name, deadline in restarting.items():   # the snapshot needs mapping up
                live.wait(name, max(1.0, deadline - time.monotonic()), ps)
            snap = snapshot(session, vehicle)
            follower.drain(0.5)
            if len(follower.epochs) < steps or len({sg.seq for sg in follower.segments}) < steps:
                follower.reconcile(session)
        except (RuntimeError, TimeoutError) as e:
            print(f"\nerror: {e}", file=sys.stderr)
            snap = None
        except KeyboardInterrupt:
            print("\ninterrupted: stopping every service", file=sys.stderr)
            snap = None
        finally:
            exit_codes: dict[str, Any] = {
                n: {"exit": c, "stop_s": round(dt, 3)}
                for n, (c, dt) in ps.stop_all(procs.stop_order()).items()}
            follower.drain(0.1)
            follower.close()
            live.undeclare()
    mission_wall = time.monotonic() - wall0
    if snap is None:
        print(f"mission failed; service logs are in {out / 'logs'}", file=sys.stderr)
        return 1
    bad = {n: c for n, c in exit_codes.items() if c["exit"] != 0}
    summary = build_summary(cfg, follower, snap, terrain_path, mission_wall, exit_codes)
    summary["restarts"] = {n: p.restarts for n, p in ps.procs.items() if p.restarts}
    write_outputs(out, cfg, summary, follower, snap, terrain_path)
    print(f"done in {mission_wall:.1f} s: final reward {summary['final_reward']:.3f}, "
          f"initial bound {summary['initial_bound']:.3f}, certified bound "
          f"{summary['certified_bound']:.3f}, within_10m {summary['isobath']['within_10m']}"
          f"\n  {out / 'summary.json'}\n  {out / 'report.md'}\n  {out / 'log.mcap'}",
          file=sys.stderr)
    if summary["degraded"]:     # docs/design.md §6: the map or plan did not advance
        print(f"error: the mission's map or plan was degraded: {'; '.join(summary['degraded'])}",
              file=sys.stderr)
    if bad:
        print(f"warning: services that did not stop cleanly: {json.dumps(bad)}",
              file=sys.stderr)
    return 1 if bad or summary["degraded"] else 0


