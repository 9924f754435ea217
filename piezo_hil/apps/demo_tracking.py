"""``piezo-hil demo``'s preview tracking (issue 12): a 7.5 um sine followed in time, 1 to 150 Hz.

Each frequency is run through the daemon's reference generator, shaper (ZVD, the daemon's
default), compensator (:class:`piezo_hil.loop.models.Chains`: the paper's chain, shaper -> PI
inverse, or the full one, lag model -> PI inverse -> lag inverse) and the simulated cantilever:
as the paper does (the reference as it is, the paper's chain: it delays the reference by the
shaper's duration and the amplifier's lag) and with preview on the daemon's default chain
(the generator feeds the shaper the sine the chain maps onto the reference, :mod:`piezo_hil.numerics.preview`,
and its reference stays the sine as asked). The error is the deflection against the reference
*in time*, rms over the second half of the sine (after the start transient), in % of the
reference's range (15 um).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezo_hil.apps.simrun import sim_response
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.loop.models import Chains
from piezo_hil.numerics.preview import LinearChain
from piezo_hil.numerics.shaping import shaper as make_shaper
from piezo_hil.stages import ShaperStage
from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import sine_program

__all__ = ["TRACKING_PREVIEW_HZ", "tracking_preview", "track_sine", "tracking_rows"]

TRACKING_PREVIEW_HZ = (1.0, 10.0, 50.0, 100.0, 150.0)
"""The frequencies of ``tracking_preview`` (issue 12)."""


def _cycles(frequency_hz: float) -> float:
    return max(2.0, math.ceil(0.06 * frequency_hz))  # at least 60 ms: the start transient is 8 ms


def track_sine(model: CompensationModel, frequency_hz: float, *, preview: bool = True, shaper_name: str = "zvd",
               chain_name: str = "full", amplitude_um: float = 7.5, sample_rate_hz: float = 20_000.0, sim_options: dict | None = None,
               seed: int = 1, block: int = 2000) -> dict[str, Any]:
    """Follow ``amplitude_um sin(2 pi f t)`` on the simulated cantilever and measure the error in time.

    Parameters
    ----------
    model : CompensationModel
        The compensation model (PI inverse, mode, amplifier lag).
    frequency_hz : float
        The sine's frequency (Hz).
    preview : bool
        Preview on (the pre-compensated sine) or off (the reference as it is).
    shaper_name : str
        The shaper, designed for the model's mode.
    chain_name : {"full", "paper"}
        The compensator (``compensation.chain``; default the daemon's, ``"full"``).
    amplitude_um : float
        About offset 0 (um).
    sample_rate_hz : float
        Loop rate (Hz).
    sim_options : dict, optional
        The sim driver's options (truth overrides: ``dynamics``, ``amplifier``...; a truth the
        model was not fitted to).
    seed : int
        The sensor noise's seed.
    block : int
        Samples per driver block.

    Returns
    -------
    dict
        ``frequency_hz``, ``rms_error_percent`` (% of the range ``2 amplitude_um``), ``rms_error_um``,
        ``peak_voltage_v``, ``preview`` (the program's ``preview`` description) and ``trace``
        (time s, reference, deflection: the measured window).
    """
    from piezo_hil.edges.driver import load_driver  # the sim driver through the seam, as the daemon loads it

    fs = float(sample_rate_hz)
    stage = ShaperStage(make_shaper(shaper_name, model.dynamics.omega_n, model.dynamics.zeta), fs)
    lo, hi = (float(x) for x in model.output_range_um)
    cycles = _cycles(frequency_hz)
    chain = None
    if preview:
        chain = LinearChain(model.dynamics.omega_n, model.dynamics.zeta, model.amplifier_lag_s or 0.0, fs,
                            stage.delays, stage.weights)
    program = sine_program(amplitude_um, frequency_hz, 0.0, cycles, fs, preview=chain, range_um=(lo, hi))
    nominal = sine_program(amplitude_um, frequency_hz, 0.0, cycles, fs)
    total = program.n_samples + int(0.01 * fs)
    gen = ReferenceGenerator(fs, (lo, hi))
    gen.start(program, 0)
    ref, pre = np.empty(total), np.empty(total)
    gen.generate(0, ref, np.empty(total, np.uint8), shaper_input=pre)  # the target, and what the shaper gets
    shaped, volt = np.empty(total), np.empty(total)
    stage.process(pre, shaped)
    Chains(model, fs).compensators[(chain_name, True)].process(shaped, volt)
    y = sim_response(volt, fs, {"seed": int(seed), **(sim_options or {})}, block)
    n = nominal.n_samples
    j = np.arange(n // 2, n)
    want = ref[j]  # the telemetry's reference: the sine as asked here, with or without preview
    err = y[j] - want
    rms = float(np.sqrt(np.nanmean(err ** 2)))
    return {"frequency_hz": float(frequency_hz), "rms_error_percent": 100.0 * rms / (2.0 * amplitude_um),
            "rms_error_um": rms, "peak_voltage_v": float(np.max(np.abs(volt))),
            "preview": program.description["preview"], "trace": (j / fs, want, y[j])}


def tracking_preview(model: CompensationModel, sample_rate_hz: float = 20_000.0, *, shaper_name: str = "zvd",
                     frequencies_hz=TRACKING_PREVIEW_HZ, sim_options: dict | None = None, seed: int = 1) -> list[dict]:
    """The demo's ``tracking_preview`` rows: ``frequency_hz``, ``rms_error_percent`` (preview on the full
    chain), beside ``rms_error_percent_without_preview`` (the paper's chain, no preview),
    ``rms_error_percent_paper_chain`` (preview on the paper's chain), ``advance_ms`` and ``peak_voltage_v``.

    Parameters
    ----------
    model : CompensationModel
    sample_rate_hz : float
    shaper_name : str
        Default ``"zvd"`` (the daemon's).
    frequencies_hz : sequence of float
        Default :data:`TRACKING_PREVIEW_HZ`.
    sim_options : dict, optional
        Truth overrides for the sim driver (:func:`track_sine`).
    seed : int
        The sensor noise's seed.
    """
    rows = []
    for f in frequencies_hz:
        on = track_sine(model, f, preview=True, shaper_name=shaper_name, sample_rate_hz=sample_rate_hz,
                        sim_options=sim_options, seed=seed)
        off = track_sine(model, f, preview=False, shaper_name=shaper_name, chain_name="paper",
                         sample_rate_hz=sample_rate_hz, sim_options=sim_options, seed=seed)
        paper = track_sine(model, f, preview=True, shaper_name=shaper_name, chain_name="paper",
                           sample_rate_hz=sample_rate_hz, sim_options=sim_options, seed=seed)
        rows.append({"frequency_hz": on["frequency_hz"], "rms_error_percent": on["rms_error_percent"],
                     "rms_error_percent_without_preview": off["rms_error_percent"],
                     "rms_error_percent_paper_chain": paper["rms_error_percent"],
                     "advance_ms": float(on["preview"].get("advance_ms", 0.0)),
                     "peak_voltage_v": on["peak_voltage_v"]})
    return rows


def tracking_rows(rows: list[dict], shaper_name: str = "zvd") -> list[tuple[str, str, str, str]]:
    """Table rows (quantity, paper, simulated, note) for ``tracking_preview``."""
    out = []
    for r in rows:
        out.append((f"tracking 7.5 um {r['frequency_hz']:g} Hz, {shaper_name}: rms err in time (% of range)", "",
                    f"{r['rms_error_percent_without_preview']:.2f} -> {r['rms_error_percent_paper_chain']:.2f} -> "
                    f"{r['rms_error_percent']:.2f}",
                    f"paper's chain -> + preview -> full chain + preview (advanced {r['advance_ms']:.2f} ms; "
                    f"peak {r['peak_voltage_v']:.1f} V)"))
    return out
