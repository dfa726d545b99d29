"""ltbench's own exception types, in one place (as gymnasium's ``error.py``).

Bad user input raises one of these (or ``ValueError``, of which they are
subclasses), with a message that says what is wrong and what is valid.
``assert`` guards internal invariants only.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class LtbenchError(Exception):
    """Base class of every error ltbench raises on purpose."""


class UnknownNameError(LtbenchError, ValueError):
    """A task, policy, mode, hook or preset name that is not registered."""

    def __init__(self, kind: str, name: str, valid: Iterable[str], where: str = "") -> None:
        valid = sorted(valid)
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        place = f" for {where}" if where else ""
        super().__init__(f"unknown {kind} {name!r}{place}.{hint} Valid: {', '.join(valid)}")
        self.kind, self.name, self.valid = kind, name, valid


class ConfigError(LtbenchError, ValueError):
    """A malformed configuration; the message names the field that is wrong."""


class ActionError(LtbenchError, ValueError):
    """An action with the wrong shape or non-finite values."""


class DatasetError(LtbenchError):
    """A dataset that is missing, incomplete, or does not match what was asked."""
