"""Tests of piezo_hil.numerics.creep: the creep elements, their exact inverse, the bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep import (CreepModel, creep_final_state, creep_inverse_run, creep_rates,
                                      creep_run)

DT = 1.0 / 20000.0


def _model():
    return CreepModel(fractions=(0.02, 0.05), time_constants_s=(0.01, 0.05))


def test_a_held_step_creeps_as_the_sum_of_exponentials():
    """Independent formula: with s held from k = 0, c_j[k] = f_j s (1 - (1 - r_j)^k) exactly."""
    m = _model()
    k = np.arange(20000)
    p = creep_run(np.full(k.shape[0], 10.0), DT, m)
    expect = 10.0 * (1.0 + sum(f * (1.0 - np.exp(-k * DT / tau))
                               for f, tau in zip(m.fractions, m.time_constants_s)))
    assert np.max(np.abs(p - expect)) < 1e-10
    assert p[0] == 10.0  # the elements start at rest: creep comes after the first sample
    assert abs(p[-1] - 10.0 * m.static_gain) < 1e-6 * 10.0  # 20 time constants of the slow one: settled


def test_the_inverse_after_the_direct_model_gives_the_input_back():
    rng = np.random.default_rng(3)
    m = _model()
    s = np.cumsum(rng.normal(0.0, 0.3, 5000))
    c0 = np.array([0.4, -0.7])
    p = creep_run(s, DT, m, c0)
    back = creep_inverse_run(p, DT, m, c0)
    assert np.max(np.abs(back - s)) < 1e-9
    # and the other way round, from any state
    assert np.max(np.abs(creep_run(creep_inverse_run(s, DT, m, c0), DT, m, c0) - s)) < 1e-9


def test_the_state_carries_over_between_pieces():
    m = _model()
    s = np.linspace(-5.0, 12.0, 900)
    whole = creep_run(s, DT, m)
    c = creep_final_state(s[:400], DT, m)
    assert np.array_equal(np.concatenate((creep_run(s[:400], DT, m), creep_run(s[400:], DT, m, c))), whole)
    # the inverse's state is the direct model's state
    p = creep_run(s, DT, m)
    s1 = creep_inverse_run(p[:400], DT, m)
    c_inv = creep_final_state(s1, DT, m)
    assert np.max(np.abs(creep_inverse_run(p[400:], DT, m, c_inv) - s[400:])) < 1e-9


def test_rates_are_the_zoh_discretisation():
    m = _model()
    r = creep_rates(m, DT)
    assert r.tolist() == [-math.expm1(-DT / 0.01), -math.expm1(-DT / 0.05)]
    with pytest.raises(ModelError, match=r"dt: must be a finite number > 0 s, got 0"):
        creep_rates(m, 0)


@pytest.mark.parametrize("kwargs, message", [
    (dict(fractions=(-0.01,), time_constants_s=(1.0,)), r"fractions\[0\]: -0.01 must be >= 0"),
    (dict(fractions=(0.6, 0.5), time_constants_s=(1.0, 2.0)), r"fractions: sum 1.1 must be < 1"),
    (dict(fractions=(0.01, math.nan), time_constants_s=(1.0, 2.0)), r"fractions\[1\]: must be finite, got nan"),
    (dict(fractions=(0.01,), time_constants_s=(1e-4,)), r"time_constants_s\[0\]: 0.0001 s is outside \[0.001, 100000.0\]"),
    (dict(fractions=(0.01,), time_constants_s=(math.inf,)), r"time_constants_s\[0\]: must be finite, got inf"),
    (dict(fractions=(0.01, 0.01), time_constants_s=(1.0,)), r"time_constants_s: 1 elements, must be as many as fractions \(2\)"),
    (dict(fractions=(), time_constants_s=()), r"fractions: 0 elements, must be 1 to 8"),
    (dict(fractions=(0.01,) * 9, time_constants_s=(1.0,) * 9), r"fractions: 9 elements, must be 1 to 8"),
])
def test_bounds_name_the_field_the_value_and_the_bound(kwargs, message):
    with pytest.raises(ModelError, match=message):
        CreepModel(**kwargs)


def test_state_is_checked():
    with pytest.raises(ModelError, match=r"state: expected 2 elements, got 1"):
        creep_run([1.0], DT, _model(), [0.0])
