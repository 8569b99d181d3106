"""Recorder -> MCAP -> reader: values, schemas, rotation, back-pressure, drain, crash tails."""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import ReadDataStream, breakup_chunk

from softarmd.recording import (
    CYCLE_TOPIC,
    EVENT_TOPIC,
    LOG_TOPIC,
    TF_TOPIC,
    TIP_DESIRED_TOPIC,
    TIP_TOPIC,
    CycleLayout,
    LogFormatError,
    Recorder,
    log_files,
    read_cycles,
    read_events,
    read_log,
    record_dtype,
)
from softarmd.recording import log_file as log_file_module
from softarmd.recording.layout import cycle_schema

LAYOUT = CycleLayout(n_bodies=3, n_q=4, n_chambers=6, n_coeffs=12)
REPO = Path(__file__).resolve().parents[1]
WAIT_S = 20.0  # bound on every wait for the writer thread


def synthetic(layout: CycleLayout, n: int, seed: int = 0) -> np.ndarray:
    """n records with every field set to something distinct (and a few NaN floats)."""
    rng = np.random.default_rng(seed)
    recs = np.zeros(n, record_dtype(layout))
    t0 = 5_000_000_000
    recs["t_mono_ns"] = t0 + np.arange(n) * 2_000_000
    recs["cycle"] = np.arange(n)
    recs["wake_latency_ns"] = rng.integers(0, 500_000, n)
    recs["work_ns"] = rng.integers(0, 1_500_000, n)
    recs["overrun_count"] = np.arange(n) // 700
    for name in ("body_position", "q", "qd", "x", "x_d", "a_hat", "b_hat", "s"):
        recs[name] = rng.normal(0, 0.1, recs[name].shape)
    q = rng.normal(size=(n, layout.n_bodies, 4))
    recs["body_quat_xyzw"] = q / np.linalg.norm(q, axis=2, keepdims=True)
    recs["pressure_cmd_bar"] = rng.uniform(0, 1.2, (n, layout.n_chambers))
    recs["pressure_meas_bar"] = rng.uniform(0, 1.2, (n, layout.n_chambers))
    recs["preview_s"] = rng.uniform(0, 0.1, n)
    recs["fault_mask"] = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    recs["controller"] = rng.integers(0, len(layout.controller_names), n)
    recs["state"] = rng.integers(0, len(layout.state_names), n)
    if n > 9:
        recs["x"][7] = np.nan  # mocap dropout: no tip pose for Foxglove that cycle
        recs["q"][9, 0] = np.nan
    return recs


def fill(slot: np.void, src: np.void) -> None:
    for name in src.dtype.names:
        if name != "dropped_total":  # owned by the recorder
            slot[name] = src[name]


def feed(rec: Recorder, recs: np.ndarray) -> int:
    """Commits every record; returns how many slot() refused."""
    refused = 0
    for r in recs:
        s = rec.slot()
        if s is None:
            refused += 1
            continue
        fill(s, r)
        rec.commit()
    return refused


