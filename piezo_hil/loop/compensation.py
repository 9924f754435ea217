"""The chain the loop drives and its state: reference generator, shaper, compensator, limiter, tracker.

The per-block work is one numba call (:func:`piezo_hil.chain.compensate_block`, or the
idle ramp and :func:`piezo_hil.chain.output_block` when not armed), made by the loop on
these objects; this class holds them, installs a model (with its chains built off the loop
thread, :func:`piezo_hil.loop.models.build_chains`), designs shaper stages within the command
bounds (off the loop thread), switches the compensator (``compensation.chain`` paper or full,
hysteresis compensation on or off) and starts bumpless transfers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezo_hil.edges import telemetry as T
from piezo_hil.stages.chain import chain_scratch
from piezo_hil.stages.chain import compensate_block
from piezo_hil.stages.chain import output_block
from piezo_hil.stages.chain import start_transfer
from piezo_hil.stages.chain import vcmd_offset
from piezo_hil.stages.compensator import Compensator
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.errors import CommandError, ConfigError, ModelError
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import hold_program
from piezo_hil.stages import LimiterStage, ShaperStage
from piezo_hil.stages.idle import idle_kernel
from piezo_hil.stages.sensor import sensor_kernel
from piezo_hil.loop.models import Chains, build_chains, limits_for, shaper_stage_for

__all__ = ["Compensation"]


class Compensation:
    """The loop's compensation chain over one model (loop thread, but for :meth:`stage_for`).

    Parameters
    ----------
    config : DaemonConfig
        ``limits``, ``compensation`` and ``commands`` are read.
    model : CompensationModel
        The model to start with.
    model_path : str, optional
        Where it came from (shown in status).

    Raises
    ------
    ConfigError
        If the configured shaper cannot be built for the model.
    """

    def __init__(self, config: DaemonConfig, model: CompensationModel, model_path: str | None) -> None:
        self._config = config
        n = config.block_size
        fs = config.sample_rate_hz
        self._n, self._fs = n, fs
        self.vcmd = np.zeros(n)
        lim = config.limits
        self.limiter = LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs,
                                    clamped_flag=T.FLAG_VOLTAGE_CLAMPED, slew_flag=T.FLAG_SLEW_LIMITED)
        comp = config.compensation
        self.shaper_override = (comp.omega_n_rad_s, comp.zeta, {})  # the design mode and options in use
        self.hyst = comp.hysteresis_compensation
        self.chain = comp.chain
        self.transfer_n = max(1, int(round(comp.transfer_ms * fs / 1000.0)))
        try:
            chains = build_chains(model, fs)
        except ModelError as err:
            raise ConfigError(f"model: {err}") from None
        self.install(model, model_path, None, 0, chains)
        try:
            self.shaper_stage = self.stage_for(comp.shaper, *self.shaper_override)
        except (ModelError, CommandError) as err:
            raise ConfigError(f"compensation.shaper: {err}") from None
        self.shaper_stage.reset(self.hold_ref)
        self.active: Compensator | None = None
        """The compensator of the armed chain (None when not armed)."""

    def install(self, model: CompensationModel, path: str | None, state: np.ndarray | None, sample: int,
                chains: Chains) -> None:
        """Use ``model`` (its ``chains``, :func:`~piezo_hil.loop.models.build_chains`) from ``sample`` on,
        its tracker from play-operator ``state`` (default: at rest), the amplifier at the limiter's
        output and no creep."""
        lo, hi = float(model.output_range_um[0]), float(model.output_range_um[1])
        self.model = model
        self.model_path = path
        self.tracker = chains.tracker
        self.tracker.reset(state, self.limiter.last_v)
        self.compensators = chains.compensators
        self.scratch = chain_scratch(self._n, self.tracker)
        self._v0 = vcmd_offset(self.tracker)
        self.refgen = ReferenceGenerator(self._fs, (lo, hi), T.FLAG_REFERENCE_LIMITED)
        self.hold_ref = self.hold_shaped = min(max(self.tracker.output(), lo), hi)
        self.refgen.start(hold_program(self.hold_ref), sample)
        self.command_limits, self.shaper_history = limits_for(self._config, model)

    def stage_for(self, name: str, omega_n: float | None, zeta: float | None, options: dict | None = None,
                  model: CompensationModel | None = None) -> ShaperStage:
        """A shaper stage within the command bounds of ``model`` (default: the one in use); allocates,
        never on the loop thread. Raises as :func:`piezo_hil.loop.models.shaper_stage_for`."""
        if model is None:
            return shaper_stage_for(name, omega_n, zeta, self.model, self.command_limits, self.shaper_history,
                                    self._fs, options)
        limits, history = limits_for(self._config, model)
        return shaper_stage_for(name, omega_n, zeta, model, limits, history, self._fs, options)

    def rest_reference(self) -> float:
        """The reference the tracked actuator state rests at, within the reference range."""
        lo, hi = self.refgen.range_um
        return min(max(self.tracker.output(), lo), hi)

    def last_vcmd(self, i: int) -> float:
        """The commanded voltage of sample ``i`` of the block computed last (before the limiter)."""
        return self.scratch[self._v0 + i]

    def compensator(self, chain: str | None = None, hyst: bool | None = None) -> Compensator:
        """The compensator of ``chain`` with hysteresis compensation ``hyst`` (default: those in force)."""
        return self.compensators[(self.chain if chain is None else chain, self.hyst if hyst is None else hyst)]

    def take_over(self, compensator: Compensator) -> float:
        """Make ``compensator`` the armed one, matched to the tracker; returns the input (um) at which
        its next command is the voltage sent last (no allocation: the loop thread may call it)."""
        x = compensator.transfer(self.tracker, self.limiter.last_v)
        self.active = compensator
        return x

    def bumpless(self, input_um: float) -> dict[str, Any]:
        """Start a bumpless transfer to the chain now installed: its compensator's input is
        ``input_um`` at the next sample, fading to the shaped reference over ``compensation.transfer_ms``."""
        stage = self.shaper_stage
        shaped_um = float(np.dot(stage.weights, stage.state[-1 - stage.delays]))  # its last output
        offset = input_um - shaped_um
        if not math.isfinite(offset):
            offset = 0.0
        start_transfer(self.scratch, offset, self.transfer_n)
        return {"transfer_offset_um": offset, "transfer_samples": self.transfer_n}

    def warm_up(self, ramp_n: int) -> None:
        """Call every kernel of the block path once, so the first real block is not a compile."""
        n, fs = self._n, self._fs
        x, out, out2, out3 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        flags = np.zeros(n, np.uint8)
        gen = ReferenceGenerator(fs, self.refgen.range_um, T.FLAG_REFERENCE_LIMITED)
        limiter, chains = LimiterStage(-1.0, 1.0, 1.0, fs), build_chains(self.model, fs)
        tracker = chains.tracker
        scratch = chain_scratch(n, tracker)
        stage = ShaperStage(self.shaper_stage.shaper, fs, self.shaper_stage.history)
        for comp in chains.compensators.values():
            comp.transfer(tracker, 0.0)
            compensate_block(gen, stage, comp, limiter, tracker, 0, 0, x, out, out2, flags, scratch)
        idle_kernel(0.0, 0, ramp_n, 0.0, 0.0, 0, T.FLAG_RAMPING, x, out, out2, flags)
        output_block(limiter, tracker, x, out, flags, scratch)
        sensor_kernel(out3, -1.0, 1.0, 1.0, 1.0, 0.0, np.zeros(4), T.FLAG_SENSOR_INVALID, flags)
