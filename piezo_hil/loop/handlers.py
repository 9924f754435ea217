"""The table from command type to its handlers: a new command is added here, in one place.

Each command type has a ``prepare`` (heavy, state-independent work on the submitting
thread: programs, shaper designs, model files, run files; its result travels with the
command) and an ``apply`` (on the loop thread at a block boundary: no design, no
allocation, no file system). ``apply`` returns the reply's fields beyond ``ok`` and
``sample``, or raises :class:`~piezo_hil.errors.CommandError` (nothing changed).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

from piezo_hil.edges.commands import (
    Arm,
    Disarm,
    HysteresisCompensation,
    ReloadModel,
    Replay,
    RunStart,
    RunStop,
    ShaperCommand,
    Sine,
    Status,
    Step,
    Trajectory,
    error_reply,
)
from piezo_hil.errors import CommandError, PiezoHilError, RecordingError
from piezo_hil.edges.learnedfile import replay_input
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.edges.modelfile import load_model
from piezo_hil.stages.reference import hold_program
from piezo_hil.stages.reference import sine_program
from piezo_hil.stages.reference import trajectory_program
from piezo_hil.numerics.preview import LinearChain
from piezo_hil.stages import ShaperStage
from piezo_hil.stages.chain import start_transfer
from piezo_hil.stages.pi import carry_play_state
from piezo_hil.loop import faults, ramp
from piezo_hil.loop.models import Chains, build_chains
from piezo_hil.loop.inbox import PendingCommand, cancelled_reply
from piezo_hil.loop.runs import PreparedRun
from piezo_hil.loop.stats import driver_health, model_info, shaper_info

if TYPE_CHECKING:
    from piezo_hil.loop.core import ControlLoop

__all__ = ["Handler", "HANDLERS", "prepare", "apply", "submit_nowait", "wait_until", "apply_waiting", "drain"]


class Handler(NamedTuple):
    """How one command type is prepared (``None``: nothing to prepare) and applied."""

    prepare: Callable[[ControlLoop, Any], Any] | None
    apply: Callable[[ControlLoop, Any, Any, int], dict[str, Any]]


class PreparedModel:
    """A model file read and checked for ``reload_model``, with the shaper designed and the chains built for it."""

    __slots__ = ("model", "path", "stage", "shaper_key", "chains")

    def __init__(self, model: CompensationModel, path: str, stage: ShaperStage, shaper_key: tuple,
                 chains: Chains) -> None:
        self.model, self.path, self.stage, self.shaper_key, self.chains = model, path, stage, shaper_key, chains


def _refuse_unless_armed(loop: ControlLoop) -> None:
    if not loop._armed:
        if loop.state == "fault":
            raise CommandError(f"refused in state 'fault' ({loop._fault['cause'] if loop._fault else ''}); "
                               "send arm once the cause is gone")
        raise CommandError(f"refused in state '{loop.state}': send arm first")


def _refuse_reload_unless_at_rest(loop: ControlLoop) -> None:
    if loop._armed or loop._ramping:
        raise CommandError(f"refused in state '{loop.state}'" + (" while ramping" if loop._ramping else "")
                           + ": disarm first")


# ---------------------------------------------------------------------------- status, references


def _apply_status(loop: ControlLoop, cmd: Status, prepared: None, k: int) -> dict[str, Any]:
    return loop.status()


def _prepare_step(loop: ControlLoop, cmd: Step):
    return hold_program(cmd.target_um)


def _preview(loop: ControlLoop, on: bool) -> tuple[LinearChain | None, ShaperStage | None, tuple]:
    """The linear chain a previewed program inverts: the active shaper's taps, the model's lag and mode."""
    if not on:
        return None, None, {}
    stage, model = loop._comp.shaper_stage, loop._comp.model
    chain = LinearChain(model.dynamics.omega_n, model.dynamics.zeta, model.amplifier_lag_s or 0.0, loop._fs,
                        stage.delays, stage.weights)
    return chain, stage, {"range_um": loop._comp.refgen.range_um}


def _prepare_sine(loop: ControlLoop, cmd: Sine):
    chain, stage, bounds = _preview(loop, cmd.preview)
    return sine_program(cmd.amplitude_um, cmd.frequency_hz, cmd.offset_um, cmd.cycles, loop._fs,
                        preview=chain, **bounds), stage


def _prepare_trajectory(loop: ControlLoop, cmd: Trajectory):
    chain, stage, bounds = _preview(loop, cmd.preview)
    return trajectory_program(cmd.points_um, cmd.dt, loop._fs, preview=chain, **bounds), stage


def _apply_reference(loop: ControlLoop, cmd: Any, prepared, k: int) -> dict[str, Any]:
    _refuse_unless_armed(loop)
    program, stage = prepared if isinstance(prepared, tuple) else (prepared, None)
    if stage is not None and stage is not loop._comp.shaper_stage:  # previewed for another shaper
        raise CommandError("refused: the shaper changed while the preview was computed; send it again")
    loop._comp.refgen.start(program, k)
    return {"reference": program.description, "end_sample": k + program.n_samples}


def _prepare_replay(loop: ControlLoop, cmd: Replay):
    """The learned input read, checked against the model, rate, shaper and chain, as a trajectory without preview."""
    comp, cc = loop._comp, loop.config.commands
    stage, chain, hyst = comp.shaper_stage, comp.chain, comp.hyst
    learned = replay_input(comp.model_path, cmd.name, comp.model, max_samples=cc.max_trajectory_samples,
                           max_model_bytes=cc.max_model_bytes, sample_rate_hz=loop._fs,
                           shaper=shaper_info(stage.shaper, stage),
                           chain={"name": chain, "stages": list(comp.compensator(chain, hyst).stages)},
                           hysteresis_compensation=hyst, range_um=comp.refgen.range_um)
    program = trajectory_program(learned.input_um, 1.0 / loop._fs, loop._fs)
    program.description["replay"] = {"name": cmd.name, "model_sha256": learned.meta.model_sha256}
    return program, stage, (chain, hyst)


def _apply_replay(loop: ControlLoop, cmd: Replay, prepared, k: int) -> dict[str, Any]:
    program, stage, chain = prepared
    if chain != (loop._comp.chain, loop._comp.hyst):
        raise CommandError("refused: the compensation chain changed while the learned input was read; send it again")
    return _apply_reference(loop, cmd, (program, stage), k)


# ---------------------------------------------------------------------------- arm, disarm, runs


def _prepare_run(loop: ControlLoop, cmd: Arm | RunStart | RunStop):
    if loop._armed == isinstance(cmd, Arm):
        return None  # nothing to open (if the state changes first, the loop opens the file itself)
    label = cmd.label if isinstance(cmd, (Arm, RunStart)) else loop._runs.session_label
    return loop._runs.prepare(label, loop._comp.model)


def _apply_arm(loop: ControlLoop, cmd: Arm, prepared: PreparedRun | None, k: int) -> dict[str, Any]:
    label = cmd.label
    if loop._armed:
        return {"state": "armed", "run": loop._runs.path, "note": "already armed"}
    if loop._external is not None:
        raise CommandError(f"refused: {loop._external[1]}")
    if loop._io_error is not None:
        raise CommandError(f"refused: the driver failed on the last block ({loop._io_error})")
    if loop._ramping:
        raise CommandError(f"refused: the output is still ramping to 0 V (until sample "
                           f"{loop._ramp_start + loop._ramp_n}); send arm again once it is at 0 V")
    health = loop._driver_health
    try:
        loop._driver_health = health = driver_health(loop.driver)
    except Exception as err:
        raise CommandError(f"refused: driver health() raised {type(err).__name__}: {err}") from None
    if not health["ok"]:
        raise CommandError(f"refused: driver not healthy ({health['message']})")
    refusal = loop._sensor.arm_refusal()
    if refusal is not None:
        raise CommandError(refusal)
    # bumpless: start the reference where the model says the actuator rests, the
    # compensator from the matching state, so the first voltage is the current one
    comp = loop._comp
    lo, hi = comp.refgen.range_um
    start = min(max(comp.tracker.output(), lo), hi) if comp.hyst else min(max(0.0, lo), hi)
    path = ramp.open_run(loop, label, k, prepared)  # RecordingError: refused, nothing changed
    loop._runs.session_label = label
    # the compensator's input that gives the voltage sent last fades to the reference (0 if equal)
    offset = comp.take_over(comp.compensator()) - start
    start_transfer(comp.scratch, offset, comp.transfer_n if offset != 0.0 else 0)
    loop._comp.refgen.start(hold_program(start), k)
    loop._comp.shaper_stage.reset(start)
    loop._sensor.restart()
    previous = loop._fault
    loop._fault = None
    loop.state = "armed"
    loop._armed = True
    loop._publish_now = True
    loop._event(k, "arm", label=label, reference_um=start, cleared_fault=previous)
    return {"state": "armed", "run": path, "reference_um": start}


def _apply_disarm(loop: ControlLoop, cmd: Disarm, prepared: None, k: int) -> dict[str, Any]:
    was = loop.state
    loop._publish_now = loop._publish_now or was != "disarmed"  # a disarm flood publishes no status flood
    if loop._armed:
        loop.state = "disarmed"
        ramp.start_ramp(loop, k)
    elif loop.state == "fault":
        loop.state = "disarmed"
        loop._fault = None
    loop._event(k, "disarm", previous_state=was)
    reply: dict[str, Any] = {"state": "disarmed", "previous_state": was}
    if loop._ramping:
        reply["ramp_end_sample"] = loop._ramp_start + loop._ramp_n
    if loop._runs.current:
        reply["run"] = loop._runs.current["path"]
    return reply


def _apply_run_cut(loop: ControlLoop, cmd: RunStart | RunStop, prepared, k: int) -> dict[str, Any]:
    _refuse_unless_armed(loop)
    if loop._ramping:
        raise CommandError("refused while the output ramps to 0 V")
    label = cmd.label if isinstance(cmd, RunStart) else loop._runs.session_label
    closed = loop._runs.path
    ramp.close_run(loop, cmd.type)
    try:
        path = ramp.open_run(loop, label, k, prepared)
    except RecordingError as err:
        ramp.fault_now(loop, k, "recording", f"cannot open the next run: {err}", k)
        raise CommandError(f"cannot open the next run ({err}); the output ramps to 0 V") from None
    return {"run": path, "closed": closed, "label": label}


# ---------------------------------------------------------------------------- compensation


def _prepare_shaper(loop: ControlLoop, cmd: ShaperCommand) -> ShaperStage:
    # designed here (robust and si by optimisation, memoised): the loop thread only swaps it in
    return loop._comp.stage_for(cmd.name, cmd.omega_n_rad_s, cmd.zeta, cmd.options)


def _apply_shaper(loop: ControlLoop, cmd: ShaperCommand, stage: ShaperStage, k: int) -> dict[str, Any]:
    # built off the loop thread: no design, no allocation here
    if loop._armed:
        stage.take_history(loop._comp.shaper_stage)  # bumpless: an in-place copy of the ring
    else:
        stage.reset(loop._comp.hold_ref)
    loop._comp.shaper_stage = stage
    loop._comp.shaper_override = (cmd.omega_n_rad_s, cmd.zeta, cmd.options)
    if loop._armed:  # bumpless: the compensator's input goes on from its last value
        loop._comp.bumpless(float(loop._cur[1][-1]))
    info = shaper_info(stage.shaper, stage)
    loop._event(k, "shaper", shaper=info)
    return {"shaper": info}


def _apply_hysteresis(loop: ControlLoop, cmd: HysteresisCompensation, prepared: None, k: int) -> dict[str, Any]:
    comp = loop._comp
    transfer: dict[str, Any] = {}
    chain = comp.chain if cmd.chain is None else cmd.chain
    if loop._armed and (cmd.enabled, chain) != (comp.hyst, comp.chain):
        # bumpless: the new compensator (built with the model) is matched to the tracker, its
        # input starts where it gives the voltage on the actuator now, then fades to the
        # shaped reference (piezo_hil.stages.chain)
        transfer = comp.bumpless(comp.take_over(comp.compensator(chain, cmd.enabled)))
    comp.hyst, comp.chain = cmd.enabled, chain
    stages = list(comp.compensator().stages)
    loop._event(k, "hysteresis_compensation", enabled=cmd.enabled, chain=chain, stages=stages, **transfer)
    return {"enabled": cmd.enabled, "chain": chain, "stages": stages, **transfer}


def _prepare_reload(loop: ControlLoop, cmd: ReloadModel) -> PreparedModel:
    _refuse_reload_unless_at_rest(loop)  # before touching the file; checked again when applied
    path = loop._model_folder.file_for(cmd.path)
    model = load_model(path, max_bytes=loop.config.commands.max_model_bytes,
                       bound="commands.max_model_bytes", quiet=True, shown=cmd.path)
    name, override = loop._comp.shaper_stage.shaper.name, loop._comp.shaper_override
    stage = loop._comp.stage_for(name, *override, model=model)
    return PreparedModel(model, str(path), stage, (name, override), build_chains(model, loop._fs))


def _apply_reload(loop: ControlLoop, cmd: ReloadModel, prepared: PreparedModel, k: int) -> dict[str, Any]:
    _refuse_reload_unless_at_rest(loop)  # the state may have changed since it was prepared
    if prepared.shaper_key != (loop._comp.shaper_stage.shaper.name, loop._comp.shaper_override):
        raise CommandError("refused: the shaper changed while the model file was read; send reload_model again")
    # what can fail comes first, so a refused reload changes nothing
    model = prepared.model
    state = carry_play_state(loop._comp.model.pi.thresholds, loop._comp.tracker.state, model.pi.thresholds)
    loop._install_model(model, prepared.path, state, prepared.chains)
    loop._comp.shaper_stage = prepared.stage
    loop._comp.shaper_stage.reset(loop._comp.hold_ref)
    loop._event(k, "reload_model", path=prepared.path)
    return {"model": model_info(loop._comp.model, loop._comp.model_path)}


HANDLERS: dict[type, Handler] = {
    Status: Handler(None, _apply_status),
    Step: Handler(_prepare_step, _apply_reference),
    Sine: Handler(_prepare_sine, _apply_reference),
    Trajectory: Handler(_prepare_trajectory, _apply_reference),
    Arm: Handler(_prepare_run, _apply_arm),
    Disarm: Handler(None, _apply_disarm),
    ShaperCommand: Handler(_prepare_shaper, _apply_shaper),
    HysteresisCompensation: Handler(None, _apply_hysteresis),
    RunStart: Handler(_prepare_run, _apply_run_cut),
    RunStop: Handler(_prepare_run, _apply_run_cut),
    ReloadModel: Handler(_prepare_reload, _apply_reload),
    Replay: Handler(_prepare_replay, _apply_replay),
}
"""Every command type the loop applies, with its handlers."""


def _handler(command: Any) -> Handler | None:
    for cls in type(command).__mro__:
        handler = HANDLERS.get(cls)
        if handler is not None:
            return handler
    return None


def prepare(loop: ControlLoop, command: Any) -> Any:
    """Heavy, state-independent work for ``command``, on the caller's thread (None: nothing to carry)."""
    handler = _handler(command)
    if handler is None or handler.prepare is None:
        return None
    return handler.prepare(loop, command)


