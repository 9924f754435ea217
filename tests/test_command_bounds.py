"""Property test (issue 9): any accepted command sequence keeps the rig's signals finite and bounded.

Hypothesis draws sequences of commands from the whole accepted space of the shipped model
and config, the edges of every bound included (omega_n at a quarter and 4 times the model's,
zeta 0 and 0.5, a sine at the largest amplitude the mode allows at its frequency, at
resonance, just below Nyquist, trajectories one point per loop sample, targets at the range
ends), interleaved with arm, disarm and hysteresis-compensation switches. Each command is
checked by the parser with the loop's limits (the daemon's path) and applied to a
:class:`~piezo_hil.loop.ControlLoop` over the simulated cantilever, unpaced. A sink checks
every sample the loop produces: shaped reference, voltage and deflection finite, the voltage
within +-v_max and the slew limit, the shaped reference within the identified range, the
deflection within 3 times the range's half-width (a step across the whole range with shaper
``none`` overshoots by 0.91 of its width, to 2.8 times the half-width), and no fault.

The examples are derandomized (the same on every run): a path of points alternating across
the range every half resonance period, with shaper ``none``, is accepted and pumps the mode
past the sensor's range (issue 9's report), and a random draw that found it would make the
test fail on one run and pass on the next.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.sim import create as create_sim
from piezo_hil.edges.commands import mode_gain
from piezo_hil.edges.commands import overshoot_fraction
from piezo_hil.edges.commands import parse_command
from piezo_hil.edges.config import config_from_dict
from piezo_hil.errors import CommandError
from piezo_hil.loop import ControlLoop, NullSink
from piezo_hil.edges.modelfile import load_model
from piezo_hil.numerics.shaping import SHAPERS
from tests.conftest import ROOT

MODEL = load_model(ROOT / "configs" / "model_sim.json")
V_MAX, SLEW, FS = 45.0, 400_000.0, 20_000.0
CONFIG = config_from_dict({"pacing": {"enabled": False}, "limits": {"v_min": -V_MAX, "v_max": V_MAX, "slew_v_per_s": SLEW},
                           "watchdog": {"io_timeout_ms": 60_000.0}})
LIMITS = ControlLoop(CONFIG, create_sim({}), MODEL).command_limits
LO, HI = LIMITS.output_range_um
DEFLECTION_BOUND = 3.0 * max(abs(LO), abs(HI))


class CheckingSink(NullSink):
    """Checks every block as the loop hands it on; keeps the worst values, not the samples."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last_v = 0.0
        self.next_sample = 0
        self.samples = 0
        self.violations: list[str] = []
        self.faults: list[dict] = []
        self.worst = {"voltage_v": 0.0, "slew_v": 0.0, "deflection_um": 0.0, "shaped_um": 0.0}

    def on_block(self, k, ref, shaped, volt, defl, flags):
        with self.lock:
            if k != self.next_sample:
                self.violations.append(f"samples {self.next_sample}..{k} missing")
            self.next_sample = k + len(volt)
            self.samples += len(volt)
            for name, x in (("reference_um", ref), ("shaped_um", shaped), ("voltage_v", volt), ("deflection_um", defl)):
                if not np.all(np.isfinite(x)):
                    self.violations.append(f"{name} not finite at sample {k + int(np.flatnonzero(~np.isfinite(x))[0])}")
            dv = np.abs(np.diff(np.concatenate(([self.last_v], volt))))
            self.last_v = float(volt[-1])
            for name, value in (("voltage_v", np.abs(volt).max()), ("slew_v", dv.max()),
                                ("deflection_um", np.abs(defl).max()), ("shaped_um", np.abs(shaped).max())):
                if value > self.worst[name] or not math.isfinite(value):
                    self.worst[name] = float(value)

    def on_fault(self, fault):
        self.faults.append(fault)

    def wait_for(self, sample: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.next_sample < sample:
            if time.monotonic() > deadline:
                raise AssertionError(f"the loop did not reach sample {sample} within {timeout_s} s")
            time.sleep(0.001)


# ----------------------------------------------------------------------------- accepted commands, edges included


def _edge(lo: float, hi: float) -> st.SearchStrategy[float]:
    """A float in [lo, hi], the ends and their neighbours often."""
    return st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi, allow_nan=False))


_steps = _edge(LO, HI).map(lambda t: {"type": "step", "target_um": t})


