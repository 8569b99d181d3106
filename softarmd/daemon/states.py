"""Lifecycle states of the daemon and the transitions between them.

    INIT -> IDLE -> ARMED -> RUNNING        (arm, run)
    RUNNING -> ARMED                        (stop, trajectory finished)
    ARMED -> IDLE                           (disarm)
    any -> FAULT                            (a safety trigger; valves vented)
    any -> ESTOP                            (emergency stop; valves vented)
    FAULT, ESTOP -> IDLE                    (reset: an explicit command)

Only RUNNING sends non-zero pressures; every other state commands the vented valves.
"""

from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    INIT = 0
    IDLE = 1
    ARMED = 2
    RUNNING = 3
    FAULT = 4
    ESTOP = 5


STATE_NAMES = tuple(s.name for s in State)

ALLOWED: dict[State, frozenset[State]] = {
    State.INIT: frozenset({State.IDLE, State.FAULT, State.ESTOP}),
    State.IDLE: frozenset({State.ARMED, State.FAULT, State.ESTOP}),
    State.ARMED: frozenset({State.IDLE, State.RUNNING, State.FAULT, State.ESTOP}),
    State.RUNNING: frozenset({State.ARMED, State.FAULT, State.ESTOP}),
    State.FAULT: frozenset({State.IDLE, State.ESTOP}),
    State.ESTOP: frozenset({State.IDLE}),
}


class TransitionError(ValueError):
    pass


def check_transition(src: State, dst: State) -> None:
    if dst not in ALLOWED[src]:
        raise TransitionError(f"cannot go from {src.name} to {dst.name}")
