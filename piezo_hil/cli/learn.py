"""``piezo-hil learn NAME``: the command line of :mod:`piezo_hil.apps.learn`.

Exit status: 0 learned and written, 1 an experiment could not run or was refused (the reason
is printed), 2 no daemon answered or a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from piezo_hil.cli.options import add_connection_args
from piezo_hil.errors import PiezoHilError
from piezo_hil.formatting import json_ready

__all__ = ["configure_learn", "run_learn"]

EXIT_OK, EXIT_FAILED, EXIT_NO_DAEMON = 0, 1, 2


def configure_learn(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil learn``."""
    parser.description = ("Learn the feed-forward of a repeated motion through a running daemon (iterative "
                          "learning with the sensor, one run per trial) and store it next to the daemon's model, "
                          "to be played open-loop by the replay command. Exit status: 0 written, 1 refused or "
                          "failed, 2 no daemon.")
    parser.add_argument("name", metavar="NAME", help="name of the learned input (a plain file name)")
    add_connection_args(parser)
    parser.add_argument("--runs", type=Path, metavar="DIR",
                        help="the daemon's runs folder as seen from here (default: the paths it reports)")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    parser.add_argument("--points", type=Path, metavar="FILE",
                        help='the path: JSON {"points_um": [...], "dt_s": ...} (or "sample_rate_hz")')
    parser.add_argument("--sine-hz", type=float, metavar="F", help="or a sine of this frequency (Hz)")
    parser.add_argument("--amplitude-um", type=float, metavar="A", help="the sine's amplitude (um)")
    parser.add_argument("--offset-um", type=float, default=0.0, metavar="O", help="the sine's offset (um, default 0)")
    parser.add_argument("--cycles", type=float, metavar="N", help="the sine's periods (default max(4, ceil(F / 10)))")
    parser.add_argument("--iterations", type=int, default=6, metavar="N",
                        help="learning updates after the first trial, 1 to 20 (default 6)")
    parser.add_argument("--gain", type=float, default=0.7, metavar="G", help="learning gain in (0, 1] (default 0.7)")


def run_learn(args: argparse.Namespace) -> int:
    """``piezo-hil learn``: 0 written, 1 refused or failed (reason printed), 2 no daemon or bad arguments."""
    from piezo_hil.apps.learn import LearnPlan, learn, points_spec, sine_spec
    from piezo_hil.cli.options import credentials_from_args
    from piezo_hil.edges.learnedfile import check_name
    from piezo_hil.service.client import DEFAULT_ENDPOINT, Client, DaemonUnreachable

    def say(line: str) -> None:
        print(f"piezo-hil learn: {line}", file=sys.stderr, flush=True)

    try:
        check_name(args.name)
        plan = LearnPlan(iterations=args.iterations, gain=args.gain)
        if (args.points is None) == (args.sine_hz is None):
            raise PiezoHilError("give the path: --points FILE, or --sine-hz F with --amplitude-um A")
        if args.points is not None:
            if args.amplitude_um is not None or args.cycles is not None:
                raise PiezoHilError("--amplitude-um and --cycles go with --sine-hz, not --points")
            spec = points_spec(args.points)
        else:
            if args.amplitude_um is None:
                raise PiezoHilError("--sine-hz needs --amplitude-um")
            spec = sine_spec(args.amplitude_um, args.sine_hz, args.offset_um, args.cycles)
        user, password = credentials_from_args(args)
    except PiezoHilError as err:
        say(f"error: {err}")
        return EXIT_NO_DAEMON
    endpoints = args.connect or ([] if args.listen else [DEFAULT_ENDPOINT])
    client = None
    try:
        try:
            client = Client(args.rig, endpoints, args.listen, user=user, password=password)
        except PiezoHilError:
            raise
        except Exception as err:  # Zenoh could not open the session
            from piezo_hil.service.zenoh_session import zenoh_message

            raise DaemonUnreachable(f"cannot open a Zenoh session (connect={endpoints}): {zenoh_message(err)}") from None
        if not client.wait_alive(args.timeout):
            raise DaemonUnreachable(f"no daemon alive on piezo/{args.rig}/alive within {args.timeout:g} s "
                                    f"({client._where()}); {client._hint()}")
        result = learn(client, args.name, spec, plan, runs_dir=args.runs, timeout_s=args.timeout, log=say)
    except PiezoHilError as err:
        say(f"error: {err}")
        if args.json:
            print(json.dumps({"name": args.name, "file": None, "error": str(err)}))
        return EXIT_NO_DAEMON if isinstance(err, DaemonUnreachable) else EXIT_FAILED
    except KeyboardInterrupt:
        say("interrupted; the daemon was disarmed (a warning above if not)")
        return EXIT_FAILED
    finally:
        if client is not None:
            client.close()
    fig = result.figures
    if args.json:
        print(json.dumps(json_ready(fig), allow_nan=False))
    else:
        for row in fig["iterations"]:
            mark = "  <- kept" if row["iteration"] == fig["best_iteration"] else ""
            print(f"trial {row['iteration']}: rms error {row['rms_error_percent']:.4f} %, max "
                  f"{row['max_error_percent']:.4f} % of the target's range{mark}")
        print(f"written: {fig['file']} (replay: piezo-hil send '{{\"type\": \"replay\", \"name\": \"{fig['name']}\"}}')")
    return EXIT_OK
