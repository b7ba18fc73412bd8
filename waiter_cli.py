"""The `waiter` command line: the one place where waiter_env, planners and hil meet.

Each package contributes its subcommands through ``register(subparsers)`` in its ``cli``
module. Exit codes: 0 success, 1 a failed check, 2 bad input. Errors are one line; ``--debug``
shows the traceback.
"""
from __future__ import annotations

import argparse
import sys
import traceback

from waiter_env.cli import register, register_modules

COMMAND_MODULES = ("planners.cli", "hil.cli")  # waiter_env.cli registers first
EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="waiter", description="Time-optimal waiter motion: identify, plan, run, replay over CAN.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  waiter demo --quick\n  waiter plan --out logs/plan\n  waiter run logs/plan/plan.npz --out logs/run")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = sub.add_parser(
        "demo", help="the whole paper end to end: identify, plan, run, HIL replay, report",
        description="Identify the dynamics, plan on the identified model, execute the plan in the plant, "
                    "replay it through the CAN/CiA 402 harness, compare with TOPP-RA, and write "
                    "logs/<timestamp>/ with report.md, the plots and an animated GIF.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  waiter demo            # the full run (about a minute)\n"
               "  waiter demo --quick    # smaller settings, about half a minute")
    demo.add_argument("--quick", action="store_true", help="smaller settings, about half a minute")
    demo.add_argument("--logs", default="logs", help="parent folder of the run folder (default logs)")
    demo.add_argument("--scenario", default=None, help="scenario TOML (default: the paper's)")
    demo.add_argument("--truth-seed", type=int, default=None, metavar="N",
                      help="simulate a seeded random true robot instead of the scenario's [truth] "
                           "(identification, run and HIL all see the same plant)")
    demo.set_defaults(func=cmd_demo)
    register(sub)
    register_modules(sub, COMMAND_MODULES)
    return parser


def cmd_demo(args) -> int:
    from waiter_demo import run_demo

    _, code = run_demo(args.logs, quick=args.quick, scenario=args.scenario, truth_seed=args.truth_seed)
    return code


def main(argv: list[str] | None = None) -> int:
    from waiter_env.errors import WaiterError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or EXIT_OK)
    except WaiterError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"waiter {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FileNotFoundError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"waiter {args.command}: error: file not found: {exc.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"waiter {args.command}: interrupted; no partial output was left behind", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
