"""stages/reference.py with preview: the previewed sine and trajectory programs, their bounds, the kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.errors import CommandError
from piezo_hil.numerics.preview import smoothstep
from piezo_hil.stages.reference import (
    KIND_PREVIEW_SINE,
    KIND_SINE,
    ReferenceGenerator,
    _reference_kernel_py,
    reference_kernel,
    sine_program,
    trajectory_program,
)
from tests.test_preview import FS, chain_for, run_chain

RANGE = (-15.0, 15.0)


def generate(program, n: int) -> np.ndarray:
    """The program's target (the telemetry's reference) over ``n`` samples."""
    return generate_both(program, n)[0]


def generate_both(program, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The target and the shaper's input (``r_pre`` with preview)."""
    gen = ReferenceGenerator(FS, (-100.0, 100.0))
    gen.start(program, 0)
    out, pre = np.empty(n), np.empty(n)
    gen.generate(0, out, np.empty(n, np.uint8), shaper_input=pre)
    return out, pre


def shaper_input(program, n: int) -> np.ndarray:
    return generate_both(program, n)[1]


def faded_sine(j, offset, amplitude, f_hz, n, ramp, delay):
    """The previewed sine's target: the sine as asked, faded in from ``delay`` over ``ramp`` samples
    and, continued past its ``n`` samples, faded out to its value at ``n`` (the module's formula)."""
    final = offset + amplitude * np.sin(2 * np.pi * f_hz * n / FS)
    s = offset + smoothstep((j - delay) / ramp) * amplitude * np.sin(2 * np.pi * f_hz * j / FS)
    return final + smoothstep((n + ramp + delay - j) / ramp) * (s - final)


@pytest.mark.parametrize("f_hz", [10.0, 50.0, 150.0])
def test_a_previewed_sine_is_followed_in_time_then_settles_at_its_end(f_hz):
    ch = chain_for()
    cycles = 6.25  # ends a quarter period past a whole cycle: at offset + amplitude
    prog = sine_program(7.5, f_hz, 1.0, cycles, FS, preview=ch, range_um=RANGE)
    n = int(round(cycles * FS / f_hz))
    ramp = prog.description["preview"]["ramp_samples"]
    delay = prog.description["preview"]["fade_delay_samples"]
    assert prog.kind == KIND_PREVIEW_SINE and prog.n_samples == n + ramp + math.ceil(delay)
    total = prog.n_samples + 1000
    target, pre = generate_both(prog, total)
    y = run_chain(pre, ch)  # the shaper gets the pre-compensated sine
    j = np.arange(total)
    # the target (the telemetry's reference) is the sine as asked, with the fade the chain gives it
    np.testing.assert_allclose(target, faded_sine(j, 1.0, 7.5, f_hz, n, ramp, delay), rtol=0, atol=1e-9)
    g = ch.response(np.array([f_hz * 0.999, f_hz * 1.001]))
    group_delay = -np.diff(np.unwrap(np.angle(g)))[0] / (2 * np.pi * 0.002 * f_hz) * FS
    assert delay == pytest.approx(group_delay, rel=1e-6) and 20 < delay < 40  # ~1.4 ms: shaper, lag, mode
    # over the whole program, fades included (corrected to second order in the envelope: without,
    # 0.35 % at 50 Hz and 1.3 % at 150 Hz), % of the 15 um range; and the peak
    err = y[:prog.n_samples] - target[:prog.n_samples]
    whole = 100 * np.sqrt(np.mean(err ** 2)) / 15.0
    assert whole < (0.05 if f_hz <= 50.0 else 0.2) and np.max(np.abs(err)) < 0.01 * 7.5, (whole, np.max(np.abs(err)))
    want = 1.0 + 7.5 * np.sin(2 * np.pi * f_hz * j / FS)
    followed = slice(ramp + 200, n)  # after the fade-in and the chain's transient
    np.testing.assert_allclose(target[followed], want[followed], rtol=0, atol=1e-12)  # the sine as asked
    assert np.max(np.abs(y[followed] - want[followed])) < 2e-3 * 7.5
    plain = run_chain(generate(sine_program(7.5, f_hz, 1.0, cycles, FS), total), ch)
    assert np.max(np.abs(plain[followed] - want[followed])) > 20 * np.max(np.abs(y[followed] - want[followed]))
    assert prog.final_um == pytest.approx(1.0 + 7.5 * math.sin(2 * math.pi * f_hz * n / FS))
    assert np.max(np.abs(y[-300:] - prog.final_um)) < 0.05  # the fade-out lands on the final value, no ringing
    info = prog.description["preview"]
    g = ch.response(f_hz)[0]
    assert info["enabled"] and info["gain"] == pytest.approx(1 / abs(g))
    assert info["advance_ms"] == pytest.approx(-1e3 * np.angle(g) / (2 * np.pi * f_hz))


