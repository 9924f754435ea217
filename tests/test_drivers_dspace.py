"""The dspace driver: scaling, limits, enable line, error level, and the loopback board."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import dspace
from drivers.dspace import (
    Board,
    DSpaceConfig,
    DSpaceDriver,
    LoopbackBoard,
    _actuator_to_dac_py,
    _adc_to_um_py,
    actuator_to_dac_kernel,
    adc_to_um_kernel,
    create,
)
from piezo_hil.edges.driver import Driver
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ConfigError, DriverError

FS = 20_000.0
BLOCK = 20


class RecordingBoard:
    """A board that records every DAC block and digital level, and plays back set ADC volts.

    Importable as ``tests.test_drivers_dspace:make_recording_board`` to exercise the
    ``board = "module:factory"`` path.
    """

    self_clocked = True

    def __init__(self, options: dict | None = None) -> None:
        self.options = dict(options or {})
        self.dac: list[tuple[int, np.ndarray]] = []
        self.digital: list[tuple[int, bool]] = []
        self.adc_volts = np.zeros(0)
        self.opened: tuple[float, int] | None = None
        self.closed = 0

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        self.opened = (sample_rate_hz, block_size)

    def close(self) -> None:
        self.closed += 1

    def write_dac(self, channel: int, volts: np.ndarray) -> None:
        self.dac.append((channel, volts.copy()))

    def read_adc(self, channel: int, out: np.ndarray) -> None:
        self.adc_channel = channel
        out[:] = self.adc_volts[: out.shape[0]]

    def set_digital(self, line: int, value: bool) -> None:
        self.digital.append((line, value))


def make_recording_board(options: dict) -> RecordingBoard:
    return RecordingBoard(options)


def _driver(**options) -> tuple[DSpaceDriver, RecordingBoard]:
    board = RecordingBoard()
    drv = DSpaceDriver(board, DSpaceConfig.model_validate(options))
    drv.open(FS, BLOCK)
    return drv, board


# --------------------------------------------------------------------------- kernels


@pytest.mark.parametrize("kernel", [_actuator_to_dac_py, actuator_to_dac_kernel], ids=["python", "numba"])
def test_dac_kernel_clamps_then_slews_then_scales(kernel):
    # a jump to beyond the rail, at 1 V per sample allowed: a ramp of exactly 1 V steps up to 3 V
    u = np.array([0.5, 10.0, 10.0, 10.0, 10.0, -0.2])
    state = np.zeros(1)
    out = np.empty_like(u)
    n_clamped, n_slew = kernel(u, state, -3.0, 3.0, 1.0, 0.5, -2.0, 2.0, out)
    expected_u = np.array([0.5, 1.5, 2.5, 3.0, 3.0, 2.0])
    np.testing.assert_allclose(out, expected_u * 0.5, rtol=0, atol=1e-15)
    assert (n_clamped, n_slew) == (4, 3)
    assert state[0] == pytest.approx(2.0)


@pytest.mark.parametrize("kernel", [_adc_to_um_py, adc_to_um_kernel], ids=["python", "numba"])
def test_adc_kernel_scales_and_marks_invalid(kernel):
    volts = np.array([0.0, 1.0, -2.0, 10.0, 10.05, 10.5, -10.5, 9.8, math.nan])
    out = np.empty_like(volts)
    # deflection = 5 + 10 v, valid [-90, 100] um, error level 10 V +- 0.1, rails +-10.5 V
    counts = kernel(volts, 10.0, 5.0, -10.5, 10.5, 10.0, 0.1, -90.0, 100.0, out)
    np.testing.assert_allclose(out[:3], [5.0, 15.0, -15.0], rtol=0, atol=1e-12)
    assert np.isnan(out[3:]).all()
    # error band: 10.0, 10.05; rails: 10.5, -10.5, nan; out of range: 9.8 V -> 103 um
    assert counts == (2, 3, 1)


# --------------------------------------------------------------------------- driver over a board


def test_implements_protocols():
    drv, board = _driver()
    assert isinstance(board, Board)
    assert isinstance(drv, Driver)
    assert drv.self_clocked is True  # taken from the board


def test_write_scales_actuator_volts_to_dac_volts():
    drv, board = _driver(amplifier={"gain_v_per_v": 5.0, "v_min_v": -20, "v_max_v": 40}, dac={"channel": 3})
    u = np.linspace(-2.0, 2.0, BLOCK)
    drv.write_block(0, u)
    channel, volts = board.dac[-1]
    assert channel == 3
    np.testing.assert_allclose(volts, u / 5.0, rtol=1e-15)
    assert drv.health().details["clamped_samples"] == 0


def test_write_clamps_to_amplifier_range_and_slew():
    slew = 1.0e5  # V/s -> 5 V per sample at 20 kHz
    drv, board = _driver(amplifier={"gain_v_per_v": 10.0, "v_min_v": -30, "v_max_v": 45, "slew_v_per_s": slew})
    drv.write_block(0, np.full(BLOCK, 100.0))
    volts = board.dac[-1][1] * 10.0
    step = slew / FS
    expected = np.minimum(step * np.arange(1, BLOCK + 1), 45.0)
    np.testing.assert_allclose(volts, expected, rtol=1e-12)
    assert volts.max() == pytest.approx(45.0)
    h = drv.health().details
    assert h["clamped_samples"] == BLOCK
    assert h["slew_limited_samples"] == math.ceil(45.0 / step) - 1  # the last step lands on the rail
    # the slew limit holds across blocks, downwards too
    drv.write_block(BLOCK, np.full(BLOCK, -100.0))
    v2 = board.dac[-1][1] * 10.0
    assert v2[0] == pytest.approx(45.0 - step)
    assert np.all(np.abs(np.diff(np.concatenate([volts, v2]))) <= step * (1 + 1e-12))
    assert v2.min() >= -30.0


def test_enable_line_raised_on_open_dropped_on_close():
    drv, board = _driver(amplifier={"enable_line": 5})
    assert board.digital == [(5, True)]
    assert drv.health().details["enabled"] is True
    drv.close()
    assert board.digital == [(5, True), (5, False)]
    assert board.closed == 1
    assert drv.health().ok is False
    drv.close()  # idempotent
    assert board.closed == 1


def test_enable_line_active_low():
    drv, board = _driver(amplifier={"enable_line": 2, "enable_active_high": False})
    drv.close()
    assert board.digital == [(2, False), (2, True)]


def test_no_enable_line():
    drv, board = _driver(amplifier={"enable_line": None})
    drv.close()
    assert board.digital == []


def test_read_converts_volts_and_error_level_is_nan():
    drv, board = _driver(sensor={"um_per_v": -8.0, "offset_um": 2.0, "range_min_um": -60, "range_max_um": 60,
                                 "error_level_v": -10.0, "error_tolerance_v": 0.2}, adc={"channel": 4})
    volts = np.linspace(-5.0, 5.0, BLOCK)
    volts[3] = -10.0   # target lost
    volts[4] = -9.85   # within the error band
    volts[5] = 10.5    # ADC rail
    volts[6] = 7.6     # -58.8 um: valid
    volts[7] = 7.8     # -60.4 um: beyond the sensor range
    board.adc_volts = volts
    out = np.empty(BLOCK)
    drv.read_block(0, out)
    assert board.adc_channel == 4
    valid = np.ones(BLOCK, bool)
    valid[[3, 4, 5, 7]] = False
    np.testing.assert_allclose(out[valid], 2.0 - 8.0 * volts[valid], rtol=1e-14)
    assert np.isnan(out[~valid]).all()
    d = drv.health().details
    assert (d["sensor_error_samples"], d["adc_saturated_samples"], d["out_of_range_samples"]) == (2, 1, 1)


def test_non_finite_voltage_is_refused_and_not_written():
    drv, board = _driver()
    u = np.zeros(BLOCK)
    u[7] = np.inf
    with pytest.raises(DriverError, match=r"voltage_v\[7\]=inf at sample 47 is not finite"):
        drv.write_block(40, u)
    assert board.dac == []


def test_closed_driver_refuses_io():
    drv, _ = _driver()
    drv.close()
    with pytest.raises(DriverError, match="not open"):
        drv.write_block(0, np.zeros(BLOCK))
    with pytest.raises(DriverError, match="not open"):
        drv.read_block(0, np.zeros(BLOCK))


def test_discontinuity_counted():
    drv, _ = _driver()
    drv.write_block(0, np.zeros(BLOCK))
    drv.write_block(BLOCK, np.zeros(BLOCK))
    drv.write_block(5 * BLOCK, np.zeros(BLOCK))
    assert drv.health().details["sample_discontinuities"] == 1


def test_board_from_import_path():
    drv = create({"board": "tests.test_drivers_dspace:make_recording_board", "board_options": {"serial": "X1"}})
    assert isinstance(drv.board, RecordingBoard)
    assert drv.board.options == {"serial": "X1"}
    drv.open(FS, BLOCK)
    assert drv.board.opened == (FS, BLOCK)


# --------------------------------------------------------------------------- config errors


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"bogus": 1}, r"dspace\.bogus: Extra inputs are not permitted"),
        ({"amplifier": {"gain": 10}}, r"dspace\.amplifier\.gain: Extra inputs"),
        ({"amplifier": {"gain_v_per_v": 2.0}}, r"amplifier\.v_min_v=-50.0 V needs -25 V at the DAC .* beyond dac range"),
        ({"amplifier": {"v_min_v": 10.0}}, r"amplifier\.v_min_v: Input should be less than or equal to 0"),
        ({"sensor": {"error_level_v": 9.0}}, r"error_level_v=9.0 .* overlaps the sensor's valid output \[-9.5, 9.5\] V"),
        ({"sensor": {"um_per_v": 0.0}}, r"dspace\.sensor: um_per_v=0.0 must be finite with 1e-6 <= \|um_per_v\| <= 1e6"),
        ({"sensor": {"um_per_v": 5.0, "error_level_v": None}}, r"maps to \[-19, 19\] V, not inside the adc range"),
        ({"sensor": {"error_level_v": 12.0}}, r"error_level_v=12.0 V is outside the adc range"),
        ({"board": "nidaq"}, r'board=\'nidaq\' must be "sim" or an import path'),
        ({"board": "no_such_module_xyz:make"}, r"dspace\.board: cannot import 'no_such_module_xyz:make'"),
        ({"board": "math:sqrt", "board_options": {"a": 1}}, r"'math:sqrt' failed with board_options=\{'a': 1\}: TypeError"),
        ({"board": "builtins:dict"}, r"'builtins:dict' returned a dict, which does not implement the Board protocol"),
        ({"board_options": {"adc_bit": 12}}, r"dspace\.board_options\.adc_bit: Extra inputs"),
        ({"board_options": {"dac_bits": 40}}, r"dspace\.board_options\.dac_bits: Input should be less than or equal to 24"),
    ],
)
def test_config_errors_name_field_value_bound(options, match):
    with pytest.raises(ConfigError, match=match):
        create(options)


def test_board_without_protocol_is_refused():
    with pytest.raises(ConfigError, match="does not implement the Board protocol"):
        DSpaceDriver(object(), DSpaceConfig())  # type: ignore[arg-type]


# --------------------------------------------------------------------------- loopback board


def _step(n_blocks: int, volts: float) -> np.ndarray:
    u = np.full(n_blocks * BLOCK, volts)
    u[:BLOCK] = 0.0
    return u


def _run(drv, u: np.ndarray) -> np.ndarray:
    y = np.empty_like(u)
    for k in range(0, u.shape[0], BLOCK):
        drv.write_block(k, u[k:k + BLOCK])
        drv.read_block(k, y[k:k + BLOCK])
    return y


def test_loopback_ideal_converters_equal_the_sim_driver_sample_for_sample():
    # powers of two make U / gain * gain and y / scale * scale exact, so nothing may differ
    opts = {"amplifier": {"gain_v_per_v": 8.0, "slew_v_per_s": 1.0e9},
            "sensor": {"um_per_v": 8.0, "range_min_um": -78.0, "range_max_um": 78.0},
            "board_options": {"dac_bits": 0, "adc_bits": 0, "plant": {"seed": 7}}}
    drv = load_driver("dspace", opts)
    assert isinstance(drv.board, LoopbackBoard) and drv.self_clocked is False
    drv.open(FS, BLOCK)
    sim = load_driver("sim", {"seed": 7})
    sim.open(FS, BLOCK)
    u = _step(60, 30.0)
    y_dspace = _run(drv, u)
    y_sim = _run(sim, u)
    np.testing.assert_array_equal(y_dspace, y_sim)
    assert np.nanmax(y_sim) > 5.0  # the step did move the cantilever


def test_loopback_quantisation():
    opts = {"amplifier": {"slew_v_per_s": 1.0e9}, "board_options": {"dac_bits": 12, "adc_bits": 12, "plant": {"seed": 7}}}
    drv = create(opts)
    drv.open(FS, BLOCK)
    sim = load_driver("sim", {"seed": 7})
    sim.open(FS, BLOCK)
    u = _step(100, 33.3)
    y_dspace = _run(drv, u)
    y_sim = _run(sim, u)
    cfg = drv.config
    adc_lsb_um = (cfg.adc.max_v - cfg.adc.min_v) / 2**12 * cfg.sensor.um_per_v  # 51 nm
    # every reading lies on the ADC's code grid
    codes = (y_dspace / cfg.sensor.um_per_v - cfg.adc.min_v) / (adc_lsb_um / cfg.sensor.um_per_v)
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-6)
    assert np.unique(np.diff(np.unique(y_dspace))).min() >= adc_lsb_um * (1 - 1e-9)
    # the difference: ADC rounding (half an LSB), the sim sensor's 10 nm rounding it can flip,
    # and the DAC rounding of the drive (half an LSB of actuator volts, 0.024 V) through the
    # cantilever's static gain (about 0.5 um/V), doubled for the step's overshoot
    dac_lsb_v = (cfg.dac.max_v - cfg.dac.min_v) / 2**12 * cfg.amplifier.gain_v_per_v
    bound = adc_lsb_um / 2 + 0.01 + 2.0 * 0.5 * dac_lsb_v
    err = np.abs(y_dspace - y_sim)
    assert err.max() <= bound, f"max |dspace - sim| = {err.max():.4g} um > {bound:.4g} um"
    assert err.max() > 0.0, "quantisation did happen"


def test_loopback_sensor_dropout_becomes_error_level_then_nan():
    opts = {"board_options": {"plant": {"faults": [{"kind": "sensor_dropout", "start_sample": 45,
                                                     "duration_samples": 10}]}}}
    drv = create(opts)
    drv.open(FS, BLOCK)
    y = _run(drv, np.full(4 * BLOCK, 5.0))
    assert np.isnan(y[45:55]).all()
    assert not np.isnan(np.delete(y, np.arange(45, 55))).any()
    d = drv.health().details
    assert d["sensor_error_samples"] == 10
    assert d["adc_saturated_samples"] == 0


def test_loopback_disabled_amplifier_outputs_zero():
    drv = create({"board_options": {"dac_bits": 0, "adc_bits": 0, "plant": {"sensor.noise_sigma_um": 0.0}}})
    drv.open(FS, BLOCK)
    drv.board.set_digital(0, False)  # drop the enable line behind the driver's back
    y = _run(drv, np.full(10 * BLOCK, 40.0))
    np.testing.assert_array_equal(y, 0.0)
    drv.board.set_digital(0, True)
    y = _run(drv, np.full(10 * BLOCK, 40.0))
    assert y[-1] > 5.0


def test_loopback_unwired_channel():
    drv = create({"dac": {"channel": 2}})
    drv.open(FS, BLOCK)
    with pytest.raises(DriverError, match="DAC channel 0 is not wired"):
        drv.board.write_dac(0, np.zeros(BLOCK))
    drv.write_block(0, np.zeros(BLOCK))
    with pytest.raises(DriverError, match="ADC channel 1 is not wired"):
        drv.board.read_adc(1, np.zeros(BLOCK))


def test_loopback_read_before_write():
    drv = create({})
    drv.open(FS, BLOCK)
    with pytest.raises(DriverError, match="read_adc without a preceding write_dac"):
        drv.read_block(0, np.zeros(BLOCK))


def test_module_exports():
    for name in dspace.__all__:
        assert hasattr(dspace, name)
