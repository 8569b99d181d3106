"""Faults the emulated guest cannot race fairly, on the netns rig at 500 Hz on the host.

A frozen mocap feed must trip MOCAP_FROZEN before staleness does: in the vcan guest, stalls of
seconds make staleness or the node's heartbeat trip first (test_vcan_faults, marked realtime
there), so the check runs here too, on the host's own clock.
"""

from __future__ import annotations

import pytest

from .procs import Rig
from .test_netns_tracking import netns_bus, rig  # noqa: F401 (this module's own rig)
from .test_vcan_faults import check_mocap_freeze

pytestmark = pytest.mark.netns


def test_mocap_freeze_is_a_fault(rig: Rig) -> None:  # noqa: F811
    check_mocap_freeze(rig)
