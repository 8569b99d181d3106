"""Is this process confined to a private network namespace with loopback alone?

python-can's `udp_multicast` carries CAN frames as IP multicast: in the host's namespace they
reach every process of the machine that joined the group (another rig, another user's test)
and, with a route, the segment. Inside a network namespace that holds nothing but `lo` they
reach only the processes of that namespace, which makes it a cross-process bus for hosts
without vcan0 (docs/integration.md). The daemon's configuration accepts that interface only
when `confinement_problem()` finds nothing wrong.

Three checks, all answered by the kernel for the calling process, none by configuration or
environment:

1. Where PID 1's namespace link is readable (root, outside a sandbox), ours must differ from it.
   It is often not readable (ptrace rules: unprivileged users, user namespaces, containers),
   so this check alone would refuse every `unshare -rn`.
2. The network sysctl tree must be the one of a namespace other than the initial one: the
   kernel registers `net.core.netdev_max_backlog` in the initial namespace only, and resolves
   `/proc/sys/net` against the reading task's own namespace, so the file is absent in every
   other one. `net.core.somaxconn` (registered in every namespace) must be present, which
   proves that /proc is mounted and shows the net tree at all.
3. The only network interface is `lo` (`if_nameindex`, a syscall in our namespace): a
   namespace with an uplink (a container's eth0) is not private.

Check 2 could be fooled by a bind mount over /proc/sys, which needs mount privileges; check 3
cannot: it asks the kernel about the namespace the socket calls run in, so a process in the
host's namespace (which has more than `lo` on any networked machine) is always refused.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

_PROC = Path("/proc")
# Registered by the kernel for the initial network namespace only (net/core/sysctl_net_core.c).
_INIT_NET_ONLY = "sys/net/core/netdev_max_backlog"
# Registered in every network namespace.
_PER_NET = "sys/net/core/somaxconn"
LOOPBACK = "lo"


def _netns_link(proc: Path, pid: str) -> str | None:
    try:
        return os.readlink(proc / pid / "ns" / "net")
    except OSError:
        return None


def interface_names() -> list[str]:
    """Names of this process's network namespace's interfaces."""
    return [name for _, name in socket.if_nameindex()]


def confinement_problem(proc: Path = _PROC, interfaces: list[str] | None = None) -> str | None:
    """None when this process runs in a private network namespace whose only interface is
    `lo`; otherwise why not, in a few words. `proc` and `interfaces` are for tests."""
    own = _netns_link(proc, "self")
    if own is None:
        return f"{proc}/self/ns/net is not readable (no procfs?)"
    init = _netns_link(proc, "1")
    if init is not None and init == own:
        return f"the process shares PID 1's network namespace ({own})"
    if not (proc / _PER_NET).exists():
        return f"{proc}/{_PER_NET} is missing: cannot tell which network namespace this is"
    if (proc / _INIT_NET_ONLY).exists():
        return "the process runs in the host's (initial) network namespace"
    names = interface_names() if interfaces is None else interfaces
    if names != [LOOPBACK]:
        return f"the network namespace has interfaces {names}, not {LOOPBACK!r} alone"
    return None


def is_confined() -> bool:
    """True inside a private network namespace with `lo` alone (see `confinement_problem`)."""
    return confinement_problem() is None
