"""Classification of CAN bus trouble into counter names (never exceptions for the caller).

Error frames follow SocketCAN's convention (linux/can/error.h): python-can delivers them
with `is_error_frame=True` and the error class bits in `arbitration_id`. Interfaces that
report errors differently still land in `error_frames`.
"""

from __future__ import annotations

import errno

import can

CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100

# Error class bit -> counter bumped in addition to "error_frames".
ERROR_CLASS_COUNTERS: tuple[tuple[int, str], ...] = (
    (CAN_ERR_BUSOFF, "bus_off"),
    (CAN_ERR_BUSERROR | CAN_ERR_PROT, "bus_errors"),
    (CAN_ERR_CRTL, "controller_errors"),
    (CAN_ERR_ACK, "no_ack"),
    (CAN_ERR_TX_TIMEOUT, "tx_timeouts"),
    (CAN_ERR_RESTARTED, "controller_restarts"),
)

ERROR_COUNTER_NAMES: tuple[str, ...] = ("error_frames", *(n for _, n in ERROR_CLASS_COUNTERS))


def count_error_frame(counters: dict[str, int], error_class: int) -> None:
    counters["error_frames"] += 1
    for mask, name in ERROR_CLASS_COUNTERS:
        if error_class & mask:
            counters[name] += 1


_QUEUE_FULL_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN})
_BUS_DOWN_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF})


def tx_failure_counter(exc: BaseException) -> str:
    """Counter name for a failed `bus.send`."""
    if isinstance(exc, can.CanTimeoutError):
        return "tx_queue_full"
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    if code in _QUEUE_FULL_ERRNOS:
        return "tx_queue_full"
    if code in _BUS_DOWN_ERRNOS:
        return "tx_bus_down"
    text = str(exc).lower()
    # python-can's socketcan says "Transmit buffer full"; virtual says "Could not send
    # message to one or more recipients" when a receiver queue is full.
    if "buffer full" in text or "one or more recipients" in text:
        return "tx_queue_full"
    return "tx_errors"
