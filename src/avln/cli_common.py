"""Argument pieces every avln command shares: the default world, list and key=value parsers.

Kept apart from ``avln.commands`` so that ``avln.agent``, ``avln.continuous`` and the benchmarks can
use them without importing the command modules.
"""

from __future__ import annotations

import argparse

#: where ``avln world build`` / ``avln demo`` put the embedded world, and where every command looks
DEFAULT_WORLD = "worlds/default"


def add_world_argument(p: argparse.ArgumentParser, help: str = "embedded world directory (avln world build)") -> None:
    p.add_argument("--world", default=DEFAULT_WORLD, help=help)


def floats(text: str) -> tuple[float, ...]:
    """``0.7,0.8`` -> (0.7, 0.8)."""
    return tuple(float(v) for v in text.split(",") if v.strip())


def ints(text: str) -> tuple[int, ...]:
    """``1,3`` or ranges ``1..6`` (inclusive) -> a tuple of ints."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if ".." in part:
            lo, hi = part.split("..")
            out += list(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    return tuple(out)


def strs(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def key_value(text: str) -> tuple[str, str]:
    """``key=value`` (for repeatable ``--*-option`` flags)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip(), value.strip()
