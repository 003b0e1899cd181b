"""Recordings: every raw byte the gateway reads and every output it publishes, in MCAP.

- `mcap`: the file layout, `Recorder` (writer, kill -9 safe), `RecordingReader` / `read_recording` (reader).
- `replay`: a recording fed back through `core.GatewayCore`, the outputs compared with the recorded ones.
- `export`: a recording written as a drive in the interchange layout, or its outputs as a ROS 2 bag.
"""

from .export import export_drive, export_ros2_bag
from .mcap import (
    METADATA_NAME,
    RAW_ENCODING,
    Record,
    Recorder,
    RecordingReader,
    canonical,
    config_to_doc,
    not_a_recording,
    ns_to_t,
    read_metadata,
    read_recording,
    summarize,
    t_to_ns,
)
from .replay import DEFAULT_IGNORE, ReplayReport, replay

__all__ = [
    "DEFAULT_IGNORE",
    "METADATA_NAME",
    "RAW_ENCODING",
    "Record",
    "Recorder",
    "RecordingReader",
    "ReplayReport",
    "canonical",
    "config_to_doc",
    "export_drive",
    "export_ros2_bag",
    "not_a_recording",
    "ns_to_t",
    "read_metadata",
    "read_recording",
    "replay",
    "summarize",
    "t_to_ns",
]
