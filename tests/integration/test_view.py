"""`isobath view` (and `isobath follow`) against a real simulated mission: every service its
own process (as in conftest), the view a separate process, and independent clients of its
Foxglove WebSocket server: the `websockets` package (decoding with Foxglove's published
protobuf schemas, `foxglove-schemas-protobuf`) and a headless Chromium (Debian's
`chromium`, driven by Playwright) on a small page, tests/integration/foxglove_client.html.
Late join: both commands joined mid-mission to a mission of non-default length show its
length, fill what they missed and exit 0; they exit 1 with the reason when its services die.
"""

from __future__ import annotations

import json
import re
import signal
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from scipy.spatial.transform import Rotation
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from isobath import procs
from proto import keys
from proto import messages as msg

from .conftest import REPO, Stack, get_until

pytestmark = pytest.mark.integration
STEPS = 10
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
PAGE = Path(__file__).with_name("foxglove_client.html")
CHROMIUM = "/usr/bin/chromium"
#: what a Foxglove user relies on: topic → well-known schema
EXPECTED = {"/map/mean": "foxglove.Grid", "/map/std": "foxglove.Grid",
            "/samples": "foxglove.PointCloud", "/tf": "foxglove.FrameTransform",
            "/tf_static": "foxglove.FrameTransform", "/vehicle/pose": "foxglove.PoseInFrame",
            "/log": "foxglove.Log",
            **{f"/scene/{n}": "foxglove.SceneUpdate" for n in (
                "area", "prior", "executed", "track", "planned", "terminal", "contingency",
                "isobath", "isobath_true")}}
JSON_TOPICS = ("/isobath/bound", "/isobath/epoch", "/isobath/history", "/isobath/status")
MISSION = {"planner": {"kind": "lawnmower"}, "mapping": {"grid_period_s": 1.0}}


def start_mission(st: Stack, ready_s: float = 120.0) -> None:
    """Logger, mapping, navigation, sim, gateway and planner on the stack's router (the
    order of `isobath mission`), each waited for; the lockstep mission starts when the
    planner is up."""
    port = procs.free_port()
    for name, module, extra in (("logger", None, ["--out", str(st.tmp)]),
                                ("mapping", None, []), ("navigation", None, []),
                                ("sim", "sim", ["--listen-tcp", f"127.0.0.1:{port}"]),
                                ("gateway", None, ["--vehicle", f"127.0.0.1:{port}"]),
                                ("planner", None, [])):
        st.start(name, module, extra, wait=False)
        st.live.wait(name, ready_s, st.ps)


def command(st: Stack, name: str, *args: str) -> procs.Proc:
    """`isobath NAME --connect ROUTER ARGS` as its own process (output in logs/NAME.log)."""
    return st.ps.start(name, "isobath", [name.split("-")[0], "--connect", st.router, *args])


def wait_exit(p: procs.Proc, timeout: float) -> int:
    try:
        return p.popen.wait(timeout=timeout)
    except Exception:
        raise AssertionError(f"{p.name} still running after {timeout} s:\n{p.tail()}") from None


def predict(st: Stack, points: np.ndarray) -> msg.PredictReply:
    req = msg.PredictRequest(points=np.ascontiguousarray(points, float)).encode()
    for r in st.session.get(keys.map_predict(st.vehicle), payload=req, timeout=10.0):
        if r.ok is not None:
            return msg.PredictReply.decode(r.ok.payload.to_bytes())
    raise AssertionError("mapping did not answer predict")


