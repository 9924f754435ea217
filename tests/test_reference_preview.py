"""stages/reference.py with preview: the previewed sine and trajectory programs, their bounds, the kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.errors import CommandError
from piezo_hil.numerics.preview import LinearChain
from piezo_hil.numerics.shaping import discretize_shaper, shaper
from piezo_hil.stages.reference import (
    KIND_PREVIEW_SINE,
    KIND_SINE,
    ReferenceGenerator,
    _reference_kernel_py,
    reference_kernel,
    sine_program,
    trajectory_program,
)
from tests.test_preview import run_chain

FS = 20_000.0
WN, ZETA, TAU = 3092.0, 0.029, 3.955e-4
RANGE = (-15.0, 15.0)


def zvd_chain(tau: float = TAU) -> LinearChain:
    d, w = discretize_shaper(shaper("zvd", WN, ZETA), FS)
    return LinearChain(WN, ZETA, tau, FS, d, w)


def generate(program, n: int) -> np.ndarray:
    gen = ReferenceGenerator(FS, (-100.0, 100.0))
    gen.start(program, 0)
    out = np.empty(n)
    gen.generate(0, out, np.empty(n, np.uint8))
    return out


@pytest.mark.parametrize("f_hz", [10.0, 50.0, 150.0])
def test_a_previewed_sine_is_followed_in_time_then_settles_at_its_end(f_hz):
    ch = zvd_chain()
    cycles = 6.25  # ends a quarter period past a whole cycle: at offset + amplitude
    prog = sine_program(7.5, f_hz, 1.0, cycles, FS, preview=ch, range_um=RANGE)
    n = int(round(cycles * FS / f_hz))
    ramp = prog.description["preview"]["ramp_samples"]
    assert prog.kind == KIND_PREVIEW_SINE and prog.n_samples == n + ramp
    total = prog.n_samples + 1000
    y = run_chain(generate(prog, total), ch)
    j = np.arange(total)
    want = 1.0 + 7.5 * np.sin(2 * np.pi * f_hz * j / FS)
    followed = slice(ramp + 200, n)  # after the fade-in and the chain's transient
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
    prog = sine_program(5.0, 80.0, 2.0, 3.3, FS, preview=zvd_chain(), range_um=RANGE)
    n = prog.n_samples + 50
    whole = generate(prog, n)
    one = np.array([prog.value_at(j) for j in range(n)])
    np.testing.assert_allclose(whole, one, rtol=0, atol=1e-12)
    out, flags = np.empty(37), np.empty(37, np.uint8)
    for j0 in (0, 100, prog.n_samples - 20):
        reference_kernel(prog.kind, j0, prog.params, prog.table, -1e9, 1e9, 0, 0, out, flags)
        py = np.empty(37)
        _reference_kernel_py(prog.kind, j0, prog.params, prog.table, -1e9, 1e9, 0, 0, py, flags)
        np.testing.assert_allclose(out, py, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out, whole[j0:j0 + 37], rtol=0, atol=1e-12)


def test_preview_never_leaves_the_range_it_refuses_naming_field_value_and_bound():
    ch = zvd_chain()
    with pytest.raises(CommandError, match=r"amplitude_um = 14\.0 um at 150\.0 Hz.*\[-15\.0, 15\.0\] um.*at most"):
        sine_program(14.0, 150.0, 0.0, 3.0, FS, preview=ch, range_um=RANGE)
    ok = sine_program(11.0, 150.0, 0.0, 3.0, FS, preview=ch, range_um=RANGE)
    r = generate(ok, ok.n_samples)
    assert RANGE[0] <= r.min() and r.max() <= RANGE[1] and np.abs(r).max() > 11.0  # bounded, and larger


def test_above_the_band_a_sine_runs_unpreviewed_and_says_why():
    prog = sine_program(1.0, 400.0, 0.0, 3.0, FS, preview=zvd_chain(), range_um=RANGE)
    assert prog.kind == KIND_SINE
    assert not prog.description["preview"]["enabled"]
    assert "frequency_hz = 400.0 Hz is above the preview band's edge" in prog.description["preview"]["reason"]


def test_a_previewed_trajectory_is_followed_from_its_lead_in():
    ch = zvd_chain()
    points = [0.0, 0.0, 4.0, 6.0, -3.0, -3.0, 2.0, 2.0]  # every 10 ms, linear in between
    prog = trajectory_program(points, 0.01, FS, preview=ch, range_um=RANGE)
    plain = trajectory_program(points, 0.01, FS)
    lead = prog.description["preview"]["lead_samples"]
    assert prog.n_samples == plain.n_samples + 2 * lead and prog.final_um == pytest.approx(2.0)
    total = prog.n_samples + 500
    y = run_chain(generate(prog, total), ch)
    path = generate(plain, total - lead)
    err = y[lead:] - path
    y_plain = run_chain(generate(plain, total), ch)
    # the path's corners are beyond the band (the path is followed low-passed): rms, not max
    rms, rms_plain = np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean((y_plain[:total - lead] - path) ** 2))
    assert rms < 0.04 and rms < rms_plain / 8, (rms, rms_plain)
    assert prog.description["preview"]["advance_ms"] == pytest.approx(1e3 * ch.delay_s())


def test_a_path_too_fast_at_the_range_edge_is_refused_with_preview_only():
    points = [15.0 * (-1) ** i for i in range(40)]  # a square wave across the whole range
    with pytest.raises(CommandError, match=r"points_um: with preview the pre-compensated reference reaches .* um "
                                           r"at .* s into the path, outside .*\[-15\.0, 15\.0\] um"):
        trajectory_program(points, 0.004, FS, preview=zvd_chain(), range_um=RANGE)
    assert not trajectory_program(points, 0.004, FS).description["preview"]["enabled"]