def test_the_previewed_kernel_in_blocks_equals_sample_by_sample_and_python():
    prog = sine_program(5.0, 80.0, 2.0, 3.3, FS, preview=chain_for(), range_um=RANGE)
    n = prog.n_samples + 50
    whole, whole_pre = generate_both(prog, n)
    one = np.array([prog.value_at(j) for j in range(n)])
    one_pre = np.array([prog.shaper_input_at(j) for j in range(n)])
    np.testing.assert_allclose(whole, one, rtol=0, atol=1e-12)
    np.testing.assert_allclose(whole_pre, one_pre, rtol=0, atol=1e-12)
    out, pre, flags = np.empty(37), np.empty(37), np.empty(37, np.uint8)
    for j0 in (0, 100, prog.n_samples - 20):
        reference_kernel(prog.kind, j0, prog.params, prog.table, -1e9, 1e9, 0, 0, out, pre, flags)
        py, py_pre = np.empty(37), np.empty(37)
        _reference_kernel_py(prog.kind, j0, prog.params, prog.table, -1e9, 1e9, 0, 0, py, py_pre, flags)
        np.testing.assert_allclose(out, py, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pre, py_pre, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out, whole[j0:j0 + 37], rtol=0, atol=1e-12)
        np.testing.assert_allclose(pre, whole_pre[j0:j0 + 37], rtol=0, atol=1e-12)


def test_the_range_clips_the_target_and_the_shaper_input_and_flags_either():
    prog = sine_program(5.0, 150.0, 0.0, 3.0, FS, preview=chain_for(), range_um=RANGE)
    target, pre = generate_both(prog, prog.n_samples)
    lo = 0.5 * (np.max(target) + np.max(pre))  # between the target's peak and r_pre's (which is larger)
    assert np.max(target) < lo < np.max(pre)
    gen = ReferenceGenerator(FS, (-100.0, lo), limited_flag=8)
    gen.start(prog, 0)
    out, clipped_pre, flags = np.empty(prog.n_samples), np.empty(prog.n_samples), np.empty(prog.n_samples, np.uint8)
    gen.generate(0, out, flags, 1, shaper_input=clipped_pre)
    np.testing.assert_array_equal(out, target)  # the target is inside: untouched
    np.testing.assert_array_equal(clipped_pre, np.minimum(pre, lo))
    np.testing.assert_array_equal(flags, np.where(pre > lo, 9, 1))


def test_preview_never_leaves_the_range_it_refuses_naming_field_value_and_bound():
    ch = chain_for()
    with pytest.raises(CommandError, match=r"amplitude_um = 14\.0 um at 150\.0 Hz.*\[-15\.0, 15\.0\] um.*at most"):
        sine_program(14.0, 150.0, 0.0, 3.0, FS, preview=ch, range_um=RANGE)
    ok = sine_program(11.0, 150.0, 0.0, 3.0, FS, preview=ch, range_um=RANGE)
    target, r = generate_both(ok, ok.n_samples)
    assert RANGE[0] <= r.min() and r.max() <= RANGE[1] and np.abs(r).max() > 11.0  # bounded, and larger
    assert np.abs(target).max() == pytest.approx(11.0, abs=1e-3)  # the target is the sine as asked


