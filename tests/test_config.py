"""Daemon configuration: defaults, the shipped file, every kind of bad value, robustness."""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import math
import re
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softarmd.control import AdaptiveGains, InverseDynamicsGains
from softarmd.daemon import config as config_module
from softarmd.daemon.config import (
    AC_GAIN_FIELDS,
    GAMMA_LIST_REFUSAL,
    GAMMA_RATE_FIELDS,
    SHIPPED_CONFIG_PATH,
    AdaptiveControllerConfig,
    ArmConfig,
    BaseToWorldConfig,
    ConfigError,
    DaemonConfig,
    EstimatorConfig,
    InverseDynamicsConfig,
    LoopConfig,
    SegmentConfig,
    TelemetryConfig,
    load_config,
    main,
    parse_config,
    parse_toml,
)
from softarmd.estimate import ConfigurationEstimator
from softarmd.model.params import PRESSURE_LIMIT_BAR, ArmParams
from softarmd.wire.commands import GAIN_SPECS

DOCS_PATH = Path(__file__).resolve().parents[1] / "docs" / "config.md"
SEGMENT = {"mass_kg": 0.1, "length_m": 0.12, "stiffness_Nm": 0.1, "damping_Nms": 0.01,
           "actuator_gain_Nm_per_bar": 0.1}


def nested(path: str, value: Any) -> dict[str, Any]:
    """{"a": {"b": value}} for path "a.b"."""
    out: Any = value
    for key in reversed(path.split(".")):
        out = {key: out}
    return out


def errors_of(data: Any) -> tuple[str, ...]:
    with pytest.raises(ConfigError) as info:
        parse_config(data)
    return info.value.errors


def leaf_fields(cls: type = DaemonConfig, prefix: str = "") -> list[tuple[str, Any]]:
    """(TOML path, default) of every scalar or array field reachable from `cls`."""
    out = []
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        if f.default_factory is not dataclasses.MISSING:
            out += leaf_fields(f.default_factory, path + ".")
        elif f.name == "segments":
            out += [(f"{path}[].{k}", v) for k, v in leaf_fields(SegmentConfig)]
        else:
            default = None if f.default is dataclasses.MISSING else f.default
            out.append((path, default))
    return out


LEAVES = leaf_fields()
# Fields whose defaults belong to the controller or the estimator, not to this config.
CODE_OWNED = ([f"controller.ac.{k}" for k in AC_GAIN_FIELDS]
              + [f"controller.id.{f.name}" for f in dataclasses.fields(InverseDynamicsConfig)]
              + [f"estimator.{f.name}" for f in dataclasses.fields(EstimatorConfig)])


# --- defaults and the shipped file -----------------------------------------------------------


def test_defaults_match_the_documented_values() -> None:
    cfg = DaemonConfig.default()
    assert cfg.arm.base_to_world.quaternion_wxyz == (0.0, 1.0, 0.0, 0.0)
    assert cfg.loop.rate_hz == 500.0 and cfg.loop.period_s == pytest.approx(0.002)
    assert cfg.limits.pressure_max_bar == PRESSURE_LIMIT_BAR == 1.2
    assert cfg.can.bitrate is None and cfg.zenoh.config is None
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.controller.default == "AC" and cfg.controller.ac.Gamma == 1.0
    assert cfg.controller.ac.payload_columns is False
    assert cfg.recording.rotate_bytes == 256 * 2**20
    assert hash(cfg) == hash(DaemonConfig.default())  # frozen, all-tuple: usable as a key


def test_defaults_round_trip_through_dict_and_toml() -> None:
    cfg = DaemonConfig.default()
    assert parse_config(cfg.to_dict()) == cfg
    assert parse_toml(cfg.to_toml()) == cfg


def test_non_default_config_round_trips() -> None:
    cfg = DaemonConfig.default().with_overrides({
        "arm": {"model": "custom", "segments": [SEGMENT, {**SEGMENT, "chambers": 4}],
                "name": "left-arm"},
        "can": {"interface": "socketcan", "channel": "vcan0", "bitrate": 500_000},
        "zenoh": {"config": "/etc/softarm/zenoh.json5", "connect": ["tcp/[::1]:7448"]},
        "controller": {"ac": {"Gamma": 2.0}},
    })
    assert cfg.arm.model == "custom" and len(cfg.arm.segments) == 2
    assert cfg.zenoh.config == Path("/etc/softarm/zenoh.json5")
    assert cfg.controller.ac.Gamma == 2.0
    assert parse_config(cfg.to_dict()) == cfg
    assert parse_toml(cfg.to_toml()) == cfg


def test_shipped_file_equals_defaults() -> None:
    assert load_config(SHIPPED_CONFIG_PATH) == DaemonConfig.default()


