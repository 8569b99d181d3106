"""Daemon-side command handling: validated wire commands -> requests applied by the loop.

Runs in the Zenoh callback threads and must never hold them: quick commands become loop
requests answered within a cycle; a `run` is planned by the planner (a worker process in the
daemon, softarmd/daemon/planner.py) and answered when its reference is in place, through a
Future, so estop, stop and disarm are served meanwhile (and cancel the plan). The loop only
swaps the finished table in between two cycles. Every refusal says why and changes nothing.

A command whose requester gave up (its deadline, set from the client's `timeout_s`, has
passed) is not started; estop, stop and disarm are always carried out, late or not.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, replace

from softarmd.control import AdaptiveGains, InverseDynamicsGains
from softarmd.daemon import ops
from softarmd.daemon.faults import fault_names
from softarmd.daemon.ops import ABANDONED, Envelope
from softarmd.daemon.planner import Plan, PlanRequest, ThreadPlanner, check_request
from softarmd.daemon.states import State
from softarmd.model import ArmModel
from softarmd.trajectory import PlanCancelled, ReferenceLimits
from softarmd.wire import commands as wc

REPLY_TIMEOUT_S = 1.0
# Waited beyond the envelope's expiry: a request started just before it is answered in a cycle.
REPLY_GRACE_S = 0.5
# Status replies are rebuilt at most this often; a flood is served from the same snapshot.
STATUS_SNAPSHOT_S = 0.02
# Gains on the wire -> fields of the controller's gain dataclasses.
AC_FIELDS = {"Lambda": "Lambda", "alpha": "alpha", "K_D": "K_D", "Psi": "Psi",
             "boundary_layer": "boundary"}
GAMMA_FIELDS = ("gamma_inertial", "gamma_gravity", "gamma_stiffness", "gamma_damping",
                "gamma_payload")
# Commands that lead to the safe side: always carried out, and they cancel a plan in flight.
SAFETY_COMMANDS = (wc.EStop, wc.Stop, wc.Disarm)


def reference_limits(cfg_limits) -> ReferenceLimits:
    """The `[limits]` of the daemon configuration that bound a reference."""
    return ReferenceLimits(cfg_limits.reference_speed_max_m_s,
                           cfg_limits.reference_accel_max_m_s2,
                           cfg_limits.trajectory_duration_max_s, cfg_limits.waypoints_max)


def _expired(cmd: wc.Command) -> bool:
    return cmd.deadline_ns is not None and time.monotonic_ns() > cmd.deadline_ns


def _late(cmd: wc.Command) -> wc.Reply:
    return wc.Reply(False, f"{cmd.verb}: the requester's timeout ({cmd.timeout_s:g} s) passed "
                           "before the command could start; nothing was done")


@dataclass
class _Pending:
    """The one run being planned."""

    name: str
    reply: Future
    since: float
    cancelled: str = ""  # why, once cancelled


class CommandHandler:
    def __init__(self, loop, kinematics: ArmModel | None = None,
                 gamma_scale: float = 1.0, *, planner=None,
                 limits: ReferenceLimits | None = None) -> None:
        self.loop = loop
        if planner is None:
            if kinematics is None:
                raise ValueError("CommandHandler needs a planner or the kinematics")
            planner = ThreadPlanner(kinematics)
        self.planner = planner
        self.limits = limits or reference_limits(loop.cfg.limits)
        # Gamma_scale on the wire is absolute: it multiplies the controller's default rates.
        defaults = AdaptiveGains()
        self.base_gammas = {f: getattr(defaults, f) for f in GAMMA_FIELDS}
        self.gamma_scale = gamma_scale
        self._plan_lock = threading.Lock()
        self._pending: _Pending | None = None
        self._status_cache: tuple[float, tuple, dict] | None = None

    def __call__(self, cmd: wc.Command) -> wc.Reply | Future:
        if isinstance(cmd, wc.Status):
            return wc.Reply(True, "", self.status())
        if isinstance(cmd, SAFETY_COMMANDS):
            cancelled = self.cancel_plan(f"{cmd.verb} command")
            if isinstance(cmd, wc.EStop):
                return self._in_loop(("estop",), cmd)
            reply = self._in_loop(("disarm",) if isinstance(cmd, wc.Disarm) else ("stop",), cmd)
            if cancelled and not reply.ok and isinstance(cmd, wc.Stop):
                # Nothing was moving yet: cancelling the run being planned is the stop.
                return wc.Reply(True, f"cancelled the run being planned ({cancelled})",
                                {"state": self.loop.state.name, "cancelled": cancelled})
            if cancelled and reply.ok:
                reply = replace(reply, data={**reply.data, "cancelled": cancelled})
            return reply
        if _expired(cmd):
            return _late(cmd)
        if isinstance(cmd, wc.Arm):
            return self._in_loop(("arm",), cmd)
        if isinstance(cmd, wc.Reset):
            return self._in_loop(("reset",), cmd)
        if isinstance(cmd, wc.ResetAdaptation):
            return self._in_loop(("reset_adaptation",), cmd)
        if isinstance(cmd, wc.SelectController):
            return self._in_loop(("select", cmd.controller), cmd)
        if isinstance(cmd, wc.SetGains):
            return self._set_gains(cmd)
        if isinstance(cmd, wc.RunCircle | wc.RunStar | wc.RunWaypoints):
            return self._run(cmd)
        return wc.Reply(False, f"unsupported command {type(cmd).__name__}")

    def _in_loop(self, op: tuple, cmd: wc.Command | None = None) -> wc.Reply:
        """Apply the loop operation `op` (softarmd.daemon.ops) between two cycles and wait,
        bounded, for its reply. A request the loop has not started by its expiry is dropped
        there, so a refusal for "no answer" never hides a change made later."""
        safety = cmd is None or isinstance(cmd, SAFETY_COMMANDS)
        deadline = 0 if safety or cmd.deadline_ns is None else cmd.deadline_ns
        env = Envelope(op, time.monotonic_ns() + int(REPLY_TIMEOUT_S * 1e9), deadline,
                       _late(cmd).reason if deadline else "")
        fut = self.loop.submit_envelope(env)
        try:
            reply = fut.result(timeout=REPLY_TIMEOUT_S + REPLY_GRACE_S)
        except FutureTimeout:
            reply = None
        if reply is None:  # it may have been carried out, its answer late (a starved host)
            return wc.Reply(False, "the control loop did not answer within "
                                   f"{REPLY_TIMEOUT_S + REPLY_GRACE_S:g} s; whether the command "
                                   "was carried out is unknown: check status")
        if reply.reason == ABANDONED:
            return wc.Reply(False, "the control loop did not answer within "
                                   f"{REPLY_TIMEOUT_S} s (is it running?); nothing was done")
        return reply

    def status(self) -> dict:
        """The status object, rebuilt at most every STATUS_SNAPSHOT_S from the loop's
        telemetry snapshot; nothing here waits for the loop or takes its locks."""
        now = time.monotonic()
        lp = self.loop
        # What a command changes is part of the key: a status asked right after a command's
        # reply must show its effect, never the snapshot from before it.
        key = (lp.state, int(lp.faults), id(self._pending), id(lp.trajectory), lp.queued_name,
               lp.controller_name, id(lp.controller.gains), id(lp.controller.id_gains))
        cached = self._status_cache
        if cached is not None and now - cached[0] < STATUS_SNAPSHOT_S and cached[1] == key:
            return cached[2]
        snap = lp.tele  # replaced whole by the loop, never mutated: reading it needs no lock
        g, gi = lp.controller.gains, lp.controller.id_gains
        pending = self._pending
        state = lp.state
        status = {
            "state": state.name, "controller": lp.controller_name,
            "armed": state in (State.ARMED, State.RUNNING),
            "trajectory": lp.trajectory_name if lp.trajectory is not None else None,
            "queued": lp.queued_name,
            "planning": pending.name if pending is not None else None,
            "faults": fault_names(int(lp.faults)),
            "uptime_s": (time.monotonic_ns() - lp.started_ns) * 1e-9,
            "gains": {"Lambda": g.Lambda, "alpha": g.alpha, "K_D": g.K_D, "Psi": g.Psi,
                      "boundary_layer": g.boundary, "Gamma_scale": self.gamma_scale,
                      "Kp": gi.Kp, "Kd": gi.Kd},
            **lp.interface_counters(),
            "cycle": lp.cycle, "overruns": lp.overruns,
            "tip_error_m": snap.get("tip_error_m"),
        }
        self._status_cache = (now, key, status)
        return status

    def _set_gains(self, cmd: wc.SetGains) -> wc.Reply:
        gains = cmd.as_dict()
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

        reply = self._in_loop(("set_gains", new_ac, new_id, gains), cmd)
        if reply.ok and scale is not None:
            self.gamma_scale = scale
        return reply

    # -- run: planned off the command path, applied between cycles ----------------------------
    def _plan_request(self, cmd, start_w=None) -> PlanRequest:
        lp = self.loop
        # The measured tip of the last cycle (a torn read mixes two cycles' coordinates,
        # sub-millimetre apart): the approach starts from where the arm is; a queued run's
        # from where the running trajectory ends (at rest).
        x = (lp.x_w if start_w is None else start_w).tolist()  # (3,) world
        rest = tuple(x) if all(math.isfinite(v) for v in x) else None
        common = {"rest_m": rest, "base_rotation": tuple(map(tuple, lp.R_wb.tolist())),
                  "base_position": tuple(lp.p_wb.tolist()), "limits": self.limits}
        if isinstance(cmd, wc.RunWaypoints):
            return PlanRequest("waypoints", points_m=cmd.points_m, times_s=cmd.times_s, **common)
        kind = "circle" if isinstance(cmd, wc.RunCircle) else "star"
        return PlanRequest(kind, cmd.speed, **common)

    def _run(self, cmd) -> wc.Reply | Future:
        lp = self.loop
        start_w = None
        if lp.state == State.RUNNING:  # queued: planned now, started when the running one ends
            if (full := ops.queue_full(lp)) is not None:
                return wc.Reply(False, full)
            start_w = lp.trajectory_end_w
            if start_w is None:  # it ended just now
                return wc.Reply(False, "the running trajectory is ending; send the run again")
        elif lp.state != State.ARMED:
            return wc.Reply(False, f"run needs state ARMED or RUNNING, the daemon is "
                                   f"{lp.state.name}")
        req = self._plan_request(cmd, start_w)
        try:
            check_request(req)  # exact and cheap: refuse before any planning
        except ValueError as e:
            return wc.Reply(False, str(e))
        with self._plan_lock:
            busy = self._pending
            if busy is not None:
                return wc.Reply(False, f"a run ({busy.name}) is already being planned (for "
                                       f"{time.monotonic() - busy.since:.1f} s): wait for its "
                                       "reply, or cancel it with stop, estop or disarm")
            pending = _Pending(req.name, Future(), time.monotonic())
            plan_fut = self.planner.submit(req)
            self._pending = pending
        plan_fut.add_done_callback(lambda f: self._planned(pending, cmd, req, f))
        return pending.reply

    def cancel_plan(self, why: str) -> str:
        """Cancel the run being planned, if any; returns its name ("" if there was none)."""
        with self._plan_lock:
            pending, self._pending = self._pending, None
            if pending is None:
                return ""
            pending.cancelled = why
            self.planner.cancel()
        return pending.name

    def _finish(self, pending: _Pending, reply: wc.Reply) -> None:
        with self._plan_lock:
            if self._pending is pending:
                self._pending = None
        if not pending.reply.done():
            pending.reply.set_result(reply)

    def _cancelled(self, pending: _Pending) -> wc.Reply:
        return wc.Reply(False, f"run {pending.name} cancelled while being planned "
                               f"({pending.cancelled or 'cancelled'}); nothing was started")

    def _planned(self, pending: _Pending, cmd, req: PlanRequest, fut: Future) -> None:
        """The plan is done (runs in a planner thread): hand it to the loop, or say why not;
        the run's reply is sent from this thread."""
        if pending.cancelled:
            self._finish(pending, self._cancelled(pending))
            return
        try:
            plan: Plan = fut.result()
        except PlanCancelled:
            self._finish(pending, self._cancelled(pending))
            return
        except ValueError as e:  # unreachable, beyond the limits, malformed
            self._finish(pending, wc.Reply(False, str(e)))
            return
        except Exception as e:  # the worker died, or a bug: a refusal, never a crash
            self._finish(pending, wc.Reply(False, f"planning failed: {type(e).__name__}: {e}"))
            return

        if pending.cancelled:  # checked last here; a later safety command follows it in
            self._finish(pending, self._cancelled(pending))  # the loop's queue and wins
            return
        data = {"trajectory": plan.name, "duration_s": plan.duration_s,
                "path_start_s": plan.path_start_s,
                "start_m": list(req.rest_m) if req.rest_m else None,
                "plan_s": round(plan.plan_s, 3)}
        # Waited for here (a planner thread), not as a callback of the loop's future: the
        # reply's encoding and Zenoh I/O must never run in the loop.
        self._finish(pending, self._in_loop(("run", plan.base, plan.name, data), cmd))

    def close(self) -> None:
        self.cancel_plan("daemon stopping")
        self.planner.close()



# The loop-side operations under the names tools on a simulated clock import
# (sim_bus.experiments.sim_loop, tests); they live in softarmd.daemon.ops.
_arm = ops.arm


def _select(lp, name: str) -> wc.Reply:
    return ops.select(lp, 0, name)
