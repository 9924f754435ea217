"""The ophyd-async devices: :class:`PiezoRig` and its movable :class:`PiezoPosition`.

``position_um`` follows ophyd-async's sim motor (:class:`ophyd_async.sim.SimMotor`): a
:class:`~ophyd_async.core.StandardMovable` whose :class:`~ophyd_async.core.MovableLogic`
sends the daemon's ``step`` and completes when :class:`~piezo_hil.bluesky.settle.SettleWatcher`
says the telemetry has settled. The reference steps at once and the daemon's input shaper
shapes it, so there is no trajectory to stop: :meth:`PiezoPosition.stop` ends the wait and
holds the reference where it is (a ``step`` to the current reference, which also ends a sine
or trajectory another client started), and never disarms.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np
from ophyd_async.core import (
    AsyncStatus,
    DeviceConnector,
    MovableLogic,
    StandardMovable,
    StandardReadable,
    StandardReadableFormat,
    TimeoutCalculator,
    soft_signal_r_and_setter,
    soft_signal_rw,
)

from piezo_hil.bluesky.link import RigLink, log
from piezo_hil.bluesky.settle import SettleCriterion, SettleWatcher
from piezo_hil.errors import CommandError
from piezo_hil.service.client import DEFAULT_ENDPOINT

__all__ = ["PiezoRig", "PiezoPosition"]

Format = StandardReadableFormat


def _block_mean(block: dict[str, Any] | None, signal: str) -> float:
    if block is None:
        return math.nan
    x = np.asarray(block[signal], dtype=np.float64)
    finite = x[np.isfinite(x)]
    return float(finite.mean()) if finite.size else math.nan


class _LinkConnector(DeviceConnector):
    """Connects the children (soft signals) once the link's Zenoh session is open."""

    def __init__(self, link: RigLink) -> None:
        self._link = link

    async def connect_real(self, device, timeout: float, force_reconnect: bool) -> None:
        await self._link.open(timeout)
        await super().connect_real(device, timeout, force_reconnect)


@dataclass
class _StepLogic(MovableLogic[float]):
    """How :class:`PiezoPosition` moves: a ``step``, then the settle judgement."""

    position: PiezoPosition | None = None

    async def calculate_timeout(self, old_position: float, new_position: float) -> float | None:
        return self.position.criterion.timeout_s

    async def move(self, new_position: float, timeout: TimeoutCalculator) -> None:
        await self.position.step(float(new_position), timeout)

    async def stop(self) -> None:
        await self.position.hold()


