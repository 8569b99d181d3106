"""What a command does to the loop, as plain messages: `(verb, *args)` applied between cycles.

A message crosses the process boundary to the real-time core (pickled into the mailbox) or is
applied by an in-process `ControlLoop` (tests, the simulated clock); either way `apply_envelope`
runs it, so the two cannot drift apart. An envelope carries the instant after which nobody waits
for its reply (`expiry_ns`: not started, so a "no answer" refusal never hides a later change)
and the requester's deadline (`deadline_ns`, 0 for none: too late, nothing done).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from softarmd.control.names import CONTROLLER_LAWS
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.states import State
from softarmd.trajectory import Trajectory
from softarmd.wire.commands import Reply

LAW_OF = CONTROLLER_LAWS
ABANDONED = "abandoned: nobody waits for this reply"


@dataclass(frozen=True)
class Envelope:
    op: tuple
    expiry_ns: int = 0  # CLOCK_MONOTONIC (system-wide); 0: none
    deadline_ns: int = 0
    late_reason: str = ""


def apply_envelope(lp, now: int, env: Envelope) -> Reply:
    mono = time.monotonic_ns()
    if env.expiry_ns and mono > env.expiry_ns:
        return Reply(False, ABANDONED)
    if env.deadline_ns and mono > env.deadline_ns:
        return Reply(False, env.late_reason)
    fn = OPS.get(env.op[0])
    if fn is None:
        return Reply(False, f"unknown loop operation {env.op[0]!r}")
    return fn(lp, now, *env.op[1:])


def estop(lp, now: int) -> Reply:
    lp.faults |= Fault.ESTOP
    lp.transition(State.ESTOP, "emergency stop")
    return Reply(True, "", {"state": lp.state.name})


def arm(lp, now: int) -> Reply:
    if lp.state != State.IDLE:
        return Reply(False, f"arm needs state IDLE, the daemon is {lp.state.name}")
    age = lp.mocap.age_s(now)
    if age > lp.stale_s:
        return Reply(False, f"mocap is not live (last complete frame {age:.3f} s ago, "
                            f"limit {lp.stale_s} s)")
    hb = lp.valves.heartbeat_age_s(now)
    if hb > lp.heartbeat_s:
        return Reply(False, f"valve node is not alive (last heartbeat {hb:.3f} s ago)")
    if (problem := lp.valve_feedback_problem(now)) is not None:
        return Reply(False, problem)
    lp.transition(State.ARMED, "arm command")
    return Reply(True, "", {"state": lp.state.name})


def disarm(lp, now: int) -> Reply:
    if lp.state == State.RUNNING:
        lp.transition(State.ARMED, "disarm while running")
    if lp.state != State.ARMED:
        return Reply(False, f"disarm needs state ARMED or RUNNING, got {lp.state.name}")
    lp.transition(State.IDLE, "disarm command")
    return Reply(True, "", {"state": lp.state.name})


def stop(lp, now: int) -> Reply:
    if lp.state != State.RUNNING:
        return Reply(False, f"stop needs state RUNNING, the daemon is {lp.state.name}")
    lp.transition(State.ARMED, "stop command")
    return Reply(True, "", {"state": lp.state.name})


def reset(lp, now: int) -> Reply:
    if lp.state not in (State.FAULT, State.ESTOP):
        return Reply(False, f"reset needs state FAULT or ESTOP, the daemon is {lp.state.name}")
    cleared = fault_names(int(lp.faults))
    lp.faults = Fault.NONE
    lp.consecutive_overruns = 0
    lp.tracking_bad = 0
    lp.estimator.reset()  # a fault may have left the filter with a bad state
    lp.transition(State.IDLE, f"reset (cleared {', '.join(cleared) or 'nothing'})")
    return Reply(True, "", {"state": lp.state.name, "cleared": cleared})


def reset_adaptation(lp, now: int) -> Reply:
    lp.controller.reset_adaptation()
    return Reply(True, "", {"a_hat": lp.controller.a_hat.tolist()})


def select(lp, now: int, name: str) -> Reply:
    if lp.state == State.RUNNING:
        return Reply(False, "cannot switch controllers while RUNNING (stop first)")
    lp.controller.select(LAW_OF[name])
    lp.controller_name = name
    return Reply(True, "", {"controller": name})


def set_gains(lp, now: int, ac, idg, echo: dict) -> Reply:
    lp.controller.set_gains(ac, idg)
    return Reply(True, "", {"gains": echo})


def queue_full(lp) -> str | None:
    """Why a run cannot be queued now (one is, already), or None; for the companion's early
    refusal too (its table must not overwrite the queued one's slot)."""
    if lp.queued_name is None:
        return None
    return (f"a run ({lp.queued_name}) is already queued after {lp.trajectory_name}: wait for "
            "it to start, or stop")


def run(lp, now: int, traj: Trajectory, name: str, data: dict) -> Reply:
    """Swap a finished base-frame table in (a view: nothing is copied here); while RUNNING,
    queue it to start when the running one ends (one deep)."""
    if lp.state == State.RUNNING:
        if (full := queue_full(lp)) is not None:
            return Reply(False, full)
        lp.queued, lp.queued_name = traj, name
        left = lp.trajectory.duration_s - (now - lp.t0_ns) * 1e-9
        return Reply(True, "", {**data, "queued_after": lp.trajectory_name,
                                "starts_in_s": round(max(0.0, left), 3)})
    if lp.state != State.ARMED:
        return Reply(False, f"run needs state ARMED or RUNNING, the daemon is {lp.state.name}")
    lp.trajectory, lp.trajectory_name = traj, name
    lp.t0_ns = now
    lp.tracking_bad = 0
    lp.transition(State.RUNNING, f"running {name}")
    return Reply(True, "", data)


OPS = {"estop": estop, "arm": arm, "disarm": disarm, "stop": stop, "reset": reset,
       "reset_adaptation": reset_adaptation, "select": select, "set_gains": set_gains,
       "run": run}
