"""The chain the loop drives and its state: reference generator, shaper, PI inverse, limiter, tracker.

The per-block work is one numba call (:func:`piezo_hil.chain.compensate_block`, or the
idle ramp and :func:`piezo_hil.chain.output_block` when not armed), made by the loop on
these objects; this class holds them, installs a model, designs shaper stages within the
command bounds (off the loop thread) and starts bumpless transfers.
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
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.errors import CommandError, ConfigError, ModelError
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import hold_program
from piezo_hil.stages import LimiterStage, PIStage, ShaperStage
from piezo_hil.stages.idle import idle_kernel
from piezo_hil.stages.sensor import sensor_kernel
from piezo_hil.loop.models import limits_for, shaper_stage_for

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
        self.transfer_n = max(1, int(round(comp.transfer_ms * fs / 1000.0)))
        self.install(model, model_path, None, 0)
        try:
            self.shaper_stage = self.stage_for(comp.shaper, *self.shaper_override)
        except (ModelError, CommandError) as err:
            raise ConfigError(f"compensation.shaper: {err}") from None
        self.shaper_stage.reset(self.hold_ref)
        self.pi: PIStage | None = None

    def install(self, model: CompensationModel, path: str | None, state: np.ndarray | None, sample: int) -> None:
        """Use ``model`` from ``sample`` on, its tracker from play-operator ``state`` (default: at rest)."""
        lo, hi = float(model.output_range_um[0]), float(model.output_range_um[1])
        self.model = model
        self.model_path = path
        self.tracker = PIStage(model.pi, state)
        self.scratch = chain_scratch(self._n, self.tracker)
        self.inv_gain = 1.0 / float(model.gain_um_per_v)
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
        return self.scratch[1 + self.tracker.kernel_args[0].shape[1]:][i]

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
        limiter, tracker = LimiterStage(-1.0, 1.0, 1.0, fs), PIStage(self.model.pi)
        scratch = chain_scratch(n, tracker)
        stage = ShaperStage(self.shaper_stage.shaper, fs, self.shaper_stage.history)
        compensate_block(gen, stage, PIStage(self.model.pi), self.inv_gain, limiter, tracker, 0, 0,
                         x, out, out2, flags, scratch)
        idle_kernel(0.0, 0, ramp_n, 0.0, 0.0, 0, T.FLAG_RAMPING, x, out, out2, flags)
        output_block(limiter, tracker, x, out, flags, scratch)
        sensor_kernel(out3, -1.0, 1.0, 1.0, 1.0, 0.0, np.zeros(4), T.FLAG_SENSOR_INVALID, flags)
