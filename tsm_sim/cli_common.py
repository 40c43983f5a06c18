"""What every command line of the twin shares: exit codes, the parser, argument types, the progress bar.

Every tool (``tsm-sim``, ``tsm-monitor``, ``tsm-twin``, ``tsm-replay``, ``tsm-study``, ``tsm-calibrate``)
exits with the same codes, and refuses a bad option with one line on stderr and exit 2, no traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:
    from tqdm import tqdm

EXIT_OK = 0
EXIT_FAILED = 1  # the work could not be done (a node did not start, a service did not answer)
EXIT_BAD_INPUT = 2  # a bad option, scene, value or file: one line names it
EXIT_FAULT = 3  # the run ended in a numerical fault (lost particles)
EXIT_SIGNAL_BASE = 128  # + the signal's number: interrupted during the start-up

MESSAGE_CHARS = 400  # an error message longer than this is clipped (a 1 MB value is not echoed back)


def clip(text: str, limit: int = MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters, saying how much was left out."""
    text = str(text)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text) - limit} more characters)"


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that refuses a bad option with one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {clip(message)}\n")
        raise SystemExit(EXIT_BAD_INPUT)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{clip(text, 60)!r} is not a number") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{clip(text, 60)!r} is not an integer") from None


def finite_nonneg(text: str) -> float:
    """A finite number >= 0."""
    v = _number(text)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a finite number >= 0 is required")
    return v


def positive(text: str) -> float:
    """A finite number > 0."""
    v = _number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: a finite number > 0 is required")
    return v


def seconds(text: str) -> float:
    """A finite duration > 0 [s]."""
    v = _number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: a finite duration > 0 s is required")
    return v


def seed(text: str) -> int:
    """A random seed, 0 .. 2**31 - 1."""
    v = _integer(text)
    if not 0 <= v < 2**31:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed 0 .. 2147483647")
    return v


def count(text: str) -> int:
    """An integer >= 1."""
    v = _integer(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: an integer >= 1 is required")
    return v


def port(text: str) -> int:
    """A TCP port, 1 .. 65535."""
    v = _integer(text)
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a TCP port 1..65535 is required")
    return v


def progress(total: float | None, unit: str, enabled: bool = True, **tqdm_options: Any) -> tqdm | None:
    """A tqdm bar on stderr when stderr is a terminal and ``enabled``, else None (no bar in logs and pipes)."""
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, file=sys.stderr, dynamic_ncols=True, **tqdm_options)
