"""``waiter hil drives`` (the emulated drives for a master of your own) and the master-only side of
``waiter hil replay --no-emulators``: their options and commands, registered by ``hil.cli``."""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

EXIT_INTERRUPTED = 130
DESCRIPTION = """\
Run the six CiA 402 drive emulators coupled to the PyBullet plant (arm, tray, cups), paced to
wall-clock time at their 400 us loop, on a python-can bus, until Ctrl-C or --seconds. The drives
come up commissioned for their axes: a master needs only CiA 301/402 standard objects (NMT, SDO,
PDO mapping, 0x6040/0x6041, 0x6060/0x6061, 0x607A, 0x6064, 0x1006/0x60C2, heartbeat, EMCY).
Writes the CAN log, hil_trace.npz, hil.json and hil_drive_states.png to --out; exit 1 if a cup
slid or fell or a drive faulted, 130 on Ctrl-C."""
SIGNAL_EXIT = {"SIGINT": 130, "SIGTERM": 128 + signal.SIGTERM}


def _bridge(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be PORT or HOST:PORT, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {number}")
    return host or "127.0.0.1", number


def register_drives(hsub: argparse._SubParsersAction) -> None:
    from waiter_env.cli import add_scenario_option, add_truth_option

    p = hsub.add_parser(
        "drives", help="serve the six emulated drives and the arm to a master of your own", description=DESCRIPTION,
        epilog="examples:\n  waiter hil drives --channel vcan0 --out logs/drives\n"
               "  waiter hil drives --interface remote --channel ws://127.0.0.1:54701/ --out logs/drives\n"
               "  waiter hil drives --bridge 127.0.0.1:54701 --seconds 60 --out logs/drives",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_option(p)
    add_truth_option(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (default socketcan; remote for a python-can-remote bridge, or an "
                        "adapter's: pcan, kvaser, ...; its bit rate from python-can's config or CAN_BITRATE)")
    p.add_argument("--channel", default="vcan0", help="its channel (default vcan0; ws://HOST:PORT/ for remote)")
    p.add_argument("--bridge", type=_bridge, default=None, metavar="[HOST:]PORT",
                   help="serve a python-can-remote bridge in this process instead (masters connect to "
                        "ws://HOST:PORT/; HOST defaults to 127.0.0.1); --interface and --channel are then unused")
    p.add_argument("--seconds", type=float, default=None, metavar="N", help="stop after N s (default: Ctrl-C)")
    p.add_argument("--cycle-ms", type=float, default=2.0,
                   help="the bus cycle the drives are commissioned for (0x60C2, 0x1006), ms; a master may write "
                        "its own (default 2)")
    p.add_argument("--plan", type=Path, default=None, help="start at this plan's first pose (default: the path start)")
    p.add_argument("--can-log", default=None, help="CAN log path; the suffix picks the format (.log candump, .asc, "
                                                   ".blf; default: OUT/hil.log)")
    p.add_argument("--fault", action="append", default=[], metavar="drive:NODE@T",
                   help="inject a hardware fault into drive NODE at T s of plant time (EMCY 0x5000; repeatable)")
    p.add_argument("--loss-cycles", type=int, default=3, metavar="N",
                   help="the communication watchdog commissioned (0x2020): bus cycles without SYNC or setpoints "
                        "before a drive quick-stops with EMCY 0x8250 (default 3; a master may write its own)")
    p.add_argument("--nice", type=int, default=0, metavar="N",
                   help="add N to the process's nice value before serving (negative: a higher CPU priority, "
                        "which needs the privilege, e.g. root or CAP_SYS_NICE): the 400 us loop comes first on a "
                        "busy machine")
    p.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="run the loop as a real-time thread (Linux SCHED_FIFO at PRIO 1-99; root or CAP_SYS_NICE): "
                        "on a loaded machine it keeps its 400 us steps, which --nice alone does not guarantee; it "
                        "still sleeps between steps, and when behind it runs until it has caught up")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="skip hil_drive_states.png")
    p.set_defaults(func=cmd_drives)


def _realtime(priority: int) -> None:
    import os

    from .server import DrivesServerError

    if not 1 <= priority <= 99:
        raise DrivesServerError(f"--realtime must be 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        why = getattr(exc, "strerror", None) or "not available on this system"
        raise DrivesServerError(f"--realtime {priority}: not permitted here ({why}); run without it or with the "
                                "privilege (root, CAP_SYS_NICE)") from None


def _cycle_s(cycle_ms: float, dt_s: float) -> float:
    from .server import DrivesServerError

    steps = round(cycle_ms * 1e-3 / dt_s)
    if steps < 1 or abs(steps * dt_s - cycle_ms * 1e-3) > 1e-9 or cycle_ms > 25.5:
        raise DrivesServerError(f"--cycle-ms {cycle_ms:g} must be a multiple of the drives' {dt_s * 1e3:g} ms loop, "
                                "at most 25.5")
    return steps * dt_s


def _drive_faults(specs) -> tuple:
    """``drive:NODE@T`` specs (hil.faults' syntax); frame and bus faults belong to a master's side."""
    from .server import DrivesServerError
    from ..faults import parse_fault_specs
    from ..runner import NODE_IDS

    config = parse_fault_specs(specs, 0)
    if config.frames or config.bus_off_s is not None:
        raise DrivesServerError("--fault: the drives take drive:NODE@T only (frame and bus-off faults are injected "
                                "on a master's side: waiter hil replay --fault)")
    return tuple(config.check(NODE_IDS).drive_faults)


def cmd_drives(args) -> int:
    from waiter_env.checks import failures
    from waiter_env.cli import with_truth_seed
    from waiter_env.console import json_line
    from waiter_env.scenario import load_scenario

    from .server import DrivesServerError, ServeConfig, print_ready, serve_drives, warn_stall
    from ..master import DriveSettings

    scenario = with_truth_seed(load_scenario(args.scenario), args)
    if args.nice:
        import os

        try:
            os.nice(args.nice)
        except OSError as exc:
            raise DrivesServerError(f"--nice {args.nice}: not permitted here ({exc.strerror}); run without it or "
                                    "with the privilege (root, CAP_SYS_NICE)") from None
    if args.realtime is not None:
        _realtime(args.realtime)
    if not 1 <= args.loss_cycles <= 255:
        raise DrivesServerError(f"--loss-cycles must be 1..255, got {args.loss_cycles}")
    if args.seconds is not None and args.seconds <= 0:
        raise DrivesServerError(f"--seconds must be > 0, got {args.seconds:g}")
    q0 = None
    if args.plan is not None:
        from waiter_env.trajectory import Trajectory

        q0 = Trajectory.load(args.plan).q[0]
    config = ServeConfig(args.interface, args.channel, _cycle_s(args.cycle_ms, scenario.plant.dt_s), args.seconds,
                         args.bridge, DriveSettings(loss_limit_cycles=args.loss_cycles),
                         drive_faults=_drive_faults(args.fault))
    summary = serve_drives(scenario, config, args.out, args.can_log, q0, {"scenario_sha256": scenario.sha256()},
                           ready=print_ready, plots=args.plots, on_stall=warn_stall)
    keys = ("t_s", "rtf", "max_cup_slip_m", "drive_faults", "error", "stopped_by")
    line = {k: summary[k] for k in keys}
    line["drive_faults"] = len(summary["drive_faults"])
    timing = summary["jitter"]
    line["missed_deadlines"] = timing["missed_deadlines"]
    line["longest_stall_ms"] = round(timing["longest_stall_ms"], 2)
    line["late_sync_share"] = timing["sync"]["late_share"]
    print(json_line(line))
    for text in failures(summary["checks"]):
        print(f"waiter hil drives: check failed: {text}", file=sys.stderr)
    if summary["stopped_by"] in SIGNAL_EXIT:
        print(f"waiter hil drives: stopped by {summary['stopped_by']}; outputs written to {args.out}", file=sys.stderr)
        return SIGNAL_EXIT[summary["stopped_by"]]
    return 0 if summary["ok"] else 1