class PiezoPosition(StandardReadable, StandardMovable[float]):
    """The rig's deflection as a movable: ``set(target_um)`` steps and completes once settled.

    Read as ``<rig>-position_um``: the mean measured deflection of the newest telemetry block
    (um). ``setpoint`` holds the last accepted target. Its configuration carries the settle
    criterion (``settle_accuracy``, ``settle_min_band_um``, ``settle_noise_um``, ``settle_window_s``,
    ``settle_timeout_s``, settable) and the rig's ``shaper`` and ``run_path``, so every plan
    that moves it records them.

    Created by :class:`PiezoRig` (``rig.position_um``), not on its own.
    """

    def __init__(self, link: RigLink, criterion: SettleCriterion, shared_config: list, name: str = "") -> None:
        self._link = link
        self.criterion = criterion
        self.last_move: SettleWatcher | None = None
        """The judgement of the last move (its ``metrics``, ``band_um``, ``settled_sample``)."""
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):  # read fresh, never a cached value
            self.readback, _ = soft_signal_r_and_setter(float, math.nan, units="um", precision=4, poll_period=0.1,
                                                        getter=lambda: _block_mean(link.latest(), "deflection_um"))
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.settle_accuracy = soft_signal_rw(float, criterion.accuracy, setter=self._criterion_setter("accuracy"))
            self.settle_min_band_um = soft_signal_rw(float, criterion.min_band_um, units="um",
                                                     setter=self._criterion_setter("min_band_um"))
            self.settle_noise_um = soft_signal_rw(float, criterion.noise_um, units="um",
                                                  setter=self._criterion_setter("noise_um"))
            self.settle_window_s = soft_signal_rw(float, criterion.window_s, units="s",
                                                  setter=self._criterion_setter("window_s"))
            self.settle_timeout_s = soft_signal_rw(float, criterion.timeout_s, units="s",
                                                   setter=self._criterion_setter("timeout_s"))
        self.setpoint = soft_signal_rw(float, math.nan, units="um", precision=4)
        self.add_readables(shared_config, Format.CONFIG_SIGNAL)
        super().__init__(name=name)

    @cached_property
    def movable_logic(self) -> _StepLogic:
        return _StepLogic(setpoint=self.setpoint, readback=self.readback, position=self)

    def _criterion_setter(self, field: str) -> Callable[[float], None]:
        def put(value: float) -> None:
            self.criterion = replace(self.criterion, **{field: float(value)})  # ConfigError: nothing changed

        return put

    # ------------------------------------------------------------------ the move

    def _reference_before(self, sample: int) -> float:
        """The reference (um) at ``sample`` from the kept telemetry, else the newest one known."""
        self._link.drain()
        for block in reversed(self._link.recent):
            i = sample - int(block["first_sample"])
            if 0 <= i < len(block["flags"]):
                return float(block["reference_um"][i])
        if self._link.recent:
            return float(self._link.recent[-1]["reference_um"][-1])
        return float((self._link.status.get("reference") or {}).get("value_um") or 0.0)

    async def step(self, target_um: float, timeout: TimeoutCalculator | None = None) -> None:
        """Send ``step`` to ``target_um`` and wait until the deflection has settled there.

        Raises
        ------
        CommandError
            The daemon refused the step (its message), the rig left the armed state during the
            move, or it did not settle within the timeout (where it stands, the band, the window).
        """
        link = self._link
        reply = await link.require({"type": "step", "target_um": target_um})
        await self.setpoint.set(target_um)
        k0 = int(reply["sample"])
        fs = float(link.status.get("sample_rate_hz") or link.recent[-1]["sample_rate_hz"])
        watcher = SettleWatcher(k0, target_um, self._reference_before(k0 - 1), fs, self.criterion)
        done = asyncio.get_running_loop().create_future()

        def on_block(block: dict[str, Any]) -> None:
            watcher.add(block)
            if done.done():
                return
            if watcher.failure is not None:
                fault = (link.status.get("fault") or link.status.get("last_fault") or {}).get("cause")
                done.set_exception(CommandError(f"piezo/{link.rig}: the step to {target_um:g} um failed: "
                                                f"{watcher.failure}" + (f" (fault: {fault})" if fault else "")))
            elif watcher.settled():
                done.set_result(watcher.metrics)

        link.drain()
        for block in list(link.recent):  # samples of the step that arrived before its reply
            on_block(block)
        link.block_listeners.append(on_block)
        link.drain()  # what came meanwhile
        self.last_move = watcher
        limit = timeout() if timeout is not None else self.criterion.timeout_s
        total = getattr(timeout, "timeout", limit)  # the move's whole timeout (MoveTimeout), for the message
        try:
            await asyncio.wait_for(done, limit)
        except TimeoutError:
            raise CommandError(f"piezo/{link.rig}: the step to {target_um:g} um did not settle within "
                               f"{total:g} s: {watcher.describe()}") from None
        finally:
            link.block_listeners.remove(on_block)

    async def hold(self) -> None:
        """Hold the reference where it is now (a ``step`` to it); a refusal (e.g. disarmed) is only logged."""
        link = self._link
        latest = link.latest()
        if latest is None or link.status.get("state") != "armed":
            return
        here = float(latest["reference_um"][-1])
        reply = await link.command({"type": "step", "target_um": here})
        if not reply.get("ok"):
            log.warning("piezo/%s: stop could not hold the reference at %g um: %s", link.rig, here, reply.get("error"))


