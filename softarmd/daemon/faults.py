"""Fault codes: one bit each in the recorded fault mask, one name each in telemetry."""

from __future__ import annotations

from enum import IntFlag


class Fault(IntFlag):
    NONE = 0
    MOCAP_STALE = 1 << 0  # no complete mocap frame within limits.mocap_stale_s
    MOCAP_FROZEN = 1 << 1  # frames keep arriving with bit-identical poses
    VALVE_HEARTBEAT = 1 << 2  # no NodeStatus frame within limits.valve_heartbeat_timeout_s
    PRESSURE_TRACKING = 1 << 3  # measured far from commanded for too long
    NON_FINITE = 1 << 4  # the controller produced NaN/inf
    OVERRUNS = 1 << 5  # too many consecutive missed deadlines
    EXCEPTION = 1 << 6  # an unexpected exception in the loop
    NODE_VENTED = 1 << 7  # the valve node reports it vented by itself (its watchdog)
    ESTOP = 1 << 8
    # NodeStatus heartbeats arrive but pressure feedback frames do not (within
    # limits.valve_heartbeat_timeout_s): the node is alive, its measurements are not.
    VALVE_FEEDBACK = 1 << 9
    # The real-time core and its companion process watch each other (docs/realtime.md): the
    # core faults when the companion stops beating, the companion reports a core that died.
    COMPANION_LOST = 1 << 10
    CORE_DEAD = 1 << 11


def fault_names(mask: int) -> list[str]:
    return [f.name for f in Fault if f and (mask & f) and f.name]