def apply(loop: ControlLoop, command: Any, prepared: Any, k: int) -> dict[str, Any]:
    """Apply ``command`` at sample ``k`` on the loop thread; returns the reply.

    Raises
    ------
    CommandError
        If the command is refused (nothing changed), or its type has no handler.
    """
    handler = _handler(command)
    if handler is None:
        raise CommandError(f"unsupported command type {command.type!r}")
    return {"ok": True, "sample": k, **handler.apply(loop, command, prepared, k)}


# ---------------------------------------------------------------------------- taking commands in (any thread)


def submit_nowait(loop: ControlLoop, command: Any, on_done, ticket: int) -> PendingCommand:
    """Prepare ``command`` on the caller's thread and queue it (see :meth:`ControlLoop.submit_nowait`)."""
    if isinstance(command, Disarm):
        return _submit_disarm(loop, command, on_done, ticket)
    try:
        prepared = loop._prepare(command)
    except Exception as err:  # a bad command never reaches the loop
        reply = error_reply(f"{command.type}: {err}")
        loop.record_refused(command.to_dict(), reply)
        pending = PendingCommand(command, reply=reply, on_done=on_done)
        pending._notify()
        return pending
    pending = PendingCommand(command, prepared, on_done=on_done, ticket=ticket)
    if not loop._inbox.put(pending):  # shed, or cancelled by a disarm that arrived meanwhile
        loop._runs.discard(pending.prepared)
        pending._notify()
    return pending


