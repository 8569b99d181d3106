"""systemd units: `systemd-analyze verify` on each, plus static checks of what the daemon relies on.

`verify` insists that every ExecStart= binary exists, and softarmd/softarm-sim are only there
after installation. So the units are verified unchanged inside a temporary root (`--root`):
the host's system units (for sysinit.target, network-online.target ...) are copied in, ours go
to /etc/systemd/system, and each command they run gets an executable stub at the path systemd
resolves it to.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib
from collections import defaultdict
from pathlib import Path

import pytest

from softarmd.daemon.config import DEFAULT_CONFIG_PATH, DaemonConfig, LoopConfig

ROOT = Path(__file__).resolve().parents[1]
UNIT_DIR = ROOT / "systemd"
UNITS = sorted(p.name for p in UNIT_DIR.glob("*.service"))
HOST_UNIT_DIRS = (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
EXEC_KEYS = ("ExecStartPre", "ExecStart", "ExecStartPost", "ExecReload", "ExecStop",
             "ExecStopPost", "ExecCondition")
VERIFY_TIMEOUT_S = 60


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """{section: {key: [values in order]}}; repeated keys (ExecStart=, SystemCallFilter=) kept."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        header = re.fullmatch(r"\[(.+)\]", line)
        if header:
            current = sections.setdefault(header.group(1), defaultdict(list))
            continue
        assert current is not None, f"{path.name}: {line!r} outside any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: {line!r} is not key=value"
        current[key.strip()].append(value.strip())
    return sections


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit.get(section, {}).get(key, [])
    assert len(values) == 1, f"[{section}] {key}= expected once, found {values}"
    return values[0]


def commands(unit: dict[str, dict[str, list[str]]]) -> list[tuple[str, str]]:
    """(prefix flags, argv[0]) of every Exec*= line."""
    out = []
    for key in EXEC_KEYS:
        for value in unit.get("Service", {}).get(key, []):
            match = re.match(r"([-@:+!]*)(\S+)", value)
            assert match, value
            out.append((match.group(1), match.group(2)))
    return out


@pytest.fixture(scope="module")
def units() -> dict[str, dict[str, dict[str, list[str]]]]:
    assert UNITS, f"no units in {UNIT_DIR}"
    return {name: parse_unit(UNIT_DIR / name) for name in UNITS}


def test_the_expected_files_ship() -> None:
    names = {p.name for p in UNIT_DIR.iterdir()}
    for name in ("softarmd.service", "softarm-sim.service", "softarm-vcan.service",
                 "80-vcan0.netdev", "80-vcan0.network", "softarm.sysusers", "README.md"):
        assert name in names, f"systemd/{name} missing"


# --- systemd-analyze verify -------------------------------------------------------------------


@pytest.fixture(scope="module")
def verify_root(tmp_path_factory: pytest.TempPathFactory,
                units: dict[str, dict[str, dict[str, list[str]]]]) -> Path:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    host_units = next((d for d in HOST_UNIT_DIRS if (d / "sysinit.target").exists()), None)
    if host_units is None:
        pytest.skip("no system unit directory with sysinit.target on this host")
    root = tmp_path_factory.mktemp("root")
    shutil.copytree(host_units, root / "usr/lib/systemd/system", symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for name in UNITS:
        shutil.copy(UNIT_DIR / name, etc / name)
    for unit in units.values():
        for _, exe in commands(unit):
            # Bare names resolve through systemd's fixed search path, /usr/bin among it.
            stub = root / exe.lstrip("/") if exe.startswith("/") else root / "usr/bin" / exe
            stub.parent.mkdir(parents=True, exist_ok=True)
            stub.write_text("#!/bin/sh\nexit 0\n")
            stub.chmod(0o755)
    return root


@pytest.mark.parametrize("name", UNITS)
def test_systemd_analyze_verify(verify_root: Path, name: str) -> None:
    result = subprocess.run(
        ["systemd-analyze", "verify", f"--root={verify_root}", "--man=no", name],
        capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S, check=False)
    # verify returns 0 on mere warnings (unknown keys, unparsable values): any line about our
    # unit counts as a failure too.
    ours = [line for line in (result.stdout + result.stderr).splitlines()
            if name in line or "softarm" in line]
    assert result.returncode == 0 and not ours, result.stdout + result.stderr


def test_verify_catches_a_broken_unit(verify_root: Path) -> None:
    """The check above can fail: a typo'd key and a missing binary are both reported."""
    broken = (UNIT_DIR / "softarmd.service").read_text()
    broken = broken.replace("Type=notify", "Typ=notify").replace(
        "/usr/local/bin/softarmd", "/usr/local/bin/softarmd-missing")
    path = verify_root / "etc/systemd/system/softarm-broken.service"
    path.write_text(broken)
    try:
        result = subprocess.run(
            ["systemd-analyze", "verify", f"--root={verify_root}", "--man=no", path.name],
            capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S, check=False)
    finally:
        path.unlink()
    output = result.stdout + result.stderr
    assert "Unknown key" in output and "Typ" in output, output
    assert result.returncode != 0 and "softarmd-missing" in output, output


@pytest.mark.parametrize("name", ["softarmd.service", "softarm-sim.service"])
def test_hardening_exposure_stays_low(verify_root: Path, name: str) -> None:
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", f"--root={verify_root}", name],
        capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S, check=False)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout)
    if match is None:
        pytest.skip(f"systemd-analyze security --offline unsupported here: {result.stderr[:200]}")
    # 1.9 / 1.8 when written; the scale is 0 (locked down) .. 10 (nothing restricted).
    assert float(match.group(1)) <= 2.5, result.stdout


# --- static checks ----------------------------------------------------------------------------


