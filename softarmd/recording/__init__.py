"""MCAP recording of every control cycle, log reading, metrics and plots (docs/recording.md)."""

from softarmd.recording.layout import (
    CONTROLLER_NAMES,
    FIELD_NAMES,
    STATE_NAMES,
    CycleLayout,
    record_dtype,
)
from softarmd.recording.log_file import (
    CYCLE_TOPIC,
    EVENT_TOPIC,
    LOG_TOPIC,
    TF_TOPIC,
    TIP_DESIRED_TOPIC,
    TIP_TOPIC,
)
from softarmd.recording.reader import (
    LogFormatError,
    RecordedLog,
    log_files,
    read_cycles,
    read_events,
    read_log,
)
from softarmd.recording.recorder import Recorder

__all__ = [
    "CONTROLLER_NAMES",
    "CYCLE_TOPIC",
    "EVENT_TOPIC",
    "FIELD_NAMES",
    "LOG_TOPIC",
    "STATE_NAMES",
    "TF_TOPIC",
    "TIP_DESIRED_TOPIC",
    "TIP_TOPIC",
    "CycleLayout",
    "LogFormatError",
    "RecordedLog",
    "Recorder",
    "log_files",
    "read_cycles",
    "read_events",
    "read_log",
    "record_dtype",
]