def _submit_disarm(loop: ControlLoop, command: Disarm, on_done, ticket: int) -> PendingCommand:
    pending = PendingCommand(command, on_done=on_done, ticket=ticket)
    if not loop._inbox.put_disarm(pending):  # run() ramped the output to 0 V before it returned
        loop._inbox.counters["applied"] += 1
        pending.reply = {"ok": True, "sample": loop._sample, "state": "disarmed", "previous_state": loop.state,
                         "note": "the loop has stopped; the output ramped to 0 V"}
        pending._event.set()
        pending._notify()
    return pending


def wait_until(loop: ControlLoop, t: float, k: int) -> None:
    """Sleep until monotonic time ``t``; a command arriving meanwhile is applied at once.

    The next block (sample ``k``) is not computed yet, so applying a command now has
    the same effect as at the block boundary, and the reply leaves up to a block earlier.
    """
    inbox = loop._inbox
    wake = inbox.wake
    while True:
        wait = t - time.monotonic()
        if wait <= 0.0 or not wake.wait(wait):
            return
        wake.clear()
        if (inbox.disarm_pending or inbox.queue) and not loop._stop_requested:
            loop.waiting = True
            try:
                apply_waiting(loop, k)
            except Exception as err:
                faults.internal_error(loop, err)
            finally:
                loop.waiting = False


