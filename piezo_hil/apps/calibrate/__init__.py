"""``piezo-hil calibrate``: identify both compensators from the rig itself, through a running daemon.

The paper's procedure, run by the daemon (any driver) and recorded like any other run:

1. *Identification run* (label ``calibrate-identify``). Hysteresis compensation off and
   no shaper, so the loop commands ``U = reference / gain_um_per_v`` of the loaded model:
   a reference of ``V * gain`` um is a voltage of ``V`` volts, whatever that model is
   (only its reference range bounds it). A demagnetisation (a decaying 20 Hz oscillation
   from the full amplitude to 0 V) puts the actuator in its virgin state, then the 40 V,
   1 Hz sine (2 cycles) for the PI model; another demagnetisation, then a 40 V step held
   120 ms for omega_n and zeta; optionally a sweep of small sines (``--sweep``), cut into a
   run of its own (``calibrate-sweep``) so its harmonic response is the sweep's alone.
2. That run is read back (:class:`~piezo_hil.runfile.RunFile`, its segments from the
   recorded commands: :func:`~piezo_hil.analysis.session.run_segments`) and the
   recorded voltage and deflection go to :func:`~piezo_hil.identify.identify_model`,
   the identification the demo runs offline. The inverse and the shaper are built to
   check that they exist.
3. *Verification run* (``calibrate-verify``) with the candidate loaded by ``reload_model``,
   hysteresis compensation on: a demagnetisation in um through the new inverse (its first
   full swing wipes the memory of the actuator and of the daemon's estimate of its state
   alike, so they agree whatever came before, and the decay leaves both at rest),
   a 15 um step with the 3-impulse shaper (ZVD), another demagnetisation, a compensated
   15 um, 1 Hz sine (2 cycles, no shaper). Both runs are analysed with
   :func:`~piezo_hil.analysis.session.analyze_run`: the figures are those
   ``piezo-hil analyze`` prints for the same files.
4. Pass (compensated hysteresis < 2 %, overshoot < 1 %, 2 % settling < 5 ms): the model
   file is written and the daemon reloads it from there. Fail: nothing is written, the
   previous model is reloaded, the reasons are printed, exit status 1.

Shaper and hysteresis compensation are put back as they were in both cases. Calibrate
refuses to take over an armed daemon, and shares a filesystem with it: it reads the
daemon's run files (``--runs DIR`` if the daemon's paths are not valid here) and hands it
the candidate model by path. It reads nothing but the daemon's replies and recordings.

Exit status: 0 model verified and written, 1 verification failed or an experiment could
not run (the reason is printed), 2 no daemon answered or a usage error.
"""

from __future__ import annotations

from piezo_hil.apps.calibrate.plan import Calibration, CalibrationPlan, Thresholds, default_model_path, demag_path
from piezo_hil.apps.calibrate.procedure import calibrate
from piezo_hil.apps.calibrate.report import write_calibration_report

__all__ = [
    "CalibrationPlan",
    "Thresholds",
    "Calibration",
    "calibrate",
    "demag_path",
    "default_model_path",
    "write_calibration_report",
]