def _documented_keys(text: str) -> set[str]:
    """TOML paths of keys assigned (or shown commented out) with a comment above or inline."""
    documented: set[str] = set()
    table, previous_is_comment = "", False
    for raw_line in text.splitlines():
        line = raw_line.strip()
        body = line.lstrip("#").strip() if line.startswith("#") else line
        header = re.fullmatch(r"\[\[?([A-Za-z0-9_.]+)\]\]?", body)
        # Commented-out keys are written "key = value", or "key =" where the default belongs to
        # the code; prose like "LimitMEMLOCK=x" is neither.
        pattern = r"([A-Za-z0-9_]+) =( |$)" if line.startswith("#") else r"([A-Za-z0-9_]+)\s*="
        assignment = re.match(pattern, body)
        if header:
            table = header.group(1) + ("[]" if body.startswith("[[") else "")
        elif assignment:
            inline_comment = "#" in body.split("=", 1)[1]
            if previous_is_comment or inline_comment:
                documented.add(f"{table}.{assignment.group(1)}")
        previous_is_comment = line.startswith("#") and not assignment
    return documented


def test_shipped_file_documents_every_field() -> None:
    documented = _documented_keys(SHIPPED_CONFIG_PATH.read_text())
    missing = [path for path, _ in LEAVES if path not in documented]
    assert not missing, f"fields without a comment in {SHIPPED_CONFIG_PATH.name}: {missing}"


def test_reference_doc_lists_every_field() -> None:
    text = DOCS_PATH.read_text()
    missing = [path for path, _ in LEAVES if f"`{path}`" not in text]
    assert not missing, f"fields missing from docs/config.md: {missing}"


# --- bad values: each names the field ---------------------------------------------------------


def _wrong_type_cases() -> list[tuple[str, Any, str]]:
    cases = []
    for path, default in LEAVES:
        if "[]" in path:
            continue  # segments get their own cases
        if isinstance(default, bool):
            cases += [(path, 1, "expected true or false"), (path, "yes", "expected true")]
        elif isinstance(default, int):
            cases += [(path, 1.5, "expected an integer"), (path, "3", "expected an integer"),
                      (path, True, "expected an integer")]
        elif isinstance(default, float):
            cases += [(path, "fast", "expected a number"), (path, True, "expected a number"),
                      (path, {"a": 1}, "expected a number"),
                      (path, math.nan, "finite"), (path, math.inf, "finite"),
                      (path, -math.inf, "finite")]
        elif isinstance(default, tuple):
            cases += [(path, "tcp/x", "expected"), (path, 3, "expected")]
        else:  # str, Path, or optional
            cases += [(path, [1], "expected"), (path, {"x": 1}, "expected")]
    return cases


@pytest.mark.parametrize(("path", "value", "fragment"), _wrong_type_cases())
def test_wrong_type_names_the_field(path: str, value: Any, fragment: str) -> None:
    errors = errors_of(nested(path, value))
    assert len(errors) == 1, errors
    assert errors[0].startswith(f"{path}: ") and fragment in errors[0], errors


