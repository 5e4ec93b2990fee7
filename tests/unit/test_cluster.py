"""`isobath experiment --cluster`'s bad input (one line, exit 2) and the local path's
independence of dask (the cluster itself: tests/integration/test_cluster.py)."""

from __future__ import annotations

import subprocess
import sys

from isobath import cli, cluster

EXPERIMENT = ["experiment", "--planners", "lawnmower", "--seeds", "1", "--steps", "2"]


def one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "Traceback" not in "\n".join(err)
    return err[-1]


def test_cluster_and_distributed_exclude_each_other(tmp_path, capsys):
    assert cli.main([*EXPERIMENT, "--cluster", "tcp://127.0.0.1:1", "--distributed",
                     "--out", str(tmp_path)]) == 2
    assert "--cluster and --distributed" in one_error(capsys)


def test_no_scheduler_is_one_line(tmp_path, capsys, monkeypatch):
    from isobath.procs import free_port
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    addr = f"tcp://127.0.0.1:{free_port()}"          # nothing listens there
    assert cli.main([*EXPERIMENT, "--cluster", addr, "--out", str(tmp_path)]) == 2
    assert one_error(capsys).startswith(f"error: --cluster {addr}: no scheduler answered")


def test_negative_retries(tmp_path, capsys):
    assert cli.main([*EXPERIMENT, "--cluster", "tcp://127.0.0.1:1", "--retries", "-1",
                     "--out", str(tmp_path)]) == 2
    assert "--retries -1: expected 0 or more" in one_error(capsys)


def test_without_dask_the_cluster_path_says_what_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)     # import distributed fails
    assert cli.main([*EXPERIMENT, "--cluster", "tcp://127.0.0.1:1", "--out",
                     str(tmp_path)]) == 2
    assert "pip install 'isobath[cluster]'" in one_error(capsys)


def test_the_local_path_never_imports_dask():
    code = ("import sys; from isobath import cli, experiment, inprocess, summary; "
            "import services.planner.core.receding_horizon, services.mapping.core; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_terrain_names_follow_content(tmp_path):
    a, b, c = (tmp_path / n for n in ("a.npz", "b.npz", "c.npz"))
    a.write_bytes(b"one")
    b.write_bytes(b"one")
    c.write_bytes(b"two")
    assert cluster.terrain_file(a) == cluster.terrain_file(b) != cluster.terrain_file(c)
    assert cluster.terrain_file(a).startswith("isobath-terrain-")
