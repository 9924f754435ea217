"""``piezo-hil calibrate``: the command line of :mod:`piezo_hil.apps.calibrate`.

Exit status: 0 model verified and written, 1 verification failed or an experiment could
not run (the reason is printed), 2 no daemon answered or a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from piezo_hil.apps.calibrate import CalibrationPlan, Thresholds, calibrate, write_calibration_report
from piezo_hil.apps.calibrate.plan import _fmt
from piezo_hil.cli.options import add_connection_args
from piezo_hil.errors import ModelError, PiezoHilError
from piezo_hil.formatting import json_ready

__all__ = ["configure_calibrate", "run_calibrate"]

EXIT_OK, EXIT_FAILED, EXIT_NO_DAEMON = 0, 1, 2


def configure_calibrate(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil calibrate``."""
    parser.description = ("Identify the hysteresis (asymmetric PI), the dynamics, the amplifier lag and the creep "
                          "through a running daemon, verify the "
                          "compensation on the rig, and write the model only if it passes. Exit status: 0 "
                          "written, 1 verification failed or an experiment could not run, 2 no daemon.")
    d, t = CalibrationPlan(), Thresholds()
    add_connection_args(parser)
    parser.add_argument("--out", type=Path, metavar="FILE",
                        help="model file to write (default configs/model_<rig>_<UTC time>.json)")
    parser.add_argument("--report", type=Path, metavar="DIR", help="write calibration.md and PNG plots into DIR")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    parser.add_argument("--runs", type=Path, metavar="DIR",
                        help="the daemon's runs folder as seen from here (default: the paths it reports)")
    parser.add_argument("--operators", type=int, default=d.n_operators, metavar="N",
                        help=f"PI operators (default {d.n_operators})")
    parser.add_argument("--amplitude-v", type=float, default=d.amplitude_v,
                        help=f"identification sine amplitude, V (default {d.amplitude_v:g})")
    parser.add_argument("--step-v", type=float, default=d.step_v,
                        help=f"identification step, V (default {d.step_v:g})")
    parser.add_argument("--step-um", type=float, default=d.verify_step_um,
                        help=f"verification step, um (default {d.verify_step_um:g})")
    parser.add_argument("--shaper", default=d.verify_shaper,
                        help=f"verification shaper (default {d.verify_shaper}: 3 impulses)")
    parser.add_argument("--creep-hold-s", type=float, default=d.creep_hold_s, metavar="S",
                        help=f"hold the identification step S s for the creep model, 0: none (default "
                             f"{d.creep_hold_s:g}; >= 10: the model predicts a 60 s hold)")
    parser.add_argument("--classical", action="store_true",
                        help="identify the classical PI (the paper's model) instead of the asymmetric PI")
    parser.add_argument("--sweep", type=int, nargs="?", const=24, default=0, metavar="POINTS",
                        help="also run a sweep of uncompensated sines, 20 Hz to 2 kHz (default 24 points)")
    parser.add_argument("--max-hysteresis", type=float, default=t.hysteresis_percent, metavar="PERCENT",
                        help=f"bound on the compensated hysteresis (default {t.hysteresis_percent:g} %%)")
    parser.add_argument("--max-overshoot", type=float, default=t.overshoot_percent, metavar="PERCENT",
                        help=f"bound on the shaped step's overshoot (default {t.overshoot_percent:g} %%)")
    parser.add_argument("--max-settling-ms", type=float, default=t.settling_ms, metavar="MS",
                        help=f"bound on the shaped step's 2 %% settling time (default {t.settling_ms:g} ms)")
    parser.add_argument("--max-static-error", type=float, default=t.static_error_percent, metavar="PERCENT",
                        help="bound on the static error of every verification hold (the shaped step and the "
                             "staircase): the end of the hold against the target, %% of the target "
                             f"(default {t.static_error_percent:g} %%)")
    parser.add_argument("--static-error-floor-um", type=float, default=t.static_error_floor_um, metavar="UM",
                        help="the static-error bound is never below this (the sensor's resolution; default "
                             f"{t.static_error_floor_um:g} um)")


