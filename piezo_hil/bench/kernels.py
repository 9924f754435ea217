"""Part ``stages``: the chain and the plant in ns/sample, against Python and C baselines."""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from piezo_hil.bench.common import _best, _config

C_SOURCE = Path(__file__).with_name("chain.c")
"""The chain in C (:func:`c_chain` compiles it)."""


def python_chain(x, delays, tap_weights, history: int, thresholds, weights, state, v_min: float,
                 v_max: float, max_step_v: float, last_v: float = 0.0) -> np.ndarray:
    """The compensation chain per sample in plain Python: the benchmark's baseline.

    Shaper (sparse FIR over a ring buffer of zeros) -> PI model (play operators, weighted
    sum) -> limiter (range, then slew), in the same order of operations as the numba
    kernels, so the results agree to rounding.

    Parameters
    ----------
    x : array_like, shape (N,)
        Reference (um).
    delays, tap_weights : array_like, shape (M,)
        Shaper taps: delays (samples, each ``< history``) and weights.
    history : int
        Ring-buffer length (samples).
    thresholds, weights, state : array_like, shape (n,)
        PI model (the inverse, um -> V) and its initial operator outputs.
    v_min, v_max, max_step_v : float
        Voltage range (V) and the largest change per sample (V).
    last_v : float
        Output before the first sample (V).

    Returns
    -------
    ndarray, shape (N,)
        Limited voltage (V).
    """
    ring = [0.0] * int(history)
    taps = list(zip((int(d) for d in delays), (float(w) for w in tap_weights)))
    ops = list(zip((float(r) for r in thresholds), (float(h) for h in weights)))
    z = [float(v) for v in state]
    pos = 0
    last = float(last_v)
    out = []
    for xi in np.asarray(x, dtype=float).tolist():
        pos += 1
        if pos == history:
            pos = 0
        ring[pos] = xi
        s = 0.0
        for d, w in taps:
            s += w * ring[pos - d]  # a negative index wraps around, as the ring does
        y = 0.0
        for i, (r, h) in enumerate(ops):
            zi = z[i]
            if zi < s - r:
                zi = s - r
            elif zi > s + r:
                zi = s + r
            z[i] = zi
            y += h * zi
        v = y
        if not v >= v_min:
            v = v_min if v < v_min else last
        elif v > v_max:
            v = v_max
        if v - last > max_step_v:
            v = last + max_step_v
        elif v - last < -max_step_v:
            v = last - max_step_v
        out.append(v)
        last = v
    return np.array(out)


def c_chain(workdir: Path) -> Callable[..., None] | None:
    """:data:`C_SOURCE` compiled by the system C compiler (``cc -O2``) into ``workdir``, or None without one."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    lib = workdir / "chain.so"
    try:
        subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(C_SOURCE), "-lm"], check=True,
                       capture_output=True, timeout=60)
        fn = ctypes.CDLL(str(lib)).chain
    except (OSError, subprocess.SubprocessError):
        return None
    p, L, D = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    fn.argtypes = [p, L, p, p, L, p, L, p, p, p, p, L, D, D, D, p, p]
    fn.restype = None

    def call(x, delays, sw, ring, pos, r, h, z, vmin, vmax, step, last, out):
        fn(x.ctypes.data, x.shape[0], delays.ctypes.data, sw.ctypes.data, delays.shape[0], ring.ctypes.data,
           ring.shape[0], pos.ctypes.data, r.ctypes.data, h.ctypes.data, z.ctypes.data, r.shape[0],
           vmin, vmax, step, last.ctypes.data, out.ctypes.data)

    return call


def c_chain_full(workdir: Path) -> Callable[..., None] | None:
    """The full chain's C baseline (``chain_full`` of :data:`C_SOURCE`), compiled by :func:`c_chain`, or None."""
    if c_chain(workdir) is None:
        return None
    fn = ctypes.CDLL(str(workdir / "chain.so")).chain_full
    p, L, D = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    fn.argtypes = [p, L, p, p, L, p, L, p, p, p, L, p, p, p, p, L, p, D, D, D, p, p]
    fn.restype = None

    def call(x, delays, sw, ring, pos, lagm, creep, pp, r, h, z, laginv, vmin, vmax, step, last, out):
        fn(x.ctypes.data, x.shape[0], delays.ctypes.data, sw.ctypes.data, delays.shape[0], ring.ctypes.data,
           ring.shape[0], pos.ctypes.data, lagm.ctypes.data, creep.ctypes.data, creep.shape[0] // 3, pp.ctypes.data,
           r.ctypes.data, h.ctypes.data, z.ctypes.data, r.shape[0], laginv.ctypes.data, vmin, vmax, step,
           last.ctypes.data, out.ctypes.data)

    return call


