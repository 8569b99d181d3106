"""The closed loop across processes at 500 Hz on hosts without vcan0, in every CI run.

Daemon and virtual plant are separate processes inside a private network namespace the test
makes itself (netns_bus.py: `unshare -n`, or `unshare -rn` without root; `lo` only), CAN on
python-can's `udp_multicast` there, Zenoh on a Unix socket the test reaches from outside. On
that rig, at the product's 500 Hz (limits on lateness relaxed, RigTiming.netns()):

- circle and star at high speed track like the offline simulation (tracking_cases.py);
- a payload added mid-hold is adapted to;
- a CAN flood (error frames, unknown IDs) costs the loop little of its rate: the rate-ratio
  case the emulated vcan guest cannot give (test_vcan_faults.py asserts the rest there).

Marked `netns` (deselected by default; .ci/test-suite runs them, where a skip, an xfail or a
pace below real time is a failure). The rig must keep real time here, so a slow pace fails
with its measured figures rather than ending as xfail.
"""

from __future__ import annotations

import os
import re
import select
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from .netns_bus import GROUP, NetnsBus, NetnsError, flood_argv
from .procs import Rig, RigTiming, go_active, log_root, wait_until
from .tracking_cases import (
    Thresholds,
    payload_added_mid_hold_is_adapted_to,
    tracks_like_the_offline_simulation,
)

pytestmark = pytest.mark.netns

# Tighter than the vcan rig's +1 cm. Measured here (docs/integration.md): with AC Lambda 6.3
# circle mean / RMS 0.15-0.16 / 0.17-0.18 cm (offline 0.06 / 0.06), star 0.12-0.13 / 0.15-0.16
# (0.11 / 0.12); with Lambda 10 on the measured tip circle 0.58 / 0.62 (offline 0.19 / 0.21).
# The payload case keeps the shared defaults.
THRESHOLDS = Thresholds(factor=3.0, slack_cm=0.5)
FLOOD_WINDOW_S = 5.0
# A quarter of the SocketCAN rig's flood: every udp_multicast frame is unpacked in Python by
# each bus, the plant's emulated node included (measured: at 1000 + 4000/s the plant, not the
# daemon, fell behind and its node vented).
FLOOD_ERROR_HZ, FLOOD_UNKNOWN_HZ = 250.0, 1000.0
FLOOD_RATE_RATIO = 0.85  # loop rate during the flood / before (2 shared cores)


@pytest.fixture(scope="module")
def netns_bus(io_timeout_s: float):
    bus = NetnsBus(io_timeout_s)
    try:
        bus.start()
    except NetnsError as e:
        pytest.skip(f"no private network namespace here ({e}); CI fails on this skip")
    try:
        yield bus
    finally:
        bus.close()


@contextmanager
def running_rig(netns_bus: NetnsBus, io_timeout_s: float, workdir: Path, name: str,
                daemon_overrides: dict | None = None) -> Iterator[Rig]:
    """Daemon and plant started in `netns_bus`, their pace measured; closed on exit."""
    r = Rig(channel=GROUP, timing=RigTiming.netns(), io_timeout_s=io_timeout_s,
            workdir=workdir, log_dir=log_root(workdir) / name,
            prefix=f"softarm/{name}-{os.getpid()}", netns=netns_bus,
            daemon_overrides=daemon_overrides or {})
    try:
        r.start()
        r.measure_pace()
        print(f"{name} rig: {r.pace.describe()}")
        yield r
    finally:
        r.close()


@pytest.fixture(scope="module")
def rig(netns_bus: NetnsBus, io_timeout_s: float, tmp_path_factory):
    with running_rig(netns_bus, io_timeout_s, tmp_path_factory.mktemp("netns"), "netns") as r:
        yield r


def require_pace(rig: Rig) -> None:
    """This rig exists to keep real time: measured again before each case, failing if not."""
    pace = rig.measure_pace()
    assert pace.realtime, f"the namespace rig must keep real time; {pace.describe()}"


