"""Full runs on real SocketCAN: the daemon and the virtual plant as separate processes.

The circle and the star at the paper's high speed, tracked by the daemon over vcan and
loopback Zenoh, give the same order of tip error in the daemon's MCAP log as the in-process
simulation of the same case; and a payload added during a hold is adapted to (the cases are
in tracking_cases.py; the namespace rig runs them too, test_netns_tracking.py).

Closed-loop figures mean something only when the plant and the loop keep real time. The
emulated guest cannot (its software floating point makes one 4 ms plant step cost more than
4 ms; docs/integration.md): the cases are marked `realtime`, which the guest deselects, and a
host whose rig measures slower than real time ends them as xfail with the measured pace.
"""

from __future__ import annotations

import os

import pytest

from .procs import Rig, RigTiming, log_root
from .tracking_cases import (
    Thresholds,
    payload_added_mid_hold_is_adapted_to,
    tracks_like_the_offline_simulation,
)

pytestmark = pytest.mark.vcan

THRESHOLDS = Thresholds()  # factor 3 or +1 cm; payload: 2x disturbed, back within 1.5x/2x


@pytest.fixture(scope="module")
def rig(vcan_channel: str, io_timeout_s: float, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("tracking")
    # The guest cannot track (see require_realtime): there the arm only hangs at rest.
    r = Rig(channel=vcan_channel, timing=RigTiming.current(moving=False),
            io_timeout_s=io_timeout_s,
            workdir=workdir, log_dir=log_root(workdir) / "tracking",
            prefix=f"softarm/vcan-tracking-{os.getpid()}")
    try:
        r.start()
        r.measure_pace()
        print(f"tracking rig: {r.pace.describe()}")
        yield r
    finally:
        r.close()


@pytest.mark.realtime  # deselected in the emulated guest, see .ci/vcan/in-guest
def test_circle_and_star_track_like_the_offline_simulation(rig: Rig) -> None:
    tracks_like_the_offline_simulation(rig, THRESHOLDS)


@pytest.mark.realtime  # deselected in the emulated guest, see .ci/vcan/in-guest
def test_payload_added_mid_hold_is_adapted_to(rig: Rig) -> None:
    payload_added_mid_hold_is_adapted_to(rig, THRESHOLDS)
