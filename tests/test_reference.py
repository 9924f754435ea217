"""Tests of the reference generator: programs against closed-form values, clipping, blocks."""

import math

import numpy as np
import pytest

from piezo_hil.edges import telemetry
from piezo_hil.errors import CommandError, ConfigError
from piezo_hil.stages.reference import (
    ReferenceGenerator,
    _reference_kernel_py,
    hold_program,
    reference_kernel,
    resample_path,
    sine_program,
    trajectory_program,
)

FS = 20_000.0


def _run(gen, first, n, base=0):
    out = np.empty(n)
    flags = np.empty(n, np.uint8)
    gen.generate(first, out, flags, base)
    return out, flags


def test_hold_is_a_step_from_its_start_sample():
    gen = ReferenceGenerator(FS, (-5.0, 20.0))
    first, _ = _run(gen, 0, 20)
    assert np.all(first == 0.0)
    gen.start(hold_program(15.0), 20)
    out, flags = _run(gen, 20, 20, telemetry.FLAG_ARMED)
    assert np.all(out == 15.0) and np.all(flags == telemetry.FLAG_ARMED)
    assert gen.last_um == 15.0 and gen.finished(20)


def test_sine_matches_closed_form_and_holds_the_offset_after_whole_cycles():
    a, f, o, cycles = 3.0, 250.0, 5.0, 2.0
    prog = sine_program(a, f, o, cycles, FS)
    assert prog.n_samples == round(cycles * FS / f) == 160
    gen = ReferenceGenerator(FS, (-5.0, 20.0))
    gen.start(prog, 1000)
    out = np.concatenate([_run(gen, 1000 + k, 20)[0] for k in range(0, 200, 20)])
    j = np.arange(200)
    expect = np.where(j < 160, o + a * np.sin(2 * np.pi * f * j / FS), o)
    np.testing.assert_allclose(out, expect, atol=1e-12)
    assert gen.finished(1160) and not gen.finished(1159)


def test_fractional_cycles_hold_the_end_value():
    prog = sine_program(2.0, 100.0, 0.0, 0.25, FS)  # a quarter period: ends at the crest
    assert prog.n_samples == 50
    assert prog.final_um == pytest.approx(2.0)
    assert prog.value_at(10_000) == pytest.approx(2.0)


def test_trajectory_is_resampled_linearly_and_holds_its_last_point():
    points = [0.0, 10.0, 4.0]
    prog = trajectory_program(points, 0.001, FS)  # 1 kHz path, 2 ms long
    assert prog.n_samples == 41
    gen = ReferenceGenerator(FS, (-5.0, 20.0))
    gen.start(prog, 0)
    out, _ = _run(gen, 0, 60)
    t = np.arange(60) / FS
    expect = np.interp(t, [0.0, 0.001, 0.002], points)
    np.testing.assert_allclose(out, expect, atol=1e-12)
    assert out[0] == 0.0 and out[20] == pytest.approx(10.0) and np.all(out[40:] == 4.0)


def test_resample_path_length_and_first_sample():
    table = resample_path([1.0, 2.0], 0.5, 10.0)
    assert table.tolist() == pytest.approx([1.0, 1.2, 1.4, 1.6, 1.8, 2.0])
    with pytest.raises(CommandError, match=r"points_um\[1\]: must be finite"):
        resample_path([1.0, float("nan")], 0.1, 10.0)
    with pytest.raises(CommandError, match="dt_s = -1.0 s must be > 0"):
        resample_path([1.0, 2.0], -1.0, 10.0)


def test_output_is_clipped_to_the_range_with_a_flag():
    gen = ReferenceGenerator(FS, (0.0, 10.0))
    gen.start(sine_program(8.0, 1000.0, 5.0, 1.0, FS), 0)
    out, flags = _run(gen, 0, 20, telemetry.FLAG_ARMED)
    assert out.min() >= 0.0 and out.max() <= 10.0
    clipped = (out == 0.0) | (out == 10.0)
    assert clipped.any()
    np.testing.assert_array_equal(flags & telemetry.FLAG_REFERENCE_LIMITED != 0, clipped)
    assert np.all(flags & telemetry.FLAG_ARMED)


@pytest.mark.parametrize("kernel", [reference_kernel, _reference_kernel_py], ids=["numba", "python"])
def test_kernel_numba_equals_python_and_blocks_equal_one_call(kernel):
    prog = sine_program(3.0, 333.0, 1.0, 3.5, FS)
    whole, pre = np.empty(700), np.empty(700)
    fl = np.empty(700, np.uint8)
    kernel(prog.kind, 0, prog.params, prog.table, -2.0, 3.0, 1, 8, whole, pre, fl)
    np.testing.assert_array_equal(pre, whole)  # without preview the shaper's input is the reference
    parts, pp = np.empty(700), np.empty(700)
    fp = np.empty(700, np.uint8)
    for k in range(0, 700, 20):
        reference_kernel(prog.kind, k, prog.params, prog.table, -2.0, 3.0, 1, 8, parts[k:k + 20], pp[k:k + 20],
                         fp[k:k + 20])
    np.testing.assert_allclose(parts, whole, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(pp, parts)
    np.testing.assert_array_equal(fp, fl)


def test_invalid_programs():
    with pytest.raises(CommandError, match=r"frequency_hz = 10000.0 Hz must be in \(0, 10000.0\)"):
        sine_program(1.0, FS / 2, 0.0, 1.0, FS)
    with pytest.raises(CommandError, match="cycles = 0.0 must be > 0"):
        sine_program(1.0, 10.0, 0.0, 0.0, FS)
    with pytest.raises(CommandError, match="target_um: must be a finite number"):
        hold_program(math.inf)
    with pytest.raises(ConfigError, match="range_um: must be finite"):
        ReferenceGenerator(FS, (1.0, 0.0))