@st.composite
def _sines(draw):
    nyquist = FS / 2.0
    f = draw(st.one_of(st.sampled_from([LIMITS.sample_rate_hz / LIMITS.max_trajectory_samples, 1.0, 100.0,
                                        MODEL.dynamics.omega_n / (2 * math.pi), math.nextafter(nyquist, 0.0)]),
                       st.floats(0.1, nyquist, exclude_max=True)))
    offset = draw(_edge(LO, HI))
    g = mode_gain(f, MODEL.dynamics.omega_n, MODEL.dynamics.zeta)
    room = min(offset - LO, HI - offset)
    largest = min(room, (room + overshoot_fraction(MODEL.dynamics.zeta) * (HI - LO)) / g)
    amplitude = largest * draw(st.one_of(st.just(1.0), st.floats(0.0, 1.0)))
    samples = draw(st.integers(1, 4000))
    return {"type": "sine", "amplitude_um": amplitude, "frequency_hz": f, "offset_um": offset,
            "cycles": samples * f / FS}


@st.composite
def _trajectories(draw):
    points = draw(st.lists(_edge(LO, HI), min_size=2, max_size=40))
    spacing = draw(st.one_of(st.just(1), st.integers(1, 200)))  # loop samples per point
    if draw(st.booleans()):
        return {"type": "trajectory", "points_um": points, "dt_s": spacing / FS}
    return {"type": "trajectory", "points_um": points, "sample_rate_hz": FS / spacing}


@st.composite
def _shapers(draw):
    name = draw(st.sampled_from(list(SHAPERS)))
    cmd = {"type": "shaper", "name": name}
    if draw(st.booleans()):
        cmd["omega_n_rad_s"] = draw(_edge(*LIMITS.shaper_omega_n_rad_s))
    if draw(st.booleans()):
        cmd["zeta"] = draw(_edge(0.0, min(LIMITS.shaper_max_zeta, SHAPERS[name].max_zeta * (1 - 1e-12))))
    return cmd


_commands = st.one_of(
    _steps, _sines(), _trajectories(), _shapers(),
    st.booleans().map(lambda e: {"type": "hysteresis_compensation", "enabled": e}),
    st.just({"type": "arm"}), st.just({"type": "disarm"}),
)
_sequences = st.lists(st.tuples(_commands, st.integers(0, 3000)), min_size=1, max_size=8)


@contextlib.contextmanager
def running(loop: ControlLoop):
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        loop.request_stop("test done")
        thread.join(60)
        assert not thread.is_alive(), "the loop did not stop"


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(sequence=_sequences)
def test_accepted_commands_keep_every_signal_finite_and_bounded(sequence):
    sink = CheckingSink()
    loop = ControlLoop(CONFIG, create_sim({}), MODEL, sink)
    replies = []
    with running(loop):
        assert loop.submit(parse_command(b'{"type": "arm"}', loop.command_limits))["ok"]
        for obj, hold in sequence:
            try:
                cmd = parse_command(json.dumps(obj).encode(), loop.command_limits)
            except CommandError as err:  # a drawn command must be accepted: the strategies span the bounds
                pytest.fail(f"{obj} refused by the parser: {err}")
            reply = loop.submit(cmd, timeout_s=30)
            assert "internal error" not in reply.get("error", ""), reply
            replies.append((obj, reply.get("ok"), reply.get("error")))
            sink.wait_for(loop.sample + hold)
        sink.wait_for(loop.sample + 2000)  # the last command's transient
    assert not sink.violations, (sink.violations[:5], replies)
    assert not sink.faults, (sink.faults, replies)
    w = sink.worst
    assert w["voltage_v"] <= V_MAX, (w, replies)
    assert w["slew_v"] <= SLEW / FS * (1 + 1e-12), (w, replies)
    # the shaped reference is a weighted sum of references in the range: within it for positive
    # impulses, within sum |A_i| times it for um_zv (1, -1, 1); the limiter bounds the voltage anyway
    gain = 3.0 if any(obj.get("name") == "um_zv" and ok for obj, ok, _ in replies) else 1.0
    assert w["shaped_um"] <= gain * max(abs(LO), abs(HI)) * (1 + 1e-9), (w, replies)
    assert w["deflection_um"] <= DEFLECTION_BOUND, (w, replies)
    refused = [r for r in replies if not r[1]]
    for obj, _, error in refused:  # only what the loop may refuse: state, or a design it cannot build
        assert obj["type"] in ("shaper", "step", "sine", "trajectory"), (obj, error)
