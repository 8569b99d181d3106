"""Zenoh wire timing: pose decode + validate, telemetry encoding, subscriber paths, loopback
latency, command RTT.

Run from the repository root:  python benchmarks/bench_wire.py [--n 20000]
Target: decode + validate of one pose sample <= 20 us median from Python.
Loopback figures use two sessions on tcp/127.0.0.1:<free port> (router + client).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import socket
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

TARGET_US = 20.0


def _percentile(sorted_ns: list[int], q: float) -> float:
    return sorted_ns[min(len(sorted_ns) - 1, int(q * len(sorted_ns)))] / 1000.0


def _measure(
    fn: Callable[[int], object], n: int, reset: Callable[[], None] | None = None
) -> tuple[float, float]:
    for i in range(min(n, 1000)):  # warm-up
        fn(i)
    if reset is not None:
        reset()  # e.g. forget the warm-up's sequence numbers, so timed samples are accepted
    samples = []
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        samples.append(clock() - t0)
    samples.sort()
    return statistics.median(samples) / 1000.0, _percentile(samples, 0.99)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _row(name: str, med_us: float, p99_us: float) -> None:
    print(f"{name:52s} {med_us:10.2f} {p99_us:9.2f}")


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import numpy as np
    import zenoh

    from sim_bus.mocap_publisher import MocapPublisher
    from softarmd.wire.codec import PoseDecoder, dumps, encode_pose, to_jsonable
    from softarmd.wire.commands import Reply, parse_command
    from softarmd.wire.keys import WireKeys
    from softarmd.wire.mocap import MocapSubscriber
    from softarmd.wire.rpc import CommandClient, CommandServer
    from softarmd.wire.session import CLIENT_CONFIG, DAEMON_CONFIG, open_session

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="timed iterations per CPU case")
    ap.add_argument("--frames", type=int, default=2000, help="loopback frames / commands")
    args = ap.parse_args(argv)
    n = max(100, min(args.n, 1_000_000))
    frames = max(50, min(args.frames, 100_000))

    keys = WireKeys()
    bodies = keys.bodies
    nb = len(bodies)
    t0 = time.time_ns()
    p = [0.0123456789, -0.0234567891, -0.2876543219]
    q = [0.9998476952, 0.0174524064, 0.0, 0.0]
    payloads = [encode_pose("seg1", i, t0, p, q) for i in range(n + 1000)]
    print(
        f"python {platform.python_version()} on {platform.machine()}, numpy {np.__version__}, "
        f"pose payload {len(payloads[0])} bytes, n={n} per CPU case"
    )
    print(f"{'case':52s} {'median us':>10s} {'p99 us':>9s}")

    med, p99 = _measure(lambda i: encode_pose("seg1", i, t0, p, q), n)
    _row("encode_pose (1 body)", med, p99)

    dec = PoseDecoder(bodies, stale_s=3600.0)
    rx = t0 + 1_000_000
    decode_med, decode_p99 = _measure(lambda i: dec.decode(payloads[i], rx, 1), n, dec.reset)
    _row("PoseDecoder.decode + validate (1 body, accepted)", decode_med, decode_p99)
    assert dec.accepted == n + min(n, 1000), dec.rejected

    # As the daemon decodes: with the jump bound of limits.mocap_speed_max_m_s.
    dec = PoseDecoder(bodies, stale_s=3600.0, speed_max_m_s=3.0)
    med, p99 = _measure(lambda i: dec.decode(payloads[i], rx, 1), n, dec.reset)
    _row("PoseDecoder.decode + validate + jump bound", med, p99)
    assert dec.accepted == n + min(n, 1000), dec.rejected

    bad = PoseDecoder(bodies)
    garbage = b'{"v":1,"body":"seg1","seq":"x"}'
    med, p99 = _measure(lambda i: bad.decode(garbage, rx, 1), n)
    _row("PoseDecoder.decode, rejected (schema)", med, p99)

    cmd_payload = b'{"v":1,"gains":{"Lambda":2.0,"alpha":0.7,"K_D":0.5}}'
    med, p99 = _measure(lambda i: parse_command("set_gains", cmd_payload), n)
    _row("parse_command set_gains (3 gains)", med, p99)

    # Outgoing telemetry: codec.dumps (orjson) vs the sanitiser it replaced (to_jsonable, then
    # the stdlib encoder), on the loop's snapshot (lists) and on the same dict with numpy arrays.
    def former_dumps(obj: dict) -> bytes:
        body = to_jsonable(obj)
        body["v"] = 1
        return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()

    rng = np.random.default_rng(0)
    tele_np = {
        "t": 1234.567, "state": "RUNNING", "controller": "AC", "tip_error_m": 0.0012,
        "x": rng.normal(size=3), "x_d": rng.normal(size=3), "q": rng.normal(size=4),
        "p_cmd_bar": rng.uniform(0, 1.2, 6), "p_meas_bar": np.append(rng.uniform(0, 1.2, 5),
                                                                     math.nan),
        "wake_latency_us": 41.5, "work_time_us": 180.25, "window_cycles": 50, "overruns": 3,
        "faults": [], "cycle": 123456, "trajectory": "circle-low", "trajectory_t": 12.5,
        "t_pub_ns": t0,
    }
    tele_lists = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in tele_np.items()}
    for label, tele in (("lists", tele_lists), ("numpy arrays", tele_np)):
        assert json.loads(dumps(tele)) == json.loads(former_dumps(tele))  # same JSON
        old_med, old_p99 = _measure(lambda i, t=tele: former_dumps(t), n)
        _row(f"telemetry, former sanitiser + json ({label})", old_med, old_p99)
        med, p99 = _measure(lambda i, t=tele: dumps(t), n)
        _row(f"telemetry, codec.dumps / orjson ({label}): {old_med / med:.0f}x", med, p99)

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    daemon = open_session(DAEMON_CONFIG, listen=[endpoint])
    client = open_session(CLIENT_CONFIG, connect=[endpoint])
    try:
        sub = MocapSubscriber(daemon, keys, bodies, stale_s=3600.0)

        class _Sample:  # what the callback reads of a zenoh.Sample
            def __init__(self, b: bytes) -> None:
                self.payload = zenoh.ZBytes(b)

        cb = sub._callback(1)  # the exact function Zenoh calls, fed without the network
        fake = [_Sample(encode_pose("seg1", i, t0, p, q)) for i in range(n)]
        med, p99 = _measure(lambda i: cb(fake[i]), n, sub.decoder.reset)
        _row("subscriber callback: decode + store (1 body)", med, p99)
        assert sub.decoder.accepted == n + min(n, 1000), sub.decoder.rejected

        pos, quat = np.zeros((nb, 3)), np.zeros((nb, 4))
        t_ns, seq, rxm = np.zeros(nb, np.int64), np.zeros(nb, np.int64), np.zeros(nb, np.int64)
        med, p99 = _measure(lambda i: sub.read_into(pos, quat, t_ns, seq), n)
        _row(f"MocapSubscriber.read_into ({nb} bodies)", med, p99)
        med, p99 = _measure(lambda i: sub.read_into(pos, quat, t_ns, seq, out_rx_mono_ns=rxm), n)
        _row(f"MocapSubscriber.read_into + rx times ({nb} bodies)", med, p99)
        sub.close()

        # Loopback: publish one frame, spin until the last body lands, record latency.
        sub = MocapSubscriber(daemon, keys, bodies, stale_s=1.0)
        pub = MocapPublisher(client, keys, bodies)
        P = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, -0.15], [0.02, 0.0, -0.3]])
        Q = np.tile([1.0, 0.0, 0.0, 0.0], (nb, 1))
        lat = np.zeros(nb, np.int64)
        deadline = time.monotonic() + 5.0
        while sub.received_counts().min() == 0 and time.monotonic() < deadline:
            pub.publish(P, Q, time.time_ns())
            time.sleep(0.002)
        tip_lat, frame_lat, lost = [], [], 0
        for _ in range(frames):
            want = pub.next_seq[-1]
            t_pub = time.monotonic_ns()
            pub.publish(P, Q, time.time_ns())
            spin_until = time.monotonic() + 0.1
            while time.monotonic() < spin_until:
                sub.read_into(pos, quat, t_ns, seq, out_rx_mono_ns=rxm, out_latency_ns=lat)
                if (seq >= want).all():
                    break
                # Poll like the control loop does, sleeping in between: a busy spin would hold
                # the GIL and delay the callback thread by up to the 5 ms switch interval.
                time.sleep(20e-6)
            else:
                lost += 1
                continue
            tip_lat.append(int(lat[-1]))
            frame_lat.append(int(rxm.max() - t_pub))
            time.sleep(0.002)  # ~500 Hz frame rate
        tip_lat.sort()
        frame_lat.sort()
        if tip_lat:
            _row(
                "loopback pose latency, last body (rx - t_source)",
                statistics.median(tip_lat) / 1e3,
                _percentile(tip_lat, 0.99),
            )
            _row(
                f"loopback full frame ({nb} puts) until last callback",
                statistics.median(frame_lat) / 1e3,
                _percentile(frame_lat, 0.99),
            )
        print(
            f"loopback frames: {frames}, not delivered within 100 ms: {lost}, "
            f"rejected: { {k: v for k, v in sub.decoder.rejected.items() if v} }"
        )
        pub.close()
        sub.close()

        server = CommandServer(daemon, keys, lambda cmd: Reply(True, "", {"state": "IDLE"}))
        cli = CommandClient(client, keys)
        rtt = []
        for _ in range(min(frames, 500)):
            t = time.perf_counter_ns()
            cli.call("status")
            rtt.append(time.perf_counter_ns() - t)
        rtt.sort()
        _row(
            "command round trip (status query -> reply)",
            statistics.median(rtt) / 1e3,
            _percentile(rtt, 0.99),
        )
        server.close()
    finally:
        client.close()
        daemon.close()

    print(
        f"target: pose decode + validate <= {TARGET_US:.0f} us median -> "
        f"{'met' if decode_med <= TARGET_US else 'NOT met'} ({decode_med:.2f} us)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
