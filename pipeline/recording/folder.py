"""The cathtrack recording folder (``cathtrack-recording/1``): its reader and writer by one name.

The format lives in three modules: :mod:`~pipeline.recording.folder_layout` (file names and
shared checks), :mod:`~pipeline.recording.folder_reader` and
:mod:`~pipeline.recording.folder_writer`; the catheter's YAML form is
:mod:`~pipeline.recording.catheter_yaml`. This module keeps the names that code and
``recordings/README.md`` import from ``pipeline.recording.folder``.
"""

from pipeline.recording.catheter_yaml import SampledEI, catheter_from_dict, catheter_to_dict
from pipeline.recording.folder_layout import (
    BACKGROUND_PATTERN,
    BASE_COLUMNS,
    DEFAULT_T_WORLD_BASE,
    FORMAT_NAME,
    FORMAT_STRING,
    FORMAT_VERSION,
    GRADIENT_FORCE_COLUMNS,
    IMAGE_PATTERN,
    MASK_PATTERN,
    TRUTH_FILE,
)
from pipeline.recording.folder_reader import FORMAT, FolderRecording, open_folder_recording
from pipeline.recording.folder_writer import (
    RecordingWriter,
    png_params,
    write_mask_png,
    write_png,
    write_recording,
)

__all__ = [
    "BACKGROUND_PATTERN",
    "BASE_COLUMNS",
    "DEFAULT_T_WORLD_BASE",
    "FORMAT",
    "FORMAT_NAME",
    "FORMAT_STRING",
    "FORMAT_VERSION",
    "GRADIENT_FORCE_COLUMNS",
    "IMAGE_PATTERN",
    "MASK_PATTERN",
    "TRUTH_FILE",
    "FolderRecording",
    "RecordingWriter",
    "SampledEI",
    "catheter_from_dict",
    "catheter_to_dict",
    "open_folder_recording",
    "png_params",
    "write_mask_png",
    "write_png",
    "write_recording",
]