class PiezoRig(StandardReadable):
    """A piezo-hil rig as an ophyd-async device, for Bluesky plans.

    Parameters
    ----------
    rig : str
        The daemon's rig name (``piezo-hil serve --rig``).
    connect : str or sequence of str
        Zenoh endpoint(s) of the daemon or the lab's router (default ``tcp/127.0.0.1:7447``).
    user, password_file : optional
        Credentials, as ``piezo-hil send --user --password-file`` (default
        ``$PIEZO_HIL_USER``, ``$PIEZO_HIL_PASSWORD_FILE``).
    run_label : str or callable, optional
        Label of the run file a plan's staging opens (a callable is called at each stage,
        e.g. ``lambda: f"scan{RE.md.get('scan_id', 0) + 1}"`` for the scan id Bluesky is about
        to give the plan). None: staging leaves the run files alone.
    settle : SettleCriterion, optional
        When a move has settled (default: for 10 ms, the mean within 0.1 % of the target plus
        0.015 um, every sample within that plus the sensor's 0.03 um noise; within 2 s).
    command_timeout_s : float
        Seconds to wait for a command's reply.
    name : str
        The device's name (``init_devices`` sets it from the variable).

    Attributes
    ----------
    position_um : PiezoPosition
        Movable: ``bps.mv(rig.position_um, 5)`` steps to 5 um and returns once settled.
    deflection_um, voltage_v : SignalR[float]
        The mean measured deflection (um) and output voltage (V) of the newest telemetry block.
    shaper : SignalRW[str]
        Configuration: the active input shaper; setting it sends the daemon's ``shaper``
        command (``none``, ``zv``, ``zvd``, ``zvdd``, ``mzv``, ``ei``, ...).
    run_path : SignalR[str]
        Configuration: the run file the daemon records into ("" when disarmed).

    Notes
    -----
    Staging (``bp.scan`` stages its detectors' and motors' root device, the rig) sends ``run_start`` with
    ``run_label``, so the plan's samples land in a run file of their own, whose path is in
    ``run_path`` and so in every descriptor's configuration; unstaging sends ``run_stop``
    (recording goes on, no gap, in a new unlabelled file). Staging needs the rig armed (the
    daemon refuses ``run_start`` otherwise, and the plan fails with its message): the device
    never arms or disarms a rig.
    """

    def __init__(self, rig: str = "sim", connect=DEFAULT_ENDPOINT, *, user: str | None = None,
                 password_file=None, run_label: str | Callable[[], str] | None = "bluesky",
                 settle: SettleCriterion | None = None, command_timeout_s: float = 5.0, name: str = "") -> None:
        self._link = RigLink(rig, connect, user=user, password_file=password_file,
                             command_timeout_s=command_timeout_s)
        self._run_label = run_label
        link = self._link
        # read fresh from the newest telemetry block (uncached: never a value from before a move)
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            self.deflection_um, _ = soft_signal_r_and_setter(float, math.nan, units="um", precision=4,
                                                             getter=lambda: _block_mean(link.latest(), "deflection_um"))
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            self.voltage_v, _ = soft_signal_r_and_setter(float, math.nan, units="V", precision=4,
                                                         getter=lambda: _block_mean(link.latest(), "voltage_v"))
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.shaper = soft_signal_rw(str, "", getter=self._shaper_name, setter=self._send_shaper, poll_period=0.2)
            self.run_path, _ = soft_signal_r_and_setter(str, "", getter=self._current_run, poll_period=0.2)
        self.position_um = PiezoPosition(self._link, settle or SettleCriterion(), [self.shaper, self.run_path])
        super().__init__(name=name, connector=_LinkConnector(self._link))

    @property
    def rig(self) -> str:
        """The daemon's rig name."""
        return self._link.rig

    @property
    def link(self) -> RigLink:
        """The Zenoh link (its ``client`` sends any other command, e.g. ``arm``)."""
        return self._link

    def close(self) -> None:
        """Close the Zenoh session (the device cannot be used afterwards)."""
        self._link.close()

    # ------------------------------------------------------------------ configuration

    def _shaper_name(self) -> str:
        return str((self._link.status.get("shaper") or {}).get("name", ""))

    async def _send_shaper(self, name: str) -> None:
        reply = await self._link.require({"type": "shaper", "name": name})
        self._link.status = {**self._link.status, "shaper": reply["shaper"]}

    def _current_run(self) -> str:
        return str((self._link.status.get("run") or {}).get("path") or "")

    # ------------------------------------------------------------------ runs

    async def _hold_run(self) -> None:
        if self._run_label is not None:
            label = self._run_label() if callable(self._run_label) else self._run_label
            await self._link.hold_run(label)

    async def _release_run(self) -> None:
        if self._run_label is not None:
            await self._link.release_run()

    @AsyncStatus.wrap
    async def stage(self) -> None:
        """Start caching the readings; cut to a run file labelled ``run_label``."""
        await super().stage()
        await self._hold_run()

    @AsyncStatus.wrap
    async def unstage(self) -> None:
        """Close the plan's run file (``run_stop``); stop caching."""
        await super().unstage()
        await self._release_run()
