"""The daemon's real-time core killed under a live, RUNNING daemon (netns rig, docs/realtime.md).

Nothing sends setpoints any more, so the node vents on its own watchdog (reason TIMEOUT) and
the chambers exhaust; the companion stays up and reports the core as dead: FAULT with
CORE_DEAD in status, a fault event on the wire.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from softarmd.daemon.core import CORE_COMM

from .procs import Rig, go_active, wait_until
from .test_netns_tracking import netns_bus, rig  # noqa: F401 (this module's own rig)

pytestmark = pytest.mark.netns


def core_pid(daemon_pid: int) -> int | None:
    """The daemon's child named softarmd-core."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        comm = text[text.index("(") + 1:text.rindex(")")]
        ppid = int(text[text.rindex(")") + 2:].split()[1])
        if ppid == daemon_pid and comm == CORE_COMM.decode():
            return int(stat.parent.name)
    return None


def test_a_killed_core_leaves_the_node_to_its_watchdog_and_is_reported(
        rig: Rig) -> None:  # noqa: F811
    state = go_active(rig)
    pid = wait_until(lambda: core_pid(rig.daemon.proc.pid), rig.io_timeout_s)
    assert pid, "no softarmd-core child under the daemon"
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    node = wait_until(lambda: (n := rig.plant_status()["node"])["state"] == "VENTED" and n,
                      rig.io_timeout_s, poll_s=0.05)
    t_vented = time.monotonic()
    assert node and node["vent_reason"] == "TIMEOUT", node
    st = rig.wait_state("FAULT")
    assert "CORE_DEAD" in st["faults"], st
    events = rig.telemetry.events_since(t_kill)
    assert any(e.get("kind") == "fault" and "real-time core died" in e.get("message", "")
               for e in events), events
    assert rig.daemon.alive()  # the companion stays, to report it
    empty = wait_until(lambda: max(rig.plant_status()["pressures_bar"]) < 0.02,
                       rig.io_timeout_s, poll_s=0.2)
    assert empty, rig.plant_status()["pressures_bar"]
    print(f"core killed from {state}: node VENTED (TIMEOUT) within {t_vented - t_kill:.3f} s "
          f"(watchdog {rig.timing.node_watchdog_s} s, polled every 0.05 s); daemon "
          f"{st['state']} {st['faults']}")
