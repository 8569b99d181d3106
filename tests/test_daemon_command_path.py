"""Issue 8 items 1 and 6 on a live daemon: virtual CAN, the in-process virtual plant, loopback
Zenoh on a free port, the run planner in its worker process. Functional checks only; the
latencies are measured by benchmarks/bench_command_path.py."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from dataclasses import replace

import pytest
from support import free_port, wait_until

from benchmarks.bench_command_path import FLOOD, live_config, maximal_waypoints, start_live
from softarmd.daemon.daemon import Daemon
from softarmd.daemon.states import State
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import STATUS_RATE_PER_SESSION, CommandClient, NoReplyError
from softarmd.wire.session import open_session

pytestmark = pytest.mark.slow
FLOOD_S = 2.0  # of the flood client bench_command_path.FLOOD (one script for both)


@pytest.fixture(scope="module")
def live():
    port = free_port()
    # The bench's set-up (widened plant-side limits), so that both measure the same daemon;
    # here also the overrun limit. The core shares this test's interpreter and the plant's: in
    # CI beside other work it faulted on 11 consecutive overruns before a case's run was planned.
    # These cases are about commands; the loop's timing is bench_loop's and the netns rig's.
    cfg = live_config(port, f"test-cmd-path-{port}")
    cfg = replace(cfg, loop=replace(cfg.loop, max_consecutive_overruns=1_000_000))
    daemon, plant = start_live(cfg)
    ep = f"tcp/127.0.0.1:{port}"
    sessions = [open_session(connect=[ep], mode="client") for _ in range(2)]
    keys = WireKeys(cfg.zenoh.prefix, cfg.arm.params().n)
    try:
        yield daemon, ep, keys, [CommandClient(s, keys) for s in sessions]
    finally:
        for s in sessions:
            s.close()
        plant.stop()
        daemon.stop()
        plant.close()


def _armed(daemon: Daemon, client: CommandClient) -> None:
    if daemon.state in (State.FAULT, State.ESTOP):
        assert client.call("reset").ok
    t_end = time.monotonic() + 30.0
    while daemon.state != State.ARMED and time.monotonic() < t_end:
        try:
            client.call("arm")
        except NoReplyError:
            pass
        time.sleep(0.1)
    assert daemon.state == State.ARMED, daemon.loop.events


@pytest.mark.parametrize(("verb", "state"), [("estop", State.ESTOP), ("disarm", State.IDLE)])
def test_a_safety_command_is_answered_while_a_maximal_run_plans_and_cancels_it(
        live, verb: str, state: State) -> None:
    daemon, _, _, (planner_client, operator) = live
    _armed(daemon, operator)
    order: list[str] = []
    box: list = []

    def run() -> None:
        box.append(planner_client.call("run", timeout_s=30.0, **maximal_waypoints(daemon.cfg)))
        order.append("run")

    th = threading.Thread(target=run)
    th.start()
    assert wait_until(lambda: daemon.handler.status()["planning"] == "waypoints", 5.0)
    reply = operator.call(verb)
    order.append(verb)
    assert reply.ok, reply.reason
    assert daemon.state == state  # applied by the loop before the reply went out
    th.join(30.0)
    assert box, "the run got no reply"
    assert not box[0].ok and "cancelled while being planned" in box[0].reason
    assert order == [verb, "run"]
    time.sleep(0.2)
    assert daemon.state == state and daemon.loop.trajectory is None


def test_a_status_flood_costs_answers_and_leaves_the_daemon_commandable(live) -> None:
    """The flood's answers are rate-limited and say so; commands still get through. Whether
    the loop keeps time under it is a real-time figure: benchmarks/bench_command_path.py
    (on this 2-core kind with the plant in the daemon's interpreter, a 1000/s flood still costs
    the loop overruns; the isolation is the real-time-core issue's)."""
    daemon, ep, keys, (_, operator) = live
    _armed(daemon, operator)
    r = operator.call("run", timeout_s=30.0, trajectory="circle", speed="high")
    assert r.ok, r.reason
    proc = subprocess.run([sys.executable, "-c", FLOOD, ep, keys.prefix, "1000",
                           str(FLOOD_S)], capture_output=True, text=True, timeout=60)
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert counts["limited"] > counts["answered"] > 0, counts
    assert counts["answered"] <= 1.5 * STATUS_RATE_PER_SESSION * FLOOD_S + 5, counts
    reply = operator.call("estop")
    assert reply.ok, reply.reason
    assert daemon.state == State.ESTOP
