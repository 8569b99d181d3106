"""open_session: load a shipped or given json5 Zenoh config, force multicast scouting off, and
apply explicit endpoint overrides."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import zenoh

MODES = ("peer", "router", "client")
# <protocol>/<address>[?<metadata>][#<config>], e.g. tcp/127.0.0.1:7447; a Unix socket's
# address is its absolute path (unixsock-stream//run/softarm/zenoh.sock).
_ENDPOINT_RE = re.compile(r"^(?:unixsock-stream//|[a-z][a-z0-9\-]*/[^\s/])[^\s]*$")


def config_path(name: str) -> Path:
    """Path of a config shipped in softarmd/config, e.g. ``config_path("zenoh-client.json5")``."""
    return Path(str(resources.files("softarmd").joinpath("config", name)))


DAEMON_CONFIG = config_path("zenoh-daemon.json5")
CLIENT_CONFIG = config_path("zenoh-client.json5")
ACL_EXAMPLE_CONFIG = config_path("zenoh-acl-example.json5")


class SessionError(RuntimeError):
    """The Zenoh session could not be configured or opened; the message says why."""


def _endpoints(value: str | Sequence[str], what: str) -> list[str]:
    eps = [value] if isinstance(value, str) else list(value)
    for ep in eps:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise SessionError(f"{what} endpoint {ep!r} is not of the form proto/address:port")
    return eps


def build_config(
    config_path: str | Path | None = None,
    *,
    listen: str | Sequence[str] | None = None,
    connect: str | Sequence[str] | None = None,
    mode: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """The Config :func:`open_session` would open (separate so it can be inspected)."""
    try:
        if config_path is None:
            config = zenoh.Config()
        else:
            path = Path(config_path)
            if not path.is_file():
                raise SessionError(f"zenoh config {str(path)!r} does not exist")
            config = zenoh.Config.from_file(str(path))
        if mode is not None:
            if mode not in MODES:
                raise SessionError(f"mode must be one of {MODES}, got {mode!r}")
            config.insert_json5("mode", json.dumps(mode))
        if listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(_endpoints(listen, "listen")))
        if connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(_endpoints(connect, "connect")))
        for key, value in (overrides or {}).items():
            config.insert_json5(key, json.dumps(value))
        # Last, so neither a file nor an override can turn multicast discovery back on.
        config.insert_json5("scouting/multicast/enabled", "false")
    except SessionError:
        raise
    except Exception as e:  # zenoh.ZError and friends: say which config was at fault
        raise SessionError(f"invalid zenoh config {config_path or '(default)'}: {e}") from e
    return config


def open_session(
    config_path: str | Path | None = None,
    *,
    listen: str | Sequence[str] | None = None,
    connect: str | Sequence[str] | None = None,
    mode: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session from a json5 file (or Zenoh defaults), multicast scouting forced off.

    ``listen``/``connect`` replace the file's endpoint lists; ``mode`` replaces its mode;
    ``overrides`` maps config paths (``"transport/auth/usrpwd/user"``) to JSON values.
    Raises SessionError saying what failed (bad file, bad endpoint, nothing to connect to).
    """
    config = build_config(
        config_path, listen=listen, connect=connect, mode=mode, overrides=overrides
    )
    try:
        return zenoh.open(config)
    except Exception as e:
        where = (
            f"listen={listen!r} connect={connect!r}" if listen or connect else "config endpoints"
        )
        raise SessionError(f"cannot open zenoh session ({where}): {e}") from e
