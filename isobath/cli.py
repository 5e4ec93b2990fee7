"""The `isobath` command."""

from __future__ import annotations

import argparse
import importlib
import sys

from domain.config import PLANNER_KINDS, ConfigError

#: the commands whose module's `run(args)` does the work (imported only when it runs)
_RUNNERS = {"mission": "isobath.mission", "report": "isobath.fromlog",
            "replay": "isobath.replay", "experiment": "isobath.experiment",
            "follow": "isobath.follow", "view": "isobath.live", "export": "isobath.export"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="isobath", description="Find an isobath with an AUV: GP map, level-set reward, "
        "receding-horizon MCTS with a certified lower bound.")
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("mission", help="run a whole simulated mission, every service its own "
                       "process; writes log.mcap, summary.json, report.md and figures",
                       description="Run a simulated mission end to end (docs/design.md §3.5).")
    m.add_argument("--config", help="mission file (default configs/claytor.toml)")
    m.add_argument("--terrain", help="terrain .npz (depth, north, east) to simulate")
    m.add_argument("--planner", choices=PLANNER_KINDS, help="override [planner] kind")
    m.add_argument("--steps", type=int, help="override [mission] steps")
    m.add_argument("--seed", type=int, help="override the planner and sim seeds")
    m.add_argument("--clock", help="lockstep (default), realtime or xFACTOR, e.g. x10")
    m.add_argument("--out", help="mission folder (default runs/<time>-<planner>)")
    m.add_argument("--timeout", type=float, help="give up after this many wall seconds")
    m.add_argument("--sim-port", type=int, metavar="PORT",
                   help="TCP port (on 127.0.0.1) the simulated vehicle listens on "
                        "(default: a free port)")
    m.add_argument("--vehicle-link", metavar="HOST:PORT",
                   help="where the gateway connects for the vehicle link (default: the "
                        "simulated vehicle, 127.0.0.1:SIM_PORT); e.g. a TCP proxy in front "
                        "of --sim-port, to put link faults in the path")
    m.add_argument("--link", choices=("tcp", "mavlink"),
                   help="the vehicle link: tcp (proto/LINK.md, the default) or mavlink (the "
                        "sim as a MAVSDK autopilot over UDP; sets [vehicle] link; "
                        "docs/mavlink.md)")
    m.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                   help="one more argument for the simulated vehicle (python -m sim), e.g. "
                        "--sim-arg=--link-drop=60:5 or --sim-arg=--dvl-fault=stuck (write "
                        "it with '=' when it starts with '-'; repeatable)")
    r = sub.add_parser("report", help="rebuild summary.json, report.md and figures from a "
                       "mission folder's log alone")
    r.add_argument("mission", help="mission folder (holds log.mcap)")
    r.add_argument("--log", help="an MCAP file or folder (default: the mission folder)")
    r.add_argument("--config", help="mission file (default: MISSION/mission.toml, else the "
                   "mission the log carries)")
    r.add_argument("--terrain", help="true terrain .npz (default: [sim] terrain)")
    r.add_argument("--out", help="where to write (default: the mission folder)")
    rp = sub.add_parser("replay", help="republish a recorded log onto zenoh")
    rp.add_argument("log", help="an MCAP file or a mission folder")
    rp.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh router endpoint")
    rp.add_argument("--keys", action="append", help="glob of keys to replay (repeatable; "
                    "default auv/*/nav and auv/*/dvl)")
    pace = rp.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    pace.add_argument("--asap", action="store_true", help="as fast as consumers keep up")
    rp.add_argument("--vehicle", default="690")
    rp.add_argument("--wait-for", help="comma-separated services whose liveliness to await")
    rp.add_argument("--match-timeout", type=float, default=10.0,
                    help="seconds to wait for a subscriber on each key before sending")
    ex = sub.add_parser("experiment", help="several planners over several seeds (and lakes): "
                        "a results table and comparison plots")
    ex.add_argument("--config", action="append", help="mission file (repeatable: several "
                    "lakes in one call; default configs/claytor.toml)")
    ex.add_argument("--suite", metavar="DIR", help="also every DIR/*/mission-*.toml (a lake "
                    "suite written by `isobath lakes --out DIR`)")
    ex.add_argument("--planners", default="mcts-tr,mcts,lawnmower")
    ex.add_argument("--seeds", type=int, default=10, help="number of seeds")
    ex.add_argument("--seed0", type=int, default=0, help="first seed")
    ex.add_argument("--steps", type=int, help="override [mission] steps")
    ex.add_argument("--terrain", action="append", help="terrain .npz (repeatable)")
    ex.add_argument("--jobs", type=int, default=2, help="parallel in-process runs")
    ex.add_argument("--distributed", action="store_true",
                    help="run full distributed missions instead of the in-process cores")
    ex.add_argument("--cluster", metavar="tcp://HOST:8786", help="run the in-process "
                    "missions on this Dask.distributed scheduler's workers (dask worker ADDR "
                    "--nthreads 1, in isobath's environment) instead of the local pool")
    ex.add_argument("--retries", type=int, default=2, help="--cluster: re-run a run that "
                    "raised up to this many times (a run whose worker died is rescheduled "
                    "by the scheduler: distributed.scheduler.allowed-failures)")
    ex.add_argument("--out", default="runs/experiment")
    lk = sub.add_parser("lakes", help="write the evaluation lake suite: DIR/<lake>/terrain.npz, "
                        "mission-wrong.toml, mission-flat.toml (cached), and its table")
    lk.add_argument("--out", default="runs/lakes", help="suite folder (default runs/lakes)")
    lk.add_argument("--list", action="store_true", help="list the lakes, write nothing")
    lk.add_argument("--lake", action="append", metavar="NAME", help="only this lake "
                    "(repeatable)")
    lk.add_argument("--plot", action="store_true", help="also DIR/<lake>/lake.png")
    from isobath.follow import add_parser as add_follow
    add_follow(sub)
    from isobath.live import add_parser as add_view
    add_view(sub)
    from isobath.export import add_parser as add_export
    add_export(sub)
    t = sub.add_parser("terrain", help="write the default lake terrain (.npz) from a seed")
    t.add_argument("--out", default="configs/claytor_terrain.npz")
    t.add_argument("--seed", type=int, default=None)
    args = p.parse_args(argv)
    try:
        return _run(args)
    except ConfigError as e:      # one line, no traceback, before anything started
        print(f"error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.cmd == "lakes":
        return _lakes(args)
    if args.cmd == "terrain":
        from sim import claytor
        return claytor.main(["--out", args.out] + ([] if args.seed is None
                                                   else ["--seed", str(args.seed)]))
    return importlib.import_module(_RUNNERS[args.cmd]).run(args)


def _lakes(args: argparse.Namespace) -> int:
    from sim import lakes
    names = args.lake or list(lakes.LAKES)
    unknown = [n for n in names if n not in lakes.LAKES]
    if unknown:
        raise ConfigError(f"--lake: unknown lake(s) {unknown} (expected some of "
                          f"{list(lakes.LAKES)})")
    if args.list:
        for n in names:
            s = lakes.LAKES[n]
            print(f"{n:22s} {lakes.SOURCES[s.source]:36s} {s.note}")
        return 0

    rows = []
    for n in names:
        try:
            r = lakes.write(n, args.out)
        except RuntimeError as e:       # a source's optional package is missing
            print(f"skipped {n}: {e}", file=sys.stderr)
            continue
        rows.append(r)
        print(f"{'cached' if r['cached'] else 'wrote '} {r['dir']}", file=sys.stderr)
        if args.plot:
            lakes.plot(lakes.build(n), f"{r['dir']}/lake.png")
    print(lakes.format_table(rows))
    return 0 if len(rows) == len(names) else 1


if __name__ == "__main__":
    sys.exit(main())
