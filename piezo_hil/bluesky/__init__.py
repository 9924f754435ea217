"""Bluesky for piezo-hil: :class:`PiezoRig`, an ophyd-async device that drives a rig's daemon.

``bps.mv(rig.position_um, 5)`` steps the rig to 5 um and returns once the measured
deflection has settled; ``bp.scan([rig.deflection_um, rig.voltage_v], rig.position_um, 0, 10, 3)``
records the readings with the rig's shaper and run file in every descriptor. Needs the
``bluesky`` extra (``pip install 'piezo-hil[bluesky]'``); docs/bluesky.md has the details.

Modules: ``device`` (the devices), ``link`` (the Zenoh client seen from asyncio), ``settle``
(when a step has settled, from telemetry, with :func:`piezo_hil.analysis.step_metrics`).
"""

from piezo_hil.bluesky.device import PiezoPosition, PiezoRig
from piezo_hil.bluesky.settle import SettleCriterion, SettleWatcher

__all__ = ["PiezoRig", "PiezoPosition", "SettleCriterion", "SettleWatcher"]
