"""Frames, sequences, readers for recorded formats, synthetic worlds and corruptions.

``open_sequence(path_or_uri, **options)`` is the entry point: a folder of a supported format
(7-Scenes/3DMatch, TUM RGB-D, Replica, SemanticKITTI) or ``synthetic://paper``,
``synthetic://room``, ``synthetic://street-lidar``.
"""

from .corruptions import (
    CORRUPTIONS,
    BurstCorruptedSequence,
    CorruptedSequence,
    FrameRange,
    corrupt,
    parse_frame_range,
)
from .frame import BaseSequence, DatasetError, Frame, Sequence
from .registry import READERS, SYNTHETIC, guess_format, open_sequence, register

__all__ = [
    "CORRUPTIONS",
    "READERS",
    "SYNTHETIC",
    "BaseSequence",
    "BurstCorruptedSequence",
    "CorruptedSequence",
    "DatasetError",
    "Frame",
    "FrameRange",
    "Sequence",
    "corrupt",
    "guess_format",
    "open_sequence",
    "parse_frame_range",
    "register",
]
