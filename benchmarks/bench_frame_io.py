"""One control cycle's CAN I/O (ValveDriver.write + poll) through python-can's Message API and
through the driver's own frame I/O on python-can's socket (drivers/frame_io.py), same run.

    python benchmarks/bench_frame_io.py [--cycles 5000] [--sleep-us 1800]

On python-can's udp_multicast in a private network namespace this benchmark makes for itself
(it re-executes itself under `unshare -n`, as bench_loop does): the driver, and a node
stand-in bus that receives every frame and answers with one feedback frame every 5 cycles
(100 Hz at 500 Hz, the node's rate), sent outside the timed region. The variants: python-can's
Message API; frame_io with an empty receive ending in BlockingIOError (as it did), and with
its readiness poll; the last also refreshing the unchanged gripper setpoint every 5th cycle
(the daemon's setting at 500 Hz) instead of every cycle. Each variant runs hot
(cycles back to back) and after a sleep of --sleep-us before each cycle, as the loop sleeps
between cycles (its caches are colder then). The SocketCAN raw path needs a CAN kernel: the
vcan suite covers it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GROUP = "239.74.163.3"
FEEDBACK_EVERY = 5
VARIANTS = (  # (kind, label, gripper_every)
    ("python-can", "python-can Message API", 1),
    ("raw, EAGAIN", "frame_io, empty receive by exception", 1),
    ("raw", "frame_io, readiness poll", 1),
    ("raw", "frame_io, readiness poll, gripper every 5th", 5),
)


def measure(kind: str, cycles: int, sleep_s: float, gripper_every: int = 1) -> list[int]:
    from unittest import mock

    import can
    import numpy as np

    from drivers import protocol
    from drivers.frame_io import MessageIO, frame_io
    from drivers.valve_driver import ValveBusConfig, ValveDriver, open_bus

    # All open the bus through open_bus's check: refused outside a private namespace.
    # "raw, EAGAIN": frame_io without its readiness test, each empty receive raising.
    always = mock.patch("drivers.frame_io.readiness", lambda sock: lambda timeout: True)
    with mock.patch("drivers.valve_driver.frame_io", MessageIO if kind == "python-can"
                    else frame_io), always if kind == "raw, EAGAIN" else nullcontext():
        drv = ValveDriver(ValveBusConfig(interface="udp_multicast", channel=GROUP,
                                         gripper_every=gripper_every))
    node = open_bus("udp_multicast", GROUP)
    drv.node_reports_vented = False  # an active node: the gripper frame follows gripper_every
    fb_id = protocol.node_ids(1, 6).feedback[0]
    fb = can.Message(arbitration_id=fb_id, is_extended_id=False, data=bytes(8))
    p = np.full(6, 0.3)
    out = []
    clock = time.perf_counter_ns
    try:
        for i in range(cycles):
            if i % FEEDBACK_EVERY == 0:
                node.send(fb)
            while node.recv(0.0) is not None:  # the node takes what the driver sent
                pass
            if sleep_s > 0:
                time.sleep(sleep_s)
            t0 = clock()
            drv.write(p)
            drv.poll(i)
            out.append(clock() - t0)
    finally:
        drv.close()
        node.shutdown()
    return out


def stats(ns: list[int]) -> str:
    s = sorted(ns)
    p99 = s[int(0.99 * (len(s) - 1))]
    return f"median {statistics.median(s) / 1e3:6.1f}  p99 {p99 / 1e3:6.1f} us"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--sleep-us", type=float, default=1800.0)
    a = ap.parse_args()
    from bench_loop import _in_private_netns, _reexec_in_netns

    if not _in_private_netns():
        return _reexec_in_netns()
    print(f"CAN I/O of one cycle (ValveDriver.write + poll: a bank and the gripper frame out, a "
          f"feedback frame in "
          f"every {FEEDBACK_EVERY} cycles), udp_multicast in a private namespace, "
          f"{a.cycles} cycles each")
    for sleep_us in (0.0, a.sleep_us):
        when = "hot" if sleep_us == 0 else f"after {sleep_us:.0f} us asleep"
        for kind, label, every in VARIANTS:
            ns = measure(kind, a.cycles, sleep_us * 1e-6, every)
            print(f"  {when:22s} {label:44s} {stats(ns)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
