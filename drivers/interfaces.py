"""The hardware interfaces the control loop talks to (ros2_control's command and state interfaces).

`ControlLoop` reaches its hardware through these two Protocols only, never through a driver's
attributes. What implements them:

  ValveBus     drivers.valve_driver.ValveDriver (CAN), sim_bus.experiments.sim_devices.SimValves
  MocapSource  softarmd.wire.mocap.MocapSubscriber (Zenoh), softarmd.daemon.core.ShmMocapSource
               (the core's seqlock), sim_bus.experiments.sim_devices.SimMocap

Every member here is called on the real-time path: none may block, allocate per call or raise on
transport trouble (count it instead). State interfaces are read-only views the implementation
updates in place; a plain attribute of the same name satisfies them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from drivers.protocol import VentReason


@runtime_checkable
class ValveBus(Protocol):
    """The valve manifold node: setpoints out (command interface), pressures and health in."""

    # -- command interface ------------------------------------------------------------------
    def write(self, pressures_bar: np.ndarray) -> None:
        """Send one set of chamber setpoints [bar] (n_chambers,); the node clips at its limit."""

    def vent(self) -> None:
        """Ask the node to vent every chamber now."""

    # -- read --------------------------------------------------------------------------------
    def poll(self, now_ns: int) -> None:
        """Take in what the node reported by `now_ns` (monotonic); updates the state below."""

    def heartbeat_age_s(self, now_ns: int) -> float:
        """Seconds since the node's last status heartbeat; inf before the first."""

    def feedback_age_s(self, now_ns: int) -> float:
        """Age of the stalest pressure feedback [s]; inf until every chamber has reported."""

    # -- state interfaces --------------------------------------------------------------------
    @property
    def measured_bar(self) -> np.ndarray:
        """Measured chamber pressures [bar] (n_chambers,): one array for the driver's life,
        updated in place by `poll`; NaN where the node has not reported."""

    @property
    def node_reports_vented(self) -> bool:
        """The node says it holds every chamber vented (the flag of its latest feedback)."""

    @property
    def node_vent_reason(self) -> VentReason | None:
        """Why the node last vented, from its latest status report; None before the first."""

    @property
    def counters(self) -> Mapping[str, int]:
        """Transport counters by name (frames sent and received, errors): for status reports."""


@runtime_checkable
class MocapSource(Protocol):
    """The latest pose of every rigid body (rows in the arm's body order: base first)."""

    def read_into(self, out_pos: np.ndarray, out_quat: np.ndarray, out_t_ns: np.ndarray,
                  out_seq: np.ndarray, *, out_rx_mono_ns: np.ndarray | None = None
                  ) -> bool | None:
        """Copy the latest pose of every body into caller-owned arrays: positions (nb, 3) m,
        quaternions (nb, 4) w, x, y, z, source CLOCK_REALTIME stamps (nb,) ns, sequence numbers
        (nb,) (-1: nothing yet), optionally the CLOCK_MONOTONIC receive instants (nb,) ns.
        May return False when nothing changed since the last call with the same arrays (they
        still hold it); anything else means they may hold news."""


def copy_pose(latest: tuple[np.ndarray, ...], out_pos: np.ndarray, out_quat: np.ndarray,
              out_t_ns: np.ndarray, out_seq: np.ndarray,
              out_rx_mono_ns: np.ndarray | None = None) -> None:
    """`MocapSource.read_into` for an implementation that keeps its latest pose as the arrays
    (pos, quat, t_ns, seq, rx_mono_ns): copied into the caller's, nothing allocated."""
    np.copyto(out_pos, latest[0])
    np.copyto(out_quat, latest[1])
    np.copyto(out_t_ns, latest[2])
    np.copyto(out_seq, latest[3])
    if out_rx_mono_ns is not None:
        np.copyto(out_rx_mono_ns, latest[4])