def run_calibrate(args: argparse.Namespace) -> int:
    """``piezo-hil calibrate``: 0 written, 1 failed (reason printed), 2 no daemon or bad arguments."""
    from piezo_hil.cli.options import credentials_from_args
    from piezo_hil.service.client import DEFAULT_ENDPOINT
    from piezo_hil.service.client import Client
    from piezo_hil.service.client import DaemonUnreachable

    def say(line: str) -> None:
        print(f"piezo-hil calibrate: {line}", file=sys.stderr, flush=True)

    try:
        plan = CalibrationPlan(n_operators=args.operators, amplitude_v=args.amplitude_v, step_v=args.step_v,
                               verify_step_um=args.step_um, verify_shaper=args.shaper, sweep_points=args.sweep,
                               verify_sine_um=args.step_um, creep_hold_s=args.creep_hold_s,
                               asymmetric=not args.classical)
        thresholds = Thresholds(args.max_hysteresis, args.max_overshoot, args.max_settling_ms,
                                args.max_static_error, args.static_error_floor_um)
        from piezo_hil.numerics.shaping import shaper_names

        if args.shaper not in shaper_names():
            raise ModelError(f"--shaper {args.shaper!r} is not a shaper; known shapers are {list(shaper_names())}")
        user, password = credentials_from_args(args)
    except PiezoHilError as err:  # bad arguments or credentials
        say(f"error: {err}")
        return EXIT_NO_DAEMON
    client = None
    try:
        try:
            client = Client(args.rig, args.connect or ([] if args.listen else [DEFAULT_ENDPOINT]), args.listen,
                            user=user, password=password)
        except PiezoHilError:  # bad endpoints, rig names; DaemonUnreachable
            raise
        except Exception as err:  # Zenoh could not open the session
            from piezo_hil.service.zenoh_session import zenoh_message

            raise DaemonUnreachable(f"cannot open a Zenoh session (connect={args.connect or [DEFAULT_ENDPOINT]}): "
                                    f"{zenoh_message(err)}") from None
        if not client.wait_alive(args.timeout):
            raise DaemonUnreachable(f"no daemon alive on piezo/{args.rig}/alive within {args.timeout:g} s "
                                    f"({client._where()}); {client._hint()}")
        result = calibrate(client, plan, thresholds, out=args.out, runs_dir=args.runs,
                           keep_traces=args.report is not None, timeout_s=args.timeout, log=say)
    except PiezoHilError as err:
        say(f"error: {err}")
        if args.json:
            print(json.dumps({"passed": False, "model": None, "error": str(err)}))
        return EXIT_NO_DAEMON if isinstance(err, DaemonUnreachable) else EXIT_FAILED
    except KeyboardInterrupt:
        say("interrupted; the daemon was disarmed and its model and settings restored (warnings above if not)")
        return EXIT_FAILED
    finally:
        if client is not None:
            client.close()
    fig = result.figures
    if args.report is not None:
        try:
            say(f"report: {write_calibration_report(result, args.report)}")
        except PiezoHilError as err:
            say(f"error: {err}")
    if args.json:
        print(json.dumps(json_ready(fig), allow_nan=False))
    else:
        print(_summary(fig))
    if not result.passed:
        say("verification failed, no model written; the daemon has its previous model back: "
            + "; ".join(result.reasons))
        return EXIT_FAILED
    say(f"model written to {fig['model']} and loaded by the daemon")
    return EXIT_OK


def _summary(fig: dict[str, Any]) -> str:
    ident, hyst = fig.get("identification") or {}, fig.get("hysteresis") or {}
    lines = []
    if ident:
        lines.append(f"identified: omega_n {ident['omega_n_rad_s']:.1f} rad/s, zeta {ident['zeta']:.4f}, "
                     f"{ident['n_operators']} operators (fit rms {ident['pi_fit_rms_um']:.3f} um), "
                     f"{ident['amplitude_um_at_40v']:.3f} um at 40 V; {ident.get('hysteresis_model')}")
        creep = ident.get("creep")
        if creep:
            lines.append(f"creep: {len(creep['fractions'])} elements, {sum(creep['fractions']) * 100:.3f} % in all, "
                         f"{creep['drift_percent']:.3f} +- {creep['drift_std_percent']:.3f} % predicted from "
                         f"{creep['settle_s']:.3g} s to {creep['horizon_s']:g} s after a step")
    if hyst:
        lines.append(f"hysteresis: {_fmt(hyst['before_percent'], '.2f')} % before, "
                     f"{_fmt(hyst['after_percent'], '.2f')} % after")
        for s in fig["steps"]:
            lines.append(f"step {s['role']}: {s['shaper']}, overshoot {_fmt(s['overshoot_percent'], '.2f')} %, "
                         f"2 % settling {_fmt(s['settling_time_ms'], '.2f')} ms, final {_fmt(s['final_um'], '.3f')} um, "
                         f"end of hold {_fmt(s.get('hold_final_um'), '.3f')} um: error "
                         f"{_fmt(s.get('final_error_um'), '+.4f')} um ({_fmt(s.get('final_error_percent'), '+.3f')} % "
                         "of the step)")
        for h in fig.get("staircase") or []:
            lines.append(f"{h['what']}: target {h['target_um']:+.3f} um, end of hold {_fmt(h['hold_final_um'], '+.4f')} "
                         f"um: error {_fmt(h['error_um'], '+.4f')} um ({_fmt(h['error_percent'], '+.3f')} % of the "
                         "target)")
        for s in fig.get("sines") or []:
            lines.append(f"sine {s['role']}: {s['amplitude_um']:g} um {s['frequency_hz']:g} Hz, error against the "
                         f"reference max {_fmt(s.get('tracking_peak_percent'), '.3f')} %, rms "
                         f"{_fmt(s.get('tracking_rms_percent'), '.3f')} % of its range")
    lines.append("PASSED" if fig.get("passed") else "FAILED: " + "; ".join(fig.get("reasons") or []))
    return "\n".join(lines)
