"""Daemon-side command handling: validated wire commands -> requests applied by the loop.

Runs in the Zenoh callback thread. Work that takes time (tabulating a trajectory, checking that
it is reachable) happens here, never in the loop; the loop only swaps in the result between two
cycles. Every refusal says why and changes nothing.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import replace

import numpy as np

from softarmd.control import AdaptiveGains, InverseDynamicsGains
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.loop import LAW_OF, ControlLoop
from softarmd.daemon.states import State
from softarmd.model import ArmModel
from softarmd.trajectory import (
    UnreachableError,
    check_reachable,
    circle,
    star,
    waypoints,
)
from softarmd.wire import commands as wc

REPLY_TIMEOUT_S = 1.0
# Gains on the wire -> fields of the controller's gain dataclasses.
AC_FIELDS = {"Lambda": "Lambda", "alpha": "alpha", "K_D": "K_D", "Psi": "Psi",
             "boundary_layer": "boundary"}
GAMMA_FIELDS = ("gamma_inertial", "gamma_gravity", "gamma_stiffness", "gamma_damping",
                "gamma_payload")


class CommandHandler:
    def __init__(self, loop: ControlLoop, kinematics: ArmModel, gamma_scale: float = 1.0) -> None:
        self.loop = loop
        self.kinematics = kinematics  # for reachability checks (not the loop's objects)
        # Gamma_scale on the wire is absolute: it multiplies the controller's default rates.
        defaults = AdaptiveGains()
        self.base_gammas = {f: getattr(defaults, f) for f in GAMMA_FIELDS}
        self.gamma_scale = gamma_scale

    def __call__(self, cmd: wc.Command) -> wc.Reply:
        if isinstance(cmd, wc.Status):
            return wc.Reply(True, "", self.status())
        if isinstance(cmd, wc.EStop):
            return self._in_loop(_estop)
        if isinstance(cmd, wc.Arm):
            return self._in_loop(_arm)
        if isinstance(cmd, wc.Disarm):
            return self._in_loop(_disarm)
        if isinstance(cmd, wc.Stop):
            return self._in_loop(_stop)
        if isinstance(cmd, wc.Reset):
            return self._in_loop(_reset)
        if isinstance(cmd, wc.ResetAdaptation):
            return self._in_loop(_reset_adaptation)
        if isinstance(cmd, wc.SelectController):
            name = cmd.controller
            return self._in_loop(lambda lp, now: _select(lp, name))
        if isinstance(cmd, wc.SetGains):
            return self._set_gains(cmd.as_dict())
        if isinstance(cmd, wc.RunCircle | wc.RunStar | wc.RunWaypoints):
            return self._run(cmd)
        return wc.Reply(False, f"unsupported command {type(cmd).__name__}")

    def _in_loop(self, fn) -> wc.Reply:
        fut = self.loop.submit(fn)
        try:
            return fut.result(timeout=REPLY_TIMEOUT_S)
        except FutureTimeout:
            return wc.Reply(False, "the control loop did not answer within "
                                   f"{REPLY_TIMEOUT_S} s (is it running?)")

    def status(self) -> dict:
        lp = self.loop
        with lp.tele_lock:
            snap = dict(lp.tele)
        g, gi = lp.controller.gains, lp.controller.id_gains
        decoder = getattr(lp.mocap.source, "decoder", None)  # fakes in tests may have none
        return {
            "state": lp.state.name, "controller": lp.controller_name,
            "armed": lp.state in (State.ARMED, State.RUNNING),
            "trajectory": lp.trajectory_name if lp.trajectory is not None else None,
            "faults": fault_names(int(lp.faults)),
            "uptime_s": (time.monotonic_ns() - lp.started_ns) * 1e-9,
            "gains": {"Lambda": g.Lambda, "alpha": g.alpha, "K_D": g.K_D, "Psi": g.Psi,
                      "boundary_layer": g.boundary, "Gamma_scale": self.gamma_scale,
                      "Kp": gi.Kp, "Kd": gi.Kd},
            "mocap_rejected": dict(decoder.rejected) if decoder is not None else {},
            "valve_counters": dict(getattr(lp.valves, "counters", {})),
            "cycle": lp.cycle, "overruns": lp.overruns,
            "tip_error_m": snap.get("tip_error_m"),
        }

    def _set_gains(self, gains: dict[str, float]) -> wc.Reply:
        ctrl = self.loop.controller
        ac = {AC_FIELDS[k]: v for k, v in gains.items() if k in AC_FIELDS}
        scale = gains.get("Gamma_scale")
        if scale is not None:
            ac.update({f: self.base_gammas[f] * scale for f in GAMMA_FIELDS})
        new_ac: AdaptiveGains = replace(ctrl.gains, **ac)
        idg = {k: v for k, v in gains.items() if k in ("Kp", "Kd")}
        new_id: InverseDynamicsGains = replace(ctrl.id_gains, **idg)
        try:
            new_ac.validate()
            new_id.validate()
        except ValueError as e:
            return wc.Reply(False, str(e))

        def apply(lp: ControlLoop, now: int) -> wc.Reply:
            lp.controller.set_gains(new_ac, new_id)
            return wc.Reply(True, "", {"gains": gains})

        reply = self._in_loop(apply)
        if reply.ok and scale is not None:
            self.gamma_scale = scale
        return reply

    def _run(self, cmd) -> wc.Reply:
        lp = self.loop
        if lp.state != State.ARMED:
            return wc.Reply(False, f"run needs state ARMED, the daemon is {lp.state.name}")
        with lp.tele_lock:
            x = lp.tele.get("x")
        rest = np.asarray(x, float) if x is not None and all(
            v is not None and math.isfinite(v) for v in x) else None
        try:
            if isinstance(cmd, wc.RunCircle):
                traj, name = circle(cmd.speed, rest=rest), f"circle-{cmd.speed}"
            elif isinstance(cmd, wc.RunStar):
                traj, name = star(cmd.speed, rest=rest), f"star-{cmd.speed}"
            else:
                pts, ts = cmd.as_arrays()
                traj, name = waypoints(pts, ts, rest=rest), "waypoints"
            base = traj.to_base(lp.R_wb, lp.p_wb)
            check_reachable(base, self.kinematics, stride_s=0.25)
        except (UnreachableError, ValueError) as e:
            return wc.Reply(False, str(e))

        def apply(lp: ControlLoop, now: int) -> wc.Reply:
            if lp.state != State.ARMED:
                return wc.Reply(False, f"run needs state ARMED, the daemon is {lp.state.name}")
            lp.trajectory, lp.trajectory_world, lp.trajectory_name = base, traj, name
            lp.t0_ns = now
            lp.tracking_bad = 0
            lp.transition(State.RUNNING, f"running {name}")
            return wc.Reply(True, "", {"trajectory": name, "duration_s": traj.duration_s,
                                       "path_start_s": traj.path_start_s})

        return self._in_loop(apply)


def _estop(lp: ControlLoop, now: int) -> wc.Reply:
    lp.faults |= Fault.ESTOP
    lp.transition(State.ESTOP, "emergency stop")
    return wc.Reply(True, "", {"state": lp.state.name})


def _arm(lp: ControlLoop, now: int) -> wc.Reply:
    if lp.state != State.IDLE:
        return wc.Reply(False, f"arm needs state IDLE, the daemon is {lp.state.name}")
    age = lp.mocap.age_s(now)
    if age > lp.stale_s:
        return wc.Reply(False, f"mocap is not live (last complete frame {age:.3f} s ago, "
                               f"limit {lp.stale_s} s)")
    hb = lp.valves.heartbeat_age_s(now)
    if hb > lp.heartbeat_s:
        return wc.Reply(False, f"valve node is not alive (last heartbeat {hb:.3f} s ago)")
    lp.transition(State.ARMED, "arm command")
    return wc.Reply(True, "", {"state": lp.state.name})


def _disarm(lp: ControlLoop, now: int) -> wc.Reply:
    if lp.state == State.RUNNING:
        lp.transition(State.ARMED, "disarm while running")
    if lp.state != State.ARMED:
        return wc.Reply(False, f"disarm needs state ARMED or RUNNING, got {lp.state.name}")
    lp.transition(State.IDLE, "disarm command")
    return wc.Reply(True, "", {"state": lp.state.name})


def _stop(lp: ControlLoop, now: int) -> wc.Reply:
    if lp.state != State.RUNNING:
        return wc.Reply(False, f"stop needs state RUNNING, the daemon is {lp.state.name}")
    lp.transition(State.ARMED, "stop command")
    return wc.Reply(True, "", {"state": lp.state.name})


def _reset(lp: ControlLoop, now: int) -> wc.Reply:
    if lp.state not in (State.FAULT, State.ESTOP):
        return wc.Reply(False, f"reset needs state FAULT or ESTOP, the daemon is "
                               f"{lp.state.name}")
    cleared = fault_names(int(lp.faults))
    lp.faults = Fault.NONE
    lp.consecutive_overruns = 0
    lp.tracking_bad = 0
    lp.estimator.reset()  # a fault may have left the filter with a bad state
    lp.transition(State.IDLE, f"reset (cleared {', '.join(cleared) or 'nothing'})")
    return wc.Reply(True, "", {"state": lp.state.name, "cleared": cleared})


def _reset_adaptation(lp: ControlLoop, now: int) -> wc.Reply:
    lp.controller.reset_adaptation()
    return wc.Reply(True, "", {"a_hat": lp.controller.a_hat.tolist()})


def _select(lp: ControlLoop, name: str) -> wc.Reply:
    if lp.state == State.RUNNING:
        return wc.Reply(False, "cannot switch controllers while RUNNING (stop first)")
    lp.controller.select(LAW_OF[name])
    lp.controller_name = name
    return wc.Reply(True, "", {"controller": name})
