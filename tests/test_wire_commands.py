"""Command validation: every field checked, every malformed command refused naming the field."""

import dataclasses
import itertools
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softarmd.wire.commands import (
    GAIN_SPECS,
    MAX_COMMAND_BYTES,
    MAX_WAYPOINTS,
    Arm,
    Disarm,
    EStop,
    Refusal,
    Reset,
    ResetAdaptation,
    RunCircle,
    RunStar,
    RunWaypoints,
    SelectController,
    SetGains,
    Status,
    Stop,
    command_fields,
    parse_command,
    parse_fields,
)
from softarmd.wire.keys import VERBS

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def cmd(verb, **fields):
    return parse_command(verb, json.dumps({"v": 1, **fields}))


def refused(result, field):
    assert isinstance(result, Refusal), result
    assert result.field == field, result
    assert field in result.reason
    return result.reason


@pytest.mark.parametrize(
    ("verb", "fields", "expected"),
    [
        ("arm", {}, Arm()),
        ("disarm", {}, Disarm()),
        ("stop", {}, Stop()),
        ("estop", {}, EStop()),
        ("reset", {}, Reset()),
        ("reset_adaptation", {}, ResetAdaptation()),
        ("status", {}, Status()),
        ("run", {"trajectory": "circle"}, RunCircle("low")),
        ("run", {"trajectory": "star", "speed": "high"}, RunStar("high")),
        (
            "run",
            {
                "trajectory": "waypoints",
                "points_m": [[0, 0, -0.2], [0.01, 0, -0.2]],
                "times_s": [0, 1.5],
            },
            RunWaypoints(((0.0, 0.0, -0.2), (0.01, 0.0, -0.2)), (0.0, 1.5)),
        ),
        ("select_controller", {"controller": "ID"}, SelectController("ID")),
        (
            "set_gains",
            {"gains": {"alpha": 0.7, "Lambda": 2}},
            SetGains((("Lambda", 2.0), ("alpha", 0.7))),
        ),
    ],
)
def test_valid_commands_parse_to_typed_frozen_dataclasses(verb, fields, expected):
    got = cmd(verb, **fields)
    assert got == expected and type(got) is type(expected)
    assert got.verb == verb
    assert parse_command(verb, json.dumps({"v": 1, **command_fields(got)})) == got
    if dataclasses.fields(got):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(got, dataclasses.fields(got)[0].name, None)


def test_empty_payload_means_no_fields():
    assert parse_command("arm", None) == Arm()
    assert parse_command("status", b"") == Status()
    refused(parse_command("select_controller", None), "controller")


def test_waypoints_convert_to_arrays():
    wp = cmd("run", trajectory="waypoints", points_m=[[0, 0, -0.2]], times_s=[2])
    points, times = wp.as_arrays()
    assert points.shape == (1, 3) and times.tolist() == [2.0]


def test_gains_accessors():
    g = cmd("set_gains", gains={"Kp": 10, "Kd": 2})
    assert g.as_dict() == {"Kd": 2.0, "Kp": 10.0} and g.get("Kp") == 10.0 and g.get("Psi") is None


