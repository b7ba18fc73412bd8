"""``waiter hil ...``: replay a plan or a CAN log through the emulated CiA 402 drives; bus load."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from waiter_env.checks import failures
from waiter_env.console import json_line
from waiter_env.cli import add_plan_world_options, add_scenario_option, add_truth_option, plan_worlds, with_truth_seed
from waiter_env.scenario import load_scenario


def register(sub: argparse._SubParsersAction) -> None:
    hil = sub.add_parser("hil", help="CiA 402 drive emulators on a CAN bus: replay plans and logs",
                         description="Hardware-in-the-loop harness: CANopen master, six emulated CiA 402 "
                                     "drives, python-can bus (virtual by default).",
                         epilog="examples:\n  waiter hil replay logs/plan/plan.npz --out logs/hil\n"
                                "  waiter hil replay-log logs/hil/hil.log --out logs/hil-again\n"
                                "  waiter hil busload --cycle-ms 0.4",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    hsub = hil.add_subparsers(dest="hil_command", required=True, metavar="HIL_COMMAND")

    p = hsub.add_parser("replay", help="stream a plan over the bus to the drives",
                        description="Stream PLAN.npz over CAN to the six drive emulators and write "
                                    "hil_trace.npz, hil.json, the CAN log and the figures hil_tracking.png "
                                    "and hil_drive_states.png to --out.",
                        epilog="examples:\n  waiter hil replay plan.npz --out logs/hil --fault drop:0x301:0.5-0.52\n"
                               "  waiter hil replay plan.npz --no-emulators --interface remote "
                               "--channel ws://127.0.0.1:54701/ --cycle-ms 20 --out logs/master",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plan", type=Path, help="trajectory file (.npz)")
    _common(p, plan_world=True)
    p.add_argument("--can-log", default=None, help="CAN log path; the suffix picks the format "
                                                   "(.log candump, .asc, .blf; default: OUT/hil.log)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable): drop|delay|duplicate|corrupt|corrupt-length:IDS[:T0-T1[:N]], "
                        "drive:NODE@T, bus-off@T")
    p.add_argument("--faults", type=Path, default=None, help='JSON file {"faults": [SPEC, ...], "seed": 0}')
    p.add_argument("--seed", type=int, default=0, help="seed of the fault injector's random choices")
    p.add_argument("--settle-s", type=float, default=0.1, help="hold the last setpoint this long after the plan, s")
    p.add_argument("--real-bus", action="store_true", help="allow enabling drives on a non-virtual interface")
    p.add_argument("--feedforward", choices=("plan", "nominal", "identified", "none"), default="plan",
                   help="torque offsets: the plan's tau_ff (default), or eq. (11) recomputed by the master "
                        "from the nominal or identified model, or none")
    p.add_argument("--model", type=Path, default=None, help="identified.json for --feedforward identified")
    p.add_argument("--no-cup-payload", dest="cup_payload", action="store_false",
                   help="leave the cups out of a recomputed feed-forward (default: the cups load the tray "
                        "as a rigid payload, as in the plan's own tau_ff)")
    p.add_argument("--no-emulators", dest="no_emulators", action="store_true",
                   help="our master alone on a real bus (--interface/--channel): stream the plan to the drives "
                        "there (hardware, or `waiter hil drives` in another process), with the same checks "
                        "(quick stop of every axis on any drive's reaction); implies --real-bus, always paced")
    p.add_argument("--wait-drives-s", type=float, default=15.0, metavar="S",
                   help="--no-emulators: how long the drives may take to answer SDO at the start (default 15)")
    p.add_argument("--compare-run", type=Path, default=None, metavar="DIR",
                   help="a folder of `waiter run` on the same plan: OUT/hil_tracking.png then draws its "
                        "tracking error against the one through CAN")
    p.set_defaults(func=cmd_replay)

    p = hsub.add_parser("replay-log", help="feed a recorded CAN log to the drives",
                        description="Feed the master's frames of a CAN log (any python-can format) to "
                                    "fresh drive emulators on a fresh plant; write the trace to --out.",
                        epilog="example: waiter hil replay-log logs/hil/hil.log --out logs/hil-log")
    p.add_argument("log", type=Path, help="CAN log (.log, .asc, .blf, ...)")
    _common(p)
    p.add_argument("--plan", type=Path, default=None, help="the plan the log came from (its start pose)")
    p.set_defaults(func=cmd_replay_log)

    p = hsub.add_parser("busload", help="bus load of six axes at a given cycle",
                        description="Print the bus load of the harness's PDO layout; exit 2 if it does not fit.",
                        epilog="example: waiter hil busload --cycle-ms 0.4")
    p.add_argument("--axes", type=int, default=6)
    _bus_options(p)
    p.set_defaults(func=cmd_busload)

    from .drive.cli import register_drives

    register_drives(hsub)  # waiter hil drives: the emulated drives for a master of your own


def _bus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cycle-ms", type=float, default=4.0, help="bus (SYNC) cycle, ms (a multiple of 0.4; default 4)")
    p.add_argument("--bitrate", type=float, default=None,
                   help="nominal bit rate, bit/s, also the one a real interface is opened with "
                        "(default: python-can's configured bitrate, else 1000000)")
    p.add_argument("--heartbeat-ms", type=int, default=100, help="the drives' heartbeat period 0x1017, ms")
    p.add_argument("--loss-cycles", type=int, default=3, metavar="N",
                   help="bus cycles without SYNC, setpoints or feedback before a drive (0x2020) or the master "
                        "reacts (default 3; more for a soft real-time peer on a busy machine)")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch")
    p.add_argument("--data-bitrate", type=float, default=5e6, help="CAN FD data bit rate, bit/s")


def _common(p: argparse.ArgumentParser, plan_world: bool = False) -> None:
    if plan_world:
        add_plan_world_options(p)
    else:
        add_scenario_option(p)
        add_truth_option(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--interface", default=None,
                   help="python-can interface (default: python-can's configuration - can.rc, CAN_INTERFACE, "
                        "~/.canrc - if it names one, else virtual: the simulated in-process bus)")
    p.add_argument("--channel", default=None, help="its channel (default: a unique virtual channel)")
    p.add_argument("--paced", action="store_true", help="run against the wall clock and report jitter")
    _bus_options(p)


def _config(args, faults=None):
    from .bus import BusConfig
    from .busload import BusTiming
    from .faults import FaultConfig
    from .runner import HilConfig

    from dataclasses import replace

    from .master import DriveSettings

    timing = BusTiming(1e6, args.fd, args.data_bitrate)
    bus = BusConfig.from_python_can(args.interface, args.channel, args.bitrate, timing=timing,
                                    cycle_s=args.cycle_ms * 1e-3)
    bus = replace(bus, recv_timeout_s=0.0 if bus.is_virtual else 0.002)
    return HilConfig(bus=bus, faults=faults or FaultConfig(), paced=args.paced,
                     settings=DriveSettings(heartbeat_ms=args.heartbeat_ms,
                                            loss_limit_cycles=getattr(args, "loss_cycles", 3)),
                     real_bus=getattr(args, "real_bus", False), settle_s=getattr(args, "settle_s", 0.1))


def _faults(args):
    from .faults import load_fault_file, parse_fault_specs

    config = parse_fault_specs(args.fault, args.seed)
    if args.faults is not None:
        extra = load_fault_file(args.faults, args.seed)
        own = config.bus_off_s is not None
        config = type(config)(config.frames + extra.frames, config.drive_faults + extra.drive_faults,
                              config.bus_off_s if own else extra.bus_off_s, config.seed,
                              config.bus_off_end_s if own else extra.bus_off_end_s)
    from .runner import NODE_IDS

    return config.check(NODE_IDS)


def cmd_replay(args) -> int:
    from waiter_env.trajectory import Trajectory

    from .replay import replay_plan

    plan = Trajectory.load(args.plan)
    scenario, plant = plan_worlds(plan, args)
    plan = _with_feedforward(plan, scenario, args)
    extra = {"scenario_sha256": scenario.sha256(), "plant_scenario_sha256": plant.sha256()}
    if args.no_emulators:
        return _replay_master_only(plan, scenario, args, extra)
    result = replay_plan(plant, plan, args.out, _config(args, _faults(args)), args.can_log, str(args.plan),
                         extra=extra, compare_run=args.compare_run)
    _print_summary(result.summary)
    for line in failures(result.summary["checks"]):
        print(f"waiter hil replay: check failed: {line}", file=sys.stderr)
    return 0 if result.summary["ok"] else 1


def _replay_master_only(plan, scenario, args, extra) -> int:
    from dataclasses import replace

    from waiter_env.atomic import check_output_folder

    from .replay import replay_plan_master_only
    from .runner import RunnerError

    if args.compare_run is not None or args.paced:
        raise RunnerError("--no-emulators: --compare-run and --paced do not apply (no plant here; always paced)")
    if args.wait_drives_s <= 0:
        raise RunnerError(f"--wait-drives-s must be > 0, got {args.wait_drives_s:g}")
    check_output_folder(args.out)
    config = replace(_config(args, _faults(args)), real_bus=True, paced=True)
    config = replace(config, bus=replace(config.bus, recv_timeout_s=0.0))
    result = replay_plan_master_only(scenario, plan, args.out, config, args.can_log, str(args.plan), extra=extra,
                                     wait_s=args.wait_drives_s)
    s = result.summary
    print(json_line({"t_s": s["t_s"], "cycles": s["cycles"], "max_feedback_error_rad": s["max_feedback_error_rad"],
                     "drive_faults": len(s["drive_faults"]), "error": s["error"],
                     "missed_deadlines": s["jitter"]["missed_deadlines"], "ok": s["ok"]}))
    for line in failures(s["checks"]):
        print(f"waiter hil replay: check failed: {line}", file=sys.stderr)
    return 0 if s["ok"] else 1


def _with_feedforward(plan, scenario, args):
    """The plan with its torque offsets recomputed from a model (eq. 11), unless "plan"."""
    from dataclasses import replace

    from waiter_env.control import FeedForward, feedforward_model

    if args.feedforward == "plan":
        return plan
    model = feedforward_model(scenario.robot_model(), args.feedforward, args.model,
                              cups=scenario.cups if args.cup_payload else None)
    return replace(plan, tau_ff=FeedForward(model).torque(plan.q, plan.qd, plan.qdd))


def cmd_replay_log(args) -> int:
    from waiter_env.trajectory import Trajectory

    from .replay import replay_log

    scenario = with_truth_seed(load_scenario(args.scenario), args)
    plan = Trajectory.load(args.plan) if args.plan is not None else None
    result = replay_log(scenario, args.log, args.out, _config(args), plan=plan)
    _print_summary(result.summary)
    for line in failures(result.summary["checks"]):
        print(f"waiter hil replay-log: check failed: {line}", file=sys.stderr)
    return 0 if result.summary["ok"] else 1


def cmd_busload(args) -> int:
    from .busload import BusTiming, bus_load, check_bus_load
    from .master import cyclic_frame_bytes

    import warnings

    load = bus_load(cyclic_frame_bytes(args.axes), args.cycle_ms * 1e-3,
                    BusTiming(args.bitrate or 1e6, args.fd, args.data_bitrate), heartbeats=args.axes,
                    heartbeat_period_s=args.heartbeat_ms * 1e-3)
    print(json.dumps(load.as_dict()))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_bus_load(load)
    for w in caught:
        print(f"waiter hil busload: warning: {w.message}", file=sys.stderr)
    return 0


def _print_summary(summary: dict) -> None:
    keys = ("t_s", "rtf", "max_cup_slip_m", "max_tracking_error_rad", "drive_faults", "error", "jitter", "ok")
    print(json_line({k: summary[k] for k in keys if k in summary}))
