"""SimConfig: what the virtual plant emulates, taken from the daemon's config plus sim settings.

The arm, the CAN channel and node id, the Zenoh key prefix and the base pose come from the
daemon's TOML (`softarmd.daemon.config`), so the plant and the daemon agree on them by
construction. What only the plant has (true payload, mocap quality, valve dynamics, node
watchdog, step size, scheduled faults, its own Zenoh endpoints) is in an optional sim TOML:

    payload_kg = 0.025            # true tip payload; default: the daemon's arm.payload_kg
    mismatch = true               # true parameters (sim_bus.plant.truth) instead of nominal
    plant = "pcc"                 # arm model: "pcc" (the PCC Lagrangian) or "rod" (elastic rods)
    [mocap]                       # rate_hz, latency_s, position_noise_m, rotation_noise_rad,
                                  # dropout_prob, seed
    [valves]                      # tau_s, dead_time_s, supply_bar
    [node]                        # watchdog_s, limit_bar
    [timing]                      # step_s, max_catchup_s
    [zenoh]                       # config, connect, listen, mode (prefix: the daemon's)
    [[faults]]                    # at_s = 2.0, fault = "payload", kg = 0.025 (fault fields)

Every problem raises ConfigError naming the field (``mocap.rate_hz: must be in (0, 1000]``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from drivers.protocol import DEFAULT_WATCHDOG_S, PRESSURE_LIMIT_BAR
from sim_bus.faults import FaultCommand, Status, fault_from_fields, is_number
from sim_bus.plant import PLANT_KINDS
from sim_bus.plant.mocap import MocapConfig
from softarmd.daemon.config import ArmConfig, CanConfig, ConfigError, DaemonConfig, ZenohConfig

MAX_PAYLOAD_KG = 1.0
# Daemon listen addresses that mean "every interface": the plant connects over loopback.
_WILDCARD_HOSTS = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}


def _number(value: Any, path: str, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if not is_number(value):
        raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    if (value <= lo if lo_open else value < lo) or value > hi:
        raise ConfigError(f"{path}: must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], "
                          f"got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ValveSettings:
    tau_s: float = 0.03  # first-order lag of a proportional valve + chamber
    dead_time_s: float = 0.01
    supply_bar: float = 2.0  # no chamber can exceed the supply, whatever it is told

    def __post_init__(self) -> None:
        _number(self.tau_s, "valves.tau_s", 0, 10, lo_open=True)
        _number(self.dead_time_s, "valves.dead_time_s", 0, 1)
        _number(self.supply_bar, "valves.supply_bar", 0, 10, lo_open=True)


@dataclass(frozen=True)
class NodeSettings:
    watchdog_s: float = DEFAULT_WATCHDOG_S
    limit_bar: float = PRESSURE_LIMIT_BAR  # the node's own limit (firmware configuration)

    def __post_init__(self) -> None:
        _number(self.watchdog_s, "node.watchdog_s", 0, 10, lo_open=True)
        _number(self.limit_bar, "node.limit_bar", 0, PRESSURE_LIMIT_BAR)


@dataclass(frozen=True)
class TimingSettings:
    step_s: float = 0.001  # plant step: valve node + valves + one RK4 step
    # Later than this behind its deadlines, the plant skips ahead instead of catching up
    # (a suspended process must not replay seconds of simulation in a burst).
    max_catchup_s: float = 0.2

    def __post_init__(self) -> None:
        _number(self.step_s, "timing.step_s", 1e-4, 0.01)
        _number(self.max_catchup_s, "timing.max_catchup_s", 0, 10, lo_open=True)
        if self.max_catchup_s < self.step_s:
            raise ConfigError(f"timing.max_catchup_s: must be >= timing.step_s "
                              f"({self.step_s:g}), got {self.max_catchup_s!r}")


@dataclass(frozen=True)
class ScheduledFault:
    """A fault applied once the plant has run ``at_s`` seconds."""

    at_s: float
    fault: FaultCommand

    def __post_init__(self) -> None:
        _number(self.at_s, "faults[].at_s", 0, 1e6)
        if isinstance(self.fault, Status) or not hasattr(self.fault, "name"):
            raise ConfigError(f"faults[].fault: must be a fault command, got {self.fault!r}")


def _check_mocap(m: MocapConfig) -> None:
    if not isinstance(m, MocapConfig):
        raise ConfigError(f"mocap: expected MocapConfig, got {type(m).__name__}")
    _number(m.rate_hz, "mocap.rate_hz", 0, 1000, lo_open=True)
    _number(m.latency_s, "mocap.latency_s", 0, 1)
    _number(m.position_noise_m, "mocap.position_noise_m", 0, 0.1)
    _number(m.rotation_noise_rad, "mocap.rotation_noise_rad", 0, 0.5)
    _number(m.dropout_prob, "mocap.dropout_prob", 0, 1)
    if type(m.seed) is not int or m.seed < 0:
        raise ConfigError(f"mocap.seed: expected an integer >= 0, got {m.seed!r}")


@dataclass(frozen=True)
class SimConfig:
    arm: ArmConfig = field(default_factory=ArmConfig)
    can: CanConfig = field(default_factory=CanConfig)
    # The plant's own session: a peer that connects to the daemon (never its listen port).
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        listen=(), connect=("tcp/127.0.0.1:7447",)))
    payload_kg: float | None = None  # true payload; None = arm.payload_kg
    mismatch: bool = True
    plant: str = "pcc"  # arm model, one of sim_bus.plant.PLANT_KINDS
    mocap: MocapConfig = field(default_factory=MocapConfig)
    valves: ValveSettings = field(default_factory=ValveSettings)
    node: NodeSettings = field(default_factory=NodeSettings)
    timing: TimingSettings = field(default_factory=TimingSettings)
    faults: tuple[ScheduledFault, ...] = ()

    def __post_init__(self) -> None:
        for name, cls in (("arm", ArmConfig), ("can", CanConfig), ("zenoh", ZenohConfig),
                          ("valves", ValveSettings), ("node", NodeSettings),
                          ("timing", TimingSettings)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name}: expected {cls.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")
        _check_mocap(self.mocap)
        if self.payload_kg is not None:
            _number(self.payload_kg, "payload_kg", 0, MAX_PAYLOAD_KG)
        elif self.arm.payload_kg > MAX_PAYLOAD_KG:
            raise ConfigError(f"arm.payload_kg: the plant models at most {MAX_PAYLOAD_KG:g} kg, "
                              f"got {self.arm.payload_kg!r}")
        if type(self.mismatch) is not bool:
            raise ConfigError(f"mismatch: expected true or false, got {self.mismatch!r}")
        if self.plant not in PLANT_KINDS:
            raise ConfigError(f"plant: must be one of {', '.join(PLANT_KINDS)}, got "
                              f"{self.plant!r}")
        if not self.zenoh.connect and not self.zenoh.listen:
            raise ConfigError("zenoh: connect and listen are both empty: with multicast "
                              "scouting off nothing could reach the plant")
        if self.zenoh.mode == "client" and not self.zenoh.connect:
            raise ConfigError("zenoh.connect: mode 'client' needs an endpoint to connect to")
        faults = tuple(self.faults)
        for f in faults:
            if not isinstance(f, ScheduledFault):
                raise ConfigError(f"faults: expected ScheduledFault entries, got {f!r}")
        object.__setattr__(self, "faults", tuple(sorted(faults, key=lambda f: f.at_s)))

    @property
    def true_payload_kg(self) -> float:
        return self.arm.payload_kg if self.payload_kg is None else self.payload_kg

    @classmethod
    def from_daemon(cls, daemon: DaemonConfig, **overrides: Any) -> SimConfig:
        """The plant for `daemon`: same arm, CAN channel, node id, prefix and base pose.

        Zenoh: a peer connecting to the daemon's connect endpoints (its router) or, if it
        has none, to the endpoints it listens on (wildcard hosts become loopback).
        """
        z = daemon.zenoh
        connect = z.connect or tuple(_reachable(ep) for ep in z.listen if not _port_zero(ep))
        zenoh = ZenohConfig(connect=connect, listen=(), prefix=z.prefix, mode="peer")
        return cls(arm=daemon.arm, can=daemon.can, zenoh=zenoh, **overrides)


def as_sim_config(config: SimConfig | DaemonConfig) -> SimConfig:
    if isinstance(config, SimConfig):
        return config
    if isinstance(config, DaemonConfig):
        return SimConfig.from_daemon(config)
    raise TypeError(f"config must be a SimConfig or DaemonConfig, got {type(config).__name__}")


def _port_zero(endpoint: str) -> bool:
    return endpoint.split("?")[0].split("#")[0].endswith(":0")


def _reachable(endpoint: str) -> str:
    proto, _, address = endpoint.partition("/")
    host, sep, rest = address.rpartition(":")
    return f"{proto}/{_WILDCARD_HOSTS.get(host, host)}{sep}{rest}" if sep else endpoint


# ---- the sim TOML -------------------------------------------------------------------------

_SECTIONS = {"mocap": MocapConfig, "valves": ValveSettings, "node": NodeSettings,
             "timing": TimingSettings}
_TOP_KEYS = ("payload_kg", "mismatch", "plant", *_SECTIONS, "zenoh", "faults")


def _table(raw: Any, path: str) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a table, got {raw!r}")
    return raw


def _section(cls: type, raw: Any, path: str, base: Any = None) -> Any:
    raw = _table(raw, path)
    known = [f.name for f in fields(cls)]
    unknown = [k for k in raw if k not in known]
    if unknown:
        raise ConfigError(f"{path}.{unknown[0]}: unknown key (expected one of: "
                          f"{', '.join(known)})")
    try:
        obj = replace(base, **raw) if base is not None else cls(**raw)
    except ConfigError as e:
        # Daemon sections name their fields without the sim file's context: add it.
        raise ConfigError([m if m.startswith(path) else f"{path}: {m}"
                           for m in e.errors]) from None
    if cls is MocapConfig:
        _check_mocap(obj)
    return obj


def parse_sim(data: dict[str, Any], daemon: DaemonConfig) -> SimConfig:
    """SimConfig from a parsed sim TOML table and the daemon's config."""
    data = _table(data, "sim configuration")
    unknown = [k for k in data if k not in _TOP_KEYS]
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (expected one of: {', '.join(_TOP_KEYS)})")
    base = SimConfig.from_daemon(daemon)
    kwargs: dict[str, Any] = {}
    for name in ("payload_kg", "mismatch", "plant"):
        if name in data:
            kwargs[name] = data[name]
    for name, cls in _SECTIONS.items():
        if name in data:
            kwargs[name] = _section(cls, data[name], name)
    if "zenoh" in data:
        z = dict(_table(data["zenoh"], "zenoh"))
        if "prefix" in z:
            raise ConfigError("zenoh.prefix: comes from the daemon's configuration (both must "
                              "use the same keys)")
        kwargs["zenoh"] = _section(ZenohConfig, z, "zenoh", base.zenoh)
    if "faults" in data:
        items = data["faults"]
        if not isinstance(items, list) or len(items) > 1000:
            raise ConfigError("faults: expected an array of up to 1000 tables "
                              "([[faults]] at_s = ..., fault = ..., fields)")
        sched = []
        for i, item in enumerate(items):
            item = dict(_table(item, f"faults[{i}]"))
            at_s, name = item.pop("at_s", None), item.pop("fault", None)
            try:
                if at_s is None or name is None:
                    raise ValueError("needs at_s and fault")
                _number(at_s, "at_s", 0, 1e6)
                cmd = fault_from_fields(name, item)
                if isinstance(cmd, Status):
                    raise ValueError("'status' changes nothing; schedule a fault")
            except (ValueError, TypeError) as e:
                raise ConfigError(f"faults[{i}]: {e}") from None
            sched.append(ScheduledFault(float(at_s), cmd))
        kwargs["faults"] = tuple(sched)
    try:
        return replace(base, **kwargs)
    except TypeError as e:
        raise ConfigError(str(e)) from None


def load_sim_config(daemon: DaemonConfig, path: Path | None = None) -> SimConfig:
    """SimConfig for `daemon`, with the sim TOML at `path` (if any) applied.

    A relative zenoh.config is relative to the sim file's directory.
    """
    if path is None:
        return SimConfig.from_daemon(daemon)
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}", str(path)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start})", str(path)) from None
    except ValueError as e:
        raise ConfigError(f"{path}: TOML syntax error: {e}", str(path)) from None
    try:
        cfg = parse_sim(data, daemon)
    except ConfigError as e:
        raise ConfigError([f"{path}: {m}" for m in e.errors], str(path)) from None
    zc = cfg.zenoh.config
    if zc is not None and not zc.is_absolute():
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, config=path.parent / zc))
    return cfg
