"""The real-time core and its companion watch each other (softarmd/daemon/core.py).

- core death: the companion reports FAULT with CORE_DEAD (status and an event), refuses
  commands, and stops vouching for the core to the systemd watchdog;
- companion death (SIGKILL): the core faults (COMPANION_LOST), commands 0 bar from the next
  cycle and exits by itself a few cycles later, leaving its last status in shared memory;
- companion hang while RUNNING: the core vents within 2 cycles of noticing and faults, and
  once the companion beats again it reports the FAULT.

Every figure asserted comes from the core's own cycle counters and records, not wall time.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from support import free_port, wait_until

from sim_bus.config import NodeSettings, SimConfig
from sim_bus.virtual_plant import VirtualPlant
from softarmd.daemon import core as c
from softarmd.daemon.companion import NOT_RUNNING
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.daemon import Daemon
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.shm import RecordRing, Segment
from softarmd.daemon.states import State
from softarmd.recording import read_cycles
from softarmd.wire import commands as wc

pytestmark = pytest.mark.slow
STALE_S = 1.0  # the in-process plant shares the test's interpreter: the widest bounds
WAIT_S = 30.0


def _cfg(tag: str, **rec) -> DaemonConfig:
    cfg = DaemonConfig.default()
    port = free_port()
    # Only the companion's watch is under test: the timing limits a shared, loaded
    # interpreter trips (overruns, pressure lag) are at their widest.
    return replace(cfg, limits=replace(cfg.limits, mocap_stale_s=STALE_S,
                                       valve_heartbeat_timeout_s=STALE_S,
                                       pressure_tracking_time_s=10.0),
                   loop=replace(cfg.loop, max_consecutive_overruns=1_000_000),
                   can=replace(cfg.can, interface="virtual", channel=f"test-core-{tag}-{port}"),
                   zenoh=replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
                   recording=replace(cfg.recording, **(rec or {"enabled": False})))


def test_a_dead_core_is_reported_and_refuses_commands(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="softarmd")
    daemon = Daemon(_cfg("dead"), core_in_thread=False)
    try:
        daemon.start()
        # A loaded host can stall a fresh core past the watchdog's freshness bound for a moment.
        assert wait_until(lambda: daemon.loop.cycle > 0 and daemon.loop.watchdog_ok(), WAIT_S)
        os.kill(daemon.core.pid, signal.SIGKILL)
        assert wait_until(lambda: daemon.state == State.FAULT, WAIT_S)
        status = daemon.handler.status()
        assert status["state"] == "FAULT" and "CORE_DEAD" in status["faults"], status
        # The telemetry thread takes events off the queue to log and publish them: look in
        # the log (the queue's copy may already be gone).
        assert wait_until(lambda: any(
            r.levelno == logging.WARNING and "fault: the real-time core died" in r.getMessage()
            and "signal 9" in r.getMessage() for r in caplog.records), WAIT_S), caplog.text
        reply = daemon.handler(wc.Reset())
        assert not reply.ok and reply.reason == NOT_RUNNING
        assert not daemon.loop.watchdog_ok()  # systemd's watchdog restarts the service
    finally:
        daemon.stop()


def test_commands_reach_a_core_process_and_status_shows_their_effect() -> None:
    """The mailbox round trip to a spawned core (no plant: it stays IDLE)."""
    daemon = Daemon(_cfg("cmds"), core_in_thread=False)
    try:
        daemon.start()
        # The core says how its frames meet the bus, and why where that is the slow path.
        assert daemon.rt_notes[0] == "CAN frames: python-can Message API (no raw path for " \
                                     "VirtualBus)", daemon.rt_notes
        h = daemon.handler
        reply = h(wc.SelectController("ID"))
        assert reply.ok and reply.data == {"controller": "ID"}, reply
        assert h.status()["controller"] == "ID"
        reply = h(wc.SetGains((("Lambda", 4.5),)))
        assert reply.ok, reply.reason
        assert h.status()["gains"]["Lambda"] == 4.5  # the companion's copy, after the reply
        reply = h(wc.Arm())  # refused by the core: no node, no mocap
        assert not reply.ok and "not live" in reply.reason, reply
        reply = h(wc.Reset())
        assert not reply.ok and reply.reason == "reset needs state FAULT or ESTOP, the " \
                                                "daemon is IDLE"
        st = h.status()
        assert st["state"] == "IDLE" and st["faults"] == [] and st["cycle"] > 0
        assert st["valve_counters"]["tx_ok"] > 0  # the core's driver counters, via the cells
    finally:
        daemon.stop()
    assert daemon.loop.cycle > 0 and daemon.core.proc.exitcode == 0


HELPER = r"""
import json, sys, time
from dataclasses import replace, asdict
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.shm import Segment
from softarmd.daemon.companion import CoreLink
Segment.unlink = lambda self: None  # the test reads the segment after this process dies
cfg = DaemonConfig.default()
cfg = replace(cfg, can=replace(cfg.can, interface="virtual", channel=sys.argv[1]))
link = CoreLink(cfg, in_thread=False)
link.start()
print(json.dumps({"name": link.seg.name, "pid": link.pid, "shape": asdict(link.shape)}),
      flush=True)
