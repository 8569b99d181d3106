"""Setpoint frame encoder: THE one place that enforces the wire pressure limit.

Every setpoint value put on the bus passes through `SetpointEncoder.to_raw` semantics:
NaN, +-inf, negative (and -0.0) -> 0; above the limit -> the limit; the limit itself is
configurable but never above the DBC setpoint maximum (1.2 bar).

Why a compiled path instead of cantools' `Message.encode` on every cycle: the generic
encode costs ~15 us (strict) / ~6 us (non-strict, which silently wraps out-of-range raw
values) per frame, plus building its input dict and the CRC, which leaves no headroom
under the 20 us encode+send budget once python-can's send is added. The frame layout is
byte-aligned (6 x uint8, counter nibble, flag bits, CRC byte), so packing it is a few
integer stores. `protocol.layout()` checks at start-up that the DBC still has exactly
this layout, and the tests check byte-equality with cantools for arbitrary inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from drivers import protocol
from drivers.crc8 import TABLE, XOR_OUT
from drivers.protocol import CHANNELS_PER_BANK, COUNTER_MASK, VENT_FLAG

_INF = math.inf


class SetpointEncoder:
    """Sanitises pressures and packs setpoint frames into preallocated buffers."""

    __slots__ = ("limit_bar", "limit_raw", "scale_bar")

    def __init__(self, limit_bar: float | None = None) -> None:
        lay = protocol.layout()
        if limit_bar is None:
            limit_bar = lay.wire_limit_bar
        self.limit_bar = protocol.check_limit_bar(limit_bar)
        self.scale_bar = lay.pressure_scale_bar
        self.limit_raw = protocol.limit_raw(self.limit_bar)  # never above limit_bar

    def to_raw(self, pressure_bar: float) -> int:
        """Raw wire value of one setpoint (same rule as `encode_into`)."""
        if 0.0 < pressure_bar < _INF:  # False for NaN, inf, negatives, -0.0
            if pressure_bar >= self.limit_bar:
                return self.limit_raw
            raw = round(pressure_bar / self.scale_bar)  # cantools' rounding
            return raw if raw < self.limit_raw else self.limit_raw
        return 0

    def encode_into(
        self,
        buf: bytearray,
        values: Sequence[float],
        start: int,
        count: int,
        counter: int,
        vent: bool,
        crc_seed: int,
    ) -> None:
        """Pack values[start:start+count] (count <= 6) into the 8-byte `buf`.

        Channels past `count` are sent as 0. `crc_seed` is `crc8.data_id_seed(can_id)`.
        Raises TypeError if a value is not a real number (nothing is written then that
        could pass as a frame: the caller does not send `buf`).
        """
        lim = self.limit_raw
        lim_bar = self.limit_bar
        scale = self.scale_bar
        table = TABLE
        crc = crc_seed
        stop = start + count
        j = start
        for i in range(CHANNELS_PER_BANK):
            raw = 0
            if j < stop:
                p = values[j]
                if 0.0 < p < _INF:
                    if p >= lim_bar:
                        raw = lim
                    else:
                        raw = round(p / scale)
                        if raw > lim:
                            raw = lim
            buf[i] = raw
            crc = table[crc ^ raw]
            j += 1
        b6 = (counter & COUNTER_MASK) | (VENT_FLAG if vent else 0)
        buf[6] = b6
        buf[7] = table[crc ^ b6] ^ XOR_OUT
