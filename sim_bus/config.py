"""SimConfig: what the virtual plant emulates, taken from the daemon's config plus sim settings.

The arm, CAN channel and node id, Zenoh key prefix and base pose are the daemon's, so the two
agree by construction; what only the plant has is in an optional sim TOML (docs/sim_bus.md).
"""

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import field, replace
from pathlib import Path
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator, Field, PlainValidator, model_validator

from drivers.protocol import DEFAULT_WATCHDOG_S, PRESSURE_LIMIT_BAR
from sim_bus.faults import FAULT_TYPES, MAX_PAYLOAD_KG, Status, fault_from_fields
from sim_bus.plant import PLANT_KINDS
from sim_bus.plant.mocap import MocapConfig
from softarmd.daemon.config import ArmConfig, CanConfig, ConfigError, DaemonConfig, ZenohConfig

# isort: split
from softarmd.daemon.config import Flag, Table, invalid, number, one_of, read_toml, table, validate

# Daemon listen addresses that mean "every interface": the plant connects over loopback.
_WILDCARD_HOSTS = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}
_SCHEDULABLE = tuple(t for t in FAULT_TYPES.values() if t is not Status)


@table("valves")
class ValveSettings(Table):
    tau_s: number(gt=0, le=10) = 0.03  # first-order lag of a proportional valve + chamber
    dead_time_s: number(ge=0, le=1) = 0.01
    supply_bar: number(gt=0, le=10) = 2.0  # no chamber can exceed the supply, whatever it is told


@table("node")
class NodeSettings(Table):
    watchdog_s: number(gt=0, le=10) = DEFAULT_WATCHDOG_S
    limit_bar: number(ge=0, le=PRESSURE_LIMIT_BAR) = PRESSURE_LIMIT_BAR  # firmware's own limit


@table("timing")
class TimingSettings(Table):
    step_s: number(ge=1e-4, le=0.01) = 0.001  # plant step: valve node + valves + one RK4 step
    max_catchup_s: number(gt=0, le=10) = 0.2  # further behind, it skips ahead (docs/sim_bus.md)
    # The plant's own clock runs this much slow (> 0) or fast against the host's [ppm]: a lab's
    # mocap and valve node have clocks of their own, so their frames reach every phase of the
    # daemon's period; on the host's clock they would land at the same few phases all run long.
    clock_ppm: number(ge=-1000, le=1000) = 0.0
    # A fault command or query waits this long for the plant loop to apply it between two
    # steps, then fails: a loop that stalls longer is not answering (an emulated host's is).
    command_timeout_s: number(gt=0, le=600) = 2.0

    def _rules(self) -> Iterable[tuple[str, str]]:
        if self.max_catchup_s < self.step_s:
            yield "max_catchup_s", (f"must be >= timing.step_s ({self.step_s:g}), got "
                                    f"{self.max_catchup_s!r}")


@table("mocap")
class MocapSettings(MocapConfig, Table):  # its defaults, bounded
    rate_hz: number(gt=0, le=1000) = MocapConfig.rate_hz
    latency_s: number(ge=0, le=1) = MocapConfig.latency_s
    position_noise_m: number(ge=0, le=0.1) = MocapConfig.position_noise_m
    rotation_noise_rad: number(ge=0, le=0.5) = MocapConfig.rotation_noise_rad
    dropout_prob: number(ge=0, le=1) = MocapConfig.dropout_prob
    seed: Annotated[int, Field(ge=0, strict=True)] = MocapConfig.seed
    # How captures go on the wire: one sample per body on mocap/{body}, as most bridges do,
    # or each capture as one sample on mocap/frame (docs/zenoh.md).
    wire: one_of(("bodies", "frame")) = "bodies"


@table("faults[]")
class ScheduledFault(Table):
    """A fault applied once the plant has run ``at_s`` seconds."""
    at_s: number(ge=0, le=1e6)
    fault: Annotated[Any, PlainValidator(lambda raw: raw if isinstance(raw, _SCHEDULABLE) else
                                         invalid(f"must be a fault command, got {raw!r}"))]

    @model_validator(mode="before")
    @classmethod
    def _from_toml(cls, raw: Any) -> Any:
        # A [[faults]] table: at_s, the fault's name and that fault's own fields.
        if not isinstance(raw, Mapping) or not isinstance(raw.get("fault", ""), str):
            return raw
        fault_fields = dict(raw)
        at_s, name = fault_fields.pop("at_s", None), fault_fields.pop("fault", None)
        if at_s is None or name is None:
            invalid("needs at_s and fault")
        if isinstance(cmd := fault_from_fields(name, fault_fields), Status):  # ValueError: why
            invalid("'status' changes nothing; schedule a fault")
        return {"at_s": at_s, "fault": cmd}


