"""The field deployment across Linux network namespaces, not only on 127.0.0.1: the zenoh
router in one namespace, every service of the board in another (the gateway's vehicle link
to the sim is TLS too, turned on by ISOBATH_VEHICLE_TLS as in docker-compose.field.yml),
the shore station in a third, each link a private 10.201.x.0/24 (the board link is a veth
pair; the shore link delays every packet 200 ms and drops 5 %, both ways: `tc netem` where
the kernel has it, else a userspace wire between two TUN devices doing the same).
Everything is the field configuration (mutual TLS, the ACL, the router's certificate
naming the addresses it is dialled on). `isobath follow` in the shore namespace, as the
`shore` identity, follows the mission to its end, and the reward it reports is the one the
board's logger recorded. Needs root and iproute2 (`make test` installs it as root); a
non-root run skips, saying so. The namespaces are removed at the end."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from common import security
from domain import config as mcfg
from proto import keys

from .conftest import REPO

ROOT = os.geteuid() == 0
pytestmark = pytest.mark.skipif(
    not (ROOT and shutil.which("ip") and shutil.which("tc")),
    reason="needs root and iproute2 (ip, tc) for network namespaces; CI runs as root, where "
           "make test installs iproute2" if not ROOT else "iproute2 (ip, tc) is missing")

FIELD = REPO / "configs" / "zenoh" / "field.json5"
BOARD_R, BOARD_B = "10.201.1.1", "10.201.1.2"      # router and board ends of the board link
SHORE_R, SHORE_S = "10.201.2.1", "10.201.2.2"      # ... of the shore link
DELAY_S, LOSS = 0.2, 0.05
STEPS = 6

# A userspace netem: two TUN devices, one in the shore namespace (where this starts) and
# one in the router's (argv[1]); every IP packet crossing is held DELAY_S and dropped with
# probability LOSS. On SIGTERM it prints what it carried and dropped.
WIRE = r"""
import ctypes, fcntl, heapq, json, os, random, select, signal, struct, sys, time
delay, loss = float(sys.argv[2]), float(sys.argv[3])
def tun(name):
    fd = os.open("/dev/net/tun", os.O_RDWR)
    fcntl.ioctl(fd, 0x400454CA, struct.pack("16sH", name.encode(), 0x0001 | 0x1000))
    return fd
shore = tun("tshore")
libc = ctypes.CDLL(None, use_errno=True)
ns = os.open("/run/netns/" + sys.argv[1], os.O_RDONLY)
assert libc.setns(ns, 0x40000000) == 0, ctypes.get_errno()   # CLONE_NEWNET
router = tun("trouter")
other = {shore: router, router: shore}
stats = {"carried": 0, "dropped": 0}
signal.signal(signal.SIGTERM, lambda *a: (print("WIRE", json.dumps(stats), flush=True),
                                            os._exit(0)))
print("READY", flush=True)
rng, held, n = random.Random(7), [], 0
while True:
    wait = max(0.0, held[0][0] - time.monotonic()) if held else 1.0
    for fd in select.select([shore, router], [], [], wait)[0]:
        pkt = os.read(fd, 65536)
        if rng.random() < loss:
            stats["dropped"] += 1
            continue
        n += 1
        heapq.heappush(held, (time.monotonic() + delay, n, other[fd], pkt))
    while held and held[0][0] <= time.monotonic():
        _, _, fd, pkt = heapq.heappop(held)
        stats["carried"] += 1
        try:
            os.write(fd, pkt)
        except OSError:
            pass
"""

# run in the shore namespace: once the router listens, how long each of 3 TCP handshakes
# with it takes (one round trip each)
CONNECT_RTT = r"""
import socket, sys, time
end = time.monotonic() + 90
while True:
    try:
        socket.create_connection((sys.argv[1], int(sys.argv[2])), 10).close()
        break
    except OSError:
        assert time.monotonic() < end, "the router never listened"
        time.sleep(0.2)
for _ in range(3):
    t = time.monotonic()
    socket.create_connection((sys.argv[1], int(sys.argv[2])), 10).close()
    print(time.monotonic() - t)
