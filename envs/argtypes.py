"""Parsers of command-line values: a bad number or task name is a one-line usage error, not a traceback.

    p.add_argument("--worlds", type=int_at_least(1))        # "argument --worlds: must be >= 1, got 0"
    p.add_argument("--batch", type=int_list(1), default="1")  # "8,32,128" -> (8, 32, 128)
"""
from __future__ import annotations

import argparse
import math
from typing import Callable, Sequence


def _number(text: str, kind: type):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}, got {text!r}")


def int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """Parser of one integer in ``[lo, hi]`` (no upper bound if ``hi`` is None)."""
    def parse(text: str) -> int:
        v = _number(text, int)
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}" if hi is None
                                             else f"must be in [{lo}, {hi}], got {v}")
        return v
    parse.__name__ = f"int >= {lo}"
    return parse


def float_at_least(lo: float, strict: bool = False) -> Callable[[str], float]:
    """Parser of one finite float ``>= lo`` (``> lo`` if ``strict``)."""
    def parse(text: str) -> float:
        v = _number(text, float)
        if not math.isfinite(v) or not (v > lo if strict else v >= lo):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>' if strict else '>='} {lo}, got {text}")
        return v
    parse.__name__ = f"float >= {lo}"
    return parse


def int_list(lo: int) -> Callable[[str], tuple[int, ...]]:
    """Parser of a non-empty comma-separated list of integers, each ``>= lo`` (e.g. ``"8,32,128"``)."""
    one = int_at_least(lo)

    def parse(text: str) -> tuple[int, ...]:
        parts = [p.strip() for p in text.split(",") if p.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"must be a comma-separated list of integers >= {lo}, got {text!r}")
        return tuple(one(p) for p in parts)
    parse.__name__ = f"list of int >= {lo}"
    return parse


def task_names(spec: str | Sequence[str], known: Sequence[str]) -> list[str]:
    """Names from ``"all"`` (every name of ``known``, in its order), a comma-separated string or a list.

    ``known``: the implemented tasks (``envs.TASKS``). Raises ValueError naming every unknown one.
    """
    known = list(known)
    if isinstance(spec, str):
        names = known if spec.strip() == "all" else [t.strip() for t in spec.split(",") if t.strip()]
    else:
        names = list(spec)
    if not names:
        raise ValueError("no tasks given")
    unknown = [t for t in names if t not in known]
    if unknown:
        raise ValueError(f"unknown or unimplemented tasks {unknown}; implemented: {sorted(known)}")
    return names


def parsed_tasks(parser: argparse.ArgumentParser, spec: str | Sequence[str], known: Sequence[str]) -> list[str]:
    """:func:`task_names`, an unknown task being ``parser``'s usage error (exit 2)."""
    try:
        return task_names(spec, known)
    except ValueError as e:
        parser.error(str(e))
