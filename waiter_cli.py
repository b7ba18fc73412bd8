"""The `waiter` command line: the one place where waiter_env, planners and hil meet.

Each package contributes its subcommands through ``register(subparsers)`` in its ``cli``
module. Exit codes: 0 success, 1 a failed check, 2 bad input, 130 interrupted (Ctrl-C). Errors,
argparse's too, are one line; ``--debug`` shows the traceback. This module imports only the
standard library: the packages load inside ``main``, so Ctrl-C while they import is one line too,
and a Ctrl-C that a library loses or turns into its own error still ends the command
(``waiter_env.interrupts``).
"""
from __future__ import annotations

import argparse
import functools
import math
import sys
import traceback
from importlib import metadata

COMMAND_MODULES = ("planners.cli", "hil.cli")  # waiter_env.cli registers first
EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _installed_version() -> str:
    try:
        return metadata.version("waiter")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


__version__ = _installed_version()


def finite_float(text: str) -> float:
    """argparse type of every ``type=float`` option: nan and inf are refused."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (the usage block is left to --help) and whose
    ``type=float`` options take finite numbers only; its subparsers are OneLineParsers too."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("type", float, finite_float)

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from waiter_env.cli import register
    from waiter_env.options import register_modules

    parser = OneLineParser(
        prog="waiter", description="Time-optimal waiter motion: identify, plan, run, replay over CAN.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  waiter demo --quick\n  waiter plan --out logs/plan\n"
               "  waiter run logs/plan/plan.npz --out logs/run")
    parser.add_argument("--version", action="version", version=f"waiter {__version__}")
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
    demo.add_argument("--out", default="logs", help="folder the run folder <timestamp>/ goes into (default logs)")
    demo.add_argument("--logs", default=None, help=argparse.SUPPRESS)  # deprecated alias of --out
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

    out = args.out
    if args.logs is not None:
        print("waiter demo: warning: --logs is deprecated, use --out", file=sys.stderr)
        out = args.logs
    # a stage's Ctrl-C ends the demo, which reports it
    stage = functools.partial(main, report_interrupt=False)
    _, code = run_demo(out, quick=args.quick, scenario=args.scenario, truth_seed=args.truth_seed, cli=stage)
    return code


def main(argv: list[str] | None = None, *, report_interrupt: bool = True) -> int:
    """``waiter ARGV``: its exit code. ``report_interrupt=False`` lets a Ctrl-C reach the caller
    as KeyboardInterrupt (``waiter demo`` runs its stages so), not as the one line and exit 130."""
    prog = "waiter"
    try:
        from waiter_env.interrupts import noting_interrupts

        with noting_interrupts() as noted:  # a Ctrl-C that a library loses or turns into its own error, too
            args = build_parser().parse_args(argv)
            prog = f"waiter {args.command}"
            return _run(args, prog, noted)
    except KeyboardInterrupt:  # also while the packages import
        if not report_interrupt:
            raise
        print(f"{prog}: interrupted; no partial output was left behind", file=sys.stderr)
        _forget_where_the_interrupt_was_raised()
        return EXIT_INTERRUPTED


def _forget_where_the_interrupt_was_raised() -> None:
    """CPython marks a KeyboardInterrupt that leaves code run by ``exec`` or ``eval`` of a string
    (dataclasses and namedtuple build their methods so) as unhandled, even when it is caught
    later, and ``python -m waiter_cli`` then ends by killing itself with SIGINT (exit -2) in
    place of its exit code; every run of a string clears the mark first. It was handled: 130."""
    exec("")


def _run(args, prog: str, noted) -> int:
    from waiter_env.errors import WaiterError

    try:
        return int(args.func(args) or EXIT_OK)
    except (WaiterError, FileNotFoundError) as exc:
        if noted:  # how a library reported the Ctrl-C
            raise KeyboardInterrupt from None
        if isinstance(exc, FileNotFoundError):
            _error(args, prog, f"file not found: {exc.filename}")
            return EXIT_BAD_INPUT
        _error(args, prog, str(exc))
        return getattr(exc, "exit_code", EXIT_BAD_INPUT)


def _error(args, prog: str, message: str) -> None:
    if args.debug:
        traceback.print_exc()
    print(f"{prog}: error: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
