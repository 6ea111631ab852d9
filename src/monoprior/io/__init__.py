"""Readers, writers and frame selection. See :mod:`.sequence` for the in-memory representation."""

from .errors import FrameSkippedWarning, InputError
from .sequence import Frame, FrameRecord, PosedSequence, frame_id_from_path

__all__ = ["Frame", "FrameRecord", "FrameSkippedWarning", "InputError", "PosedSequence", "frame_id_from_path"]
