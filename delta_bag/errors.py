"""Named errors of the bag tools; every one carries a one-line message for the user.

The command-line tools (``delta_recorder``, ``delta_analyze``, ``delta_replay``) print
``<tool>: error: <message>`` on stderr and exit with :data:`EXIT_BAD_INPUT` for any
:class:`BagError`, never a traceback. No rclpy import here.
"""

from __future__ import annotations

import sys

#: Exit status of the tools for bad input (missing, empty, corrupt or foreign bag).
EXIT_BAD_INPUT = 2
#: Exit status of the recorder for a failure while recording (disk full, I/O error).
EXIT_RECORD_FAILED = 1


def one_line(text: object) -> str:
    """``text`` as one line: newlines folded, long messages shortened."""
    line = " ".join(str(text).split())
    return line if len(line) <= 400 else line[:397] + "..."


class BagError(Exception):
    """Base of every error about a bag; ``str(err)`` is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


class BagNotFoundError(BagError):
    """The path does not exist or is not a bag folder / storage file."""


class BagFormatError(BagError):
    """The bag is unreadable: empty, truncated, corrupt, or its metadata is broken."""


class UnclosedBagError(BagFormatError):
    """The bag was never closed (recorder killed): no ``metadata.yaml``; recoverable."""


class MissingTopicError(BagError):
    """A topic the tool needs is not in the bag (or has no messages)."""


class WrongTypeError(BagError):
    """A topic holds another message type than expected, or its data does not decode."""


class ForeignRobotError(BagError):
    """The bag was recorded on another robot (joint names or count do not match)."""


class RecorderError(BagError):
    """The recorder cannot create or write its bag (exists, unwritable folder, disk full)."""


def bad_input(prog: str, doing: str, exc: BaseException, debug: bool) -> int:
    """In a tool's ``except`` block: the one stderr line for ``exc`` (a :class:`BagError`
    as it is, anything else as ``cannot <doing>: <type>: <message>``, never a traceback)
    and :data:`EXIT_BAD_INPUT`; ``debug``: re-raise instead."""
    if debug:
        raise exc
    if isinstance(exc, BagError):
        print(f"{prog}: error: {exc}", file=sys.stderr)
    else:
        print(f"{prog}: error: cannot {doing}: {type(exc).__name__}: {one_line(exc)}",
              file=sys.stderr)
    return EXIT_BAD_INPUT