def test_daemon_and_plant_share_only_the_namespaces_bus(rig: Rig, netns_bus: NetnsBus) -> None:
    # Both children are in the namespace, whose only interface is lo; the test is not.
    own = os.readlink("/proc/self/ns/net")
    for child in (rig.daemon, rig.plant):
        assert os.readlink(f"/proc/{child.pid}/ns/net") == os.readlink(
            f"/proc/{netns_bus.pid}/ns/net") != own
    out = netns_bus.run(["ip", "-o", "link", "show"], timeout_s=rig.io_timeout_s)
    assert [ln.split(":")[1].strip() for ln in out.stdout.splitlines()] == ["lo"], out.stdout
    st = rig.status()
    assert st["valve_counters"]["heartbeats"] > 0 and st["faults"] == [], st


def test_circle_and_star_track_like_the_offline_simulation(rig: Rig) -> None:
    require_pace(rig)
    tracks_like_the_offline_simulation(rig, THRESHOLDS)


def test_payload_added_mid_hold_is_adapted_to(rig: Rig) -> None:
    require_pace(rig)
    payload_added_mid_hold_is_adapted_to(rig, THRESHOLDS)


def test_can_flood_keeps_the_loop_rate(rig: Rig, netns_bus: NetnsBus) -> None:
    require_pace(rig)
    state = go_active(rig)
    assert state == "RUNNING"
    before, n_before = rig.cycle_rate_hz(FLOOD_WINDOW_S)
    vc0 = rig.status()["valve_counters"]
    flood = subprocess.Popen(
        netns_bus.wrap(flood_argv(FLOOD_ERROR_HZ, FLOOD_UNKNOWN_HZ, FLOOD_WINDOW_S + 3.0)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Measured once it sends: a loaded host can take seconds to import python-can.
        ready, _, _ = select.select([flood.stdout], [], [], rig.io_timeout_s)
        assert ready and flood.stdout.readline().strip() == "flood ready", flood.poll()
        time.sleep(0.5)
        during, n_during = rig.cycle_rate_hz(FLOOD_WINDOW_S)
        out, err = flood.communicate(timeout=rig.io_timeout_s)
    finally:
        if flood.poll() is None:
            flood.kill()
            flood.wait()
    assert flood.returncode == 0, err
    sent = {k: int(re.search(rf"sent_{k}=(\d+)", out).group(1)) for k in ("error", "unknown")}

    def counted() -> dict[str, int]:
        vc = rig.status()["valve_counters"]
        return {k: vc[k] - vc0[k] for k in ("error_frames", "unknown_frames", "rx_backlog")}

    seen = wait_until(lambda: (c := counted())["error_frames"] >= sent["error"]
                      and c["unknown_frames"] >= sent["unknown"] and c,
                      rig.io_timeout_s, poll_s=0.2) or counted()
    st = rig.status()
    text = (f"netns CAN flood ({FLOOD_ERROR_HZ:g} error + {FLOOD_UNKNOWN_HZ:g} unknown-ID "
            f"frames/s, sent {sent}) from {state}: loop {before:.1f} cycles/s before, "
            f"{during:.1f} during (ratio {during / before:.3f}; {n_before}/{n_during} "
            f"telemetry samples); daemon counted {seen}; state {st['state']} {st['faults']}")
    print(text)
    assert seen["error_frames"] == sent["error"], text
    assert seen["unknown_frames"] == sent["unknown"], text
    assert st["state"] == state and st["faults"] == [], text
    assert n_before >= 2 and n_during >= 2, text
    assert seen["rx_backlog"] == 0, text
    assert during >= FLOOD_RATE_RATIO * before, text
    rig.recover()


def test_mocap_freeze_is_a_fault(rig: Rig) -> None:
    """A frozen feed trips MOCAP_FROZEN before staleness does. The emulated vcan guest cannot
    race the two fairly (test_vcan_faults: `realtime` there). Last in the suite: a fault-injected
    rig is followed by no other module."""
    from .test_vcan_faults import check_mocap_freeze

    check_mocap_freeze(rig)
