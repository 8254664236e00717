"""Option value checks shared by the `pipeline` commands: a bad value stops at parse time (exit 2) with the
allowed range in the message, before anything is read or written."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

JPEG_QUALITY = 95  # ingest's JPEG quality (the CLI default; the DROID dry run projects sizes with the same)
# cache-vggt's value types and defaults (the DROID dry run projects with the same)
CACHE_DTYPES = ("int8", "bf16", "fp16")  # int8: per-token float32 scale (pipeline.cache_format)
CACHE_DTYPE = "bf16"
CACHE_RESOLUTION = 512  # token budget side; the official checkpoint's training resolution


def bounded(kind: type, low: float | None = None, high: float | None = None) -> Callable[[str], float]:
    """An argparse `type=` that parses `kind` (int or float) and requires low <= value <= high."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if kind is int else 'a number'}"
            ) from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if (low is not None and value < low) or (high is not None and value > high):
            span = (
                f"in [{low}, {high}]"
                if low is not None and high is not None
                else (f">= {low}" if low is not None else f"<= {high}")
            )
            raise argparse.ArgumentTypeError(f"{value} is out of range: must be {span}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def positive(kind: type) -> Callable[[str], float]:
    """> 0 for floats, >= 1 for ints."""
    if kind is int:
        return bounded(int, 1)

    def parse(text: str) -> float:
        value = bounded(float)(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{value} is out of range: must be > 0")
        return value

    parse.__name__ = "float"
    return parse
