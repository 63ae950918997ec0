"""The ``rlpipe`` command line: one module per command group, wired here.

Exit codes: 0 success, 1 a stage or the input failed, 64 a usage, config or gate-policy
error (argparse's own errors too), 130 interrupted; ``rlpipe gate`` also 1 block, 2
inconclusive.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Sequence
from typing import NoReturn

from pipeline.cli import align, data, gate, loop, ope, run, train
from pipeline.cli.common import EXIT_CONFIG, EXIT_FAILED, EXIT_INTERRUPTED
from pipeline.errors import ExpectedError, UsageError

__all__ = ["EXIT_CONFIG", "EXIT_FAILED", "EXIT_INTERRUPTED", "build_parser", "main"]

COMMAND_GROUPS = (data, run, loop, train, align, ope, gate)


class Parser(argparse.ArgumentParser):
    """argparse with its usage errors on ``EXIT_CONFIG`` rather than its own 2 (the gate's
    "inconclusive"); its subcommand parsers are of this class too."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``rlpipe`` parser with every command group's subcommands."""
    parser = Parser(
        prog="rlpipe",
        description=(
            "Offline-RL and LLM-alignment pipeline: logs -> datasets -> reward models and "
            "policies -> off-policy estimates -> ship/block gates."
        ),
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="print the traceback of every failure, expected ones (bad input, missing key) too",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for group in COMMAND_GROUPS:
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; expected failures print ``rlpipe: <message>``, not a traceback.

    Exit codes: 0 success, 1 a stage or the input failed, 64 a usage, config or gate-policy
    error, 130 interrupted; ``rlpipe gate`` also 1 block, 2 inconclusive. ``--debug`` adds the
    traceback to every failure. A Ray instance the command started is shut down before it
    returns, and none of its processes is left.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ExpectedError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"rlpipe: {exc}", file=sys.stderr)
        return EXIT_CONFIG if isinstance(exc, UsageError) else EXIT_FAILED
    except KeyboardInterrupt:
        if args.debug:
            traceback.print_exc()
        print(f"rlpipe: {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        _release_ray()


def _release_ray() -> None:
    """Stop the local Ray instance the command started, waiting until no process of it is
    left, or leave the cluster it joined (``models.distributed.release_ray``). Only that
    module starts Ray: if the command never imported it (nor torch with it), there is none."""
    distributed = sys.modules.get("models.distributed")
    if distributed is not None:
        distributed.release_ray()