def test_daemon_unit_is_notify_with_watchdog(units: dict) -> None:
    unit = units["softarmd.service"]
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    watchdog = one(unit, "Service", "WatchdogSec")
    assert re.fullmatch(r"\d+(\.\d+)?s?", watchdog) and float(watchdog.rstrip("s")) > 0
    assert float(watchdog.rstrip("s")) == 2
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "RestartSec") == "1"


def test_exec_start_matches_console_scripts_and_config_path(units: dict) -> None:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name, program in (("softarmd.service", "softarmd"), ("softarm-sim.service",
                                                              "softarm-sim")):
        exec_start = one(units[name], "Service", "ExecStart").split()
        assert program in scripts, f"{program} is not a console script in pyproject.toml"
        assert exec_start[0] == f"/usr/local/bin/{program}"
        assert exec_start[1:] == ["--config", str(DEFAULT_CONFIG_PATH)]


@pytest.mark.parametrize("name", UNITS)
def test_no_private_network(units: dict, name: str) -> None:
    # vcan0/can0 live in the host's network namespace; a private one would hide them.
    values = units[name].get("Service", {}).get("PrivateNetwork", [])
    assert all(v.lower() in ("no", "false", "0", "off") for v in values), values


@pytest.mark.parametrize("name", ["softarmd.service", "softarm-sim.service"])
def test_can_and_zenoh_address_families_allowed(units: dict, name: str) -> None:
    families = units[name]["Service"]["RestrictAddressFamilies"]
    assert len(families) == 1 and not families[0].startswith("~"), families
    assert set(families[0].split()) >= {"AF_CAN", "AF_NETLINK", "AF_INET", "AF_INET6", "AF_UNIX"}


def test_daemon_unit_allows_what_the_loop_config_accepts(units: dict) -> None:
    service = units["softarmd.service"]["Service"]
    # Highest SCHED_FIFO priority the config accepts must be grantable under LimitRTPRIO.
    highest = max(p for p in range(1, 200) if _priority_ok(p))
    assert highest == 99
    assert int(one(units["softarmd.service"], "Service", "LimitRTPRIO")) >= highest
    assert one(units["softarmd.service"], "Service", "LimitMEMLOCK") == "infinity"
    assert service.get("RestrictRealtime", ["no"]) == ["no"]
    for key in ("CPUSchedulingPolicy", "CPUAffinity"):
        assert key not in service, f"{key}= is documented as a commented option only"
    text = (UNIT_DIR / "softarmd.service").read_text()
    assert "#CPUSchedulingPolicy=fifo" in text and "#CPUAffinity=" in text


def _priority_ok(priority: int) -> bool:
    try:
        LoopConfig(priority=priority)
    except ValueError:
        return False
    return True


def test_daemon_unit_hardening(units: dict) -> None:
    unit = units["softarmd.service"]
    expected = {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
                "PrivateTmp": "yes", "StateDirectory": "softarm", "CapabilityBoundingSet": "",
                "User": "softarm"}
    for key, value in expected.items():
        assert one(unit, "Service", key) == value, key
    assert "DynamicUser" not in unit["Service"]


def test_recordings_default_into_the_state_directory(units: dict) -> None:
    # ProtectSystem=strict leaves only StateDirectory= (and the cache) writable.
    state = Path("/var/lib") / one(units["softarmd.service"], "Service", "StateDirectory")
    assert DaemonConfig.default().recording.directory.is_relative_to(state)
    cache_env = [v for v in units["softarmd.service"]["Service"]["Environment"]
                 if v.startswith("SOFTARM_CACHE_DIR=")]
    cache = one(units["softarmd.service"], "Service", "CacheDirectory")
    assert cache_env == [f"SOFTARM_CACHE_DIR=%C/{cache}/codegen"]


def test_daemon_orders_after_link_and_network(units: dict) -> None:
    unit_section = units["softarmd.service"]["Unit"]
    after = " ".join(unit_section["After"]).split()
    assert {"network-online.target", "softarm-vcan.service", "systemd-networkd.service"} <= set(
        after)
    assert "network-online.target" in " ".join(unit_section["Wants"]).split()
    assert "softarmd.service" in one(units["softarm-sim.service"], "Unit", "Before").split()


def test_vcan_oneshot_creates_and_raises_the_link(units: dict) -> None:
    unit = units["softarm-vcan.service"]
    assert one(unit, "Service", "Type") == "oneshot"
    assert one(unit, "Service", "RemainAfterExit") == "yes"
    starts = unit["Service"]["ExecStart"]
    assert "-ip link add dev vcan0 type vcan" in starts  # "-": an existing link is fine
    assert starts[-1] == "ip link set dev vcan0 up"  # no "-": failing to raise it is an error


def test_networkd_files_define_the_same_vcan0() -> None:
    netdev = parse_unit(UNIT_DIR / "80-vcan0.netdev")
    network = parse_unit(UNIT_DIR / "80-vcan0.network")
    assert one(netdev, "NetDev", "Kind") == "vcan"
    name = one(netdev, "NetDev", "Name")
    assert name == one(network, "Match", "Name") == "vcan0"
    assert one(network, "Link", "RequiredForOnline") == "no"


def test_sysusers_defines_the_unit_user(units: dict) -> None:
    lines = [line.split() for line in (UNIT_DIR / "softarm.sysusers").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    users = {fields[1] for fields in lines if fields[0] == "u"}
    for name in ("softarmd.service", "softarm-sim.service"):
        assert one(units[name], "Service", "User") in users


@pytest.mark.parametrize("name", UNITS)
def test_units_are_installable(units: dict, name: str) -> None:
    assert one(units[name], "Install", "WantedBy") == "multi-user.target"
    assert one(units[name], "Unit", "Description")