BOUND_CASES = [
    ("loop.rate_hz", -3, "loop.rate_hz: must be > 0, got -3"),
    ("loop.rate_hz", 0, "must be > 0"),
    ("loop.rate_hz", 20_000, "must be <= 10000"),
    ("loop.priority", 0, "must be >= 1"),
    ("loop.priority", 100, "must be <= 99"),
    ("loop.cpu", -2, "must be >= -1"),
    ("loop.max_consecutive_overruns", 0, "must be >= 1"),
    ("limits.pressure_max_bar", 1.5, "must be <= 1.2 (1.2 bar gauge is the hard ceiling"),
    ("limits.pressure_max_bar", 1.2000001, "must be <= 1.2"),
    ("limits.pressure_max_bar", 0, "must be > 0"),
    ("limits.mocap_stale_s", 0.0, "must be > 0"),
    ("limits.mocap_stale_s", 2.0, "must be <= 1"),
    ("limits.valve_heartbeat_timeout_s", -0.1, "must be > 0"),
    ("limits.pressure_tracking_tolerance_bar", 1.3, "must be <= 1.2"),
    ("limits.pressure_tracking_time_s", 11, "must be <= 10"),
    ("can.interface", "udp_multicast", "multicast"),
    ("can.interface", "socketcn", "did you mean 'socketcan'?"),
    ("can.interface", "zzzz", "unknown python-can interface"),
    ("can.channel", "", "1-64 characters"),
    ("can.channel", " vcan0", "without surrounding spaces"),
    ("can.node_id", 47, "must be <= 46"),
    ("can.node_id", -1, "must be >= 0"),
    ("can.bitrate", 5, "must be >= 10000"),
    ("can.bitrate", 2_000_000, "must be <= 1000000"),
    ("can.bitrate", 1e6, "expected an integer"),
    ("zenoh.config", "a\x00b", "NUL"),
    ("zenoh.mode", "server", "must be one of 'peer', 'client', 'router'"),
    ("zenoh.prefix", "softarm/*", "no wildcards"),
    ("zenoh.prefix", "/softarm", "no leading/trailing"),
    ("zenoh.prefix", "", "non-empty"),
    ("zenoh.connect", ["tcp/127.0.0.1:0"], "port 0 only makes sense for listening"),
    ("zenoh.connect", ["tcp/127.0.0.1:70000"], "PORT in 0..65535"),
    ("zenoh.listen", ["tcp/127.0.0.1"], "tcp/HOST:PORT"),
    ("zenoh.listen", ["127.0.0.1:7447"], "must look like 'tcp/127.0.0.1:7447'"),
    ("zenoh.listen", ["tpc/127.0.0.1:7447"], "did you mean 'tcp'?"),
    ("zenoh.listen", [7447], "expected a string endpoint"),
    ("zenoh.listen", ["tcp/127.0.0.1:7447"] * 65, "at most 64"),
    ("controller.default", "ac", "did you mean 'AC'?"),
    ("controller.default", "MPC", "must be one of 'AC', 'ID', 'PID'"),
    ("controller.ac.Lambda", 0, "must be > 0"),
    ("controller.ac.alpha", 1.0, "must be < 1"),
    ("controller.ac.alpha", 0.5, "must be > 0.5"),
    ("controller.ac.K_D", -0.1, "must be >= 0"),
    ("controller.ac.Gamma", 0, "must be > 0"),
    ("controller.ac.Gamma", [], GAMMA_LIST_REFUSAL),
    ("controller.ac.Gamma", ["a"], GAMMA_LIST_REFUSAL),
    ("controller.ac.Psi", -1, "must be >= 0"),
    ("controller.ac.boundary_layer", 0, "must be > 0"),
    ("controller.ac.b_hat_max", -0.5, "must be >= 0"),
    ("controller.ac.sig_eps", 0, "must be > 0"),
    ("controller.ac.payload_columns", "no", "expected true or false"),
    ("controller.id.Kp", 0, "must be > 0"),
    ("controller.id.Kd", -1, "must be >= 0"),
    ("estimator.meas_std_rad", 0, "must be > 0"),
    ("estimator.accel_std_rad_s2", -1, "must be > 0"),
    ("recording.directory", "", "non-empty path"),
    ("recording.rotate_mb", 0, "must be >= 1"),
    ("recording.rotate_s", 0, "must be > 0"),
    ("recording.queue_len", 8, "must be >= 16"),
    ("telemetry.rate_hz", 0, "must be > 0"),
    ("arm.name", "arm 0", "1-64 of [A-Za-z0-9_-]"),
    ("arm.name", "", "1-64 of"),
    ("arm.model", "papr", "did you mean 'paper'?"),
    ("arm.payload_kg", -0.1, "must be >= 0"),
    ("arm.base_to_world.quaternion_wxyz", [1, 1, 1, 1], "unit quaternion"),
    ("arm.base_to_world.quaternion_wxyz", [0, 0, 0, 0], "norm 0"),
    ("arm.base_to_world.quaternion_wxyz", [1, 0, 0], "4 numbers ([w, x, y, z]), got 3 entries"),
    ("arm.base_to_world.position", [0, 0], "3 numbers"),
    ("arm.segments", "two", "expected an array, got string 'two'"),
]


@pytest.mark.parametrize(("path", "value", "fragment"), BOUND_CASES)
def test_out_of_bounds_names_the_field(path: str, value: Any, fragment: str) -> None:
    errors = errors_of(nested(path, value))
    assert len(errors) == 1, errors
    assert errors[0].startswith(path) and fragment in errors[0], errors


def test_the_example_error_reads_exactly() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"loop": {"rate_hz": -3}})
    assert str(info.value) == "loop.rate_hz: must be > 0, got -3"


@pytest.mark.parametrize(("path", "value", "expected"), [
    ("arm.base_to_world.position", [0, "a", 0], "arm.base_to_world.position[1]: expected a num"),
    ("arm.base_to_world.quaternion_wxyz", [1, 0, math.nan, 0],
     "arm.base_to_world.quaternion_wxyz[2]: must be a finite number"),
    ("zenoh.connect", ["tcp/127.0.0.1:7447", "nope"], "zenoh.connect[1]: must look like"),
])
def test_array_errors_name_the_entry(path: str, value: Any, expected: str) -> None:
    errors = errors_of(nested(path, value))
    assert any(e.startswith(expected) for e in errors), errors