# ---------------------------------------------------------------------------- dispatch (loop thread)

_STATUS_RECORD_KEYS = ("ok", "sample", "state")


def drain(loop: ControlLoop, why: str) -> None:
    """At the end: apply the disarms left (never shed), shed everything else with ``why``."""
    disarms, items = loop._inbox.drain()
    for item in disarms:  # never shed: the output is at 0 V (or the driver cannot output)
        _apply_one(loop, item, loop._sample)
    for item in items:
        if item.reply is None and item._claim():
            item._finish(error_reply(f"shed: {why}", shed="stopping"))
        loop._runs.discard(item.prepared)


def _apply_disarms(loop: ControlLoop, k: int) -> None:
    """Apply the disarms that arrived, before anything queued; cancel what arrived before them."""
    for item in loop._inbox.take_disarms():  # recorded in arrival order
        if isinstance(item.command, Disarm):
            _apply_one(loop, item, k)
            continue
        if item._claim():
            loop._inbox.counters["cancelled"] += 1
            item._finish(cancelled_reply(sample=k))
            loop._safe_sink(loop.sink.on_command, {"command": item.command.to_dict(), "reply": item.reply, "sample": k})
        else:
            loop._inbox.counters["timeouts"] += 1
        loop._runs.discard(item.prepared)