def bench_stages(workdir: Path, n_block: int = 1_000_000, n_python: int = 40_000, n_small: int = 200_000,
                 repeats: int = 5) -> dict[str, Any]:
    """Stage costs (ns/sample): the chain and the plant, numba against Python (and C).

    Parameters
    ----------
    workdir : Path
        Where the C baseline is compiled.
    n_block : int
        Samples of the large-block measurement.
    n_python : int
        Samples of the Python baselines (also compared with the numba results).
    n_small : int
        Samples processed in 20-sample blocks.
    repeats : int
        Timings per figure; the shortest is reported.
    """
    from piezo_hil.edges.modelfile import load_model
    from piezo_hil.numerics.shaping import shaper
    from piezo_hil.stages import LimiterStage, PIStage, ShaperStage

    cfg = _config()
    model = load_model(cfg.model)
    fs = float(cfg.sample_rate_hz)
    lim = cfg.limits
    design = shaper("zvdd", float(model.dynamics.omega_n), float(model.dynamics.zeta))
    lo, hi = model.output_range_um
    t = np.arange(max(n_block, n_python, n_small)) / fs
    x_all = 0.8 * hi * np.sin(2 * np.pi * 20.0 * t) + 0.1 * hi * np.sin(2 * np.pi * 310.0 * t)
    x_all = np.clip(x_all, lo, hi)

    def stages():
        return (ShaperStage(design, fs), PIStage.inverse_of(model.pi),
                LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs))

    sh, pi, li = stages()
    x = x_all[:n_block].copy()
    a, b, v = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    flags = np.zeros(x.shape[0], np.uint8)
    sh.process(x, a), pi.process(a, b), li.process(b, v, flags)  # warm: compiled, pages touched
    t_sh = _best(lambda: sh.process(x, a), repeats)
    t_pi = _best(lambda: pi.process(a, b), repeats)
    t_li = _best(lambda: li.process(b, v, flags), repeats)

    # per 20-sample block, as the loop calls them: preallocated block buffers
    n = int(cfg.block_size)
    blocks = [x_all[i:i + n].copy() for i in range(0, n_small - n + 1, n)]
    ba, bb, bv, bf = np.empty(n), np.empty(n), np.empty(n), np.zeros(n, np.uint8)

    def chain_blocks():
        for blk in blocks:
            sh.process(blk, ba)
            pi.process(ba, bb)
            li.process(bb, bv, bf)

    chain_blocks()
    t_blocks = _best(chain_blocks, repeats)
    samples_small = len(blocks) * n
    t_loop_fused, t_loop_separate = _loop_chain_blocks(model, design, cfg, n, len(blocks), repeats)
    t_loop_full, _ = _loop_chain_blocks(model, design, cfg, n, len(blocks), repeats, full=True)

    # the Python chain, compared with the numba chain from the same (rest) state
    sh2, pi2, li2 = stages()
    xp = x_all[:n_python].copy()
    ap, bp, vp = np.empty_like(xp), np.empty_like(xp), np.empty_like(xp)
    sh2.process(xp, ap), pi2.process(ap, bp), li2.process(bp, vp, np.zeros(xp.shape[0], np.uint8))
    inv = model.pi.inverse()
    t0 = time.perf_counter()
    vpy = python_chain(xp, sh2.delays, sh2.weights, sh2.history, inv.thresholds, inv.weights,
                       np.zeros(inv.n_operators), lim.v_min, lim.v_max, lim.slew_v_per_s / fs)
    t_py = time.perf_counter() - t0
    py_diff = float(np.max(np.abs(vpy - vp)))

    # the chain in C, when a compiler exists
    c_ns = c_diff = None
    c_fn = c_chain(workdir)
    if c_fn is not None:
        cd, cw = np.ascontiguousarray(sh2.delays, np.int64), np.ascontiguousarray(sh2.weights)
        cr, ch = np.ascontiguousarray(inv.thresholds, float), np.ascontiguousarray(inv.weights, float)

        def c_run(xin, out):
            ring, pos, z, last = np.zeros(sh2.history), np.zeros(1, np.int64), np.zeros(cr.shape[0]), np.zeros(1)
            c_fn(xin, cd, cw, ring, pos, cr, ch, z, lim.v_min, lim.v_max, lim.slew_v_per_s / fs, last, out)

        cout = np.empty_like(xp)
        c_run(xp, cout)
        c_diff = float(np.max(np.abs(cout - vp)))
        cbig = np.empty_like(x)
        c_run(x, cbig)
        c_ns = _best(lambda: c_run(x, cbig), repeats) / x.shape[0] * 1e9

    # the plant: numba, per 20-sample block, and its own pure-Python kernel
    plant = _sim_plant(fs, x.shape[0])
    y = np.empty_like(x)
    plant.step_block(v, y)
    t_plant = _best(lambda: plant.step_block(v, y), repeats)
    small = _sim_plant(fs, n)
    vblocks = [v[i:i + n].copy() for i in range(0, n_small - n + 1, n)]
    yb = np.empty(n)

    def plant_blocks():
        for blk in vblocks:
            small.step_block(blk, yb)

    plant_blocks()
    t_plant_blocks = _best(plant_blocks, repeats)
    ref_plant, py_plant = _sim_plant(fs, n_python), _sim_plant(fs, n_python)
    vin = v[:n_python].copy()
    y_nb, y_py = np.empty(n_python), np.empty(n_python)
    ref_plant.step_block(vin, y_nb)
    t0 = time.perf_counter()
    py_plant.step_block_python(vin, y_py)
    t_py_plant = time.perf_counter() - t0
    ok = np.isfinite(y_nb) & np.isfinite(y_py)
    plant_diff = float(np.max(np.abs(y_nb[ok] - y_py[ok]))) if ok.any() else None

    full = _full_chain(model, design, cfg, workdir, x, repeats)

    per = 1e9 / x.shape[0]
    chain_ns = (t_sh + t_pi + t_li) * per
    block_ns = t_blocks / samples_small * 1e9
    n_blocks = len(blocks)
    return {
        "stage_ns_per_sample": {
            "chain": chain_ns,
            "plant": t_plant * per,
            "python_chain": t_py / n_python * 1e9,
            "python_plant": t_py_plant / n_python * 1e9,
            "c_chain": c_ns,
            "shaper": t_sh * per,
            "pi": t_pi * per,
            "limiter": t_li * per,
            "chain_block20": block_ns,
            "plant_block20": t_plant_blocks / samples_small * 1e9,
            "full_chain": full["ns"],
            "full_chain_tracker": full["tracker_ns"],
            "c_full_chain": full["c_ns"],
        },
        "stage_call_overhead_us": {
            "chain_block": (t_blocks - chain_ns * 1e-9 * samples_small) / n_blocks * 1e6,
            "per_stage_call": (t_blocks - chain_ns * 1e-9 * samples_small) / n_blocks / 3 * 1e6,
            "plant_block": (t_plant_blocks - t_plant * per * 1e-9 * samples_small) / n_blocks * 1e6,
            "loop_chain_fused_block": t_loop_fused / n_blocks * 1e6,
            "loop_chain_separate_block": t_loop_separate / n_blocks * 1e6,
            "loop_full_chain_fused_block": t_loop_full / n_blocks * 1e6,
        },
        "stage_check": {
            "python_chain_max_abs_diff_v": py_diff,
            "c_chain_max_abs_diff_v": c_diff,
            "python_plant_max_abs_diff_um": plant_diff,
            "c_full_chain_max_abs_diff_v": full["c_diff"],
        },
        "stage_full_chain": full["description"],
        "stage_chain": (f"{design.name} shaper ({design.impulses} impulses, {sh.delays.shape[0]} taps after "
                        f"discretisation) -> PI inverse ({inv.n_operators} operators) -> limiter "
                        f"(range, slew); block size {n}; best of {repeats}"),
    }


