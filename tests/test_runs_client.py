"""A rig's runs through Zenoh: a real daemon on loopback, its queryables and the client functions.

The daemon serves ``piezo/<rig>/runs`` (list), ``runs/<name>`` (chunks) and
``runs/<name>/archived`` (confirmation); :mod:`piezo_hil.service.runs_client` lists,
fetches (verifying each chunk, retrying a damaged one) and confirms. Fetched files are
read back with the mcap library.
"""

from __future__ import annotations

import json
import time
import zlib
from pathlib import Path

import pytest
from mcap.reader import make_reader

from piezo_hil.errors import CommandError, RecordingError
from piezo_hil.service.runs_client import confirm_archived, fetch_run, file_crc32, find_rigs, list_all_runs, list_runs
from tests.conftest import InProcessDaemon, Observer, daemon_config, free_port, wait_for
from tests.test_runs import write_run


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runsq")
    port = free_port()
    name = f"rq{port}"
    cfg = daemon_config(tmp, name, port, {"commands": {"reply_timeout_s": 30.0},
                                          "runs": {"max_chunk_bytes": 65536}})
    runs = tmp / "runs"
    big = write_run(runs, "big", 6.0, 1.7e9)  # several chunks of 64 KiB
    small = write_run(runs, "small", 0.3, 1.7e9 + 10)
    with InProcessDaemon(cfg) as d:
        obs = Observer(port, name)
        try:
            yield {"daemon": d, "obs": obs, "session": obs.client.session, "rig": name, "runs": runs,
                   "big": big, "small": small, "tmp": tmp}
        finally:
            obs.close()


def test_the_listing_names_every_run_with_its_summary(rig):
    runs = list_runs(rig["session"], rig["rig"])
    by = {r["name"]: r for r in runs}
    assert set(by) == {rig["big"].name, rig["small"].name}
    big = by[rig["big"].name]
    assert big["finished"] and big["bytes"] == rig["big"].stat().st_size and big["label"] == "big"
    assert big["summary"]["sample_count"] == 120_000 and big["archived"] is None
    assert list_all_runs(rig["session"])[rig["rig"]] == runs
    assert rig["rig"] in find_rigs(rig["session"])
    with pytest.raises(CommandError, match="no daemon answered"):
        list_runs(rig["session"], "nobody-here", timeout=0.5)


