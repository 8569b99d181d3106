"""Reads recorded MCAP logs back into numpy columns and event lists.

Files are read linearly with the mcap package's StreamReader (chunk CRCs checked), so a file
cut by a crash, without summary or footer, yields everything up to its last complete chunk.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from softarmd.recording.layout import CycleLayout, dtype_from_json
from softarmd.recording.log_file import CDR_LE_HEADER, CYCLE_TOPIC, EVENT_TOPIC, METADATA_NAME

# What a cut-off tail can raise inside the mcap reader: short reads, a partial compressed
# frame, a chunk whose CRC does not match.
_TRUNCATION_ERRORS = (
    McapError,
    struct.error,
    ValueError,
    EOFError,
    RuntimeError,
    zstandard.ZstdError,
)
_SEQ_RE = re.compile(r"^(?P<stem>.*)_(?P<seq>\d+)\.mcap$")


class LogFormatError(ValueError):
    """The file is readable but is not (or not a consistent) softarm recording."""


@dataclass
class RecordedLog:
    """Everything in a recording. `cycles` maps field name -> column (one row per cycle, in
    recording order) plus `log_time_ns`; keys ending in `_names` are the lookup tables that
    give the `state` / `controller` codes (and body indices) their names."""

    cycles: dict[str, np.ndarray]
    events: list[dict]
    files: list[Path]
    truncated: list[Path] = field(default_factory=list)  # ended without footer (crash, live)
    layout: CycleLayout | None = None
    metadata: list[dict[str, str]] = field(default_factory=list)
    bad_messages: int = 0  # cycle messages of the wrong size or encoding (skipped)


def log_files(path: Path | str) -> list[Path]:
    """The MCAP files of a recording, in recording order: one file, or a directory whose
    rotated files sort by recording start, then sequence number."""
    p = Path(path)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix == ".mcap" and f.is_file()]

        def key(f: Path) -> tuple[str, int, str]:
            m = _SEQ_RE.match(f.name)
            return (m["stem"], int(m["seq"]), f.name) if m else (f.stem, -1, f.name)

        return sorted(files, key=key)
    if p.is_file():
        return [p]
    raise FileNotFoundError(f"no recording at {p} (expected an .mcap file or a directory)")


def read_log(path: Path | str) -> RecordedLog:
    files = log_files(path)
    chunks: list[bytes] = []
    log_times: list[int] = []
    events: list[dict] = []
    metadata: list[dict[str, str]] = []
    truncated: list[Path] = []
    dtype: np.dtype | None = None
    layout: CycleLayout | None = None
    bad = 0
    for f in files:
        channels: dict[int, Channel] = {}
        size = -1
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh, validate_crcs=True).records:
                    if isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None:
                            continue
                        if ch.topic == CYCLE_TOPIC:
                            d = rec.data
                            if len(d) == size and d[:4] == CDR_LE_HEADER:
                                chunks.append(d)
                                log_times.append(rec.log_time)
                            else:
                                bad += 1
                        elif ch.topic == EVENT_TOPIC:
                            events.append(_decode_event(rec))
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                        if rec.topic == CYCLE_TOPIC:
                            d_this, l_this = _cycle_format(f, rec)
                            if dtype is None:
                                dtype, layout = d_this, l_this
                            elif d_this != dtype:
                                raise LogFormatError(
                                    f"{f}: cycle layout differs from earlier files of this "
                                    f"recording ({d_this} vs {dtype}); read the files one by one"
                                )
                            size = 4 + dtype.itemsize
                    elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                        metadata.append(dict(rec.metadata))
            except InvalidMagic as e:
                raise LogFormatError(f"{f}: not an MCAP file ({e})") from None
            except LogFormatError:
                raise
            except _TRUNCATION_ERRORS:
                truncated.append(f)
    cycles = _columns(chunks, log_times, dtype, layout)
    return RecordedLog(cycles, events, files, truncated, layout, metadata, bad)


def read_cycles(path: Path | str) -> dict[str, np.ndarray]:
    """Columns of every recorded cycle, stacked across rotated files in order."""
    return read_log(path).cycles


def read_events(path: Path | str) -> list[dict]:
    """Events in recording order: dicts with t_mono_ns, log_time_ns, kind, message, data."""
    return read_log(path).events


def _cycle_format(f: Path, ch: Channel) -> tuple[np.dtype, CycleLayout]:
    try:
        return dtype_from_json(ch.metadata["record_dtype"]), CycleLayout.from_json(
            ch.metadata["layout"]
        )
    except (KeyError, TypeError, ValueError) as e:
        raise LogFormatError(
            f"{f}: channel {ch.topic} lacks a valid record_dtype/layout ({e!r}); "
            "not written by softarmd.recording"
        ) from None


def _decode_event(msg: Message) -> dict:
    try:
        d = json.loads(msg.data)
    except ValueError:
        d = {"kind": "undecodable", "message": repr(msg.data[:200]), "data": {}}
    return {
        "t_mono_ns": d.get("t_mono_ns"),
        "log_time_ns": msg.log_time,
        "kind": d.get("kind", ""),
        "message": d.get("message", ""),
        "data": d.get("data", {}),
    }


def _columns(
    payloads: list[bytes],
    log_times: list[int],
    dtype: np.dtype | None,
    layout: CycleLayout | None,
) -> dict[str, np.ndarray]:
    if dtype is None or layout is None:
        return {}
    raw = b"".join(memoryview(p)[4:] for p in payloads)
    arr = np.frombuffer(raw, dtype=dtype)
    cols = {name: np.ascontiguousarray(arr[name]) for name in dtype.names}
    cols["log_time_ns"] = np.asarray(log_times, dtype=np.uint64)
    cols["state_names"] = np.asarray(layout.state_names)
    cols["controller_names"] = np.asarray(layout.controller_names)
    cols["body_names"] = np.asarray(layout.body_names)
    return cols
