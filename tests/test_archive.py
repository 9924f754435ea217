"""``piezo-hil archive``: a real daemon on loopback records runs; the archive fetches, verifies, indexes
and confirms them; a chunk damaged in flight is fetched again; retention on the rig then deletes
only what the archive confirmed."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from piezo_hil.apps.archive import Archiver, query
from piezo_hil.apps.archive.index import INDEX_NAME
from piezo_hil.service.runs import MARK_SUFFIX
from piezo_hil.service.runs_client import list_runs
from tests.conftest import ROOT, InProcessDaemon, Observer, closed_run, daemon_config, free_port, wait_for
from tests.test_runs import write_run

CHUNK = 65536


def record_steps(obs: Observer) -> Path:
    """One run with steps under two shapers; its path once closed."""
    arm = obs.send({"type": "arm", "label": "steps"}, timeout=30.0)
    assert arm["ok"], arm
    for cmd in ({"type": "shaper", "name": "zvd"}, {"type": "step", "target_um": 10.0},
                {"type": "step", "target_um": 0.0}, {"type": "shaper", "name": "zv"},
                {"type": "step", "target_um": 8.0}):
        assert obs.send(cmd, timeout=30.0)["ok"]
        time.sleep(0.25)
    assert obs.send({"type": "disarm"}, timeout=30.0)["ok"]
    return closed_run(arm["run"]).path


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("archive")
    port = free_port()
    rig = f"ar{port}"
    cfg = daemon_config(tmp, rig, port, {"commands": {"reply_timeout_s": 30.0}, "runs": {"max_chunk_bytes": CHUNK}})
    big = write_run(tmp / "runs", "big", 4.0, 1.7e9)
    with InProcessDaemon(cfg) as d:
        obs = Observer(port, rig)
        try:
            steps = record_steps(obs)
            yield {"port": port, "rig": rig, "obs": obs, "session": obs.client.session, "tmp": tmp,
                   "runs": tmp / "runs", "steps": steps, "big": big, "daemon": d}
        finally:
            obs.close()


def test_a_pass_stores_verifies_indexes_and_confirms_every_finished_run(lab, tmp_path):
    archiver = Archiver(lab["session"], tmp_path, chunk_bytes=CHUNK, name="test-archive")
    try:
        reports = archiver.run_pass()
        assert sorted(r["name"] for r in reports) == sorted([lab["big"].name, lab["steps"].name])
        assert all(r["action"] == "archived" and r["retries"] == 0 and r["chunks"] > 0 for r in reports), reports
        for original in (lab["big"], lab["steps"]):
            assert (tmp_path / lab["rig"] / original.name).read_bytes() == original.read_bytes()
        listed = {r["name"]: r for r in list_runs(lab["session"], lab["rig"])}
        assert all(listed[n]["archived"]["archive"] == "test-archive" for n in (lab["big"].name, lab["steps"].name))
        assert archiver.run_pass() == []  # nothing new
    finally:
        archiver.close()
    rows = query(tmp_path / INDEX_NAME, f"rig = '{lab['rig']}' AND shaper = 'zvd' AND step IS NOT NULL")
    assert [r["target_um"] for r in rows] == [10.0, 0.0]
    assert all(r["name"] == lab["steps"].name and r["label"] == "steps" for r in rows)
    assert rows[0]["overshoot_percent"] is not None and rows[0]["sample_rate_hz"] == 20_000.0
    (zv,) = query(tmp_path / INDEX_NAME, "shaper = 'zv'")
    assert zv["target_um"] == 8.0
    (big,) = query(tmp_path / INDEX_NAME, "label = 'big'")
    assert big["step"] is None and big["sample_count"] == 80_000 and big["bytes"] == lab["big"].stat().st_size


def test_a_chunk_damaged_in_flight_is_detected_and_fetched_again(lab, tmp_path):
    hits = []

    def flip(offset: int, data: bytes) -> bytes:
        if offset == CHUNK and len(hits) < 2:  # the second chunk arrives damaged twice
            hits.append(offset)
            return bytes([data[0] ^ 1]) + data[1:]
        return data

    archiver = Archiver(lab["session"], tmp_path, chunk_bytes=CHUNK, on_chunk=flip, rigs=[lab["rig"]])
    try:
        (report,) = [r for r in archiver.run_pass() if r["name"] == lab["big"].name]
    finally:
        archiver.close()
    assert report["action"] == "archived" and report["damaged"] == 2 and report["retries"] == 2, report
    assert (tmp_path / lab["rig"] / lab["big"].name).read_bytes() == lab["big"].read_bytes()


def test_a_lost_confirmation_is_renewed_without_a_transfer(lab, tmp_path):
    archiver = Archiver(lab["session"], tmp_path, chunk_bytes=CHUNK, rigs=[lab["rig"]])
    try:
        archiver.run_pass()
        (lab["runs"] / (lab["steps"].name + MARK_SUFFIX)).unlink()
        (report,) = archiver.run_pass()
        assert report == {"rig": lab["rig"], "name": lab["steps"].name, "action": "confirmed",
                          "bytes": lab["steps"].stat().st_size}
        assert (lab["runs"] / (lab["steps"].name + MARK_SUFFIX)).exists()
    finally:
        archiver.close()


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "piezo_hil.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_the_command_line_archives_and_queries(lab, tmp_path):
    ep = f"tcp/127.0.0.1:{lab['port']}"
    out = cli("archive", "--dir", str(tmp_path), "--connect", ep, "--once", "--json", "--chunk-bytes", str(CHUNK))
    assert out.returncode == 0, out.stderr
    names = sorted(json.loads(line)["name"] for line in out.stdout.splitlines())
    assert names == sorted([lab["big"].name, lab["steps"].name])
    where = "shaper = 'zvd' AND target_um > 5"
    out = cli("runs", "--dir", str(tmp_path), "--where", where, "--json")
    assert out.returncode == 0, out.stderr
    assert [(r["name"], r["target_um"]) for r in json.loads(out.stdout)] == [(lab["steps"].name, 10.0)]
    out = cli("runs", "--dir", str(tmp_path), "--where", where)
    assert out.returncode == 0 and lab["steps"].name in out.stdout and "zvd" in out.stdout
    out = cli("runs", "--dir", str(tmp_path), "--where", "1; DROP TABLE runs")
    assert out.returncode == 2 and "';'" in out.stderr
    out = cli("runs", "--dir", str(tmp_path), "--where", "name IN (SELECT name FROM sqlite_master)")
    assert out.returncode == 2 and "sqlite_master.name is prohibited" in out.stderr
    assert len(json.loads(cli("runs", "--dir", str(tmp_path), "--json").stdout)) >= 4
    out = cli("runs", "--connect", ep, "--json", "--where", f"rig = '{lab['rig']}' AND label = 'big'")
    assert out.returncode == 0, out.stderr
    (live,) = json.loads(out.stdout)
    assert live["name"] == lab["big"].name and live["archived_time"] is not None
    out = cli("runs", "--connect", ep)
    assert out.returncode == 0 and lab["steps"].name in out.stdout and "archived" in out.stdout


def test_retention_deletes_what_the_archive_confirmed_and_never_the_rest(tmp_path):
    port = free_port()
    rig = f"rt{port}"
    cfg = daemon_config(tmp_path, rig, port, {"commands": {"reply_timeout_s": 30.0},
                                              "runs": {"retention_gb": 1e-9, "prune_interval_s": 0.1}})
    old = [write_run(tmp_path / "runs", f"old{i}", 0.5, 1.7e9 + i) for i in range(2)]
    with InProcessDaemon(cfg) as d:
        obs = Observer(port, rig)
        try:
            # far over the limit, but nothing is archived: nothing is deleted
            first = wait_for(lambda: (s := obs.client.status()).get("runs_disk") and s["runs_disk"], 20, "runs_disk")
            later = wait_for(lambda: (s := obs.client.status())["runs_disk"]["checked_time"] > first["checked_time"]
                             and s["runs_disk"], 20, "another disk check")
            assert later["unarchived"] == 2 and all(p.exists() for p in old)
            arm = obs.send({"type": "arm", "label": "live"}, timeout=30.0)
            assert arm["ok"], arm
            archiver = Archiver(obs.client.session, tmp_path / "archive", rigs=[rig])
            try:
                reports = archiver.run_pass()
            finally:
                archiver.close()
            assert sorted(r["name"] for r in reports) == sorted(p.name for p in old)
            wait_for(lambda: not any(p.exists() for p in old), 20, "the archived runs to be pruned")
            assert all((tmp_path / "archive" / rig / p.name).is_file() for p in old)
            assert obs.send({"type": "disarm"}, timeout=30.0)["ok"]
            live = closed_run(arm["run"]).path
            mark = obs.client.status()["runs_disk"]["checked_time"]
            wait_for(lambda: obs.client.status()["runs_disk"]["checked_time"] > mark + 0.3, 20, "more disk checks")
            assert live.exists(), "an unarchived run was pruned"
            assert obs.client.status()["runs_disk"]["unarchived"] == 1
        finally:
            obs.close()


def test_a_run_cut_by_a_crash_is_archived_as_truncated(tmp_path):
    port = free_port()
    rig = f"ac{port}"
    cfg = daemon_config(tmp_path, rig, port)
    cut = write_run(tmp_path / "runs", "cut", 2.0, 1.7e9, close=False)  # no summary, no footer: a crash
    with InProcessDaemon(cfg):
        obs = Observer(port, rig)
        try:
            (listed,) = list_runs(obs.client.session, rig)
            assert listed["finished"] and listed["truncated"] and listed["summary"]["sample_count"] > 0
            archiver = Archiver(obs.client.session, tmp_path / "archive", rigs=[rig])
            try:
                (report,) = archiver.run_pass()
            finally:
                archiver.close()
            assert report["action"] == "archived" and report["chunks"] > 0, report
            assert (tmp_path / "archive" / rig / cut.name).read_bytes() == cut.read_bytes()
            (row,) = query(tmp_path / "archive" / INDEX_NAME)
            assert row["truncated"] == 1 and row["sample_count"] == listed["summary"]["sample_count"]
            assert list_runs(obs.client.session, rig)[0]["archived"]["size"] == cut.stat().st_size
        finally:
            obs.close()


def test_through_a_zenoh_router_two_rigs_are_found_listed_and_archived(tmp_path):
    from piezo_hil.service.zenoh_session import open_session

    router_port = free_port()
    router = open_session(listen=[f"tcp/127.0.0.1:{router_port}"], mode="router")
    endpoint = f"tcp/127.0.0.1:{router_port}"
    daemons, names = [], []
    try:
        for i in range(2):
            port = free_port()
            rig = f"rr{i}-{port}"
            (tmp_path / rig).mkdir()
            cfg = daemon_config(tmp_path / rig, rig, port, {"zenoh": {"connect": [endpoint], "listen": []}})
            names.append(write_run(tmp_path / rig / "runs", f"on-{i}", 0.5, 1.7e9 + i).name)
            daemons.append(InProcessDaemon(cfg).__enter__())
        out = cli("archive", "--dir", str(tmp_path / "archive"), "--connect", endpoint, "--once", "--json")
        assert out.returncode == 0, out.stderr
        got = sorted((json.loads(line)["rig"], json.loads(line)["name"]) for line in out.stdout.splitlines())
        assert [n for _, n in got] == sorted(names) and len({r for r, _ in got}) == 2
        out = cli("runs", "--connect", endpoint, "--json")
        assert sorted(r["name"] for r in json.loads(out.stdout)) == sorted(names)
        assert all(r["archived_time"] for r in json.loads(out.stdout))
    finally:
        for d in daemons:
            d.__exit__(None, None, None)
        router.close()