def wait_for(cond, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def assert_cycles_equal(cycles: dict[str, np.ndarray], recs: np.ndarray) -> None:
    for name in recs.dtype.names:
        if name != "dropped_total":
            np.testing.assert_array_equal(cycles[name], recs[name], err_msg=name)


def cdr_decode(schema: str, payload: bytes) -> dict[str, object]:
    """Independent CDR (XCDR1, little endian) decoder for the flat ros2msg schema: aligns each
    primitive to its size from the body start, as a ROS 2 / Foxglove decoder does."""
    assert payload[:4] == b"\x00\x01\x00\x00"
    body, off, out = payload[4:], 0, {}
    types = {"float64": "d", "int64": "q", "uint64": "Q", "uint32": "I", "uint8": "B"}
    for line in schema.splitlines():
        line = line.split("#")[0].strip()
        if not line or "=" in line:  # comments and constants
            continue
        typ, name = line.split()
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", typ)
        code = types[m[1]]
        size = struct.calcsize(code)
        count = int(m[2]) if m[2] else 1
        off = -(-off // size) * size
        vals = struct.unpack_from("<" + code * count, body, off)
        off += size * count
        out[name] = vals if m[2] else vals[0]
    assert off == len(body), "payload longer than the schema"
    return out


def test_2000_cycles_read_back_by_the_mcap_reader_with_equal_values(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 2000)
    with Recorder(tmp_path, LAYOUT) as rec:
        assert feed(rec, recs) == 0
    assert (rec.dropped, rec.written, rec.lost, rec.error) == (0, 2000, 0, None)
    [path] = rec.files
    assert re.fullmatch(r"softarm_\d{8}T\d{6}\.\d{3}Z_0000\.mcap", path.name)

    dtype = record_dtype(LAYOUT)
    with open(path, "rb") as f:  # indexed reading through the summary the writer left
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[k]: v for k, v in summary.statistics.channel_message_counts.items()}
        payloads, schema = [], None
        for sch, _ch, msg in reader.iter_messages(topics=[CYCLE_TOPIC]):
            schema = sch
            payloads.append(msg.data)
    assert counts[CYCLE_TOPIC] == 2000
    assert counts[TF_TOPIC] == counts[TIP_DESIRED_TOPIC] == 2000
    assert counts[TIP_TOPIC] == 1999  # the NaN tip is not sent as JSON
    assert schema.encoding == "ros2msg" and schema.name == "softarm_msgs/msg/Cycle"
    got = np.frombuffer(b"".join(p[4:] for p in payloads), dtype)
    for name in dtype.names:
        if name != "dropped_total":
            np.testing.assert_array_equal(got[name], recs[name], err_msg=name)
    assert not got["dropped_total"].any()

    # The payload is plain CDR for the schema in the file: what Foxglove decodes.
    dec = cdr_decode(schema.data.decode(), payloads[9])
    assert dec["cycle"] == 9 and dec["fault_mask"] == recs["fault_mask"][9]
    np.testing.assert_array_equal(dec["body_position"], recs["body_position"][9].ravel())
    np.testing.assert_array_equal(dec["q"], recs["q"][9])

    cycles = read_cycles(tmp_path)
    assert_cycles_equal(cycles, recs)
    assert list(cycles["state_names"]) == list(LAYOUT.state_names)


def test_foxglove_views_are_valid_json_matching_the_record(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 50)
    with Recorder(tmp_path, LAYOUT) as rec:
        feed(rec, recs)
    msgs: dict[str, list] = {}
    with open(rec.files[0], "rb") as f:
        for sch, ch, msg in make_reader(f).iter_messages():
            msgs.setdefault(ch.topic, []).append((sch.name, ch.message_encoding, msg))
    name, enc, msg = msgs[TF_TOPIC][3]
    assert (name, enc) == ("foxglove.FrameTransforms", "json")
    tf = json.loads(msg.data)["transforms"]
    assert [t["child_frame_id"] for t in tf] == ["base", "seg1", "seg2"]
    assert tf[2]["parent_frame_id"] == "world"
    r = recs[3]
    assert [tf[2]["translation"][k] for k in "xyz"] == pytest.approx(r["body_position"][2], 1e-8)
    assert [tf[1]["rotation"][k] for k in "xyzw"] == pytest.approx(r["body_quat_xyzw"][1], 1e-8)
    stamp = tf[0]["timestamp"]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == msg.log_time
    name, _, msg = msgs[TIP_DESIRED_TOPIC][3]
    pose = json.loads(msg.data)
    assert name == "foxglove.PoseInFrame" and pose["frame_id"] == "world"
    assert [pose["pose"]["position"][k] for k in "xyz"] == pytest.approx(r["x_d"], 1e-8)
    tip_cycles = [json.loads(m.data) for _, _, m in msgs[TIP_TOPIC]]
    assert len(tip_cycles) == 49  # cycle 7 has a NaN tip


def test_rotation_by_size_gives_several_files_that_read_cycles_stitches(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 2000, seed=1)
    rec = Recorder(tmp_path, LAYOUT, rotate_bytes=64 * 1024, chunk_bytes=8 * 1024, foxglove_every=0)
    rec.start()
    assert feed(rec, recs) == 0
    rec.close()
    assert len(rec.files) >= 5
    assert log_files(tmp_path) == rec.files  # name order is recording order
    seqs = [int(p.stem.rsplit("_", 1)[1]) for p in rec.files]
    assert seqs == list(range(len(seqs)))
    for p in rec.files:  # every rotated file was finished with its summary
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
    log = read_log(tmp_path)
    assert log.truncated == [] and len(log.metadata) == len(rec.files)
    assert_cycles_equal(log.cycles, recs)


def test_rotation_by_time_starts_a_new_file(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 300, seed=2)
    rec = Recorder(tmp_path, LAYOUT, rotate_s=0.05, poll_s=0.002)
    rec.start()
    feed(rec, recs[:100])
    wait_for(lambda: rec.written == 100, "first batch written")
    time.sleep(0.1)  # older than rotate_s: the next batch must go to a new file
    feed(rec, recs[100:])
    rec.close()
    assert len(rec.files) >= 2
    assert_cycles_equal(read_cycles(tmp_path), recs)


def test_stalled_writer_never_blocks_the_producer_and_drops_are_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    release = threading.Event()
    entered = threading.Event()
    original = log_file_module.LogFile.write_cycles

    def stalled(self, *args, **kwargs):
        entered.set()
        release.wait(WAIT_S)  # a disk that hangs
        return original(self, *args, **kwargs)

    monkeypatch.setattr(log_file_module.LogFile, "write_cycles", stalled)
    recs = synthetic(LAYOUT, 300, seed=3)
    rec = Recorder(tmp_path, LAYOUT, queue_len=64, poll_s=0.001)
    rec.start()
    feed(rec, recs[:1])
    wait_for(entered.is_set, "writer to stall")
    refused: list[int] = []
    producer = threading.Thread(target=lambda: refused.append(feed(rec, recs[1:200])))
    producer.start()
    producer.join(WAIT_S)
    assert not producer.is_alive(), "producer blocked on a stalled writer"
    assert refused == [199 - 63] and rec.dropped == 136  # 64 slots, all held by the writer
    assert rec.slot() is None and rec.dropped == 137
    rec.commit()  # after a refused slot: must not publish anything
    assert rec.queued == 64

    release.set()
    wait_for(lambda: rec.queued == 0, "writer to drain")
    assert feed(rec, recs[200:210]) == 0
    rec.close()
    cycles = read_cycles(tmp_path)
    np.testing.assert_array_equal(cycles["cycle"], np.r_[0:64, 200:210])
    np.testing.assert_array_equal(cycles["dropped_total"], [0] * 64 + [137] * 10)
    assert rec.written == 74


def test_producer_path_keeps_no_memory_per_cycle(tmp_path: Path) -> None:
    """slot() + commit() reuse preallocated records: no memory grows per cycle."""
    import tracemalloc

    rec = Recorder(tmp_path, LAYOUT, queue_len=256)  # writer not started: we consume by hand

    def cycles(k: int) -> None:
        for _ in range(k):
            rec.slot()
            rec.commit()
            rec._tail = rec._head

    cycles(300)  # every slot touched once
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        cycles(5000)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert now - before < 1024 and peak - before < 4096, (before, now, peak)


def test_close_drains_everything_committed(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 1500, seed=4)
    rec = Recorder(tmp_path, LAYOUT, poll_s=30.0)  # the writer would not wake on its own
    rec.start()
    rec.event("state", "ARMED -> RUNNING")
    feed(rec, recs)
    rec.close()
    assert rec.written == 1500 and rec.queued == 0
    log = read_log(tmp_path)
    assert log.truncated == []
    assert_cycles_equal(log.cycles, recs)
    assert [e["message"] for e in log.events] == ["ARMED -> RUNNING"]
    rec.close()  # idempotent
    assert rec.slot() is None


def test_close_without_start_still_writes(tmp_path: Path) -> None:
    recs = synthetic(LAYOUT, 10)
    rec = Recorder(tmp_path / "new" / "dir", LAYOUT)
    feed(rec, recs)
    rec.close()
    assert_cycles_equal(read_cycles(tmp_path / "new" / "dir"), recs)
    with pytest.raises(RuntimeError, match="closed"):
        rec.start()


def _chunk_cycle_counts(path: Path) -> list[tuple[int, int]]:
    """(end offset, cycle messages) of each chunk, from the file's own index."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        cyc = next(c.id for c in summary.channels.values() if c.topic == CYCLE_TOPIC)
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(f))
            n = sum(getattr(r, "channel_id", None) == cyc for r in breakup_chunk(chunk))
            out.append((ci.chunk_start_offset + ci.chunk_length, n))
    return out


@pytest.mark.parametrize("fraction", [0.0005, 0.37, 0.81, 0.9999])
def test_truncated_file_reads_up_to_its_last_complete_chunk(tmp_path: Path, fraction) -> None:
    recs = synthetic(LAYOUT, 1200, seed=5)
    src = tmp_path / "rec"
    with Recorder(src, LAYOUT, chunk_bytes=16 * 1024) as rec:
        rec.event("fault", "pressure sensor 3 timeout", {"mask": 8})
        feed(rec, recs)
    [full] = rec.files
    data = full.read_bytes()
    cut_at = int(len(data) * fraction)
    cut = tmp_path / "cut" / full.name
    cut.parent.mkdir()
    cut.write_bytes(data[:cut_at])

    expected = sum(n for end, n in _chunk_cycle_counts(full) if end <= cut_at)
    log = read_log(cut)
    assert log.truncated == [cut]
    got = len(log.cycles["cycle"]) if log.cycles else 0
    assert got == expected
    if got:
        assert_cycles_equal(log.cycles, recs[:got])


def test_crashed_process_leaves_a_readable_file(tmp_path: Path) -> None:
    """A writer killed without close(): no summary, yet every flushed chunk is there."""
    script = f"""
import os, sys, time
import numpy as np
sys.path.insert(0, {str(REPO)!r})
from softarmd.recording import CycleLayout, Recorder
rec = Recorder({str(tmp_path)!r}, CycleLayout(3, 4, 6, 12), flush_s=0.01, poll_s=0.002)
rec.start()
for i in range(3000):
    s = rec.slot()
    s["cycle"] = i
    s["x"] = (i, 0.0, 0.0)
    rec.commit()
    if i % 256 == 0:
        time.sleep(0.005)
deadline = time.monotonic() + 20
while rec.written < 3000 and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.2)  # > flush_s: the writer has ended the open chunk
os._exit(9)
"""
    res = subprocess.run([sys.executable, "-c", script], timeout=60, capture_output=True)
    assert res.returncode == 9, res.stderr.decode()
    log = read_log(tmp_path)
    assert len(log.truncated) == 1
    n = len(log.cycles["cycle"])
    assert n > 0
    np.testing.assert_array_equal(log.cycles["cycle"], np.arange(n))
    np.testing.assert_array_equal(log.cycles["x"][:, 0], np.arange(n))


def test_events_are_their_own_channel_and_survive_odd_data(tmp_path: Path) -> None:
    with Recorder(tmp_path, LAYOUT) as rec:
        rec.event("state", "IDLE -> ARMED", {"from": "IDLE", "to": "ARMED"})
        rec.event("fault", "tip pose lost", {"mask": np.uint32(4), "x": np.array([np.nan, 1.0])})
        rec.event("command", "gain kp", {1: object(), "nested": {"deep": [np.float64(2.5)]}})
        rec.event("info", "value", 5)  # not a dict: wrapped, not an error
        feed(rec, synthetic(LAYOUT, 5))
    events = read_events(tmp_path)
    assert [e["kind"] for e in events] == ["state", "fault", "command", "info"]
    assert events[1]["data"] == {"mask": 4, "x": [None, 1.0]}
    assert events[2]["data"]["nested"] == {"deep": [2.5]}
    assert events[2]["data"]["1"].startswith("<object")
    assert events[3]["data"] == {"value": 5}
    assert events[0]["t_mono_ns"] <= events[1]["t_mono_ns"]
    levels = {}
    with open(rec.files[0], "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=[LOG_TOPIC, EVENT_TOPIC]):
            if ch.topic == LOG_TOPIC:
                d = json.loads(msg.data)
                levels[d["message"]] = d["level"]
    assert levels["[fault] tip pose lost"] == 4 and levels["[state] IDLE -> ARMED"] == 2


def test_the_preview_horizon_is_a_cycle_field_nan_when_not_filled(tmp_path: Path) -> None:
    with Recorder(tmp_path, LAYOUT) as rec:
        for i, h in enumerate((0.02, 0.037, None)):
            s = rec.slot()
            s["cycle"] = i
            if h is not None:
                s["preview_s"] = h
            rec.commit()
    c = read_cycles(tmp_path)
    assert c["preview_s"][:2].tolist() == [0.02, 0.037] and np.isnan(c["preview_s"][2])
    assert "float64 preview_s  # " in cycle_schema(LAYOUT)


def test_event_queue_is_bounded(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, LAYOUT, max_events=3)
    for i in range(5):
        rec.event("info", f"e{i}")
    rec.close()
    assert rec.events_dropped == 2
    assert [e["message"] for e in read_events(tmp_path)] == ["e0", "e1", "e2"]
    rec.event("info", "after close")
    assert rec.events_dropped == 3


def test_io_error_is_reported_and_the_ring_keeps_draining(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(log_file_module.LogFile, "write_cycles", broken)
    rec = Recorder(tmp_path, LAYOUT, queue_len=16, poll_s=0.001)
    rec.start()
    feed(rec, synthetic(LAYOUT, 10))
    wait_for(lambda: rec.queued == 0, "ring drained despite the error")
    rec.close()
    assert rec.lost == 10 and rec.written == 0 and "No space left" in rec.error


def test_unexpected_writer_failure_is_reported_and_does_not_stop_draining(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def bug(self):
        raise RuntimeError("boom")

    monkeypatch.setattr(Recorder, "_ensure_file", bug)
    rec = Recorder(tmp_path, LAYOUT, queue_len=16, poll_s=0.001)
    rec.start()
    feed(rec, synthetic(LAYOUT, 12))
    wait_for(lambda: rec.queued == 0, "ring drained despite the failure")
    assert rec.writer_cpu_s() is not None  # thread still alive
    rec.close()
    assert rec.lost == 12 and "boom" in rec.error


def test_foreign_mcap_on_the_cycle_topic_is_a_format_error(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel(CYCLE_TOPIC, "json", sid)
        w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(LogFormatError, match="record_dtype"):
        read_cycles(path)


def test_bad_arguments_get_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="n_chambers"):
        CycleLayout(n_bodies=3, n_q=4, n_chambers=0, n_coeffs=1)
    with pytest.raises(ValueError, match="n_q"):
        CycleLayout(n_bodies=3, n_q=True, n_chambers=6, n_coeffs=1)
    with pytest.raises(ValueError, match="body_names"):
        CycleLayout(n_bodies=3, n_q=4, n_chambers=6, n_coeffs=1, body_names=("a", "b"))
    with pytest.raises(ValueError, match="state_names"):
        CycleLayout(3, 4, 6, 1, state_names=("A", "A"))
    with pytest.raises(ValueError, match="queue_len"):
        Recorder(tmp_path, LAYOUT, queue_len=0)
    with pytest.raises(ValueError, match="prefix"):
        Recorder(tmp_path, LAYOUT, prefix="../x")
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path, LAYOUT, compression="gzip")
    with pytest.raises(TypeError, match="CycleLayout"):
        Recorder(tmp_path, {"n_bodies": 3})
    rec = Recorder(tmp_path, LAYOUT)
    rec.commit()  # no slot taken: nothing happens
    assert rec.queued == 0
    not_mcap = tmp_path / "junk.mcap"
    not_mcap.write_bytes(b"definitely not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_cycles(not_mcap)
    with pytest.raises(FileNotFoundError, match="no recording"):
        read_cycles(tmp_path / "missing")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert read_log(empty).truncated == [empty] and read_cycles(empty) == {}


def test_reader_refuses_to_stitch_different_layouts(tmp_path: Path) -> None:
    other = CycleLayout(n_bodies=2, n_q=2, n_chambers=3, n_coeffs=4)
    with Recorder(tmp_path / "a", LAYOUT, prefix="a") as rec_a:
        feed(rec_a, synthetic(LAYOUT, 3))
    with Recorder(tmp_path / "b", other, prefix="b") as rec_b:
        feed(rec_b, synthetic(other, 3))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for p in rec_a.files + rec_b.files:
        shutil.copy(p, mixed / p.name)
    with pytest.raises(ValueError, match="layout differs"):
        read_cycles(mixed)


@settings(max_examples=25, deadline=None)
@given(
    n_bodies=st.integers(1, 5),
    n_q=st.integers(1, 9),
    n_chambers=st.integers(1, 12),
    n_coeffs=st.integers(1, 40),
    seed=st.integers(0, 2**16),
)
def test_record_bytes_are_cdr_of_the_generated_schema(n_bodies, n_q, n_chambers, n_coeffs, seed):
    layout = CycleLayout(n_bodies, n_q, n_chambers, n_coeffs)
    rec = synthetic(layout, 12, seed)[11]
    dec = cdr_decode(cycle_schema(layout), b"\x00\x01\x00\x00" + rec.tobytes())
    for name in rec.dtype.names:
        np.testing.assert_array_equal(np.reshape(dec[name], rec[name].shape), rec[name])