@pytest.mark.parametrize(("segments", "expected"), [
    ([{**SEGMENT, "mass_kg": -1}], "arm.segments[0].mass_kg: must be > 0, got -1"),
    ([SEGMENT, {**SEGMENT, "chambers": 2}], "arm.segments[1].chambers: must be >= 3"),
    ([SEGMENT, {**SEGMENT, "chambers": 3.0}], "arm.segments[1].chambers: expected an integer"),
    ([{k: v for k, v in SEGMENT.items() if k != "length_m"}],
     "arm.segments[0].length_m: missing (required)"),
    ([{**SEGMENT, "damping_Nms": 0}], "arm.segments[0].damping_Nms: must be > 0"),
    ([SEGMENT, 3], "arm.segments[1]: expected a table, got integer 3"),
    ([{**SEGMENT, "mass": 1}], "arm.segments[0].mass: unknown key; did you mean 'mass_kg'?"),
    ([{**SEGMENT, "chambers": 10}] * 5, "arm.segments: 50 chambers in total, more than the 48"),
    ([SEGMENT] * 17, "arm.segments: at most 16 entries"),
])
def test_segment_errors_name_the_segment(segments: list[Any], expected: str) -> None:
    errors = errors_of({"arm": {"segments": segments}})
    assert any(e.startswith(expected) for e in errors), errors


@pytest.mark.parametrize(("data", "expected"), [
    ({"arm": {"model": "custom"}}, "arm.segments: arm.model = 'custom' needs at least one"),
    ({"arm": {"model": "paper", "segments": [SEGMENT]}},
     "arm.segments: not used by the preset arm.model = 'paper'"),
    ({"telemetry": {"rate_hz": 600}}, "telemetry.rate_hz: must be <= loop.rate_hz (500)"),
    ({"limits": {"mocap_stale_s": 0.001}},
     "limits.mocap_stale_s: must be longer than one loop period, 0.002 s"),
    ({"loop": {"rate_hz": 1}, "limits": {"valve_heartbeat_timeout_s": 0.5}},
     "limits.valve_heartbeat_timeout_s: must be longer than one loop period"),
    ({"limits": {"pressure_max_bar": 0.3}},
     "limits.pressure_tracking_tolerance_bar: must be < limits.pressure_max_bar (0.3)"),
    ({"zenoh": {"mode": "client"}}, "zenoh.connect: mode 'client' needs at least one endpoint"),
    ({"zenoh": {"listen": []}}, "zenoh.listen: zenoh.connect is empty too"),
    ({"loop": {"idle": "poll"}, "can": {"interface": "socketcan"}},
     "loop.idle: 'poll' needs loop.cpu"),
    ({"loop": {"idle": "poll", "cpu": 1}}, "loop.idle: 'poll' needs the core in a process"),
])
def test_cross_field_rules(data: dict[str, Any], expected: str) -> None:
    errors = errors_of(data)
    assert any(e.startswith(expected) for e in errors), errors


@pytest.mark.parametrize(("data", "expected"), [
    ({"lop": {}}, "lop: unknown section; did you mean 'loop'?"),
    ({"loop": {"rat_hz": 5}}, "loop.rat_hz: unknown key; did you mean 'rate_hz'?"),
    ({"controller": {"ac": {"lambda": 1.0}}},
     "controller.ac.lambda: unknown key; did you mean 'Lambda'?"),
    ({"controller": {"acc": {}}}, "controller.acc: unknown key; did you mean 'ac'?"),
    # Removed: it was validated and then ignored (the AC law always tracks the tip).
    ({"controller": {"space": "task"}}, "controller.space: unknown key"),
    ({"arm": {"base_to_world": {"quaternion": [1, 0, 0, 0]}}},
     "arm.base_to_world.quaternion: unknown key; did you mean 'quaternion_wxyz'?"),
    ({"telemetry": {"zzz": 1}}, "telemetry.zzz: unknown key (expected one of: rate_hz)"),
    ({"xyzzy": 1}, "xyzzy: unknown section (expected one of: arm, loop,"),
    ({1: {}}, "1: keys must be strings, got integer 1"),
    ({"loop": 5}, "loop: expected a table, got integer 5"),
    ([1, 2], "configuration: expected a table, got array"),
])
def test_unknown_keys_and_bad_tables(data: Any, expected: str) -> None:
    errors = errors_of(data)
    assert any(e.startswith(expected) for e in errors), errors


# Characters str.isdigit() accepts that are not ASCII digits: superscripts, other scripts' digits.
_NON_ASCII_DIGITS = st.characters(categories=("Nd", "No"), exclude_characters="0123456789")


@given(port=st.integers(0, 65535), digit=_NON_ASCII_DIGITS, where=st.integers(0, 5),
       key=st.sampled_from(["listen", "connect"]))
@settings(max_examples=60, deadline=None)
def test_a_port_with_a_non_ascii_digit_is_a_clean_error(port: int, digit: str, where: int,
                                                       key: str) -> None:
    text = str(port)
    text = text[:where] + digit + text[where:]
    endpoint = f"tcp/127.0.0.1:{text}"
    errors = errors_of({"zenoh": {key: [endpoint]}})
    assert any(e.startswith(f"zenoh.{key}[0]: tcp/HOST:PORT must be ASCII") for e in errors), \
        errors


