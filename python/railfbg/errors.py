"""The root of every railfbg exception, and the exceptions the compiled core raises.

``except RailfbgError`` catches whatever railfbg itself raised about bad input or a failed part,
and nothing from a bug (a ``TypeError`` from a wrong call stays a ``TypeError``). Each package's
errors derive from :class:`RailfbgError` and, where callers already catch a builtin
(``ValueError`` for bad input, ``RuntimeError`` for a failed thread), from that builtin too.

The core's exceptions (``FrameError``, ``CalibrationError``, ``EngineError``, ``EndOfStream``) are
defined here rather than in Rust: pyo3's ``create_exception!`` takes one base class, and these
need two. ``railfbg._core`` raises these very classes (``_core.FrameError is errors.FrameError``).
This module imports nothing from railfbg, so the core can import it while it loads.
"""

from __future__ import annotations

__all__ = [
    "CalibrationError",
    "CommandError",
    "EndOfStream",
    "EngineError",
    "FrameError",
    "RailfbgError",
    "UsageError",
]


class RailfbgError(Exception):
    """The root of every exception railfbg raises on purpose."""


class CommandError(RailfbgError):
    """A user-facing failure of a ``railfbg`` subcommand: printed as one line, exit status 1."""

    status = 1


class UsageError(CommandError):
    """A bad option value found after parsing: printed as one line, exit status 2."""

    status = 2


class FrameError(RailfbgError, ValueError):
    """A damaged, truncated or malformed frame or capture file (the message says where)."""


class CalibrationError(RailfbgError, ValueError):
    """An invalid calibration (the message names the field)."""


class EngineError(RailfbgError, RuntimeError):
    """An engine thread failed (the message says which and why)."""


class EndOfStream(RailfbgError):
    """The engine's stream has ended and every block has been handed out (not a fault: the
    end of a capture; a ``RailfbgError`` so that one ``except`` covers everything the core
    raises)."""
