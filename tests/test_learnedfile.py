"""Tests of piezo_hil.edges.learnedfile: the learned-input file, its validation and the replay checks."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from piezo_hil.edges import learnedfile as lf
from piezo_hil.edges.modelfile import load_model
from piezo_hil.errors import CommandError, ConfigError
from piezo_hil.paths import config_path

SHAPER = {"name": "zvd", "impulses": 3, "omega_n_rad_s": 3092.0, "zeta": 0.029, "duration_s": 0.002,
          "delay_samples": 41}
CHAIN = {"name": "full", "stages": ["lag_model", "pi_inverse", "lag_inverse"]}


def meta(**over) -> dict:
    m = {"format": lf.FORMAT, "version": lf.VERSION, "name": "s50", "model_sha256": "0" * 64, "model_file": "m.json",
         "sample_rate_hz": 20000.0, "shaper": SHAPER, "chain": CHAIN, "hysteresis_compensation": True, "gain": 0.7,
         "path": {"kind": "sine"}, "lead_samples": 10,
         "iterations": [{"iteration": 0, "rms_error_percent": 0.2, "max_error_percent": 0.7, "run": "r.mcap"}],
         "best_iteration": 0, "created": "2026-12-18T05:00:00Z"}
    m.update(over)
    return m


def raw_npz(path, input_um, target_um, meta_obj) -> None:
    """A file written without :func:`save_learned`'s checks (a tampered one)."""
    with open(path, "wb") as f:
        np.savez(f, input_um=input_um, target_um=target_um, meta=np.array(json.dumps(meta_obj)))


@pytest.fixture
def model_copy(tmp_path):
    path = tmp_path / "model.json"
    shutil.copy(config_path("model_sim.json"), path)
    return path, load_model(path)


def test_names_are_plain_file_names():
    for good in ("s50", "pick_place-2", "a.b", "A+1", "_x"):
        assert lf.check_name(good) == good
    for bad in ("../x", "a/b", "..", ".hidden", "a..b", "", "x" * 65, "a\\b", "a b", "/abs"):
        with pytest.raises(CommandError, match=r"must be a plain file name"):
            lf.check_name(bad)


def test_the_file_sits_next_to_the_model(tmp_path):
    assert lf.learned_path(tmp_path / "model_sim.json", "s50") == tmp_path / "model_sim.learned" / "s50.npz"
    with pytest.raises(CommandError):
        lf.learned_path(tmp_path / "m.json", "../m")


def test_save_and_load_round_trip(tmp_path):
    u, t = np.linspace(0, 1, 50), np.linspace(0, 1, 50) ** 2
    path = lf.save_learned(tmp_path / "d" / "s50.npz", u, t, meta())
    assert sorted(p.name for p in path.parent.iterdir()) == ["s50.npz"]  # no temporary file left
    got = lf.load_learned(path, 100)
    assert np.array_equal(got.input_um, u) and np.array_equal(got.target_um, t)
    assert got.meta.name == "s50" and got.meta.shaper == SHAPER and got.meta.iterations[0].rms_error_percent == 0.2


@pytest.mark.parametrize("what, arrays, message", [
    ("nan", lambda u: (np.where(np.arange(u.size) == 7, np.nan, u), u), r"input_um\[7\] = nan must be finite"),
    ("inf target", lambda u: (u, np.where(np.arange(u.size) == 3, np.inf, u)), r"target_um\[3\] = inf must be finite"),
    ("too long", lambda u: (np.zeros(101), np.zeros(101)), r"input_um has 101 samples, outside \[2, 100\] "
                                                         r"\(commands.max_trajectory_samples\)"),
    ("lengths", lambda u: (u, u[:-1]), r"input_um has 50 samples, target_um 49"),
    ("dtype", lambda u: (u.astype(np.float32), u), r"input_um must be float64 of shape \(n,\), got float32"),
    ("shape", lambda u: (u.reshape(5, 10), u.reshape(5, 10)), r"input_um must be float64 of shape \(n,\)"),
])
def test_a_tampered_file_is_refused_naming_the_array_the_value_and_the_bound(tmp_path, what, arrays, message):
    u, t = arrays(np.linspace(0.0, 1.0, 50))
    raw_npz(tmp_path / "x.npz", u, t, meta())
    with pytest.raises(ConfigError, match=message):
        lf.load_learned(tmp_path / "x.npz", 100)


