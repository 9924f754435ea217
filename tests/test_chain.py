"""The fused chain equals the stages called one after the other, sample for sample."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.edges import telemetry as T
from piezo_hil.stages.chain import (
    _chain_kernel_py,
    _output_kernel_py,
    chain_kernel,
    chain_scratch,
    compensate_block,
    output_block,
    output_kernel,
    start_transfer,
    transfer_left,
    undo_block,
)
from piezo_hil.numerics.creep import CreepModel
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import sine_program
from piezo_hil.numerics.shaping import shaper
from piezo_hil.stages import LimiterStage, ShaperStage
from piezo_hil.stages.compensator import Compensator
from piezo_hil.stages.tracker import Tracker

FS = 20_000.0
N = 20
MODEL = PIModel(np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0]), np.array([0.24, 0.05, 0.04, 0.03, 0.02, 0.01]))


def stages(v_max: float = 45.0, slew: float = 400_000.0):
    ref = ReferenceGenerator(FS, (-15.0, 12.0), T.FLAG_REFERENCE_LIMITED)
    ref.start(sine_program(14.0, 150.0, 0.0, 3.0, FS), 40)  # clipped at 12 um: reference_limited flags
    return (ref, ShaperStage(shaper("zvd", 3092.0, 0.029), FS), Compensator(MODEL, FS),
            LimiterStage(-v_max, v_max, slew, FS, clamped_flag=T.FLAG_VOLTAGE_CLAMPED, slew_flag=T.FLAG_SLEW_LIMITED),
            Tracker(MODEL, FS))


def separate(ref_gen, shp, comp, lim, tracker, k, base, out):
    """The loop's old per-stage calls."""
    ref, shaped, vcmd, volt, track, flags = out
    ref_gen.generate(k, ref, flags, base)
    shp.process(ref, shaped)
    comp.process(shaped, vcmd)
    lim.process(vcmd, volt, flags)
    tracker.process(volt, track)


def buffers():
    return [np.zeros(N) for _ in range(5)] + [np.zeros(N, np.uint8)]


def fused_outputs(out, scratch, tracker):
    """(ref, shaped, vcmd, volt, track, flags), the middle two from the scratch."""
    m = tracker.save_size
    ref, shaped, volt, flags = out
    return [ref, shaped, scratch[1 + m:1 + m + N], volt, scratch[1 + m + N:1 + m + 2 * N], flags]


ASYM = AsymmetricPIModel(MODEL, (0.0015, 1e-5), (-16.0, 16.0))
CREEP = CreepModel(fractions=(0.02, 0.01), time_constants_s=(0.005, 0.1))
LAG_S = 3.954801e-4


def _full(x):
    """The stages with the full chain's compensator and tracker in place of the paper's."""
    return x[:2] + (Compensator(ASYM, FS, creep=CREEP, lag_s=LAG_S),) + x[3:4] + (
        Tracker(MODEL, FS, asymmetric=ASYM, creep=CREEP, lag_s=LAG_S),)


@pytest.mark.parametrize("compensate", ["pi_inverse", "gain", "full"])
def test_compensate_block_equals_the_stages_one_after_the_other(compensate):
    a, b = stages(v_max=20.0, slew=25_000.0), stages(v_max=20.0, slew=25_000.0)  # clamps and slew limits act
    if compensate == "gain":
        a, b = (x[:2] + (Compensator(0.375, FS),) + x[3:] for x in (a, b))
    elif compensate == "full":
        a, b = _full(a), _full(b)
    scratch = chain_scratch(N, a[4])
    seen_flags = 0
    for k in range(40, 40 + 60 * N, N):
        out, ref = [np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N, np.uint8)], buffers()
        compensate_block(a[0], a[1], a[2], a[3], a[4], k, T.FLAG_ARMED, *out, scratch)
        fused = fused_outputs(out, scratch, a[4])
        separate(b[0], b[1], b[2], b[3], b[4], k, T.FLAG_ARMED, ref)
        for x, y in zip(fused, ref):
            np.testing.assert_array_equal(x, y)
        seen_flags |= int(np.bitwise_or.reduce(fused[5]))
    assert a[0].last_um == b[0].last_um and a[3].last_v == b[3].last_v
    np.testing.assert_array_equal(a[4].state, b[4].state)
    for bit in (T.FLAG_ARMED, T.FLAG_REFERENCE_LIMITED, T.FLAG_SLEW_LIMITED, T.FLAG_VOLTAGE_CLAMPED):
        assert seen_flags & bit, f"flag {T.FLAG_NAMES[bit]} was exercised"


@pytest.mark.parametrize("full", [False, True], ids=["paper", "full"])
def test_numba_kernels_equal_their_python_functions(full):
    results = []
    for chain, output in ((chain_kernel, output_kernel), (_chain_kernel_py, _output_kernel_py)):
        ref_gen, shp, pi, lim, tracker = _full(stages()) if full else stages()
        gain = Compensator(0.4, FS, lag_s=LAG_S if full else None)
        scratch = chain_scratch(N, tracker)
        out = []
        for i, k in enumerate(range(40, 40 + 30 * N, N)):
            ref, shaped, volt, flags = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N, np.uint8)
            comp = pi if i % 2 == 0 else gain
            chain(*ref_gen.kernel_args, k - ref_gen.start_sample, T.FLAG_ARMED, *shp.kernel_args,
                  *comp.kernel_args, *lim.kernel_args, *tracker.kernel_args, ref, shaped, volt, flags, scratch)
            s1 = scratch.copy()
            vcmd2, volt2, flags2 = np.full(N, -3.0), np.zeros(N), np.zeros(N, np.uint8)
            output(vcmd2, *lim.kernel_args, *tracker.kernel_args, volt2, flags2, scratch)
            out.append(np.concatenate([ref, shaped, volt, flags, s1, volt2, flags2, scratch]))
        results.append(np.concatenate(out))
    np.testing.assert_allclose(results[0], results[1], rtol=0, atol=1e-9)  # rounding: the reassociated PI sum


