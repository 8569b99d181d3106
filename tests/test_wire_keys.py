"""Key-expression layout of softarmd.wire.keys."""

import pytest
import zenoh

from softarmd.wire.keys import DEFAULT_PREFIX, QUAT_ORDER, VERBS, WireKeys


def test_default_layout():
    k = WireKeys()
    assert k.prefix == DEFAULT_PREFIX == "softarm/arm0"
    assert k.bodies == ("base", "seg1", "seg2")
    assert k.mocap("seg2") == "softarm/arm0/mocap/seg2"
    assert k.mocap_all == "softarm/arm0/mocap/*"
    assert k.cmd("set_gains") == "softarm/arm0/cmd/set_gains"
    assert k.cmd_all == "softarm/arm0/cmd/*"
    assert k.telemetry == "softarm/arm0/telemetry"
    assert k.status == "softarm/arm0/status"
    assert k.event("fault") == "softarm/arm0/events/fault"
    assert k.events_all == "softarm/arm0/events/*"
    assert QUAT_ORDER == ("w", "x", "y", "z")


def test_prefix_and_segments_are_configurable():
    k = WireKeys(prefix="lab/arm-2", n_segments=3)
    assert k.bodies == ("base", "seg1", "seg2", "seg3")
    assert k.body_index("seg3") == 3
    assert k.mocap("seg3") == "lab/arm-2/mocap/seg3"


def test_every_key_is_a_valid_zenoh_key_and_globs_match_their_members():
    k = WireKeys()
    glob = zenoh.KeyExpr(k.mocap_all)
    for b in k.bodies:
        assert glob.includes(zenoh.KeyExpr(k.mocap(b)))
    cmd_glob = zenoh.KeyExpr(k.cmd_all)
    for v in VERBS:
        assert cmd_glob.includes(zenoh.KeyExpr(k.cmd(v)))
    assert zenoh.KeyExpr(k.events_all).includes(zenoh.KeyExpr(k.event("state")))
    # Families are disjoint: a telemetry subscriber never sees mocap or commands.
    assert not zenoh.KeyExpr(k.telemetry).intersects(glob)
    assert not zenoh.KeyExpr(k.status).intersects(cmd_glob)


@pytest.mark.parametrize(
    "prefix", ["", "/softarm", "softarm/", "soft**arm", "a//b", "a/*/b", "a/$*", "a b", 7]
)
def test_bad_prefix_is_refused_with_a_reason(prefix):
    with pytest.raises(ValueError, match="prefix"):
        WireKeys(prefix=prefix)


@pytest.mark.parametrize("n", [0, -1, 17, 1.5, True])
def test_bad_segment_count_is_refused(n):
    with pytest.raises(ValueError, match="n_segments"):
        WireKeys(n_segments=n)


def test_unknown_names_are_refused():
    k = WireKeys()
    with pytest.raises(ValueError, match="unknown body"):
        k.mocap("seg3")
    with pytest.raises(ValueError, match="unknown command verb"):
        k.cmd("launch")
    for kind in ("", "Fault", "a/b", "*", "x" * 40):
        with pytest.raises(ValueError, match="event kind"):
            k.event(kind)
