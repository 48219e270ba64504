"""Recordings: one small reader Protocol and a fixed registry of formats.

``open_recording(path)`` asks each format of :data:`FORMATS`, in order, whether it can read
``path`` and opens it with the first that can; there is no ``hasattr`` probing.
"""

from pipeline.recording.base import RecordingFormat, RecordingReader, RecordingSource
from pipeline.recording.folder_writer import RecordingWriter, write_recording
from pipeline.recording.registry import FORMATS, get_format, open_recording

__all__ = [
    "FORMATS",
    "RecordingFormat",
    "RecordingReader",
    "RecordingSource",
    "RecordingWriter",
    "get_format",
    "open_recording",
    "write_recording",
]