def test_superscript_port_fails_the_check_command_and_start_up_alike(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7447\u00b2"]\n', encoding="utf-8")
    assert main([str(path)]) == 1
    assert "zenoh.listen[0]: tcp/HOST:PORT must be ASCII" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="must be ASCII"):
        load_config(path)


@given(port=st.integers(0, 65535))
@settings(max_examples=30, deadline=None)
def test_every_ascii_port_still_parses(port: int) -> None:
    cfg = parse_config({"zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}})
    assert cfg.zenoh.listen == (f"tcp/127.0.0.1:{port}",)


def test_several_errors_are_reported_together() -> None:
    data = {
        "loop": {"rate_hz": -3, "priorty": 5},
        "limits": {"pressure_max_bar": 2.0},
        "can": {"interface": "udp_multicast"},
        "zenoh": {"mode": "clint"},
        "arm": {"segments": [{**SEGMENT, "mass_kg": math.nan}]},
        "controller": {"ac": {"Gamma": "x"}},
    }
    errors = errors_of(data)
    expected = ["loop.rate_hz:", "loop.priorty:", "limits.pressure_max_bar:", "can.interface:",
                "zenoh.mode:", "arm.segments[0].mass_kg:", "controller.ac.Gamma:"]
    assert len(errors) == len(expected), errors
    for prefix in expected:
        assert sum(e.startswith(prefix) for e in errors) == 1, (prefix, errors)


def test_cross_field_rule_is_skipped_when_its_input_failed() -> None:
    # loop.rate_hz fell back to its default internally; blaming telemetry against that default
    # would be a spurious second error.
    assert errors_of({"loop": {"rate_hz": "fast"}, "telemetry": {"rate_hz": 900}}) == (
        "loop.rate_hz: expected a number, got string 'fast'",)


# --- values, normalization, direct construction ----------------------------------------------


def test_ints_become_floats_and_lists_become_tuples() -> None:
    cfg = parse_config({"loop": {"rate_hz": 250},
                        "arm": {"base_to_world": {"position": [1, 2, 3]}}})
    assert isinstance(cfg.loop.rate_hz, float) and cfg.loop.rate_hz == 250.0
    assert cfg.arm.base_to_world.position == (1.0, 2.0, 3.0)


def test_near_unit_quaternion_is_renormalized() -> None:
    cfg = parse_config({"arm": {"base_to_world": {"quaternion_wxyz": [0, 0.7071, 0.7071, 0]}}})
    q = cfg.arm.base_to_world.quaternion_wxyz
    assert math.sqrt(sum(c * c for c in q)) == pytest.approx(1.0, abs=1e-12)
    assert q[1] == pytest.approx(math.sqrt(0.5), abs=1e-9)


def test_can_channel_number_is_kept_as_text() -> None:
    assert parse_config({"can": {"interface": "kvaser", "channel": 0}}).can.channel == "0"


def test_empty_zenoh_config_means_none() -> None:
    assert parse_config({"zenoh": {"config": ""}}).zenoh.config is None
    assert DaemonConfig.default().to_dict()["zenoh"]["config"] == ""


def test_segments_without_model_imply_custom() -> None:
    cfg = parse_config({"arm": {"segments": [SEGMENT, SEGMENT, SEGMENT], "payload_kg": 0.05}})
    assert cfg.arm.model == "custom"
    params = cfg.arm.params()
    assert params.n == 3 and params.payload_mass == 0.05
    assert params.segments[0].length == SEGMENT["length_m"]


def test_preset_resolves_to_model_parameters() -> None:
    cfg = parse_config({"arm": {"payload_kg": 0.02}})
    assert cfg.arm.params() == ArmParams.paper(payload_mass=0.02)


def test_direct_construction_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"^loop\.rate_hz: must be > 0, got -3$"):
        dataclasses.replace(LoopConfig(), rate_hz=-3)
    with pytest.raises(ConfigError, match=r"telemetry\.rate_hz: must be <= loop\.rate_hz"):
        DaemonConfig(telemetry=TelemetryConfig(rate_hz=600.0))
    with pytest.raises(ConfigError, match=r"^arm: expected a table, got integer 5$"):
        DaemonConfig(arm=5)  # type: ignore[arg-type]
    assert DaemonConfig(arm={"name": "x"}).arm == ArmConfig(name="x")  # type: ignore[arg-type]
    pose = BaseToWorldConfig(position=[1, 2, 3])  # type: ignore[arg-type]
    assert pose.position == (1.0, 2.0, 3.0) and hash(pose) == hash(pose)
    assert ArmConfig().params().n == 2


def test_with_overrides_validates() -> None:
    cfg = DaemonConfig.default().with_overrides({"loop": {"rate_hz": 1000}})
    assert cfg.loop.rate_hz == 1000.0 and cfg.loop.priority == 80
    with pytest.raises(ConfigError, match=r"loop\.priority"):
        cfg.with_overrides({"loop": {"priority": 0}})


# --- controller and estimator: the code's defaults, mapped onto the code's dataclasses ---------


def test_controller_and_estimator_defaults_are_the_codes() -> None:
    cfg = DaemonConfig.default()
    assert cfg.controller_gains() == (AdaptiveGains(), InverseDynamicsGains())
    base = AdaptiveGains()
    assert cfg.controller.ac.boundary_layer == base.boundary
    assert cfg.controller.ac.b_hat_max == base.b_max
    assert cfg.controller.ac.sig_eps == base.sig_eps
    signature = inspect.signature(ConfigurationEstimator).parameters
    assert cfg.estimator.meas_std_rad == signature["meas_std"].default
    assert cfg.estimator.accel_std_rad_s2 == signature["accel_std"].default


def test_gamma_scale_multiplies_every_relative_rate() -> None:
    cfg = DaemonConfig.default().with_overrides({
        "controller": {"ac": {"Lambda": 5, "alpha": 0.8, "K_D": 0.01, "Psi": 0.02,
                              "boundary_layer": 0.1, "b_hat_max": 0.003, "sig_eps": 0.01,
                              "Gamma": 2.5},
                       "id": {"Kp": 10, "Kd": 3}}})
    gains, id_gains = cfg.controller_gains()
    base = AdaptiveGains()
    assert (gains.Lambda, gains.alpha, gains.K_D, gains.Psi) == (5.0, 0.8, 0.01, 0.02)
    assert (gains.boundary, gains.b_max, gains.sig_eps) == (0.1, 0.003, 0.01)
    assert set(GAMMA_RATE_FIELDS) >= {"gamma_inertial", "gamma_gravity", "gamma_stiffness",
                                      "gamma_damping", "gamma_payload"}
    for name in GAMMA_RATE_FIELDS:
        assert getattr(gains, name) == 2.5 * getattr(base, name), name
    assert (gains.coeff_min, gains.coeff_max) == (base.coeff_min, base.coeff_max)
    assert id_gains == InverseDynamicsGains(Kp=10.0, Kd=3.0)
    gains.validate()
    id_gains.validate()


@pytest.mark.parametrize("size", [1, 5, 11, 16, 22])
def test_gamma_list_is_refused_like_at_start_up(size: int) -> None:
    """The controller applies one scale; a list the validator passed was refused at start-up."""
    errors = errors_of({"controller": {"ac": {"Gamma": [0.5] * size}}})
    assert errors == (f"controller.ac.Gamma: {GAMMA_LIST_REFUSAL}",)


def test_gamma_list_is_refused_by_the_check_command(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text("[controller.ac]\nGamma = " + str([1.0] * 11) + "\n")
    assert main([str(path)]) == 1
    assert f"controller.ac.Gamma: {GAMMA_LIST_REFUSAL}" in capsys.readouterr().err


@pytest.mark.parametrize(("key", "value"), [
    ("Lambda", 0.0), ("Lambda", 1e-9), ("alpha", 0.5), ("alpha", 0.51), ("alpha", 1.0),
    ("K_D", 0.0), ("K_D", -1e-9), ("Psi", 0.0), ("Psi", -1e-9), ("boundary_layer", 0.0),
    ("boundary_layer", 1e-9), ("b_hat_max", 0.0), ("b_hat_max", -1e-9), ("sig_eps", 0.0),
    ("sig_eps", 1e-9),
])
def test_ac_bounds_are_the_controllers(key: str, value: float) -> None:
    try:
        dataclasses.replace(AdaptiveGains(), **{AC_GAIN_FIELDS[key]: value}).validate()
        controller_accepts = True
    except ValueError:
        controller_accepts = False
    path = f"controller.ac.{key}"
    if controller_accepts:
        assert parse_config(nested(path, value)).controller.ac.gains().validate() is None
    else:  # refused by the field's own bound, not only by the catch-all rule
        assert errors_of(nested(path, value))[0].startswith(f"{path}: must be")


_GAIN_PROBES = (-1.0, 0.0, 1e-9, 0.5, 0.75, 1.0, 10.0, 10.5, 1000.0, 1000.5, 1e4, 1e4 + 1)


@pytest.mark.parametrize(("section", "key", "field"), [
    *(("ac", k, f) for k, f in AC_GAIN_FIELDS.items()), ("id", "Kp", "Kp"), ("id", "Kd", "Kd")])
@pytest.mark.parametrize("value", _GAIN_PROBES)
def test_file_wire_and_controller_admit_the_same_gains(section: str, key: str, field: str,
                                                       value: float) -> None:
    """One table of bounds (control.gain_bounds): what the file admits, the controller's
    validate() and, for a gain settable on the wire, set_gains admit, and nothing else."""
    gains = AdaptiveGains() if section == "ac" else InverseDynamicsGains()
    try:
        dataclasses.replace(gains, **{field: value}).validate()
        controller_ok = True
    except ValueError:
        controller_ok = False
    try:
        parse_config(nested(f"controller.{section}.{key}", value))
        file_ok = True
    except ConfigError:
        file_ok = False
    assert file_ok == controller_ok
    if key in GAIN_SPECS:
        assert GAIN_SPECS[key].admits(value) == controller_ok


def test_gains_the_controller_refuses_are_a_config_error(
        monkeypatch: pytest.MonkeyPatch) -> None:
    class Stricter(AdaptiveGains):
        def validate(self) -> None:
            if self.K_D > 0.05:
                raise ValueError(f"gains.K_D: must be <= 0.05, got {self.K_D}")

    monkeypatch.setattr(config_module, "AdaptiveGains", Stricter)
    assert errors_of({"controller": {"ac": {"K_D": 0.1}}}) == (
        "controller.ac: refused by the controller: gains.K_D: must be <= 0.05, got 0.1",)
    assert parse_config({"controller": {"ac": {"K_D": 0.01}}}).controller.ac.K_D == 0.01


@dataclasses.dataclass(frozen=True)
class RetunedGains(AdaptiveGains):
    K_D: float = 0.004
    boundary: float = 0.03
    b_max: float = 0.001
    sig_eps: float = 1e-3
    gamma_gravity: float = 7.0


@dataclasses.dataclass(frozen=True)
class RetunedIdGains(InverseDynamicsGains):
    Kp: float = 9.0


class RetunedEstimator(ConfigurationEstimator):
    def __init__(self, n_segments: int, *, meas_std: float = 1e-3,
                 accel_std: float = 12.0) -> None:
        super().__init__(n_segments, meas_std=meas_std, accel_std=accel_std)


def test_retuned_code_defaults_need_no_edit(monkeypatch: pytest.MonkeyPatch) -> None:
    # A fresh copy of the config module, imported while the controller's and estimator's
    # defaults are different: the defaults and the shipped file must follow them.
    import softarmd.control
    import softarmd.estimate

    monkeypatch.setattr(softarmd.control, "AdaptiveGains", RetunedGains)
    monkeypatch.setattr(softarmd.control, "InverseDynamicsGains", RetunedIdGains)
    monkeypatch.setattr(softarmd.estimate, "ConfigurationEstimator", RetunedEstimator)
    spec = importlib.util.spec_from_file_location("softarmd.daemon._config_retuned",
                                                  config_module.__file__)
    assert spec is not None and spec.loader is not None
    retuned = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, retuned)
    spec.loader.exec_module(retuned)

    cfg = retuned.DaemonConfig.default()
    assert cfg.controller_gains() == (RetunedGains(), RetunedIdGains())
    assert (cfg.controller.ac.K_D, cfg.controller.ac.boundary_layer) == (0.004, 0.03)
    assert (cfg.estimator.meas_std_rad, cfg.estimator.accel_std_rad_s2) == (1e-3, 12.0)
    assert retuned.load_config(SHIPPED_CONFIG_PATH) == cfg


def test_code_owned_defaults_are_not_copied_as_numbers() -> None:
    # The shipped file and the reference name where these defaults come from instead of
    # repeating numbers that would go stale when the code is retuned.
    text = SHIPPED_CONFIG_PATH.read_text()
    docs = DOCS_PATH.read_text()
    for path in CODE_OWNED:
        key = path.rsplit(".", 1)[1]
        assert re.search(rf"^# {key} =$", text, re.M), path
        row = next(line for line in docs.splitlines() if line.startswith(f"| `{path}` |"))
        default_cell = row.split("|")[2]
        assert not re.search(r"\d", default_cell), (path, default_cell)


def test_estimator_has_no_low_pass_fields() -> None:
    assert [f.name for f in dataclasses.fields(EstimatorConfig)] == ["meas_std_rad",
                                                                     "accel_std_rad_s2"]
    assert errors_of({"estimator": {"cutoff_hz": 20.0}}) == (
        "estimator.cutoff_hz: unknown key (expected one of: meas_std_rad, accel_std_rad_s2)",)
    # No Nyquist rule: the filter has no cut-off to compare with the loop rate.
    assert parse_config({"loop": {"rate_hz": 10}, "telemetry": {"rate_hz": 5},
                         "limits": {"mocap_stale_s": 0.5, "valve_heartbeat_timeout_s": 0.5,
                                    "pressure_tracking_time_s": 1.0},
                         "estimator": {"accel_std_rad_s2": 1e4}}).loop.rate_hz == 10.0


def test_ac_section_built_directly_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"^controller\.ac\.sig_eps: must be > 0, got 0$"):
        AdaptiveControllerConfig(sig_eps=0)


