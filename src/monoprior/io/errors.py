"""Errors and warnings for bad input.

Every fault in user input raises :class:`InputError` with a one-line message that names the file and
what is wrong. The CLI prints ``error: <message>`` and exits with code 2, never a traceback.
Per-frame faults do not raise: readers skip the frame, warn with :class:`FrameSkippedWarning`, and
count it in ``PosedSequence.skipped``.
"""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad user input (a file, folder, option or value). ``str(e)`` is a single line."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{self.path}: {self.problem}" if self.path else self.problem)


class FrameSkippedWarning(UserWarning):
    """One frame of a sequence was skipped (unreadable file, invalid pose...)."""