"""


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


def has_netem(ns: str) -> bool:
    r = subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "lo", "root",
                        "netem", "delay", "1ms"], capture_output=True, text=True, timeout=30)
    if r.returncode == 0:
        subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", "lo", "root"],
                       capture_output=True, timeout=30)
    return r.returncode == 0


class Net:
    """Three namespaces (router, board, shore) and their two links; `close` removes them."""

    def __init__(self) -> None:
        tag = f"isb{os.getpid()}"
        self.router, self.board, self.shore = (f"{tag}-{n}" for n in ("router", "board",
                                                                      "shore"))
        self.wire: subprocess.Popen[str] | None = None
        self.netem = False
        self.created: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        for ns in (self.router, self.board, self.shore):
            ip("netns", "add", ns)
            self.created.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("-n", self.router, "link", "add", "vboard", "type", "veth", "peer", "name", "vrouter",
           "netns", self.board)
        self._up(self.router, "vboard", f"{BOARD_R}/24")
        self._up(self.board, "vrouter", f"{BOARD_B}/24")
        self.netem = has_netem(self.router)
        if self.netem:
            ip("-n", self.router, "link", "add", "vshore", "type", "veth", "peer", "name",
               "vrouter", "netns", self.shore)
            for ns, dev, addr in ((self.router, "vshore", SHORE_R), (self.shore, "vrouter",
                                                                     SHORE_S)):
                self._up(ns, dev, f"{addr}/24")
                ip("netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem",
                   "delay", f"{int(DELAY_S * 1000)}ms", "loss", f"{LOSS * 100:g}%")
        else:
            self.wire = subprocess.Popen(
                ["ip", "netns", "exec", self.shore, sys.executable, "-c", WIRE, self.router,
                 str(DELAY_S), str(LOSS)], stdout=subprocess.PIPE, text=True)
            assert self.wire.stdout is not None
            assert self.wire.stdout.readline().strip() == "READY"
            self._up(self.shore, "tshore", SHORE_S, peer=SHORE_R)
            self._up(self.router, "trouter", SHORE_R, peer=SHORE_S)

    @staticmethod
    def _up(ns: str, dev: str, addr: str, peer: str | None = None) -> None:
        ip("-n", ns, "addr", "add", addr, *(["peer", peer] if peer else []), "dev", dev)
        ip("-n", ns, "link", "set", dev, "up")

    def impairment(self) -> str:
        """What the shore link did: tc's statistics, or the wire's counts."""
        if self.netem:
            return "\n".join(subprocess.run(
                ["ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", dev],
                capture_output=True, text=True, timeout=30).stdout
                for ns, dev in ((self.router, "vshore"), (self.shore, "vrouter")))
        assert self.wire is not None
        self.wire.send_signal(signal.SIGTERM)
        out, _ = self.wire.communicate(timeout=10)
        self.wire = None
        return out

    def close(self) -> None:
        if self.wire is not None:
            self.wire.kill()
            self.wire.wait(timeout=10)
        for ns in self.created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def start(ns: str, name: str, module: str, args: list[str], env: dict[str, str],
          logs: Path) -> subprocess.Popen[bytes]:
    log = open(logs / f"{name}.log", "wb")   # noqa: SIM115 (closed with the process)
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", module, *args],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, env={
                                **os.environ, "PYTHONUNBUFFERED": "1", **env})


def test_shore_in_its_own_namespace_follows_a_mission_over_a_lossy_slow_link(tmp_path):
    pki = tmp_path / "pki"
    security.make_pki(pki, sans={"router": [f"IP:{BOARD_R}", f"IP:{SHORE_R}"]})
    cfg = tmp_path / "mission.toml"
    cfg.write_text(mcfg.dumps(mcfg.load(REPO / "configs" / "claytor.toml", {
        "mission": {"steps": STEPS}, "planner": {"kind": "lawnmower"},
        "vehicle": {"pki": str(pki)}})))    # tls: from the environment, as under compose
    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    field = {"ISOBATH_ZENOH_CONFIG": str(FIELD), "ISOBATH_ZENOH_PKI": str(pki),
             security.ENV_VEHICLE_TLS: "true"}
    common = ["--config", str(cfg), "--connect", f"tcp/{BOARD_R}:7447"]
    board = [("logger", "services.logger", ["--out", str(out)]),
             ("mapping", "services.mapping", []), ("navigation", "services.navigation", []),
             ("sim", "sim", ["--listen-tcp", "127.0.0.1:5760"]),
             ("gateway", "services.gateway", ["--vehicle", "127.0.0.1:5760"]),
             ("planner", "services.planner", [])]
    net = Net()
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["router"] = start(net.router, "router", "common.router", [
            "--listen", f"tcp/{BOARD_R}:7447", "--listen", f"tcp/{SHORE_R}:7447"],
            {**field, security.ENV_IDENTITY: "router"}, logs)
        r = subprocess.run(["ip", "netns", "exec", net.shore, sys.executable, "-c",
                            CONNECT_RTT, SHORE_R, "7447"], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr + tails(logs)
        rtt = [float(x) for x in r.stdout.split()]
        # every packet is held DELAY_S each way: a handshake takes at least two of them
        assert min(rtt) >= 2 * DELAY_S - 0.01, rtt
        for name, module, extra in board:
            env = {**field, security.ENV_IDENTITY: name}
            if name == "planner":
                env["ISOBATH_PLANNER_STATE"] = str(out / "planner.state")
            procs[name] = start(net.board, name, module, common + extra, env, logs)
        follow = subprocess.run(
            ["ip", "netns", "exec", net.shore, sys.executable, "-m", "isobath", "follow",
             "--config", str(cfg), "--connect", f"tcp/{SHORE_R}:7447", "--identity", "shore",
             "--pki", str(pki), "--timeout", "400", "--interval", "5", "--lost-timeout", "60"],
            cwd=REPO, capture_output=True, text=True, timeout=480)
        report = net.impairment()
        assert follow.returncode == 0, follow.stderr[-3000:] + tails(logs)
        assert f"mission complete: {STEPS} steps" in follow.stderr, follow.stderr
        assert all(p.poll() is None for p in procs.values()), tails(logs)
        assert "(boot" in (sim_log := (logs / "sim.log").read_text()) and "TLS)" in sim_log
    finally:
        codes = {}
        for name in [n for n, _, _ in board][::-1] + ["router"]:
            p = procs.get(name)
            if p is not None:
                p.send_signal(signal.SIGTERM)
                try:
                    codes[name] = p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = p.wait()
        net.close()
    assert all(c == 0 for c in codes.values()), codes
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"isb{os.getpid()}-" not in left, left
    # the shore link was impaired: packets dropped on it (and delayed, by the RTT above)
    print(f"shore link ({'netem' if net.netem else 'TUN wire'}): {report}\nTCP handshake "
          f"shore -> router: {', '.join(f'{x:.3f}' for x in rtt)} s\n"
          + "\n".join(follow.stderr.splitlines()[-4:]))
    if net.netem:
        assert "netem" in report and "delay 200" in report and " dropped 0," not in \
            report.split("\n\n")[0], report
    else:
        carried = json.loads(report.split("WIRE", 1)[1])
        assert carried["dropped"] > 0 and carried["carried"] > 10 * carried["dropped"], report
    # the reward the shore saw is the one the board recorded
    from services.logger.core.recorder import read_log
    bounds = [msgpack.unpackb(p) for k, p, _, _ in read_log(out)
              if k == keys.plan_bound(keys.DEFAULT_VEHICLE)]
    last = max(bounds, key=lambda b: b["step"])
    assert last["step"] == STEPS - 1
    assert f"cumulative reward {last['cumulative_reward']:.3f}" in follow.stderr


def tails(logs: Path) -> str:
    return "".join(f"\n--- {p.name}\n" + "\n".join(p.read_text(errors="replace")
                                                    .splitlines()[-15:])
                   for p in sorted(logs.glob("*.log")))
