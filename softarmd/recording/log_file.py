"""One MCAP file of a recording: header metadata, channels, and chunked, compressed messages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from softarmd.recording.foxglove import FoxgloveViews, schema_bytes
from softarmd.recording.layout import (
    CYCLE_SCHEMA_NAME,
    CycleLayout,
    cycle_schema,
    dtype_to_json,
    record_dtype,
)

# Topics: one source of truth for writer and reader.
CYCLE_TOPIC = "/softarm/cycle"
TF_TOPIC = "/softarm/tf"
TIP_TOPIC = "/softarm/tip"
TIP_DESIRED_TOPIC = "/softarm/tip_desired"
EVENT_TOPIC = "/softarm/events"
LOG_TOPIC = "/softarm/log"
METADATA_NAME = "softarm.recording"

EVENT_SCHEMA_NAME = "softarm.Event"
EVENT_SCHEMA = {
    "title": EVENT_SCHEMA_NAME,
    "description": "A non-periodic daemon event: state transition, fault, command, ...",
    "type": "object",
    "properties": {
        "t_mono_ns": {"type": "integer", "description": "CLOCK_MONOTONIC time [ns]"},
        "kind": {"type": "string"},
        "message": {"type": "string"},
        "data": {"type": "object"},
    },
}

CDR_LE_HEADER = b"\x00\x01\x00\x00"  # CDR encapsulation: plain CDR, little-endian
LOG_LEVEL_INFO, LOG_LEVEL_WARNING, LOG_LEVEL_ERROR = 2, 3, 4

COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class LogFile:
    """Appends cycles and events to a new MCAP file; `close()` writes the summary and index."""

    def __init__(
        self,
        path: Path,
        layout: CycleLayout,
        *,
        metadata: dict[str, str],
        chunk_bytes: int,
        compression: str,
        foxglove: bool,
    ) -> None:
        self.path = path
        self._fh = open(path, "xb")  # never overwrite an earlier recording
        try:
            self._w = Writer(
                self._fh, chunk_size=chunk_bytes, compression=COMPRESSIONS[compression]
            )
            self._w.start(profile="", library=f"softarmd; {LIBRARY_IDENTIFIER}")
            dtype = record_dtype(layout)
            self._itemsize = dtype.itemsize
            meta = {**metadata, "layout": layout.to_json(), "record_dtype": dtype_to_json(dtype)}
            self._w.add_metadata(METADATA_NAME, meta)
            cyc_schema = self._w.register_schema(
                CYCLE_SCHEMA_NAME, SchemaEncoding.ROS2, cycle_schema(layout).encode()
            )
            self._cycle = self._w.register_channel(
                CYCLE_TOPIC,
                MessageEncoding.CDR,
                cyc_schema,
                metadata={"layout": meta["layout"], "record_dtype": meta["record_dtype"]},
            )
            js = SchemaEncoding.JSONSchema
            ev_schema = self._w.register_schema(
                EVENT_SCHEMA_NAME, js, json.dumps(EVENT_SCHEMA).encode()
            )
            self._event = self._w.register_channel(EVENT_TOPIC, MessageEncoding.JSON, ev_schema)
            log_schema = self._w.register_schema("foxglove.Log", js, schema_bytes("foxglove.Log"))
            self._log = self._w.register_channel(LOG_TOPIC, MessageEncoding.JSON, log_schema)
            self._views = FoxgloveViews(layout) if foxglove else None
            if self._views is not None:
                tf = self._w.register_schema(
                    "foxglove.FrameTransforms", js, schema_bytes("foxglove.FrameTransforms")
                )
                pose = self._w.register_schema(
                    "foxglove.PoseInFrame", js, schema_bytes("foxglove.PoseInFrame")
                )
                self._tf = self._w.register_channel(TF_TOPIC, MessageEncoding.JSON, tf)
                self._tip = self._w.register_channel(TIP_TOPIC, MessageEncoding.JSON, pose)
                self._tip_d = self._w.register_channel(
                    TIP_DESIRED_TOPIC, MessageEncoding.JSON, pose
                )
        except BaseException:
            self._fh.close()
            raise
        self.cycles = 0

    @property
    def size_bytes(self) -> int:
        """Bytes handed to the OS or buffered for it; the open chunk is not counted."""
        return self._fh.tell()

    def write_cycles(
        self, recs: np.ndarray, log_time_ns: np.ndarray, views: np.ndarray | None
    ) -> None:
        """Appends a batch of records (structured array) with their MCAP log times; the
        Foxglove views go out for the records where the `views` mask is true."""
        raw = recs.tobytes()
        size = self._itemsize
        add = self._w.add_message
        times = log_time_ns.tolist()
        seqs = (recs["cycle"] & 0xFFFFFFFF).tolist()
        viz: list = [None] * len(times)
        if views is not None and self._views is not None and views.any():
            idx = np.flatnonzero(views)
            for j, v in zip(
                idx.tolist(), self._views.encode(recs[idx], log_time_ns[idx]), strict=True
            ):
                viz[j] = v
        for i, t in enumerate(times):
            payload = CDR_LE_HEADER + raw[i * size : (i + 1) * size]
            add(self._cycle, log_time=t, data=payload, publish_time=t, sequence=seqs[i])
            v = viz[i]
            if v is not None:
                tf, tip, tip_d = v
                if tf is not None:
                    add(self._tf, log_time=t, data=tf, publish_time=t)
                if tip is not None:
                    add(self._tip, log_time=t, data=tip, publish_time=t)
                if tip_d is not None:
                    add(self._tip_d, log_time=t, data=tip_d, publish_time=t)
        self.cycles += len(times)

    def write_event(
        self, t_mono_ns: int, log_time_ns: int, kind: str, message: str, data_json: str
    ) -> None:
        body = (
            f'{{"t_mono_ns":{t_mono_ns},"kind":{json.dumps(kind)},'
            f'"message":{json.dumps(message)},"data":{data_json}}}'
        )
        self._w.add_message(
            self._event, log_time=log_time_ns, data=body.encode(), publish_time=log_time_ns
        )
        low = kind.lower()
        level = (
            LOG_LEVEL_ERROR
            if "fault" in low or "error" in low
            else LOG_LEVEL_WARNING
            if "warn" in low
            else LOG_LEVEL_INFO
        )
        log = {
            "timestamp": {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000},
            "level": level,
            "message": f"[{kind}] {message}",
            "name": "softarmd",
            "file": "",
            "line": 0,
        }
        self._w.add_message(
            self._log, log_time=log_time_ns, data=json.dumps(log).encode(), publish_time=log_time_ns
        )

    def flush(self) -> None:
        """Ends the open chunk (so a crash loses at most what came after) and hands the
        bytes to the OS. Older mcap releases lack Writer.flush: then only full chunks go out."""
        flush = getattr(self._w, "flush", None)
        if flush is not None:
            flush()
        else:
            self._fh.flush()

    def push(self) -> None:
        """Hands already finished chunks to the OS (cheap when nothing is pending)."""
        self._fh.flush()

    def close(self) -> None:
        try:
            self._w.finish()
        finally:
            self._fh.close()
