"""sim_bus.experiments.host_stalls: the interval arithmetic on recorded stalls (the sentinel
processes themselves run in the netns hand-over test and in bench_loop --sentinels)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bus.experiments.host_stalls import PERIOD_NS, HostSentinels

t = st.integers(0, 50_000_000)


def _recorded(stalls: list[tuple[int, int]]) -> HostSentinels:
    """Sentinels that have stopped with these stalls (no process started)."""
    host = object.__new__(HostSentinels)
    host.stalls = np.array([(a, a + d) for a, d in stalls], np.int64).reshape(-1, 2)
    host.cpus = np.zeros(len(stalls), np.int64)
    return host


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(t, st.integers(PERIOD_NS, 60_000_000)), max_size=12),
       st.lists(st.tuples(t, st.integers(0, 5_000_000)), min_size=1, max_size=20))
def test_many_intervals_at_once_overlap_as_one_at_a_time(stalls, intervals) -> None:
    host = _recorded(stalls)
    t0 = np.array([a for a, _ in intervals], np.int64)
    t1 = t0 + np.array([d for _, d in intervals], np.int64)
    assert host.overlapping(t0, t1).tolist() == [host.overlaps(int(a), int(b))
                                                  for a, b in zip(t0, t1, strict=True)]


def test_the_longest_stall_counts_beyond_the_period() -> None:
    host = _recorded([(1_000_000, PERIOD_NS + 400_000), (9_000_000, PERIOD_NS + 7_000_000)])
    assert host.lengths_ns.tolist() == [400_000, 7_000_000]
    assert host.longest_within(0, 2_000_000) == 400_000
    assert host.longest_within(0, 20_000_000) == 7_000_000
    assert host.longest_within(30_000_000, 40_000_000) == 0
    assert not host.overlaps(30_000_000, 40_000_000)