@table()
class SimConfig(Table):
    arm: ArmConfig = field(default_factory=ArmConfig)
    can: CanConfig = field(default_factory=CanConfig)
    # The plant's own session: a peer that connects to the daemon (never its listen port).
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        listen=(), connect=("tcp/127.0.0.1:7447",)))
    payload_kg: number(ge=0, le=MAX_PAYLOAD_KG) | None = None  # true payload; None: arm's
    mismatch: Flag = True
    plant: one_of(PLANT_KINDS) = "pcc"  # arm model
    mocap: Annotated[MocapSettings, BeforeValidator(  # a MocapConfig built in code is checked too
        lambda raw: dataclasses.asdict(raw) if type(raw) is MocapConfig else raw)] = field(
            default_factory=MocapSettings)
    valves: ValveSettings = field(default_factory=ValveSettings)
    node: NodeSettings = field(default_factory=NodeSettings)
    timing: TimingSettings = field(default_factory=TimingSettings)
    faults: Annotated[tuple[ScheduledFault, ...], Field(max_length=1000),
                      AfterValidator(lambda fs: tuple(sorted(fs, key=lambda f: f.at_s)))] = ()

    def _rules(self) -> Iterable[tuple[str, str]]:
        if self.payload_kg is None and self.arm.payload_kg > MAX_PAYLOAD_KG:
            yield "arm.payload_kg", (f"the plant models at most {MAX_PAYLOAD_KG:g} kg, got "
                                     f"{self.arm.payload_kg!r}")
        yield from self.zenoh.endpoint_problems()

    @property
    def true_payload_kg(self) -> float:
        return self.arm.payload_kg if self.payload_kg is None else self.payload_kg

    @classmethod
    def from_daemon(cls, daemon: DaemonConfig, **overrides: Any) -> "SimConfig":
        """The plant for `daemon`: same arm, CAN channel, node id, prefix and base pose; a Zenoh
        peer connecting to the daemon's connect endpoints (its router) or, if it has none, to
        those it listens on (wildcard hosts become loopback)."""
        z = daemon.zenoh
        connect = z.connect or tuple(filter(None, map(_reachable, z.listen)))
        zenoh = ZenohConfig(connect=connect, listen=(), prefix=z.prefix, mode="peer")
        return cls(arm=daemon.arm, can=daemon.can, zenoh=zenoh, **overrides)


def as_sim_config(config: SimConfig | DaemonConfig) -> SimConfig:
    if isinstance(config, SimConfig | DaemonConfig):
        return config if isinstance(config, SimConfig) else SimConfig.from_daemon(config)
    raise TypeError(f"config must be a SimConfig or DaemonConfig, got {type(config).__name__}")


def _reachable(endpoint: str) -> str | None:
    """Where to connect to a daemon listening on `endpoint`; None for port 0 (the OS picks)."""
    if endpoint.split("?")[0].split("#")[0].endswith(":0"):
        return None
    proto, _, address = endpoint.partition("/")
    host, sep, rest = address.rpartition(":")
    return f"{proto}/{_WILDCARD_HOSTS.get(host, host)}{sep}{rest}" if sep else endpoint


def parse_sim(data: Mapping[str, Any], daemon: DaemonConfig) -> SimConfig:
    """SimConfig from a parsed sim TOML table and the daemon's config."""
    if not isinstance(data, Mapping):
        return validate(SimConfig, data, what="sim configuration")  # type: ignore[no-any-return]
    base, zenoh = SimConfig.from_daemon(daemon), data.get("zenoh", {})
    given = {*data, *(f"zenoh.{k}" for k in (zenoh if isinstance(zenoh, Mapping) else ()))}
    # What both processes must agree on is the daemon's, never the sim file's.
    refused = [f"{key}: comes from the daemon's configuration (both must use the same keys)"
               for key in ("arm", "can", "zenoh.prefix") if key in given]
    if isinstance(zenoh, Mapping):  # the plant's own endpoints, under the daemon's prefix
        zenoh = {**base.zenoh.to_dict(), **zenoh, "prefix": base.zenoh.prefix}
    try:
        cfg: SimConfig = validate(SimConfig, {**data, "arm": base.arm, "can": base.can,
                                              "zenoh": zenoh}, what="sim configuration")
    except ConfigError as e:
        raise ConfigError([*refused, *e.errors]) from None
    if refused:
        raise ConfigError(refused)
    return cfg


def load_sim_config(daemon: DaemonConfig, path: Path | None = None) -> SimConfig:
    """SimConfig for `daemon`, with the sim TOML at `path` (if any) applied; a relative
    zenoh.config is relative to the sim file's directory."""
    if path is None:
        return SimConfig.from_daemon(daemon)
    path = Path(path)
    data = read_toml(path)
    try:
        cfg = parse_sim(data, daemon)
    except ConfigError as e:
        raise ConfigError([f"{path}: {m}" for m in e.errors], str(path)) from None
    zc = cfg.zenoh.config  # `/` leaves an absolute path as it is
    return replace(cfg, zenoh=replace(cfg.zenoh, config=zc and path.parent / zc))