def apply_waiting(loop: ControlLoop, k: int) -> None:
    """At a block boundary (sample ``k``): the disarms first, then up to ``commands.max_per_block`` queued."""
    if loop._batch.blocks:  # a command's sample starts a telemetry block; a run cut is exact
        loop._flush()
    inbox = loop._inbox
    if inbox.disarm_pending:
        _apply_disarms(loop, k)
    while (item := inbox.take()) is not None:
        if item._cancelled:  # the caller gave up waiting
            inbox.counters["timeouts"] += 1
            loop._runs.discard(item.prepared)
            continue
        if item.reply is not None:  # refused before reaching us: only recorded
            loop._safe_sink(loop.sink.on_command, {"command": item.command, "reply": item.reply, "sample": k})
            continue
        _apply_one(loop, item, k)


def _apply_one(loop: ControlLoop, item: PendingCommand, k: int) -> None:
    try:
        _apply_claimed(loop, item, k)
    finally:
        loop._runs.discard(item.prepared)


def _apply_claimed(loop: ControlLoop, item: PendingCommand, k: int) -> None:
    if not item._claim():
        loop._inbox.counters["timeouts"] += 1
        return
    cmd = item.command
    try:
        reply = apply(loop, cmd, item.prepared, k)
    except (PiezoHilError, ValueError) as err:
        reply = error_reply(f"{cmd.type}: {err}", sample=k)
    except Exception as err:
        loop._count.internal_errors += 1
        reply = error_reply(f"{cmd.type}: internal error {type(err).__name__}: {err}", sample=k)
    if reply.get("ok"):
        loop._inbox.counters["applied"] += 1
    else:
        loop._inbox.counters["refused"] += 1
    item._finish(reply)
    recorded = reply if not isinstance(cmd, Status) else {key: reply.get(key) for key in _STATUS_RECORD_KEYS}
    loop._safe_sink(loop.sink.on_command, {"command": cmd.to_dict(), "reply": recorded, "sample": k})
