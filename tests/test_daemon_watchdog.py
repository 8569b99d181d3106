"""The systemd watchdog ping comes from the loop itself: it stops when the loop stalls. Stopping
the loop vents the valves."""

# The shared fixtures are imported from test_daemon_rig; test arguments of the same name
# are how pytest hands them over, not redefinitions.
# ruff: noqa: F811

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np
from test_daemon_rig import (  # noqa: F401  (fixtures)
    REAL_TIME_BOUND_S,
    FakeNotifier,
    Rig,
    controller,
    fresh_controller,
    kinematics,
    rig,
)

from softarmd.daemon.states import State

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "softarmd.service"


def wait_for(condition, what: str, timeout_s: float = REAL_TIME_BOUND_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def test_watchdog_pings_often_enough_for_the_unit(fresh_controller) -> None:
    notifier = FakeNotifier()
    r = Rig(fresh_controller, notifier=notifier)
    try:
        r.to_idle()
        start = r.loop.cycle
        r.run(500)
        pings = notifier.count("watchdog")
        assert pings >= 3
        every = r.loop.watchdog_every
        assert pings == len([c for c in range(start, start + 500) if c % every == 0])
        assert {tid for name, tid in notifier.calls if name == "watchdog"} == {
            threading.get_ident()}  # the thread that runs the loop
        # At most half of WatchdogSec between pings, at the configured rate.
        watchdog_s = float(re.search(r"^WatchdogSec=(\d+(?:\.\d+)?)$", UNIT.read_text(),
                                     re.MULTILINE)[1])
        assert every / r.cfg.loop.rate_hz <= watchdog_s / 2
    finally:
        r.close()


def test_watchdog_stops_while_a_cycle_blocks_and_resumes_after(
        fresh_controller) -> None:
    notifier = FakeNotifier()
    r = Rig(fresh_controller, notifier=notifier, clock=time.monotonic_ns)
    block, entered, release = threading.Event(), threading.Event(), threading.Event()

    def maybe_block() -> None:
        if block.is_set():
            entered.set()
            release.wait(REAL_TIME_BOUND_S)

    r.mocap.on_read = maybe_block
    stop = threading.Event()
    loop_thread = threading.Thread(target=r.loop.run, args=(stop,), daemon=True)
    loop_thread.start()
    try:
        wait_for(lambda: notifier.count("watchdog") >= 2, "the first pings")
        block.set()
        assert entered.wait(REAL_TIME_BOUND_S)
        stalled = notifier.count("watchdog")
        # Longer than two ping intervals (0.25 s at 500 Hz) of a healthy loop.
        time.sleep(2.5 * r.loop.watchdog_every / r.cfg.loop.rate_hz)
        assert notifier.count("watchdog") == stalled, "a stalled loop must not ping"
        block.clear()
        release.set()
        wait_for(lambda: notifier.count("watchdog") > stalled, "pings after the stall")
        assert r.loop.overruns >= 1  # the stall is counted
        assert r.loop.state == State.IDLE  # overruns fault only while ARMED or RUNNING
    finally:
        block.clear()
        release.set()
        stop.set()
        loop_thread.join(REAL_TIME_BOUND_S)
        r.close()
    assert not loop_thread.is_alive()
    pingers = {tid for name, tid in notifier.calls if name == "watchdog"}
    assert pingers == {loop_thread.ident}


def test_stopping_a_running_loop_vents(rig: Rig) -> None:
    rig.to_running()
    stop = threading.Event()
    cycles = [0]

    def stop_after_ten(now_ns: int) -> None:
        cycles[0] += 1
        if cycles[0] == 10:
            stop.set()  # what the SIGTERM handler does (Daemon.request_stop)

    rig.hooks.append(stop_after_ten)
    first = len(rig.log)
    tail = rig.run(100, stop)
    assert len(rig.log) - first == 10  # the cycle under way when stop came, then out
    assert rig.loop.state == State.IDLE  # stopping leaves RUNNING (recorded as a transition)
    assert all(rec.wire_bar.max() > 0 for rec in rig.log[-5:])  # pressure until the stop
    assert len(tail) == 6 and all(f.vent_request and not any(f.raw) for f in tail)
    rig.node.step(rig.now_ns)
    assert np.all(rig.node.setpoints_bar == 0.0)  # the node has vented on request