def bench_shapers(workdir: Path, repeats: int = 3) -> dict[str, Any]:
    """Part ``shapers``: seconds to design ``robust`` and ``si`` for the configured model (issue 12: < 1 s)."""
    from piezo_hil.edges.modelfile import load_model

    return {"shaper_design_s": _design_times(load_model(_config().model), repeats)}


def _design_times(model, repeats: int) -> dict[str, float]:
    """Seconds to design each optimised shaper for ``model`` with its memo cleared (best of
    ``repeats``, wall and process CPU), beside the numerical 3-hump EI design as the baseline."""
    from piezo_hil.numerics import shaper_robust, shaping

    wn, zeta, lag = float(model.dynamics.omega_n), float(model.dynamics.zeta), float(model.amplifier_lag_s or 0.0)
    jobs = {
        "robust": (shaper_robust._robust_normalised, lambda: shaping.shaper("robust", wn, zeta, lag_s=lag)),
        "si": (shaper_robust._si_normalised, lambda: shaping.shaper("si", wn, zeta)),
        "3hump_ei": (shaping._ei_normalised, lambda: shaping.shaper("3hump_ei", wn, zeta)),
    }
    out: dict[str, float] = {}
    for name, (memo, build) in jobs.items():
        wall, cpu = math.inf, math.inf
        for _ in range(repeats):
            memo.cache_clear()
            t, c = time.perf_counter(), time.process_time()
            build()
            wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
        out[name], out[f"{name}_cpu"] = wall, cpu
    return out


