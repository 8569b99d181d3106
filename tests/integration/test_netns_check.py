"""drivers.netns: udp_multicast is accepted only inside a private network namespace with `lo`
alone, and refused everywhere else with the configuration's clear message.

Host unit tests (not vcan-marked): a fake /proc for each rule, this very process (in the
host's namespace on any CI machine), and real namespaces made with `unshare -n` where the host
allows it (the netns rig in .ci/test-suite needs them anyway, and fails rather than skips).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import netns
from softarmd.daemon.config import ConfigError, DaemonConfig

REPO = Path(__file__).resolve().parents[2]
TODAYS_MESSAGE = "multicast CAN-over-UDP is not supported"


def fake_proc(root: Path, *, own: str | None = "net:[4026532174]", init: str | None = None,
              per_net: bool = True, init_only: bool = False) -> Path:
    """A directory shaped like the parts of /proc the check reads."""
    for pid, link in (("self", own), ("1", init)):
        if link is not None:
            (root / pid / "ns").mkdir(parents=True)
            (root / pid / "ns" / "net").symlink_to(link)
    core = root / "sys" / "net" / "core"
    core.mkdir(parents=True)
    if per_net:
        (core / "somaxconn").write_text("4096\n")
    if init_only:
        (core / "netdev_max_backlog").write_text("1000\n")
    return root


def test_a_private_namespace_with_lo_alone_is_confined(tmp_path: Path) -> None:
    proc = fake_proc(tmp_path, init="net:[4026531833]")
    assert netns.confinement_problem(proc, interfaces=["lo"]) is None
    # PID 1's link unreadable (the usual case without root) is no reason to refuse.
    proc2 = fake_proc(tmp_path / "b", init=None)
    assert netns.confinement_problem(proc2, interfaces=["lo"]) is None


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"own": None}, "not readable"),
    ({"init": "net:[4026532174]"}, "PID 1's network namespace"),
    ({"per_net": False}, "cannot tell"),
    ({"init_only": True}, "initial"),
])
def test_each_sign_of_the_host_namespace_refuses(tmp_path: Path, kwargs: dict,
                                                 words: str) -> None:
    problem = netns.confinement_problem(fake_proc(tmp_path, **kwargs), interfaces=["lo"])
    assert problem is not None and words in problem


@given(st.lists(st.sampled_from(["lo", "eth0", "vcan0", "wlan0", "docker0", "veth1", "ifb0"]),
                max_size=5).filter(lambda names: names != ["lo"]))
def test_any_interface_but_lo_alone_refuses(names: list[str]) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        problem = netns.confinement_problem(fake_proc(Path(d)), interfaces=names)
    assert problem is not None and "interfaces" in problem


def test_this_process_in_the_host_namespace_is_refused() -> None:
    if netns.interface_names() == ["lo"] and netns.confinement_problem() is None:
        pytest.skip("the unit tests themselves run inside a private network namespace")
    assert not netns.is_confined()
    with pytest.raises(ConfigError) as e:
        DaemonConfig.default().with_overrides(
            {"can": {"interface": "udp_multicast", "channel": "239.74.163.2"}})
    assert TODAYS_MESSAGE in str(e.value) and "private network namespace" in str(e.value)


def test_other_multicast_names_are_refused_whatever_the_namespace() -> None:
    with pytest.raises(ConfigError) as e:
        DaemonConfig.default().with_overrides({"can": {"interface": "udp_multicast2"}})
    assert TODAYS_MESSAGE in str(e.value)


def test_the_daemons_can_option_is_validated_like_the_file() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "softarmd.daemon.main", "--no-record",
         "--can", "udp_multicast:239.74.163.2"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and TODAYS_MESSAGE in out.stderr, out.stderr


_IN_NETNS = (
    "import sys; from drivers import netns; from softarmd.daemon.config import DaemonConfig\n"
    "print(netns.confinement_problem())\n"
    "c = DaemonConfig.default().with_overrides("
    "{'can': {'interface': 'udp_multicast', 'channel': '239.74.163.2'}})\n"
    "print(c.can.interface)\n"
)


def _unshare_argv() -> list[str]:
    import os

    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1) here")
    return ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]


def _in_new_netns(setup: str) -> subprocess.CompletedProcess:
    script = f"{setup} exec {sys.executable} -c \"$0\""
    out = subprocess.run([*_unshare_argv(), "sh", "-c", script, _IN_NETNS], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    if "unshare failed" in out.stderr or "Operation not permitted" in out.stderr:
        pytest.skip(f"this host allows no network namespace: {out.stderr.strip()}")
    return out


def test_a_real_private_namespace_accepts_udp_multicast() -> None:
    out = _in_new_netns("ip link set lo up &&")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", "udp_multicast"], out.stdout


def test_a_real_namespace_with_another_interface_refuses() -> None:
    if shutil.which("ip") is None:
        pytest.skip("no ip(8) here")
    out = _in_new_netns("ip link add sa0 type veth peer name sa1 &&")
    assert out.returncode != 0 and TODAYS_MESSAGE in out.stderr, out.stderr
    assert "interfaces" in out.stdout, out.stdout
