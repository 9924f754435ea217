"""Cut a recorded run into segments from its recorded commands.

A *segment* is one motion command (``step``, ``sine`` or ``trajectory``) from the
sample where it took effect (its reply's ``sample``) to the sample where the next
motion command, a ``disarm`` or a fault took effect, or the end of the run. Only
commands with an ``ok`` reply count: a refused command changed nothing. The active
shaper and hysteresis compensation of each segment follow the ``shaper`` and
``hysteresis_compensation`` commands, starting from the run's configuration.

This module only reads the command dicts (as :meth:`piezo_hil.runfile.RunFile.commands`
returns them); it reads no samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from piezo_hil.errors import ModelError

__all__ = [
    "Segment",
    "find_segments",
    "effect_sample",
    "initial_settings",
    "MOTION_COMMANDS",
]

MOTION_COMMANDS = ("step", "sine", "trajectory")
"""Command types that start a segment."""

_STOPS = ("disarm",)


@dataclass(frozen=True)
class Segment:
    """One motion command and the samples it governs.

    Attributes
    ----------
    index : int
        Position among the run's segments (0, 1, ...).
    kind : str
        ``"step"``, ``"sine"`` or ``"trajectory"``.
    start_sample : int
        Loop sample where the command took effect.
    stop_sample : int
        First sample after the segment (exclusive): the next motion command, a
        disarm, a fault, or the end of the recorded samples.
    end_reason : str
        ``"next_command"``, ``"disarm"``, ``"fault"`` or ``"run_end"``.
    command : dict
        The command as recorded.
    shaper : str
        Input shaper active when the segment started.
    hysteresis_compensation : bool
        Whether the PI inverse was on when the segment started.
    program_samples : int or None
        Length of the sine or trajectory program (samples): after it the reference
        holds its last value. None for a step.
    changes : tuple of str
        Shaper / compensation changes that took effect inside the segment.
    """

    index: int
    kind: str
    start_sample: int
    stop_sample: int
    end_reason: str
    command: Mapping[str, Any]
    shaper: str
    hysteresis_compensation: bool
    program_samples: int | None = None
    changes: tuple[str, ...] = field(default=())

    @property
    def length(self) -> int:
        """Samples in the segment."""
        return self.stop_sample - self.start_sample

    @property
    def motion_stop_sample(self) -> int:
        """End of the commanded motion: the program's end for a sine/trajectory cut short or not."""
        if self.program_samples is None:
            return self.stop_sample
        return min(self.stop_sample, self.start_sample + self.program_samples)

    @property
    def target_um(self) -> float | None:
        """The step's target (um), None for other kinds."""
        return float(self.command["target_um"]) if self.kind == "step" else None

    @property
    def frequency_hz(self) -> float | None:
        """The sine's frequency (Hz), None for other kinds."""
        return float(self.command["frequency_hz"]) if self.kind == "sine" else None


def effect_sample(record: Mapping[str, Any]) -> int | None:
    """Sample at which a recorded command took effect, or None if it did not (refused).

    The reply's ``sample`` when the reply is ``ok``; the record's own ``sample`` (when
    it was handled) if the reply does not say.
    """
    reply = record.get("reply") or {}
    if not isinstance(reply, Mapping) or reply.get("ok") is not True:
        return None
    for value in (reply.get("sample"), record.get("sample")):
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return int(value)
    return None


def initial_settings(config: Mapping[str, Any] | None, events: Iterable[Mapping[str, Any]] = ()) -> tuple[str, bool]:
    """Shaper name and hysteresis compensation at the start of a run.

    From ``config["compensation"]`` (``shaper``, ``hysteresis_compensation``; the daemon's
    defaults ``"zvd"`` and True when absent), overridden by the first run event that
    carries the loop's state (``"event"`` in ``run_open``, ``run_start``, ``arm``, with
    ``shaper`` as a name or ``{"name": ...}`` and/or ``hysteresis_compensation``): a run
    cut by ``run_start`` inherits settings changed in the previous run.
    """
    comp = (config or {}).get("compensation") or {}
    shaper = comp.get("shaper", "zvd") if isinstance(comp, Mapping) else "zvd"
    hyst = comp.get("hysteresis_compensation", True) if isinstance(comp, Mapping) else True
    for ev in events:
        if ev.get("event") not in ("run_open", "run_start", "arm"):
            continue
        if "shaper" not in ev and "hysteresis_compensation" not in ev:
            continue
        sh = ev.get("shaper", shaper)
        shaper = sh.get("name", shaper) if isinstance(sh, Mapping) else sh
        hyst = ev.get("hysteresis_compensation", hyst)
        break
    return str(shaper), bool(hyst)


def _int(value: Any) -> int | None:
    return int(value) if isinstance(value, int) and not isinstance(value, bool) else None


def _program_samples(cmd: Mapping[str, Any], reply: Mapping[str, Any], at: int, sample_rate_hz: float) -> int | None:
    """Length of a sine or trajectory program: from the daemon's reply (``end_sample``, or
    ``reference.samples``) when it says, else computed as the reference generator does."""
    kind = cmd.get("type")
    if kind not in ("sine", "trajectory"):
        return None
    end = _int(reply.get("end_sample"))
    if end is not None and end >= at:
        return end - at
    ref = reply.get("reference")
    for value in ((ref.get("samples") if isinstance(ref, Mapping) else None), reply.get("samples")):
        if _int(value) is not None:
            return _int(value)
    if kind == "sine":
        return int(round(float(cmd["cycles"]) * sample_rate_hz / float(cmd["frequency_hz"])))
    points = cmd.get("points_um") or []
    dt = cmd.get("dt_s")
    if dt is None:
        dt = 1.0 / float(cmd["sample_rate_hz"])
    return int(math.floor((len(points) - 1) * float(dt) * sample_rate_hz + 1e-9)) + 1