def test_pickles_other_arrays_and_non_archives_are_refused(tmp_path):
    u = np.zeros(10)
    with open(tmp_path / "p.npz", "wb") as f:
        np.savez(f, input_um=u, target_um=u, meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ConfigError, match="not a learned-input archive"):  # allow_pickle=False
        lf.load_learned(tmp_path / "p.npz", 100)
    with open(tmp_path / "e.npz", "wb") as f:
        np.savez(f, input_um=u, target_um=u, meta=np.array(json.dumps(meta())), extra=u)
    with pytest.raises(ConfigError, match=r"arrays \['extra', 'input_um', 'meta', 'target_um'\], expected exactly"):
        lf.load_learned(tmp_path / "e.npz", 100)
    (tmp_path / "t.npz").write_text("not a zip")
    with pytest.raises(ConfigError, match="not a learned-input archive"):
        lf.load_learned(tmp_path / "t.npz", 100)
    np.save(tmp_path / "one.npy", u)
    with pytest.raises(ConfigError, match="a single array"):
        lf.load_learned(tmp_path / "one.npy", 100)
    with pytest.raises(ConfigError, match="no such file"):
        lf.load_learned(tmp_path / "missing.npz", 100)
    (tmp_path / "big.npz").write_bytes(b"\0" * (16 * 10 + 2 * 65536 + 1))
    with pytest.raises(ConfigError, match="more than two arrays of commands.max_trajectory_samples = 10"):
        lf.load_learned(tmp_path / "big.npz", 10)


@pytest.mark.parametrize("over, message", [
    ({"sample_rate_hz": -1.0}, r"meta.sample_rate_hz: Input should be greater than 0 \(got -1.0\)"),
    ({"gain": 1.5}, r"meta.gain: Input should be less than or equal to 1 \(got 1.5\)"),
    ({"model_sha256": "xyz"}, r"meta.model_sha256: String should match pattern"),
    ({"version": 2}, r"meta.version: Input should be 1 \(got 2\)"),
    ({"name": "../x"}, r"meta.name: name = '../x' must be a plain file name"),
    ({"iterations": []}, r"meta.iterations: List should have at least 1 item"),
    ({"colour": "red"}, r"meta.colour: unknown field"),
])
def test_bad_meta_names_the_field_the_value_and_the_bound(tmp_path, over, message):
    raw_npz(tmp_path / "x.npz", np.zeros(5), np.zeros(5), meta(**over))
    with pytest.raises(ConfigError, match=message):
        lf.load_learned(tmp_path / "x.npz", 100)
    with pytest.raises(ConfigError, match=message):  # nor is it written
        lf.save_learned(tmp_path / "y.npz", np.zeros(5), np.zeros(5), meta(**over))


def replay(model_path, model, **over):
    kw = dict(max_samples=1000, max_model_bytes=65536, sample_rate_hz=20000.0, shaper=SHAPER, chain=CHAIN,
              hysteresis_compensation=True, range_um=(-14.0, 15.0))
    kw.update(over)
    return lf.replay_input(model_path, "s50", model, **kw)


def test_replay_checks_the_model_file_rate_shaper_chain_and_range(model_copy):
    path, model = model_copy
    sha = lf.model_sha256(path.read_bytes())
    u = 5.0 * np.sin(np.linspace(0, 2 * math.pi, 200))
    lf.save_learned(lf.learned_path(path, "s50"), u, u, meta(model_sha256=sha))
    assert np.array_equal(replay(path, model).input_um, u)
    with pytest.raises(CommandError, match=r"learned at sample_rate_hz = 20000 Hz, the loop runs at 10000 Hz"):
        replay(path, model, sample_rate_hz=10000.0)
    with pytest.raises(CommandError, match=r"learned with shaper 'zvd' .*the daemon has 'zv'"):
        replay(path, model, shaper={**SHAPER, "name": "zv"})
    with pytest.raises(CommandError, match=r"learned on chain 'full' \(hysteresis compensation on.*the daemon has "
                                           r"'full' \(hysteresis compensation off"):
        replay(path, model, hysteresis_compensation=False)
    with pytest.raises(CommandError, match=r"input_um\[\d+\] = 4.0\d+ um is outside the model's identified output range "
                                           r"\[-4, 4\] um"):
        replay(path, model, range_um=(-4.0, 4.0))
    with pytest.raises(ConfigError, match=r"input_um has 200 samples, outside \[2, 100\]"):
        replay(path, model, max_samples=100)
    with pytest.raises(ConfigError, match=r"no learned input 'other'"):
        lf.replay_input(path, "other", model, max_samples=1000, max_model_bytes=65536, sample_rate_hz=20000.0,
                        shaper=SHAPER, chain=CHAIN, hysteresis_compensation=True, range_um=(-14.0, 15.0))
    with pytest.raises(CommandError, match="has no file"):
        replay(None, model)
    # the same model in other bytes: another sha256 (the file changed, then was loaded)
    text = path.read_text()
    path.write_text(text.replace("{", "{ ", 1))
    with pytest.raises(CommandError, match=rf"learned with model {sha[:8]}, loaded [0-9a-f]{{8}}: learn again"):
        replay(path, model)
    # another model in the file, not loaded: refused before the sha256 says anything
    data = json.loads(text)
    data["dynamics"]["zeta"] *= 1.1
    path.write_text(json.dumps(data))
    with pytest.raises(CommandError, match="no longer holds the loaded model"):
        replay(path, model)