def test_above_the_band_a_sine_runs_unpreviewed_and_says_why():
    prog = sine_program(1.0, 400.0, 0.0, 3.0, FS, preview=chain_for(), range_um=RANGE)
    assert prog.kind == KIND_SINE
    assert not prog.description["preview"]["enabled"]
    assert "frequency_hz = 400.0 Hz is above the preview band's edge" in prog.description["preview"]["reason"]


def test_a_previewed_trajectory_is_followed_from_its_lead_in():
    ch = chain_for()
    points = [0.0, 0.0, 4.0, 6.0, -3.0, -3.0, 2.0, 2.0]  # every 10 ms, linear in between
    prog = trajectory_program(points, 0.01, FS, preview=ch, range_um=RANGE)
    plain = trajectory_program(points, 0.01, FS)
    lead = prog.description["preview"]["lead_samples"]
    assert prog.n_samples == plain.n_samples + 2 * lead and prog.final_um == pytest.approx(2.0)
    total = prog.n_samples + 500
    target, pre = generate_both(prog, total)
    y = run_chain(pre, ch)
    path = generate(plain, total - lead)
    # the target (the telemetry's reference) is the path as asked, held over the lead-in and the settling
    np.testing.assert_array_equal(target, np.concatenate([np.full(lead, path[0]), path]))
    err = y[lead:] - path
    assert np.sqrt(np.mean((y - target) ** 2)) == pytest.approx(np.sqrt(np.mean(err ** 2) * err.size / total),
                                                               rel=0.05)  # the lead-in adds no error
    y_plain = run_chain(generate(plain, total), ch)
    # the path's corners are beyond the band (the path is followed low-passed): rms, not max
    rms, rms_plain = np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean((y_plain[:total - lead] - path) ** 2))
    assert rms < 0.04 and rms < rms_plain / 8, (rms, rms_plain)
    assert prog.description["preview"]["advance_ms"] == pytest.approx(1e3 * ch.delay_s())


def test_a_path_too_fast_at_the_range_edge_is_refused_with_preview_only():
    points = [15.0 * (-1) ** i for i in range(40)]  # a square wave across the whole range
    with pytest.raises(CommandError, match=r"points_um: with preview the pre-compensated reference reaches .* um "
                                           r"at .* s into the path, outside .*\[-15\.0, 15\.0\] um"):
        trajectory_program(points, 0.004, FS, preview=chain_for(), range_um=RANGE)
    assert not trajectory_program(points, 0.004, FS).description["preview"]["enabled"]


def test_a_fade_whose_correction_leaves_the_range_is_refused_where_the_steady_sine_fits():
    ch = chain_for()
    with pytest.raises(CommandError, match=r"amplitude_um = 12\.16 um at 150\.0 Hz: with preview the pre-compensated "
                                           r"sine's fade reaches 15\.\d+ um at sample \d+, beyond .*\[-15\.0, 15\.0\] um"):
        sine_program(12.16, 150.0, 0.0, 6.25, FS, preview=ch, range_um=RANGE)
    ok = sine_program(12.0, 150.0, 0.0, 6.25, FS, preview=ch, range_um=RANGE)
    _, pre = generate_both(ok, ok.n_samples)
    assert RANGE[0] <= pre.min() and pre.max() <= RANGE[1]
    assert 12.16 / abs(ch.response(150.0)[0]) < 15.0  # the steady pre-compensated sine alone fits at 12.16 um
    assert sine_program(12.16, 150.0, 0.0, 6.25, FS, preview=ch, range_um=(-15.0, 15.5)).kind == KIND_PREVIEW_SINE
