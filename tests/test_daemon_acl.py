"""The shipped ACL on the real daemon: softarmd (its default peer mode, config from the ACL
example), the virtual plant's mocap publisher and valve node (softarm-sim's, in process, its
Zenoh session authenticated as the mocap user), and softarmctl as operator and viewer."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import pytest
from support import free_port, wait_until

from sim_bus.config import NodeSettings, SimConfig
from sim_bus.virtual_plant import VirtualPlant
from softarmd.cli.softarmctl import EXIT_NO_REPLY, EXIT_OK
from softarmd.cli.softarmctl import main as softarmctl
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.daemon import Daemon
from softarmd.daemon.states import State
from softarmd.wire.session import ACL_EXAMPLE_CONFIG, CLIENT_CONFIG, open_session

pytestmark = pytest.mark.slow
USERS = {"operator": "op-secret", "viewer": "view-secret", "mocap": "mocap-secret"}
STALE_S = 0.5  # plant and daemon share one interpreter (as in the in-process demo)
ARM_WAIT_S = 30.0


def test_the_shipped_acl_with_daemon_plant_and_softarmctl(tmp_path, capsys) -> None:
    creds = tmp_path / "credentials.txt"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    creds.chmod(0o600)
    acl = tmp_path / "zenoh-acl.json5"
    text = ACL_EXAMPLE_CONFIG.read_text()
    assert "/etc/softarm/zenoh-credentials.txt" in text
    acl.write_text(text.replace("/etc/softarm/zenoh-credentials.txt", str(creds)))
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = DaemonConfig.default()
    assert cfg.zenoh.mode == "peer"
    cfg = replace(cfg, limits=replace(cfg.limits, mocap_stale_s=STALE_S,
                                      valve_heartbeat_timeout_s=STALE_S),
                  can=replace(cfg.can, interface="virtual", channel=f"test-acl-{port}"),
                  zenoh=replace(cfg.zenoh, config=acl, listen=(ep,), connect=()),
                  recording=replace(cfg.recording, enabled=False))

    def client_config(user: str) -> str:
        path = tmp_path / f"zenoh-{user}.json5"
        path.write_text(json.dumps({
            "mode": "client", "connect": {"endpoints": [ep]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": user, "password": USERS[user]}}}}))
        return str(path)

    def ctl(user: str, *argv: str) -> int:
        return softarmctl(["--config", client_config(user), "--timeout", "2", *argv])

    daemon = Daemon(cfg)
    mocap_session = open_session(CLIENT_CONFIG, connect=[ep], overrides={
        "transport/auth/usrpwd": {"user": "mocap", "password": USERS["mocap"]}})
    plant = VirtualPlant(SimConfig.from_daemon(cfg, node=NodeSettings(watchdog_s=STALE_S)),
                         zenoh_session=mocap_session)
    daemon.start()
    plant.start()
    try:
        # The plant's declared mocap publishers reach the daemon through the ACL.
        assert wait_until(lambda: daemon.mocap.received_counts().min() > 20, ARM_WAIT_S)
        assert ctl("viewer", "arm") == EXIT_NO_REPLY  # denied before the daemon
        assert daemon.state == State.IDLE
        assert ctl("viewer", "status") == EXIT_OK
        rejected = daemon.handler.status()["mocap_rejected"]  # what status replies carry
        assert {"jump", "partial_frame", "out_of_order"} <= set(rejected)
        assert rejected["jump"] == 0  # the plant's arm moves within the speed bound
        t_end = time.monotonic() + ARM_WAIT_S
        while daemon.state != State.ARMED and time.monotonic() < t_end:
            ctl("operator", "arm")  # refused until mocap and the node are live
            time.sleep(0.1)
        assert daemon.state == State.ARMED, list(daemon.loop.events)
        assert ctl("mocap", "disarm") == EXIT_NO_REPLY
        assert daemon.state == State.ARMED
        assert ctl("operator", "disarm") == EXIT_OK
        assert daemon.state == State.IDLE
    finally:
        plant.stop()
        daemon.stop()
        plant.close()
        mocap_session.close()
    capsys.readouterr()
