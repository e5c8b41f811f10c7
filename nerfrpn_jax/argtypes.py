"""Range-checked argparse types, so a bad number is refused by the parser (exit 2, one line).

    parser.add_argument("--steps", type=argtypes.positive_int)
    parser.add_argument("--top-k", type=argtypes.count)            # >= 0
    parser.add_argument("--iou", type=argtypes.unit_float)         # in [0, 1]
    parser.add_argument("--scale", type=argtypes.float_range(0.05, 8.0))
"""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"found {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, found {text!r}")
    return value


def int_range(lo: int | None = None, hi: int | None = None):
    """An int type accepting lo <= value <= hi (either bound may be None)."""

    def parse(text: str) -> int:
        value = _number(text, int)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            bounds = (f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"in [{lo}, {hi}]")
            raise argparse.ArgumentTypeError(f"expected an integer {bounds}, found {value}")
        return value

    parse.__name__ = "integer"
    return parse


def float_range(lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """A float type accepting lo <= value <= hi (lo < value when ``lo_open``)."""

    def parse(text: str) -> float:
        value = _number(text, float)
        below = lo is not None and (value <= lo if lo_open else value < lo)
        if below or (hi is not None and value > hi):
            left = "(" if lo_open else "["
            bounds = (f"{'>' if lo_open else '>='} {lo:g}" if hi is None else f"<= {hi:g}" if lo is None
                      else f"in {left}{lo:g}, {hi:g}]")
            raise argparse.ArgumentTypeError(f"expected a number {bounds}, found {value:g}")
        return value

    parse.__name__ = "number"
    return parse


positive_int = int_range(1)
count = int_range(0)
unit_float = float_range(0.0, 1.0)
positive_float = float_range(0.0, lo_open=True)
