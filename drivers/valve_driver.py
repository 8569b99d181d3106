"""python-can driver for the proportional-valve manifold node (protocol: docs/protocol.md).

The daemon calls `write` once per control cycle and `poll` once per cycle with its
monotonic clock. Both are non-blocking and never raise on bus trouble: failed sends,
full transmit queues, bus-off, error frames, unknown or malformed frames are counted in
`counters` (and the last exception kept in `last_error`) for telemetry to report.
Interface and channel come from `ValveBusConfig` only (socketcan/vcan0 on Linux hosts,
python-can "virtual" in-process).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import TracebackType

import can
import numpy as np

from drivers import protocol
from drivers.bus_errors import ERROR_COUNTER_NAMES, count_error_frame, tx_failure_counter
from drivers.crc8 import data_id_seed
from drivers.feedback_decoder import (
    StatusFields,
    crc_ok,
    decode_status,
    pressure,
    pressures_into,
)
from drivers.frame_io import (
    ECHO,
    ERROR,
    EXTENDED,
    GARBLED,
    ODD,
    SocketcanIO,
    TxFrame,
    UdpMulticastIO,
    frame_io,
)
from drivers.protocol import (
    CHANNELS_PER_BANK,
    COUNTER_MASK,
    FRAME_DLC,
    PROTOCOL_VERSION,
    RECOVERY_FRAMES,
    VENT_FLAG,
    Fault,
    NodeState,
    VentReason,
)
from drivers.setpoint_encoder import SetpointEncoder

COUNTER_NAMES: tuple[str, ...] = (
    "tx_ok",
    "tx_errors",
    "tx_queue_full",
    "tx_bus_down",
    "rx_frames",
    "rx_errors",
    "rx_backlog",  # poll stopped at MAX_FRAMES_PER_POLL with frames left
    *ERROR_COUNTER_NAMES,
    "unknown_frames",
    "foreign_setpoints",  # someone else sends setpoints to our node: two masters
    "malformed_frames",
    "crc_errors",
    "sequence_errors",  # node frame counter did not advance by 1: frames lost
    "version_mismatch",
    "feedback_frames",
    "heartbeats",
)

MAX_FRAMES_PER_POLL = 256  # bounds poll time; ~100x the node's frames per 2 ms cycle


@dataclass(frozen=True)
class ValveBusConfig:
    interface: str = "virtual"
    channel: str = "softarm0"
    n_chambers: int = 6
    node_id: int = 1
    limit_bar: float = protocol.PRESSURE_LIMIT_BAR
    heartbeat_timeout_s: float = 0.2
    bitrate: int | None = None
    # Writes per gripper frame while its setpoint is unchanged and the node active (1: every
    # write); the daemon sets it from its rate and protocol.GRIPPER_REFRESH_S.
    gripper_every: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.interface, str) or not self.interface:
            raise ValueError(f"interface must be a python-can interface name, got "
                             f"{self.interface!r}")
        if not isinstance(self.channel, str) or not self.channel:
            raise ValueError(f"channel must be a non-empty string, got {self.channel!r}")
        protocol.n_banks(self.n_chambers)
        protocol.base_id(self.node_id)
        protocol.check_limit_bar(self.limit_bar)
        t = self.heartbeat_timeout_s
        if not isinstance(t, int | float) or not math.isfinite(t) or t <= 0:
            raise ValueError(f"heartbeat_timeout_s must be a positive number, got {t!r}")
        if self.bitrate is not None and (not isinstance(self.bitrate, int) or self.bitrate <= 0):
            raise ValueError(f"bitrate must be None or a positive int, got {self.bitrate!r}")
        g = self.gripper_every
        if not isinstance(g, int) or isinstance(g, bool) or not 1 <= g <= 255:
            raise ValueError(f"gripper_every must be an int in 1..255, got {g!r}")


class _TxStream:
    """One setpoint ID: its preallocated frame and alive counter."""

    __slots__ = ("count", "counter", "frame", "seed", "start")

    def __init__(self, frame: TxFrame, start: int, count: int) -> None:
        self.frame = frame  # the encoder writes frame.data in place
        self.seed = data_id_seed(frame.can_id)
        self.start = start
        self.count = count
        self.counter = 0  # value the next frame carries; advanced only when sent


_FEEDBACK, _GRIPPER_FEEDBACK, _STATUS = range(3)


class _RxStream:
    __slots__ = ("bank", "count", "kind", "last_counter", "seed", "start")

    def __init__(self, kind: int, can_id: int, bank: int = 0, start: int = 0,
                 count: int = 0) -> None:
        self.kind = kind
        self.seed = data_id_seed(can_id)
        self.bank = bank
        self.start = start
        self.count = count
        self.last_counter = -1


def open_bus(interface: str, channel: str, bitrate: int | None = None) -> can.BusABC:
    """The python-can bus every side of the project opens (driver, virtual plant).

    A multicast interface is refused here, however the configuration was built, unless this
    process sits in a private network namespace with loopback alone (drivers.netns): its frames
    must never reach a real network.
    """
    if "multicast" in interface:
        from drivers.netns import confinement_problem

        if problem := confinement_problem():
            raise can.CanInitializationError(
                f"CAN interface {interface!r} is accepted only inside a private network "
                f"namespace with lo alone: {problem}")
    kwargs = {} if bitrate is None else {"bitrate": bitrate}
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise can.CanInitializationError(
            f"cannot open CAN interface {interface!r} channel {channel!r}: {exc}") from exc


class ValveDriver:
    """Setpoints out, measured pressures and node status in, for one manifold node: the
    daemon's `drivers.interfaces.ValveBus` on CAN (`measured_bar`, `node_reports_vented`,
    `node_vent_reason` and `counters` are its state interfaces)."""

    def __init__(self, cfg: ValveBusConfig, bus: can.BusABC | None = None) -> None:
        lay = protocol.layout()  # loads and checks the DBC: once, at start-up
        self.cfg = cfg
        self.ids = protocol.node_ids(cfg.node_id, cfg.n_chambers)
        self._encoder = SetpointEncoder(cfg.limit_bar)
        self._scale_bar = lay.pressure_scale_bar
        self._n = cfg.n_chambers
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.last_error: BaseException | None = None
        # (first channel, channels) of each bank
        spans = [(b * CHANNELS_PER_BANK, min(CHANNELS_PER_BANK,
                                             cfg.n_chambers - b * CHANNELS_PER_BANK))
                 for b in range(len(self.ids.setpoint))]
        self._gripper_value = [0.0]

        self._rx: dict[int, _RxStream] = {
            can_id: _RxStream(_FEEDBACK, can_id, b, start, count)
            for b, (can_id, (start, count)) in enumerate(zip(self.ids.feedback, spans,
                                                             strict=True))
        }
        self._rx[self.ids.gripper_feedback] = _RxStream(_GRIPPER_FEEDBACK,
                                                        self.ids.gripper_feedback)
        self._rx[self.ids.status] = _RxStream(_STATUS, self.ids.status)

        self.measured_bar = np.full(cfg.n_chambers, np.nan)
        self.measured_gripper_bar = math.nan
        self.node_reports_vented = True  # Vented flag of the latest feedback frame
        self._feedback_ns = [-1] * len(spans)
        self._heartbeat_ns = -1
        self._status: StatusFields | None = None

        self._owns_bus = bus is None
        if bus is None:
            bus = open_bus(cfg.interface, cfg.channel, cfg.bitrate)
        self._bus = bus
        self._closed = False
        self._io = io = frame_io(bus)
        self.frame_io = io.kind  # how frames meet this bus (drivers/frame_io.py)
        self.frame_io_note = io.note  # the same, and why where it is the slow path
        self._banks = [_TxStream(io.tx_frame(can_id), start, count)
                       for can_id, (start, count) in zip(self.ids.setpoint, spans, strict=True)]
        self._gripper = _TxStream(io.tx_frame(self.ids.gripper_setpoint), 0, 1)
        self._grip_every = cfg.gripper_every
        self._grip_wait = 0  # writes until an unchanged gripper setpoint is due again
        self._grip_burst = 0  # writes that send the gripper frame whatever (after a vent)
        self._grip_sent = math.nan  # the gripper value of its last frame sent (NaN: none)
        self._tx = (*self._banks, self._gripper)
        self._tx_ids = frozenset(s.frame.can_id for s in self._tx)
        for can_id in self._rx:  # the node's frames: read every cycle or two
            io.expect(can_id)

    # ---- transmit -------------------------------------------------------------------

    def write(self, pressures_bar: np.ndarray, gripper_bar: float = 0.0) -> None:
        """Send one setpoint frame per bank, and the gripper frame when it is due.

        Values are sanitised by the setpoint encoder (NaN/inf/negative -> 0, above
        `limit_bar` -> `limit_bar`). A wrong shape or a non-numeric value raises
        ValueError and sends nothing (the node vents on its watchdog).

        The gripper frame goes out every write while its value changes, the node reports
        itself vented (it needs every stream's frames to recover) and for RECOVERY_FRAMES
        writes after a vent; otherwise every `gripper_every`-th write, and at the next one
        after a failed send (docs/protocol.md, host rules).
        """
        if isinstance(pressures_bar, np.ndarray):
            if pressures_bar.shape != (self._n,):
                raise ValueError(f"pressures_bar has shape {pressures_bar.shape}, expected "
                                 f"({self._n},) for n_chambers={self._n}")
            values = pressures_bar.tolist()
        else:
            try:
                values = list(pressures_bar)
            except TypeError:
                raise ValueError(f"pressures_bar must be a 1-D array of {self._n} floats, got "
                                 f"{type(pressures_bar).__name__}") from None
            if len(values) != self._n:
                raise ValueError(f"pressures_bar has {len(values)} values, expected {self._n}")
        g = self._gripper
        # NaN is never equal to itself: a NaN setpoint (sent as 0) goes out every write.
        grip = (self._grip_wait <= 0 or self._grip_burst > 0 or self.node_reports_vented
                or gripper_bar != self._grip_sent)
        enc = self._encoder
        try:
            # Encode every frame before sending any, so bad input sends nothing.
            for s in self._banks:
                enc.encode_into(s.frame.data, values, s.start, s.count, s.counter, False,
                                s.seed)
            if grip:
                self._gripper_value[0] = gripper_bar
                enc.encode_into(g.frame.data, self._gripper_value, 0, 1, g.counter, False,
                                g.seed)
        except TypeError:
            raise ValueError(
                f"setpoints must be real numbers, got pressures_bar={values!r}, "
                f"gripper_bar={gripper_bar!r}"
            ) from None
        for s in self._banks:
            self._send(s)
        if not grip:
            self._grip_wait -= 1
        elif self._send(g):
            self._grip_wait = self._grip_every - 1
            self._grip_sent = gripper_bar
            if self._grip_burst > 0:
                self._grip_burst -= 1

    def vent(self) -> None:
        """Ask the node to vent everything now (VentRequest frames, all values 0)."""
        enc = self._encoder
        for s in self._tx:
            enc.encode_into(s.frame.data, (), 0, 0, s.counter, True, s.seed)
            self._send(s)
        self._grip_burst = RECOVERY_FRAMES  # the node leaves Vented on every stream's frames

    def _send(self, s: _TxStream) -> bool:
        try:
            self._io.send(s.frame)  # never blocks the control cycle
        except Exception as exc:  # any interface's failure is counted, never fatal
            self.counters[tx_failure_counter(exc)] += 1
            self.last_error = exc
            return False
        self.counters["tx_ok"] += 1
        s.counter = (s.counter + 1) & COUNTER_MASK
        return True

    # ---- the setpoint streams, for C code that sends them itself ---------------------
    # softarmd/daemon/fast_cycle.py encodes and sends these frames in the core's quiet cycles
    # with the same rules as `write`; it takes their state over and gives it back.

    @property
    def raw_io(self) -> SocketcanIO | UdpMulticastIO | None:
        """The raw socket path of this bus (drivers/frame_io.py), None for the Message API."""
        io = self._io
        return io if isinstance(io, SocketcanIO | UdpMulticastIO) else None

    @property
    def setpoint_limits(self) -> tuple[float, int, float]:
        """The encoder's (limit [bar], limit raw, bar per raw step)."""
        e = self._encoder
        return e.limit_bar, e.limit_raw, e.scale_bar

    def tx_plan(self) -> list[tuple[TxFrame, int, int, int]]:
        """(frame, first channel, channels, CRC seed) of the banks, then the gripper."""
        return [(s.frame, s.start, s.count, s.seed) for s in self._tx]

    def tx_state(self) -> tuple[list[int], int, int, float]:
        """(each stream's next alive counter, writes until the gripper is due, forced gripper
        frames left, the gripper value last sent)."""
        return [s.counter for s in self._tx], self._grip_wait, self._grip_burst, self._grip_sent

    def set_tx_state(self, counters: list[int], wait: int, burst: int, sent: float,
                     sent_ok: int = 0) -> None:
        """Take back what `tx_state` gave, after `sent_ok` frames were sent elsewhere."""
        for s, k in zip(self._tx, counters, strict=True):
            s.counter = k
        self._grip_wait, self._grip_burst, self._grip_sent = wait, burst, sent
        self.counters["tx_ok"] += sent_ok

    def count_tx_failure(self, exc: BaseException) -> None:
        """A send made elsewhere failed: counted as `write` counts its own."""
        self.counters[tx_failure_counter(exc)] += 1
        self.last_error = exc

    def rx_plan(self) -> list[tuple[int, int, int, int, int, int]]:
        """(can_id, kind, CRC seed, bank, first channel, channels) of each expected stream;
        kinds: 0 a bank's feedback, 1 the gripper's, 2 NodeStatus."""
        return [(can_id, s.kind, s.seed, s.bank, s.start, s.count) for can_id, s in
                self._rx.items()]

    def rx_state(self) -> tuple[list[int], list[int], int, float]:
        """(each expected stream's last alive counter, each bank's last feedback, the last
        heartbeat, the gripper's measured pressure): what `poll` keeps between frames."""
        return ([s.last_counter for s in self._rx.values()], list(self._feedback_ns),
                self._heartbeat_ns, self.measured_gripper_bar)

    def set_rx_state(self, last_counters: list[int], feedback_ns: list[int], heartbeat_ns: int,
                     gripper_bar: float, vented: bool, status: bytes | None,
                     counted: dict[str, int]) -> None:
        """Take back what `rx_state` gave, after frames were read elsewhere with `_handle`'s
        rules: the node's Vented flag, its latest status frame (None: no new one) and the
        counters of those frames."""
        for s, k in zip(self._rx.values(), last_counters, strict=True):
            s.last_counter = k
        self._feedback_ns[:] = feedback_ns
        self._heartbeat_ns = heartbeat_ns
        self.measured_gripper_bar = gripper_bar
        self.node_reports_vented = vented
        if status is not None:
            self._status = decode_status(status)
        for name, n in counted.items():
            self.counters[name] += n

    # ---- receive --------------------------------------------------------------------

    def poll(self, now_ns: int) -> None:
        """Drain received frames without blocking; `now_ns` stamps what arrived."""
        recv = self._io.recv
        rx = self._rx
        counters = self.counters
        for _ in range(MAX_FRAMES_PER_POLL):
            try:
                got = recv()
            except Exception as exc:  # a dead interface must not stop the control loop
                counters["rx_errors"] += 1
                self.last_error = exc
                return
            if got is None:
                return
            can_id, flags, data = got
            if flags & ECHO:
                continue
            counters["rx_frames"] += 1
            try:
                self._handle(can_id, flags, data, rx, counters, now_ns)
            except Exception as exc:  # a frame python-can built oddly: count, go on
                counters["malformed_frames"] += 1
                self.last_error = exc
        counters["rx_backlog"] += 1

    def _handle(self, can_id: int, flags: int, data: bytes | bytearray,
                rx: dict[int, _RxStream], counters: dict[str, int], now_ns: int) -> None:
        if flags & ERROR:
            count_error_frame(counters, can_id)
            return
        if flags & GARBLED:
            counters["malformed_frames"] += 1
            return
        stream = None if flags & EXTENDED else rx.get(can_id)
        if stream is None:
            if not flags & EXTENDED and can_id in self._tx_ids:
                counters["foreign_setpoints"] += 1
            else:
                counters["unknown_frames"] += 1
            return
        if flags & ODD or len(data) != FRAME_DLC:
            counters["malformed_frames"] += 1
            return
        if not crc_ok(data, stream.seed):
            counters["crc_errors"] += 1
            return
        kind = stream.kind
        if kind == _STATUS:
            fields = decode_status(data)
            if fields is None:
                counters["malformed_frames"] += 1
                return
            if fields.version != PROTOCOL_VERSION:
                counters["version_mismatch"] += 1
                return
            self._status = fields
            self._heartbeat_ns = now_ns
            counters["heartbeats"] += 1
        elif kind == _FEEDBACK:
            pressures_into(data, self.measured_bar, stream.start, stream.count,
                           self._scale_bar)
            self._feedback_ns[stream.bank] = now_ns
            self.node_reports_vented = bool(data[6] & VENT_FLAG)
            counters["feedback_frames"] += 1
        else:
            self.measured_gripper_bar = pressure(data[0], self._scale_bar)
            counters["feedback_frames"] += 1
        counter = data[6] & COUNTER_MASK
        last = stream.last_counter
        if last >= 0 and counter != ((last + 1) & COUNTER_MASK):
            counters["sequence_errors"] += 1
        stream.last_counter = counter

    # ---- node health ----------------------------------------------------------------

    def heartbeat_age_s(self, now_ns: int) -> float:
        """Seconds since the last valid NodeStatus frame; inf before the first."""
        if self._heartbeat_ns < 0:
            return math.inf
        return (now_ns - self._heartbeat_ns) * 1e-9

    def feedback_age_s(self, now_ns: int) -> float:
        """Age of the stalest bank's latest feedback; inf until every bank reported."""
        oldest = min(self._feedback_ns)
        return math.inf if oldest < 0 else (now_ns - oldest) * 1e-9

    def node_alive(self, now_ns: int) -> bool:
        return self.heartbeat_age_s(now_ns) < self.cfg.heartbeat_timeout_s

    @property
    def node_state(self) -> NodeState | None:
        """State from the latest heartbeat; None before the first."""
        return None if self._status is None else self._status.state

    @property
    def node_faults(self) -> Fault:
        return Fault(0) if self._status is None else Fault(self._status.faults)

    @property
    def node_vent_reason(self) -> VentReason | None:
        return None if self._status is None else self._status.vent_reason

    @property
    def node_counters(self) -> dict[str, int]:
        """The node's own wrapping (mod 256) reject counters from its latest heartbeat."""
        s = self._status
        if s is None:
            return {}
        return {"rejected": s.rejected, "crc_errors": s.crc_errors,
                "counter_errors": s.counter_errors, "limit_errors": s.limit_errors}

    # ---- lifetime -------------------------------------------------------------------

    def close(self) -> None:
        """Shut the bus down if this driver opened it (a bus passed in stays the caller's)."""
        if self._closed:
            return
        self._closed = True
        if self._owns_bus:
            self._bus.shutdown()

    def __enter__(self) -> ValveDriver:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