# --- files ------------------------------------------------------------------------------------


def test_missing_explicit_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read") as info:
        load_config(path)
    assert info.value.source == str(path)


def test_directory_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path)


def test_toml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[loop]\nrate_hz = = 5\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: TOML syntax error: .*line 2"):
        load_config(path)


def test_non_utf8_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[arm]\nname = "\xe9"\n')
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path)


def test_field_errors_from_a_file_carry_the_source(tmp_path: Path) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text("[loop]\nrate_hz = -3\n[limits]\npressure_max_bar = 1.5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.source == str(path)
    assert [e.split(":")[0] for e in info.value.errors] == ["loop.rate_hz",
                                                            "limits.pressure_max_bar"]


def test_relative_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    path = tmp_path / "etc" / "softarm.toml"
    path.parent.mkdir()
    path.write_text('[zenoh]\nconfig = "zenoh.json5"\n[recording]\ndirectory = "runs"\n')
    cfg = load_config(path)
    assert cfg.zenoh.config == path.parent / "zenoh.json5"
    assert cfg.recording.directory == path.parent / "runs"


def test_no_path_uses_default_file_or_defaults(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(config_module, "DEFAULT_CONFIG_PATH", tmp_path / "absent.toml")
    assert load_config(None) == DaemonConfig.default()
    present = tmp_path / "softarm.toml"
    present.write_text("[loop]\nrate_hz = 250\n")
    monkeypatch.setattr(config_module, "DEFAULT_CONFIG_PATH", present)
    assert load_config(None).loop.rate_hz == 250.0


def test_check_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(SHIPPED_CONFIG_PATH)]) == 0
    assert parse_toml(capsys.readouterr().out) == DaemonConfig.default()
    assert main(["--defaults"]) == 0
    out = capsys.readouterr().out
    assert parse_toml(out) == DaemonConfig.default() and "sig_eps = " in out
    with pytest.raises(SystemExit) as info:
        main(["--defaults", str(SHIPPED_CONFIG_PATH)])
    assert info.value.code == 2 and "--defaults reads no file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = -3\n")
    assert main([str(bad)]) == 1
    err = capsys.readouterr().err
    assert f"invalid configuration {bad}:" in err and "loop.rate_hz: must be > 0" in err


