"""Valve CAN path timing: encode + send of setpoint frames, compiled codec vs cantools.

Run from the repository root:  python benchmarks/bench_can.py [--n 20000]
Target: encode + send of one setpoint frame <= 20 us median (python-can virtual bus with
one listener, i.e. the emulated node; on socketcan the send is a select + send syscall).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

DRAIN_EVERY = 256  # keep the listener queue short, outside the timed region
TARGET_US = 20.0


def _percentile(sorted_ns: list[int], q: float) -> float:
    return sorted_ns[min(len(sorted_ns) - 1, int(q * len(sorted_ns)))] / 1000.0


def _measure(fn: Callable[[], object], n: int, drain: Callable[[], None]) -> tuple[float, float]:
    for _ in range(min(n, 1000)):  # warm-up
        fn()
    drain()
    samples = []
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn()
        samples.append(clock() - t0)
        if i % DRAIN_EVERY == DRAIN_EVERY - 1:
            drain()
    drain()
    samples.sort()
    return statistics.median(samples) / 1000.0, _percentile(samples, 0.99)


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import can
    import numpy as np

    from drivers import protocol
    from drivers.crc8 import data_id_seed, frame_crc
    from drivers.feedback_decoder import crc_ok
    from drivers.setpoint_encoder import SetpointEncoder
    from drivers.valve_driver import ValveBusConfig, ValveDriver

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="timed iterations per case")
    args = ap.parse_args(argv)
    n = max(100, min(args.n, 1_000_000))

    channel = f"bench-can-{time.monotonic_ns()}"
    host = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)

    def drain() -> None:
        for _ in range(100_000):
            if listener.recv(0.0) is None:
                break

    db = protocol.load_database()
    ids = protocol.node_ids(1, 6)
    can_id = ids.setpoint[0]
    msg_def = db.get_message_by_name(protocol.SETPOINT_NAME.format(0))
    seed = data_id_seed(can_id)
    enc = SetpointEncoder(protocol.PRESSURE_LIMIT_BAR)
    values = [0.31, 0.72, 1.05, 0.0, 0.44, 1.19]
    buf = bytearray(8)
    msg = can.Message(arbitration_id=can_id, is_extended_id=False, data=bytearray(8))
    state = {"counter": 0}

    def compiled_encode() -> None:
        enc.encode_into(buf, values, 0, 6, 5, False, seed)

    def compiled_encode_send() -> None:
        c = state["counter"]
        enc.encode_into(msg.data, values, 0, 6, c, False, seed)
        host.send(msg, timeout=0.0)
        state["counter"] = (c + 1) & 0xF

    def cantools_encode_send(strict: bool) -> Callable[[], None]:
        def run() -> None:
            c = state["counter"]
            raw = {f"P{k}": enc.to_raw(v) for k, v in enumerate(values)}
            raw.update(AliveCounter=c, VentRequest=0, ReservedFlags=0)
            data = protocol.encode_reference(msg_def, raw, can_id, strict=strict)
            host.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=data),
                      timeout=0.0)
            state["counter"] = (c + 1) & 0xF
        return run

    def send_only() -> None:
        host.send(msg, timeout=0.0)

    driver = ValveDriver(ValveBusConfig(channel=channel, n_chambers=6), bus=host)
    pressures = np.array(values)

    def driver_write() -> None:
        driver.write(pressures, 0.2)

    fb_id = ids.feedback[0]
    fb_data = protocol.encode_reference(
        db.get_message_by_name(protocol.FEEDBACK_NAME.format(0)),
        {**{f"P{k}": 60 + k for k in range(6)}, "AliveCounter": 0, "Vented": 0,
         "ReservedFlags": 0}, fb_id)
    fb_seed = data_id_seed(fb_id)
    assert crc_ok(fb_data, fb_seed)

    cases = [
        ("compiled encode only (1 frame)", compiled_encode),
        ("virtual send only (1 frame, 1 listener)", send_only),
        ("compiled encode + send (1 frame)", compiled_encode_send),
        ("cantools strict encode + CRC + send (1 frame)", cantools_encode_send(True)),
        ("cantools non-strict encode + CRC + send (1 frame)", cantools_encode_send(False)),
        ("ValveDriver.write, 6 chambers (2 frames)", driver_write),
    ]
    print(f"python {platform.python_version()} on {platform.machine()}, "
          f"python-can {can.__version__}, n={n} per case")
    print(f"{'case':52s} {'median us':>10s} {'p99 us':>8s}")
    results = {}
    for name, fn in cases:
        med, p99 = _measure(fn, n, drain)
        results[name] = med
        print(f"{name:52s} {med:10.2f} {p99:8.2f}")

    # poll: one feedback frame queued before each timed poll (the send is not timed).
    node_bus = can.Bus(interface="virtual", channel=channel)
    fb_msg = can.Message(arbitration_id=fb_id, is_extended_id=False, data=fb_data)
    samples = []
    for i in range(n):
        fb_msg.data[6] = i & 0xF
        fb_msg.data[7] = 0  # refresh the CRC for the new counter
        fb_msg.data[7] = frame_crc(fb_id, fb_msg.data)
        node_bus.send(fb_msg)
        t0 = time.perf_counter_ns()
        driver.poll(i)
        samples.append(time.perf_counter_ns() - t0)
        drain()
    samples.sort()
    print(f"{'ValveDriver.poll, 1 feedback frame queued':52s} "
          f"{statistics.median(samples) / 1000:10.2f} {_percentile(samples, 0.99):8.2f}")
    assert driver.counters["feedback_frames"] == n, driver.counters

    verdict = results["compiled encode + send (1 frame)"]
    print(f"target: encode + send <= {TARGET_US:.0f} us median -> "
          f"{'met' if verdict <= TARGET_US else 'NOT met'} ({verdict:.2f} us)")
    for bus in (node_bus, listener, host):
        bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
