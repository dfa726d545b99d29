"""Argument types and the parser class every ``ltbench`` subcommand uses.

A leaf module (it imports nothing of ltbench), so that the modules that add
their own subcommands (the ``ltbench.cli`` modules and the leaderboard's) take
these from here, not from :mod:`ltbench.cli.main`, which imports them all.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import NoReturn, TypeVar

T = TypeVar("T")


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2, no usage dump)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """An argparse type: an integer of at least 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def csv_list(cast: Callable[[str], T]) -> Callable[[str], tuple[T, ...]]:
    """An argparse type: comma-separated values, each through ``cast``
    (empty entries dropped): ``csv_list(int)`` reads ``4,16,64``."""

    def parse(text: str) -> tuple[T, ...]:
        try:
            return tuple(cast(v.strip()) for v in text.split(",") if v.strip())
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from err

    return parse
