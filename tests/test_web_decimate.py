"""The scope's decimation: a min/max envelope per pixel column that never drops a sample."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.apps.web.decimate import column_of, envelope, samples_per_column, stride_points


def _naive(values, spc):
    """Column by column with Python's min/max over the non-NaN samples (NaN for none)."""
    lo, hi = [], []
    for i in range(0, len(values), spc):
        col = [v for v in values[i:i + spc] if not np.isnan(v)]
        lo.append(min(col) if col else np.nan)
        hi.append(max(col) if col else np.nan)
    return np.array(lo), np.array(hi)


def test_a_one_sample_spike_survives_any_decimation():
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.01, 1_200_000).astype(np.float32)
    x[777_777] = 50.0   # one sample, e.g. a glitch of the sensor
    x[123_456] = -40.0
    for spc in (1, 7, 1200, 1_200_000):
        lo, hi = envelope(x, spc)
        assert hi.max() == np.float32(50.0), spc
        assert lo.min() == np.float32(-40.0), spc
        assert hi[column_of(777_777, spc)] == np.float32(50.0)
        assert lo[column_of(123_456, spc)] == np.float32(-40.0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.floats(-1e6, 1e6, width=32), st.just(float("nan"))), min_size=1, max_size=300),
       st.integers(1, 40))
def test_envelope_equals_a_naive_per_column_min_max(values, spc):
    x = np.array(values, dtype=np.float32)
    lo, hi = envelope(x, spc)
    nlo, nhi = _naive(x.tolist(), spc)
    assert lo.dtype == np.float32 and lo.shape == (-(-x.size // spc),)
    np.testing.assert_array_equal(lo, nlo.astype(np.float32))
    np.testing.assert_array_equal(hi, nhi.astype(np.float32))


def test_every_sample_lies_inside_its_column_band():
    x = np.sin(np.linspace(0, 40, 10_001)) + np.random.default_rng(1).normal(0, 0.1, 10_001)
    spc = 37
    lo, hi = envelope(x, spc)
    cols = np.arange(x.size) // spc
    assert np.all(lo[cols] <= x) and np.all(x <= hi[cols])
    assert np.all(np.isin(lo, x)) and np.all(np.isin(hi, x)), "the band's edges are samples, not interpolations"


def test_one_sample_per_column_is_the_signal_itself_and_nan_stays_a_gap():
    x = np.array([1.0, np.nan, 3.0, np.nan, np.nan, 2.0])
    lo, hi = envelope(x, 1)
    np.testing.assert_array_equal(lo, x)
    np.testing.assert_array_equal(hi, x)
    lo, hi = envelope(x, 2)
    np.testing.assert_array_equal(lo, [1.0, 3.0, 2.0])
    lo, hi = envelope(x, 3)  # [1, nan, 3], [nan, nan, 2]
    np.testing.assert_array_equal(hi, [3.0, 2.0])


def test_samples_per_column_fits_the_window_in_the_width():
    assert samples_per_column(200, 800) == 1
    assert samples_per_column(1_200_000, 1000) == 1200
    assert samples_per_column(1_200_001, 1000) == 1201
    for w, px in ((2000, 667), (12345, 100), (1, 1)):
        spc = samples_per_column(w, px)
        assert -(-w // spc) <= px and (spc == 1 or -(-w // (spc - 1)) > px)
    with pytest.raises(ValueError, match="must both be > 0"):
        samples_per_column(0, 100)
    with pytest.raises(ValueError, match="spc = 0"):
        envelope(np.zeros(3), 0)


def test_stride_points_keeps_at_most_the_asked_number_and_the_newest():
    x = np.arange(10_000.0)
    sx, sy = stride_points(x, -x, 1500)
    assert sx.size <= 1500 and sx[-1] == 9999.0 and np.all(sy == -sx)
    assert np.all(np.diff(sx) == np.diff(sx)[0])
    sx, _ = stride_points(x[:10], x[:10], 1500)
    assert sx.tolist() == x[:10].tolist()
