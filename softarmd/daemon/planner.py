"""Run planning off the command path: tabulate a reference, check its limits and reachability.

Planning a `run` (tabulation, reference limits, inverse kinematics of every row) takes up to a
few seconds. It happens in a worker process (`ProcessPlanner`, created at daemon start with the
`spawn` context, the compiled kinematics loaded there once), so it neither holds the Zenoh
callback threads that answer other commands nor competes with the loop thread for the
interpreter lock; the worker runs as SCHED_BATCH at nice 10, off the loop's CPU. The finished
base-frame table comes back through the future and the loop swaps it in between cycles.

Cancelling (estop, stop, disarm) bumps a shared generation counter; the worker polls it between
batches and abandons a plan whose generation is no longer current, so the worker is free again
within milliseconds and the result of a cancelled plan never reaches the loop.

`ThreadPlanner` runs the same `plan()` in a thread of the calling process: for tests and tools
that drive a loop on a fake clock, where a second interpreter is not wanted.
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from softarmd.daemon.rt import process_background
from softarmd.model import ArmModel
from softarmd.model.params import ArmParams
from softarmd.trajectory import (
    ReferenceLimits,
    Trajectory,
    approach_duration_s,
    check_reachable,
    check_reference,
    check_waypoint_request,
    circle,
    star,
    waypoints,
)
from softarmd.trajectory.paths import rest_tip
from softarmd.trajectory.workspace import reachable_start

# Below the daemon's own threads where they are not real-time (no SCHED_FIFO): planning then
# leaves them both cores when they need them. A real-time daemon preempts the worker whatever
# its niceness, so there it plans at nice 0: niced, a `run` planned beside any unrelated busy
# process on the host took ten times as long (the worker's share of a CPU shared with a nice-0
# process is 1/10 at nice 10).
WORKER_NICE = 10


@dataclass(frozen=True)
class PlanRequest:
    """Everything a plan needs, as plain values (it crosses a process boundary)."""

    kind: str  # "circle", "star" or "waypoints"
    speed: str = "low"
    points_m: tuple[tuple[float, float, float], ...] = ()
    times_s: tuple[float, ...] = ()
    rest_m: tuple[float, float, float] | None = None  # measured tip (world); None: straight
    base_rotation: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0),
                                                   (0.0, 0.0, -1.0))
    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    limits: ReferenceLimits = field(default_factory=ReferenceLimits)
    generation: int = 0

    @property
    def name(self) -> str:
        return "waypoints" if self.kind == "waypoints" else f"{self.kind}-{self.speed}"


@dataclass(frozen=True)
class Plan:
    """A reference ready for the loop: the base-frame table and what the run reply reports."""

    name: str
    base: Trajectory
    duration_s: float
    path_start_s: float
    plan_s: float  # wall time the planning took


def check_request(req: PlanRequest) -> None:
    """The cheap, exact checks of a request: raise ValueError before any planning starts."""
    if req.kind == "waypoints":
        pts, ts = np.asarray(req.points_m, float), np.asarray(req.times_s, float)
        rest = rest_tip(None if req.rest_m is None else np.asarray(req.rest_m))
        check_waypoint_request(pts, ts, approach_duration_s(rest, pts[0]), req.limits)


def plan(req: PlanRequest, model: ArmModel, current_generation=None) -> Plan:
    """Tabulate, check limits and reachability of every row; raise ValueError (UnreachableError,
    ReferenceLimitError) saying why a reference is refused, PlanCancelled if cancelled."""
    t0 = time.monotonic()
    check_request(req)
    rest = None if req.rest_m is None else np.asarray(req.rest_m, float)
    R, p = np.asarray(req.base_rotation, float), np.asarray(req.base_position, float)
    if rest is not None:  # plan from the closest point the model reaches (world frame)
        rest = R @ reachable_start(model, R.T @ (rest - p)) + p
    if req.kind == "circle":
        traj = circle(req.speed, rest=rest)
    elif req.kind == "star":
        traj = star(req.speed, rest=rest)
    elif req.kind == "waypoints":
        traj = waypoints(np.asarray(req.points_m, float), np.asarray(req.times_s, float),
                         rest=rest)
    else:
        raise ValueError(f"unknown trajectory {req.kind!r}")
    check_reference(traj, req.limits)
    base = traj.to_base(R, p)
    gen = current_generation

    def cancelled() -> bool:
        return gen is not None and gen.value != req.generation

    check_reachable(base, model, should_stop=cancelled)
    return Plan(req.name, base, traj.duration_s, traj.path_start_s, time.monotonic() - t0)


# -- the worker process -------------------------------------------------------------------------

_worker_model: ArmModel | None = None
_worker_generation = None


def _init_worker(params: ArmParams, generation, avoid_cpu: int, nice: int) -> None:
    global _worker_model, _worker_generation
    # The worker inherits the daemon's scheduling (SCHED_FIFO and CPU affinity where the
    # service sets them): a busy real-time planner on the loop's CPU would starve the loop.
    # Every thread, not just this one: numpy's OpenBLAS threads start at import, before this
    # runs, and Linux applies a policy to one thread only (left at FIFO, they cost the core
    # overruns at the start and end of every plan: tests/integration/test_netns_handover.py).
    process_background(nice, avoid_cpu)
    # No model crosses a process boundary: this process loads its own from the compiled cache,
    # once; every plan then takes its workspaces from it.
    _worker_model = ArmModel(params)
    _worker_generation = generation


def _plan_in_worker(req: PlanRequest) -> Plan:
    assert _worker_model is not None
    return plan(req, _worker_model, _worker_generation)


def _ready() -> bool:
    return _worker_model is not None


class _Planner:
    """Cancellation by generation, shared by both planners (`_generation`, `_lock`, `_pool`
    are set by the subclass)."""

    _generation: object
    _lock: threading.Lock
    _pool: ProcessPoolExecutor | ThreadPoolExecutor

    def cancel(self) -> None:
        """Abandon whatever is being planned (its result is discarded by generation)."""
        with self._lock:
            self._generation.value += 1

    def close(self) -> None:
        self.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)


class ProcessPlanner(_Planner):
    """One worker process; one plan at a time (the command handler enforces it)."""

    def __init__(self, params: ArmParams, avoid_cpu: int = -1, realtime: bool = False) -> None:
        """`avoid_cpu`: the loop's CPU (loop.cpu), kept free of planning where others exist;
        `realtime`: the daemon runs SCHED_FIFO (loop.sched_fifo), so the worker (SCHED_BATCH)
        plans at nice 0, else at WORKER_NICE."""
        ctx = multiprocessing.get_context("spawn")
        self._generation = ctx.Value("q", 0, lock=False)
        self._params = params
        self._avoid_cpu = avoid_cpu
        self._nice = 0 if realtime else WORKER_NICE
        self._ctx = ctx
        self._lock = threading.Lock()
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(1, mp_context=self._ctx, initializer=_init_worker,
                                   initargs=(self._params, self._generation, self._avoid_cpu,
                                             self._nice))
        pool.submit(_ready)  # start the worker and load the kinematics now, not on first run
        return pool

    def submit(self, req: PlanRequest) -> Future:
        """Start planning `req` under the current generation (a later cancel() drops it)."""
        with self._lock:
            req = replace(req, generation=int(self._generation.value))
            try:
                return self._pool.submit(_plan_in_worker, req)
            except RuntimeError:  # a broken pool (the worker died): start a new one
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                return self._pool.submit(_plan_in_worker, req)


class ThreadPlanner(_Planner):
    """The same planning in a thread of this process (tests, tools on a fake clock), on the
    caller's model: `plan()` only reads it and takes its own workspaces."""

    class _Counter:
        def __init__(self) -> None:
            self.value = 0

    def __init__(self, model: ArmModel) -> None:
        self._model = model
        self._generation = self._Counter()
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="softarmd-plan")

    def submit(self, req: PlanRequest) -> Future:
        with self._lock:
            req = replace(req, generation=self._generation.value)
            return self._pool.submit(plan, req, self._model, self._generation)