def test_undo_puts_limiter_and_tracker_back_as_before_the_block():
    _, _, _, lim, tracker = stages()
    scratch = chain_scratch(N, tracker)
    vcmd, volt, flags = np.linspace(0.0, 20.0, N), np.zeros(N), np.zeros(N, np.uint8)
    output_block(lim, tracker, vcmd, volt, flags, scratch)
    v1, z1 = lim.last_v, tracker.state
    output_block(lim, tracker, vcmd + 10.0, volt, flags, scratch)
    track = fused_outputs([None, None, volt, flags], scratch, tracker)[4]
    assert lim.last_v != v1 and not np.array_equal(tracker.state, z1)
    undo_block(lim, tracker, scratch)
    assert lim.last_v == v1
    np.testing.assert_array_equal(tracker.state, z1)
    # the tracker's output is the direct model's response to the limited voltage
    np.testing.assert_allclose(track[-1], MODEL.run(np.concatenate([np.linspace(0.0, 20.0, N), volt]))[-1])


@pytest.mark.parametrize("chain", [chain_kernel, _chain_kernel_py], ids=["numba", "python"])
def test_a_bumpless_transfer_adds_a_raised_cosine_to_the_compensator_input(chain):
    """Issue 9, finding 6: the offset fades as offset (1 + cos(pi j / n)) / 2, then nothing."""
    a, b = stages(), stages()
    sa, sb = chain_scratch(N, a[4]), chain_scratch(N, b[4])
    n, offset = 50, -2.5
    start_transfer(sa, offset, n)
    assert transfer_left(sa) == n and transfer_left(sb) == 0
    got, plain = [], []
    for k in range(40, 40 + 5 * N, N):
        for (ref_gen, shp, pi, lim, tracker), scratch, keep in ((a, sa, got), (b, sb, plain)):
            ref, shaped, volt, flags = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N, np.uint8)
            chain(*ref_gen.kernel_args, k - ref_gen.start_sample, T.FLAG_ARMED, *shp.kernel_args,
                  *pi.kernel_args, *lim.kernel_args, *tracker.kernel_args, ref, shaped, volt, flags, scratch)
            keep.append((shaped, volt))
    shaped_a, volt_a = (np.concatenate([g[i] for g in got]) for i in (0, 1))
    shaped_b = np.concatenate([p[0] for p in plain])
    j = np.arange(5 * N)
    np.testing.assert_allclose(shaped_a - shaped_b, np.where(j < n, offset * 0.5 * (1 + np.cos(np.pi * j / n)), 0.0),
                               atol=1e-12)
    assert transfer_left(sa) == 0
    # the compensator saw the offset input: the direct model of its voltage gives it back
    np.testing.assert_allclose(MODEL.run(volt_a), shaped_a, atol=1e-9)
    start_transfer(sa, 1.0, 0)
    assert transfer_left(sa) == 0


@pytest.mark.parametrize("kernel", [chain_kernel, _chain_kernel_py], ids=["numba", "python"])
@pytest.mark.parametrize("where", ["shaper_ring", "shaper_weight", "pi_inverse"])
def test_a_non_finite_stage_output_is_reported_with_its_index(kernel, where):
    """Issue 9: a nan in the chain returned nothing; the limiter held the last voltage and nobody knew."""
    ref_gen, shp, pi, lim, tracker = stages()
    scratch = chain_scratch(N, tracker)
    ref, shaped, volt, flags = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N, np.uint8)
    args = lambda k: (*ref_gen.kernel_args, k - ref_gen.start_sample, T.FLAG_ARMED, *shp.kernel_args,  # noqa: E731
                      *pi.kernel_args, *lim.kernel_args, *tracker.kernel_args, ref, shaped, volt, flags, scratch)
    assert kernel(*args(40)) == -1
    taps = shp.kernel_args[0].shape[0] - 1
    if where == "shaper_ring":
        shp.kernel_args[1][taps:] = np.inf  # every past input: the first output is inf - inf
    elif where == "shaper_weight":
        shp.kernel_args[1][0] = np.nan
    else:
        pi.kernel_args[1][1, 0] = np.nan  # a weight of the inverse: the commanded voltage is nan
    assert kernel(*args(40 + N)) == 0
    assert np.all(np.isfinite(volt)), "the limiter never passes a non-finite value"
    assert np.all(volt == volt[0]), "it holds the last finite voltage"


def test_compensate_block_returns_the_first_non_finite_index():
    ref_gen, shp, pi, lim, tracker = stages()
    scratch = chain_scratch(N, tracker)
    out = [np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N, np.uint8)]
    assert compensate_block(ref_gen, shp, pi, lim, tracker, 40, T.FLAG_ARMED, *out, scratch) == -1
    gain = Compensator(0.4, FS)
    gain.kernel_args[0][1] = np.nan  # 1 / gain
    assert compensate_block(ref_gen, shp, gain, lim, tracker, 40 + N, T.FLAG_ARMED, *out, scratch) == 0
    assert np.all(np.isfinite(out[2]))
