"""The model side of the loop: command bounds for a model, shaper stages within them, the chains
built for a model (:func:`build_chains`), the model folder.

Everything here allocates or reads files: it runs off the loop thread (at start-up or
while a command is prepared), never in a block.
"""

from __future__ import annotations

import math
from pathlib import Path

from piezo_hil.edges.commands import CommandLimits
from piezo_hil.edges.commands import shaper_mode_error
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.errors import CommandError
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.loop.designer import design_shaper
from piezo_hil.numerics.shaping import SHAPERS
from piezo_hil.numerics.shaping import shaper_names
from piezo_hil.stages import ShaperStage
from piezo_hil.stages.compensator import Compensator
from piezo_hil.stages.tracker import Tracker

__all__ = ["ModelFolder", "Chains", "CHAINS", "build_chains", "limits_for", "shaper_stage_for"]

CHAINS = ("paper", "full")
"""The compensation chains: the paper's (shaper -> PI inverse -> limiter) and the full one (every
stage the model has: lag model, creep inverse, asymmetric or classical PI inverse, lag inverse)."""


class Chains:
    """Everything the loop compensates ``model`` with, built once (off the loop thread).

    ``tracker`` runs the model's whole direct part (lag, PI, P, creep: those it has) whatever the
    chain; ``compensators[(chain, hysteresis_on)]`` are the four compensators a command may switch
    between while armed, each matched to the tracker when it takes over (no allocation then).
    """

    __slots__ = ("model", "tracker", "compensators")

    def __init__(self, model: CompensationModel, fs: float) -> None:
        lag = model.amplifier_lag_s if model.amplifier_lag_s else None  # 0 or None: no lag
        self.model = model
        self.tracker = Tracker(model.pi, fs, asymmetric=model.asymmetric, creep=model.creep, lag_s=lag)
        full = model.asymmetric if model.asymmetric is not None else model.pi
        self.compensators = {
            ("paper", True): Compensator(model.pi, fs),
            ("paper", False): Compensator(float(model.gain_um_per_v), fs),
            ("full", True): Compensator(full, fs, creep=model.creep, lag_s=lag),
            ("full", False): Compensator(float(model.gain_um_per_v), fs, creep=model.creep, lag_s=lag),
        }


def build_chains(model: CompensationModel, fs: float) -> Chains:
    """The tracker and the compensators for ``model`` at ``fs`` (Hz). Raises ModelError (a part that cannot be built)."""
    return Chains(model, fs)


def limits_for(config: DaemonConfig, model: CompensationModel) -> tuple[CommandLimits, int]:
    """The command bounds for ``model`` and the input history every shaper stage then has."""
    fs = config.sample_rate_hz
    lo, hi = float(model.output_range_um[0]), float(model.output_range_um[1])
    delay_ms = config.compensation.max_shaper_delay_ms
    limits = CommandLimits.for_model(
        (lo, hi), float(model.dynamics.omega_n), float(model.dynamics.zeta), fs,
        max_shaper_delay_s=None if delay_ms is None else delay_ms * 1e-3,
        max_trajectory_samples=config.commands.max_trajectory_samples,
        max_payload_bytes=config.commands.max_payload_bytes,
        shaper_names=tuple(shaper_names()),
    )
    # the longest shaper's delays (a split tap adds one) fit in the ring
    longest = limits.max_shaper_delay_s * (1.0 + 1e-9) * fs
    return limits, int(math.floor(longest)) + 2


def shaper_stage_for(name: str, omega_n: float | None, zeta: float | None, model: CompensationModel,
                     limits: CommandLimits, history: int, fs: float, options: dict | None = None) -> ShaperStage:
    """Design a shaper within ``limits`` (``None``: the model's own ``omega_n`` / ``zeta``) and
    build its stage with ``history`` samples of input.

    ``options`` are the command's design options (``robust``, ``si``); ``robust`` is designed
    with the model's identified amplifier lag (``dynamics.amplifier_lag_s``; none if the file
    has none). The designs are memoised, so the same model and options cost no second design;
    ``robust`` and ``si`` are designed in a worker process (:mod:`piezo_hil.loop.designer`).

    Raises
    ------
    CommandError
        For a design mode or a duration out of bounds (naming the field, value and bound).
    ModelError
        For a design that fails.
    """
    error = shaper_mode_error(omega_n, zeta, limits)
    if error is not None:
        raise CommandError(error)
    dyn = model.dynamics
    opts = dict(options or {})
    spec = SHAPERS.get(name)
    if spec is not None and "lag_s" in spec.options:
        opts["lag_s"] = float(model.amplifier_lag_s or 0.0)
    design = design_shaper(name, float(dyn.omega_n if omega_n is None else omega_n),  # robust, si: in a worker process
                           float(dyn.zeta if zeta is None else zeta), **opts)
    if not design.duration <= limits.max_shaper_delay_s * (1.0 + 1e-9):  # the band's edge designs fit
        raise CommandError(
            f"shaper {name!r} at omega_n_rad_s = {design.omega_n!r}, zeta = {design.zeta!r} lasts "
            f"{design.duration * 1e3:.4g} ms, more than compensation.max_shaper_delay_ms = "
            f"{limits.max_shaper_delay_s * 1e3:.4g} ms")
    return ShaperStage(design, fs, history)


class ModelFolder:
    """Where ``reload_model`` may read: inside ``commands.model_dir``, or the model the daemon started with.

    Parameters
    ----------
    config : DaemonConfig
        ``model`` and ``commands.model_dir`` are read.
    model_path : str, optional
        Where the model in use came from (its folder is the default model folder).
    """

    def __init__(self, config: DaemonConfig, model_path: str | None) -> None:
        home = config.model if config.model is not None else model_path
        self.home = Path(home).resolve() if home is not None else None
        folder = config.commands.model_dir if config.commands.model_dir is not None else (
            self.home.parent if self.home is not None else None)
        self.dir = Path(folder).resolve() if folder is not None else None

    def file_for(self, text: str) -> Path:
        """The file ``reload_model`` may read for ``text``: inside the folder once every symlink
        is resolved (a relative path is taken from there), or the configured model.

        Raises
        ------
        CommandError
            Naming the field and the bound; nothing says whether a file exists.
        """
        if self.dir is None:
            raise CommandError("path: no model folder is configured (commands.model_dir, or model); "
                               "reload_model reads no file")
        given = Path(text)
        try:
            path = (given if given.is_absolute() else self.dir / given).resolve()
        except (OSError, RuntimeError):  # a symlink loop
            raise CommandError(f"cannot read model file {text}") from None
        if path == self.home or path.is_relative_to(self.dir):
            return path
        raise CommandError(f"path = {text!r} is outside commands.model_dir = {str(self.dir)!r} "
                           "(symlinks resolved); reload_model reads model files from there only")
