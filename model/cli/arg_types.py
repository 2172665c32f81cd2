"""argparse types of the reachcast commands: a bad value is a usage error that names the option, not a stack trace
or a diverging run. Each names the Python type it returns (``reachcast build`` checks a recipe's values by it)."""

from __future__ import annotations

import argparse
import math


def parse_bool(text: str) -> bool:
    if text.lower() in ("true", "1", "yes", "on"):
        return True
    if text.lower() in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _integer(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {text}")
    return value


def _number(text: str, low: float, low_allowed: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < low or (value == low and not low_allowed):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if low_allowed else '>'} {low:g}, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return _integer(text, 0)


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _integer(text, 1)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return _number(text, 0.0, True)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _number(text, 0.0, False)


def share(text: str) -> float:
    """A number in [0, 1]."""
    value = non_negative_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value