class Client:
    """An independent Foxglove WebSocket client: subscribes to every advertised channel and
    keeps each message's payload by topic."""

    def __init__(self, port: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                  max_size=None, open_timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        self.channels: dict[int, dict] = {}
        self.topic_of: dict[int, str] = {}
        self.got: dict[str, list[bytes]] = defaultdict(list)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                m = self.ws.recv(timeout=left)
            except (TimeoutError, ConnectionClosed):     # quiet, or the view has exited
                return
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "advertise":
                    subs = []
                    for c in d["channels"]:
                        self.channels[c["id"]] = c
                        sid = len(self.topic_of) + 1
                        self.topic_of[sid] = c["topic"]
                        subs.append({"id": sid, "channelId": c["id"]})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif m[0] == 1:   # message data: op, subscription id, log time, payload
                self.got[self.topic_of[int.from_bytes(m[1:5], "little")]].append(m[13:])

    def json(self, topic: str) -> list[dict]:
        return [json.loads(p) for p in self.got[topic]]

    def advertised(self) -> dict[str, tuple[str, str]]:
        return {c["topic"]: (c["schemaName"], c["encoding"]) for c in self.channels.values()}


def grid_cells(g: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (north, east) of a foxglove.Grid in its frame, from its pose (scipy's
    rotation of the pose quaternion), and its float64 values (rows, columns)."""
    rows = len(g.data) // g.row_stride
    i, j = np.meshgrid(np.arange(g.column_count), np.arange(rows))
    local = np.column_stack([(i.ravel() + 0.5) * g.cell_size.x,
                             (j.ravel() + 0.5) * g.cell_size.y, np.zeros(i.size)])
    q = g.pose.orientation
    p = g.pose.position
    xyz = Rotation.from_quat([q.x, q.y, q.z, q.w]).apply(local) + [p.x, p.y, p.z]
    assert [f.type for f in g.fields] == [PackedElementField.FLOAT64]
    vals = np.frombuffer(g.data, "<f8").reshape(rows, g.column_count)
    return xyz[:, :2], vals.ravel()


@pytest.fixture(scope="module")
def mission_view(tmp_path_factory, request):
    """A 10-step lockstep mission with `isobath view` attached from its start."""
    st = Stack(tmp_path_factory.mktemp("view"), {"mission": {"steps": STEPS}, **MISSION})
    port = procs.free_port()
    view = command(st, "view", "--config", str(st.cfg_path), "--port", str(port),
                   "--linger", "600")
    try:
        start_mission(st)
        yield st, port, view
        view.popen.send_signal(signal.SIGTERM)        # a docker stop: exit 0
        assert wait_exit(view, 20) == 0, view.tail()
    except BaseException:
        print(st.logs())
        raise
    finally:
        for p in st.ps.procs.values():
            if p.name == "view" and p.alive():
                p.popen.send_signal(signal.SIGKILL)
        st.close()


def test_websocket_client_decodes_grid_and_scene_equal_to_mapping(mission_view):
    st, port, view = mission_view
    c = Client(port)
    deadline, final = time.monotonic() + 300, None
    while time.monotonic() < deadline:
        c.pump(1.0)
        status = (c.json("/isobath/status") or [{}])[-1]
        if status.get("executed") == STEPS and final is None:
            final = predict(st, np.zeros((1, 2))).seq
        if final is not None and status.get("grid_seq") == final:
            c.pump(2.5)      # the grid of that seq, sent with that status or the next
            break
    else:
        raise AssertionError(f"no complete mission with its final grid: {status}\n{st.logs()}")
    ads = c.advertised()
    for topic, schema in EXPECTED.items():
        assert ads.get(topic) == (schema, "protobuf"), (topic, ads.get(topic))
    for topic in JSON_TOPICS:
        assert ads[topic][1] == "json"
    layout = json.loads((REPO / "docs/foxglove/isobath-layout.json").read_text())
    used = set(re.findall(r'"(/(?:map|scene|samples|vehicle|isobath|log)[^"]*)"',
                          json.dumps(layout)))
    used = {u.split(".")[0] for u in used} - {"/vehicle/fix"}  # (a mission with an origin)
    assert len(used) > 10 and used <= set(ads), used - set(ads)

    for field in ("mean", "std"):   # the last grid equals mapping's predict at its cells
        g = Grid.FromString(c.got[f"/map/{field}"][-1])
        assert g.frame_id == "ned" and g.fields[0].name == field
        cells, vals = grid_cells(g)
        ans = predict(st, cells)
        assert ans.seq == final
        want = ans.mean if field == "mean" else ans.std
        ok = np.isfinite(vals)
        assert ok.sum() > 100
        np.testing.assert_allclose(vals[ok], want[ok], rtol=0, atol=1e-6)

    area = SceneUpdate.FromString(c.got["/scene/area"][-1]).entities[0]
    pts = [(p.x, p.y) for p in area.lines[0].points]
    poly = [tuple(v) for v in st.cfg.area.polygon]
    assert area.id == "area" and pts == poly + poly[:1]
    ex = SceneUpdate.FromString(c.got["/scene/executed"][-1]).entities[0].lines[0].points
    assert len(ex) == STEPS + 1 and (ex[0].x, ex[0].y) == tuple(st.cfg.vehicle.start[:2])
    assert SceneUpdate.FromString(c.got["/scene/isobath_true"][-1]).entities[0].lines
    cloud = PointCloud.FromString(c.got["/samples"][-1])
    assert len(cloud.data) // cloud.point_stride == final
    bounds = c.json("/isobath/bound")
    assert [b["step"] for b in bounds] == list(range(STEPS))
    hist = c.json("/isobath/history")[-1]
    assert hist["cumulative_reward"] == [b["cumulative_reward"] for b in bounds]
    assert c.got["/tf"] and c.got["/vehicle/pose"] and c.got["/log"]


def test_browser_page_receives_the_view(mission_view):
    from playwright.sync_api import sync_playwright
    st, port, view = mission_view
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} missing: `make setup` installs Debian's chromium"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto(f"{PAGE.as_uri()}?ws=ws://127.0.0.1:{port}")
            page.wait_for_function("() => window.result.status && "
                                   "(window.result.counts['/map/mean'] || 0) > 0 && "
                                   "(window.result.counts['/scene/area'] || 0) > 0",
                                   timeout=120_000)
            r = page.evaluate("() => window.result")
        finally:
            browser.close()
    assert r["open"] and r["protocol"] in SUBPROTOCOLS and not r["errors"], r
    ads = {c["topic"]: c["schemaName"] for c in r["channels"]}
    assert all(ads.get(t) == s for t, s in EXPECTED.items()), ads
    assert r["status"]["mission_steps"] == STEPS


def _progress(text: str) -> list[tuple[int, int]]:
    return [(int(a), int(b)) for a, b in re.findall(r"step +(\d+)/(\d+)", text)]


def test_follow_and_view_joined_late_show_the_real_length_and_exit_0(stack_factory):
    steps = 30                    # not the default 100 of the mission file they are given
    st = stack_factory({"mission": {"steps": steps}, **MISSION})
    bounds = st.subscribe(keys.plan_bound(st.vehicle))
    start_mission(st)
    get_until(bounds, lambda k, p: msg.Bound.decode(p).step >= 3, timeout=120)
    default = str(REPO / "configs" / "claytor.toml")
    port = procs.free_port()
    follow = command(st, "follow", "--config", default, "--interval", "1")
    # the linger is the view's window for the samples it still lacks after the mission (it
    # re-asks mapping's snapshot every 2 s): 8 s was short for a loaded machine's queries
    view = command(st, "view", "--config", default, "--port", str(port), "--linger", "20")
    c = Client(port)
    c.pump(3.0)
    assert wait_exit(follow, 180) == 0, follow.tail()
    while view.alive():             # until the view exits (its linger after the mission)
        c.pump(0.5)
    assert wait_exit(view, 30) == 0, view.tail()
    text = follow.log_path.read_text()
    seen = _progress(text)
    assert seen and seen[0][0] >= 3, text            # joined late ...
    assert seen[-1] == (steps, steps), text          # ... and knew the length
    assert f"mission complete: {steps} steps" in text
    assert f"mission complete: {steps} steps" in view.log_path.read_text()
    hist = c.json("/isobath/history")[-1]            # what the view missed, filled
    assert hist["step"] == list(range(steps)), hist["step"]
    status = c.json("/isobath/status")[-1]
    final = predict(st, np.zeros((1, 2))).seq
    assert status["mission_steps"] == steps and status["samples"] == final, status


def test_follow_and_view_exit_1_when_the_services_vanish(stack_factory):
    st = stack_factory({"mission": {"steps": 60}, **MISSION})
    bounds = st.subscribe(keys.plan_bound(st.vehicle))
    start_mission(st)
    get_until(bounds, lambda k, p: msg.Bound.decode(p).step >= 1, timeout=120)
    lost = ["--lost-timeout", "3"]
    follow = command(st, "follow", "--config", str(st.cfg_path), *lost)
    view = command(st, "view", "--config", str(st.cfg_path), "--port",
                   str(procs.free_port()), *lost)
    deadline = time.monotonic() + 60
    while not all(re.search(r"services up: .*planner", p.log_path.read_text())
                  for p in (follow, view)):
        assert time.monotonic() < deadline, follow.tail() + view.tail()
        time.sleep(0.3)
    for name in procs.stop_order():
        st.ps.procs[name].popen.send_signal(signal.SIGKILL)
    for p in (follow, view):
        assert wait_exit(p, 60) == 1, p.tail()
        text = p.log_path.read_text()
        assert "services vanished before it completed" in text, text
        assert "planner has been gone" in text and "mission complete" not in text