@pytest.mark.parametrize(
    ("verb", "payload", "field"),
    [
        ("launch", '{"v": 1}', "verb"),
        ("", '{"v": 1}', "verb"),
        ("arm", '{"v": 1, "force": true}', "force"),
        ("arm", '{"force": true}', "v"),
        ("arm", '{"v": 2}', "v"),
        ("arm", '{"v": "1"}', "v"),
        ("arm", "[]", ""),
        ("arm", "not json", ""),
        ("arm", b"\xff\xfe", ""),
        ("run", '{"v": 1}', "trajectory"),
        ("run", '{"v": 1, "trajectory": "square"}', "trajectory"),
        ("run", '{"v": 1, "trajectory": 3}', "trajectory"),
        ("run", '{"v": 1, "trajectory": "star", "speed": "fast"}', "speed"),
        ("run", '{"v": 1, "trajectory": "circle", "speed": null}', "speed"),
        ("run", '{"v": 1, "trajectory": "circle", "points_m": []}', "points_m"),
        ("run", '{"v": 1, "trajectory": "waypoints", "times_s": [0]}', "points_m"),
        ("run", '{"v": 1, "trajectory": "waypoints", "points_m": [], "times_s": []}', "points_m"),
        ("run", '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0]]}', "times_s"),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0]], "times_s": [0, 1]}',
            "times_s",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0]], "times_s": [0]}',
            "points_m[0]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,"a"]], "times_s": [0]}',
            "points_m[0][2]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,NaN]], "times_s": [0]}',
            "points_m[0][2]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,1e999,0]], "times_s": [0]}',
            "points_m[0][1]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,true]], "times_s": [0]}',
            "points_m[0][2]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,3.0]], "times_s": [0]}',
            "points_m[0][2]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,1e300]], "times_s": [0]}',
            "points_m[0][2]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0],[0,0,0]], "times_s": [1, 1]}',
            "times_s[1]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0],[0,0,0]], "times_s": [2, 1]}',
            "times_s[1]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0]], "times_s": [-1]}',
            "times_s[0]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0]], "times_s": [1e9]}',
            "times_s[0]",
        ),
        (
            "run",
            '{"v": 1, "trajectory": "waypoints", "points_m": [[0,0,0]], "times_s": [Infinity]}',
            "times_s[0]",
        ),
        ("select_controller", '{"v": 1, "controller": "MPC"}', "controller"),
        ("select_controller", '{"v": 1, "controller": "ac"}', "controller"),
        ("select_controller", '{"v": 1}', "controller"),
        ("set_gains", '{"v": 1}', "gains"),
        ("set_gains", '{"v": 1, "gains": {}}', "gains"),
        ("set_gains", '{"v": 1, "gains": [1, 2]}', "gains"),
        ("set_gains", '{"v": 1, "gains": {"Lambda": 0}}', "gains.Lambda"),
        ("set_gains", '{"v": 1, "gains": {"Lambda": -1}}', "gains.Lambda"),
        ("set_gains", '{"v": 1, "gains": {"Lambda": 1e6}}', "gains.Lambda"),
        ("set_gains", '{"v": 1, "gains": {"alpha": 0.5}}', "gains.alpha"),
        ("set_gains", '{"v": 1, "gains": {"alpha": 1}}', "gains.alpha"),
        ("set_gains", '{"v": 1, "gains": {"alpha": NaN}}', "gains.alpha"),
        ("set_gains", '{"v": 1, "gains": {"K_D": -0.001}}', "gains.K_D"),
        ("set_gains", '{"v": 1, "gains": {"boundary_layer": 0}}', "gains.boundary_layer"),
        ("set_gains", '{"v": 1, "gains": {"Gamma_scale": 0}}', "gains.Gamma_scale"),
        ("set_gains", '{"v": 1, "gains": {"Kp": 0}}', "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"Kp": "10"}}', "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"Kp": true}}', "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"Kp": null}}', "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"Kp": [1]}}', "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"Kp": 1' + "0" * 400 + "}}", "gains.Kp"),
        ("set_gains", '{"v": 1, "gains": {"gain": 1}}', "gains.gain"),
        ("set_gains", '{"v": 1, "gains": {"Kp": 1}, "controller": "ID"}', "controller"),
    ],
)
def test_malformed_command_is_refused_naming_the_field(verb, payload, field):
    refused(parse_command(verb, payload), field)


def test_boundaries_that_are_admitted():
    assert isinstance(cmd("set_gains", gains={"K_D": 0}), SetGains)
    assert isinstance(cmd("set_gains", gains={"alpha": 0.5000001}), SetGains)
    assert isinstance(cmd("set_gains", gains={"Psi": 0, "Kd": 0}), SetGains)