def _sim_plant(fs: float, block_size: int):
    """The ``sim`` driver's cantilever (shipped parameters, noise seed 1), opened for ``block_size``.

    Taken through the driver seam (:func:`piezo_hil.driver.load_driver`), so the benchmark
    imports nothing of ``drivers``; ``step_block`` and ``step_block_python`` are its
    numba and pure-Python kernels.
    """
    from piezo_hil.edges.driver import load_driver

    drv = load_driver("sim", {"seed": 1})
    drv.open(fs, block_size)
    return drv.plant


def _loop_chain_blocks(model, design, cfg, n: int, blocks: int, repeats: int, full: bool = False) -> tuple[float, float]:
    """Seconds for ``blocks`` armed blocks of the loop's whole chain (sine reference -> shaper ->
    PI inverse (``full``: the full compensator) -> limiter -> tracker): one fused call per block (:func:`piezo_hil.chain.compensate_block`,
    as the loop runs it) and the same stages called one by one (the baseline)."""
    from piezo_hil.edges import telemetry as T
    from piezo_hil.stages.chain import chain_scratch
    from piezo_hil.stages.chain import compensate_block
    from piezo_hil.stages.reference import ReferenceGenerator
    from piezo_hil.stages.reference import sine_program
    from piezo_hil.stages import LimiterStage, ShaperStage
    from piezo_hil.stages.compensator import Compensator
    from piezo_hil.stages.tracker import Tracker

    fs, lim = float(cfg.sample_rate_hz), cfg.limits
    lo, hi = (float(v) for v in model.output_range_um)
    asym, creep, lag = _full_model(model)

    def stages():
        ref = ReferenceGenerator(fs, (lo, hi), T.FLAG_REFERENCE_LIMITED)
        ref.start(sine_program(0.4 * (hi - lo), 20.0, 0.5 * (hi + lo), 1000.0, fs), 0)
        if full:
            comp = Compensator(asym, fs, creep=creep, lag_s=lag)
            tracker = Tracker(asym.pi, fs, asymmetric=asym, creep=creep, lag_s=lag)
        else:
            comp, tracker = Compensator(model.pi, fs), Tracker(model.pi, fs)
        return (ref, ShaperStage(design, fs), comp, LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs), tracker)

    ref, shaped, vcmd, volt, track = (np.empty(n) for _ in range(5))
    flags = np.zeros(n, np.uint8)
    rg, sh, pi, li, tr = stages()
    scratch = chain_scratch(n, tr)

    def fused():
        for i in range(blocks):
            compensate_block(rg, sh, pi, li, tr, i * n, T.FLAG_ARMED, ref, shaped, volt, flags, scratch)

    rg2, sh2, pi2, li2, tr2 = stages()

    def separate():
        for i in range(blocks):
            rg2.generate(i * n, ref, flags, T.FLAG_ARMED)
            sh2.process(ref, shaped)
            pi2.process(shaped, vcmd)
            li2.process(vcmd, volt, flags)
            tr2.process(volt, track)

    fused(), separate()
    return _best(fused, repeats), _best(separate, repeats)