def _check_motion(cmd: Mapping[str, Any], where: str) -> None:
    kind = cmd["type"]
    need = {"step": ("target_um",), "sine": ("amplitude_um", "frequency_hz", "cycles"),
            "trajectory": ("points_um",)}[kind]
    for key in need:
        if key not in cmd:
            raise ModelError(f"{where}: a {kind} command without {key!r}: {dict(cmd)}")
    if kind == "sine" and not float(cmd["frequency_hz"]) > 0:
        raise ModelError(f"{where}: sine frequency_hz = {cmd['frequency_hz']} must be > 0")
    if kind == "trajectory" and cmd.get("dt_s") is None and cmd.get("sample_rate_hz") is None:
        raise ModelError(f"{where}: a trajectory command without dt_s or sample_rate_hz")


def find_segments(
    commands: Iterable[Mapping[str, Any]],
    *,
    sample_rate_hz: float,
    end_sample: int,
    first_sample: int = 0,
    shaper: str = "zvd",
    hysteresis_compensation: bool = True,
    faults: Iterable[Mapping[str, Any]] = (),
) -> list[Segment]:
    """Segments of a run, in order of their start sample.

    Parameters
    ----------
    commands : iterable of dict
        Recorded commands: ``{"sample", "command": {...}, "reply": {...}}`` each.
    sample_rate_hz : float
        Loop rate (Hz), to size sine and trajectory programs.
    end_sample : int
        First sample after the recorded samples (``last_sample + 1``); segments are
        clipped to it. For a truncated file, the end of what could be read.
    first_sample : int
        First recorded sample; commands that took effect earlier are clipped to it.
    shaper, hysteresis_compensation : str, bool
        Settings at the start of the run (see :func:`initial_settings`).
    faults : iterable of dict
        Recorded faults; one with a ``sample`` ends the segment running then.

    Returns
    -------
    list of Segment
        Segments with at least one sample inside ``[first_sample, end_sample)``.

    Raises
    ------
    ModelError
        For a motion command missing a field it needs (a corrupt record).

    Examples
    --------
    >>> cmds = [{"sample": 0, "command": {"type": "step", "target_um": 5.0}, "reply": {"ok": True, "sample": 20}},
    ...         {"sample": 90, "command": {"type": "shaper", "name": "zv"}, "reply": {"ok": True, "sample": 100}},
    ...         {"sample": 95, "command": {"type": "step", "target_um": 9.0}, "reply": {"ok": False, "error": "x"}},
    ...         {"sample": 190, "command": {"type": "step", "target_um": 0.0}, "reply": {"ok": True, "sample": 200}}]
    >>> segs = find_segments(cmds, sample_rate_hz=1e4, end_sample=300, shaper="none")
    >>> [(s.start_sample, s.stop_sample, s.shaper) for s in segs]
    [(20, 200, 'none'), (200, 300, 'zv')]
    """
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ModelError(f"sample_rate_hz = {sample_rate_hz} must be finite and > 0")
    events: list[tuple[int, int, str, Mapping[str, Any], Mapping[str, Any]]] = []
    for order, rec in enumerate(commands):
        cmd = rec.get("command")
        if not isinstance(cmd, Mapping) or "type" not in cmd:
            continue
        at = effect_sample(rec)
        if at is None:
            continue
        events.append((at, order, str(cmd["type"]), cmd, rec.get("reply") or {}))
    for order, fault in enumerate(faults):
        at = fault.get("sample")
        if isinstance(at, (int, float)) and not isinstance(at, bool) and math.isfinite(at):
            events.append((int(at), len(events) + order, "fault", fault, {}))
    events.sort(key=lambda e: (e[0], e[1]))

    segments: list[Segment] = []
    current: dict[str, Any] | None = None
    state = {"shaper": shaper, "hysteresis_compensation": bool(hysteresis_compensation)}

    def close(at: int, reason: str) -> None:
        nonlocal current
        if current is None:
            return
        start = max(current["start"], first_sample)
        stop = min(at, end_sample)
        if stop > start:
            segments.append(
                Segment(len(segments), current["kind"], start, stop, reason, current["command"], current["shaper"],
                        current["hyst"], current["program"], tuple(current["changes"]))
            )
        current = None

    for at, _, kind, cmd, reply in events:
        if at >= end_sample:
            break
        if kind in MOTION_COMMANDS:
            _check_motion(cmd, f"command at sample {at}")
            close(at, "next_command")
            current = {"kind": kind, "start": at, "command": dict(cmd), "shaper": state["shaper"],
                       "hyst": state["hysteresis_compensation"], "changes": [],
                       "program": _program_samples(cmd, reply, at, sample_rate_hz)}
        elif kind in _STOPS or kind == "fault":
            close(at, "disarm" if kind in _STOPS else "fault")
        elif kind == "shaper":
            state["shaper"] = str(cmd.get("name"))
            if current is not None:
                current["changes"].append(f"shaper {state['shaper']} at sample {at}")
        elif kind == "hysteresis_compensation":
            state["hysteresis_compensation"] = bool(cmd.get("enabled"))
            if current is not None:
                current["changes"].append(f"hysteresis_compensation {state['hysteresis_compensation']} at sample {at}")
    close(end_sample, "run_end")
    return segments