def test_a_fetched_run_is_the_rigs_file_and_reads_back(rig, tmp_path):
    stats = {}
    path = fetch_run(rig["session"], rig["rig"], rig["big"].name, tmp_path, chunk_bytes=65536, stats=stats)
    assert path == tmp_path / rig["big"].name
    assert path.read_bytes() == rig["big"].read_bytes()
    assert stats["chunks"] == -(-rig["big"].stat().st_size // 65536) and stats["retries"] == 0
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count > 0 and summary.chunk_indexes
    assert not list(tmp_path.glob(".*.part"))


def test_a_chunk_damaged_in_flight_is_detected_and_fetched_again(rig, tmp_path):
    damaged = []

    def flip_once(offset: int, data: bytes) -> bytes:
        if offset == 2 * 65536 and not damaged:
            damaged.append(offset)
            return data[:100] + bytes([data[100] ^ 0xFF]) + data[101:]
        return data

    stats = {}
    path = fetch_run(rig["session"], rig["rig"], rig["big"].name, tmp_path, chunk_bytes=65536, on_chunk=flip_once,
                     stats=stats)
    assert damaged == [2 * 65536] and stats["damaged"] == 1 and stats["retries"] == 1
    assert path.read_bytes() == rig["big"].read_bytes()


def test_a_chunk_damaged_every_time_fails_and_leaves_no_file(rig, tmp_path):
    def truncate(offset: int, data: bytes) -> bytes:
        return data[:-1] if offset == 0 else data

    with pytest.raises(RecordingError, match="offset 0"):
        fetch_run(rig["session"], rig["rig"], rig["big"].name, tmp_path, chunk_bytes=65536, on_chunk=truncate,
                  retries=2)
    assert list(tmp_path.iterdir()) == []


def _raw(session, key: str) -> list:
    return list(session.get(key, timeout=3.0))


@pytest.mark.parametrize("leaf", ["..", "../daemon-x.toml", "%2e%2e", "etc/passwd", "runs/../../x.mcap",
                                  "nope.mcap"])
def test_keys_outside_the_listed_runs_get_no_bytes(rig, leaf):
    (rig["tmp"] / "outside.mcap").write_bytes(rig["small"].read_bytes())
    replies = _raw(rig["session"], f"piezo/{rig['rig']}/runs/{leaf}")
    assert all(r.ok is None for r in replies), [str(r.ok.key_expr) for r in replies if r.ok is not None]


def test_a_symlinked_run_is_not_served(rig):
    link = rig["runs"] / "20990101T000000.000Z_x_link.mcap"
    link.symlink_to(rig["tmp"] / "outside.mcap")
    (rig["tmp"] / "outside.mcap").write_bytes(rig["small"].read_bytes())
    try:
        assert link.name not in [r["name"] for r in list_runs(rig["session"], rig["rig"])]
        (reply,) = _raw(rig["session"], f"piezo/{rig['rig']}/runs/{link.name}")
        assert reply.ok is None and "no such run" in json.loads(reply.err.payload.to_bytes())["error"]
    finally:
        link.unlink()


def test_a_wildcard_fetch_is_not_answered_with_bytes(rig):
    replies = _raw(rig["session"], f"piezo/{rig['rig']}/runs/*")
    assert all(r.ok is None or str(r.ok.key_expr).endswith("/runs") for r in replies)
    assert not [r for r in replies if r.ok is not None and r.ok.attachment is not None]


def test_a_run_being_written_is_listed_unfinished_and_refused(rig, tmp_path):
    obs = rig["obs"]
    reply = obs.send({"type": "arm", "label": "live"}, timeout=30.0)
    assert reply["ok"], reply
    name = Path(reply["run"]).name
    try:
        live = wait_for(lambda: next((r for r in list_runs(rig["session"], rig["rig"]) if r["name"] == name), None),
                        20, "the open run in the listing")
        assert live["finished"] is False and live["summary"] is None and live["label"] == "live"
        with pytest.raises(RecordingError, match="still being written"):
            fetch_run(rig["session"], rig["rig"], name, tmp_path, chunk_bytes=65536)
        with pytest.raises(CommandError, match="still being written"):
            confirm_archived(rig["session"], rig["rig"], name, 1, 0, "t")
    finally:
        assert obs.send({"type": "disarm"}, timeout=30.0)["ok"]
    done = wait_for(lambda: next((r for r in list_runs(rig["session"], rig["rig"])
                                  if r["name"] == name and r["finished"]), None), 30, "the run to finish")
    assert done["summary"]["sample_count"] > 0
    path = fetch_run(rig["session"], rig["rig"], name, tmp_path, chunk_bytes=65536)
    assert path.read_bytes() == (rig["runs"] / name).read_bytes()


def test_a_confirmation_is_checked_and_shows_in_listing_and_status(rig, tmp_path):
    path = fetch_run(rig["session"], rig["rig"], rig["small"].name, tmp_path, chunk_bytes=65536)
    size, crc = file_crc32(path)
    assert crc == zlib.crc32(rig["small"].read_bytes())
    with pytest.raises(CommandError, match="CRC-32"):
        confirm_archived(rig["session"], rig["rig"], rig["small"].name, size, crc ^ 1, "test-archive")
    mark = confirm_archived(rig["session"], rig["rig"], rig["small"].name, size, crc, "test-archive")
    assert mark["archive"] == "test-archive" and mark["size"] == size
    listed = {r["name"]: r for r in list_runs(rig["session"], rig["rig"])}
    assert listed[rig["small"].name]["archived"]["crc32"] == crc
    assert listed[rig["big"].name]["archived"] is None
    status = wait_for(lambda: (s := rig["obs"].client.status()).get("runs_disk") and s["runs_disk"]["archived"] >= 1
                      and s, 20, "runs_disk in status")
    disk = status["runs_disk"]
    assert disk["free_bytes"] > 0 and disk["total_bytes"] >= disk["free_bytes"] and disk["runs"] >= 2


def test_concurrent_fetches_beyond_the_bound_are_retried_not_lost(rig, tmp_path):
    import threading

    results, errors = [], []

    def one(i: int) -> None:
        try:
            results.append(fetch_run(rig["session"], rig["rig"], rig["big"].name, tmp_path / str(i),
                                     chunk_bytes=65536, window=8, retries=10))
        except Exception as err:  # reported below
            errors.append(err)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    want = rig["big"].read_bytes()
    assert len(results) == 3 and all(p.read_bytes() == want for p in results)


def test_with_security_observers_list_and_fetch_and_only_archivers_confirm(tmp_path):
    from piezo_hil.service.security import client_options
    from piezo_hil.service.zenoh_session import open_session
    from tests.conftest import DaemonProcess
    from tests.test_access_control import secret_file

    users = {"operator": "op-pw", "viewer": "view-pw", "keeper": "keep-pw"}
    secret_file(tmp_path / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()))
    port = free_port()
    name = f"rs{port}"
    cfg = daemon_config(tmp_path, name, port, {"security": {
        "enabled": True, "dictionary_file": str(tmp_path / "users.txt"), "operators": ["operator"],
        "archivers": ["keeper"]}})
    run = write_run(tmp_path / "runs", "secure", 0.5, 1.7e9)
    daemon = DaemonProcess(cfg)
    sessions = []
    try:
        daemon.wait_serving()

        def session(user):
            s = open_session(connect=[f"tcp/127.0.0.1:{port}"], mode="client",
                             extra=client_options(user, users[user]))
            sessions.append(s)
            return s

        viewer, keeper = session("viewer"), session("keeper")
        listed = wait_for(lambda: _try_list(viewer, name), 20, "the viewer's listing")
        assert [r["name"] for r in listed] == [run.name]
        assert rig_in(find_rigs(viewer), name) and [r["name"] for r in list_all_runs(viewer)[name]] == [run.name]
        path = fetch_run(viewer, name, run.name, tmp_path / "got.mcap")
        size, crc = file_crc32(path)
        assert path.read_bytes() == run.read_bytes()
        with pytest.raises(CommandError, match="no reply"):
            confirm_archived(viewer, name, run.name, size, crc, "viewer", timeout=2.0)
        assert list_runs(viewer, name)[0]["archived"] is None
        mark = confirm_archived(keeper, name, run.name, size, crc, "keeper")
        assert list_runs(viewer, name)[0]["archived"] == mark
    finally:
        for s in sessions:
            s.close()
        assert daemon.stop() == 0, "".join(daemon.stderr)


def _try_list(session, rig):
    try:
        return list_runs(session, rig, timeout=1.0)
    except CommandError:
        return None


def rig_in(rigs, rig):
    return rig in rigs


def test_archivers_must_be_users_of_the_dictionary(tmp_path):
    from piezo_hil.edges.config import load_config
    from piezo_hil.errors import ConfigError
    from piezo_hil.service.security import session_options
    from tests.test_access_control import secret_file

    secret_file(tmp_path / "users.txt", "operator:a\nkeeper:b\n")
    base = {"enabled": True, "dictionary_file": str(tmp_path / "users.txt"), "operators": ["operator"]}
    cfg = load_config(daemon_config(tmp_path, "r1", 1, {"security": {**base, "archivers": ["nobody"]}}))
    with pytest.raises(ConfigError, match=r"security.archivers: \['nobody'\] not in"):
        session_options(cfg)
    cfg = load_config(daemon_config(tmp_path, "r1", 1, {"security": {**base, "archivers": ["keeper"]}}))
    policies = session_options(cfg)["access_control"]["policies"]
    assert policies[2]["subjects"] == ["operators", "archivers"] and "archive-in" in policies[2]["rules"]
    assert "archive-in" not in policies[0]["rules"]
