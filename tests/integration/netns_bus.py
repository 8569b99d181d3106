"""A private network namespace made by the test: a cross-process CAN bus on hosts without vcan0.

`NetnsBus.start()` runs a holder process under `unshare -n` (root) or `unshare -rn` (a user
namespace too, without root) that brings `lo` up, routes multicast (224.0.0.0/4) to `lo`
only, and then waits for its stdin to close. Children join its namespace with `nsenter`
(`wrap(argv)`), so daemon and plant are separate processes on python-can's `udp_multicast`
bus there, which the daemon accepts only in such a namespace (drivers/netns.py). Nothing in
it reaches the host's network: the namespace has no interface but `lo`.

Zenoh crosses the namespace boundary over a `unixsock-stream` endpoint: a Unix socket is a
file, so the test's own session (outside) and softarmctl reach the daemon inside.

udp_multicast loops every frame back to the bus that sent it (all buses bind one group and
port); the daemon's driver drops its own by a tag in the record (drivers/frame_io.py), as
SocketCAN never delivers them. Real SocketCAN semantics (error frames from the
controller, DLC rules, bus-off, AF_CAN hardening) stay in the vcan suite.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

GROUP = "239.74.163.2"  # python-can's default IPv4 group; nothing outside can hear it
CAN_SPEC = f"udp_multicast:{GROUP}"

# The holder: loopback up, multicast routed to lo only, then alive until stdin closes (the
# test process dying closes it too, so no namespace outlives its test).
_HOLDER = ("ip link set lo up && ip route add 224.0.0.0/4 dev lo && echo ready && "
           "read _ignored; exit 0")


class NetnsError(RuntimeError):
    """The namespace could not be made here (no unshare, or the kernel refuses)."""


def unshare_argv() -> list[str]:
    """`unshare -n` as root; `unshare -rn` (user namespace mapping us to root) otherwise."""
    if shutil.which("unshare") is None or shutil.which("nsenter") is None:
        raise NetnsError("unshare(1)/nsenter(1) (util-linux) are not installed")
    if shutil.which("ip") is None:
        raise NetnsError("ip(8) (iproute2) is not installed")
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]


class NetnsBus:
    """The namespace, its holder process, and how to start children inside it."""

    can_spec = CAN_SPEC
    group = GROUP

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.holder: subprocess.Popen | None = None
        self._root = os.geteuid() == 0

    def start(self) -> NetnsBus:
        argv = [*unshare_argv(), "sh", "-c", _HOLDER]
        self.holder = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)
        line = self.holder.stdout.readline()  # "ready", or EOF when the setup failed
        if line.strip() != "ready":
            self.close()
            err = self.holder.stderr.read() if self.holder.stderr else ""
            raise NetnsError(f"{' '.join(argv)} failed: {err.strip() or 'no output'}")
        return self

    @property
    def pid(self) -> int:
        assert self.holder is not None, "start() first"
        return self.holder.pid

    def wrap(self, argv: Sequence[str], realtime: bool = False) -> list[str]:
        """`argv` run inside the namespace (nsenter and chrt exec it: the child's pid is its
        own); `realtime`: under SCHED_FIFO where permitted (`rt_prefix`)."""
        enter = ["nsenter", "-t", str(self.pid), "-n"]
        if not self._root:  # the namespace belongs to our user namespace
            enter += ["-U", "--preserve-credentials"]
        return [*enter, "--", *(rt_prefix() if realtime else []), *argv]

    def run(self, argv: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess:
        return subprocess.run(self.wrap(argv), capture_output=True, text=True, timeout=timeout_s)

    def close(self) -> None:
        h = self.holder
        if h is None:
            return
        if h.poll() is None:
            try:
                h.stdin.close()  # the holder's `read` returns: it exits
            except OSError:
                pass
            try:
                h.wait(self.timeout_s)
            except subprocess.TimeoutExpired:
                h.kill()
                h.wait(self.timeout_s)


RT_PRIORITY = 50  # below the daemon's own loop.priority default (80), above all normal work
# test_netns_handover's daemon core (loop.priority, with loop.sched_fifo): above the plant and
# the daemon's companion (SCHED_FIFO 10), so neither delays a cycle, as on a lab's host; below
# that test's sentinels (RT_PRIORITY + 10), which must see every stall of the host.
RIG_CORE_PRIORITY = RT_PRIORITY + 5


def rt_prefix() -> list[str]:
    """`chrt -f 50` where SCHED_FIFO is permitted (root), else nothing.

    Daemon and plant of the rig run at a real-time priority, as the lab's systemd unit runs
    the daemon and as the plant's hardware is never starved by the host's other work: on a
    2-core host shared with other jobs, normal priority left the loop and the mocap stream
    stalled past the rig's limits (docs/integration.md). The kernel's RT throttling (95 % of
    each second) bounds what they can take from the rest.
    """
    if shutil.which("chrt") is None:
        return []
    ok = subprocess.run(["chrt", "-f", str(RT_PRIORITY), "true"], capture_output=True)
    return ["chrt", "-f", str(RT_PRIORITY)] if ok.returncode == 0 else []


def unix_endpoint(path: Path) -> str:
    """A Zenoh unixsock-stream endpoint on `path` (a socket path is at most 107 bytes)."""
    s = str(path)
    if len(s.encode()) > 107:
        raise ValueError(f"unix socket path too long ({len(s)} bytes): {s}")
    return f"unixsock-stream/{s}"


# A flood sender for the namespace's bus: error frames and frames on IDs outside the node's
# block through python-can's udp_multicast (what the daemon's bus receives), paced in 10 ms
# bursts like the SocketCAN one in procs.py.
_FLOOD_SCRIPT = r"""
import sys, time
import can
group = sys.argv[1]
err_hz, unk_hz, duration_s = (float(a) for a in sys.argv[2:5])
bus = can.Bus(interface="udp_multicast", channel=group)
err = can.Message(arbitration_id=0x008 | 0x080, is_error_frame=True, dlc=8, data=bytes(8),
                  is_extended_id=False)
ids = [i for i in range(0x011, 0x7F0, 0x1D) if not 0x220 <= i < 0x240]
unk = [can.Message(arbitration_id=cid, is_extended_id=False,
                   data=bytes((k * 37 + j) & 0xFF for j in range(k % 9)))
       for k, cid in enumerate(ids)]
sent = [0, 0]
errors = 0
acc_e = acc_u = 0.0
k = 0
print("flood ready", flush=True)
t0 = time.monotonic()
next_t = t0
while time.monotonic() - t0 < duration_s:
    now = time.monotonic()
    if now < next_t:
        time.sleep(next_t - now)
        continue
    next_t += 0.01
    acc_e += err_hz * 0.01
    acc_u += unk_hz * 0.01
    while acc_e >= 1 or acc_u >= 1:
        for kind, take, msg in ((0, acc_e >= 1, err), (1, acc_u >= 1, unk[k % len(unk)])):
            if not take:
                continue
            try:
                bus.send(msg)
                sent[kind] += 1
            except can.CanError:
                errors += 1
        if acc_u >= 1:
            acc_u -= 1
            k += 1
        if acc_e >= 1:
            acc_e -= 1
bus.shutdown()
print(f"flood sent={sum(sent)} sent_error={sent[0]} sent_unknown={sent[1]} errors={errors} "
      f"seconds={time.monotonic() - t0:.3f}", flush=True)
"""


def flood_argv(error_hz: float, unknown_hz: float, duration_s: float) -> list[str]:
    return [sys.executable, "-c", _FLOOD_SCRIPT, GROUP, repr(error_hz), repr(unknown_hz),
            repr(duration_s)]
