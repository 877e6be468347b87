"""The ``sb3-bisim`` command line (also ``python -m sb3_bisim``).

One module per subcommand (``datasets``, ``pretrain``, ``train``, ``evaluate``), each with an ``add(subparsers)``
that registers its parser and handler. Errors the user can fix (a bad id, a missing or malformed file, an existing
output, a refused pickle) print one line on stderr and exit with code 2, without a traceback.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from sb3_bisim.checks import printable
from sb3_bisim.cli import datasets, evaluate, pretrain, train
from sb3_bisim.cli.common import EXIT_USAGE, Parser, UsageError
from sb3_bisim.errors import SB3BisimError, TrainingDivergedError
from sb3_bisim.version import __version__

#: the subcommands' modules, in the order ``--help`` lists them
SUBCOMMANDS = (datasets, pretrain, train, evaluate)


def build_parser() -> Parser:
    """The ``sb3-bisim`` parser with every subcommand."""
    parser = Parser(prog="sb3-bisim", description="Offline RL with bisimulation representations for Stable-Baselines3")
    parser.add_argument("--version", action="version", version=f"sb3-bisim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in SUBCOMMANDS:
        module.add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit code (0 success, 1 training diverged, 2 bad input, 130 interrupted)
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help, --version, or a usage error (already printed)
        return int(exc.code or 0)
    try:
        return int(args.func(args))
    except (SB3BisimError, ValueError, OSError, MemoryError) as exc:
        # one line, and nothing a terminal would act on: messages quote names read from files
        msg = printable(" ".join(str(exc).split())) or type(exc).__name__
        print(f"sb3-bisim: error: {msg}", file=sys.stderr)
        return EXIT_FAILED if isinstance(exc, TrainingDivergedError) else EXIT_USAGE
    except KeyboardInterrupt:
        print("sb3-bisim: interrupted", file=sys.stderr)
        return 130


#: exit code of a run that failed for another reason than its input (a training that diverged)
EXIT_FAILED = 1

__all__ = ["EXIT_FAILED", "EXIT_USAGE", "SUBCOMMANDS", "UsageError", "build_parser", "main"]