def test_too_many_waypoints_and_too_large_payloads_are_refused():
    n = MAX_WAYPOINTS + 1
    reason = refused(
        cmd("run", trajectory="waypoints", points_m=[[0, 0, 0]] * n, times_s=list(range(n))),
        "points_m",
    )
    assert str(MAX_WAYPOINTS) in reason
    big = b'{"v": 1, "pad": "' + b"x" * MAX_COMMAND_BYTES + b'"}'
    assert "limit" in parse_command("arm", big).reason
    deep = b"[" * 50_000 + b"]" * 50_000
    assert isinstance(parse_command("arm", deep), Refusal)


def test_parse_fields_refuses_non_objects_and_unknown_verbs():
    assert isinstance(parse_fields("arm", [1]), Refusal)
    assert isinstance(parse_fields(None, {"v": 1}), Refusal)
    assert isinstance(parse_command(None, b'{"v": 1}'), Refusal)


@SETTINGS
@given(verb=st.sampled_from(VERBS), payload=st.binary(max_size=300))
def test_random_bytes_never_raise(verb, payload):
    result = parse_command(verb, payload)
    assert isinstance(result, Refusal) or result.verb == verb


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from(["circle", "star", "waypoints", "low", "high", "AC", "ID", ""]),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.sampled_from(list(GAIN_SPECS)), inner, max_size=3)
    ),
    max_leaves=12,
)
field_names = st.sampled_from(
    ["trajectory", "speed", "points_m", "times_s", "controller", "gains", "x", "v"]
)


@SETTINGS
@given(verb=st.sampled_from(VERBS), obj=st.dictionaries(field_names, json_values, max_size=4))
def test_random_objects_are_refused_or_parse_to_a_stable_command(verb, obj):
    obj = {"v": 1, **obj}
    # NaN/inf need the non-standard tokens Python's json emits; the parser must refuse them.
    result = parse_command(verb, json.dumps(obj))
    if isinstance(result, Refusal):
        assert result.reason
    else:
        again = parse_command(verb, json.dumps({"v": 1, **command_fields(result)}))
        assert again == result


@SETTINGS
@given(name=st.sampled_from(list(GAIN_SPECS)), x=st.floats(allow_nan=True, allow_infinity=True))
def test_gain_accepted_iff_finite_and_in_range(name, x):
    result = cmd("set_gains", gains={name: x})
    spec = GAIN_SPECS[name]
    assert isinstance(result, SetGains) == (math.isfinite(x) and spec.admits(x))


@SETTINGS
@given(times=st.lists(st.floats(-10, 4000, allow_nan=False), min_size=1, max_size=20))
def test_waypoint_times_accepted_iff_strictly_increasing_and_in_range(times):
    result = cmd("run", trajectory="waypoints", points_m=[[0, 0, -0.2]] * len(times), times_s=times)
    ok = all(0 <= t <= 3600 for t in times) and all(b > a for a, b in itertools.pairwise(times))
    assert isinstance(result, RunWaypoints) == ok


# -- the requester's timeout travels with every command (issue 8 item 3) --------------------


@SETTINGS
@given(verb=st.sampled_from(VERBS), t=st.floats(allow_nan=True, allow_infinity=True))
def test_every_verb_carries_a_timeout_admitted_iff_positive_finite_and_bounded(verb, t):
    fields = {"trajectory": "circle"} if verb == "run" else (
        {"controller": "AC"} if verb == "select_controller" else (
            {"gains": {"alpha": 0.7}} if verb == "set_gains" else {}))
    result = cmd(verb, timeout_s=t, **fields)
    if math.isfinite(t) and 0 < t <= 3600:
        assert not isinstance(result, Refusal), result
        assert result.timeout_s == t and result.deadline_ns is None
        # Not part of the command's identity, and round-trips through command_fields.
        assert result == cmd(verb, **fields)
        assert parse_command(verb, json.dumps({"v": 1, **command_fields(result)})).timeout_s == t
    else:
        refused(result, "timeout_s")
