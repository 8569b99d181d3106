"""Real-time plumbing: the loop's waits between cycles and keeping the companion off the core's
CPU. Behaviour only; how well they keep time is bench_loop's to measure."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from softarmd.daemon import rt

REPO = Path(__file__).resolve().parents[1]


def test_the_deadline_sleeper_never_returns_before_its_deadline() -> None:
    s = rt.DeadlineSleeper()
    for _ in range(20):
        deadline = time.monotonic_ns() + 2_000_000
        s.sleep_until(deadline)
        assert time.monotonic_ns() >= deadline
    s.sleep_until(time.monotonic_ns() - 1_000_000)  # a deadline already past: no wait


def test_the_polling_sleeper_polls_to_a_quarter_period_before_then_sleeps_to_the_deadline(
        monkeypatch) -> None:
    period = 4_000_000
    handed: list[tuple[int, int]] = []
    real = rt.DeadlineSleeper.sleep_until

    def record(self, deadline_ns: int) -> None:
        handed.append((time.monotonic_ns(), deadline_ns))
        real(self, deadline_ns)

    monkeypatch.setattr(rt.DeadlineSleeper, "sleep_until", record)
    s = rt.make_sleeper("poll", period)
    assert isinstance(s, rt.PollingSleeper) and s.margin_ns == period // 4
    for _ in range(10):
        deadline = time.monotonic_ns() + period
        s.sleep_until(deadline)
        assert time.monotonic_ns() >= deadline
        called_at, passed = handed[-1]
        assert passed == deadline
        assert called_at >= deadline - period // 4  # it polled until then, not slept
    assert type(rt.make_sleeper("sleep", period)) is rt.DeadlineSleeper


AVOID = r"""
import json, os, sys, threading
sys.path.insert(0, sys.argv[1])
from softarmd.daemon.rt import process_avoid_cpu
stop = threading.Event()
t = threading.Thread(target=stop.wait)
t.start()
note = process_avoid_cpu(1)
later = threading.Thread(target=lambda: print(json.dumps(sorted(os.sched_getaffinity(0)))))
later.start(); later.join()  # started afterwards: inherits its creator's mask
tasks = {tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}
stop.set(); t.join()
print(json.dumps({"note": note, "tasks": tasks}))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or 1 not in os.sched_getaffinity(0),
                    reason="needs CPU 1 and another")
def test_the_companion_keeps_every_thread_off_the_cores_cpu() -> None:
    out = subprocess.run([sys.executable, "-c", AVOID, str(REPO)], capture_output=True,
                         text=True, timeout=60, check=True).stdout.splitlines()
    later = json.loads(out[0])
    info = json.loads(out[-1])
    assert 1 not in later
    assert len(info["tasks"]) >= 2
    assert all(1 not in cpus and cpus for cpus in info["tasks"].values()), info
    assert info["note"].startswith("companion kept off CPU 1 (")
