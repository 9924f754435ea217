"""Retention of the run folder (piezo_hil.service.retention) on real run files: only confirmed runs go."""

from __future__ import annotations

import json
import zlib

from piezo_hil.edges.config import RunsConfig
from piezo_hil.service.retention import Retention
from piezo_hil.service.runs import MARK_SUFFIX, RunCatalog
from tests.test_runs import confirm, folder, write_run  # noqa: F401  (folder: the fixture)


def test_retention_prunes_the_oldest_archived_runs_only(folder):  # noqa: F811
    runs, paths = folder
    sizes = [p.stat().st_size for p in paths]
    # room for the newest run only: the two older ones must go, but only the archived one may
    cfg = RunsConfig(retention_gb=(sizes[2] + 1) / 1e9)
    cat = RunCatalog(runs)
    ret = Retention(cat, cfg)
    cat.on_confirmed = ret.prune
    assert ret.prune() == []  # nothing archived: nothing deleted, whatever the limit
    assert all(p.exists() for p in paths)
    confirm(cat, paths[1])  # confirming prunes at once
    assert not paths[1].exists() and not (runs / (paths[1].name + MARK_SUFFIX)).exists()
    assert paths[0].exists() and paths[2].exists()
    disk = ret.disk()
    assert disk["runs"] == 2 and disk["unarchived"] == 2 and disk["run_bytes"] == sizes[0] + sizes[2]
    assert disk["free_bytes"] > 0


def test_keep_free_never_deletes_unarchived_or_written_runs(folder):  # noqa: F811
    runs, paths = folder
    cat = RunCatalog(runs, writing=lambda: frozenset({paths[2].name}))
    ret = Retention(cat, RunsConfig(keep_free_gb=1e6))
    for p in paths[1:]:
        p_data = p.read_bytes()
        (runs / (p.name + MARK_SUFFIX)).write_text(json.dumps({"size": len(p_data), "crc32": zlib.crc32(p_data),
                                                               "archive": "t"}))
    # 1 PB free can never be met: every archived, finished run goes; the unarchived and the written stay
    assert ret.prune() == [paths[1].name]
    assert paths[0].exists() and not paths[1].exists() and paths[2].exists()


def test_without_a_limit_nothing_is_pruned(folder):  # noqa: F811
    runs, paths = folder
    cat = RunCatalog(runs)
    ret = Retention(cat)
    for p in paths:
        confirm(cat, p)
    assert ret.prune() == [] and all(p.exists() for p in paths)
    assert ret.disk()["archived"] == 3


def test_the_disk_figures_of_a_missing_folder(tmp_path):
    ret = Retention(RunCatalog(tmp_path / "not-yet"), RunsConfig(retention_gb=1.0))
    assert ret.disk() is None and ret.prune() == []
    disk = ret.disk()
    assert disk["runs"] == 0 and disk["free_bytes"] > 0 and disk["total_bytes"] >= disk["free_bytes"]
    assert not (tmp_path / "not-yet").exists()


def test_the_thread_refreshes_the_figures_and_stops(folder):  # noqa: F811
    runs, paths = folder
    ret = Retention(RunCatalog(runs), RunsConfig(prune_interval_s=0.1))
    ret.start()
    try:
        import time

        deadline = time.monotonic() + 20
        while ret.disk() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        first = ret.disk()
        assert first is not None and first["runs"] == 3
        write_run(runs, "later", 0.1, 1.9e9)
        while ret.disk()["runs"] == 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert ret.disk()["runs"] == 4
    finally:
        ret.stop()
    assert ret._thread is None
