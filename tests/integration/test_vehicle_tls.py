"""The vehicle link in the field configuration ([vehicle] tls, docs/security.md "The vehicle
link"), with real processes on 127.0.0.1: with the mission CA's gateway and vehicle
certificates a whole mission runs over TLS; a gateway holding a certificate of another CA,
the right CA's certificate of another role, no certificate, or speaking plain TCP is refused
by the sim (counted `link_refused`, one log line each) and no segment reaches the vehicle,
while the right gateway, started afterwards against the same sim, drives it; and the gateway
refuses a vehicle whose certificate is not the mission CA's."""

from __future__ import annotations

import math
import os
import queue
import shutil
import socket
import ssl
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common import security
from domain import config as mcfg
from isobath import procs
from proto import frames as fr
from proto import keys
from proto import messages as msg

from .conftest import REPO, loopback_listener

assert shutil.which("openssl"), "openssl is needed (Debian: apt-get install openssl)"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    """The mission's PKI (made by the field engineer's command) and what an attacker can
    assemble: the public ca.pem with a gateway certificate of their own CA ("forged"), or
    with the certificate of another role of the mission ("planner")."""
    base = tmp_path_factory.mktemp("linkpki")
    good, other = base / "good", base / "other"
    r = subprocess.run([sys.executable, "-m", "common.security", "pki", str(good)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (good / "vehicle.pem").is_file() and (good / "gateway.key").is_file()
    security.make_pki(other, ["gateway", "vehicle"])
    dirs = {"good": good, "other": other}
    for name, src, role in (("forged", other, "gateway"), ("planner", good, "planner")):
        d = dirs[name] = base / name
        d.mkdir()
        shutil.copy(good / "ca.pem", d / "ca.pem")
        for ext in ("pem", "key"):
            shutil.copy(src / f"{role}.{ext}", d / f"gateway.{ext}")
    # a vehicle with a certificate of another CA, trusting the real one
    d = dirs["fake_vehicle"] = base / "fake_vehicle"
    d.mkdir()
    shutil.copy(good / "ca.pem", d / "ca.pem")
    for ext in ("pem", "key"):
        shutil.copy(other / f"vehicle.{ext}", d / f"vehicle.{ext}")
    return dirs


def mission_file(path: Path, pki_dir: Path | None, **tables: dict) -> Path:
    vehicle = {"tls": True, "pki": str(pki_dir)} if pki_dir else {"tls": False}
    cfg = mcfg.load(REPO / "configs" / "claytor.toml", {"vehicle": vehicle, **tables})
    path.write_text(mcfg.dumps(cfg))
    return path


def test_the_mission_runs_over_tls_with_the_right_certificates(stack_factory, pki):
    """Every service a process, the link TLS: a 3-step lockstep mission completes, each
    step accepted once (a planner slowed past 30 s by a loaded machine is taken over by the
    contingency and takes over again: test_contingency.py)."""
    steps = 3
    st = stack_factory({"vehicle": {"tls": True, "pki": str(pki["good"])},
                        "mission": {"steps": steps}, "planner": {"kind": "lawnmower"}})
    w = LinkWatch(st.session, st.vehicle)
    sim_port = procs.free_port()
    try:
        for name in ("mapping", "navigation"):
            st.start(name)
        st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{sim_port}"])
        st.start("planner")
        w.until(lambda: "mission_complete" in w.events, 240, "mission_complete")
        w.until(lambda: w.sim.get("segment_accepted", 0) >= steps, 20, "the sim's count")
        assert w.sim["segment_accepted"] == steps and w.sim.get("link_refused", 0) == 0
        assert w.events.count("segment_reached") == steps, w.events
        sim_log = st.ps.procs["sim"].tail(50)
        assert "TLS)" in sim_log and "refused" not in sim_log, sim_log
    finally:
        w.close()


class LinkWatch:
    """The sim's heartbeat counters and the vehicle events, from the bus."""

    def __init__(self, session, v: str) -> None:
        self.q: queue.Queue = queue.Queue()
        self.sim: dict = {}
        self.gateway: dict = {}
        self.events: list[str] = []
        self.subs = [session.declare_subscriber(k, lambda s: self.q.put(
            (str(s.key_expr), s.payload.to_bytes()))) for k in
            (keys.heartbeat("sim", v), keys.heartbeat("gateway", v), keys.vehicle_event(v))]
        self.keys = {keys.heartbeat("sim", v): "sim", keys.heartbeat("gateway", v): "gateway"}

    def until(self, pred, timeout: float, what: str = "") -> None:
        """Take what arrives until `pred()` (what = "": for `timeout` seconds, no failure)."""
        deadline = time.monotonic() + timeout
        while not (what and pred()):
            left = deadline - time.monotonic()
            if left <= 0 and not what:
                return
            assert left > 0, f"timed out waiting for {what}: sim {self.sim}, events {self.events}"
            try:
                key, payload = self.q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            kind = self.keys.get(key)
            if kind:
                setattr(self, kind, msg.Heartbeat.decode(payload).counters or {})
            else:
                self.events.append(msg.VehicleEvent.decode(payload).kind)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def no_certificate_client(port: int, ca: Path) -> str:
    """A TLS client that trusts the CA but presents no certificate; it sends a hello and a
    segment frame as a gateway would. What came back (the vehicle's frames) or why not."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = False
    ctx.load_verify_locations(ca)
    seg = fr.SegmentFrame(seq=5000, step=0, t=0.0, start=(0.0, 0.0), end=(30.0, 0.0),
                          heading=0.0, speed=1.6, depth=2.0, valid_until=600.0)
    try:
        with ctx.wrap_socket(socket.create_connection(("127.0.0.1", port), 5)) as s:
            s.sendall(fr.encode_frame(fr.Hello(role="gateway", vehicle="690", protocol=1,
                                               last_seq=0)) + fr.encode_frame(seg))
            s.settimeout(5)
            data = s.recv(65536)
            return f"received {fr.FrameDecoder().feed(data)}" if data else "closed"
    except (OSError, ssl.SSLError) as e:
        return f"refused: {e}"


def test_only_the_mission_gateway_certificate_can_drive_the_vehicle(stack_factory, pki,
                                                                     tmp_path):
    st = stack_factory({"vehicle": {"tls": True, "pki": str(pki["good"])}})
    v = st.vehicle
    w = LinkWatch(st.session, v)
    sim_port = procs.free_port()
    st.start("sim", "sim", ["--listen-tcp", f"127.0.0.1:{sim_port}"])
    n0, e0, hdeg = st.cfg.vehicle.start
    h = math.radians(hdeg)
    seg = msg.Segment(seq=1, step=0, t=0.0, start=(n0, e0),
                      end=(n0 + 30 * math.cos(h), e0 + 30 * math.sin(h)), heading=h,
                      speed=1.6, depth=2.0, valid_until=600.0)
    pub = st.session.declare_publisher(keys.plan_segment(v))
    stop = threading.Event()

    def planner() -> None:       # a planner's segment, again and again, for any gateway
        while not stop.wait(0.5):
            pub.put(seg.encode())
    threading.Thread(target=planner, daemon=True).start()
    refused = 0
    try:
        attackers = [("forged", "another CA's gateway certificate"),
                     ("planner", "the mission CA's planner certificate"),
                     (None, "plain TCP")]
        for i, (which, what) in enumerate(attackers):
            cfg = mission_file(tmp_path / f"gw{i}.toml", which and pki[which])
            st.ps.start(f"gateway{i}", "services.gateway", procs.service_args(
                cfg, st.router, ["--vehicle", f"127.0.0.1:{sim_port}"]))
            w.until(lambda r=refused: w.sim.get("link_refused", 0) >= r + 2, 40,
                    f"the sim refusing {what}")
            st.ps.stop(f"gateway{i}")
            refused = w.sim["link_refused"]
        # no certificate at all, by hand: the vehicle sends nothing back
        answer = no_certificate_client(sim_port, pki["good"] / "ca.pem")
        assert not answer.startswith("received"), answer
        w.until(lambda: w.sim.get("link_refused", 0) >= refused + 1, 20, "no certificate")
        w.until(lambda: True, 2.5)   # a segment published meanwhile had its chance
        assert w.sim.get("connects", 0) == 0 and w.sim.get("segment_accepted", 0) == 0, w.sim
        assert w.sim.get("segment_duplicate", 0) == 0 and w.sim.get("frames_rejected", 0) == 0
        assert "link_up" not in w.events and "segment_accepted" not in w.events, w.events
        lines = [ln for ln in st.ps.procs["sim"].tail(400).splitlines()
                 if "vehicle link: refused" in ln]
        assert len(lines) == w.sim["link_refused"], lines
        assert any("unknown ca" in ln.lower() or "certificate" in ln for ln in lines), lines
        assert any("'planner', not 'gateway'" in ln for ln in lines), lines
        # the control: the mission's own gateway, against the same sim, drives the vehicle
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{sim_port}"])
        w.until(lambda: w.sim.get("segment_accepted", 0) >= 1, 40, "the right gateway")
        w.until(lambda: "segment_accepted" in w.events, 20, "segment_accepted event")
        assert "link_up" in w.events and w.sim["connects"] == 1
        assert w.sim["link_refused"] == len(lines)
    finally:
        stop.set()
        pub.undeclare()
        w.close()


def test_the_gateway_refuses_a_vehicle_with_a_certificate_of_another_ca(stack_factory,
                                                                        pki):
    """A listener posing as the vehicle computer, with a vehicle certificate of another CA:
    the gateway aborts every handshake (counted `link_refused`) and never sends a frame."""
    st = stack_factory({"vehicle": {"tls": True, "pki": str(pki["good"])}})
    w = LinkWatch(st.session, st.vehicle)
    ls = loopback_listener(8, 0.2)
    fake = security.link_context(mcfg.VehicleTable(start=(0.0, 0.0, 0.0), tls=True,
                                                   pki=str(pki["fake_vehicle"])), "vehicle")
    assert fake is not None
    results: list[str] = []
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = ls.accept()
            except OSError:
                continue
            conn.settimeout(5)
            try:
                s = security.link_wrap(fake, conn, "vehicle")
                results.append(f"linked, read {s.recv(65536)!r}")
                s.close()
            except OSError as e:
                results.append(f"refused: {e}")
    threading.Thread(target=serve, daemon=True).start()
    try:
        st.start("gateway", extra=["--vehicle", f"127.0.0.1:{ls.getsockname()[1]}"])
        w.until(lambda: w.gateway.get("link_refused", 0) >= 2, 40, "the gateway refusing")
        assert results and all(r.startswith("refused") for r in results), results
        assert "link_up" not in w.events
        assert "vehicle link TLS" in st.ps.procs["gateway"].tail(100)
    finally:
        stop.set()
        ls.close()
        w.close()


def test_bad_tls_settings_are_one_line_errors(tmp_path, pki):
    """A non-boolean tls, or a pki folder without this end's certificate: exit 2, one line."""
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "configs" / "claytor.toml").read_text().replace(
        "[vehicle]", '[vehicle]\ntls = "yes"', 1))
    nocert = mission_file(tmp_path / "nocert.toml", pki["forged"])   # has no vehicle.pem
    for cfg, module, want in ((bad, "sim", "[vehicle] tls: expected true or false"),
                              (nocert, "sim", "[vehicle] pki: the vehicle needs"),
                              (bad, "services.gateway", "[vehicle] tls: expected true or false")):
        r = subprocess.run([sys.executable, "-m", module, "--config", str(cfg)], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (module, r.stderr)
        assert r.stderr.count("\n") == 1 and want in r.stderr, r.stderr
    env = {**os.environ, security.ENV_VEHICLE_TLS: "maybe"}
    r = subprocess.run([sys.executable, "-m", "sim", "--config", str(REPO / "configs" /
                                                                     "claytor.toml")],
                       cwd=REPO, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "[vehicle] tls: expected true or false, got 'maybe'" \
        in r.stderr, r.stderr


def test_a_tls_end_hung_up_by_another_thread_fails_as_a_plain_socket_would(pki):
    """The link's threads: one reads (fr.read_frames), one writes, a third hangs up
    (fr.hang_up, with and without reset) mid-stream. Every time both end on the OSError or
    end of stream a plain socket gives. The two things that make it so are checked directly
    (the race itself is rare: 20 rounds with the stdlib's TLS socket did not hit it): a
    shutdown keeps the TLS object (the stdlib's drops it, under a reader in SSL_read), and
    a read that loses the race with close (the stdlib's ValueError) is an OSError."""
    from unittest import mock

    good = mcfg.VehicleTable(start=(0.0, 0.0, 0.0), tls=True, pki=str(pki["good"]))
    server, client = (security.link_context(good, r) for r in ("vehicle", "gateway"))
    assert server is not None and client is not None
    ls = loopback_listener(8, 5.0)
    errors: list[BaseException] = []

    def guarded(fn, *a) -> None:
        try:
            fn(*a)
        except OSError:
            pass
        except BaseException as e:   # what the I/O threads of the sim and gateway would die of
            errors.append(e)

    def write(s: ssl.SSLSocket) -> None:
        while True:
            s.sendall(b"\0" * 4096)

    for i in range(20):
        raw = socket.create_connection(("127.0.0.1", ls.getsockname()[1]), 5)
        conn, _ = ls.accept()
        conn.settimeout(5)
        accepted: list[ssl.SSLSocket] = []
        t = threading.Thread(target=lambda c=conn, got=accepted: got.append(
            security.link_wrap(server, c, "vehicle")))
        t.start()
        s = security.link_wrap(client, raw, "gateway")
        t.join(10)
        peer = accepted[0]
        threads = [threading.Thread(target=guarded, args=(fr.read_frames, s, threading.Event(),
                                                          lambda items: None)),
                   threading.Thread(target=guarded, args=(write, s))]
        for th in threads:
            th.start()
        time.sleep(0.01 * (i % 5))
        fr.hang_up(s, reset=bool(i % 2))
        if not i % 2:
            assert s._sslobj is not None      # shutdown kept the TLS object
            s.close()
        for th in threads:
            th.join(10)
            assert not th.is_alive()
        peer.close()
    ls.close()
    assert not errors, errors
    with mock.patch.object(ssl.SSLSocket, "recv", side_effect=ValueError("unwrapped")):
        with pytest.raises(OSError, match="link closed"):
            s.recv(1)