def _full_model(model):
    """``model``'s asymmetric PI and creep, or (a model file without them) a cubic ``P`` and the shipped
    truth's creep elements, so the full chain is timed with every stage and the table path of ``P^-1``."""
    from piezo_hil.numerics.creep import CreepModel
    from piezo_hil.numerics.gpi import AsymmetricPIModel

    lo, hi = (float(v) for v in model.output_range_um)
    asym = model.asymmetric or AsymmetricPIModel(model.pi, (0.0015, 1e-5), (1.2 * lo, 1.2 * hi))
    creep = model.creep or CreepModel(fractions=(0.001, 0.001), time_constants_s=(1.0, 20.0))
    lag = model.amplifier_lag_s or 3.954801e-4
    return asym, creep, lag


def _full_chain(model, design, cfg, workdir: Path, x: np.ndarray, repeats: int) -> dict[str, Any]:
    """ns/sample of shaper -> full compensator -> limiter in one block (and of the tracker), and the C baseline."""
    from piezo_hil.stages import LimiterStage, ShaperStage
    from piezo_hil.stages.compensator import Compensator
    from piezo_hil.stages.tracker import Tracker

    fs, lim = float(cfg.sample_rate_hz), cfg.limits
    asym, creep, lag = _full_model(model)

    def stages():
        return (ShaperStage(design, fs), Compensator(asym, fs, creep=creep, lag_s=lag),
                LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs), Tracker(asym.pi, fs, asymmetric=asym,
                                                                                   creep=creep, lag_s=lag))

    sh, comp, li, tr = stages()
    a, b, v, y = (np.empty_like(x) for _ in range(4))
    flags = np.zeros(x.shape[0], np.uint8)

    def run():
        sh.process(x, a)
        comp.process(a, b)
        li.process(b, v, flags)

    run()
    t = _best(run, repeats)
    tr.process(v, y)
    t_tr = _best(lambda: tr.process(v, y), repeats)
    c_ns = c_diff = None
    c_fn = c_chain_full(workdir)
    if c_fn is not None:
        sh2, comp2, li2, _ = stages()
        cp, rhz = comp2.kernel_args
        delays, weights = np.ascontiguousarray(sh2.delays, np.int64), np.ascontiguousarray(sh2.weights)
        o_lag, o_creep, o_pp, o_inv = (int(cp[i]) for i in (3, 4, 6, 8))
        pp = np.ascontiguousarray(cp[o_pp:o_pp + int(cp[7])])
        r, h = np.ascontiguousarray(rhz[0]), np.ascontiguousarray(rhz[1])

        def c_run(out):
            lagm, cr = cp[o_lag:o_lag + 3].copy(), cp[o_creep:o_creep + int(cp[5])].copy()
            laginv, z = cp[o_inv:o_inv + 3].copy(), rhz[2].copy()
            c_fn(x, delays, weights, np.zeros(sh2.history), np.zeros(1, np.int64), lagm, cr, pp, r, h, z, laginv,
                 lim.v_min, lim.v_max, lim.slew_v_per_s / fs, np.zeros(1), out)

        sh3, comp3, li3, _ = stages()  # numba from rest, as the C run starts
        ref = np.empty_like(x)
        sh3.process(x, a)
        comp3.process(a, b)
        li3.process(b, ref, flags)
        cout = np.empty_like(x)
        c_run(cout)
        c_diff = float(np.max(np.abs(cout - ref)))
        c_ns = _best(lambda: c_run(cout), repeats) / x.shape[0] * 1e9
    kind = "analytic (quadratic)" if len(asym.poly) == 1 else "table + Newton"
    return {"ns": t / x.shape[0] * 1e9, "tracker_ns": t_tr / x.shape[0] * 1e9, "c_ns": c_ns, "c_diff": c_diff,
            "description": (f"{design.name} shaper -> {' -> '.join(comp.stages)} (P of degree {asym.degree}, "
                            f"P^-1 {kind}; {asym.pi.n_operators} operators; {creep.n_elements} creep elements) -> "
                            f"limiter, one block of {x.shape[0]} samples; tracker: lag -> PI -> P -> creep")}
