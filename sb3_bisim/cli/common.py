"""What the subcommands share: the one-line usage error, the parser class, argument checks and common options."""

from __future__ import annotations

import argparse
import datetime
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import torch as th

from sb3_bisim.errors import SB3BisimError

#: exit code for bad input (as argparse uses)
EXIT_USAGE = 2


class UsageError(SB3BisimError, ValueError):
    """Bad input from the user: reported in one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


#: the largest seed numpy takes (``np.random.seed`` refuses more), and the largest count an option takes (int64)
SEED_MAX, COUNT_MAX = 2**32 - 1, 2**63 - 1
#: what ``--device`` accepts
DEVICE_PATTERN = re.compile(r"auto|cpu|mps|cuda(:\d+)?")


def integer(low: int, high: int = COUNT_MAX, expected: str | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``[low, high]``, else a one-line error naming the option."""
    expected = expected or (f"an integer >= {low}" if high == COUNT_MAX else f"an integer in [{low}, {high}]")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


def number(low: float, high: float = math.inf, *, high_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in ``[low, high]`` (``[low, high)`` with ``high_open``), else a
    one-line error naming the option (NaN and infinities are refused)."""
    if high == math.inf:
        expected = f"a finite number >= {low:g}"
    else:
        expected = f"a number in [{low:g}, {high:g}{')' if high_open else ']'}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and low <= value and (value < high if high_open else value <= high)):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


#: argparse ``type`` functions of the common kinds of options
positive_int = integer(1, expected="a positive integer")
non_negative_int = integer(0, expected="0 (off) or a positive integer")
seed = integer(0, SEED_MAX, expected=f"an integer in [0, {SEED_MAX}] (numpy's seed range)")
non_negative_number = number(0.0)
unit_interval = number(0.0, 1.0, high_open=True)


def device(text: str) -> str:
    """An argparse ``type``: ``cpu``, ``cuda``, ``cuda:N``, ``mps`` or ``auto``; ``mps`` only where torch has it."""
    if not DEVICE_PATTERN.fullmatch(text):
        raise argparse.ArgumentTypeError(f"expected cpu, cuda, cuda:N, mps or auto, got {text!r}")
    if text == "mps" and not th.backends.mps.is_available():
        raise argparse.ArgumentTypeError("mps: not available on this machine; expected cpu, cuda, cuda:N or auto")
    if text.startswith("cuda:") and th.cuda.is_available() and int(text[5:]) >= th.cuda.device_count():
        raise argparse.ArgumentTypeError(f"{text}: this machine has {th.cuda.device_count()} CUDA device(s)")
    return text


#: what ``--reward-scaling`` accepts (``none``: raw rewards)
REWARD_SCALINGS = ("minmax", "standardize", "none")


def reward_scaling(value: str) -> str | None:
    """The ``reward_scaling`` argument of the library for a ``--reward-scaling`` value."""
    return None if value == "none" else value


def add_run_options(p: argparse.ArgumentParser, result: str) -> None:
    """``--out``, ``--force``, ``--seed``, ``--device``, ``--no-progress`` and ``--verbose``."""
    p.add_argument("--out", type=Path, default=None,
                   help=f"run folder for {result}, progress.csv and tensorboard logs (default runs/<command>-<UTC time>)")
    p.add_argument("--force", action="store_true",
                   help=f"replace {result} (or another kind of run's result) in an existing --out, or start over from "
                        "a checkpoint of other settings (a checkpoint of the same settings is resumed)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--device", type=device, default="auto", help="cpu, cuda, cuda:N, mps or auto (default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--verbose", type=int, default=0, choices=(0, 1), help="1: print the logs to stdout too")


def default_out(out: Path | None, command: str) -> Path:
    """``out``, or ``runs/<command>-<UTC time>``."""
    if out is not None:
        return out
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{command}-{stamp}"