time.sleep(60)
"""


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")  # exited; a reaper may not have collected it yet


def test_a_killed_companion_makes_the_core_fault_vent_and_exit() -> None:
    proc = subprocess.Popen([sys.executable, "-c", HELPER, f"test-core-orphan-{os.getpid()}"],
                            stdout=subprocess.PIPE, text=True)
    seg = None
    try:
        info = json.loads(proc.stdout.readline())
        pid = info["pid"]
        time.sleep(0.2)  # some cycles with a live companion
        proc.kill()
        proc.wait(10)
        assert wait_until(lambda: _gone(pid), WAIT_S), "the orphaned core kept running"
        shape = c.CoreShape(**info["shape"])
        seg = Segment(c.build_layout(shape), info["name"])
        st = seg.v["status"]
        assert st[c.S_DONE] == 1  # it left the loop itself, through its normal exit
        assert State(int(st[c.S_STATE])) == State.FAULT
        assert fault_names(int(st[c.S_FAULTS])) == ["COMPANION_LOST"]
        lost, last = int(st[c.S_LOST_CYCLE]), int(st[c.S_CYCLE])
        # Detected in cycle `lost`; vented cycles follow, then the exit (record_stop adds
        # one more cycle).
        assert 0 < lost and last - lost <= c.EXIT_AFTER_CYCLES + 2, (lost, last)
        ring = RecordRing(seg.v, "rec")
        head = int(ring.head[0])
        rows = [ring.ring[i % ring.n] for i in range(max(0, head - 5), head)]
        after = [r for r in rows if int(r["cycle"]) >= lost]
        assert after and all(int(r["state"]) == State.FAULT for r in after), rows
        assert all(np.all(r["pressure_cmd_bar"] == 0.0) for r in after)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if seg is not None:
            seg.owner = True
            seg.close()  # unlinks the file the helper left


def _armed_and_running(daemon: Daemon, client) -> None:
    t_end = time.monotonic() + WAIT_S
    reply = None
    while time.monotonic() < t_end:
        if daemon.state in (State.FAULT, State.ESTOP):  # mocap not live yet, say
            client(wc.Reset())
        if daemon.state == State.IDLE:
            client(wc.Arm())
        if daemon.state == State.ARMED:
            reply = client(wc.RunCircle("low"))
            reply = reply.result(timeout=WAIT_S) if hasattr(reply, "result") else reply
            if reply.ok:
                return
        time.sleep(0.1)
    raise AssertionError(f"not RUNNING: {reply}, {list(daemon.loop.events)}")


def test_a_hung_companion_makes_the_core_vent_within_two_cycles(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="softarmd")
    cfg = _cfg("hang", enabled=True, directory=tmp_path)
    daemon = Daemon(cfg)  # the core in a thread: the plant shares the in-process bus
    plant = VirtualPlant(SimConfig.from_daemon(cfg, node=NodeSettings(watchdog_s=STALE_S)))
    link = daemon.core
    try:
        daemon.start()
        plant.start()
        _armed_and_running(daemon, daemon.handler)
        assert wait_until(lambda: np.max(daemon.loop.tele.get("p_cmd_bar", [0])) > 0, WAIT_S)
        # The companion hangs: its service thread (the beat, replies, records) stops.
        link._stop_service.set()
        link._service_thread.join(5.0)
        # Its own fault, not one a loaded host may add first (a stale in-process plant).
        assert wait_until(lambda: link.status[c.S_FAULTS] & int(Fault.COMPANION_LOST),
                          c.COMPANION_TIMEOUT_S + WAIT_S)
        assert link.status[c.S_STATE] == State.FAULT
        # ... and comes back: it reports the FAULT the core is in.
        link._stop_service.clear()
        link._service_thread = threading.Thread(target=link._service, daemon=True)
        link._service_thread.start()
        assert wait_until(lambda: any(  # logged by the telemetry thread, off the event queue
            "fault: the companion process has not answered" in r.getMessage()
            for r in caplog.records), WAIT_S), caplog.text
        status = daemon.handler.status()
        assert status["state"] == "FAULT" and "COMPANION_LOST" in status["faults"], status
        lost = int(link.status[c.S_LOST_CYCLE])
    finally:
        plant.stop()
        daemon.stop()
        plant.close()
    cyc = read_cycles(tmp_path)
    cycle = cyc["cycle"].astype(np.int64)
    assert np.all(np.diff(cycle) == 1)  # every cycle recorded, the hang's included
    mask = (cyc["fault_mask"] & int(Fault.COMPANION_LOST)) != 0
    first = int(cycle[np.flatnonzero(mask)[0]])
    running = cyc["state"] == State.RUNNING
    before = cycle == lost - 1
    assert before.any() and running[before].all()  # running until the loss was noticed
    assert cyc["pressure_cmd_bar"][before].max() > 0.0  # with pressure in the chambers
    assert np.isfinite(cyc["preview_s"][running]).all()  # the AC's adapted preview, recorded
    assert first - lost <= 2, (lost, first)  # vented within 2 cycles of noticing
    vented = cycle >= first
    assert np.all(cyc["pressure_cmd_bar"][vented] == 0.0)
    assert np.all(cyc["state"][vented] != State.RUNNING)