# --- robustness: anything in, DaemonConfig or ConfigError out --------------------------------

SECTIONS = [f.name for f in dataclasses.fields(DaemonConfig)]
scalars = (st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
           | st.sampled_from(["tcp/127.0.0.1:7447", "socketcan", "custom", "AC", "", "/x"]))
keys = st.sampled_from([p.split(".")[-1].removesuffix("[]") for p, _ in LEAVES]) | st.text(
    max_size=8)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(keys, inner, max_size=4), max_leaves=8)
documents = st.dictionaries(st.sampled_from(SECTIONS) | st.text(max_size=6),
                            st.dictionaries(keys, values, max_size=4) | values, max_size=4)
# Bounded in count; generating nested documents dominates the run time, not parsing.
ROBUST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _parses_or_config_error(data: Any) -> DaemonConfig | None:
    try:
        return parse_config(data)
    except ConfigError as e:
        assert e.errors and all(isinstance(m, str) and ": " in m for m in e.errors)
        return None


@ROBUST
@given(documents)
def test_arbitrary_documents_parse_or_raise_config_error(data: dict[Any, Any]) -> None:
    cfg = _parses_or_config_error(data)
    if cfg is not None:
        assert parse_config(cfg.to_dict()) == cfg


@ROBUST
@given(st.sampled_from([p for p, _ in LEAVES if "[]" not in p]), values)
def test_one_arbitrary_field_parses_or_raises_config_error(path: str, value: Any) -> None:
    cfg = _parses_or_config_error(nested(path, value))
    if cfg is not None:
        assert parse_toml(cfg.to_toml()) == cfg


@ROBUST
@given(st.text(max_size=200) | st.sampled_from(
    ["[loop]\nrate_hz = nan\n", "[arm]\nsegments = [[[[[]]]]]\n", "a = " + "[" * 5000,
     "[[arm.segments]]\nmass_kg = 1\n", "[zenoh]\nlisten = 'tcp/x:1'\n"]))
def test_arbitrary_toml_text_parses_or_raises_config_error(text: str) -> None:
    try:
        parse_toml(text)
    except ConfigError as e:
        assert e.errors


def test_poll_idle_is_accepted_with_a_cpu_and_a_core_process() -> None:
    cfg = parse_config({"loop": {"idle": "poll", "cpu": 1}, "can": {"interface": "socketcan"}})
    assert cfg.loop.idle == "poll" and cfg.loop.cpu == 1
    assert errors_of({"loop": {"idle": "spin"}}) == (
        "loop.idle: must be one of 'sleep', 'poll', got 'spin'",)
